"""``marmctl shell`` scripted through click's runner against an in-process simulated
MARM (the interactive shell through a pseudo-terminal: test_cli_shell_pty.py)."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from typing import Any

import pytest
from cli_fixtures import (
    CONFIG,
    in_process_server,
    ready_port,
    run_cli,
    wait_idle,
)

import marmctl.control.stream
from marmctl.cli.app import cli
from marmctl.cli.context import CliContext
from marmctl.cli.shell import Shell

pytestmark = pytest.mark.timeout(90)


@pytest.fixture(scope="module")
def sim_server() -> Iterator[Any]:
    with in_process_server() as srv:
        yield srv


@pytest.fixture
def port(sim_server: Any) -> int:
    return ready_port(sim_server)


def _json_docs(text: str) -> list[Any]:
    """Every top-level JSON document (object or array) printed in ``text``."""
    decoder = json.JSONDecoder()
    docs, i = [], 0
    while i < len(text):
        if text[i] in "[{" and (i == 0 or text[i - 1] == "\n"):
            doc, end = decoder.raw_decode(text, i)
            docs.append(doc)
            i = end
        else:
            i += 1
    return docs


SCRIPT = """\
# a comment, then a blank line

status
motors start 16 --mode position
sdo write 16 user_data.int8_value 1
--json motors status 16
move 16 --by 0.1 --time 0.4
brakes release 16
--json brakes engage 16
motors stop
sdo write 16 user_data.int8_value 0
shell
nosuch
help
"""


def test_scripted_shell_keeps_one_session(sim_server: Any, port: int) -> None:
    r = run_cli(port, "shell", "--history-file", os.devnull, input=SCRIPT)
    assert r.code == 0, r.err  # the last line (help) succeeded
    assert "CONNECTED" in r.out or "SLAVES_DESCRIBED" in r.out
    assert "motors started: 16" in r.out
    # the motors stayed started across lines: SDO writes are refused meanwhile
    assert ("marmctl: sdo write: not allowed in state MOTORS_STARTED (allowed in "
            "CONNECTED, SLAVES_DESCRIBED, MOTORS_STOPPED); SDO writes are allowed only while "
            "no motors run: stop them first (`motors stop`)") in r.err
    status, engaged = _json_docs(r.out)
    assert status[0]["started"] and status[0]["cia402_state"] == "OPERATION_ENABLED"
    assert engaged == {"brakes": "engaged", "ids": [16]}
    assert "move 16 in 0.4 s" in r.out and "brakes released: 16" in r.out
    assert "motors stopped: 16 (brakes engaged)" in r.out
    assert "node 16: written" in r.out  # after motors stop, writes are fine again
    assert "'shell' is not available inside the shell" in r.err
    assert "No such command 'nosuch'" in r.err
    assert "commands (as in marmctl" in r.out
    wait_idle(sim_server)
    assert sim_server.safety_events == []


def test_shell_exit_status_is_the_last_command(port: int) -> None:
    r = run_cli(port, "shell", "--history-file", os.devnull,
                input="ping -n 1\nsdo write 11 calibration.torque_sensor_gain 7\n")
    assert r.code == 2  # a value refused before sending: usage
    assert "must be within 0.5..2.0 per marm_drive.eds" in r.err
    r = run_cli(port, "shell", "--history-file", os.devnull,
                input="brakes release 11\n")
    assert r.code == 4


def test_leaving_the_shell_stops_the_motors(sim_server: Any, port: int) -> None:
    r = run_cli(port, "shell", "--history-file", os.devnull,
                input="motors start 26 --mode position\nbrakes release 26\n")
    assert r.code == 0, r.err
    assert "session ends: brakes engaged (26), motors stopped" in r.err
    wait_idle(sim_server)
    status = run_cli(port, "--json", "motors", "status", "26").json()[0]
    assert status["brake"] == "ENGAGED" and not status["started"]


class _InterruptingStream(marmctl.control.stream.ReferenceStream):
    def wait(self) -> None:
        if self.ticks >= 25:  # (not ==: a loop that falls behind skips ticks)
            raise KeyboardInterrupt
        super().wait()


def test_ctrl_c_in_a_scripted_shell_keeps_the_shell(sim_server: Any, port: int,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(marmctl.control.stream, "ReferenceStream", _InterruptingStream)
    r = run_cli(port, "shell", "--history-file", os.devnull, input=(
        "motors start 36 --mode position\nmove 36 --by 0.3 --time 5\n"
        "--json motors status 36\nmotors stop\n"))
    assert r.code == 0, r.err
    assert "move interrupted: references stopped, brakes engaged (36)" in r.err
    assert "motors stopped" not in r.err.split("move interrupted")[1].split("\n")[0]
    assert "marmctl: interrupted" in r.err
    (status,) = _json_docs(r.out)
    assert status[0]["started"] and status[0]["brake"] == "ENGAGED"
    assert "motors stopped: 36" in r.out
    wait_idle(sim_server)
    assert sim_server.safety_events == []


def test_shell_completions() -> None:
    shell = Shell(cli, CliContext(config_path=CONFIG), client=None,  # type: ignore[arg-type]
                  history_file=None)
    assert {"motors", "move", "sdo", "help", "exit", "reconnect"} <= \
        set(shell.completions(""))
    assert "server" not in shell.completions("") and "shell" not in shell.completions("")
    assert shell.completions("mo") == ["monitor", "motors", "move"]
    assert set(shell.completions("motors st")) == {"start", "status", "stop"}
    assert shell.completions("brakes release arm") == ["arm1", "arm2", "arm3"]
    assert shell.completions("sdo read 11 Statusw") == ["Statusword"]
    assert shell.completions("--json sdo read 11 statusw") == ["Statusword"]
    assert "--filter" in shell.completions("sdo info 11 --fi")
    assert shell.completions("help mo") == ["monitor", "motors", "move"]


def test_shell_fault_reset_is_refused_while_motors_run(sim_server: Any, port: int) -> None:
    """Issue 14.3: the shell offers the fault reset (`motors reset`), never under running
    motors."""
    script = ("motors start 16 --mode position\nmotors reset 16\nmotors stop\n"
              "--json motors reset 16\n")
    r = run_cli(port, "shell", "--history-file", os.devnull, input=script)
    assert r.code == 0, r.err
    assert ("marmctl: motors reset: not allowed in state MOTORS_STARTED (allowed in "
            "SLAVES_DESCRIBED, MOTORS_STOPPED); a fault reset is refused while motors run: "
            "stop them first (`motors stop`)") in r.err
    (doc,) = [d for d in _json_docs(r.out) if isinstance(d, dict) and "reset" in d]
    assert doc["reset"] == [16] and doc["motors"][0]["faults"] == []
    wait_idle(sim_server)


def test_the_shell_marks_stale_data_and_says_when_the_server_is_gone(
        capsys: pytest.CaptureFixture[str]) -> None:
    """The server dies under a shell: `motors status` first shows the data as stale with
    its age, then — NOT_ALIVE — says the server is not answering instead of a table."""
    import io
    import time

    from rich.console import Console

    from marmctl.client import MarmClient
    from marmctl.config import load_robot_config
    from marmctl.protocol.states import ClientState
    from marmctl.server.core import MarmServer

    srv = MarmServer(load_robot_config(CONFIG), sim=True, port=0,
                     switch_interval_s=0.0005).start()
    out, err = io.StringIO(), io.StringIO()
    obj = CliContext(port=int(srv.address[1]), config_path=CONFIG,
                     out=Console(file=out, width=200), err=Console(file=err, width=200))
    client = MarmClient("127.0.0.1", int(srv.address[1]), client_name="stale")
    try:
        client.connect()
        client.retrieve_slave_info()
        shell = Shell(cli, obj, client, history_file=None)
        assert shell.prompt() == "marm[SLAVES_DESCRIBED]> "  # the state's one name
        assert shell.execute(["--json", "motors", "status", "16"]) == 0
        (fresh,) = json.loads(capsys.readouterr().out)
        assert not fresh["stale"] and fresh["age_s"] < 1.0
        srv.close()
        time.sleep(0.3)  # > 10 periods without telemetry, < 1.5 s: not yet NOT_ALIVE
        assert client.state != ClientState.NOT_ALIVE
        assert shell.execute(["motors", "status", "16"]) == 0
        assert "stale: data " in out.getvalue()
        assert "marmctl: warning: this motor data is " in err.getvalue()
        end = time.monotonic() + 5.0
        while client.state != ClientState.NOT_ALIVE:
            assert time.monotonic() < end, "never NOT_ALIVE"
            time.sleep(0.02)
        shown = out.getvalue()
        assert shell.execute(["motors", "status", "16"]) == 3
        assert out.getvalue() == shown  # no table of old data
        message = capsys.readouterr().err
        assert "motors status: the server is not answering (no status for 1.5 s; its " \
            "last motor data is " in message
        assert shell.prompt() == "marm[NOT_ALIVE]> "
        assert shell.execute(["slaves", "--no-sdo"]) == 3  # no old description either
        assert out.getvalue() == shown
        assert "slaves: the server is not answering" in capsys.readouterr().err
    finally:
        client.stop_client()
        srv.close()


def test_the_safe_stop_decides_from_acknowledged_brake_state(
        sim_server: Any, port: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 18's flake: telemetry that predates the release shows the brake ENGAGED; the
    safe stop must engage it all the same (the server acknowledged the release)."""
    import dataclasses

    from marmctl.client import MarmClient
    from marmctl.control.safe_stop import safe_stop
    from marmctl.protocol.messages import (
        MOTOR_REF_DTYPE,
        AuxOp,
        BrakeStatus,
        ControlMode,
        RefFlag,
        make_records,
    )

    with MarmClient("127.0.0.1", port, client_name="stale-brake") as client:
        client.connect()
        client.retrieve_slave_info()
        client.start_motors({26: ControlMode.POSITION})
        assert client.brakes_maybe_released == frozenset()
        client.release_brakes([26])
        assert client.brakes_maybe_released == {26}
        fresh = client.motor
        monkeypatch.setattr(client, "motor", lambda i: None if (m := fresh(i)) is None
                            else dataclasses.replace(m, brake_status=BrakeStatus.ENGAGED))
        done = safe_stop(client, stop_motors=False)
        assert done == ["brakes engaged (26)"]
        assert client.brakes_maybe_released == frozenset()  # the ENGAGE was acknowledged
        # a brake released by a reference's aux op counts too (references get no ACK)
        here = fresh(26)
        assert here is not None
        client.feed_motors(make_records(
            MOTOR_REF_DTYPE, 1, motor_id=[26], control_mode=int(ControlMode.POSITION),
            position_ref_rad=[here.link_position_rad], gains=[(200, 0, 10, 0, 0)],
            aux_op=int(AuxOp.BRAKE_RELEASE)), RefFlag.LAST_REF)
        assert client.brakes_maybe_released == {26}
        assert safe_stop(client, stop_motors=False) == [
            "brakes engaged (26)"]
        assert client.brakes_maybe_released == frozenset()
        assert safe_stop(client, stop_motors=True) == [
            "motors stopped"]  # nothing to engage: acknowledged engaged
    wait_idle(sim_server)
    node = sim_server.emulator.physics.joint_state(26)
    assert BrakeStatus(int(node.brake_status)) == BrakeStatus.ENGAGED


def test_the_job_stop_procedure_is_the_same_safe_stop(sim_server: Any, port: int) -> None:
    """A job's stop (steps in its log, then the check in the telemetry) engages the
    brakes when a release was sent, and only then: the same decision as the shell's."""
    from marmctl.client import MarmClient
    from marmctl.control.stop_procedure import stop_procedure
    from marmctl.procedures.report import StepLog, StepStatus
    from marmctl.protocol.messages import ControlMode

    with MarmClient("127.0.0.1", port, client_name="job-stop") as client:
        client.connect()
        client.retrieve_slave_info()
        client.start_motors({26: ControlMode.POSITION})
        client.release_brakes([26])
        log = StepLog()
        assert stop_procedure(client, log, [26])
        assert [(s.kind, s.status, s.message) for s in log.steps] == [
            ("engage_brakes", StepStatus.PASSED, "ENGAGE_BRAKES acknowledged"),
            ("stop_motors", StepStatus.PASSED, "STOP_MOTORS acknowledged"),
            ("verify", StepStatus.PASSED, "1 brakes ENGAGED, no drive enabled")]
        assert all(s.stop_procedure for s in log.steps)
        client.start_motors({26: ControlMode.POSITION})  # no release this time
        log = StepLog()
        assert stop_procedure(client, log, [26])
        assert [(s.kind, s.message) for s in log.steps][:2] == [
            ("engage_brakes", "not needed: the server acknowledged every brake engaged"),
            ("stop_motors", "STOP_MOTORS acknowledged")]
        log = StepLog()
        assert stop_procedure(client, log, [26])  # stopped already: nothing to send
        assert [(s.kind, s.message) for s in log.steps][:2] == [
            ("engage_brakes", "not needed: the server acknowledged every brake engaged"),
            ("stop_motors", "already stopped")]
    wait_idle(sim_server)
