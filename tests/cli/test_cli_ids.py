"""IDS/NODE parsing and validation, value formatting, and shell completion (click's, as
bash gets it, and the interactive shell's) — no server needed."""

from __future__ import annotations

import os
import subprocess

import click
import pytest
from cli_fixtures import CONFIG, MARMCTL, ROOT, run_cli
from click.shell_completion import ShellComplete

from marmctl.cli.app import cli
from marmctl.cli.context import CliContext
from marmctl.cli.ids import DRIVE_IDS, IDS, NODE
from marmctl.cli.robot_config import robot_config_at
from marmctl.config import RobotConfig
from marmctl.control.ids import format_ids, parse_ids
from marmctl.control.sdo import format_value

pytestmark = pytest.mark.timeout(30)

ARM1 = (11, 12, 13, 14, 15, 16)
DRIVES = (*ARM1, 21, 22, 23, 24, 25, 26, 31, 32, 33, 34, 35, 36)


@pytest.fixture(scope="module")
def config() -> RobotConfig:
    return robot_config_at(CONFIG)


@pytest.mark.parametrize(("text", "expected"), [
    ("11", (11,)),
    ("11,12", (11, 12)),
    ("12,11,12", (11, 12)),
    ("11-16", ARM1),
    ("arm1", ARM1),
    ("ARM3", (31, 32, 33, 34, 35, 36)),
    ("all", DRIVES),
    ("arm1,21-23, 36", (*ARM1, 21, 22, 23, 36)),
    ("arm1_joint6", (16,)),
    ("0x10", (16,)),
])
def test_parse_drive_ids(config: RobotConfig, text: str, expected: tuple[int, ...]) -> None:
    assert parse_ids(text, config, "drive") == expected


def test_parse_node_ids_include_sensors(config: RobotConfig) -> None:
    assert parse_ids("arm1", config, "node") == (*ARM1, 17)
    assert parse_ids("40,41", config, "node") == (40, 41)
    assert len(parse_ids("all", config, "node")) == 23


@pytest.mark.parametrize(("text", "message"), [
    ("99", "unknown node id(s) 99; drives are 11-16, 21-26, 31-36 (also arm1, arm2, arm3, "
            "all)"),
    ("11,19,98", "unknown node id(s) 19, 98"),
    ("17", "node(s) 17 is ft6, not a drive"),
    ("11-17", "node(s) 17 is ft6, not a drive"),
    ("16-11", "runs backwards (write 11-16)"),
    ("arm7", "'arm7' is not an arm; arms are arm1, arm2, arm3; the nodes outside the "
             "arms (40, 41) are 'base'"),
    ("elbow", "'elbow' is not a node id, a range (11-16), an arm (arm1), 'base', 'all' "
              "or a node name"),
    (" , ", "no ids given"),
])
def test_parse_ids_errors_name_the_ids_and_what_exists(config: RobotConfig, text: str,
                                                       message: str) -> None:
    with pytest.raises(ValueError) as info:
        parse_ids(text, config, "drive")
    assert message in str(info.value)


def test_format_ids() -> None:
    assert format_ids([11, 12, 13, 14, 15, 16, 21, 23, 24]) == "11-16, 21, 23, 24"
    assert format_ids([]) == "none"


def test_param_types_raise_bad_parameter() -> None:
    ctx = click.Context(cli, obj=CliContext(config_path=CONFIG))
    assert DRIVE_IDS.convert("arm2", None, ctx) == (21, 22, 23, 24, 25, 26)
    assert IDS.convert("40", None, ctx) == (40,)
    assert NODE.convert("power_board", None, ctx) == 41
    assert NODE.convert("0x11", None, ctx) == 17
    with pytest.raises(click.BadParameter, match="unknown node 99; nodes are 11-17, "
                                                 "21-27, 31-37, 40, 41"):
        NODE.convert("99", None, ctx)
    with pytest.raises(click.BadParameter, match="not a drive"):
        DRIVE_IDS.convert("40", None, ctx)


@pytest.mark.parametrize(("value", "dtype", "text"), [
    (608, "UNSIGNED16", "608 (0x260)"),
    (5, "UNSIGNED8", "5"),
    (-1, "INTEGER8", "-1"),
    (1.5, "REAL32", "1.5"),
    (True, "BOOLEAN", "true"),
    (b"\x01\xff", "OCTET_STRING", "01 ff"),
    (None, "REAL32", "—"),
    ("MARM joint drive", "VISIBLE_STRING", "MARM joint drive"),
])
def test_format_value(value: object, dtype: str, text: str) -> None:
    assert format_value(value, dtype) == text


def _complete(args: list[str], incomplete: str) -> list[str]:
    comp = ShellComplete(cli, {"obj": CliContext(config_path=CONFIG)}, "marmctl",
                         "_MARMCTL_COMPLETE")
    return [i.value for i in comp.get_completions(args, incomplete)]


def test_completion_of_commands_ids_nodes_and_objects() -> None:
    top = _complete([], "")
    for name in ("ping", "status", "slaves", "sdo", "motors", "brakes", "leds", "move",
                 "shell"):
        assert name in top
    assert set(_complete(["sdo"], "")) >= {"info", "read", "write"}
    assert set(_complete(["motors"], "st")) == {"start", "status", "stop"}
    assert _complete(["move"], "ar") == ["arm1", "arm2", "arm3"]
    assert _complete(["move"], "2") == ["21", "22", "23", "24", "25", "26"]
    assert _complete(["brakes", "release"], "11,1") == [f"11,{i}" for i in ARM1]
    assert "all" in _complete(["leds", "on"], "")
    assert "17" in _complete(["sdo", "read"], "1")  # NODE: every node
    assert "17" not in _complete(["move"], "1")  # IDS of a motor command: drives only
    objs = _complete(["sdo", "read", "11"], "calib")
    assert "calibration.torque_sensor_gain" in objs
    assert all(o.lower().startswith("calib") for o in objs)
    assert _complete(["sdo", "read", "11"], "STATUSW") == ["Statusword"]  # any case
    assert "0x2011:2" in _complete(["sdo", "read", "11"], "0x2011")
    assert _complete(["sdo", "read", "40"], "calibration.torque") == []  # the IMU's EDS
    # write: names at OBJ positions, nothing at VALUE positions
    assert "Controlword" in _complete(["sdo", "write", "11"], "Contr")
    assert _complete(["sdo", "write", "11", "led"], "") == []
    assert "Controlword" in _complete(["sdo", "write", "11", "led", "1"], "Contr")
    assert "--filter" in _complete(["sdo", "info", "11"], "--f")


def test_bash_completion_through_the_console_script() -> None:
    env = dict(os.environ, _MARMCTL_COMPLETE="bash_complete",
               COMP_WORDS="marmctl sdo read 16 calibration.tor", COMP_CWORD="4")
    proc = subprocess.run([str(MARMCTL)], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=20)
    assert proc.returncode == 0, proc.stderr
    assert "plain,calibration.torque_sensor_gain" in proc.stdout.splitlines()
    assert "plain,calibration.torque_sensor_offset_Nm" in proc.stdout.splitlines()
    env = dict(os.environ, _MARMCTL_COMPLETE="bash_source")
    proc = subprocess.run([str(MARMCTL)], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=20)
    assert "_marmctl_completion" in proc.stdout


def test_usage_errors_for_bad_ids_exit_2_without_a_server() -> None:
    r = run_cli(1, "move", "99", "--to", "0", "--time", "1")
    assert r.code == 2
    assert "Invalid value for 'IDS': unknown node id(s) 99; drives are 11-16, 21-26, " \
           "31-36" in r.err
    r = run_cli(1, "sdo", "read", "12345", "Statusword")
    assert r.code == 2 and "unknown node 12345" in r.err
    r = run_cli(1, "motors", "start", "11", "--mode", "fast")
    assert r.code == 2 and "'fast' is not one of" in r.err
    assert "Traceback" not in r.err
