"""No jump after a start: the first position reference of each motor is checked.

START_MOTORS holds every started drive at its measured position until it is enabled;
its first position reference after the start (position and impedance modes) must then
lie within ``first_ref_max_jump_rad`` of the positions the joint has occupied since
(the held position, and wherever it has moved to since, measured every cycle). A client
that resumes a trajectory after a trip, where the robot no longer is, is refused with
the distance in the reason instead of jerking the arm back onto its path; a client that
starts from a position it read in the telemetry is accepted, also when a soft position
loop lets a loaded joint sag away from its held position once the brakes open.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import numpy.typing as npt

__all__ = ["FirstReferenceGuard"]


class FirstReferenceGuard:
    """The positions each motor has occupied since its start, and the check of its first
    position reference against them (indexed by node id).

    :param max_jump_rad: how far the first reference may lie from those positions (0:
        no check).
    """

    def __init__(self, max_jump_rad: float) -> None:
        self.max_jump_rad = max_jump_rad
        #: first references refused for starting too far from the measured position
        self.refused = 0
        #: motors whose first position reference after START_MOTORS is still to come
        self.armed = np.zeros(128, dtype=bool)
        #: the range of positions measured since START_MOTORS (NaN: unknown)
        self.seen_lo = np.full(128, np.nan)
        self.seen_hi = np.full(128, np.nan)

    def hold(self, motor_id: int, measured: float) -> None:
        """The motor is held at ``measured`` (NaN: unknown): its range starts there."""
        self.seen_lo[motor_id] = self.seen_hi[motor_id] = measured

    def arm(self, motor_ids: Iterable[int]) -> None:
        """A start: these motors' first references are to be checked (the others' not)."""
        self.armed[:] = False
        if self.max_jump_rad > 0:
            for n in motor_ids:
                self.armed[n] = True

    def disarm(self, motor_id: int) -> None:
        """The motor left the started set: nothing to check."""
        self.armed[motor_id] = False

    @property
    def awaiting(self) -> bool:
        """Some motor's first position reference is still to come."""
        return bool(self.armed.any())

    def check(self, ids: npt.NDArray[np.intp], pos: npt.NDArray[np.float64]) -> str | None:
        """Check the position references ``pos`` of motors ``ids``: why the first one of
        some motor jumps away from where its joint has been (counted in
        :attr:`refused`), or None (those motors' first references have come)."""
        armed = self.armed[ids]
        if not armed.any():
            return None
        lo, hi = self.seen_lo[ids], self.seen_hi[ids]
        limit = self.max_jump_rad
        bad = armed & ((pos < lo - limit) | (pos > hi + limit))  # NaN (unknown): no check
        if not bad.any():
            self.armed[ids] = False
            return None
        self.refused += 1
        k = int(np.flatnonzero(bad)[0])
        q, a, b = float(pos[k]), float(lo[k]), float(hi[k])
        where = f"{a:.4f} rad" if b - a < 5e-5 else f"{a:.4f}..{b:.4f} rad"
        return (f"motor {int(ids[k])}: first position reference after START_MOTORS "
                f"{q:.4f} rad is {max(a - q, q - b):.4f} rad from where the joint has been "
                f"since the start ({where}; at most {limit:g} rad): start the motion from "
                "the measured position")
