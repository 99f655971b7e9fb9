"""``marmctl monitor`` as an observer next to a controller, against an in-process
simulated MARM: frames change while a wrist joint moves, an injected encoder fault is
highlighted, and the controller never notices the observer."""

from __future__ import annotations

import json
import math
import re
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from cli_fixtures import in_process_server, ready_port, run_cli
from rich.console import Console

from marmctl import BrakeStatus, ClientState, ControlMode, MarmClient, Rate, RefFlag
from marmctl.cli.monitor import render_frame
from marmctl.control.telemetry import MonitorFeed, Snapshot
from marmctl.protocol.messages import FaultBits, MessageType, Role, SafetyCause, SafetyEvent
from marmctl.protocol.states import ServerState

pytestmark = pytest.mark.timeout(90)

JOINT = 16  # the wrist of arm 1
FAULTY = 26  # a drive the controller did not start
AMPLITUDE_RAD = 0.15
DRIVES = sorted(a * 10 + j for a in (1, 2, 3) for j in range(1, 7))


def wait_for(cond: Callable[[], bool], timeout_s: float = 5.0) -> None:
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            raise AssertionError("condition not met in time")
        time.sleep(0.01)


def row(snap: Snapshot, motor_id: int) -> Any:
    assert snap.motors is not None
    rows = snap.motors.records[snap.motors.records["motor_id"] == motor_id]
    assert len(rows) == 1
    return rows[0]


def text_of(snap: Snapshot) -> str:
    console = Console(record=True, width=220, color_system="truecolor", force_terminal=True)
    console.print(render_frame(snap))
    return console.export_text(styles=True)


@pytest.fixture(scope="module")
def sim_server() -> Iterator[Any]:
    with in_process_server() as srv:
        yield srv


class Mover:
    """A controller moving JOINT on a sine in a thread."""

    def __init__(self, port: int) -> None:
        self.client = MarmClient("127.0.0.1", port, client_name="pytest controller")
        self.stop = threading.Event()
        self.error: BaseException | None = None
        self.states: set[ClientState] = set()
        #: every SAFETY_EVENT, in order (``last_safety_event`` keeps only the last)
        self.safety: list[SafetyEvent] = []
        c = self.client
        c.register_handler(MessageType.SAFETY_EVENT, lambda ev: self.safety.append(ev.event))
        c.connect()
        c.retrieve_slave_info()
        wait_for(lambda: c.motor(JOINT) is not None)
        c.start_motors({JOINT: ControlMode.POSITION})
        c.release_brakes([JOINT])
        wait_for(lambda: (s := c.motor(JOINT)) is not None
                 and s.brake_status == BrakeStatus.RELEASED)
        start = c.motor(JOINT)
        assert start is not None
        self.q0 = start.link_position_rad
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        c = self.client
        rate = Rate(c.period_s)
        t0 = time.monotonic()
        try:
            while not self.stop.is_set():
                t = time.monotonic() - t0
                c.feed_motors({JOINT: self.q0 + AMPLITUDE_RAD * math.sin(2 * math.pi * t)})
                self.states.add(c.state)
                rate.sleep()
            c.feed_motors({JOINT: self.q0}, RefFlag.LAST_REF)
        except BaseException as exc:
            self.error = exc

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.client.stop_client()  # the server stops the motor safely


def test_monitor_follows_a_moving_joint_and_highlights_a_fault(sim_server: Any) -> None:
    port = ready_port(sim_server)
    mover = Mover(port)
    observer = MarmClient("127.0.0.1", port, role="observer", client_name="pytest monitor")
    try:
        assert observer.connect().role == Role.OBSERVER
        session = sim_server.session
        assert session.controller is not None and len(session.observers) == 1
        feed = MonitorFeed(observer)
        wait_for(lambda: feed.snapshot().motors is not None
                 and (st := feed.snapshot().status) is not None
                 and st.state == ServerState.MOTORS_CONTROLLED)
        assert feed.ping() is not None

        first = feed.snapshot()
        time.sleep(0.3)
        wait_for(lambda: feed.snapshot().ref_rate_hz is not None)
        second = feed.snapshot()
        p1 = float(row(first, JOINT)["link_position_rad"])
        p2 = float(row(second, JOINT)["link_position_rad"])
        assert abs(p2 - p1) > 1e-3, (p1, p2)
        assert second.motors is not None and first.motors is not None
        assert second.motors.cycle > first.motors.cycle
        t1, t2 = text_of(first), text_of(second)
        assert f"{p1:+.4f}" in t1 and f"{p2:+.4f}" in t2
        assert "MOTORS_CONTROLLED" in t2 and "OPERATION_ENABLED" in t2
        assert "rtt" in t2 and "missing cycles" in t2 and "rolling mean" in t2
        assert second.ref_rate_hz is not None and second.ref_rate_hz > 50

        # the CLI frame, as a script sees it
        r = run_cli(port, "monitor", "--once")
        assert r.code == 0, r.err
        assert "MOTORS_CONTROLLED" in r.out and "arm" not in r.err
        assert re.search(rf"\b{JOINT}\b", r.out)
        r = run_cli(port, "monitor", "--duration", "0.6")  # the live view ends by itself
        assert r.code == 0, r.err
        assert "MOTORS_CONTROLLED" in r.out
        r = run_cli(port, "--json", "monitor", "--once")
        assert r.code == 0, r.err
        doc = r.json()
        assert doc["server"]["state"] == "MOTORS_CONTROLLED"
        assert any(m["motor_id"] == JOINT for m in doc["motors"])

        # the controller never noticed the observers
        assert mover.error is None
        assert mover.states == {ClientState.MOTORS_CONTROLLED}
        assert mover.client.last_safety_event is None
        assert session.state == ServerState.MOTORS_CONTROLLED
        mover.stop.set()
        mover.thread.join(5)
        assert mover.error is None

        sim_server.emulator.faults.encoder_fault(FAULTY)
        try:
            wait_for(lambda: int(row(feed.snapshot(), FAULTY)["fault_bits"])
                     & FaultBits.LINK_ENCODER != 0)
            faulty = text_of(feed.snapshot())
        finally:
            sim_server.emulator.faults.encoder_fault(FAULTY, active=False)
        line = next(ln for ln in faulty.splitlines() if "LINK_ENCODER" in ln)
        # highlighted: a red background right before the fault text
        assert re.search(r"\x1b\[[0-9;]*41m0x[0-9A-F]{4} [A-Z_|]*LINK_ENCODER", line), line
        # the controller is stopped by the fault's EMCY (the server's safety), not by
        # the observer
        wait_for(lambda: any(e.cause == SafetyCause.EMCY for e in mover.safety))
        # the first event that stopped anything: the mover's LAST_REF, just sent, can
        # reach the realtime core (once per cycle) after the fault's trip, and is
        # refused then (REF_REJECTED, the last event)
        ev = next(e for e in mover.safety if e.cause != SafetyCause.REF_REJECTED)
        assert ev.cause == SafetyCause.EMCY and ev.node_id == FAULTY, mover.safety
        feed.close()
    finally:
        observer.stop_client()
        mover.close()
    assert mover.error is None
    wait_for(lambda: sim_server.session.observers == ())


def test_an_observer_monitors_and_records_an_idle_robot(sim_server: Any,
                                                        tmp_path: Path) -> None:
    """Nobody controls the robot, nobody described the slaves: the observer still gets
    the motor telemetry (at the idle rate) and stays an observer."""
    from mcap.reader import make_reader

    port = ready_port(sim_server)
    session = sim_server.session
    assert session.state == ServerState.IDLE and session.controller is None

    r = run_cli(port, "--json", "monitor", "--once")
    assert r.code == 0, r.err
    assert "no telemetry" not in r.err
    doc = r.json()
    assert doc["server"]["state"] == "IDLE"
    assert sorted(m["motor_id"] for m in doc["motors"]) == DRIVES

    out = tmp_path / "idle.mcap"
    r = run_cli(port, "record", "-o", str(out), "--duration", "1.5")
    assert r.code == 0, r.err
    assert "no telemetry" not in r.err
    assert session.controller is None  # the recorder never took control
    cycles: list[int] = []
    with out.open("rb") as f:
        for _schema, _channel, message in make_reader(f).iter_messages(
                topics=["/marm/motor_status"]):
            sample = json.loads(message.data)
            assert sorted(sample["motor_id"]) == DRIVES  # one column entry per motor
            assert all(isinstance(q, (int, float)) for q in sample["link_position_rad"])
            cycles.append(int(sample["cycle"]))
    # the idle rate (one cycle's telemetry every 20 ms at most): ~75 in 1.5 s
    assert len(cycles) >= 15, len(cycles)
    assert cycles == sorted(cycles) and len(set(cycles)) == len(cycles)
    assert session.state == ServerState.IDLE
