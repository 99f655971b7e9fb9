"""Killing the server while the motors run: the emulated drives stop by themselves.

The realtime emulator runs in its own process, ``marmctl server`` on its marmsim bus in
another, a :class:`~marmctl.testing.bus_recorder.BusRecorder` here. The server makes
every drive consume its heartbeat (0x1016:1 = master 0x7F, 2.5 heartbeat periods). The
server process is killed (SIGKILL) while the drives are enabled, brakes released and
references streaming; this test sends SYNC itself (from just before the kill on), so
that the drives' SYNC watchdog stays quiet and their only clue is the master's missing
heartbeat: each drive must leave OPERATION ENABLED by its 0x6007 reaction (quick stop,
the default) and engage its brake, within the consumer time plus the brake's engage
time, as seen in the TPDOs on the bus. The server process is the realtime side here
(one process: the master, the cyclic loop, the UDP link).

Without the consumer (or without the master's heartbeat) the drives would stay enabled
with their brakes released for as long as somebody sends SYNC."""

from __future__ import annotations

import contextlib
import threading
import time

import can
import pytest
from serverkit import (
    IDS,
    POSITION_GAINS,
    Driver,
    hold,
    ready_holding,
    server_rig,
    start_holding,
)

from marmctl.master.master import CONSUMER_TIME_PERIODS, MASTER_NODE_ID
from marmctl.protocol import messages as m
from marmctl.protocol.messages import BrakeStatus, ControlMode
from marmctl.protocol.states import ClientState

pytestmark = pytest.mark.timeout(120)

PERIOD = 0.004
HEARTBEAT_S = 0.100  # configs/marm.yaml bus.heartbeat_period_ms
CONSUMER_S = CONSUMER_TIME_PERIODS * HEARTBEAT_S
BRAKE_ENGAGE_S = 0.040  # configs/marm.yaml simulation.brake_engage_time_ms
#: the heartbeat may have come up to one period before the kill; the drives check in
#: their physics step (a period) and the TPDO of the next SYNC shows it
MARGIN_S = HEARTBEAT_S + 0.050


def test_killing_the_server_stops_the_drives_by_their_heartbeat_consumers() -> None:
    with server_rig() as rig:
        d = Driver(rig.address)
        try:
            q0 = ready_holding(d, PERIOD)
            reply = d.call(m.SdoRead(tuple(m.SdoKey(i, "0x1016:1") for i in IDS)))
            expected = (MASTER_NODE_ID << 16) | round(CONSUMER_S * 1e3)
            assert {r.node_id: r.value for r in reply.data.results} == dict.fromkeys(
                IDS, expected)
            for _attempt in range(3):  # a stall of this machine may stop the motion
                stop = threading.Event()

                def stream(q: dict[int, float] = q0, stop: threading.Event = stop) -> None:
                    with contextlib.suppress(OSError):  # the server is gone: sends fail
                        d.stream(PERIOD, 3.0, hold(q), dict.fromkeys(IDS, ControlMode.POSITION),
                                 dict.fromkeys(IDS, POSITION_GAINS), stop=stop.is_set)

                streaming = threading.Thread(target=stream, daemon=True)
                streaming.start()
                time.sleep(0.5)
                if d.session.state == ClientState.MOTORS_CONTROLLED:
                    break
                stop.set()
                streaming.join(5)
                d.wait_for(lambda: d.session.state == ClientState.MOTORS_STOPPED, 2.0,
                           "the client in MOTORS_STOPPED")
                q0 = start_holding(d)
            assert d.session.state == ClientState.MOTORS_CONTROLLED, rig.log_tail()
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
            rig.proc.kill()
            rig.proc.wait(5)
            time.sleep(CONSUMER_S + 0.6)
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
            # not the SYNC watchdog (100 ms): the consumer's time had to pass first
            assert stopped - t_kill > CONSUMER_S - HEARTBEAT_S, stopped - t_kill
            assert stopped - t_kill <= CONSUMER_S + MARGIN_S, stopped - t_kill
            assert braked - t_kill <= CONSUMER_S + BRAKE_ENGAGE_S + MARGIN_S, braked - t_kill
        finally:
            d.close()
