"""Discovery against the emulated lockstep emulator: all nodes, removed, unknown, mismatched."""

from __future__ import annotations

import time
from pathlib import Path

import can
import pytest
from master_helpers import CONFIG_PATH, ROOT, RawResponder, Rig

from marmctl.config import DeviceClass, RobotConfig, load_robot_config
from marmctl.errors import DiscoveryError
from marmctl.master import Master

EXPECTED_CLASSES = {
    **{a * 10 + j: "drive" for a in (1, 2, 3) for j in range(1, 7)},
    17: "ft6", 27: "ft6", 37: "ft6", 40: "imu", 41: "power_board",
}
PRODUCTS = {"drive": 0x00010402, "ft6": 0x00020006, "imu": 0x00030009,
            "power_board": 0x00040001}
DEVICE_TYPES = {"drive": 0x00020192, "ft6": 0x00000194, "imu": 0x0000019A,
                "power_board": 0x00000191}


def test_discovers_all_23_nodes_under_one_second(rig: Rig) -> None:
    started = time.perf_counter()
    report = rig.master.discover()
    elapsed = time.perf_counter() - started
    assert elapsed < 1.0
    assert report.ok, report.text()
    assert {f.node_id: f.device_class for f in report.found} == EXPECTED_CLASSES
    for found in report.found:
        assert found.identity.vendor_id == 0x4D41524D
        assert found.identity.product_code == PRODUCTS[found.device_class]
        assert found.identity.device_type == DEVICE_TYPES[found.device_class]
        assert found.identity.serial == 0x4D000000 + found.node_id
        assert found.warnings == ()
    assert "23 found, 0 missing, 0 mismatched, 0 unexpected" in report.text()
    report.raise_for_problems()  # no error
    assert report.as_dict()["ok"] is True


def test_removed_node_is_reported_missing(rig: Rig) -> None:
    rig.emulator.faults.drop_node(22)
    report = rig.master.discover()
    assert not report.ok
    assert [m.node_id for m in report.missing] == [22]
    assert "no SDO answer for 0x1000 Device type" in report.missing[0].reason
    assert len(report.found) == 22
    text = report.text()
    assert "missing: node 22 (arm2_joint2, drive, marm_drive.eds)" in text
    with pytest.raises(DiscoveryError, match="missing: node 22") as info:
        report.raise_for_problems()
    assert info.value.report is report


def test_unknown_node_is_reported_unexpected(rig: Rig) -> None:
    identity = {(0x1000, 0): 0x00020192, (0x1018, 1): 0x4D41524D, (0x1018, 2): 0x00010402,
                (0x1018, 3): 0x00010000, (0x1018, 4): 0x12345678}
    responder = RawResponder(rig.channel, 99, identity)
    try:
        report = rig.master.discover()
    finally:
        responder.close()
    assert len(report.found) == 23
    assert [u.node_id for u in report.unexpected] == [99]
    unexpected = report.unexpected[0]
    assert unexpected.seen_via == "SDO"
    assert unexpected.identity is not None and unexpected.identity.serial == 0x12345678
    assert unexpected.matches == "drive (marm_drive.eds)"
    assert "unexpected: node 99 (seen via SDO)" in report.text()


def test_unknown_node_seen_only_by_heartbeat(rig: Rig) -> None:
    bus = can.Bus(interface="virtual", channel=rig.channel, fd=True)
    try:
        bus.send(can.Message(arbitration_id=0x700 + 98, data=b"\x05", is_extended_id=False))
        time.sleep(0.05)
        report = rig.master.discover(scan_unconfigured=False)
    finally:
        bus.shutdown()
    assert [(u.node_id, u.seen_via, u.identity) for u in report.unexpected] == [
        (98, "heartbeat", None)]


def _node_11_as(tmp_path: Path, rest: str) -> RobotConfig:
    """The default topology with node 11 (a drive on the emulator) configured as
    ``{id: 11, class: REST}``."""
    text = CONFIG_PATH.read_text().replace("../eds/", f"{ROOT / 'eds'}/").replace(
        "{id: 11, class: drive, name: arm1_joint1, eds: " + f"{ROOT / 'eds'}/marm_drive.eds}}",
        "{id: 11, class: " + rest + "}")
    path = tmp_path / "robot.yaml"
    path.write_text(text)
    (tmp_path / "urdf").symlink_to(ROOT / "configs" / "urdf")
    return load_robot_config(path)


def test_mismatched_identity_is_reported(rig: Rig, tmp_path: Path) -> None:
    # configure node 11 (a drive on the emulator) as an FT6 sensor
    config = _node_11_as(tmp_path, f"ft6, name: arm1_joint1, eds: {ROOT / 'eds'}/marm_ft6.eds")
    assert config.node(11).device_class is DeviceClass.FT6
    bus = can.Bus(interface="virtual", channel=rig.channel, fd=True)
    try:
        with Master(config, bus) as master:
            report = master.discover()
    finally:
        bus.shutdown()
    assert [m.node_id for m in report.mismatched] == [11]
    mismatch = report.mismatched[0]
    assert mismatch.device_class == "ft6" and mismatch.matches == "drive (marm_drive.eds)"
    assert any("0x1018:2 Product code 0x00010402 (EDS: 0x00020006)" in d
               for d in mismatch.differences)
    line = next(p for p in report.problems() if p.startswith("mismatched"))
    assert "node 11 (arm1_joint1) is configured as ft6 (marm_ft6.eds" in line
    assert "it matches drive (marm_drive.eds)" in line
    assert len(report.found) == 22


@pytest.mark.parametrize("check", [True, False])
def test_a_generic_node_without_identity_check(rig: Rig, tmp_path: Path, check: bool,
                                               caplog: pytest.LogCaptureFixture) -> None:
    # node 11 (a MARM drive on the emulator) configured as a generic device with another
    # vendor's EDS: refused as mismatched, unless the topology says check_identity: false
    servo = tmp_path / "vendor_servo.eds"  # a file of its own: checked once per file
    servo.write_bytes((ROOT / "tests" / "od" / "corpus" / "vendor_servo.eds").read_bytes())
    flag = "" if check else ", check_identity: false"
    config = _node_11_as(tmp_path, f"generic, name: arm1_joint1, eds: {servo}{flag}")
    bus = can.Bus(interface="virtual", channel=rig.channel, fd=True)
    try:
        with Master(config, bus) as master:
            report = master.discover()
            tpdos, rpdos = master.compile_pdos()
    finally:
        bus.shutdown()
    assert 11 not in tpdos and 11 not in rpdos  # no PDOs of a generic device by default
    # the master checked the EDS it loaded and logged what it found
    assert "EDS check: vendor_servo.eds [2001]: unsupported DataType 0x0040 (read as " \
           "DOMAIN)" in [r.getMessage() for r in caplog.records]
    if check:
        assert [m.node_id for m in report.mismatched] == [11]
    else:
        found = next(f for f in report.found if f.node_id == 11)
        assert found.device_class == "generic"
        assert found.identity.vendor_id == 0x4D41524D  # what the device answered
        assert report.mismatched == []
