"""marmctl.testing.bus_recorder: what the master sent and the emulated drives answered,
recorded from a third participant on the same bus (lockstep emulator + master in process)."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import can
import pytest

from marmctl.config import RobotConfig, load_robot_config
from marmctl.errors import MarmError
from marmctl.master import CyclicExchange, Master
from marmctl.testing.bus_recorder import BusRecorder

CONFIG_PATH = Path(__file__).resolve().parents[2] / "configs" / "marm.yaml"


@dataclass
class Rig:
    master: Master
    cyclic: CyclicExchange
    recorder: BusRecorder
    channel: str


@pytest.fixture(scope="module")
def config() -> RobotConfig:
    return load_robot_config(CONFIG_PATH)


@pytest.fixture
def rig(config: RobotConfig) -> Iterator[Rig]:
    from slave_emulators.emulated_robot import EmulatedRobot

    channel = f"recorder-test-{uuid.uuid4().hex[:10]}"
    buses = [can.Bus(interface="virtual", channel=channel, fd=True) for _ in range(2)]
    emulator = EmulatedRobot(CONFIG_PATH, buses[0], mode="lockstep")
    emulator.start()
    master = Master(config, buses[1], sdo_timeout_s=0.5)
    recorder = BusRecorder(can.Bus(interface="virtual", channel=channel, fd=True), config)
    try:
        master.discover(scan_unconfigured=False)
        cyclic = master.setup_cyclic(period_s=0.002)
        master.start_operational()
        yield Rig(master, cyclic, recorder, channel)
    finally:
        recorder.close()
        master.close()
        emulator.stop()
        for bus in buses:
            bus.shutdown()


def test_rpdos_are_decoded_by_their_eds_names(rig: Rig) -> None:
    outputs = rig.cyclic.outputs
    outputs.set(12, "brake_command", 1)
    outputs.set(12, "references.position_ref_rad", 0.25)
    outputs.set(12, "references.velocity_ref_rad_s", -0.5)
    rig.cyclic.run_lockstep(3)

    t = rig.recorder.wait_all("rpdo", lambda f: f.brake == 1, after=0.0, timeout_s=2.0,
                              nodes=[12])
    frame = next(f for f in rig.recorder.rpdos(12, after=0.0) if f.t == t)
    assert frame.position_ref == pytest.approx(0.25)
    assert frame.velocity_ref == pytest.approx(-0.5)
    # the other drives were not told to release their brakes
    assert all(f.brake != 1 for f in rig.recorder.rpdo if f.node != 12)
    assert {f.node for f in rig.recorder.rpdo} == set(rig.recorder.nodes)


def test_tpdos_match_what_the_master_decoded_and_an_sdo_read(rig: Rig) -> None:
    rig.cyclic.run_lockstep(5)
    image = rig.cyclic.image
    assert image is not None
    t_last = rig.recorder.wait_all("tpdo", lambda f: True, after=image.sync_time - 1.0,
                                   timeout_s=2.0)
    assert t_last > 0
    latest = {f.node: f for f in rig.recorder.tpdo}
    assert set(latest) == set(rig.master.config.drive_ids)
    for node in (11, 24, 36):
        frame = latest[node]
        assert frame.statusword == image.get(node, "Statusword")
        assert frame.link_position == pytest.approx(
            image.get(node, "measurements.link_position_rad"))
        assert frame.brake_status == image.get(node, "brake_status")
    # an independent path to the same object: an SDO upload of the statusword
    assert latest[11].statusword == rig.master.sdo.read(11, "Statusword")


def test_syncs_and_sdo_downloads_are_recorded(rig: Rig) -> None:
    rig.recorder.clear()
    rig.cyclic.run_lockstep(10)
    rig.master.sdo.write(11, "user_data.int32_value", 1234)
    rig.master.sdo.write(11, "user_data.int32_value", -7)
    rig.master.sdo.read(11, "user_data.int32_value")  # an upload: not a download

    deadline_cycles = 0
    while len(rig.recorder.syncs) < 10 and deadline_cycles < 100:
        rig.cyclic.run_lockstep(1)
        deadline_cycles += 1
    assert len(rig.recorder.syncs) >= 10
    syncs = list(rig.recorder.syncs)
    assert rig.recorder.max_sync_gap(syncs[0], syncs[-1]) < 1.0
    downloads = []
    for _ in range(50):
        downloads = rig.recorder.sdo_downloads(11, 0x2030, 4)
        if len(downloads) == 2:
            break
        rig.cyclic.run_lockstep(1)
    assert downloads == [1234, (-7) & 0xFFFFFFFF]
    assert rig.recorder.sdo_downloads(12, 0x2030, 4) == []


def test_wait_all_names_the_nodes_when_nothing_matches(rig: Rig) -> None:
    rig.cyclic.run_lockstep(2)
    with pytest.raises(AssertionError, match=r"no rpdo matching on every node \[11, 12\]"):
        rig.recorder.wait_all("rpdo", lambda f: f.brake == 3, after=0.0, timeout_s=0.1,
                              nodes=[11, 12])
    assert rig.recorder.poll_all("rpdo", lambda f: f.brake == 3, 0.0, 0.05) is None


def test_nodes_without_the_drive_objects_are_refused(config: RobotConfig) -> None:
    bus = can.Bus(interface="virtual", channel=f"recorder-bad-{uuid.uuid4().hex[:8]}")
    try:
        with pytest.raises(MarmError, match=r"node 17 has no RPDO 1 in marm_ft6.eds: only drives"):
            BusRecorder(bus, config, nodes=[17])
        with pytest.raises(MarmError, match="node 99 is not in the configuration"):
            BusRecorder(bus, config, nodes=[99])
    finally:
        bus.shutdown()
