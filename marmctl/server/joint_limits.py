"""The drives' reference limits, read by SDO, and the check of references against them.

A drive accepts a position reference within its joint limits 0x2010:1..2 (its own check,
after its encoder offset 0x2011:1), ``|velocity| <= 0x2010:3`` and ``|torque| <=
0x2010:4`` (``0x2010:5`` amperes in CURRENT mode). :class:`JointLimitTable` reads these
by SDO (when the slaves are described and, for drives whose cached limits an SDO write
invalidated, when motors start) and checks every SET_MOTOR_REFS against them before the
bridge writes anything, so a reference the drive would refuse never reaches it.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from marmctl.errors import SdoValidationError
from marmctl.master.discovery import parallel_upload
from marmctl.master.master import Master
from marmctl.od.values import decode
from marmctl.protocol.messages import ControlMode

__all__ = ["LIMIT_OBJECTS", "JointLimitTable", "JointLimits"]

LOG = logging.getLogger("marmctl.server")

#: the objects read, in :class:`JointLimits` order
LIMIT_OBJECTS = ((0x2010, 1), (0x2010, 2), (0x2010, 3), (0x2010, 4), (0x2010, 5),
                 (0x2011, 1))
_CURRENT = int(ControlMode.CURRENT)


@dataclass(frozen=True)
class JointLimits:
    """What a drive accepts as references (0x2010) and its encoder offset (0x2011:1)."""

    position_min_rad: float
    position_max_rad: float
    velocity_max_rad_s: float
    torque_max_Nm: float
    current_max_A: float
    encoder_offset_rad: float


class JointLimitTable:
    """The limits of every drive, indexed by node id (numpy arrays for the reference hot
    path; NaN until read: a reference to a drive whose limits are unknown is refused)."""

    def __init__(self) -> None:
        #: the limits read, by node id (a drive missing here is read again at its start)
        self.limits: dict[int, JointLimits] = {}
        self.pos_min = np.full(128, np.nan)
        self.pos_max = np.full(128, np.nan)
        self.vel_max = np.full(128, np.nan)
        self.tor_max = np.full(128, np.nan)
        self.cur_max = np.full(128, np.nan)
        self.offset = np.zeros(128)
        #: the torque or current limit, by the mode each motor was started in
        self.tor_limit = np.full(128, np.nan)

    def read(self, master: Master, ids: Sequence[int], lock: threading.Lock) -> None:
        """Read the joint limits 0x2010:1..5 and the encoder offset 0x2011:1 by SDO
        (``lock`` held): one expedited upload per object to all drives at once (six bus
        round trips whatever the number of drives); a drive that does not answer one of
        them is read again object by object, which raises the precise error.

        :raises SdoError: a read failed (the cache of that drive stays invalid).
        """
        if not ids:
            return
        table: dict[int, list[float]] = {n: [] for n in ids}
        retry: set[int] = set()
        with lock:
            for obj in LIMIT_OBJECTS:
                asked = [n for n in ids if n not in retry]
                try:
                    answers = parallel_upload(master.network, dict.fromkeys(asked, obj),
                                              timeout_s=master.sdo.timeout_s)
                except Exception as exc:  # can.CanError and the like: read one by one
                    answers = {}
                    LOG.debug("parallel SDO upload failed: %s", exc)
                for n in asked:
                    raw = answers.get(n)
                    if not isinstance(raw, bytes):
                        retry.add(n)
                        continue
                    try:
                        table[n].append(float(decode(master.sdo.resolve(n, obj), raw)))
                    except (SdoValidationError, ValueError, TypeError):
                        retry.add(n)
            for n in retry:
                table[n] = [float(master.sdo_read(n, obj)) for obj in LIMIT_OBJECTS]
        for n in ids:
            limits = JointLimits(*table[n])
            self.limits[n] = limits
            self.pos_min[n], self.pos_max[n] = limits.position_min_rad, \
                limits.position_max_rad
            self.vel_max[n] = limits.velocity_max_rad_s
            self.tor_max[n] = limits.torque_max_Nm
            self.cur_max[n] = limits.current_max_A
            self.offset[n] = limits.encoder_offset_rad

    def use_modes(self, started_mode: npt.NDArray[np.int16]) -> None:
        """Take each motor's torque limit from the mode it was started in (amperes in
        CURRENT mode, Nm otherwise)."""
        self.tor_limit[:] = np.where(started_mode == _CURRENT, self.cur_max, self.tor_max)

    def position_bounds(self, node_id: int) -> tuple[float, float]:
        """The position references a drive accepts (its joint limits plus its encoder
        offset; infinite where unknown)."""
        lo = float(self.pos_min[node_id] + self.offset[node_id])
        hi = float(self.pos_max[node_id] + self.offset[node_id])
        return (lo if math.isfinite(lo) else -math.inf), (hi if math.isfinite(hi) else math.inf)

    def check(self, ids: npt.NDArray[np.intp], started: npt.NDArray[np.int16],
              pos: npt.NDArray[np.float64], vel: npt.NDArray[np.float64],
              tor: npt.NDArray[np.float64]) -> str | None:
        """Why the references of motors ``ids`` (started in modes ``started``) break
        their drives' limits, or None (NaN limits: refused)."""
        phys = pos - self.offset[ids]
        lo, hi = self.pos_min[ids], self.pos_max[ids]
        i = _first(~((phys >= lo) & (phys <= hi)))
        if i is not None:
            off = self.offset[ids[i]]
            return (f"motor {int(ids[i])}: position_ref_rad {pos[i]:.4f} outside the joint "
                    f"limits {lo[i] + off:.4f}..{hi[i] + off:.4f}")
        vmax = self.vel_max[ids]
        i = _first(~(np.abs(vel) <= vmax))
        if i is not None:
            return (f"motor {int(ids[i])}: velocity_ref_rad_s {vel[i]:.4f} beyond the limit "
                    f"{vmax[i]:.4f}")
        tmax = self.tor_limit[ids]
        i = _first(~(np.abs(tor) <= tmax))
        if i is not None:
            unit = "A" if started[i] == _CURRENT else "Nm"
            return (f"motor {int(ids[i])}: torque_ref {tor[i]:.4f} beyond the limit "
                    f"{tmax[i]:.4f} {unit}")
        return None


def _first(bad: npt.NDArray[np.bool_]) -> int | None:
    """The index of the first true element (None: there is none)."""
    return int(np.flatnonzero(bad)[0]) if bad.any() else None
