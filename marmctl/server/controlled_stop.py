"""The controlled stop of the comm-break ladder (:mod:`marmctl.server.safety`).

:meth:`RobotBridge.begin_controlled_stop <marmctl.server.robot.RobotBridge>` samples each
started drive's measured position and velocity into a :class:`StopPlan`; once per cycle
:meth:`StopPlan.references` gives the references that ramp the velocity linearly to zero
over the stop's duration and move the position along the matching braking curve from
the measured position (position and impedance modes: ``q(t) = q0 + v0 (t - t^2 / 2D)``,
clamped to the joint limits; velocity mode: the velocity reference alone). Torque and
current references are left as they are: the server has no position loop in those
modes, so those drives keep their last reference until the brakes. A safety stop (a new
bridge generation) ends the ramp at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from marmctl.protocol.messages import ControlMode

__all__ = ["RAMPED_MODES", "StopPlan", "stop_motor"]

#: modes a controlled stop ramps (position-like: position and velocity; velocity: velocity)
RAMPED_MODES = frozenset({int(ControlMode.POSITION), int(ControlMode.IMPEDANCE),
                          int(ControlMode.VELOCITY)})
_VELOCITY = int(ControlMode.VELOCITY)


def stop_motor(motor_id: int, mode: int, q0: float, v0: float, vmax: float,
               bounds: tuple[float, float]) -> tuple[int, int, float, float, float, float]:
    """One motor of a :class:`StopPlan`: its measured position ``q0`` and velocity
    ``v0`` (clamped to ``±vmax`` when that is known; a non-finite sample starts from
    rest) and its position ``bounds``."""
    if math.isfinite(vmax):
        v0 = max(-vmax, min(vmax, v0))
    if not (math.isfinite(q0) and math.isfinite(v0)):
        q0, v0 = (q0 if math.isfinite(q0) else 0.0), 0.0
    return motor_id, mode, q0, v0, bounds[0], bounds[1]


@dataclass
class StopPlan:
    """A controlled stop in progress (see :meth:`RobotBridge.begin_controlled_stop
    <marmctl.server.robot.RobotBridge.begin_controlled_stop>`)."""

    started_s: float  #: when the stop began (the caller's clock)
    duration_s: float
    generation: int  #: the bridge generation it belongs to (a safety stop ends it)
    #: (motor id, control mode, measured position, measured velocity, position bounds)
    motors: list[tuple[int, int, float, float, float, float]]
    steps: int = 0  #: cycles written so far
    done: bool = False  #: the velocity reached zero

    def references(self, now: float) -> tuple[float, list[tuple[int, float, float | None]]]:
        """The ramp at ``now``: the velocity scale (1 at the start, 0 at the end) and each
        motor's ``(motor id, velocity reference, position reference or None)`` (None:
        velocity mode, no position reference)."""
        d = self.duration_s
        tau = min(max(now - self.started_s, 0.0), d) if d > 0 else 0.0
        scale = 1.0 - tau / d if d > 0 else 0.0
        travel = tau - tau * tau / (2.0 * d) if d > 0 else 0.0
        return scale, [(n, v0 * scale,
                        None if mode == _VELOCITY else min(hi, max(lo, q0 + v0 * travel)))
                       for n, mode, q0, v0, lo, hi in self.motors]
