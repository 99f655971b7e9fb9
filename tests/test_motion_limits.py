"""The shared gains check of marmctl.motion_limits on records (the client's
check_records and the server's record_gain_problems): the EDS limits of 0x2002 and
the mode's meaning, also for a drive whose EDS gives no LowLimit."""

from __future__ import annotations

import numpy as np
import pytest

from marmctl.config import load_robot_config
from marmctl.errors import MotionRefused
from marmctl.motion_limits import MotionLimits
from marmctl.protocol import messages as m
from marmctl.protocol.messages import ControlMode

IDS = [11, 12, 16]


def records(mode: ControlMode, gains: list[tuple[float, ...]]) -> np.ndarray:
    return m.make_records(m.MOTOR_REF_DTYPE, len(IDS), motor_id=IDS, control_mode=int(mode),
                          position_ref_rad=[0.0] * len(IDS), gains=gains)


def test_the_robot_gain_limits_refuse_a_negative_gain_in_records() -> None:
    limits = MotionLimits.from_robot(load_robot_config(), urdf=False)
    assert limits.joints == {}  # gains only: the server checks positions with 0x2010
    good = records(ControlMode.POSITION, [(200, 0, 10, 0, 0)] * 3)
    assert limits.record_gain_problems(good["motor_id"], good["control_mode"],
                                       good["gains"]) == []
    bad = records(ControlMode.POSITION, [(200, 0, 10, 0, 0), (200, 0, 10, 0, 0),
                                         (-50, 0, 10, 0, 0)])
    assert limits.record_gain_problems(bad["motor_id"], bad["control_mode"], bad["gains"]) \
        == ["joint 16: position gain Kp = -50 is below 0, the low limit of EDS 0x2002:1 "
            "gains.gain_1"]


@pytest.mark.parametrize(("mode", "row", "name"), [
    (ControlMode.POSITION, (200, 0, -10, 0, 0), "position gain Kd = -10"),
    (ControlMode.IMPEDANCE, (1000, 10, 1.0, -0.7, 0.007), "impedance gain tau_f = -0.7"),
])
def test_the_mode_meaning_refuses_negative_gains_without_eds_limits(
        mode: ControlMode, row: tuple[float, ...], name: str) -> None:
    limits = MotionLimits({})  # an EDS without LowLimit on 0x2002: the meaning still holds
    rec = records(mode, [row, row, row])
    with pytest.raises(MotionRefused, match=name + " is negative"):
        limits.check_records(rec)
    problems = limits.record_gain_problems(rec["motor_id"], rec["control_mode"], rec["gains"])
    assert len(problems) == 3 and all(name in p for p in problems)
    # in torque mode the gains have no such meaning: a negative one is the EDS's business
    torque = records(ControlMode.TORQUE, [row, row, row])
    limits.check_records(torque)
    assert limits.record_gain_problems(torque["motor_id"], torque["control_mode"],
                                       torque["gains"]) == []


def test_a_nan_gain_is_a_problem_in_records() -> None:
    rec = records(ControlMode.POSITION, [(200, 0, 10, 0, 0)] * 2 + [(float("nan"), 0, 10, 0, 0)])
    problems = MotionLimits({}).record_gain_problems(rec["motor_id"], rec["control_mode"],
                                                     rec["gains"])
    assert problems == ["joint 16: position gain Kp = nan is not a finite number"]
