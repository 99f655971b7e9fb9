"""Per-arm safety (``safety.scope: arm``) and the references of one SET_MOTOR_REFS on the
bus, end to end: MarmClient over UDP against ``MarmServer(sim=True)`` (the embedded
emulator), the bus checked with :class:`~marmctl.testing.BusRecorder` on the emulator's
marmlocal channel."""

from __future__ import annotations

import bisect
import contextlib
import dataclasses
import threading
import time
from collections.abc import Iterator

import can
import pytest
from serverkit import IDS, POSITION_GAINS, min_jerk, realtime, server_process

from marmctl.client import MarmClient, Rate
from marmctl.config import RobotConfig, SafetyScope, load_robot_config
from marmctl.errors import SafetyStop
from marmctl.protocol.messages import (
    MOTOR_REF_DTYPE,
    ControlMode,
    MessageType,
    RefFlag,
    SafetyAction,
    SafetyCause,
    SafetyEvent,
    SetMotorRefs,
    make_records,
)
from marmctl.protocol.states import ClientState, ServerState
from marmctl.server.core import MarmServer
from marmctl.server.robot import BRAKE_ENGAGE
from marmctl.testing import wait_until
from marmctl.testing.bus_recorder import BusRecorder

PERIOD = 0.003  # mid-band (2.0-4.44 ms): a loaded machine's jitter does not trip the rate
ARM1 = (11, 12, 13, 14, 15, 16)
ARM2 = (21, 22, 23, 24, 25, 26)
ARM3 = (31, 32, 33, 34, 35, 36)
RELEASED, ENGAGED = 1, 2


def _config(scope: SafetyScope) -> RobotConfig:
    config = load_robot_config()
    return dataclasses.replace(config, safety=dataclasses.replace(config.safety, scope=scope))


@dataclasses.dataclass
class Rig:
    server: MarmServer
    client: MarmClient
    recorder: BusRecorder
    safety: list[SafetyEvent]

    def ready(self) -> dict[int, float]:
        """Every drive started in position mode, brakes released: the measured positions."""
        client = self.client
        client.start_motors({i: (ControlMode.POSITION, POSITION_GAINS) for i in IDS})
        client.release_brakes()
        status = client.motor_status()
        assert status is not None
        return {int(r["motor_id"]): float(r["link_position_rad"]) for r in status.records}


@contextlib.contextmanager
def rig(scope: SafetyScope) -> Iterator[Rig]:
    # a generous comm-break threshold: this shared machine stalls a Python client for tens
    # of ms at times, and the comm break is not what these tests are about
    # no flight recorder: a stall's dump forks this process, and loads the next attempt
    server = MarmServer(_config(scope), sim=True, port=0, switch_interval_s=0.0005,
                        comm_break_threshold_s=0.1, flight_recorder_s=0).start()
    try:
        assert server.sim_channel is not None
        recorder = BusRecorder(can.Bus(interface="marmlocal", channel=server.sim_channel,
                                       fd=True), server.config)
        try:
            host, port = server.address
            with MarmClient(host, port, period_s=PERIOD, client_name="arm-scope") as client:
                safety: list[SafetyEvent] = []
                client.register_handler(MessageType.SAFETY_EVENT,
                                        lambda ev: safety.append(ev.event))
                client.connect()
                client.retrieve_slave_info()
                wait_until(lambda: client.motor_status() is not None, 2.0, "telemetry")
                yield Rig(server, client, recorder, safety)
        finally:
            recorder.close()
    finally:
        server.close()


def _drop_soon(server: MarmServer, node: int) -> threading.Thread:
    """Drop a node from another thread (the streaming loop must not wait for the emulator)."""
    thread = threading.Thread(target=server.emulator.faults.drop_node, args=(node,), daemon=True)
    thread.start()
    return thread


def _stall_trips(events: list[SafetyEvent]) -> list[SafetyEvent]:
    """The trips of a stall of this loaded machine (not what the test is about): a comm
    break, the rate out of band, or a node other than the dropped one "lost"."""
    return [e for e in events if (e.action == SafetyAction.RECOVERY and e.cause in (
        SafetyCause.COMM_BREAK, SafetyCause.RATE_DEGRADED)) or (
        e.cause == SafetyCause.NODE_LOST and e.node_id != 23)]


def _settle_attempt(r: Rig, since: int, dropped: bool) -> list[SafetyEvent]:
    """After an attempt: the server's safety events since index ``since``, once the
    NODE_LOST of node 23 was made (if it was dropped) and the server left
    MOTORS_CONTROLLED, and once the client heard each of them (a late event of this
    attempt must not land in the next)."""
    server, client = r.server, r.client

    def events() -> list[SafetyEvent]:
        return server.safety_events[since:]

    if dropped:
        wait_until(lambda: any(e.cause == SafetyCause.NODE_LOST and e.node_id == 23
                               for e in events()), 3.0, "the server's NODE_LOST of node 23")
    wait_until(lambda: getattr(client.server_status(), "state", None)
               in (ServerState.MOTORS_STARTED, ServerState.MOTORS_STOPPED), 2.0,
               "the server out of MOTORS_CONTROLLED")
    made = [(e.cause, e.action) for e in events() if e.cause != SafetyCause.REF_REJECTED]
    wait_until(lambda: all(m in {(e.cause, e.action) for e in r.safety} for m in made), 2.0,
               f"the client hearing {made}")
    return events()


def test_a_lost_drive_of_arm_2_stops_arm_2_while_arm_1_follows_its_references() -> None:
    with rig(SafetyScope.ARM) as r, realtime():
        client, server = r.client, r.server
        moved: dict[int, float] | None = None
        stalls: list[list[SafetyEvent]] = []
        for _attempt in range(5):  # a stall of this loaded machine (comm break, rate): again
            r.safety.clear()
            since = len(server.safety_events)
            q0 = r.ready()
            target = min_jerk(q0, {11: 0.3, 31: -0.2}, 1.2)
            state_after_stop: ClientState | None = None
            dropped_at = None
            rate = Rate(PERIOD)
            t0 = time.monotonic()
            with contextlib.suppress(SafetyStop):  # judged below from the server's events
                while (t := time.monotonic() - t0) < 1.6:
                    if t >= 0.3 and dropped_at is None:
                        dropped_at = time.time()
                        _drop_soon(server, 23)
                    q = target(t)  # every arm: the client leaves out the stopped one
                    client.feed_motors(q)
                    if client.arm_stops and state_after_stop is None:
                        state_after_stop = client.state
                    rate.sleep()
                q = target(1.6)
                client.feed_motors(q, RefFlag.LAST_REF)
            events = _settle_attempt(r, since, dropped_at is not None)
            # a trip that came after the last reference was sent counts as well
            stalled = _stall_trips(events)
            if not stalled:
                moved = q0
                break
            stalls.append(stalled)
            assert all(e.cause in (SafetyCause.NODE_LOST, SafetyCause.REF_REJECTED,
                                   SafetyCause.RATE_RECOVERED)
                       for e in events if e not in stalled), events
            server.emulator.faults.restore_node(23)
            wait_until(lambda: not server._lost, 3.0, "every node back")
            if any(e.action == SafetyAction.RECOVERY for e in stalled):
                wait_until(lambda: client.state == ClientState.MOTORS_STOPPED, 2.0,
                           "the client stopped by the stall's trip")
            else:  # only arms stopped: the others still run
                client.stop_motors()
        if moved is None:  # no verdict on the arm scope either way
            pytest.skip(f"this process stalled on every one of 5 attempts: {stalls}")
        assert dropped_at is not None

        # the client was told which arm stopped, and went on controlling the others
        lost = [e for e in r.safety if e.cause == SafetyCause.NODE_LOST]
        assert len(lost) == 1, r.safety
        ev = lost[0]
        assert (ev.action, ev.arm, ev.node_id) == (SafetyAction.ARM_STOPPED, 2, 23)
        assert ev.motor_ids == ARM2
        assert ev.state == ServerState.MOTORS_CONTROLLED
        assert state_after_stop == ClientState.MOTORS_CONTROLLED
        assert set(client.arm_stops) == {2}
        assert sorted(client.started_motors) == sorted(ARM1 + ARM3)
        wait_until(lambda: getattr(client.server_status(), "state", None)
                   == ServerState.MOTORS_STARTED, 1.0,
                   "MOTORS_STARTED after LAST_REF (not MOTORS_STOPPED)")

        # arm 1 (and 3) followed their references to the end
        status = client.motor_status()
        assert status is not None
        q = {int(x["motor_id"]): float(x["link_position_rad"]) for x in status.records}
        assert q[11] - moved[11] == pytest.approx(0.3, abs=0.05), (q[11], moved[11])
        assert q[31] - moved[31] == pytest.approx(-0.2, abs=0.05), (q[31], moved[31])

        # on the bus: arm 2's brakes commanded and engaged, arms 1 and 3 kept released
        rec = r.recorder
        arm2_alive = tuple(i for i in ARM2 if i != 23)
        assert rec.first_all(rec.rpdo_after(dropped_at), lambda f: f.brake == BRAKE_ENGAGE,
                             dropped_at, arm2_alive) is not None
        assert rec.wait_all("tpdo", lambda f: f.brake_status == ENGAGED, dropped_at, 2.0,
                            arm2_alive) is not None
        others = set(ARM1 + ARM3)
        after = [f for f in rec.tpdo_after(dropped_at) if f.node in others]
        assert after and all(f.brake_status == RELEASED for f in after), (
            [f for f in after if f.brake_status != RELEASED][:5], r.safety)
        assert all(f.control_mode == int(ControlMode.POSITION)
                   for f in rec.rpdo_after(dropped_at) if f.node in others)

        # the stopped arm's motors refuse references until the motors start again
        with pytest.raises(SafetyStop, match="arm 2"):
            client.feed_motors({21: moved[21]})
        # the server too (a client of its own): records of arm 2 are left out of a message
        # naming other arms (sent before the client heard of the stop), refused alone
        bridge = server.bridge
        assert bridge is not None

        def refs(ids: list[int]) -> SetMotorRefs:
            return SetMotorRefs(RefFlag.LAST_REF, make_records(
                MOTOR_REF_DTYPE, len(ids), motor_id=ids,
                control_mode=[int(ControlMode.POSITION)] * len(ids),
                position_ref_rad=[q[i] for i in ids]))

        refused = bridge.apply_references(refs([21]))
        assert refused is not None and "stopped by the safety stop of arm 2 (NODE_LOST" in refused
        assert bridge.apply_references(refs([11, 21])) is None
        server.emulator.faults.restore_node(23)
        wait_until(lambda: 23 not in server._lost, 3.0, "node 23 back")
        client.stop_motors()
        r.ready()
        assert client.arm_stops == {}
        assert sorted(client.started_motors) == sorted(IDS)


@pytest.mark.parametrize(("scope", "node"), [(SafetyScope.ROBOT, 23), (SafetyScope.ARM, 40)])
def test_robot_scope_or_a_base_node_stops_every_arm(scope: SafetyScope, node: int) -> None:
    with rig(scope) as r:
        r.ready()
        dropped_at = time.time()
        r.server.emulator.faults.drop_node(node)
        wait_until(lambda: any(e.cause == SafetyCause.NODE_LOST for e in r.safety), 3.0,
                   "NODE_LOST")
        ev = next(e for e in r.safety if e.cause == SafetyCause.NODE_LOST)
        assert (ev.action, ev.arm, ev.state) == (SafetyAction.RECOVERY, 0,
                                                 ServerState.MOTORS_STOPPED)
        assert ev.motor_ids == IDS
        alive = tuple(i for i in IDS if i != node)
        assert r.recorder.wait_all("tpdo", lambda f: f.brake_status == ENGAGED, dropped_at,
                                   2.0, alive) is not None
        with pytest.raises(SafetyStop):
            r.client.feed_motors({11: 0.0})
        r.server.emulator.faults.restore_node(node)


def test_the_18_references_of_one_message_go_out_between_the_same_two_syncs() -> None:
    """One SET_MOTOR_REFS of 18 distinct positions: every drive's RPDO carrying its new
    reference follows the same SYNC (they are applied at the same drive cycle)."""
    with rig(SafetyScope.ROBOT) as r:
        q0 = r.ready()
        new = {i: q0[i] + 0.001 * (k + 1) for k, i in enumerate(IDS)}
        rec = r.recorder
        for _ in range(5):  # five messages, each checked (LAST_REF: no comm-break watch)
            sent = time.time()
            r.client.feed_motors(new, RefFlag.LAST_REF)
            firsts: dict[int, float] = {}

            def arrived(want: dict[int, float] = new, after: float = sent,
                        out: dict[int, float] = firsts) -> bool:
                for f in rec.rpdo_after(after):
                    if f.node not in out and abs(f.position_ref - want[f.node]) < 1e-6:
                        out[f.node] = f.t
                return len(out) == len(IDS)

            wait_until(arrived, 1.0, "the new references on the bus")
            syncs = sorted(rec.syncs)
            cycles = {bisect.bisect_right(syncs, t) for t in firsts.values()}
            assert len(cycles) == 1, sorted(firsts.items(), key=lambda kv: kv[1])
            new = {i: q - 0.0005 for i, q in new.items()}


def test_marmctl_server_safety_scope_arm_stops_the_arm_of_an_injected_fault() -> None:
    """``marmctl server --sim --safety-scope arm``, the fault through INJECT_FAULT."""
    with server_process("--safety-scope", "arm") as (_proc, (host, port)), \
            MarmClient(host, port, period_s=PERIOD, client_name="scope-cli") as client:
        client.connect()
        client.retrieve_slave_info()
        client.start_motors({i: (ControlMode.POSITION, POSITION_GAINS) for i in IDS})
        client.inject_fault(33, "node_lost")
        wait_until(lambda: 3 in client.arm_stops, 3.0, "arm 3 stopped")
        ev = client.arm_stops[3]
        assert (ev.cause, ev.node_id, ev.motor_ids) == (SafetyCause.NODE_LOST, 33, ARM3)
        assert sorted(client.started_motors) == sorted(ARM1 + ARM2)
        wait_until(lambda: getattr(client.server_status(), "state", None)
                   == ServerState.MOTORS_STARTED, 1.0, "the state kept")
        client.inject_fault(33, "node_lost", clear=True)
