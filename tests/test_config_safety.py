"""The ``safety`` section of the robot configuration: optional, validated, units in names."""

from __future__ import annotations

from pathlib import Path

import pytest

from marmctl.config import SafetyConfig, SafetyScope, load_robot_config
from marmctl.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
TEXT = (ROOT / "configs" / "marm.yaml").read_text(encoding="utf-8").replace(
    "../eds/", f"{ROOT / 'eds'}/")
BASE = TEXT.split("\nsafety:")[0] + "\n"


def _load(tmp_path: Path, text: str) -> SafetyConfig:
    path = tmp_path / "robot.yaml"
    path.write_text(text, encoding="utf-8")
    return load_robot_config(path).safety


def _line_of(text: str, needle: str) -> int:
    return next(n for n, line in enumerate(text.splitlines(), 1) if needle in line)


def test_the_packaged_config_has_the_papers_defaults() -> None:
    safety = load_robot_config().safety
    assert safety == SafetyConfig()
    assert (safety.rolling_window, safety.comm_break_threshold_ms) == (100, 10.0)
    assert (safety.comm_break_hold_periods, safety.comm_break_controlled_stop_ms) == (0, 0.0)


def test_the_section_and_each_key_are_optional(tmp_path: Path) -> None:
    assert "safety:" not in BASE
    assert _load(tmp_path, BASE) == SafetyConfig()
    assert _load(tmp_path, BASE + "safety:\n") == SafetyConfig()
    got = _load(tmp_path, BASE + "safety:\n  comm_break_hold_periods: 5\n"
                                 "  comm_break_controlled_stop_ms: 40\n")
    assert got == SafetyConfig(comm_break_hold_periods=5, comm_break_controlled_stop_ms=40.0)


def test_scope_robot_is_the_default_and_arm_is_read(tmp_path: Path) -> None:
    assert SafetyConfig().scope is SafetyScope.ROBOT
    assert _load(tmp_path, BASE + "safety:\n  scope: arm\n").scope is SafetyScope.ARM
    config = load_robot_config()
    assert [config.arm_stopped_by(n) for n in (11, 17, 23, 27, 36, 40, 41)] == [
        1, 1, 2, 2, 3, 0, 0]
    assert config.arm_drive_ids(2) == (21, 22, 23, 24, 25, 26)


@pytest.mark.parametrize(("line", "key", "needle"), [
    ("  rolling_window: 1", "safety.rolling_window", "outside 2..100000"),
    ("  rolling_window: 10.5", "safety.rolling_window", "expected an integer"),
    ("  comm_break_threshold_ms: 0", "safety.comm_break_threshold_ms", "outside 0.1..10000"),
    ("  comm_break_hold_periods: -1", "safety.comm_break_hold_periods", "outside 0..100000"),
    ("  comm_break_controlled_stop_ms: soon", "safety.comm_break_controlled_stop_ms",
     "expected a number"),
    ("  first_ref_max_jump_rad: -0.1", "safety.first_ref_max_jump_rad", "outside 0.0..10.0"),
    ("  hold_ms: 3", "safety.hold_ms", "unknown key"),
    ("  scope: joint", "safety.scope", "'joint' is not a safety scope (expected robot or arm)"),
    ("  scope: 1", "safety.scope", "expected a non-empty string"),
])
def test_bad_values_name_the_file_line_and_key(tmp_path: Path, line: str, key: str,
                                               needle: str) -> None:
    text = BASE + "safety:\n" + line + "\n"
    with pytest.raises(ConfigError) as info:
        _load(tmp_path, text)
    message = str(info.value)
    assert f":{_line_of(text, line.strip())}: {key}: " in message, message
    assert needle in message, message


def test_an_unknown_top_level_key_lists_safety_as_known(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"expected one of: .*simulation, safety"):
        _load(tmp_path, BASE + "extras: 1\n")


def test_the_flight_recorder_keys(tmp_path: Path) -> None:
    assert SafetyConfig().flight_recorder_s == 10.0 and SafetyConfig().flight_recorder_dir == ""
    got = _load(tmp_path, BASE + "safety:\n  flight_recorder_s: 2.5\n"
                                 "  flight_recorder_dir: dumps/here\n")
    assert got.flight_recorder_s == 2.5
    assert got.flight_recorder_dir == str((tmp_path / "dumps" / "here").resolve())
    assert _load(tmp_path, BASE + "safety:\n  flight_recorder_s: 0\n").flight_recorder_s == 0
    for line, needle in (("  flight_recorder_s: 601", "outside 0.0..600.0"),
                         ("  flight_recorder_dir: ''", "expected a non-empty string")):
        text = BASE + "safety:\n" + line + "\n"
        with pytest.raises(ConfigError) as info:
            _load(tmp_path, text)
        assert f":{_line_of(text, line.strip())}: safety.flight_recorder_" in str(info.value)
        assert needle in str(info.value)


def test_a_null_flight_recorder_dir_is_refused(tmp_path: Path) -> None:
    text = BASE + "safety:\n  flight_recorder_dir: null\n"
    with pytest.raises(ConfigError, match=r"safety\.flight_recorder_dir: expected a non-empty "
                                          r"string, got None"):
        _load(tmp_path, text)


def test_marm_flight_recorder_s_overrides_the_configuration_unless_the_caller_says(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from marmctl.config import load_robot_config
    from marmctl.errors import ServerError
    from marmctl.server import MarmServer

    config = load_robot_config(ROOT / "configs" / "marm.yaml")
    assert config.safety.flight_recorder_s == 10.0
    monkeypatch.setenv("MARM_FLIGHT_RECORDER_S", "2.5")
    assert MarmServer(config, port=0, sim=True).flight_recorder_s == 2.5
    assert MarmServer(config, port=0, sim=True, flight_recorder_s=4.0).flight_recorder_s == 4.0
    monkeypatch.setenv("MARM_FLIGHT_RECORDER_S", "")
    assert MarmServer(config, port=0, sim=True).flight_recorder_s == 10.0
    for bad in ("ten", "-1", "601", "nan"):
        monkeypatch.setenv("MARM_FLIGHT_RECORDER_S", bad)
        with pytest.raises(ServerError, match=r"MARM_FLIGHT_RECORDER_S=.*0\.\.600"):
            MarmServer(config, port=0, sim=True)
