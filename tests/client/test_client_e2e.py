"""The paper's figure 6 through MarmClient only, against the real server on the emulated
MARM (``MarmServer(sim=True)``) over UDP on 127.0.0.1.

The server runs as ``marmctl server --sim`` does, its realtime half (cyclic loop and
physics) in a process of its own: in one process with the client, a slower hour of this
machine starved the client's loop (a rolling mean of 4.75 ms at a 3 ms period). It runs
with the CLI's short GIL switch interval and a comm-break threshold of 50 ms instead of
10 ms, and the period is 3 ms (in the paper's 2.0-4.44 ms band, with room
below the 4.44 ms limit of the rolling mean), so that the scheduling hiccups of this
shared process on a loaded test machine do not stop the robot; commands wait 3 s per
attempt instead of 1 s (describing 18 drives is many SDO reads, slow on a loaded
machine). The safety thresholds and the paper's timings are the server's and the unit
tests' business; here the client's figure-6 sequence is under test.
"""

from __future__ import annotations

import importlib.util
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from marmctl import (
    BrakeStatus,
    ClientState,
    ControlMode,
    MarmClient,
    MessageType,
    Rate,
    RefFlag,
    ServerState,
)
from marmctl.chaos.proxy import ChaosProxy
from marmctl.config import load_robot_config
from marmctl.control.realtime import realtime_scope
from marmctl.errors import MarmError
from marmctl.protocol.messages import Cia402State, DeviceClass, SafetyCause, SdoKey
from marmctl.protocol.session import StateChanged
from marmctl.testing import retry_while_stalled

pytestmark = pytest.mark.timeout(30)

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "configs" / "marm.yaml"
JOINT = 16  # the wrist of arm 1
DELTA_RAD = 0.2
MOVE_S = 1.0
TOLERANCE_RAD = 0.01
PERIOD_S = 0.003
TIMEOUT_S = 3.0

core = pytest.importorskip("marmctl.server.core")


@pytest.fixture(scope="module")
def server() -> Iterator[Any]:
    """One simulated robot for the module (each test connects and disconnects)."""
    config = load_robot_config(CONFIG)
    srv = core.MarmServer(config, sim=True, port=0, switch_interval_s=0.0005,
                          comm_break_threshold_s=0.05, realtime_half="process")
    with srv:
        yield srv


@pytest.fixture(autouse=True)
def idle_server(server: Any) -> Iterator[None]:
    """Every test starts and ends with the server idle (no controller)."""
    wait_for(lambda: server.session.state == ServerState.IDLE)
    yield
    wait_for(lambda: server.session.state == ServerState.IDLE)


def wait_for(cond: Callable[[], bool], timeout_s: float = 5.0) -> None:
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            raise AssertionError("condition not met in time")
        time.sleep(0.005)


def min_jerk(u: float) -> float:
    u = min(max(u, 0.0), 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


def test_figure_6_sequence_through_marm_client(server: Any) -> None:
    # its own Rate loop at 3 ms in this process: see test_the_example_program_runs
    retry_while_stalled(lambda: figure_6_sequence(server))


def figure_6_sequence(server: Any) -> None:
    wait_for(lambda: server.session.state == ServerState.IDLE)  # after an attempt too
    address = server.address
    safety_before = len(server.safety_events)
    states: list[tuple[ClientState, ClientState]] = []
    motor_messages = [0]
    # as a user's control loop runs: SCHED_FIFO for it and the client's receive thread
    with realtime_scope(), \
            MarmClient(*address, client_name="pytest-e2e", timeout_s=TIMEOUT_S) as client:
        client.register_handler(StateChanged, lambda ev: states.append((ev.old, ev.new)))
        client.register_handler(MessageType.MOTOR_STATUS, lambda ev: motor_messages.
                                __setitem__(0, motor_messages[0] + 1))
        client.set_period(PERIOD_S)
        info = client.connect()
        assert info.period_s == pytest.approx(PERIOD_S)
        assert client.state == ClientState.CONNECTED

        desc = client.retrieve_slave_info()
        drives = [s.node_id for s in desc.slaves if s.device_class == DeviceClass.DRIVE]
        assert drives == [11, 12, 13, 14, 15, 16, 21, 22, 23, 24, 25, 26,
                          31, 32, 33, 34, 35, 36]
        assert client.state == ClientState.SLAVES_DESCRIBED
        wait_for(lambda: client.motor(JOINT) is not None)  # telemetry flows

        client.start_motors({JOINT: ControlMode.POSITION})
        assert client.state == ClientState.MOTORS_STARTED
        client.release_brakes([JOINT])
        wait_for(lambda: (s := client.motor(JOINT)) is not None
                 and s.brake_status == BrakeStatus.RELEASED
                 and s.cia402_state == Cia402State.OPERATION_ENABLED)

        start = client.motor(JOINT)
        assert start is not None
        q0 = start.link_position_rad
        target = q0 + DELTA_RAD
        rate = Rate(client.period_s)
        t0 = time.monotonic()
        reached = False
        while time.monotonic() - t0 < MOVE_S + 4.0:
            t = time.monotonic() - t0
            client.feed_motors({JOINT: q0 + DELTA_RAD * min_jerk(t / MOVE_S)})
            assert client.state == ClientState.MOTORS_CONTROLLED
            now = client.motor(JOINT)
            assert now is not None
            if t >= MOVE_S and abs(now.link_position_rad - target) <= TOLERANCE_RAD:
                reached = True
                break
            rate.sleep()
        assert reached, f"joint {JOINT} at {client.motor(JOINT)}, target {target}"
        client.feed_motors({JOINT: target}, RefFlag.LAST_REF)
        assert client.state == ClientState.MOTORS_STARTED

        client.engage_brakes([JOINT])
        wait_for(lambda: (s := client.motor(JOINT)) is not None
                 and s.brake_status == BrakeStatus.ENGAGED)
        client.stop_motors()
        assert client.state == ClientState.MOTORS_STOPPED
        wait_for(lambda: (s := client.server_status()) is not None
                 and s.state == ServerState.MOTORS_STOPPED)
        status = client.get_server_status()
        assert status.refs_received >= MOVE_S / PERIOD_S * 0.8
        assert status.rate_violations == 0 and status.comm_breaks == 0
    assert client.state == ClientState.IDLE and not client.running
    wait_for(lambda: server.session.state == ServerState.IDLE)
    assert server.safety_events[safety_before:] == []
    assert states == [
        (ClientState.IDLE, ClientState.CONNECTED),
        (ClientState.CONNECTED, ClientState.SLAVES_DESCRIBED),
        (ClientState.SLAVES_DESCRIBED, ClientState.MOTORS_STARTED),
        (ClientState.MOTORS_STARTED, ClientState.MOTORS_CONTROLLED),
        (ClientState.MOTORS_CONTROLLED, ClientState.MOTORS_STARTED),
        (ClientState.MOTORS_STARTED, ClientState.MOTORS_STOPPED),
        (ClientState.MOTORS_STOPPED, ClientState.IDLE),
    ]
    assert motor_messages[0] > 100


def test_leaving_the_with_block_while_motors_run_stops_them_safely(server: Any) -> None:
    address = server.address
    with MarmClient(*address, period_s=PERIOD_S, timeout_s=TIMEOUT_S) as client:
        client.connect()
        client.retrieve_slave_info()
        client.start_motors({JOINT: ControlMode.POSITION})
        client.release_brakes([JOINT])
        q = client.motor(JOINT)
        assert q is not None
        rate = Rate(client.period_s)
        for _ in range(50):
            client.feed_motors({JOINT: q.link_position_rad})
            rate.sleep()
        assert client.state == ClientState.MOTORS_CONTROLLED
    # DISCONNECT while Motors Controlled: the server stops the motors first
    wait_for(lambda: server.session.state == ServerState.IDLE)
    with MarmClient(*address, timeout_s=TIMEOUT_S) as client:
        client.connect()
        client.retrieve_slave_info()
        wait_for(lambda: (s := client.motor(JOINT)) is not None
                 and s.brake_status == BrakeStatus.ENGAGED
                 and s.cia402_state != Cia402State.OPERATION_ENABLED)


def test_keepalive_keeps_the_session_while_the_application_pauses(server: Any) -> None:
    address = server.address
    safety_before = len(server.safety_events)
    with MarmClient(*address, timeout_s=TIMEOUT_S) as client:
        client.connect()
        client.retrieve_slave_info()
        client.start_motors({JOINT: ControlMode.POSITION})
        time.sleep(1.5)  # longer than the server's client_silence_s (1 s)
        assert client.state == ClientState.MOTORS_STARTED and client.alive
        assert server.safety_events[safety_before:] == []
        assert client.rtt_s is not None
        client.stop_motors()


@pytest.mark.parametrize("keepalive_s", [0.25, None], ids=["keep-alive", "silent"])
def test_a_lost_start_ack_costs_the_motors_only_without_keep_alive(
        server: Any, keepalive_s: float | None) -> None:
    # The START_MOTORS ACK is lost on the way back; the client retries after its
    # per-attempt wait (3 s + 1 s for the motor), past the server's 1 s client-silence
    # limit. Its keep-alive PINGs (sent while it waits) keep the motors and the session;
    # without them the server stops the motors and drops the silent controller.
    safety_before = len(server.safety_events)
    with ChaosProxy(server.address) as proxy, MarmClient(
            *proxy.address, timeout_s=TIMEOUT_S, keepalive_s=keepalive_s) as client:
        client.connect()
        client.retrieve_slave_info()
        proxy.outage(0.5, "down")  # the ACK of a one-motor start comes well within it
        t0 = time.monotonic()
        try:
            client.start_motors({JOINT: ControlMode.POSITION})
        except MarmError:  # silent: the ACK may come from the closed session's cache
            assert keepalive_s is None
        assert time.monotonic() - t0 > TIMEOUT_S  # it was answered by the retry
        events = server.safety_events[safety_before:]
        if keepalive_s is not None:
            assert events == [] and client.state == ClientState.MOTORS_STARTED
            assert server.session.state == ServerState.MOTORS_STARTED
            client.stop_motors()
        else:
            assert [e.cause for e in events] == [SafetyCause.COMM_BREAK], events
            assert "client silent" in events[0].detail
            assert server.session.controller is None


def test_the_example_program_runs(server: Any) -> None:
    spec = importlib.util.spec_from_file_location("figure6", ROOT / "examples" / "figure6.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    host, port = server.address

    def run() -> None:
        wait_for(lambda: server.session.state == ServerState.IDLE)  # after an attempt too
        assert module.main(["--host", host, "--port", str(port), "--period-ms", "3",
                            "--timeout-ms", str(TIMEOUT_S * 1000),
                            "--joint", "26",
                            "--delta", "-0.15", "--duration", "0.8"]) == 0

    # its own Rate loop in this process: a machine that holds it up out of the band
    # (CI: a rolling mean of 5.84 ms at 3 ms) is rightly stopped, and that is no verdict
    retry_while_stalled(run)


def test_the_client_refuses_motion_past_a_limit_before_sending(server: Any) -> None:
    """Issue 14.1/14.3: MarmClient checks every start, gains and reference with its
    motion limits (URDF, EDS 0x2002): nothing past a limit reaches the server."""
    from marmctl.errors import MotionRefused

    with MarmClient(*server.address, client_name="pytest-limits",
                    timeout_s=TIMEOUT_S) as client:
        client.connect(PERIOD_S)
        client.retrieve_slave_info()
        wait_for(lambda: client.motor(JOINT) is not None)
        with pytest.raises(MotionRefused, match=rf"start_motors: joint {JOINT}: position "
                                                r"gain Kp = -50 is below 0"):
            client.start_motors({JOINT: (ControlMode.POSITION, (-50, 0, 10, 0, 0))})
        assert client.state == ClientState.SLAVES_DESCRIBED
        assert server.session.state == ServerState.SLAVES_DESCRIBED  # nothing was sent
        client.start_motors({JOINT: ControlMode.POSITION})
        time.sleep(0.05)
        def applied() -> float:  # the position reference the drive applies, 0x2009:1
            return float(client.sdo_read_many(
                [SdoKey(JOINT, "reference_feedback.position_ref_rad")])[0].value)

        held = applied()
        with pytest.raises(MotionRefused, match=rf"target \+9\.0000 rad of joint {JOINT} "
                                                r"is outside its limits"):
            client.feed_motors({JOINT: 9.0})
        with pytest.raises(MotionRefused, match=r"position gain Kd = -10"):
            client.set_gains({JOINT: (200, 0, -10, 0, 0)})
        assert client.state == ClientState.MOTORS_STARTED
        assert server.session.state == ServerState.MOTORS_STARTED  # no reference arrived
        time.sleep(0.05)
        assert applied() == pytest.approx(held, abs=1e-6)
        kd = client.sdo_read_many([SdoKey(JOINT, "gains.gain_3")])[0].value
        assert float(kd) == pytest.approx(10.0)
        client.stop_motors()
