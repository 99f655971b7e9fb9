"""Tests of marmctl.apps.usecase_config: the shipped configs and every error class."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import pytest

from marmctl.apps.usecase_config import (
    DEFAULT_GRAVITY_CONFIG_PATH,
    DEFAULT_TRAJECTORY_CONFIG_PATH,
    GravityConfig,
    TrajectoryConfig,
    expand_path_variables,
    load_gravity_config,
    load_trajectory_config,
)
from marmctl.config import load_robot_config
from marmctl.errors import ConfigError
from marmctl.protocol.messages import ControlMode

ROOT = Path(__file__).resolve().parents[2]
URDF = ROOT / "configs" / "urdf" / "marm.urdf"
TRAJ_TEXT = DEFAULT_TRAJECTORY_CONFIG_PATH.read_text(encoding="utf-8")
GRAV_TEXT = DEFAULT_GRAVITY_CONFIG_PATH.read_text(encoding="utf-8")
DRIVES = tuple(10 * a + j for a in (1, 2, 3) for j in range(1, 7))
ROBOT = load_robot_config()


@pytest.fixture
def workdir(tmp_path: Path) -> Path:
    """A directory with the URDF where the shipped configs expect it (${PWD}/urdf)."""
    (tmp_path / "urdf").mkdir()
    shutil.copy(URDF, tmp_path / "urdf" / "marm.urdf")
    return tmp_path


def _replace(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def _line_of(text: str, needle: str) -> int:
    for number, line in enumerate(text.splitlines(), start=1):
        if needle in line:
            return number
    raise AssertionError(f"{needle!r} not in text")


def _traj_error(workdir: Path, text: str, key: str, needle: str | None = None) -> str:
    """The error of a trajectory config: it names the file, the line and the key."""
    path = workdir / "trajectory.yaml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_trajectory_config(path, ROBOT)
    message = str(info.value)
    if needle is not None:
        assert message.startswith(f"{path}:{_line_of(text, needle)}: {key}: "), message
    else:
        assert message.startswith(f"{path}:"), message
        assert f": {key}: " in message, message
    return message


def _grav_error(workdir: Path, text: str, key: str, needle: str) -> str:
    path = workdir / "gravity_comp.yaml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_gravity_config(path, ROBOT)
    message = str(info.value)
    assert message.startswith(f"{path}:{_line_of(text, needle)}: {key}: "), message
    return message


# --- the shipped configurations --------------------------------------------------------


def test_shipped_trajectory_config() -> None:
    cfg = load_trajectory_config()
    assert isinstance(cfg, TrajectoryConfig)
    assert cfg.source_path == DEFAULT_TRAJECTORY_CONFIG_PATH
    assert cfg.network.hostname == "localhost"
    assert cfg.network.port == 54321
    assert cfg.network.timeout_ms == 1000.0 and cfg.network.timeout_s == 1.0
    assert cfg.control_mode is ControlMode.POSITION
    assert cfg.gains == (200.0, 0.0, 10.0, 0.0, 0.0)
    assert cfg.period_ms in (2.0, 4.0) and cfg.period_s == cfg.period_ms / 1000.0
    assert cfg.joint_ids == DRIVES
    assert tuple(cfg.trajectory) == DRIVES
    assert cfg.led_ids == (16, 26, 35)
    assert cfg.repeat_trj >= 1
    assert cfg.homing_time_s >= 2 * cfg.period_s
    assert cfg.model.urdf_path == URDF  # ${PWD}/urdf/marm.urdf, PWD = configs/
    for jid in DRIVES:
        lim = cfg.joint_limits[jid]
        assert lim.contains(cfg.homing_position[jid])
        assert lim.contains(cfg.trajectory[jid])
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.repeat_trj = 5  # type: ignore[misc]
    with pytest.raises(TypeError):
        cfg.homing_position[11] = 0.0  # type: ignore[index]


def test_shipped_gravity_config() -> None:
    cfg = load_gravity_config()
    assert isinstance(cfg, GravityConfig)
    assert cfg.network.port == 54321
    assert 2.0 <= cfg.period_ms <= 4.44
    assert cfg.gains == (1000.0, 10.0, 1.0, 0.7, 0.007)
    assert cfg.joints == DRIVES
    assert cfg.ramp_time_s > 0 and cfg.duration_s is not None and cfg.duration_s > 0
    assert cfg.model.urdf_path == URDF


def test_robot_defaults_to_the_topology(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("MARM_CONFIG", raising=False)
    assert load_trajectory_config(DEFAULT_TRAJECTORY_CONFIG_PATH).joint_ids == DRIVES


def test_copy_in_tmp_dir_uses_its_own_dir(workdir: Path) -> None:
    path = workdir / "trajectory.yaml"
    path.write_text(TRAJ_TEXT, encoding="utf-8")
    cfg = load_trajectory_config(path, ROBOT)
    assert cfg.model.urdf_path == (workdir / "urdf" / "marm.urdf").resolve()


# --- path variables ------------------------------------------------------------------------


def test_env_variable_expansion(workdir: Path, tmp_path: Path,
                                monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MARM_TEST_URDF_DIR", str(workdir / "urdf"))
    text = _replace(TRAJ_TEXT, "${PWD}/urdf/marm.urdf", "${MARM_TEST_URDF_DIR}/marm.urdf")
    path = workdir / "trajectory.yaml"
    path.write_text(text, encoding="utf-8")
    assert load_trajectory_config(path, ROBOT).model.urdf_path == (
        workdir / "urdf" / "marm.urdf").resolve()


def test_pwd_is_the_config_dir_not_the_environment(workdir: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PWD", "/nonexistent")
    monkeypatch.chdir("/")
    path = workdir / "trajectory.yaml"
    path.write_text(TRAJ_TEXT, encoding="utf-8")
    assert load_trajectory_config(path, ROBOT).model.urdf_path.parent == (
        workdir / "urdf").resolve()


def test_relative_path_is_relative_to_the_config(workdir: Path) -> None:
    text = _replace(TRAJ_TEXT, "${PWD}/urdf/marm.urdf", "urdf/marm.urdf")
    path = workdir / "trajectory.yaml"
    path.write_text(text, encoding="utf-8")
    assert load_trajectory_config(path, ROBOT).model.urdf_path == (
        workdir / "urdf" / "marm.urdf").resolve()


def test_unset_variable(workdir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("MARM_NO_SUCH_VAR", raising=False)
    text = _replace(TRAJ_TEXT, "${PWD}/urdf", "${MARM_NO_SUCH_VAR}/urdf")
    message = _traj_error(workdir, text, "model.urdf_path", "urdf_path:")
    assert "MARM_NO_SUCH_VAR" in message and "not set" in message


@pytest.mark.parametrize("value", ["${PWD/urdf/marm.urdf", "${1X}/marm.urdf"])
def test_malformed_variable(workdir: Path, value: str) -> None:
    text = _replace(TRAJ_TEXT, "${PWD}/urdf/marm.urdf", value)
    _traj_error(workdir, text, "model.urdf_path", "urdf_path:")


def test_urdf_not_found(workdir: Path) -> None:
    text = _replace(TRAJ_TEXT, "${PWD}/urdf/marm.urdf", "${PWD}/urdf/nope.urdf")
    assert "file not found" in _traj_error(workdir, text, "model.urdf_path", "urdf_path:")


def test_expand_path_variables() -> None:
    env = {"A": "/x", "B": "y"}
    assert expand_path_variables("${A}/${B}/z", Path("/cfg"), env) == "/x/y/z"
    assert expand_path_variables("${PWD}/u", Path("/cfg"), {"PWD": "/other"}) == "/cfg/u"
    assert expand_path_variables("$A/plain", Path("/cfg"), env) == "$A/plain"
    with pytest.raises(KeyError, match="C"):
        expand_path_variables("${C}", Path("/cfg"), env)
    with pytest.raises(ValueError):
        expand_path_variables("${A", Path("/cfg"), env)


# --- keys ------------------------------------------------------------------------------------


def test_unknown_top_level_key(workdir: Path) -> None:
    text = TRAJ_TEXT + "\nspeed_factor: 2\n"
    message = _traj_error(workdir, text, "speed_factor", "speed_factor:")
    assert "unknown key" in message and "UDP_period_ms" in message


def test_unknown_nested_key(workdir: Path) -> None:
    text = _replace(TRAJ_TEXT, "  hostname:", "  hostnme:")
    _traj_error(workdir, text, "network.hostnme", "hostnme:")


def test_missing_key(workdir: Path) -> None:
    text = _replace(TRAJ_TEXT, "repeat_trj: 3", "")
    message = _traj_error(workdir, text, "repeat_trj")
    assert "missing key 'repeat_trj'" in message


def test_missing_nested_key(workdir: Path) -> None:
    text = _replace(TRAJ_TEXT, "  timeout: 1000", "")
    message = _traj_error(workdir, text, "network.timeout", "hostname:")
    assert "missing key 'timeout'" in message


def test_duplicate_key(workdir: Path) -> None:
    text = TRAJ_TEXT + "\nrepeat_trj: 4\n"
    assert "duplicate key" in _traj_error(workdir, text, "repeat_trj", "repeat_trj: 4")


def test_duplicate_joint(workdir: Path) -> None:
    text = _replace(TRAJ_TEXT, "{11: -0.75, 12: -1.0", "{11: -0.75, 11: -1.0")
    _traj_error(workdir, text, "homing_position[11]", "homing_position:")


def test_invalid_yaml(workdir: Path) -> None:
    path = workdir / "trajectory.yaml"
    path.write_text("network: [unclosed\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_trajectory_config(path, ROBOT)


def test_empty_and_missing_files(workdir: Path) -> None:
    path = workdir / "trajectory.yaml"
    path.write_text("", encoding="utf-8")
    with pytest.raises(ConfigError, match="empty"):
        load_trajectory_config(path, ROBOT)
    with pytest.raises(ConfigError, match="cannot read"):
        load_trajectory_config(workdir / "nope.yaml", ROBOT)


# --- types and values ------------------------------------------------------------------------


@pytest.mark.parametrize(("old", "new", "key"), [
    ("repeat_trj: 3", "repeat_trj: three", "repeat_trj"),
    ("repeat_trj: 3", "repeat_trj: 2.5", "repeat_trj"),
    ("repeat_trj: 3", "repeat_trj: -1", "repeat_trj"),
    ("homing_time_sec: 3", "homing_time_sec: soon", "homing_time_sec"),
    ("homing_time_sec: 3", "homing_time_sec: true", "homing_time_sec"),
    ("  port: 54321", "  port: 70000", "network.port"),
    ("  port: 54321", "  port: '54321'", "network.port"),
    ("  timeout: 1000", "  timeout: 0", "network.timeout"),
    ("  hostname: localhost", "  hostname: [a, b]", "network.hostname"),
    ("slave_id_led: [16, 26, 35]", "slave_id_led: 16", "slave_id_led"),
    ("{11: -0.75, 12: -1.0", "{11: high, 12: -1.0", "homing_position[11]"),
    ("{11: -0.75, 12: -1.0", "{'11': -0.75, 12: -1.0", "homing_position['11']"),
    ("  gravity_feedforward: true", "  gravity_feedforward: 1", "model.gravity_feedforward"),
])
def test_wrong_types(workdir: Path, old: str, new: str, key: str) -> None:
    _traj_error(workdir, _replace(TRAJ_TEXT, old, new), key, new.strip())


@pytest.mark.parametrize(("old", "new", "key", "text"), [
    ("{11: -0.75, 12: -1.0", "{17: -0.75, 12: -1.0", "homing_position[17]",
     "node 17 is a ft6, not a drive"),
    ("{11: -0.75, 12: -1.0", "{19: -0.75, 12: -1.0", "homing_position[19]",
     "19 is not a joint of the robot"),
    ("{11: 0.0, 12: -1.6", "{11: 0.0, 40: -1.6", "trajectory[40]", "imu, not a drive"),
])
def test_ids_not_on_the_robot(workdir: Path, old: str, new: str, key: str, text: str) -> None:
    assert text in _traj_error(workdir, _replace(TRAJ_TEXT, old, new), key, new.strip())


def test_position_outside_joint_limits(workdir: Path) -> None:
    new = "{11: 0.0, 12: -2.5"
    text = _replace(TRAJ_TEXT, "{11: 0.0, 12: -1.6", new)
    message = _traj_error(workdir, text, "trajectory[12]", new)
    assert "outside the limits of arm1_joint2 [-2, 2] rad" in message


def test_position_on_the_limit_is_accepted(workdir: Path) -> None:
    text = _replace(TRAJ_TEXT, "{11: 0.0, 12: -1.6", "{11: 0.0, 12: -2.0")
    path = workdir / "trajectory.yaml"
    path.write_text(text, encoding="utf-8")
    assert load_trajectory_config(path, ROBOT).trajectory[12] == -2.0


def test_position_limits_come_from_the_config_urdf(workdir: Path) -> None:
    urdf = workdir / "urdf" / "marm.urdf"
    urdf.write_text(urdf.read_text().replace('lower="-2" upper="2" velocity="2"',
                                             'lower="-0.5" upper="0.5" velocity="2"'))
    new = "{11: -0.75, 12: -1.0"
    _traj_error(workdir, TRAJ_TEXT, "homing_position[12]", new)


def test_homing_and_trajectory_must_name_the_same_joints(workdir: Path) -> None:
    text = _replace(TRAJ_TEXT, "31: 0.0, 32: -1.6, 33: -2.0, 34: 0.0, 35: -0.4, 36: 0.0}",
                    "31: 0.0, 32: -1.6, 33: -2.0, 34: 0.0, 35: -0.4}")
    message = _traj_error(workdir, text, "trajectory", "trajectory: {")
    assert "missing: [36]" in message


def test_subset_of_joints(workdir: Path) -> None:
    text = TRAJ_TEXT.replace(
        "homing_position: {11: -0.75, 12: -1.0, 13: -1.0, 14: -0.75, 15: 1.0, 16: -0.75,\n"
        "                  21: -0.75, 22: -1.0, 23: -1.0, 24: -0.75, 25: 1.0, 26: -0.75,\n"
        "                  31: -0.75, 32: -1.0, 33: -1.0, 34: -0.75, 35: 1.0, 36: -0.75}",
        "homing_position: {12: -1.0, 11: -0.75}").replace(
        "trajectory: {11: 0.0, 12: -1.6, 13: -2.0, 14: 0.0, 15: -0.4, 16: 0.0,\n"
        "             21: 0.0, 22: -1.6, 23: -2.0, 24: 0.0, 25: -0.4, 26: 0.0,\n"
        "             31: 0.0, 32: -1.6, 33: -2.0, 34: 0.0, 35: -0.4, 36: 0.0}",
        "trajectory: {11: 0.5, 12: -1.5}")
    path = workdir / "trajectory.yaml"
    path.write_text(text, encoding="utf-8")
    cfg = load_trajectory_config(path, ROBOT)
    assert cfg.joint_ids == (12, 11)
    assert tuple(cfg.trajectory) == (12, 11)  # in homing order


def test_empty_positions(workdir: Path) -> None:
    start = TRAJ_TEXT.index("homing_position: {")
    end = TRAJ_TEXT.index("}", start) + 1
    text = TRAJ_TEXT[:start] + "homing_position: {}" + TRAJ_TEXT[end:]
    assert "no joints" in _traj_error(workdir, text, "homing_position", "homing_position: {}")


@pytest.mark.parametrize(("old", "new", "key"), [
    ("trajectory_time_sec: 3", "trajectory_time_sec: 0.007", "trajectory_time_sec"),
    ("homing_time_sec: 3", "homing_time_sec: 0.001", "homing_time_sec"),
    ("homing_time_sec: 3", "homing_time_sec: 0", "homing_time_sec"),
    ("homing_time_sec: 3", "homing_time_sec: -3", "homing_time_sec"),
])
def test_times_shorter_than_two_periods(workdir: Path, old: str, new: str, key: str) -> None:
    _traj_error(workdir, _replace(TRAJ_TEXT, old, new), key, new)


def test_two_periods_is_enough(workdir: Path) -> None:
    text = _replace(TRAJ_TEXT, "trajectory_time_sec: 3", "trajectory_time_sec: 0.008")
    path = workdir / "trajectory.yaml"
    path.write_text(text, encoding="utf-8")
    assert load_trajectory_config(path, ROBOT).trajectory_time_s == 0.008


@pytest.mark.parametrize("period", ["1.9", "4.5", "0", "5", ".nan"])
def test_period_outside_the_band(workdir: Path, period: str) -> None:
    new = f"UDP_period_ms: {period}"
    message = _traj_error(workdir, _replace(TRAJ_TEXT, "UDP_period_ms: 4", new),
                          "UDP_period_ms", new)
    assert "225..500 Hz" in message


@pytest.mark.parametrize("period", ["2", "2.0", "4.44", "3"])
def test_period_inside_the_band(workdir: Path, period: str) -> None:
    text = _replace(TRAJ_TEXT, "UDP_period_ms: 4", f"UDP_period_ms: {period}")
    path = workdir / "trajectory.yaml"
    path.write_text(text, encoding="utf-8")
    assert load_trajectory_config(path, ROBOT).period_ms == float(period)


@pytest.mark.parametrize(("mode", "expected"), [
    ("impedance", ControlMode.IMPEDANCE), ("velocity", ControlMode.VELOCITY),
    ("torque", ControlMode.TORQUE), ("idle", ControlMode.IDLE),
    ("POSITION", ControlMode.POSITION),
])
def test_control_modes(workdir: Path, mode: str, expected: ControlMode) -> None:
    text = _replace(TRAJ_TEXT, "\ncontrol_mode: position", f"\ncontrol_mode: {mode}")
    path = workdir / "trajectory.yaml"
    path.write_text(text, encoding="utf-8")
    assert load_trajectory_config(path, ROBOT).control_mode is expected


@pytest.mark.parametrize("mode", ["current", "pos", "0x3B"])
def test_bad_control_mode(workdir: Path, mode: str) -> None:
    new = f"control_mode: {mode}"
    message = _traj_error(workdir, _replace(TRAJ_TEXT, "\ncontrol_mode: position",
                                            f"\n{new}"), "control_mode", new)
    assert "position, velocity, impedance, torque, idle" in message


@pytest.mark.parametrize(("gains", "key"), [
    ("[200.0, 0.0, 10.0, 0.0]", "gains"),
    ("[200.0, 0.0, 10.0, 0.0, 0.0, 1.0]", "gains"),
    ("200.0", "gains"),
    ("[200.0, .nan, 10.0, 0.0, 0.0]", "gains[1]"),
    ("[200.0, 0.0, .inf, 0.0, 0.0]", "gains[2]"),
    ("[200.0, 0.0, 10.0, x, 0.0]", "gains[3]"),
    ("[-200.0, 0.0, 10.0, 0.0, 0.0]", "gains[0]"),
])
def test_bad_gains(workdir: Path, gains: str, key: str) -> None:
    new = f"gains: {gains}"
    _traj_error(workdir, _replace(TRAJ_TEXT, "\ngains: [200.0, 0.0, 10.0, 0.0, 0.0]",
                                  f"\n{new}"), key, new)


def test_gains_go_through_the_shared_check(workdir: Path) -> None:
    """The EDS limits of 0x2002 and the mode's meaning, with the gain named."""
    new = "gains: [200.0, 0.0, -10.0, 0.0, 0.0]"
    message = _traj_error(workdir, _replace(TRAJ_TEXT, "\ngains: [200.0, 0.0, 10.0, 0.0, 0.0]",
                                            f"\n{new}"), "gains[2]", new)
    assert ("position gain Kd = -10 is below 0, the low limit of EDS 0x2002:3 "
            "gains.gain_3") in message


@pytest.mark.parametrize(("leds", "key", "text"), [
    ("[16, 27, 35]", "slave_id_led[1]", "ft6, not a drive"),
    ("[16, 99]", "slave_id_led[1]", "not a joint of the robot"),
    ("[16, 16]", "slave_id_led[1]", "duplicate id 16"),
    ("[16, led]", "slave_id_led[1]", "expected a joint id"),
])
def test_bad_led_ids(workdir: Path, leds: str, key: str, text: str) -> None:
    new = f"slave_id_led: {leds}"
    message = _traj_error(workdir, _replace(TRAJ_TEXT, "slave_id_led: [16, 26, 35]", new),
                          key, new)
    assert text in message


def test_no_leds(workdir: Path) -> None:
    text = _replace(TRAJ_TEXT, "slave_id_led: [16, 26, 35]", "slave_id_led: []")
    path = workdir / "trajectory.yaml"
    path.write_text(text, encoding="utf-8")
    assert load_trajectory_config(path, ROBOT).led_ids == ()


def test_gravity_feedforward_is_optional(workdir: Path) -> None:
    text = _replace(TRAJ_TEXT, "  gravity_feedforward: true", "")
    path = workdir / "trajectory.yaml"
    path.write_text(text, encoding="utf-8")
    assert load_trajectory_config(path, ROBOT).model.gravity_feedforward is False


# --- gravity compensation -------------------------------------------------------------------


def _grav(workdir: Path, text: str) -> GravityConfig:
    path = workdir / "gravity_comp.yaml"
    path.write_text(text, encoding="utf-8")
    return load_gravity_config(path, ROBOT)


def test_gravity_joints(workdir: Path) -> None:
    assert _grav(workdir, GRAV_TEXT).joints == DRIVES
    assert _grav(workdir, _replace(GRAV_TEXT, "joints: all", "joints: [12, 13]")).joints == (
        12, 13)
    omitted = _replace(GRAV_TEXT, "joints: all", "")
    assert _grav(workdir, omitted).joints == DRIVES


def test_gravity_duration_null(workdir: Path) -> None:
    text = _replace(GRAV_TEXT, "duration_sec: 10.0", "duration_sec: null")
    assert _grav(workdir, text).duration_s is None


@pytest.mark.parametrize(("old", "new", "key"), [
    ("joints: all", "joints: [12, 17]", "joints[1]"),
    ("joints: all", "joints: [12, 12]", "joints[1]"),
    ("joints: all", "joints: some", "joints"),
    ("joints: all", "joints: []", "joints"),
    ("ramp_time_sec: 2.0", "ramp_time_sec: 0.003", "ramp_time_sec"),
    ("duration_sec: 10.0", "duration_sec: 0.001", "duration_sec"),
    ("UDP_period_ms: 2", "UDP_period_ms: 10", "UDP_period_ms"),
    ("gains: [1000.0, 10.0, 1.0, 0.7, 0.007]", "gains: [1000.0, 10.0]", "gains"),
    ("  urdf_path: ${PWD}/urdf/marm.urdf",
     "  urdf_path: ${PWD}/urdf/marm.urdf\n  gravity_feedforward: true",
     "model.gravity_feedforward"),
])
def test_gravity_errors(workdir: Path, old: str, new: str, key: str) -> None:
    needle = new.splitlines()[-1].strip()
    _grav_error(workdir, _replace(GRAV_TEXT, old, new), key, needle)


def test_gravity_missing_and_unknown(workdir: Path) -> None:
    text = _replace(GRAV_TEXT, "ramp_time_sec: 2.0", "ramp_time: 2.0")
    _grav_error(workdir, text, "ramp_time", "ramp_time: 2.0")
    path = workdir / "gravity_comp.yaml"
    path.write_text(_replace(GRAV_TEXT, "ramp_time_sec: 2.0", ""), encoding="utf-8")
    with pytest.raises(ConfigError, match=r"ramp_time_sec: missing key"):
        load_gravity_config(path, ROBOT)


def test_gravity_urdf_with_joints_not_on_the_robot(workdir: Path) -> None:
    urdf = workdir / "urdf" / "marm.urdf"
    urdf.write_text(urdf.read_text().replace('"arm3_joint6"', '"arm4_joint6"'))
    message = _grav_error(workdir, GRAV_TEXT, "model.urdf_path", "urdf_path:")
    assert "[46]" in message
