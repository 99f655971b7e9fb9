"""The server end to end over real UDP on 127.0.0.1.

Three set-ups:

* ``MarmServer(sim=True)`` in this process (the emulator embedded in lockstep) for the
  command and session behaviour, where the test also inspects the emulated robot;
* ``marmctl server --sim`` in a subprocess for the figure-6 sequence (the whole robot in
  one process, driven from this one);
* the realtime emulator in its own process (``python -m slave_emulators``) with
  ``marmctl server --bus marmsim:...`` in another, and a CAN listener here on the same
  marmsim bus, for the timing of the safety checks as seen ON THE BUS. The embedded
  lockstep emulator cannot keep 500 Hz on a 2-core machine (its physics alone takes
  ~40 % of a core at 500 Hz, and it shares the GIL with the master), so the 500 Hz run
  and the reaction times are measured against the emulator in its own process.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import re
import sys
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from serverkit import (
    IDS,
    IMPEDANCE_GAINS,
    POSITION_GAINS,
    Driver,
    EmulatorProcess,
    Sniffer,
    first_out_of_band,
    hold,
    min_jerk,
    raw_request,
    realtime,
    server_process,
)

from marmctl.config import RobotConfig, load_robot_config
from marmctl.errors import CommandRejected, SafetyStop, SdoAbortError
from marmctl.protocol import messages as m
from marmctl.protocol.messages import BrakeStatus, ControlMode, RefFlag, SafetyCause, Status
from marmctl.protocol.states import ClientState, ServerState
from marmctl.server.core import MarmServer
from marmctl.testing import wait_until

PERIOD = 0.004
THRESHOLD = 0.010
BRAKE_ENGAGE_S = 0.040  # configs/marm.yaml simulation.brake_engage_time_ms
MODES = {i: ControlMode.IMPEDANCE if i > 30 else ControlMode.POSITION for i in IDS}
GAINS = {i: IMPEDANCE_GAINS if i > 30 else POSITION_GAINS for i in IDS}
POSITION_ONLY = dict.fromkeys(IDS, ControlMode.POSITION)
POSITION_GAINS_ALL = dict.fromkeys(IDS, POSITION_GAINS)


@pytest.fixture(scope="module")
def config() -> RobotConfig:
    return load_robot_config()


@pytest.fixture
def make_server(config: RobotConfig) -> Iterator[Any]:
    servers: list[MarmServer] = []
    drivers: list[Driver] = []

    def make(**kwargs: Any) -> tuple[MarmServer, Driver]:
        srv = MarmServer(config, sim=True, port=0, switch_interval_s=0.0005, **kwargs)
        servers.append(srv.start())
        drv = Driver(srv.address)
        drivers.append(drv)
        return srv, drv

    try:
        yield make
    finally:
        for d in drivers:
            d.close()
        for s in servers:
            s.close()


def starts(modes: dict[int, ControlMode], gains: dict[int, Any]) -> m.StartMotors:
    return m.StartMotors(tuple(m.MotorStart(i, modes[i], tuple(gains[i])) for i in sorted(modes)))


def sdo_values(d: Driver, obj: str, ids: tuple[int, ...] = IDS) -> dict[int, Any]:
    reply = d.call(m.SdoRead(tuple(m.SdoKey(i, obj) for i in ids)))
    return {r.node_id: r.value for r in reply.data.results}


def ready(d: Driver, period_s: float = PERIOD, modes: dict[int, ControlMode] = MODES,
          gains: dict[int, Any] = GAINS, release: bool = True) -> dict[int, float]:
    """Connect, describe, start, release: the positions the motors start at."""
    d.connect(period_s)
    d.call(m.GetSlavesDescription())
    d.call(starts(modes, gains))
    if release:
        d.call(m.ReleaseBrakes())
    return d.positions()


def drive_states(srv: MarmServer) -> dict[int, str]:
    return {n: srv.emulator.nodes[n].device.state.name for n in IDS}


def emulated_brakes(srv: MarmServer) -> dict[int, BrakeStatus]:
    return {n: BrakeStatus(int(srv.emulator.physics.joint_state(n).brake_status)) for n in IDS}


# --- the figure-6 sequence -------------------------------------------------------------


def test_figure6_sequence_with_the_robot_in_one_process() -> None:
    """The paper's figure 6 with the public client (MarmClient) against ``marmctl server
    --sim``: connect, slave info, start (position and impedance), release (confirmed),
    a move with MULTI_REF, LAST_REF, engage, stop, disconnect — checked on the emulated
    drives' own objects (SDO through the server) and in the telemetry."""
    from marmctl.client import MarmClient, Rate

    def on_all(client: MarmClient, obj: str, ids: tuple[int, ...] = IDS) -> dict[int, Any]:
        return {r.node_id: r.value
                for r in client.sdo_read_many([m.SdoKey(i, obj) for i in ids])}

    safety: list[m.SafetyEvent] = []
    with server_process() as (proc, (host, port)), realtime(), \
            MarmClient(host, port, period_s=PERIOD, client_name="figure6") as client:
        client.register_handler(m.MessageType.SAFETY_EVENT,
                                lambda ev, *_: safety.append(ev))
        info = client.connect()
        assert info.period_s == PERIOD
        desc = client.retrieve_slave_info()
        assert [s.node_id for s in desc.slaves] == [*IDS[:6], 17, *IDS[6:12], 27,
                                                   *IDS[12:], 37, 40, 41]
        j11 = desc.slaves[0]
        assert (j11.device_class, j11.name, j11.bus_position) == ("drive", "arm1_joint1", 0)
        assert (j11.vendor_id, j11.product_code, j11.serial_number) == (
            0x4D41524D, 0x00010402, 0x4D00000B)
        wait_until(lambda: None not in (client.motor_status(), client.ft6(), client.imu(),
                                        client.power()), 2.0, "the telemetry streams")
        assert tuple(int(i) for i in client.motor_status().records["motor_id"]) == IDS

        client.start_motors({i: (MODES[i], GAINS[i]) for i in IDS})
        assert all(w & 0x6F == 0x27 for w in on_all(client, "Statusword").values())
        assert on_all(client, "control_mode") == {i: int(MODES[i]) for i in IDS}
        assert on_all(client, "brake_status") == dict.fromkeys(IDS, int(BrakeStatus.ENGAGED))
        client.release_brakes()
        # the ACK came once the brake status confirmed: the drives say so right now
        assert on_all(client, "brake_status") == dict.fromkeys(IDS, int(BrakeStatus.RELEASED))

        delta = {11: 0.3, 31: -0.25}

        def move() -> dict[int, float] | None:
            """The move from where the joints are; None when a stall of this process
            (a gap between our own references beyond the comm-break allowance) made the
            server stop the robot, as it must."""
            q0 = {int(r["motor_id"]): float(r["link_position_rad"])
                  for r in client.motor_status().records}
            target = min_jerk(q0, delta, 1.0)
            rate = Rate(client.period_s)
            sent = [t0 := time.monotonic()]
            try:
                while (t := time.monotonic() - t0) < 1.4:
                    client.feed_motors(target(t))
                    sent.append(time.monotonic())
                    rate.sleep()
                client.feed_motors(target(1.4), RefFlag.LAST_REF)
            except SafetyStop:
                gap = max(b - a for a, b in itertools.pairwise([*sent, time.monotonic()]))
                if gap <= PERIOD + 0.9 * THRESHOLD:
                    raise  # our stream was in time: the server had no reason to stop
                return None
            return q0

        for _attempt in range(3):
            moved = move()
            if moved is not None:
                break
            safety.clear()  # the stall's COMM_BREAK: start again, as an operator would
            client.start_motors({i: (MODES[i], GAINS[i]) for i in IDS})
            client.release_brakes()
        assert moved is not None, "this process stalled on every attempt"
        q0 = moved
        wait_until(lambda: client.server_status().state == ServerState.MOTORS_STARTED, 1.0,
                   "MOTORS_STARTED after LAST_REF")
        q = on_all(client, "measurements.link_position_rad", (11, 31, 21))
        for joint, dq in delta.items():
            assert q[joint] - q0[joint] == pytest.approx(dq, abs=0.05), (joint, q, q0)
        assert q[21] == pytest.approx(q0[21], abs=0.02)  # held where it was
        assert client.read_sdo(11, "reference_feedback.position_ref_rad") == pytest.approx(
            q0[11] + 0.3, abs=1e-5)
        motor11 = client.motor(11)
        assert motor11 is not None
        assert motor11.link_position_rad - q0[11] > 0.2  # the telemetry shows the move
        assert motor11.cia402_state == m.Cia402State.OPERATION_ENABLED

        client.engage_brakes()
        assert on_all(client, "brake_status") == dict.fromkeys(IDS, int(BrakeStatus.ENGAGED))
        client.stop_motors()
        assert all(w & 0x6F != 0x27 for w in on_all(client, "Statusword").values())
        client.stop_client()  # DISCONNECT
        assert client.state == ClientState.IDLE
        # quiet by default: the ready line only
        assert re.fullmatch(r"marmctl server listening on udp://127\.0\.0\.1:\d+ "
                            r"\(sim: 23 nodes; realtime process \d+\)", proc.lines[0]), \
            proc.lines
        assert not [line for line in proc.lines if "[info]" in line]
    assert safety == []


EDGE_RUN_S = 60.0


@pytest.mark.timeout(EDGE_RUN_S + 90)
def test_marmclient_at_500_hz_with_rate_streams_60_s_without_a_rate_trip() -> None:
    """A new user's 500 Hz loop: ``MarmClient(period_s=0.002)``, start, release, then
    ``feed_motors`` + the default :class:`Rate` (catch-up) for 60 s against ``marmctl
    server --sim``: the rate check at the band's edge (2.0 ms) never trips. A COMM_BREAK
    is the right answer when this loaded machine stalls the client or the server's
    process beyond the comm-break allowance (measured: load average 10 on 2 cores, the
    unchanged server too): then the motors are started again and the run goes on, at
    most 4 times."""
    from marmctl.client import MarmClient, Rate

    period = 0.002
    safety: list[m.SafetyEvent] = []
    stalls = 0
    streamed = 0.0
    with server_process() as (_proc, (host, port)), realtime(), \
            MarmClient(host, port, period_s=period, client_name="edge") as client:
        client.register_handler(m.MessageType.SAFETY_EVENT,
                                lambda ev: safety.append(ev.event))
        client.connect()
        client.retrieve_slave_info()

        def start() -> dict[int, float]:
            client.start_motors(dict.fromkeys(IDS, (ControlMode.POSITION, POSITION_GAINS)))
            client.release_brakes()
            return {int(r["motor_id"]): float(r["link_position_rad"])
                    for r in client.motor_status().records}

        q0 = start()
        rate = Rate(client.period_s)
        t_start = time.monotonic()
        while time.monotonic() - t_start < EDGE_RUN_S and stalls < 5:
            try:
                client.feed_motors(q0)
            except SafetyStop:
                assert SafetyCause.COMM_BREAK in [e.cause for e in safety], safety
                stalls += 1
                q0 = start()
                rate.reset()
                continue
            streamed += period
            rate.sleep()
        client.feed_motors(q0, RefFlag.LAST_REF)
        status = client.get_server_status()
        client.engage_brakes()
        client.stop_motors()
    assert status.rate_violations == 0, [e.detail for e in safety]
    # (references already on their way when a comm break stopped the motors: refused)
    assert [e.cause for e in safety if e.cause not in (SafetyCause.COMM_BREAK,
                                                       SafetyCause.REF_REJECTED)] == []
    assert stalls < 5 and streamed >= 0.8 * EDGE_RUN_S, (stalls, streamed)


def test_verbose_logging_in_the_spirit_of_figure_8() -> None:
    with server_process(global_args=["-v"]) as (proc, address):
        d = Driver(address)
        try:
            q0 = ready(d, PERIOD, {11: ControlMode.POSITION}, {11: POSITION_GAINS})
            d.stream(PERIOD, 0.5, hold(q0), {11: ControlMode.POSITION}, {11: POSITION_GAINS},
                     last=True)
            if d.session.state in (ClientState.MOTORS_STARTED, ClientState.MOTORS_CONTROLLED):
                d.call(m.StopMotors())  # (unless a stall of this machine stopped them)
            d.call(m.Disconnect())
        finally:
            d.close()
        proc.terminate()  # SIGTERM: a clean exit
        assert proc.wait(10) == 0
    text = "\n".join(proc.lines)
    stamp = r"\d\d:\d\d:\d\d\.\d{3} \[server\] \[info\] "
    for wanted in ("REPL REQ : CONNECT", "REPL REQ : START_MOTORS",
                   "send request reply START_MOTORS OK", r"mean refs freq mean 0\.00[34]\d+",
                   "state MOTORS_STARTED -> MOTORS_CONTROLLED"):
        assert re.search(stamp + wanted, text), wanted
    assert "REPL REQ : SET_MOTOR_REFS" not in text  # per reference only with -vv


# --- the rig with the emulator in its own process ----------------------------------------


class Rig:
    """Emulator process + server process on its marmsim bus + a listener on that bus."""

    def __init__(self) -> None:
        self.emulator = EmulatorProcess()
        self._server = server_process("--bus", f"marmsim:{self.emulator.channel}", sim=False,
                                      global_args=["-v"])
        self.proc, self.address = self._server.__enter__()
        self.sniffer = Sniffer(self.emulator.join())

    def log_tail(self, n: int = 40) -> str:
        """The server's last log lines (it runs with -v), for failure messages."""
        return "\n".join(line for line in self.proc.lines[-n:])

    def close(self) -> None:
        self.sniffer.close()
        self._server.__exit__(None, None, None)
        self.emulator.close()


@pytest.fixture(scope="module")
def rig() -> Iterator[Rig]:
    # The listener handles every frame of the bus (~21000/s at 500 Hz) in this process:
    # with the default 5 ms switch interval the client threads would wait that long for
    # the GIL at every wake-up, and miss the comm-break allowance.
    switch = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    r = Rig()
    try:
        yield r
    finally:
        r.close()
        sys.setswitchinterval(switch)


@pytest.fixture
def rig_driver(rig: Rig) -> Iterator[Driver]:
    d = Driver(rig.address)
    try:
        yield d
    finally:
        state = d.session.state
        if state != ClientState.IDLE:
            with contextlib.suppress(Exception):
                if state in (ClientState.MOTORS_STARTED, ClientState.MOTORS_CONTROLLED):
                    d.call(m.StopMotors())  # leave the rig as the next test expects it
                d.call(m.Disconnect())
        d.close()


def _controlled_statuses_during(d: Driver, since: float) -> tuple[m.ServerStatus,
                                                                  m.ServerStatus]:
    """The first and the last status in MOTORS_CONTROLLED received since ``since``."""
    controlled = [s for t, s in d.got.statuses
                  if t >= since and s.state == ServerState.MOTORS_CONTROLLED]
    assert controlled, "no status in MOTORS_CONTROLLED while streaming"
    return controlled[0], controlled[-1]


def test_references_at_225_and_500_hz_run_without_a_trip(rig: Rig, rig_driver: Driver) -> None:
    """1.6 s of references for 18 motors at each end of the allowed band: no safety event.

    A run is judged only if the test client kept its pace: when this (shared, loaded)
    machine stalls the client itself for longer than the comm-break threshold, the
    server stopping the robot is the right answer, so that run is done again (at most
    three times). So is a run whose comm break saw a longer silence than the client left
    (the server's receive path held up by the machine). Any other trip fails the test;
    three disturbed runs skip it."""
    d = rig_driver
    q0 = ready(d, 1.0 / 225.0, POSITION_ONLY, POSITION_GAINS_ALL)
    for rate_hz in (225.0, 500.0):
        period = 1.0 / rate_hz
        d.call(m.SetPeriod(period))
        for _attempt in range(3):
            d.got.safety.clear()
            since = time.monotonic()
            times = d.stream(period, 1.6, hold(q0), POSITION_ONLY, POSITION_GAINS_ALL,
                             last=True)
            gap = max(b - a for a, b in itertools.pairwise(times))
            kept_pace = gap < THRESHOLD and len(times) >= 0.95 * 1.6 * rate_hz
            # a comm break that saw a longer silence than the client left, by more than a
            # period: the server's own receive path was held up (its processes starved
            # on this 2-core machine), as a stalled client is a stall of the machine
            silence = max((e.figures.get("detected_after_s", e.figures.get("silence_s", 0.0))
                           for _, e in d.got.safety if e.cause == SafetyCause.COMM_BREAK),
                          default=0.0)
            disturbed = not kept_pace or silence > gap + period
            if not d.got.safety or not disturbed:
                break
            if _attempt == 2:
                pytest.skip(f"this machine disturbed all 3 runs at {rate_hz:.0f} Hz (largest "
                            f"send gap {gap * 1e3:.1f} ms, the server saw "
                            f"{silence * 1e3:.1f} ms): {d.got.safety}")
            # the client stalled, the server (rightly) stopped the robot: once more
            d.wait_for(lambda: d.session.state == ClientState.MOTORS_STOPPED, 2.0,
                       "the client in MOTORS_STOPPED")
            d.call(starts(POSITION_ONLY, POSITION_GAINS_ALL))
            d.call(m.ReleaseBrakes())
            q0 = d.positions()  # resume from where the robot is (no jump after a trip)
        assert d.got.safety == [], (d.got.safety, f"largest send gap {gap * 1e3:.1f} ms",
                                    rig.log_tail())
        assert times[-1] - times[0] >= 1.5
        before, st = _controlled_statuses_during(d, since)
        assert st.ref_window == 100
        # the server's rolling mean is the client's own pace over the same 100 sends
        # (the client skips a slot it is late for: a loaded machine makes it > period)
        arrived = next(t for t, s in d.got.statuses if s is st)
        sent = [t for t in times if t <= arrived + (time.time() - time.monotonic())]
        window = sent[-(st.ref_window + 1):]
        client_mean = (window[-1] - window[0]) / (len(window) - 1)
        assert st.ref_period_mean_s == pytest.approx(client_mean, rel=0.05), period
        if kept_pace:
            assert st.ref_period_mean_s == pytest.approx(period, rel=0.1)
        assert st.rate_violations == before.rate_violations
        assert st.comm_breaks == before.comm_breaks
        assert st.refs_rejected == before.refs_rejected
        d.wait_for(lambda: d.last_status().state == ServerState.MOTORS_STARTED, 1.0,
                   "MOTORS_STARTED after LAST_REF")
    d.call(m.EngageBrakes())
    d.call(m.StopMotors())


@pytest.mark.parametrize("period_s", [0.005, 0.0046, 0.0019])
def test_rates_outside_the_band_trip_the_rate_check_once_the_window_is_full(
        rig: Rig, rig_driver: Driver, period_s: float) -> None:
    """200 Hz, and steady streams just outside the band at both ends (4.6 ms, 1.9 ms)."""
    d = rig_driver
    q0 = ready(d, PERIOD, POSITION_ONLY, POSITION_GAINS_ALL)
    for _attempt in range(3):  # a stall of this machine longer than the comm-break
        d.got.safety.clear()   # allowance stops the robot first: then once more
        times = d.stream(period_s, 1.5, hold(q0), POSITION_ONLY, POSITION_GAINS_ALL,
                         stop=lambda: bool(d.got.safety))
        d.wait_for(lambda: bool(d.got.safety), 2.0, "a safety event")
        gap = max(b - a for a, b in itertools.pairwise(times))
        if d.got.safety[0][1].cause == SafetyCause.RATE_DEGRADED or \
                gap < period_s + THRESHOLD:
            break
        d.wait_for(lambda: d.session.state == ClientState.MOTORS_STOPPED, 2.0,
                   "the client in MOTORS_STOPPED")
        d.call(starts(POSITION_ONLY, POSITION_GAINS_ALL))
        d.call(m.ReleaseBrakes())
        q0 = d.positions()  # resume from where the robot is (no jump after a trip)
    ev = d.wait_safety(SafetyCause.RATE_DEGRADED)
    assert d.got.safety[0][1] is ev, d.got.safety
    assert ev.action == m.SafetyAction.RECOVERY and ev.state == ServerState.MOTORS_STOPPED
    assert ev.figures["ref_period_mean_s"] == pytest.approx(period_s, rel=0.05)
    assert ev.figures["ref_period_fitted_s"] == pytest.approx(period_s, rel=0.05)
    assert ev.figures["window"] == 100
    # the 101st reference completes the window of 100 intervals: not one before, and
    # the trip follows the first window that is out of band by the client's own send
    # times (101 for a steady stream; later when this machine made the client skip
    # slots, which brings a 1.9 ms stream's mean back into the band). The client hears
    # of the trip within ~10 ms, plus one cycle of the realtime process (it reads the
    # references from shared memory once per cycle).
    due = first_out_of_band(times)
    assert due is not None, ("the client's own stream never left the band", len(times))
    assert 101 <= len(times) <= due + math.ceil((0.010 + PERIOD) / period_s), \
        (len(times), due)
    # (references sent before the client saw the event are refused: REF_REJECTED)
    assert [e.cause for _, e in d.got.safety
            if e.cause != SafetyCause.REF_REJECTED] == [SafetyCause.RATE_DEGRADED]
    # on the bus: every drive commanded to engage, then every brake status ENGAGED
    # (the client may hear of the trip before the sniffer's thread has read the frames)
    wait_until(lambda: rig.sniffer.first(0x200, 2, after=times[99]) is not None, 1.0,
               "a brake engage command for every drive on the bus")
    t_cmd = rig.sniffer.first(0x200, 2, after=times[99])
    assert t_cmd is not None
    wait_until(lambda: rig.sniffer.first(0x180, 2, after=t_cmd) is not None, 1.0,
               "brake status ENGAGED on the bus")
    words = sdo_values(d, "Statusword")
    assert all(w & 0x6F != 0x27 for w in words.values()), words
    # no automatic resume: references are refused, the state stays MOTORS_STOPPED
    rec = m.make_records(m.MOTOR_REF_DTYPE, 18, motor_id=IDS, control_mode=0x3B,
                         position_ref_rad=[q0[i] for i in IDS], gains=[POSITION_GAINS] * 18)
    d.sock.sendto(raw_request(d._codec, m.SetMotorRefs(RefFlag.MULTI_REF, rec), 50000,
                              d.session.session_id), d.address)
    rejected = d.wait_safety(SafetyCause.REF_REJECTED)
    assert "MOTORS_STOPPED" in rejected.detail
    time.sleep(0.3)
    assert d.last_status().state == ServerState.MOTORS_STOPPED
    # motors must be started again explicitly
    d.call(starts(POSITION_ONLY, POSITION_GAINS_ALL))
    d.call(m.StopMotors())


def test_comm_break_engages_the_brakes_on_the_bus(rig: Rig, rig_driver: Driver) -> None:
    d = rig_driver
    q0 = ready(d, PERIOD, POSITION_ONLY, POSITION_GAINS_ALL)
    times = d.stream(PERIOD, 0.6, hold(q0), POSITION_ONLY, POSITION_GAINS_ALL)
    last = times[-1]
    ev = d.wait_safety(SafetyCause.COMM_BREAK)
    assert ev.action == m.SafetyAction.RECOVERY and ev.state == ServerState.MOTORS_STOPPED
    assert ev.figures["threshold_s"] == THRESHOLD
    wait_until(lambda: rig.sniffer.first(0x180, 2, after=last) is not None, 1.0,
               "brake status ENGAGED on the bus")
    t_cmd = rig.sniffer.first(0x200, 2, after=last)
    t_engaged = rig.sniffer.first(0x180, 2, after=last)
    assert t_cmd is not None and t_engaged is not None
    # silence of period + threshold, detected within a cycle, on the next RPDOs
    assert t_cmd - last <= PERIOD + THRESHOLD + 2 * PERIOD, t_cmd - last
    # then the drives' part: the brake engage time from the command, and the TPDO of a
    # SYNC after it (the emulator's physics steps at its own pace: 3 periods)
    assert t_engaged - t_cmd <= BRAKE_ENGAGE_S + 3 * PERIOD, (t_cmd - last, t_engaged - last)
    d.wait_for(lambda: d.last_status().state == ServerState.MOTORS_STOPPED, 1.0,
               "MOTORS_STOPPED")


def test_a_dropped_drive_stops_everything_safely(rig: Rig, rig_driver: Driver) -> None:
    """Motors started, brakes released (holding position, no reference stream, so that
    nothing but the lost drive can stop them): drive 23 drops off the bus."""
    d = rig_driver
    ready(d, PERIOD, POSITION_ONLY, POSITION_GAINS_ALL)
    others = tuple(i for i in IDS if i != 23)
    dropped = time.time()
    try:
        assert rig.emulator.command("drop_node 23").startswith("ok")
        ev = d.wait_safety(SafetyCause.NODE_LOST, timeout_s=2.0)
        assert [e.cause for _, e in d.got.safety] == [SafetyCause.NODE_LOST]
        assert ev.node_id == 23 and ev.action == m.SafetyAction.RECOVERY
        assert ev.state == ServerState.MOTORS_STOPPED
        assert "no heartbeat" in ev.detail
        wait_until(lambda: rig.sniffer.first(0x180, 2, after=dropped, nodes=others)
                   is not None, 1.0, "the other brakes ENGAGED on the bus")
        assert rig.sniffer.first(0x200, 2, after=dropped, nodes=others) is not None
    finally:
        rig.emulator.command("restore_node 23")
    words = sdo_values(d, "Statusword", others)
    assert all(w & 0x6F != 0x27 for w in words.values()), words


# --- sessions, states, the reply cache (embedded emulator) -------------------------------


def test_a_second_controller_gets_busy(make_server: Any) -> None:
    srv, first = make_server()
    first.session.client_name = "alpha"
    first.connect(PERIOD)
    second = Driver(srv.address, name="beta")
    try:
        failure = second.fail(m.Connect(PERIOD, "beta"))
        assert isinstance(failure.error, CommandRejected)
        assert failure.error.status == Status.BUSY
        assert "alpha" in failure.error.reason
    finally:
        second.close()
    assert first.call(m.Ping()).ok
    assert srv.session.state == ServerState.CONNECTED


def test_a_command_in_the_wrong_state_is_refused_and_changes_nothing(make_server: Any) -> None:
    srv, d = make_server()
    d.connect(PERIOD)
    data = raw_request(d._codec, starts(POSITION_ONLY, POSITION_GAINS_ALL), 1000,
                       d.session.session_id)
    d.sock.sendto(data, d.address)
    d.wait_for(lambda: any(r.re == 1000 for r in d.raw_replies), 2.0, "the NACK")
    nack = next(r for r in d.raw_replies if r.re == 1000)
    assert nack.status == Status.WRONG_STATE and nack.state == ServerState.CONNECTED
    assert nack.allowed == (ServerState.SLAVES_DESCRIBED, ServerState.MOTORS_STOPPED)
    assert "CONNECTED" in nack.reason and "SLAVES_DESCRIBED, MOTORS_STOPPED" in nack.reason
    assert srv.session.state == ServerState.CONNECTED
    assert set(drive_states(srv).values()) == {"SWITCH_ON_DISABLED"}


class CountingHandler:
    """Counts the commands that reach the server's handler."""

    def __init__(self, server: MarmServer) -> None:
        self.server = server
        self.calls: list[tuple[m.MessageType, int]] = []

    def handle_command(self, request: Any) -> Any:
        self.calls.append((request.cmd, request.seq))
        return self.server.handle_command(request)

    def handle_references(self, refs: Any, peer: Any, now: float) -> Any:
        return self.server.handle_references(refs, peer, now)


def test_a_retried_request_is_answered_from_the_cache(make_server: Any) -> None:
    srv, d = make_server()
    d.connect(PERIOD)
    d.call(m.GetSlavesDescription())
    counting = CountingHandler(srv)
    srv.session.handler = counting
    sid = d.session.session_id
    leds = raw_request(d._codec, m.SetLeds((11,), True), 2000, sid)
    d.sock.sendto(leds, d.address)
    d.wait_for(lambda: sum(r.re == 2000 for r in d.raw_replies) == 1, 2.0, "the ACK")
    d.sock.sendto(leds, d.address)  # the same bytes again: a retransmission
    d.wait_for(lambda: sum(r.re == 2000 for r in d.raw_replies) == 2, 2.0, "the cached ACK")
    first, again = (r for r in d.raw_replies if r.re == 2000)
    assert first == again and first.ok
    assert counting.calls == [(m.MessageType.SET_LEDS, 2000)]
    wait_until(lambda: int(srv.emulator.nodes[11].store.get((0x2008, 0))) == 1, 1.0, "LED on")
    # a slow command retried while it runs: dropped, then answered once, executed once
    start = raw_request(d._codec, starts(POSITION_ONLY, POSITION_GAINS_ALL), 2001, sid)
    d.sock.sendto(start, d.address)
    d.sock.sendto(start, d.address)
    d.wait_for(lambda: any(r.re == 2001 for r in d.raw_replies), 5.0, "the START ACK")
    assert next(r for r in d.raw_replies if r.re == 2001).ok
    time.sleep(0.1)
    d.sock.sendto(start, d.address)
    d.wait_for(lambda: sum(r.re == 2001 for r in d.raw_replies) == 2, 2.0, "the cached ACK")
    assert [c for c in counting.calls if c[1] == 2001] == [(m.MessageType.START_MOTORS, 2001)]
    assert set(drive_states(srv).values()) == {"OPERATION_ENABLED"}


def test_quit_is_refused_unless_allowed(make_server: Any) -> None:
    srv, d = make_server()
    d.connect(PERIOD)
    failure = d.fail(m.QuitServer())
    assert isinstance(failure.error, CommandRejected)
    assert failure.error.status == Status.NOT_ALLOWED
    assert not srv.quit_requested and d.call(m.Ping()).ok
    with server_process("--allow-quit") as (proc, address):
        other = Driver(address)
        try:
            other.connect(PERIOD)
            assert other.call(m.QuitServer()).ok
            assert proc.wait(10) == 0
        finally:
            other.close()


def test_disconnect_while_motors_run_stops_them_first(make_server: Any) -> None:
    srv, d = make_server()
    ready(d, PERIOD, POSITION_ONLY, POSITION_GAINS_ALL)
    assert emulated_brakes(srv) == dict.fromkeys(IDS, BrakeStatus.RELEASED)
    assert d.call(m.Disconnect()).state == ServerState.IDLE
    assert "OPERATION_ENABLED" not in drive_states(srv).values()
    wait_until(lambda: emulated_brakes(srv) == dict.fromkeys(IDS, BrakeStatus.ENGAGED), 1.0,
               "brakes engaged")


def test_a_silent_client_with_motors_on_is_stopped_and_dropped(make_server: Any) -> None:
    srv, d = make_server(client_silence_s=0.3)
    ready(d, PERIOD, POSITION_ONLY, POSITION_GAINS_ALL)
    ev = d.wait_safety(SafetyCause.COMM_BREAK, timeout_s=2.0)
    assert "client silent" in ev.detail and ev.action == m.SafetyAction.RECOVERY
    wait_until(lambda: srv.session.state == ServerState.IDLE, 1.0, "IDLE")
    assert srv.session.controller is None
    wait_until(lambda: "OPERATION_ENABLED" not in drive_states(srv).values(), 1.0,
               "drives disabled")


def test_bad_references_are_rejected_counted_and_never_applied(make_server: Any) -> None:
    srv, d = make_server()
    arm1 = {i: ControlMode.POSITION for i in IDS[:6]}
    q0 = ready(d, PERIOD, arm1, dict.fromkeys(IDS[:6], POSITION_GAINS), release=False)
    sid = d.session.session_id
    seq = iter(range(3000, 4000))

    def send(rec: Any, flags: RefFlag = RefFlag.LAST_REF) -> None:
        d.sock.sendto(raw_request(d._codec, m.SetMotorRefs(flags, rec), next(seq), sid),
                      d.address)

    def ref(**cols: Any) -> Any:
        base = {"motor_id": [11], "control_mode": 0x3B, "position_ref_rad": [q0[11]],
                "gains": [POSITION_GAINS]}
        base.update(cols)
        return m.make_records(m.MOTOR_REF_DTYPE, 1, **base)

    cases = [
        (ref(position_ref_rad=[3.5]), "outside the joint limits"),
        (ref(velocity_ref_rad_s=[50.0]), "velocity_ref_rad_s"),
        (ref(torque_ref_Nm=[1e4]), "torque_ref"),
        (ref(control_mode=int(ControlMode.IMPEDANCE)), "started in POSITION"),
        (ref(motor_id=[21]), "not started"),
        (ref(motor_id=[17]), "17 is not a configured drive"),
    ]
    for rec, why in cases:
        before = len(d.got.safety)
        send(rec)
        d.wait_for(lambda before=before: len(d.got.safety) > before, 2.0, "REF_REJECTED")
        ev = d.got.safety[-1][1]
        assert ev.cause == SafetyCause.REF_REJECTED and why in ev.detail, ev.detail
        time.sleep(0.11)  # one REF_REJECTED event per 0.1 s at most
    assert srv.session.refs_rejected == len(cases)
    feedback = srv.emulator.nodes[11].store.get((0x2009, 1))
    assert float(feedback) == pytest.approx(q0[11], abs=1e-6)  # nothing was applied
    send(ref(position_ref_rad=[q0[11] + 0.01]))  # a good one is applied
    wait_until(lambda: float(srv.emulator.nodes[11].store.get((0x2009, 1)))
               == pytest.approx(q0[11] + 0.01, abs=1e-6), 1.0, "the reference applied")
    assert srv.session.refs_rejected == len(cases)


def test_a_refused_first_reference_leaves_the_comm_break_watchdog_armed(
        make_server: Any) -> None:
    """The first reference of a motion is refused (outside the joint limits): the
    session is in MOTORS_CONTROLLED all the same (the link accepts before the realtime
    process validates), so the watchdog must arm on the first reference it accepts, not
    on the session state the references arrived in. Silence after good references is
    then a comm break, as after any motion."""
    srv, d = make_server(comm_break_threshold_s=0.05)
    arm1 = {i: ControlMode.POSITION for i in IDS[:6]}
    q0 = ready(d, PERIOD, arm1, dict.fromkeys(IDS[:6], POSITION_GAINS))
    sid = d.session.session_id
    seq = iter(range(3000, 4000))

    def send(position: float) -> None:
        rec = m.make_records(m.MOTOR_REF_DTYPE, 1, motor_id=[11], control_mode=0x3B,
                             position_ref_rad=[position], gains=[POSITION_GAINS])
        d.sock.sendto(raw_request(d._codec, m.SetMotorRefs(RefFlag.MULTI_REF, rec),
                                  next(seq), sid), d.address)

    send(3.5)  # outside the joint limits: refused
    ev = d.wait_safety(SafetyCause.REF_REJECTED, 2.0)
    assert "outside the joint limits" in ev.detail
    wait_until(lambda: srv.session.state == ServerState.MOTORS_CONTROLLED, 1.0,
               "MOTORS_CONTROLLED")
    for _ in range(20):  # good references, then silence
        send(q0[11])
        time.sleep(PERIOD)
    ev = d.wait_safety(SafetyCause.COMM_BREAK, 2.0)
    assert ev.action == m.SafetyAction.RECOVERY and "no reference" in ev.detail
    wait_until(lambda: emulated_brakes(srv)[11] == BrakeStatus.ENGAGED, 2.0, "brake engaged")


def test_command_refusals_name_the_problem(make_server: Any) -> None:
    srv, d = make_server()
    d.connect(PERIOD)
    d.call(m.GetSlavesDescription())
    unknown = d.fail(m.StartMotors((m.MotorStart(99, ControlMode.POSITION),)))
    assert unknown.error.status == Status.UNKNOWN_MOTOR and "99" in unknown.error.reason
    srv.emulator.faults.encoder_fault(14)
    faulted = d.fail(starts({i: ControlMode.POSITION for i in IDS[:6]},
                            dict.fromkeys(IDS[:6], POSITION_GAINS)))
    assert faulted.error.status == Status.TIMEOUT
    assert "14 fault" in faulted.error.reason and "LINK_ENCODER" in faulted.error.reason
    assert "11 " not in faulted.error.reason  # only the drive that did not enable
    wait_until(lambda: "OPERATION_ENABLED" not in drive_states(srv).values(), 1.0,
               "the others brought back")
    assert srv.session.state == ServerState.SLAVES_DESCRIBED


def test_sdo_through_the_server(make_server: Any) -> None:
    srv, d = make_server()
    d.connect(PERIOD)
    reply = d.call(m.SdoRead((m.SdoKey(11, "Statusword"), m.SdoKey(11, "gains.gain_1"),
                              m.SdoKey(12, "0x1008"))))
    values = [r.value for r in reply.data.results]
    assert values[1:] == [200.0, "MARM joint drive"]
    bad = d.fail(m.SdoRead((m.SdoKey(11, "no_such_object"),)))
    assert bad.error.status == Status.BAD_REQUEST and "no_such_object" in bad.error.reason
    assert d.call(m.SdoWrite((m.SdoAssignment(11, "user_data.int32_value", -5),))).ok
    assert sdo_values(d, "user_data.int32_value", (11,)) == {11: -5}
    process_data = d.fail(m.SdoWrite((m.SdoAssignment(11, "Controlword", 15),)))
    assert process_data.error.status == Status.NOT_ALLOWED
    limits = d.fail(m.SdoWrite((m.SdoAssignment(11, "calibration.torque_sensor_gain", 3.0),)))
    assert limits.error.status == Status.OUT_OF_RANGE and "0.5..2.0" in limits.error.reason
    srv.emulator.faults.sdo_timeout(12, 0x2030)
    timeout = d.fail(m.SdoRead((m.SdoKey(12, "user_data.int8_value"),)))
    assert isinstance(timeout.error, SdoAbortError) and timeout.error.code == 0x05040000
    info = d.call(m.SdoInfo(40)).data
    assert any(o.name == "imu_temperature_degC" for o in info.objects)
    # joint limits: changed by SDO (motors stopped), used by the next start
    d.call(m.GetSlavesDescription())
    assert d.call(m.SdoWrite((m.SdoAssignment(11, "joint_limits.position_max_rad", 0.5),))).ok
    d.call(starts({11: ControlMode.POSITION}, {11: POSITION_GAINS}))
    assert srv.bridge is not None and srv.bridge.limits[11].position_max_rad == 0.5


def test_after_each_acked_command_the_telemetry_shows_what_it_confirmed(
        make_server: Any) -> None:
    """A command's ACK confirms a state the telemetry shows (brake status, CiA 402 state):
    the server sends the telemetry of the image that confirmed it before the ACK, and the
    client stores it before it wakes the caller. So ``client.motor(j)`` right after
    ``release_brakes()`` reads RELEASED, never the cycle before (the example test failed
    on a clean clone reading ENGAGED there)."""
    from marmctl.client import MarmClient

    srv, _ = make_server()
    ids = (12, 13, 16, 22, 32)
    host, port = srv.address

    def seen(field: str) -> set[int]:
        t = client.motor_status()
        assert t is not None
        rows = t.records[np.isin(t.records["motor_id"], ids)]
        return {int(v) for v in rows[field]}

    with MarmClient(host, port, period_s=PERIOD, client_name="acked") as client:
        client.connect()
        client.retrieve_slave_info()
        for _ in range(8):
            client.start_motors(dict.fromkeys(ids, (ControlMode.POSITION, POSITION_GAINS)))
            assert seen("cia402_state") == {int(m.Cia402State.OPERATION_ENABLED)}
            client.release_brakes(ids)
            assert seen("brake_status") == {int(BrakeStatus.RELEASED)}
            client.engage_brakes(ids)
            assert seen("brake_status") == {int(BrakeStatus.ENGAGED)}
            client.stop_motors()
            assert int(m.Cia402State.OPERATION_ENABLED) not in seen("cia402_state")


def _os_thread_names(pid: int) -> set[str]:
    names = set()
    for tid in os.listdir(f"/proc/{pid}/task"):
        with contextlib.suppress(OSError), open(f"/proc/{pid}/task/{tid}/comm") as f:
            names.add(f.read().strip())
    return names


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="thread names in /proc")
def test_the_servers_threads_carry_their_names_into_the_operating_system() -> None:
    """``top -H`` and profilers tell the server's threads apart: each has its name (its
    first 15 bytes) in the OS too, and each process is named after its part."""
    link_names = {"marm-server", "marm-server-rx", "marm-server-rea"}
    realtime_names = {"marm-realtime", "marm-master-cyc", "marm-master-hea", "marm-rt-worker",
                      "marm-rt-pipe"}
    with server_process() as (proc, _):
        # (the other child is multiprocessing's resource tracker)
        realtime = [int(c) for c in os.listdir("/proc") if c.isdigit()
                    and _parent_of(int(c)) == proc.pid and "spawn_main" in _cmdline(int(c))]
        assert len(realtime) == 1, realtime
        # a thread names itself when it first runs: on a loaded machine, after the
        # server says it listens
        deadline = time.monotonic() + 10.0
        while not (link_names <= (link := _os_thread_names(proc.pid))
                   and realtime_names <= (names := _os_thread_names(realtime[0]))):
            if time.monotonic() > deadline:
                break
            time.sleep(0.05)
    assert link_names <= link, link
    assert realtime_names <= names, names


def _parent_of(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return int(f.read().rsplit(")", 1)[1].split()[1])
    except (OSError, ValueError, IndexError):
        return None


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""
