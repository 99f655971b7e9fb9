"""The GUI's actions go through the shared motion check and offer the fault reset and the
idle mode (issue 14.1, 14.3, 14.4): GuiModel against a simulated MARM over real UDP (the
server in its own process); the emulated drives' telemetry says what the robot did."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from gui_kit import JOINT, controller, start_server, wait_for

from marmctl.errors import MarmError, MotionRefused
from marmctl.gui.model import GUI_MODES, GuiModel
from marmctl.protocol.messages import BrakeStatus, Cia402State, ControlMode
from marmctl.protocol.states import ClientState

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def model() -> Iterator[GuiModel]:
    srv = start_server()
    client = controller(int(srv.address[1]))
    try:
        yield GuiModel(client)
    finally:
        client.stop_client()
        srv.close()


def _status(model: GuiModel) -> Any:
    status = model.client.motor(JOINT)
    assert status is not None
    return status


def test_bad_gains_and_targets_past_the_limits_are_refused(model: GuiModel) -> None:
    client = model.client
    with pytest.raises(MotionRefused, match=r"position gain Kp = -50 is below 0"):
        model.start([JOINT], ControlMode.POSITION, (-50, 0, 10, 0, 0))
    assert client.state == ClientState.SLAVES_DESCRIBED  # nothing was sent
    model.start([JOINT], ControlMode.POSITION, (200, 0, 10, 0, 0))
    try:
        assert model.limits[JOINT].high_rad == 3.0  # the URDF's, for the slider too
        model.release_brakes([JOINT])
        q0 = float(_status(model).link_position_rad)
        with pytest.raises(MotionRefused, match=r"target \+9\.0000 rad of joint 16 is "
                                                r"outside its limits -3\.0000\.\.\+3\.0000"):
            model.set_target(JOINT, 9.0)
        assert not model.streaming
        assert float(_status(model).link_position_rad) == pytest.approx(q0, abs=0.005)
        with pytest.raises(MarmError, match="running; stop them first"):
            model.reset_faults([JOINT])
    finally:
        model.stop_motors([])
    assert "no fault left" in model.reset_faults([JOINT])


def test_idle_mode_starts_enabled_without_torque(model: GuiModel) -> None:
    """The paper's GUI starts motors in idle: enabled, no torque, telemetry flowing; the
    brake of an idle joint stays engaged (it would fall)."""
    assert ControlMode.IDLE in GUI_MODES
    client = model.client
    model.start([JOINT], ControlMode.IDLE, (0, 0, 0, 0, 0))
    try:
        assert client.state == ClientState.MOTORS_STARTED
        wait_for(lambda: _status(model).cia402_state == Cia402State.OPERATION_ENABLED, 5.0)
        status = _status(model)
        assert status.control_mode == ControlMode.IDLE
        assert status.brake_status == BrakeStatus.ENGAGED
        assert abs(float(status.torque_Nm)) < 0.5  # no motor torque (the brake holds)
        cycle = client.motor_status().cycle  # type: ignore[union-attr]
        wait_for(lambda: client.motor_status().cycle > cycle + 10, 2.0)  # type: ignore[union-attr]
        with pytest.raises(MotionRefused, match=r"idle mode .* would let them fall"):
            model.release_brakes([JOINT])
        assert _status(model).brake_status == BrakeStatus.ENGAGED
    finally:
        model.stop_motors([])
    assert client.state == ClientState.MOTORS_STOPPED
