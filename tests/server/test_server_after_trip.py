"""After a safety stop: the server keeps the event for GET_SERVER_STATUS, and a controller
that stays silent (a killed client) loses its session within
``safety.client_silence_after_trip_ms`` (3 s), not the idle 30 s."""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest
from serverkit import Driver, hold

from marmctl.config import load_robot_config
from marmctl.protocol import messages as m
from marmctl.protocol.messages import ControlMode, SafetyAction, SafetyCause
from marmctl.protocol.states import ServerState
from marmctl.server.core import MarmServer
from marmctl.testing import wait_until

pytestmark = pytest.mark.timeout(90)

PERIOD = 0.004
NODE = 16
GAINS = (200.0, 0.0, 10.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def server() -> Iterator[MarmServer]:
    config = load_robot_config()
    # a threshold a loaded machine cannot trip by accident: the break here is on purpose
    with MarmServer(config, sim=True, port=0, switch_interval_s=0.0005,
                    comm_break_threshold_s=0.1) as srv:
        yield srv


def _comm_break(d: Driver) -> m.SafetyEvent:
    """Connect, start NODE, stream references for a moment, then go silent."""
    d.connect(PERIOD)
    d.call(m.GetSlavesDescription())
    d.call(m.StartMotors((m.MotorStart(NODE, ControlMode.POSITION, GAINS),)))
    q0 = {NODE: d.positions()[NODE]}
    d.stream(PERIOD, 0.2, hold(q0), {NODE: ControlMode.POSITION}, {NODE: GAINS})
    return d.wait_safety(SafetyCause.COMM_BREAK, timeout_s=5.0)


def test_a_silent_controller_loses_control_seconds_after_a_safety_stop(
        server: MarmServer) -> None:
    assert server.client_silence_after_trip_s == 3.0  # configs/marm.yaml
    assert server.idle_timeout_s == 30.0
    d = Driver(server.address, name="killed")
    try:
        ev = _comm_break(d)
        assert ev.action == SafetyAction.RECOVERY
        tripped = time.monotonic()
        assert server.session.state == ServerState.MOTORS_STOPPED
        # the driver sends nothing more (no keep-alive): dropped after ~3 s, not 30 s
        wait_until(lambda: server.session.controller is None, 6.0, "the silent controller "
              "dropped")
        assert time.monotonic() - tripped >= 2.5  # the limit, not an immediate drop
    finally:
        d.close()
    other = Driver(server.address, name="next")
    try:
        assert other.connect(PERIOD).ok
        other.call(m.Disconnect())
    finally:
        other.close()


def test_get_server_status_reports_the_last_safety_events(server: MarmServer) -> None:
    wait_until(lambda: server.session.controller is None, 10.0, "no controller")
    d = Driver(server.address, name="tripping")
    try:
        _comm_break(d)
        asked = time.monotonic()
        status = d.call(m.GetServerStatus()).data
        d.call(m.Disconnect())
    finally:
        d.close()
    assert isinstance(status, m.ServerStatus)
    last = status.recent_safety_events[-1]
    assert last.event.cause == SafetyCause.COMM_BREAK
    assert last.event.action == SafetyAction.RECOVERY
    assert "communication break" in last.event.detail
    assert 0.0 <= last.age_s < time.monotonic() - asked + 5.0
    # the periodic status stays small: no history in it
    assert d.got.statuses and all(not s.recent_safety_events for _, s in d.got.statuses)


def test_a_started_drive_that_disables_itself_is_a_safety_stop(server: MarmServer) -> None:
    """A drive that leaves OPERATION ENABLED on its own (its 0x6007 quick stop) while the
    motors run: the next RELEASE_BRAKES would time out with every brake engaged, and its
    references would do nothing. The server stops the motors and says which drive; a
    stop the server commands itself is no such event."""
    wait_until(lambda: server.session.controller is None, 10.0, "no controller")
    ids = (NODE - 1, NODE)
    d = Driver(server.address, name="disabled")
    try:
        d.connect(PERIOD)
        d.call(m.GetSlavesDescription())
        starts = tuple(m.MotorStart(n, ControlMode.POSITION, GAINS) for n in ids)
        modes = dict.fromkeys(ids, ControlMode.POSITION)
        gains = dict.fromkeys(ids, GAINS)
        # a commanded stop: the drives leave OPERATION ENABLED, nothing to report
        d.call(m.StartMotors(starts))
        q0 = {n: d.positions()[n] for n in ids}
        d.stream(PERIOD, 0.2, hold(q0), modes, gains, last=True)
        assert d.call(m.StopMotors(())).ok
        time.sleep(0.1)
        assert not d.got.safety
        # the drive's own quick stop
        d.call(m.StartMotors(starts))
        d.stream(PERIOD, 0.2, hold(q0), modes, gains)
        assert not d.got.safety
        server.emulator.faults.abort_connection(NODE)
        d.stream(PERIOD, 0.3, hold(q0), modes, gains, stop=lambda: bool(d.got.safety))
        ev = d.wait_safety(SafetyCause.DRIVE_DISABLED, timeout_s=2.0)
        assert ev.action == SafetyAction.RECOVERY
        assert ev.node_id == NODE
        assert f"{NODE} quick stop active" in ev.detail, ev.detail
        assert ev.figures["drives_disabled"] == 1.0
        wait_until(lambda: server.session.state == ServerState.MOTORS_STOPPED, 2.0,
                   "MOTORS_STOPPED")
        time.sleep(0.1)
        # one event: the references the stream sent until it heard it were refused
        causes = [e.cause for _, e in d.got.safety if e.cause != SafetyCause.REF_REJECTED]
        assert causes == [SafetyCause.DRIVE_DISABLED]
        d.call(m.Disconnect())
    finally:
        d.close()
