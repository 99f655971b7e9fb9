"""Partial hardware in the loop: the robot's nodes emulated by two processes on one bus.

``python -m slave_emulators --nodes 11-16`` hosts the marmsim hub and emulates arm 1's
drives; a second one joins that hub with ``--bus marmsim:HOST:PORT`` and emulates every
other node, as ``marmctl sim --bus socketcan:can0 --nodes ...`` would beside a real arm.
One ``marmctl server`` drives them as one robot: it must find every node, move every arm
and stop everything when either process reports a fault.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from serverkit import IDS, POSITION_GAINS, min_jerk, realtime, server_process

from marmctl.errors import SafetyStop
from marmctl.protocol import messages as m
from marmctl.protocol.messages import BrakeStatus, ControlMode, RefFlag, SafetyCause
from marmctl.protocol.states import ServerState
from marmctl.sim_process import SimProcess, SimulatorError

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "marm.yaml"
ARM1 = (11, 12, 13, 14, 15, 16)
THE_REST = (17, 21, 22, 23, 24, 25, 26, 27, 31, 32, 33, 34, 35, 36, 37, 40, 41)
PERIOD = 0.004
THRESHOLD = 0.010
#: one joint of each arm moves (joint 1: about the vertical, no gravity load)
DELTA = {11: 0.2, 21: -0.2, 31: 0.15}


def wait_until(predicate: Callable[[], Any], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


@pytest.fixture(scope="module")
def two_simulators() -> Iterator[tuple[SimProcess, SimProcess]]:
    with SimProcess(CONFIG, nodes=ARM1, startup_timeout_s=60.0) as arm1, \
            SimProcess(CONFIG, bus=arm1.bus_spec, nodes=THE_REST,
                       startup_timeout_s=60.0) as rest:
        assert rest.bus_spec == arm1.bus_spec  # the second one joined the first's hub
        yield arm1, rest


def test_a_process_emulates_only_its_nodes(two_simulators: tuple[SimProcess, SimProcess]
                                           ) -> None:
    arm1, rest = two_simulators
    # a node the other process emulates is not this one's: the fault is refused
    assert arm1.inject("drop_node 11") == "ok drop_node 11"
    assert arm1.inject("restore_node 11") == "ok restore_node 11"
    with pytest.raises(SimulatorError, match="no node 21"):
        arm1.inject("drop_node 21")
    with pytest.raises(SimulatorError, match="no node 11"):
        rest.inject("drop_node 11")


def test_one_server_drives_the_robot_of_two_processes(
        two_simulators: tuple[SimProcess, SimProcess]) -> None:
    from marmctl.client import MarmClient, Rate

    arm1, rest = two_simulators
    safety: list[m.SafetyEvent] = []
    with server_process("--bus", arm1.bus_spec, sim=False) as (_proc, (host, port)), \
            realtime(), MarmClient(host, port, period_s=PERIOD,
                                   client_name="partial-hil") as client:
        client.register_handler(m.MessageType.SAFETY_EVENT,
                                lambda ev, *_: safety.append(ev.event))
        client.connect()
        desc = client.retrieve_slave_info()
        assert sorted(s.node_id for s in desc.slaves) == sorted(ARM1 + THE_REST)  # 23

        def on_all(obj: str, ids: tuple[int, ...] = IDS) -> dict[int, Any]:
            return {r.node_id: r.value
                    for r in client.sdo_read_many([m.SdoKey(i, obj) for i in ids])}

        def start() -> None:
            client.start_motors({i: (ControlMode.POSITION, POSITION_GAINS) for i in IDS})
            client.release_brakes()

        def move() -> dict[int, float] | None:
            """Every arm's joint 1 by DELTA; None when a stall of this process (a gap
            between our references beyond the comm-break allowance) stopped the robot."""
            status = client.motor_status()
            assert status is not None
            q0 = {int(r["motor_id"]): float(r["link_position_rad"]) for r in status.records}
            target = min_jerk(q0, DELTA, 1.0)
            rate = Rate(client.period_s)
            sent = [t0 := time.monotonic()]
            try:
                while (t := time.monotonic() - t0) < 1.3:
                    client.feed_motors(target(t))
                    sent.append(time.monotonic())
                    rate.sleep()
                client.feed_motors(target(1.3), RefFlag.LAST_REF)
            except SafetyStop:
                gap = max(b - a for a, b in itertools.pairwise([*sent, time.monotonic()]))
                # a comm break that saw a longer silence than we left, by more than a
                # period: the server's own receive path (its processes starved on this
                # 2-core machine) held our references up
                # (the handlers may hear of it a moment after feed_motors did; REF_REJECTED
                # events follow it)
                end = time.monotonic() + 1.0
                while time.monotonic() < end and not any(
                        e.cause == m.SafetyCause.COMM_BREAK for e in safety):
                    time.sleep(0.01)
                silence = max((e.figures.get("detected_after_s", e.figures.get("silence_s", 0.0))
                               for e in safety if e.cause == m.SafetyCause.COMM_BREAK),
                              default=0.0)
                if gap <= PERIOD + 0.9 * THRESHOLD and silence <= gap + PERIOD:
                    raise  # our stream was in time: the server had no reason to stop
                return None
            return q0

        start()
        wait_until(lambda: client.motor_status() is not None, 2.0, "telemetry")
        for _attempt in range(3):
            q0 = move()
            if q0 is not None:
                break
            safety.clear()  # this machine stalled us into a comm break: once more
            start()
        assert q0 is not None, "this process stalled on every attempt"
        wait_until(lambda: client.server_status().state == ServerState.MOTORS_STARTED, 1.0,
                   "MOTORS_STARTED after LAST_REF")
        q = on_all("measurements.link_position_rad", tuple(DELTA))
        for joint, dq in DELTA.items():  # each arm moved, whichever process emulates it
            assert q[joint] - q0[joint] == pytest.approx(dq, abs=0.05), (joint, q, q0)
        # nothing tripped; a NODE_LOST that stopped nothing, before any motor ran (every
        # heartbeat of both processes late at once after the connect: the master's own
        # process held up on this 2-core machine), is not about the motion
        before_motion = (ServerState.CONNECTED, ServerState.SLAVES_DESCRIBED)
        assert [e for e in safety if not (e.cause == SafetyCause.NODE_LOST and e.action ==
                                          m.SafetyAction.NONE and e.state in before_motion)
                ] == [], safety

        # a fault in either process stops the whole robot
        for sim, node in ((arm1, 12), (rest, 24)):
            safety.clear()
            sim.inject(f"emcy {node} 0x2310")
            wait_until(lambda: any(e.cause == SafetyCause.EMCY for e in safety), 3.0,
                       f"the EMCY of node {node}")
            event = next(e for e in safety if e.cause == SafetyCause.EMCY)
            assert event.node_id == node and event.action == m.SafetyAction.RECOVERY
            assert event.figures["motors_stopped"] == len(IDS)
            wait_until(lambda: client.server_status().state == ServerState.MOTORS_STOPPED,
                       2.0, "MOTORS_STOPPED")
            # the recovery: brakes engaged (40 ms simulated, then confirmed), not enabled
            wait_until(lambda: on_all("brake_status")
                       == dict.fromkeys(IDS, int(BrakeStatus.ENGAGED)), 2.0,
                       "every brake engaged")
            wait_until(lambda: all(w & 0x6F != 0x27 for w in on_all("Statusword").values()),
                       2.0, "no drive enabled")
            sim.inject("clear_all")
            if node == 12:
                start()  # the robot again, for the other process's fault
