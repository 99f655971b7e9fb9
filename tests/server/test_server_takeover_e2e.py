"""TAKEOVER against the real server (``MarmServer(sim=True)``, the emulated MARM
embedded) over UDP: refused while the motors run, granted once they are stopped, the
previous controller told, the robot state and the drives untouched, every takeover
logged."""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from typing import Any

import pytest
from serverkit import IDS, POSITION_GAINS, Driver

from marmctl.config import load_robot_config
from marmctl.errors import CommandRejected
from marmctl.protocol import messages as m
from marmctl.protocol.messages import ControlMode, SafetyCause, Status
from marmctl.protocol.session import ControlLost, SafetyEventReceived
from marmctl.protocol.states import ClientState, ServerState
from marmctl.server.core import MarmServer

ARM1 = IDS[:6]
START = m.StartMotors(tuple(m.MotorStart(i, ControlMode.POSITION, POSITION_GAINS)
                            for i in ARM1))


@pytest.fixture
def server() -> Iterator[MarmServer]:
    srv = MarmServer(load_robot_config(), sim=True, port=0, switch_interval_s=0.0005,
                     comm_break_threshold_s=0.05)
    with srv:
        yield srv


def takeover(d: Driver, period_s: float) -> Any:
    with d.cond:
        sent = d.session.takeover(period_s, time.monotonic())
        d.sock.sendto(sent.data, d.address)
    return d.wait(sent.seq)


def drive_states(srv: MarmServer) -> set[str]:
    return {srv.emulator.nodes[n].device.state.name for n in ARM1}


def test_takeover_on_the_real_server(server: MarmServer,
                                     caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING, logger="marmctl.server")
    alpha = Driver(server.address, name="alpha")
    beta = Driver(server.address, name="beta")
    try:
        alpha.connect(0.004)
        alpha.call(m.GetSlavesDescription())
        alpha.call(START)
        assert drive_states(server) == {"OPERATION_ENABLED"}

        refused = takeover(beta, 0.003)
        assert isinstance(refused.error, CommandRejected)
        assert refused.error.status == Status.WRONG_STATE
        assert "'alpha'" in refused.error.reason and "MOTORS_STARTED" in refused.error.reason
        assert server.session.controller == alpha.sock.getsockname()
        assert drive_states(server) == {"OPERATION_ENABLED"}  # untouched
        assert alpha.call(m.Ping()).ok
        assert any("TAKEOVER by 'beta'" in r.message and "refused" in r.message
                   for r in caplog.records)

        alpha.call(m.StopMotors())
        granted = takeover(beta, 0.003)
        assert granted.reply.ok and isinstance(granted.reply.data, m.ConnectReply)
        assert granted.reply.state == ServerState.MOTORS_STOPPED  # the state is kept
        assert server.session.controller == beta.sock.getsockname()
        assert any("TAKEOVER: 'beta'" in r.message and "takes control from 'alpha'"
                   in r.message for r in caplog.records)
        # the previous controller is told (SAFETY_EVENT) and its client session ends
        alpha.wait_for(lambda: alpha.session.state == ClientState.IDLE, 2.0, "alpha IDLE")
        assert any(ev.cause == SafetyCause.CONTROL_TAKEN_OVER for _, ev in alpha.got.safety)
        # the cyclic loop runs at the new controller's period
        deadline = time.monotonic() + 3.0
        while server.cyclic is not None and abs(server.cyclic.period_s - 0.003) > 1e-9:
            assert time.monotonic() < deadline, server.cyclic.period_s
            time.sleep(0.02)
        # and stays there once the worker is done (the old session's end queued the idle
        # period after the TAKEOVER's own, which set the cyclic loop to 100 Hz)
        assert server.core is not None  # the realtime half in this process
        while server.core._jobs_running:
            assert time.monotonic() < deadline, "the worker is still busy"
            time.sleep(0.01)
        assert server.cyclic is not None and server.cyclic.period_s == 0.003
        # the new controller follows the state and commands the robot
        beta.wait_for(lambda: beta.session.state == ClientState.MOTORS_STOPPED, 2.0,
                      "beta in MOTORS_STOPPED")
        beta.call(START)
        assert drive_states(server) == {"OPERATION_ENABLED"}
        beta.call(m.StopMotors())
        beta.call(m.Disconnect())
        assert server.session.state == ServerState.IDLE
    finally:
        alpha.close()
        beta.close()


def test_takeover_refused_when_the_server_forbids_it(server: MarmServer) -> None:
    server.session.allow_takeover = False  # marmctl server --no-takeover
    alpha = Driver(server.address, name="alpha")
    beta = Driver(server.address, name="beta")
    try:
        alpha.connect(0.004)
        res = takeover(beta, 0.004)
        assert isinstance(res.error, CommandRejected)
        assert res.error.status == Status.NOT_ALLOWED
        assert server.session.controller == alpha.sock.getsockname()
    finally:
        alpha.close()
        beta.close()


def test_control_lost_event_reaches_the_previous_client_session(server: MarmServer) -> None:
    """The sans-IO client turns the notice into ControlLost (the Driver keeps raw events:
    check it through a ClientSession fed by the real server's datagrams)."""
    alpha = Driver(server.address, name="alpha")
    beta = Driver(server.address, name="beta")
    try:
        alpha.connect(0.004)
        sid = alpha.session.session_id
        events: list[Any] = []
        original = alpha.session.receive

        def spy(data: bytes, now: float) -> list[Any]:
            out = original(data, now)
            events.extend(out)
            return out

        alpha.session.receive = spy  # type: ignore[method-assign]
        assert takeover(beta, 0.004).reply.ok
        alpha.wait_for(lambda: any(isinstance(e, ControlLost) for e in events), 2.0,
                       "ControlLost")
        notice = next(e for e in events if isinstance(e, SafetyEventReceived))
        assert notice.event.state == ServerState.CONNECTED
        assert "control taken over by 'beta'" in notice.event.detail
        assert alpha.session.session_id == 0 and sid != beta.session.session_id
    finally:
        alpha.close()
        beta.close()
