"""The master over the marmsim bus with the emulator in its own process (realtime mode)."""

from __future__ import annotations

import dataclasses
import threading
import time

import can

from marmctl.config import RobotConfig
from marmctl.master import (
    DriveState,
    Master,
    NodeLost,
    controlword_towards,
    drive_state,
    open_bus,
)
from marmctl.sim_process import SimProcess


def test_realtime_discovery_heartbeat_and_cyclic(config: RobotConfig,
                                                 realtime_emulator: SimProcess) -> None:
    rt_config = dataclasses.replace(config, bus=dataclasses.replace(
        config.bus, interface="marmsim", channel=realtime_emulator.channel))
    bus = open_bus(rt_config.bus)  # the master opens whatever the config names
    assert isinstance(bus, can.BusABC)
    try:
        with Master(rt_config, bus) as master:
            time.sleep(0.2)
            started = time.perf_counter()
            report = master.discover()
            assert time.perf_counter() - started < 1.0
            assert report.ok, report.text()
            assert len(report.found) == 23
            assert master.sdo_read(36, "Identity object.Serial number") == 0x4D000000 + 36
            master.sdo_write(36, "calibration.torque_sensor_gain", 1.5)
            assert master.sdo_read(36, "calibration.torque_sensor_gain") == 1.5

            # a node dropped off the bus is reported lost within 3 heartbeat periods
            lost = threading.Event()
            events: list[NodeLost] = []

            def on_event(event: object) -> None:
                if isinstance(event, NodeLost):
                    events.append(event)
                    lost.set()

            master.subscribe_heartbeat(on_event)
            time.sleep(0.15)
            dropped_at = time.monotonic()
            assert realtime_emulator.inject("drop_node 25") == "ok drop_node 25"
            assert lost.wait(1.0)
            assert events[0].node_id == 25
            assert events[0].detected_at - dropped_at <= 3 * master.heartbeat_period_s(25)
            assert realtime_emulator.inject("restore_node 25") == "ok restore_node 25"

            # the realtime cyclic exchange enables the drives of arm 1 over the RPDOs
            cyclic = master.setup_cyclic(period_s=0.002)
            master.start_operational()
            arm1 = [11, 12, 13, 14, 15, 16]
            sw = cyclic.tpdo_codecs[11].field("Statusword")
            cw = cyclic.outputs.field(11, "Controlword")
            done = threading.Event()

            def enable(image, outputs) -> None:
                states = [drive_state(image.row(n)[sw]) for n in arm1]
                if all(s is DriveState.OPERATION_ENABLED for s in states):
                    done.set()
                for n, state in zip(arm1, states, strict=True):
                    row = outputs.row(n)
                    row[cw] = controlword_towards(state, DriveState.OPERATION_ENABLED, row[cw])

            cyclic.add_hook(enable)
            cyclic.start()
            try:
                assert done.wait(2.0)
                time.sleep(0.5)
            finally:
                cyclic.stop()
            stats = cyclic.stats
            assert stats.cycles > 200
            # timing is the benchmark's business (bench/bench_master.py); on a shared
            # machine a test only checks that the loop keeps going
            assert stats.missed_cycles < stats.cycles // 10
            assert stats.send_errors == 0 and stats.hook_errors == 0
            image = cyclic.image
            assert image is not None
            assert image.get(11, "Statusword") & 0x6F == 0x27
    finally:
        bus.shutdown()
