"""What every marmctl command shares (README "Command line" and "Exit codes"): one id
grammar, one exit-code table, the output flags after the subcommand too, and every
documented ``MARM_*`` variable — through ``marmctl.cli.main`` against an in-process
simulated MARM."""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import click
import pytest
from cli_fixtures import CONFIG, ROOT, in_process_server, ready_port, run_cli
from click.shell_completion import ShellComplete

from marmctl import MarmClient, errors
from marmctl.calibration.errors import CalibrationError, ValuesRefused
from marmctl.cli.app import cli
from marmctl.cli.context import CliContext
from marmctl.cli.errors import exit_code_for
from marmctl.cli.exit_codes import ExitCode
from marmctl.cli.robot_config import robot_config_at
from marmctl.control.ids import parse_ids

pytestmark = pytest.mark.timeout(90)

ARM_HINT = "'arm4' is not an arm; arms are arm1, arm2, arm3; the nodes outside the arms " \
           "(40, 41) are 'base'"


@pytest.fixture(scope="module")
def sim_server() -> Iterator[Any]:
    with in_process_server() as srv:
        yield srv


@pytest.fixture
def port(sim_server: Any) -> int:
    return ready_port(sim_server)


# --- one id grammar -----------------------------------------------------------------------


@pytest.mark.parametrize(("text", "kind", "expected"), [
    ("base", "node", (40, 41)),
    ("BASE,arm1", "node", (11, 12, 13, 14, 15, 16, 17, 40, 41)),
    ("arm2", "node", (21, 22, 23, 24, 25, 26, 27)),
    ("arm2", "drive", (21, 22, 23, 24, 25, 26)),
    ("power_board,40", "node", (40, 41)),
])
def test_arms_are_the_topology_s_arms_and_base_the_rest(text: str, kind: str,
                                                        expected: tuple[int, ...]) -> None:
    assert parse_ids(text, robot_config_at(CONFIG), kind) == expected  # type: ignore[arg-type]


@pytest.mark.parametrize(("text", "kind", "message"), [
    ("arm4", "node", ARM_HINT),  # 40 and 41 are not an arm
    ("arm4", "drive", ARM_HINT),
    ("arm5", "node", "'arm5' is not an arm; arms are arm1, arm2, arm3"),
    ("base", "drive", "'base' (40, 41: imu/power_board) has no drives; drives are 11-16, "
                      "21-26, 31-36 (also arm1, arm2, arm3, all)"),
    ("99", "node", "nodes are 11-17, 21-27, 31-37, 40, 41 (also arm1, arm2, arm3, base, "
                   "all)"),
])
def test_one_message_for_a_group_that_does_not_fit(text: str, kind: str,
                                                   message: str) -> None:
    with pytest.raises(ValueError) as info:
        parse_ids(text, robot_config_at(CONFIG), kind)  # type: ignore[arg-type]
    assert message in str(info.value)


@pytest.mark.parametrize(("text", "nodes"), [("base", "40, 41"), ("arm1", "11-17"),
                                           ("11-12", "11, 12")])
def test_a_group_where_one_node_is_wanted_says_so(text: str, nodes: str) -> None:
    from marmctl.cli.ids import NODE

    ctx = click.Context(cli, obj=CliContext(config_path=CONFIG))
    with pytest.raises(click.BadParameter) as info:
        NODE.convert(text, None, ctx)
    assert f"{text!r} names several nodes ({nodes}); give one NODE" in str(info.value)
    assert NODE.convert("power_board", None, ctx) == 41


def _complete(args: list[str], incomplete: str) -> list[str]:
    comp = ShellComplete(cli, {"obj": CliContext(config_path=CONFIG)}, "marmctl",
                         "_MARMCTL_COMPLETE")
    return [i.value for i in comp.get_completions(args, incomplete)]


def test_completion_offers_base_where_it_has_nodes_of_the_class() -> None:
    assert _complete(["sdo", "dump"], "b") == ["base"]
    assert _complete(["sdo", "dump"], "ar") == ["arm1", "arm2", "arm3"]
    assert _complete(["motors", "status"], "b") == []  # no drive in the base


def test_the_grammar_is_the_same_in_sdo_dump_and_motor_commands(port: int,
                                                                tmp_path: Path) -> None:
    r = run_cli(port, "--json", "sdo", "dump", "base", "-o", str(tmp_path / "base"))
    assert r.code == 0, r.err
    assert [f["node"] for f in r.json()["files"]] == [40, 41]
    for args in (["sdo", "dump", "arm4", "-o", str(tmp_path / "x")],
                 ["motors", "status", "arm4"],
                 ["motors", "start", "arm4", "--mode", "position"],
                 ["brakes", "release", "arm4"],
                 ["move", "arm4", "--by", "0.1", "--time", "1"],
                 ["plot", str(ROOT / "README.md"), "--joints", "arm4"]):
        r = run_cli(port, *args)
        assert r.code == ExitCode.USAGE, (args, r.err)
        assert ARM_HINT in r.err, (args, r.err)
    r = run_cli(port, "motors", "status", "base")
    assert r.code == ExitCode.USAGE and "'base' (40, 41: imu/power_board) has no drives" \
        in r.err
    assert not (tmp_path / "x").exists()


# --- one exit-code table ------------------------------------------------------------------


@pytest.mark.parametrize(("exc", "code"), [
    (errors.SdoValidationError("x"), ExitCode.USAGE),
    (errors.MessageError("x"), ExitCode.USAGE),
    (ValuesRefused("x"), ExitCode.USAGE),
    (CalibrationError("x"), ExitCode.ERROR),
    (errors.CommandRejected(1, 5, "busy"), ExitCode.NACK),
    # README: the robot not following in time is the server's NACK TIMEOUT (4), a node
    # that does not answer an SDO is the abort 0x05040000 (5); 3 is the server's silence
    (errors.CommandRejected(7, 8, "brake release not confirmed"), ExitCode.NACK),
    (errors.SdoAbortError(0x05040000, "SDO protocol timed out", 16, "0x2011:1"),
     ExitCode.SDO_ABORT),
    (errors.CommandTimeout(1, 3, 3.0), ExitCode.TIMEOUT),
])
def test_exit_code_table(exc: BaseException, code: ExitCode) -> None:
    assert exit_code_for(exc) == code


def test_a_bad_value_refused_before_sending_is_usage_in_every_command(port: int) -> None:
    refused = [
        (["sdo", "write", "11", "calibration.torque_sensor_gain", "3"], "must be within"),
        (["sdo", "write", "11", "no_such_object", "1"], "no object 'no_such_object'"),
        (["sdo", "read", "11", "no_such_object"], "no object 'no_such_object'"),
        (["sdo", "write", "11", "references.position_ref_rad", "nan"],
         "'nan' is not a finite number, and the protocol carries no NaN or infinity"),
        (["sdo", "write", "11", "references.position_ref_rad", "-inf"], "not a finite"),
        (["move", "16", "--to", "50", "--time", "1"], "outside its limits"),
        (["motors", "status", "99"], "unknown node id(s) 99"),
    ]
    for args, text in refused:
        r = run_cli(port, *args)
        assert r.code == ExitCode.USAGE, (args, r.code, r.err)
        assert text in r.err, (args, r.err)
        assert "body.items" not in r.err and "Traceback" not in r.err


def test_a_server_refusal_is_the_nack_code(sim_server: Any, port: int) -> None:
    with MarmClient("127.0.0.1", port, timeout_s=2.0, client_name="holder") as holder:
        holder.connect()
        r = run_cli(port, "sdo", "write", "12", "user_data.int8_value", "1")
    assert r.code == ExitCode.NACK and "BUSY" in r.err, r.err


# --- output flags after the subcommand ----------------------------------------------------


def test_output_flags_after_the_subcommand(port: int, tmp_path: Path) -> None:
    before, after = run_cli(port, "--json", "status"), run_cli(port, "status", "--json")
    assert before.code == after.code == 0, after.err
    assert before.json().keys() == after.json().keys()
    r = run_cli(port, "sdo", "read", "11", "Statusword", "--json")  # in a group
    assert r.code == 0 and r.json()[0]["name"] == "Statusword", r.err
    r = run_cli(port, "sdo", "dump", "40", "--json")  # a lazily added command
    assert r.code == 0 and r.json()["node"] == 40, r.err
    r = run_cli(port, "ping", "-n", "1", "-v")
    assert r.code == 0 and "seq 1:" in r.err, r.err
    r = run_cli(port, "ping", "-n", "1", "-v", "-q")
    assert r.code == 0 and "seq 1:" not in r.err, r.err
    r = run_cli(port, "sdo", "read", "11", "no_such_object", "--debug")
    assert r.code == ExitCode.USAGE and "Traceback" in r.err
    r = run_cli(None, "procedure", "run", "--help")  # a command's own --json stays
    assert r.code == 0 and "--json" in r.out


# --- MARM_* variables ---------------------------------------------------------------------


def _documented_variables() -> set[str]:
    readme = (ROOT / "README.md").read_text()
    section = readme.split("## Exit codes", 1)[1].split("\n## ", 1)[0]
    return set(re.findall(r"`(MARM_[A-Z_]+)`", section))


def _root_params(env: dict[str, str]) -> dict[str, Any]:
    saved = dict(os.environ)
    os.environ.update(env)
    try:
        with cli.make_context("marmctl", ["status"], resilient_parsing=True) as ctx:
            return dict(ctx.params)
    finally:
        os.environ.clear()
        os.environ.update(saved)


def _key_file(tmp_path: Path) -> Path:
    path = tmp_path / "marm.key"
    path.write_text("00112233445566778899aabbccddeeff\n")
    path.chmod(0o600)
    return path


def _check_host(port: int, tmp_path: Path) -> None:
    r = run_cli(port, "status", env={"MARM_HOST": "127.0.0.2", "MARM_TIMEOUT": "0.05"})
    assert r.code == ExitCode.TIMEOUT and f"127.0.0.2:{port}" in r.err, r.err


def _check_port(port: int, tmp_path: Path) -> None:
    r = run_cli(None, "--json", "status", env={"MARM_PORT": str(port)})
    assert r.code == 0 and r.json()["server"] == f"127.0.0.1:{port}", r.err


def _check_timeout(port: int, tmp_path: Path) -> None:
    assert _root_params({"MARM_TIMEOUT": "0.25"})["timeout_s"] == 0.25


def _check_config(port: int, tmp_path: Path) -> None:
    missing = tmp_path / "no_such_topology.yaml"
    r = run_cli(port, "motors", "status", "16", env={"MARM_CONFIG": str(missing)})
    assert r.code != 0 and "no_such_topology.yaml" in r.err, r.err


def _check_key_file(port: int, tmp_path: Path) -> None:  # the server here is unsigned
    r = run_cli(port, "status", env={"MARM_KEY_FILE": str(_key_file(tmp_path)),
                                     "MARM_TIMEOUT": "0.1"})
    assert r.code == ExitCode.TIMEOUT and "same key" in r.err, r.err


def _check_key(port: int, tmp_path: Path) -> None:
    r = run_cli(port, "status", env={"MARM_KEY": "00112233445566778899aabbccddeeff",
                                     "MARM_TIMEOUT": "0.1"})
    assert r.code == ExitCode.TIMEOUT and "same key" in r.err, r.err


def _check_json(port: int, tmp_path: Path) -> None:
    r = run_cli(port, "status", env={"MARM_JSON": "1"})
    assert r.code == 0 and r.json()["state"], r.err


def _check_debug(port: int, tmp_path: Path) -> None:
    r = run_cli(port, "sdo", "read", "11", "no_such_object", env={"MARM_DEBUG": "1"})
    assert r.code == ExitCode.USAGE and "Traceback" in r.err, r.err
    r = run_cli(port, "sdo", "read", "11", "no_such_object", env={"MARM_DEBUG": "0"})
    assert r.code == ExitCode.USAGE and "Traceback" not in r.err, r.err


def _check_takeover(port: int, tmp_path: Path) -> None:  # e2e: test_cli_takeover.py
    assert _root_params({"MARM_TAKEOVER": "1"})["takeover"] is True


def _check_history(port: int, tmp_path: Path) -> None:
    root = cli.make_context("marmctl", [], resilient_parsing=True)
    shell = cli.get_command(root, "shell")
    assert isinstance(shell, click.Command)
    saved = os.environ.get("MARM_HISTORY")
    os.environ["MARM_HISTORY"] = str(tmp_path / "history")
    try:
        with shell.make_context("shell", [], parent=root) as ctx:
            assert Path(ctx.params["history_file"]) == tmp_path / "history"
    finally:
        os.environ.pop("MARM_HISTORY")
        if saved is not None:
            os.environ["MARM_HISTORY"] = saved


def _check_yes(port: int, tmp_path: Path) -> None:  # e2e: test_cli_gating.py
    assert _root_params({"MARM_YES": "1"})["yes"] is True


CHECKS: dict[str, Callable[[int, Path], None]] = {
    "MARM_HOST": _check_host, "MARM_PORT": _check_port, "MARM_TIMEOUT": _check_timeout,
    "MARM_CONFIG": _check_config, "MARM_KEY_FILE": _check_key_file, "MARM_KEY": _check_key,
    "MARM_JSON": _check_json, "MARM_DEBUG": _check_debug, "MARM_TAKEOVER": _check_takeover,
    "MARM_HISTORY": _check_history, "MARM_YES": _check_yes,
}


def test_readme_lists_the_variables_that_are_checked_here() -> None:
    assert _documented_variables() == set(CHECKS)


@pytest.mark.parametrize("name", sorted(CHECKS))
def test_every_documented_variable_is_honoured(name: str, port: int,
                                               tmp_path: Path) -> None:
    CHECKS[name](port, tmp_path)

