"""The real ``marmctl`` console script in subprocesses against a ``marmctl server --sim``
subprocess: every command once, ``--json`` parsed back, each error path with its exit
code and its one-line message, stdout/stderr separation and the environment variables."""

from __future__ import annotations

import json

import pytest
from cli_fixtures import free_udp_port, run_cli, run_marmctl, shared_server_process

from marmctl.cli.app import cli

pytestmark = pytest.mark.timeout(90)


@pytest.fixture
def port() -> int:
    return shared_server_process()


def m(port: int, *args: str, env: dict[str, str] | None = None) -> tuple[int, str, str]:
    r = run_marmctl(["--port", str(port), *args], env=env)
    return r.code, r.out, r.err


def test_every_command_has_help() -> None:
    r = run_marmctl(["--help"])
    assert r.code == 0
    for name in ("ping", "status", "slaves", "sdo", "motors", "brakes", "leds", "move",
                 "shell"):
        assert name in r.out
    for path in (["ping"], ["status"], ["slaves"], ["sdo", "info"], ["sdo", "read"],
                 ["sdo", "write"], ["motors", "start"], ["motors", "stop"],
                 ["motors", "status"], ["brakes", "release"], ["brakes", "engage"],
                 ["leds", "on"], ["leds", "off"], ["move"], ["shell"]):
        res = run_cli(None, *path, "--help")
        assert res.code == 0 and "Usage: marmctl " + " ".join(path) in res.out, path
    start = run_cli(None, "motors", "start", "--help").out
    assert "disconnecting stops the motors" in " ".join(start.split())
    move = run_cli(None, "move", "--help").out
    assert "disconnecting stops the motors" in " ".join(move.split())
    assert set(cli.commands) >= {"ping", "status", "slaves", "sdo", "motors",
                                         "brakes", "leds", "move", "shell"}


def test_ping_status_json(port: int) -> None:
    code, out, err = m(port, "--json", "ping", "-n", "3")
    assert code == 0, err
    assert json.loads(out)["received"] == 3
    code, out, err = m(port, "--json", "status")
    assert code == 0, err
    assert json.loads(out)["state"] == "IDLE"  # status is an observer: nobody controls


def test_tables_are_plain_off_a_terminal(port: int) -> None:
    code, out, err = m(port, "slaves")
    assert code == 0, err
    assert "23 of 23 configured nodes on the bus" in out
    assert "\x1b[" not in out  # no colours in a pipe (and NO_COLOR)
    assert all(len([ln for ln in out.splitlines() if f"arm{a}_joint1 " in ln]) == 1
               for a in (1, 2, 3))  # one row per line, not wrapped at 80 columns


def test_sdo_commands(port: int) -> None:
    code, out, err = m(port, "--json", "sdo", "info", "16", "--filter", "gains",
                       "--values")
    assert code == 0, err
    objs = json.loads(out)["objects"]
    assert [o["name"] for o in objs if o["sub"]] == [f"gains.gain_{k}" for k in range(1, 6)]
    code, out, err = m(port, "sdo", "write", "16", "user_data.real64_value", "-2.5e-3",
                       "user_data.uint16_value", "0x1234")
    assert code == 0, err
    code, out, err = m(port, "--json", "sdo", "read", "16", "user_data.real64_value",
                       "USER_DATA.UINT16_VALUE")
    assert code == 0, err
    assert [d["value"] for d in json.loads(out)] == [-2.5e-3, 0x1234]


def test_motor_commands_and_move(port: int) -> None:
    code, out, err = m(port, "-q", "--json", "motors", "start", "arm1", "--mode", "position")
    assert code == 0 and err == "", err  # -q: no progress notes
    assert [d["motor_id"] for d in json.loads(out)["started"]] == [11, 12, 13, 14, 15, 16]
    code, out, err = m(port, "leds", "on", "16")
    assert code == 0 and out.strip() == "leds on: 16"
    code, out, err = m(port, "--json", "move", "16", "--by", "0.15", "--time", "0.5")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["settled"] and abs(doc["joints"][0]["error_rad"]) <= 0.02
    assert "moving 16" in err  # progress on stderr, never in the JSON
    code, out, err = m(port, "--json", "motors", "status", "16")
    assert code == 0, err
    (status,) = json.loads(out)
    assert status["brake"] == "ENGAGED" and not status["started"]
    code, out, err = m(port, "motors", "stop")
    assert code == 0 and "nothing to stop" in out


@pytest.mark.parametrize(("args", "code", "message"), [
    (["sdo", "read", "99", "Statusword"], 2,
     "Error: Invalid value for 'NODE': unknown node 99; nodes are 11-17, 21-27, 31-37, "
     "40, 41"),
    (["sdo", "write", "11", "calibration.torque_sensor_gain", "0.1"], 2,  # refused first
     "marmctl: node 11: calibration.torque_sensor_gain (0x2011:2, REAL32, rw) must be "
     "within 0.5..2.0 per marm_drive.eds; got '0.1'; nothing was written"),
    (["sdo", "write", "11", "Modes of operation", "6"], 5,
     "marmctl: node 11: Modes of operation (0x6060): SDO abort 0x06090030 Value range of "
     "parameter exceeded (only for write access)"),
    (["brakes", "release", "11"], 4,
     "marmctl: brakes release: not allowed in state CONNECTED (allowed in "
     "MOTORS_STARTED, MOTORS_CONTROLLED)"),
])
def test_error_paths(port: int, args: list[str], code: int, message: str) -> None:
    """One of each exit code through the console script (every error path is also
    tested through click's runner in the other modules)."""
    got, out, err = m(port, *args)
    assert got == code, err
    assert message in err
    assert out == "" and "Traceback" not in err


def test_server_absent(port: int) -> None:
    absent = free_udp_port()
    got, _out, err = m(absent, "--timeout", "0.1", "status")
    assert got == 3
    assert err == (f"marmctl: no reply from the server at 127.0.0.1:{absent} after 3 "
                   "attempts — is 'marmctl server' running?\n")


def test_environment_variables(port: int) -> None:
    r = run_marmctl(["ping", "-n", "1"], env={"MARM_PORT": str(port), "MARM_JSON": "1",
                                              "MARM_TIMEOUT": "0.5"})
    assert r.code == 0, r.err
    assert r.json()["received"] == 1


def test_scripted_shell_subprocess(port: int) -> None:
    r = run_marmctl(["--port", str(port), "shell"], input=(
        "motors start 26 --mode position\nbrakes release 26\nmove 26 --by 0.1 --time 0.4\n"
        "motors stop\n"))
    assert r.code == 0, r.err
    assert "brakes released: 26" in r.out and "motors stopped: 26" in r.out
