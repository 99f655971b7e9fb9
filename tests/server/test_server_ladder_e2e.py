"""The comm-break ladder and the restart after a trip, measured ON THE BUS.

The realtime emulator runs in its own process, ``marmctl server`` in another with a
ladder of ``HOLD`` periods of hold and a controlled stop of ``STOP_S``; a recorder here
on the same marmsim bus timestamps every RPDO and TPDO of the drives (the sender's
clock: the same ``time.time()`` as the client's send times). Each stage is recognised
in what the drives receive, not in the server's own state:

* the hold: the RPDOs keep carrying the last reference (velocity reference 0);
* the controlled stop: the first RPDO whose velocity reference is not 0 (the client
  streams positions with velocity 0; the ramp starts from the measured velocity of the
  moving joints), then a velocity reference that falls to 0;
* the brakes: the RPDO with ``brake_command`` = engage and control mode idle for every
  drive, then the TPDO where every brake status reads ENGAGED.

A run is judged only if this shared machine kept its pace: the client's own send gaps
and the master's SYNC intervals (on the bus) are checked, and a stalled run is done
again (at most three times). The safety bounds are never loosened.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import time
from collections.abc import Iterator
from typing import Any

import pytest
from serverkit import (
    IDS,
    POSITION_GAINS,
    Driver,
    ServerRig,
    ready_holding,
    server_rig,
    start_holding,
)

from marmctl.protocol import messages as m
from marmctl.protocol.messages import ControlMode, RefFlag, SafetyCause
from marmctl.protocol.states import ClientState, ServerState

PERIOD = 0.004
THRESHOLD = 0.010
HOLD = 5  # periods
STOP_S = 0.060
BRAKE_ENGAGE_S = 0.040  # configs/marm.yaml simulation.brake_engage_time_ms
MODES = dict.fromkeys(IDS, ControlMode.POSITION)
GAINS = dict.fromkeys(IDS, POSITION_GAINS)
MOVING = (11, 21, 31)  # vertical axes: no gravity on them, a clean velocity
AMPLITUDE = 0.2
#: a stall of the machine longer than this (client send gap, SYNC gap) voids a run
STALL_S = PERIOD + THRESHOLD / 2
#: runs voided by a stall of this (shared, loaded) machine are done again this often
ATTEMPTS = 5


@pytest.fixture(scope="module")
def rig() -> Iterator[ServerRig]:
    with server_rig("--comm-break-hold-periods", str(HOLD),
                    "--comm-break-stop-ms", str(STOP_S * 1e3)) as r:
        yield r


@pytest.fixture
def driver(rig: ServerRig) -> Iterator[Driver]:
    d = Driver(rig.address)
    try:
        yield d
    finally:
        if d.session.state in (ClientState.MOTORS_STARTED, ClientState.MOTORS_CONTROLLED):
            with contextlib.suppress(Exception):
                d.call(m.StopMotors())
        if d.session.state != ClientState.IDLE:
            with contextlib.suppress(Exception):
                d.call(m.Disconnect())
        d.close()


def swing(q0: dict[int, float]) -> Any:
    """The moving joints swing (1 Hz sine, 0.2 rad), the others hold."""
    def target(t: float) -> dict[int, float]:
        s = AMPLITUDE * math.sin(2 * math.pi * t)
        return {i: q + (s if i in MOVING else 0.0) for i, q in q0.items()}
    return target


def status_until(d: Driver, predicate: Any, timeout_s: float = 2.0) -> m.ServerStatus:
    """GET_SERVER_STATUS until ``predicate(status)`` (the figures in it are refreshed
    every status period, 0.1 s)."""
    deadline = time.monotonic() + timeout_s
    while True:
        status = d.call(m.GetServerStatus()).data
        if predicate(status):
            return status
        assert time.monotonic() < deadline, status
        time.sleep(0.05)


def send_gap(times: list[float]) -> float:
    return max((b - a for a, b in itertools.pairwise(times)), default=0.0)


def restart_after_stop(d: Driver) -> dict[int, float]:
    d.wait_for(lambda: d.session.state == ClientState.MOTORS_STOPPED, 2.0,
               "the client in MOTORS_STOPPED")
    return start_holding(d)


def test_ladder_stages_on_the_bus(rig: ServerRig, driver: Driver) -> None:
    """Last reference -> hold (last reference kept) -> controlled stop (velocity ramped
    from the measured velocity to 0) -> brakes engaged + idle, each stage at its
    threshold within two periods, and the COMM_BREAK event carries the stage timings."""
    d = driver
    rec = rig.recorder
    rec.clear()
    q0 = ready_holding(d, PERIOD)
    for attempt in range(ATTEMPTS):
        d.got.safety.clear()
        times = d.stream(PERIOD, 1.0, swing(q0), MODES, GAINS)  # stop at full speed
        last = times[-1]
        ev = d.wait_safety(SafetyCause.COMM_BREAK, timeout_s=2.0)
        rec.wait_all("tpdo", lambda f: f.brake_status == 2, last, 2.0)
        stalled = send_gap(times) > STALL_S or \
            rec.max_sync_gap(last - 0.05, last + HOLD * PERIOD + STOP_S + 0.05) > STALL_S
        if not stalled or attempt == ATTEMPTS - 1:
            break
        q0 = restart_after_stop(d)  # this machine stalled: once more
    assert not stalled, ("the machine stalled on every attempt",
                         send_gap(times), rig.log_tail())
    assert ev.action == m.SafetyAction.RECOVERY and ev.state == ServerState.MOTORS_STOPPED
    assert "held 5 periods" in ev.detail and "controlled stop 60.0 ms" in ev.detail

    # 1. the hold: until the controlled stop, every drive keeps the last reference
    last_q = swing(q0)(times[-1] - times[0])  # ~ what the client last sent
    rpdo, tpdo = rec.rpdo_after(last - 1.0), rec.tpdo_after(last - 1.0)
    t_stop = rec.first_all(rpdo, lambda f: f.velocity_ref != 0.0, last, MOVING)
    assert t_stop is not None, "no controlled stop on the bus"
    for node in MOVING:
        # (the RPDO of the cycle the last reference arrived in carries it: one period)
        held = rec.rpdos(node, last + PERIOD, t_stop - 1e-4)
        assert held, node
        assert all(f.velocity_ref == 0.0 and f.brake == 1 and f.control_mode == 0x3B
                   for f in held), node
        assert len({f.position_ref for f in held}) == 1, node  # unchanged
        assert held[0].position_ref == pytest.approx(last_q[node], abs=0.02)
    hold_end = PERIOD + THRESHOLD + HOLD * PERIOD
    assert hold_end <= t_stop - last <= hold_end + 2 * PERIOD, (t_stop - last, rig.log_tail())

    # 2. the controlled stop: the velocity reference falls from the measured velocity to 0
    t_brakes = rec.first_all(rpdo, lambda f: f.brake == 2 and f.control_mode == 0, last)
    assert t_brakes is not None, "no brake engage on the bus"
    assert STOP_S - PERIOD <= t_brakes - t_stop <= STOP_S + 2 * PERIOD, t_brakes - t_stop
    for node in MOVING:
        ramp = [f.velocity_ref for f in rec.rpdos(node, t_stop - 1e-4, t_brakes - 1e-4)]
        assert len(ramp) >= STOP_S / PERIOD - 2, (node, ramp)
        # it starts from the velocity the drive measured when the stop began (the hold
        # already slowed it: the drive held the last reference meanwhile)
        measured = [f.link_velocity for f in tpdo if f.node == node and f.t < t_stop]
        assert abs(ramp[0]) > 0.05, (node, ramp[0])
        # (of the last TPDO on the bus, or of the one before when the last came after the
        # server read its image that cycle: seen in a slow hour, 0.933 against the last
        # 0.881 and the one before 0.933)
        assert min(abs(ramp[0] - v) for v in measured[-2:]) <= 0.05, (
            node, ramp[0], measured[-3:])
        assert all(abs(b) <= abs(a) + 1e-6 for a, b in itertools.pairwise(ramp)), ramp
        assert abs(ramp[-1]) <= 0.1 * abs(ramp[0]), ramp
        pos = [f.position_ref for f in rec.rpdos(node, t_stop - 1e-4, t_brakes - 1e-4)]
        travel = pos[-1] - pos[0]  # q0 + v0 D / 2 at most, in the direction of motion
        assert abs(travel) <= abs(ramp[0]) * STOP_S / 2 + 1e-3, (node, travel)
        assert travel * ramp[0] >= 0, node

    # 3. the brakes: every drive idle with its brake engaged, confirmed by the drives
    t_engaged = rec.first_all(tpdo, lambda f: f.brake_status == 2, t_brakes)
    assert t_engaged is not None
    assert t_engaged - t_brakes <= BRAKE_ENGAGE_S + 3 * PERIOD, t_engaged - t_brakes
    total = hold_end + STOP_S
    assert t_brakes - last <= total + 3 * PERIOD, t_brakes - last

    # the event's figures are the server's own stage timings, consistent with the bus
    f = ev.figures
    assert f["hold_periods"] == HOLD and f["controlled_stop_s"] == pytest.approx(STOP_S)
    assert f["threshold_s"] == THRESHOLD and f["period_s"] == pytest.approx(PERIOD)
    assert PERIOD + THRESHOLD <= f["detected_after_s"] <= PERIOD + THRESHOLD + 2 * PERIOD
    assert hold_end <= f["hold_end_after_s"] <= hold_end + 2 * PERIOD
    assert STOP_S <= f["brakes_after_s"] - f["hold_end_after_s"] <= STOP_S + 2 * PERIOD
    print(f"ladder on the bus: hold end {1e3 * (t_stop - last):.1f} ms, brakes "
          f"{1e3 * (t_brakes - last):.1f} ms, engaged {1e3 * (t_engaged - last):.1f} ms "
          "after the last reference")


def test_a_gap_within_the_hold_is_absorbed(rig: ServerRig, driver: Driver) -> None:
    """References stop for ~5 periods (a silence past period + threshold, within the
    hold): nothing trips, nothing reaches the drives but the references, and the gap is
    counted in the server status."""
    d = driver
    rec = rig.recorder
    rec.clear()
    q0 = ready_holding(d, PERIOD)
    for attempt in range(ATTEMPTS):
        d.got.safety.clear()
        # per attempt: a disturbed one may have had its gap absorbed, or tripped
        before = d.call(m.GetServerStatus()).data
        t0 = time.time()
        times = d.stream(PERIOD, 0.3, swing(q0), MODES, GAINS)
        split = len(times)
        time.sleep(PERIOD + THRESHOLD + PERIOD)  # with the next period: a ~22 ms silence
        times += d.stream(PERIOD, 0.3, swing(q0), MODES, GAINS, last=True)
        # no reference after the silence: a stall tripped the server and it refused them
        gap = times[split] - times[split - 1] if len(times) > split else math.inf
        others = max(send_gap(times[:split]), send_gap(times[split:]))
        clean = PERIOD + THRESHOLD < gap < PERIOD + THRESHOLD + HOLD * PERIOD - PERIOD \
            and others < STALL_S and rec.max_sync_gap(t0, times[-1]) < STALL_S
        if clean or attempt == ATTEMPTS - 1:
            break
        if d.got.safety:
            q0 = restart_after_stop(d)
    assert clean, ("the machine stalled on every attempt", gap, others,
                   rec.max_sync_gap(t0, times[-1]), split, len(times),
                   [round(1e3 * (b - a), 1) for a, b in itertools.pairwise(times)
                    if b - a > STALL_S], rig.log_tail())
    assert [e for _, e in d.got.safety] == [], rig.log_tail()
    d.wait_for(lambda: d.last_status().state == ServerState.MOTORS_STARTED, 1.0,
               "MOTORS_STARTED after LAST_REF")
    status = status_until(d, lambda st: st.comm_gaps_absorbed > before.comm_gaps_absorbed)
    assert status.comm_gaps_absorbed == before.comm_gaps_absorbed + 1
    assert status.comm_breaks == before.comm_breaks
    # the drives saw references only: no ramp, no brake command
    rpdo = rec.rpdo_after(t0)
    assert rec.first_all(rpdo, lambda f: f.velocity_ref != 0.0, t0, (MOVING[0],)) is None
    assert rec.first_all(rpdo, lambda f: f.brake == 2, t0, (MOVING[0],)) is None
    assert any("absorbed by the hold" in line for line in rig.proc.lines)
    d.call(m.EngageBrakes())
    d.call(m.StopMotors())


def test_after_a_trip_motion_resumes_only_from_the_measured_position(
        rig: ServerRig, driver: Driver) -> None:
    """After a trip: references are refused until START_MOTORS; START_MOTORS sets every
    drive's target to its measured position (seen on the drive's own objects); a first
    reference far from it is refused with the distance in the reason and counted; one
    from the measured position is applied."""
    d = driver
    q0 = ready_holding(d, PERIOD)
    last = d.stream(PERIOD, 0.6, swing(q0), MODES, GAINS)[-1]
    d.wait_safety(SafetyCause.COMM_BREAK, timeout_s=2.0)
    d.wait_for(lambda: d.session.state == ClientState.MOTORS_STOPPED, 2.0,
               "MOTORS_STOPPED")
    # the robot at rest: every brake engaged and every joint still (a swinging joint
    # slips on its engaged brake until it stops; START_MOTORS takes the measured position)
    rig.recorder.wait_all("tpdo", lambda f: f.brake_status == 2 and abs(f.link_velocity)
                          < 1e-6, last, 2.0)
    time.sleep(0.1)
    # no automatic resume: a reference now is refused (the state stays MOTORS_STOPPED)
    d.got.safety.clear()
    sid = d.session.session_id
    rec = m.make_records(m.MOTOR_REF_DTYPE, 18, motor_id=IDS, control_mode=0x3B,
                         position_ref_rad=[q0[i] for i in IDS], gains=[POSITION_GAINS] * 18)
    with d.cond:  # past the client's own state check, with the session's next seq
        seq = d.session._take_seq()
    d.sock.sendto(d._codec.encode(m.SetMotorRefs(RefFlag.MULTI_REF, rec), seq=seq,
                                  session_id=sid, timestamp_s=time.monotonic()), d.address)
    assert "MOTORS_STOPPED" in d.wait_safety(SafetyCause.REF_REJECTED).detail

    d.call(m.StartMotors(tuple(m.MotorStart(i, MODES[i], GAINS[i]) for i in IDS)))
    # the drives' targets are their measured positions (brakes still engaged). Each
    # drive's two objects are read one right after the other: a loaded joint held by its
    # brake may still settle by a few 1e-4 rad, and two requests apart (18 SDO reads
    # between them) a clean clone's run saw joint 12 3.3e-4 rad further
    results = d.call(m.SdoRead(tuple(
        m.SdoKey(i, name) for i in IDS for name in (
            "reference_feedback.position_ref_rad", "measurements.link_position_rad")))
    ).data.results
    refs = {r.node_id: r.value for r in results[0::2]}
    meas = {r.node_id: r.value for r in results[1::2]}
    for i in IDS:
        assert refs[i] == pytest.approx(meas[i], abs=1e-4), (i, refs[i], meas[i])
    before = d.call(m.GetServerStatus()).data

    # resuming the old trajectory where the robot no longer is: refused, counted
    time.sleep(0.11)  # one REF_REJECTED event per 0.1 s at most (the one above)
    d.got.safety.clear()
    far = dict(meas)
    far[21] = meas[21] + 0.3
    rec = m.make_records(m.MOTOR_REF_DTYPE, 18, motor_id=IDS, control_mode=0x3B,
                         position_ref_rad=[far[i] for i in IDS], gains=[POSITION_GAINS] * 18)
    d.refs(m.SetMotorRefs(RefFlag.LAST_REF, rec))
    ev = d.wait_safety(SafetyCause.REF_REJECTED)
    assert "motor 21: first position reference after START_MOTORS" in ev.detail, ev.detail
    assert "0.3000 rad from where the joint has been since the start" in ev.detail, \
        ev.detail
    after = status_until(d, lambda st: st.refs_jump_refused > before.refs_jump_refused)
    assert after.refs_jump_refused == before.refs_jump_refused + 1
    assert after.refs_rejected == before.refs_rejected + 1
    fb = d.call(m.SdoRead((m.SdoKey(21, "reference_feedback.position_ref_rad"),)))
    assert fb.data.results[0].value == pytest.approx(meas[21], abs=1e-4)  # not applied

    # starting from the measured position: applied
    near = {i: v + (0.01 if i == 21 else 0.0) for i, v in meas.items()}
    rec = m.make_records(m.MOTOR_REF_DTYPE, 18, motor_id=IDS, control_mode=0x3B,
                         position_ref_rad=[near[i] for i in IDS], gains=[POSITION_GAINS] * 18)
    d.refs(m.SetMotorRefs(RefFlag.LAST_REF, rec))
    deadline = time.monotonic() + 2.0
    while True:
        fb = d.call(m.SdoRead((m.SdoKey(21, "reference_feedback.position_ref_rad"),)))
        if fb.data.results[0].value == pytest.approx(near[21], abs=1e-4):
            break
        assert time.monotonic() < deadline, "the reference from the measured position"
        time.sleep(0.05)
    final = d.call(m.GetServerStatus()).data
    assert final.refs_jump_refused == after.refs_jump_refused
    # once a motor's first reference is in, later ones are not held to the start position
    far_later = dict(near)
    far_later[21] = near[21] + 0.3
    rec = m.make_records(m.MOTOR_REF_DTYPE, 18, motor_id=IDS, control_mode=0x3B,
                         position_ref_rad=[far_later[i] for i in IDS],
                         gains=[POSITION_GAINS] * 18)
    d.refs(m.SetMotorRefs(RefFlag.LAST_REF, rec))
    time.sleep(0.25)
    assert d.call(m.GetServerStatus()).data.refs_jump_refused == final.refs_jump_refused
    d.call(m.StopMotors())
