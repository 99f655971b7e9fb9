"""References as numpy ``MOTOR_REF_DTYPE`` records for a fixed set of motors.

:class:`RefBuilder` clamps positions inside the URDF limits and torques to the effort
limits: the server refuses a whole message with one value out of range.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import numpy.typing as npt

from marmctl.motion_limits import JointLimits
from marmctl.protocol.messages import MOTOR_REF_DTYPE, AuxOp, ControlMode, make_records

__all__ = ["JOINT_LIMIT_MARGIN_RAD", "Records", "RefBuilder"]

Records = npt.NDArray[np.void]
#: Position references stay this far inside the URDF limits.
JOINT_LIMIT_MARGIN_RAD = 1e-3


class RefBuilder:
    """``MOTOR_REF_DTYPE`` records for a fixed set of motors, one message per period.

    :param joint_ids: the motors, in the order of every vector passed to :meth:`build`.
    :param mode: their control mode (as started).
    :param gains: their 5 gains (as started; :meth:`build` may override per message).
    :param limits: URDF limits: positions are clamped inside them (by
        :data:`JOINT_LIMIT_MARGIN_RAD`), velocities and torques to their limits.
    """

    def __init__(self, joint_ids: Sequence[int], mode: ControlMode, gains: Sequence[float],
                 limits: Mapping[int, JointLimits] | None = None) -> None:
        self.joint_ids: tuple[int, ...] = tuple(int(j) for j in joint_ids)
        n = len(self.joint_ids)
        self.mode = ControlMode(mode)
        self._template = make_records(MOTOR_REF_DTYPE, n, motor_id=self.joint_ids,
                                      control_mode=int(self.mode),
                                      gains=np.asarray(gains, dtype=float))
        lim = limits or {}
        inf = math.inf
        self._lo = np.array([lim[j].lower_rad + JOINT_LIMIT_MARGIN_RAD if j in lim else -inf
                             for j in self.joint_ids])
        self._hi = np.array([lim[j].upper_rad - JOINT_LIMIT_MARGIN_RAD if j in lim else inf
                             for j in self.joint_ids])
        self._vmax = np.array([lim[j].velocity_rad_s if j in lim else inf
                               for j in self.joint_ids])
        self._tmax = np.array([lim[j].effort_Nm if j in lim else inf for j in self.joint_ids])

    def build(self, positions: npt.ArrayLike, velocities: npt.ArrayLike | None = None,
              torques: npt.ArrayLike | None = None, gains: npt.ArrayLike | None = None,
              aux_op: AuxOp = AuxOp.NONE) -> Records:
        """One message's records (a new array); ``gains``: 5 for every motor or one row
        of 5 per motor.

        :raises ValueError: a vector of the wrong length.
        """
        rec = self._template.copy()
        rec["position_ref_rad"] = np.clip(np.asarray(positions, dtype=float), self._lo,
                                          self._hi)
        if velocities is not None:
            rec["velocity_ref_rad_s"] = np.clip(np.asarray(velocities, dtype=float),
                                                -self._vmax, self._vmax)
        if torques is not None:
            rec["torque_ref_Nm"] = np.clip(np.asarray(torques, dtype=float), -self._tmax,
                                           self._tmax)
        if gains is not None:
            rec["gains"] = np.asarray(gains, dtype=float)
        if aux_op != AuxOp.NONE:
            rec["aux_op"] = int(aux_op)
        return rec


