"""Killing either of the server's two processes while the motors run.

The realtime emulator runs in its own process, ``marmctl server`` on its marmsim bus in
two more (the link process, and the realtime process it started), a
:class:`~marmctl.testing.bus_recorder.BusRecorder` here.

* **The realtime process** is killed (SIGKILL) while the drives are enabled, brakes
  released and references streaming. The server makes every drive consume its heartbeat
  (0x1016:1 = master 0x7F, 2.5 heartbeat periods); this test sends SYNC itself (from just
  before the kill on), so that the drives' SYNC watchdog stays quiet and their only clue
  is the master's missing heartbeat: each drive must leave OPERATION ENABLED by its
  0x6007 reaction (quick stop, the default) and engage its brake, within the consumer
  time plus the brake's engage time, as seen in the TPDOs on the bus. The link process
  reports the loss and ``marmctl server`` exits non-zero. Without the consumer (or
  without the master's heartbeat) the drives would stay enabled with their brakes
  released for as long as somebody sends SYNC.
* **The link process** is killed (SIGKILL) the same way: the realtime process sees no
  more references and makes the comm-break recovery: the RPDOs carry brake engage for
  every drive within period + threshold + 2 periods of the last reference, the brakes
  read ENGAGED, and the realtime process exits (nobody is left to serve)."""

from __future__ import annotations

import contextlib
import itertools
import os
import re
import signal
import threading
import time
from collections.abc import Callable

import can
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

from marmctl.master.master import CONSUMER_TIME_PERIODS, MASTER_NODE_ID
from marmctl.protocol import messages as m
from marmctl.protocol.messages import BrakeStatus, ControlMode
from marmctl.protocol.states import ClientState
from marmctl.server.robot import BRAKE_ENGAGE

pytestmark = pytest.mark.timeout(120)

PERIOD = 0.004
HEARTBEAT_S = 0.100  # configs/marm.yaml bus.heartbeat_period_ms
CONSUMER_S = CONSUMER_TIME_PERIODS * HEARTBEAT_S
BRAKE_ENGAGE_S = 0.040  # configs/marm.yaml simulation.brake_engage_time_ms
#: the heartbeat may have come up to one period before the kill; the drives check in
#: their physics step (a period) and the TPDO of the next SYNC shows it
MARGIN_S = HEARTBEAT_S + 0.050
THRESHOLD_S = 0.010  # configs/marm.yaml safety.comm_break_threshold_ms
SYNC_WATCHDOG_S = 0.100  # the emulated drives' SYNC watchdog


def _realtime_pid(rig: ServerRig) -> int:
    """The realtime process of the rig's server (its ready line names it)."""
    for line in rig.proc.lines:
        found = re.search(r"^marmctl server listening on .*realtime process (\d+)", line)
        if found is not None:
            return int(found.group(1))
    raise AssertionError(rig.log_tail())


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (its parent, killed, has not reaped it) is gone too
    with contextlib.suppress(OSError), open(f"/proc/{pid}/stat") as stat:
        return stat.read().rsplit(")", 1)[1].split()[0] != "Z"
    return False


def _moving(rig: ServerRig, d: Driver, sent: list[float],
            before: Callable[[], None] = lambda: None) -> threading.Event:
    """Motors started and held (then ``before()``), controlled, references streaming
    (their send times into ``sent``); the returned event stops the stream."""
    q0 = ready_holding(d, PERIOD)
    before()
    for _attempt in range(3):  # a stall of this machine may stop the motion
        stop = threading.Event()

        def target(t: float, q: dict[int, float] = q0) -> dict[int, float]:
            # each reference a little further (2e-5 rad): the RPDOs show which one the
            # realtime process applied last
            sent.append(time.time())
            return {i: v + 2e-5 * len(sent) for i, v in q.items()}

        def stream(stop: threading.Event = stop) -> None:
            with contextlib.suppress(OSError):  # the server is gone: sends fail
                d.stream(PERIOD, 3.0, target, dict.fromkeys(IDS, ControlMode.POSITION),
                         dict.fromkeys(IDS, POSITION_GAINS), stop=stop.is_set)

        streaming = threading.Thread(target=stream, daemon=True)
        streaming.start()
        time.sleep(0.5)
        if d.session.state == ClientState.MOTORS_CONTROLLED:
            return stop
        stop.set()
        streaming.join(5)
        d.wait_for(lambda: d.session.state == ClientState.MOTORS_STOPPED, 2.0,
                   "the client in MOTORS_STOPPED")
        q0 = start_holding(d)
    raise AssertionError(f"the motion did not start: {rig.log_tail()}")


def test_killing_the_link_process_makes_the_realtime_process_brake() -> None:
    with server_rig() as rig:
        d = Driver(rig.address)
        try:
            rt = _realtime_pid(rig)
            sent: list[float] = []
            stop = _moving(rig, d, sent)
            assert _alive(rt)
            time.sleep(0.1)
            t_kill = time.time()
            rig.proc.kill()  # the link process: `marmctl server` itself
            rig.proc.wait(5)
            time.sleep(0.5)
            stop.set()
            rec = rig.recorder
            since = t_kill - 0.2  # references streamed (brakes released) from 0.6 s before
            t_brakes = rec.first_all(rec.rpdo_after(since), lambda f: f.brake == BRAKE_ENGAGE,
                                     since)
            assert t_brakes is not None, rec.rpdo_after(t_kill)[-5:]
            # the last reference the realtime process applied: the RPDO that first carried
            # it (the last references sent may have died unread with the link, or waited
            # in its socket while this machine held the link up)
            frames = rec.rpdos(IDS[0], since, t_brakes)
            changes = [b.t for a, b in itertools.pairwise(frames)
                       if b.position_ref != a.position_ref]
            assert changes, frames[-5:]
            last = changes[-1]
            assert t_brakes - last <= PERIOD + THRESHOLD_S + 2 * PERIOD, (
                t_brakes - last, t_kill - last,
                [line for line in rig.proc.lines if "[realtime]" in line][-6:])
            engaged = rec.first_all(rec.tpdo_after(t_brakes),
                                    lambda f: f.brake_status == int(BrakeStatus.ENGAGED),
                                    t_brakes)
            # (how long the emulated brakes take is the emulator process's business: on
            # this shared machine its TPDOs lag now and then; the command is the server's)
            assert engaged is not None
            # the realtime process stopped the drives itself, long before their
            # heartbeat consumers (CONSUMER_S) would have
            disabled = rec.first_all(rec.tpdo_after(last),
                                     lambda f: f.statusword & 0x6F != 0x27, last)
            assert disabled is not None and disabled - last < CONSUMER_S / 2
            deadline = time.monotonic() + 10.0
            while _alive(rt) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert not _alive(rt), f"the realtime process outlived its link: {rig.log_tail()}"
        finally:
            d.close()


def test_killing_the_realtime_process_stops_the_drives_by_their_heartbeat_consumers(
        ) -> None:
    with server_rig() as rig:
        d = Driver(rig.address)
        try:
            rt = _realtime_pid(rig)

            def consumers() -> None:
                reply = d.call(m.SdoRead(tuple(m.SdoKey(i, "0x1016:1") for i in IDS)))
                expected = (MASTER_NODE_ID << 16) | round(CONSUMER_S * 1e3)
                assert {r.node_id: r.value for r in reply.data.results} == dict.fromkeys(
                    IDS, expected)

            sent: list[float] = []
            _moving(rig, d, sent, consumers)
            enabled = rig.recorder.tpdo_after(time.time() - 0.1)
            assert {f.node for f in enabled if f.statusword & 0x6F == 0x27} == set(IDS)
            # SYNC from this test too, from before the kill on (doubled for a moment:
            # the drives do not mind), so no drive ever misses one
            bus = rig.recorder.bus
            stop_sync = threading.Event()

            def sync() -> None:
                deadline = time.monotonic()
                while not stop_sync.is_set():
                    bus.send(can.Message(arbitration_id=0x080, data=b"",
                                         is_extended_id=False))
                    deadline += PERIOD
                    time.sleep(max(0.0, deadline - time.monotonic()))

            syncing = threading.Thread(target=sync, daemon=True)
            syncing.start()
            time.sleep(0.05)
            t_kill = time.time()
            os.kill(rt, signal.SIGKILL)  # the realtime process: the fieldbus master
            # the link process reports the loss and `marmctl server` exits non-zero
            code = rig.proc.wait(10)
            assert code != 0, rig.log_tail()
            time.sleep(0.2)  # the last lines of its stderr
            assert any("realtime process lost" in line for line in rig.proc.lines), \
                rig.log_tail()
            time.sleep(max(0.0, t_kill + CONSUMER_S + 0.6 - time.time()))
            stop_sync.set()
            syncing.join(1.0)
            stopped = rig.recorder.first_all(rig.recorder.tpdo_after(t_kill),
                                             lambda f: f.statusword & 0x6F != 0x27, t_kill)
            braked = rig.recorder.first_all(
                rig.recorder.tpdo_after(t_kill),
                lambda f: f.brake_status == int(BrakeStatus.ENGAGED), t_kill)
            assert stopped is not None and braked is not None, (stopped, braked)
            quick_stop = rig.recorder.first_all(rig.recorder.tpdo_after(t_kill),
                                                lambda f: f.statusword & 0x6F == 0x07, t_kill)
            assert quick_stop is not None  # every drive went through QUICK STOP ACTIVE
            # not the SYNC watchdog (100 ms; this test sends SYNC anyway): the consumer's
            # time had to pass first (its last heartbeat was up to a period before the
            # kill, later when the machine held the producer up)
            assert stopped - t_kill > SYNC_WATCHDOG_S, stopped - t_kill
            assert stopped - t_kill <= CONSUMER_S + MARGIN_S, stopped - t_kill
            assert braked - t_kill <= CONSUMER_S + BRAKE_ENGAGE_S + MARGIN_S, braked - t_kill
        finally:
            d.close()
