"""Lossy links and faults end to end: real UDP through the chaos proxy, the realtime
emulator in its own process, ``marmctl server`` in another, a recorder on the bus.

* 5 % random loss and 1 ms jitter both ways: a 500 Hz trajectory completes, no trip;
* a 50 ms outage mid-trajectory: the brake command on the bus within period + threshold +
  2 periods of the last reference the server got, then every brake status ENGAGED;
* 20 % loss both ways: commands succeed through retries and each runs once (every SDO
  write seen exactly once on the bus, with its own value);
* a drive lost, an EMCY and an over-temperature mid-trajectory: every arm stopped, the
  brakes engaged, a safety event naming the cause, the client told (handler and
  SafetyStop).

The proxy runs in its own process (``chaoskit.py``) and reports when it forwarded each
datagram upstream, so a run is judged against the link the server really saw. A run
disturbed by a stall of this shared machine (the client's own send gaps, the master's
SYNC gaps, the proxy's forwarding gaps) is done again, at most ``ATTEMPTS`` times (the
no-trip run: ``LOSSY_ATTEMPTS`` shorter runs); if the machine stalled in every one there is
no verdict, a skip that gives the figures. The safety bounds are never loosened, and a trip
that neither the link nor a hold-up of the server's own receive path (its comm break saw
a longer silence than the proxy left) explains fails at once.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from chaoskit import ProxyProcess
from serverkit import (
    IDS,
    POSITION_GAINS,
    Driver,
    ServerRig,
    first_out_of_band,
    ready_holding,
    realtime,
    server_rig,
    start_holding,
)

from marmctl.errors import CommandRejected, SafetyStop
from marmctl.protocol import messages as m
from marmctl.protocol.messages import ControlMode, SafetyCause
from marmctl.protocol.session import CommandFailed
from marmctl.protocol.states import ClientState, ServerState

PERIOD = 0.002  # 500 Hz
THRESHOLD = 0.010
BRAKE_ENGAGE_S = 0.040
MODES = dict.fromkeys(IDS, ControlMode.POSITION)
GAINS = dict.fromkeys(IDS, POSITION_GAINS)
MOVING = (11, 21, 31)
STALL_S = PERIOD + THRESHOLD / 2  # a machine stall longer than this voids a run
ATTEMPTS = 5
#: the no-trip run under loss: shorter and more often than the others, as a window of
#: 2 s without a stall of this machine is far likelier than one of 3 s
LOSSY_SECONDS = 2.0
LOSSY_ATTEMPTS = 8
#: the test client on a lossy link: every retry well within the server's 1 s
#: client-silence limit (the Driver sends no keep-alive), START_MOTORS's too (by default
#: it waits 1 s more per 10 motors: a lost START ACK was then retried after 2.25 s, when
#: the server had already stopped the motors of a client silent for 1 s), status may be
#: lost for a while
LOSSY_CLIENT: dict[str, Any] = {"reply_timeout_s": 0.25, "attempts": 10,
                                "start_timeout_per_10_motors_s": 0.1,
                                "not_alive_after_s": 3.0}


@pytest.fixture(scope="module")
def rig() -> Iterator[ServerRig]:
    with server_rig() as r:
        yield r


@contextlib.contextmanager
def through(rig: ServerRig, profile: str, seed: int = 1, **kwargs: Any
            ) -> Iterator[tuple[ProxyProcess, Driver]]:
    """A proxy with ``profile`` in front of the rig's server and a Driver behind it."""
    with ProxyProcess(rig.address, profile, seed=seed) as proxy:
        d = Driver(proxy.address, **kwargs)
        try:
            yield proxy, d
        finally:
            state = d.session.state
            if state in (ClientState.MOTORS_STARTED, ClientState.MOTORS_CONTROLLED):
                with contextlib.suppress(Exception):
                    d.call(m.StopMotors())
            if d.session.state not in (ClientState.IDLE, ClientState.NOT_ALIVE):
                with contextlib.suppress(Exception):
                    d.call(m.Disconnect())
            d.close()


def restart(d: Driver, rig: ServerRig) -> dict[int, float]:
    """After a trip: the motors started and the brakes released again. A safety stop
    that interrupts the restart while the master's SYNC stalled (a stall of this machine:
    a heartbeat missed, a drive's own SYNC watchdog) makes it try again, at most
    ``ATTEMPTS`` times; any other refusal fails with the server's log, which tells why."""
    stalls = []
    for _attempt in range(ATTEMPTS):
        d.wait_for(lambda: d.session.state == ClientState.MOTORS_STOPPED, 3.0,
                   "the client in MOTORS_STOPPED")
        t0 = time.time()
        try:
            return start_holding(d)
        except SafetyStop as exc:
            sync_gap = rig.recorder.max_sync_gap(t0 - 0.2, time.time())
            events = [e.detail for _, e in d.got.safety[-3:]]
            if sync_gap <= STALL_S:
                raise AssertionError(f"restart after a trip: {exc} with no stall (SYNC gap "
                                     f"{1e3 * sync_gap:.1f} ms); safety events {events}\n"
                                     f"{rig.log_tail(60)}") from exc
            stalls.append((round(1e3 * sync_gap, 1), events))
        except CommandRejected as exc:
            raise AssertionError(f"restart after a trip: {exc}\n{rig.log_tail(60)}") from exc
    pytest.skip(f"this machine stalled every one of {ATTEMPTS} restarts after a trip "
                f"(SYNC gap ms, safety events): {stalls}")


def swing(q0: dict[int, float], on_tick: Callable[[float], None] | None = None) -> Any:
    def target(t: float) -> dict[int, float]:
        if on_tick is not None:
            on_tick(t)
        s = 0.15 * math.sin(2 * math.pi * t)
        return {i: q + (s if i in MOVING else 0.0) for i, q in q0.items()}
    return target


def server_late_s(events: list[m.SafetyEvent], forwarded_gap_s: float) -> float:
    """How much longer the server's comm break saw its silence, at detection, than the
    longest silence the proxy left: its own receive path (the link process, then the
    realtime process) held a forwarded reference up for that long, a stall of this
    machine. 0 without a comm break."""
    detected = [e.figures.get("detected_after_s", 0.0) for e in events
                if e.cause == SafetyCause.COMM_BREAK]
    return max(0.0, max(detected, default=0.0) - forwarded_gap_s)


def send_gap(times: list[float]) -> float:
    return max((b - a for a, b in itertools.pairwise(times)), default=0.0)


def test_500_hz_through_5_percent_loss_and_1_ms_jitter_without_a_trip(
        rig: ServerRig) -> None:
    rec = rig.recorder
    runs = []
    rec.pdos = False  # no PDO timings needed here: a lighter load on this process
    with through(rig, "lossy5", seed=5, **LOSSY_CLIENT) as (proxy, d), \
            contextlib.ExitStack() as cleanup:
        cleanup.callback(setattr, rec, "pdos", True)
        q0 = ready_holding(d, PERIOD)
        for attempt in range(LOSSY_ATTEMPTS):
            d.got.safety.clear()
            before = d.call(m.GetServerStatus()).data
            t0 = time.time()
            # (the LAST_REF three times, as MarmClient sends it: a lost one would leave
            # the server waiting for references, and it would stop the robot)
            times = d.stream(PERIOD, LOSSY_SECONDS, swing(q0), MODES, GAINS, last=True,
                             last_copies=3)
            t1 = time.time()
            time.sleep(0.05)  # the safety events of the last cycles in, before judging
            forwarded_gap, forwarded = proxy.up_gap(times[0], t1)
            runs.append((round(1e3 * send_gap(times), 1), round(1e3 * forwarded_gap, 1),
                         round(1e3 * rec.max_sync_gap(t0, t1), 1), len(d.got.safety)))
            # judged against the link the server saw: a trip is void if what the proxy
            # forwarded (the client's pace and the losses together) had a silence close
            # to a break, or if the master itself stalled; a run without a trip is a
            # verdict whatever the machine did meanwhile
            stalled = bool(d.got.safety) and (
                forwarded_gap > PERIOD + THRESHOLD - 0.001
                or rec.max_sync_gap(t0, t1) > STALL_S)
            if not stalled or attempt == LOSSY_ATTEMPTS - 1:
                break
            if d.got.safety:
                q0 = restart(d, rig)
                # the trip's last reports (rejected references, sent every 0.1 s) come in
                # before the next run clears the events, not during it
                time.sleep(0.3)
        print(f"5 % loss + 1 ms jitter at 500 Hz: runs (client gap, forwarded gap, SYNC "
              f"gap ms, safety events) {runs}")
        if stalled:  # no verdict either way: a trip after a stall is the server's duty
            pytest.skip(f"this machine stalled in every one of {LOSSY_ATTEMPTS} runs "
                        f"(client gap, forwarded gap, SYNC gap ms, safety events): {runs}")
        # no trip the link does not explain (the events and the server's log say which)
        assert d.got.safety == [], (runs, d.got.safety, rig.log_tail())
        # the link the server saw: ~5 % of the references lost, none for a threshold
        lost = 1.0 - forwarded / len(times)
        assert 0.02 < lost < 0.09, (lost, forwarded, len(times))
        d.wait_for(lambda: d.session.state == ClientState.MOTORS_STARTED, 2.0,
                   "MOTORS_STARTED after LAST_REF")
        time.sleep(0.25)
        after = d.call(m.GetServerStatus()).data
        assert after.state == ServerState.MOTORS_STARTED
        assert after.comm_breaks == before.comm_breaks
        assert after.rate_violations == before.rate_violations
        assert after.refs_rejected == before.refs_rejected
        counters = proxy.counters()
        assert counters["up"]["dropped_loss"] > 0 and counters["down"]["dropped_loss"] > 0
        d.call(m.EngageBrakes())
        d.call(m.StopMotors())


def test_a_50_ms_outage_mid_trajectory_engages_the_brakes_in_time(rig: ServerRig) -> None:
    rec = rig.recorder
    voided: list[Any] = []
    with through(rig, "clean", **LOSSY_CLIENT) as (proxy, d):
        q0 = ready_holding(d, PERIOD)
        for _attempt in range(ATTEMPTS):
            d.got.safety.clear()
            cut: list[tuple[float, float]] = []

            def tick(t: float, cut: list[tuple[float, float]] = cut) -> None:
                if t >= 0.5 and not cut:
                    cut.append(proxy.outage(0.050))

            times = d.stream(PERIOD, 1.0, swing(q0, tick), MODES, GAINS)
            if not cut:  # stopped before the outage: only a silence the server saw may
                gap, _ = proxy.up_gap(times[0], time.time())  # explain it
                events = [e.detail for _, e in d.got.safety]
                late = server_late_s([e for _, e in d.got.safety], gap)
                assert gap > PERIOD + THRESHOLD - 0.001 or late > PERIOD, (
                    "a trip before the outage with no silence on the link", events,
                    round(1e3 * gap, 1), rig.log_tail())
                voided.append(("before the outage", round(1e3 * send_gap(times), 1),
                               round(1e3 * gap, 1), round(1e3 * late, 1)))
                q0 = restart(d, rig)
                continue
            start_s, last_up = cut[0]
            t_cmd = rec.wait_all("rpdo", lambda f: f.brake == 2, last_up, 2.0)
            t_engaged = rec.wait_all("tpdo", lambda f: f.brake_status == 2, t_cmd, 2.0)
            before = [t for t in times if t <= start_s]
            gap_before, _ = proxy.up_gap(before[0], start_s)
            sync_gap = rec.max_sync_gap(start_s - 0.1, t_engaged)
            if send_gap(before) <= STALL_S and gap_before <= STALL_S and \
                    sync_gap <= STALL_S and start_s - last_up <= STALL_S:
                break
            voided.append(("stalled", round(1e3 * send_gap(before), 1),
                           round(1e3 * gap_before, 1), round(1e3 * sync_gap, 1)))
            q0 = restart(d, rig)
        else:  # no verdict either way: every run was disturbed by this machine
            pytest.skip(f"this machine stalled in every one of {ATTEMPTS} runs "
                        f"(why, client gap, forwarded gap[, SYNC gap] ms): {voided}")
        if voided:
            print(f"50 ms outage: runs voided by a stall of this machine {voided}")
        # the client is told by the next SERVER_STATUS (the SAFETY_EVENT itself went out
        # during the outage: streams are not retransmitted) and the server logged it
        d.wait_for(lambda: d.session.state == ClientState.MOTORS_STOPPED, 3.0,
                   "the client in MOTORS_STOPPED")
        assert any("SAFETY COMM_BREAK" in line and "recovery" in line
                   for line in rig.proc.lines[-200:]), rig.log_tail()
        # the brake command on every drive within period + threshold + 2 periods of the
        # last reference the server received (the proxy's last forward before the cut)
        assert t_cmd - last_up <= PERIOD + THRESHOLD + 2 * PERIOD, (t_cmd - last_up,
                                                                   rig.log_tail())
        assert t_cmd - last_up > PERIOD + THRESHOLD - 0.001  # not before the threshold
        # every drive's brake status reads ENGAGED: the engage time and the next TPDO
        assert t_engaged - t_cmd <= BRAKE_ENGAGE_S + 3 * PERIOD, t_engaged - t_cmd
        # the brake status objects of every drive (SDO through the server and the proxy)
        status = {r.node_id: r.value for r in d.call(m.SdoRead(tuple(
            m.SdoKey(i, "brake_status") for i in IDS))).data.results}
        assert status == dict.fromkeys(IDS, int(m.BrakeStatus.ENGAGED))
        print(f"50 ms outage: brake command {1e3 * (t_cmd - last_up):.1f} ms, brakes "
              f"engaged {1e3 * (t_engaged - last_up):.1f} ms after the last reference")


def test_commands_under_20_percent_loss_succeed_and_run_once(rig: ServerRig) -> None:
    rec = rig.recorder
    values = [1000 + 7 * k for k in range(20)]
    with through(rig, "loss20", seed=20, **LOSSY_CLIENT) as (proxy, d):
        t0 = time.time()
        d.connect(0.004)
        attempts = []
        for v in values:
            seq = d.send(m.SdoWrite((m.SdoAssignment(11, "user_data.int32_value", v),)))
            res = d.wait(seq, timeout_s=10.0)
            assert not isinstance(res, CommandFailed), res
            assert res.reply.ok
            attempts.append(res.attempts)
        read = d.call(m.SdoRead((m.SdoKey(11, "user_data.int32_value"),)))
        assert read.data.results[0].value == values[-1]
        d.call(m.Disconnect())
        # each write reached the drive exactly once, in order, whatever the retries
        time.sleep(0.1)
        assert rec.sdo_downloads(11, 0x2030, 4, after=t0) == values
        retries = sum(a - 1 for a in attempts)
        assert retries > 0, "20 % loss and never a retry?"
        up = proxy.counters()["up"]
        assert up["dropped_loss"] > 0
        print(f"20 % loss: {len(values)} SDO writes, {retries} retries "
              f"(attempts {max(attempts)} at most), each executed once")


# --- faults mid-trajectory, the public client -------------------------------------------


def _fault_run(rig: ServerRig, inject: str, restore: str, cause: SafetyCause,
               node: int) -> m.SafetyEvent:
    """Stream 250 Hz with MarmClient, inject a fault mid-trajectory, check everything
    stops; return the safety event. A run where this machine stalled the client into a
    comm break before the fault took effect is done again."""
    from marmctl.client import MarmClient, Rate

    rec = rig.recorder
    host, port = rig.address
    disturbed: list[Any] = []
    for attempt in range(ATTEMPTS):
        events: list[m.SafetyEvent] = []
        with realtime(), \
                MarmClient(host, port, period_s=0.004, client_name="fault-test") as client:
            client.register_handler(m.MessageType.SAFETY_EVENT,
                                    lambda ev, events=events: events.append(ev.event))
            client.connect()
            client.retrieve_slave_info()
            client.start_motors(dict.fromkeys(IDS, ControlMode.POSITION))
            client.release_brakes()
            deadline = time.monotonic() + 3.0
            while (status := client.motor_status()) is None:
                assert time.monotonic() < deadline, "no telemetry"
                time.sleep(0.01)
            q0 = {int(r["motor_id"]): float(r["link_position_rad"]) for r in status.records}
            target = swing(q0)
            rate = Rate(client.period_s)
            t0 = time.monotonic()
            injected_at = None
            injector = None
            stopped: SafetyStop | None = None
            sent: list[float] = []
            try:
                while time.monotonic() - t0 < 3.0:
                    t = time.monotonic() - t0
                    if t >= 0.4 and injected_at is None:
                        injected_at = time.time()  # not from this thread: it would stall
                        injector = threading.Thread(target=rig.emulator.command,
                                                    args=(inject,), daemon=True)
                        injector.start()
                    try:
                        client.feed_motors(target(t))
                    except SafetyStop as exc:  # the client is told
                        stopped = exc
                        # (the time of this try too: a stall right after the last
                        # reference sent shows as the gap up to it)
                        sent.append(time.time())
                        break
                    sent.append(time.time())
                    rate.sleep()
                assert stopped is not None, (events, rig.log_tail())
                if injected_at is None or injector is None:  # stopped before the fault
                    disturbed.append([e.detail for e in events])
                    if attempt == ATTEMPTS - 1:  # no verdict on the fault either way
                        pytest.skip(f"this machine stalled the client into a stop before "
                                    f"the fault in every one of {ATTEMPTS} runs: "
                                    f"{disturbed}")
                    continue
                injector.join(5.0)
                # (feed_motors raises as soon as the receive thread has seen the event;
                # the handlers run right after, outside the client's lock)
                deadline = time.monotonic() + 2.0
                while not (found := [e for e in events
                                     if e.cause != SafetyCause.REF_REJECTED]):
                    assert time.monotonic() < deadline, ("no handler call", events)
                    time.sleep(0.01)
                ev = found[0]
                # a stall of this machine that held the client up longer than the
                # comm-break allowance, or slowed its own stream out of the band, stops
                # the robot before the fault does: the server was right, no verdict here
                stalled = (ev.cause == SafetyCause.COMM_BREAK
                           and send_gap(sent) > 0.004 + STALL_S) or \
                    (ev.cause == SafetyCause.RATE_DEGRADED
                     and first_out_of_band(sent[:-1]) is not None)  # (not the refused try)
                if stalled:
                    disturbed.append([e.detail for e in events])
                    if attempt == ATTEMPTS - 1:
                        pytest.skip(f"this machine stalled the client into a stop before "
                                    f"the fault in every one of {ATTEMPTS} runs: "
                                    f"{disturbed}")
                    continue  # this machine stalled the client: once more
                # every arm stopped: brakes engaged on every drive (still on the bus)
                others = tuple(i for i in IDS if i != node) if inject.startswith("drop") \
                    else IDS
                rec.wait_all("tpdo", lambda f: f.brake_status == 2, injected_at, 2.0, others)
                deadline = time.monotonic() + 3.0
                while client.state != ClientState.MOTORS_STOPPED:
                    assert time.monotonic() < deadline, client.state
                    time.sleep(0.02)
                words = {r.node_id: r.value for r in client.sdo_read_many(
                    [m.SdoKey(i, "Statusword") for i in others])}
                assert all(w & 0x6F != 0x27 for w in words.values()), words
            finally:
                rig.emulator.command(restore)
                time.sleep(0.3)  # a restored node's heartbeat is back before the next run
        break
    if disturbed:
        print(f"{inject}: runs disturbed before the fault: {disturbed}")
    assert ev.cause == cause and ev.action == m.SafetyAction.RECOVERY, (ev, rig.log_tail())
    assert ev.state == ServerState.MOTORS_STOPPED and ev.node_id == node
    assert ev.figures["motors_stopped"] == len(IDS)
    assert stopped is not None and stopped.cause == cause
    return ev


def test_a_drive_lost_mid_trajectory_stops_every_arm(rig: ServerRig) -> None:
    ev = _fault_run(rig, "drop_node 23", "restore_node 23", SafetyCause.NODE_LOST, 23)
    assert "node 23 lost: no heartbeat" in ev.detail


def test_an_emcy_mid_trajectory_stops_every_arm(rig: ServerRig) -> None:
    ev = _fault_run(rig, "emcy 15 0x2310", "clear_all", SafetyCause.EMCY, 15)
    assert ev.emcy_code == 0x2310 and "Continuous over current" in ev.detail


def test_an_over_temperature_mid_trajectory_stops_every_arm(rig: ServerRig) -> None:
    ev = _fault_run(rig, "over_temperature 24 80.0", "over_temperature 24 0", SafetyCause.EMCY,
                    24)
    assert ev.emcy_code == 0x4310 and "Excess temperature" in ev.detail, ev
