"""Tests of marmctl.config: the default topology and every error path."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from marmctl.config import (
    DEFAULT_CONFIG_PATH,
    DeviceClass,
    RobotConfig,
    load_robot_config,
)
from marmctl.errors import ConfigError, MarmError

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_TEXT = (ROOT / "configs" / "marm.yaml").read_text(encoding="utf-8")
EXPECTED_DRIVES = tuple(a * 10 + j for a in (1, 2, 3) for j in range(1, 7))


def _text() -> str:
    """The default config with absolute EDS paths, so it can live in a tmp dir."""
    return DEFAULT_TEXT.replace("../eds/", f"{ROOT / 'eds'}/")


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "robot.yaml"
    path.write_text(text, encoding="utf-8")
    return path


def _line_of(text: str, needle: str) -> int:
    """1-based line of the first line containing needle."""
    for number, line in enumerate(text.splitlines(), start=1):
        if needle in line:
            return number
    raise AssertionError(f"{needle!r} not in text")


def _error(tmp_path: Path, text: str) -> str:
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_robot_config(path)
    message = str(info.value)
    assert message.startswith(str(path)), message
    return message


# --- the default topology ------------------------------------------------------------


def test_default_config() -> None:
    cfg = load_robot_config()
    assert isinstance(cfg, RobotConfig)
    assert cfg.source_path == DEFAULT_CONFIG_PATH
    assert cfg.name == "MARM"
    assert cfg.urdf_path == ROOT / "configs" / "urdf" / "marm.urdf"
    assert len(cfg.nodes) == 23
    assert cfg.drive_ids == EXPECTED_DRIVES
    assert [n.node_id for n in cfg.nodes_of(DeviceClass.FT6)] == [17, 27, 37]
    assert [n.node_id for n in cfg.nodes_of(DeviceClass.IMU)] == [40]
    assert [n.node_id for n in cfg.nodes_of(DeviceClass.POWER_BOARD)] == [41]
    for node in cfg.nodes:
        assert node.eds_path.is_absolute() and node.eds_path.is_file()
        assert node.eds_path.name == {
            DeviceClass.DRIVE: "marm_drive.eds",
            DeviceClass.FT6: "marm_ft6.eds",
            DeviceClass.IMU: "marm_imu.eds",
            DeviceClass.POWER_BOARD: "marm_power_board.eds",
        }[node.device_class]


def test_default_bus_actuators_simulation() -> None:
    cfg = load_robot_config()
    assert cfg.bus.interface == "virtual"
    assert cfg.bus.channel == "marm"
    assert cfg.bus.fd is True
    assert cfg.bus.sync_cob_id == 0x80
    assert cfg.bus.heartbeat_period_ms == 100
    assert sorted(cfg.actuators) == [1, 2, 3, 4, 5, 6]
    assert cfg.actuators[1].armature_kgm2 == 0.30
    assert cfg.actuators[6].torque_constant_Nm_per_A == 2.0
    assert isinstance(cfg.actuators[1].gear_ratio_motor_rad_per_link_rad, float)
    assert cfg.actuator_of(34) is cfg.actuators[4]
    assert cfg.simulation.substeps_per_cycle == 4
    assert cfg.simulation.brake_release_time_ms == 60.0
    assert cfg.simulation.brake_engage_time_ms == 40.0
    assert cfg.simulation.ambient_temperature_degC == 25.0


def test_helpers() -> None:
    cfg = load_robot_config()
    assert cfg.node(23).name == "arm2_joint3"
    assert cfg.node(23).device_class is DeviceClass.DRIVE
    assert cfg.node(27).device_class is DeviceClass.FT6
    assert [cfg.arm_of(i) for i in (11, 16, 17, 21, 37, 40)] == [1, 1, 1, 2, 3, 4]
    assert cfg.node(36).arm == 3
    with pytest.raises(KeyError):
        cfg.node(99)
    with pytest.raises(KeyError):
        cfg.actuator_of(17)


def test_config_is_frozen() -> None:
    cfg = load_robot_config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.name = "other"  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.bus.fd = False  # type: ignore[misc]
    with pytest.raises(TypeError):
        cfg.actuators[1] = cfg.actuators[2]  # type: ignore[index]


def test_env_var_and_str_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = _write(tmp_path, _text().replace("name: MARM", "name: MARM-env"))
    monkeypatch.setenv("MARM_CONFIG", str(path))
    assert load_robot_config().name == "MARM-env"
    assert load_robot_config(str(DEFAULT_CONFIG_PATH)).name == "MARM"  # explicit path wins
    monkeypatch.delenv("MARM_CONFIG")
    assert load_robot_config().source_path == DEFAULT_CONFIG_PATH


def test_paths_are_relative_to_the_yaml(tmp_path: Path) -> None:
    (tmp_path / "eds").mkdir()
    (tmp_path / "eds" / "x.eds").write_text((ROOT / "eds" / "marm_drive.eds").read_text())
    sub = tmp_path / "cfg"
    sub.mkdir()
    text = re.sub(r"eds: \S+\.eds", "eds: ../eds/x.eds", DEFAULT_TEXT)
    path = sub / "robot.yaml"
    path.write_text(text, encoding="utf-8")
    cfg = load_robot_config(path)
    assert cfg.urdf_path == sub / "urdf" / "marm.urdf"
    assert {n.eds_path for n in cfg.nodes} == {tmp_path / "eds" / "x.eds"}


# --- error paths: each message names the file, the line and the key -------------------


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"nope\.yaml: cannot read"):
        load_robot_config(tmp_path / "nope.yaml")


def test_config_error_is_a_marm_error() -> None:
    assert issubclass(ConfigError, MarmError)


def test_invalid_yaml(tmp_path: Path) -> None:
    text = _text().replace("  channel: marm", "  channel: [marm")
    message = _error(tmp_path, text)
    assert "invalid YAML" in message
    assert re.search(r"robot\.yaml:\d+:", message)


def test_empty_file(tmp_path: Path) -> None:
    assert "empty" in _error(tmp_path, "# nothing\n")


def test_unknown_top_level_key(tmp_path: Path) -> None:
    text = _text() + "extras: 1\n"
    message = _error(tmp_path, text)
    assert f":{_line_of(text, 'extras:')}: extras: unknown key" in message


def test_unknown_node_key(tmp_path: Path) -> None:
    text = _text().replace("name: arm1_joint3,", "name: arm1_joint3, colour: red,")
    message = _error(tmp_path, text)
    assert f":{_line_of(text, 'colour')}: nodes[2].colour: unknown key" in message


def test_unknown_actuator_key(tmp_path: Path) -> None:
    text = _text().replace("  4: {armature_kgm2: 0.08,", "  4: {armature_kgm2: 0.08, mass_kg: 1,")
    message = _error(tmp_path, text)
    assert f":{_line_of(text, 'mass_kg')}: actuators[4].mass_kg: unknown key" in message


def test_missing_key(tmp_path: Path) -> None:
    text = _text().replace("  heartbeat_period_ms: 100\n", "")
    message = _error(tmp_path, text)
    # reported at the start of the mapping that lacks it
    assert f":{_line_of(text, 'interface: virtual')}: bus.heartbeat_period_ms: missing key" \
        in message


def test_missing_node_key(tmp_path: Path) -> None:
    text = _text().replace("{id: 40, class: imu, name: base_imu, ", "{id: 40, class: imu, ")
    message = _error(tmp_path, text)
    assert f":{_line_of(text, 'id: 40')}: nodes[21].name: missing key 'name'" in message


def test_missing_section(tmp_path: Path) -> None:
    text = _text().split("simulation:")[0]
    message = _error(tmp_path, text)
    assert "simulation: missing key 'simulation'" in message


@pytest.mark.parametrize(
    ("old", "new", "key", "needle"),
    [
        ("  fd: true", "  fd: sometimes", "bus.fd", "expected true or false"),
        ("  sync_cob_id: 0x80", "  sync_cob_id: '0x80'", "bus.sync_cob_id",
         "expected an integer"),
        ("  sync_cob_id: 0x80", "  sync_cob_id: 0x800", "bus.sync_cob_id", "outside 1..2047"),
        ("  heartbeat_period_ms: 100", "  heartbeat_period_ms: 1.5",
         "bus.heartbeat_period_ms", "expected an integer"),
        ("  heartbeat_period_ms: 100", "  heartbeat_period_ms: true",
         "bus.heartbeat_period_ms", "expected an integer"),
        ("  name: MARM", "  name: [MARM]", "robot.name", "expected a single value"),
        ("{id: 13,", "{id: thirteen,", "nodes[2].id", "expected an integer"),
        ("name: arm1_joint3,", "name: 3,", "nodes[2].name", "expected a non-empty string"),
        ("  substeps_per_cycle: 4", "  substeps_per_cycle: 0",
         "simulation.substeps_per_cycle", "outside 1..1000"),
        ("  brake_engage_time_ms: 40", "  brake_engage_time_ms: soon",
         "simulation.brake_engage_time_ms", "expected a number"),
        ("  3: {armature_kgm2: 0.15,", "  3: {armature_kgm2: -0.15,",
         "actuators[3].armature_kgm2", "outside 0.0..inf"),
        ("link_rad: 100}\n  6:", "link_rad: 0}\n  6:",
         "actuators[5].gear_ratio_motor_rad_per_link_rad", "must be > 0"),
        ("  6: {armature_kgm2", "  7: {armature_kgm2", "actuators[7]", "outside 1..6"),
    ],
)
def test_wrong_type_or_range(tmp_path: Path, old: str, new: str, key: str,
                             needle: str) -> None:
    text = _text()
    assert old in text
    text = text.replace(old, new, 1)
    message = _error(tmp_path, text)
    line = _line_of(text, new.split("\n")[0].strip())
    assert f":{line}: {key}: " in message, message
    assert needle in message, message


def test_nodes_must_be_a_list(tmp_path: Path) -> None:
    text = re.sub(r"nodes:\n(.*\n)*?(?=\n# Actuator)", "nodes: {}\n", _text())
    message = _error(tmp_path, text)
    assert f":{_line_of(text, 'nodes: {}')}: nodes: expected a list" in message


def test_duplicate_node_id(tmp_path: Path) -> None:
    text = _text().replace("{id: 12, class: drive", "{id: 11, class: drive")
    message = _error(tmp_path, text)
    second = _line_of(text, "arm1_joint2")
    first = _line_of(text, "arm1_joint1")
    assert f":{second}: nodes[1].id: duplicate node id 11 (first at line {first})" in message


def test_duplicate_node_name(tmp_path: Path) -> None:
    text = _text().replace("name: arm1_joint2,", "name: arm1_joint1,")
    message = _error(tmp_path, text)
    assert f":{_line_of(text, 'id: 12')}: nodes[1].name: duplicate node name" in message


@pytest.mark.parametrize("bad_id", [0, 128, -5])
def test_node_id_out_of_range(tmp_path: Path, bad_id: int) -> None:
    text = _text().replace("{id: 41,", f"{{id: {bad_id},")
    message = _error(tmp_path, text)
    line = _line_of(text, "name: power_board")
    assert f":{line}: nodes[22].id: {bad_id} is outside 1..127" in message


def test_eds_file_missing(tmp_path: Path) -> None:
    text = _text().replace("marm_imu.eds", "marm_gps.eds")
    message = _error(tmp_path, text)
    assert f":{_line_of(text, 'marm_gps.eds')}: nodes[21].eds: file not found" in message
    assert "marm_gps.eds" in message


def test_unknown_device_class(tmp_path: Path) -> None:
    text = _text().replace("class: imu", "class: gripper")
    message = _error(tmp_path, text)
    assert f":{_line_of(text, 'gripper')}: nodes[21].class: unknown device class 'gripper'" \
        in message
    assert "drive, ft6, imu, power_board, generic" in message


def test_generic_device_with_an_optional_identity_check(tmp_path: Path) -> None:
    servo = ROOT / "tests" / "od" / "corpus" / "vendor_servo.eds"
    text = _text().replace("\nactuators:", f"\n  - {{id: 50, class: generic, name: servo, "
                                          f"eds: {servo}, check_identity: false}}\n"
                                          f"  - {{id: 51, class: generic, name: io, "
                                          f"eds: {servo}}}\n\nactuators:", 1)
    cfg = load_robot_config(_write(tmp_path, text))
    servo_node, io_node = cfg.node(50), cfg.node(51)
    assert servo_node.device_class is DeviceClass.GENERIC and not servo_node.check_identity
    assert io_node.check_identity  # the default
    assert 50 not in cfg.drive_ids
    bad = text.replace("check_identity: false", "check_identity: maybe")
    assert "nodes[23].check_identity: expected true or false" in _error(tmp_path, bad)


def test_duplicate_yaml_key(tmp_path: Path) -> None:
    text = _text().replace("  fd: true\n", "  fd: true\n  fd: false\n")
    message = _error(tmp_path, text)
    assert f":{_line_of(text, 'fd: false')}: bus.fd: duplicate key (first at line " \
        f"{_line_of(text, 'fd: true')})" in message


def test_drive_without_actuator(tmp_path: Path) -> None:
    text = _text().replace("{id: 16,", "{id: 18,")
    message = _error(tmp_path, text)
    assert f":{_line_of(text, 'id: 18')}: nodes[5].id: drive 18 has joint index 8" in message


def test_every_schema_error_at_once_in_file_order(tmp_path: Path) -> None:
    """The file's models report every type, range and key error, one line each, in file
    order; the missing keys last (an unknown key is often the missing one misspelt)."""
    text = (_text().replace("  fd: true", "  fd: 1")
            .replace("  heartbeat_period_ms: 100", "  heartbeat_period_msec: 100")
            .replace("  substeps_per_cycle: 4", "  substeps_per_cycle: 0"))
    lines = _error(tmp_path, text).splitlines()
    assert [line.split(": ", 2)[1] for line in lines] == [
        "bus.fd", "bus.heartbeat_period_msec", "simulation.substeps_per_cycle",
        "bus.heartbeat_period_ms"]
    assert [int(line.split(":")[1]) for line in lines[:3]] == [
        _line_of(text, "fd: 1"), _line_of(text, "heartbeat_period_msec"),
        _line_of(text, "substeps_per_cycle: 0")]
    assert lines[3].endswith("missing key 'heartbeat_period_ms'")


def test_infinite_values_are_refused(tmp_path: Path) -> None:
    text = _text().replace("  3: {armature_kgm2: 0.15,", "  3: {armature_kgm2: .inf,")
    assert "actuators[3].armature_kgm2: inf must be a finite number" in _error(tmp_path, text)


def test_reading_a_config_does_not_slow_the_start_up() -> None:
    """pydantic is imported when a file is read, not by the modules ``marmctl --help``
    imports (the configuration types included)."""
    import subprocess
    import sys

    code = ("import sys, marmctl.cli, marmctl.config, marmctl.apps.usecase_config, "
            "marmctl.procedures.schema; print('pydantic' in sys.modules); "
            "marmctl.config.load_robot_config(); print('pydantic' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["False", "True"]
