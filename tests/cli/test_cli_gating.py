"""Real-robot gating: against a server that reports a real bus (``--report-real-bus``,
the simulator underneath), commands that move the robot or write to a device ask on a
terminal and refuse off a terminal without ``--yes`` / ``MARM_YES=1``, before they send
anything; read-only commands never ask; on the simulator nothing asks."""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from pathlib import Path

import pexpect
import pytest
from cli_fixtures import MARMCTL, ROOT, run_cli

from marmctl import MarmClient
from marmctl.cli.gating import GATED_COMMANDS, gated_action
from marmctl.testing import SimServerProcess

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def real_port() -> Iterator[int]:
    """A simulated MARM whose server says it is a real robot."""
    with SimServerProcess(report_real_bus=True) as server:
        yield server.address[1]


def scratch_value(port: int) -> int:
    """user_data.uint8_value of drive 16 (a scratch object the tests write), read as an
    observer (beside a shell that controls the robot)."""
    with MarmClient("127.0.0.1", port, role="observer") as client:
        client.connect()
        return int(client.read_sdo(16, "user_data.uint8_value"))


def test_what_is_gated() -> None:
    for path in ("motors start", "move", "brakes release", "run trajectory",
                 "run gravity-comp", "procedure run", "sdo write", "sdo load",
                 "sdo rollback"):
        assert gated_action(path), path
    for path in ("status", "ping", "slaves", "sdo read", "sdo dump", "sdo diff",
                 "motors status", "motors stop", "brakes engage", "monitor", "record",
                 "procedure check", "procedure list", "running"):
        assert gated_action(path) is None, path
    assert len(GATED_COMMANDS) == 8


def test_off_a_terminal_a_real_robot_needs_yes(real_port: int) -> None:
    refused = run_cli(real_port, "motors", "start", "16", "--mode", "position")
    assert refused.code == 1, refused.err
    assert "runs a real robot (not the simulator)" in refused.err
    assert "`marmctl motors start` will start motors" in refused.err
    assert "--yes (MARM_YES=1)" in refused.err
    before = scratch_value(real_port)
    write = run_cli(real_port, "sdo", "write", "16", "user_data.uint8_value",
                    str(before ^ 0x55))
    assert write.code == 1 and "refused:" in write.err
    assert scratch_value(real_port) == before  # the refused write sent nothing
    read = run_cli(real_port, "sdo", "read", "16", "user_data.uint8_value")
    assert read.code == 0, read.err
    # read-only commands never ask
    assert run_cli(real_port, "status").code == 0
    assert run_cli(real_port, "slaves").code == 0
    # --yes and MARM_YES=1 let it run
    yes = run_cli(real_port, "--yes", "motors", "start", "16", "--mode", "position")
    assert yes.code == 0, yes.err
    env = run_cli(real_port, "motors", "start", "16", "--mode", "position",
                  env={"MARM_YES": "1"})
    assert env.code == 0, env.err
    proc = run_cli(real_port, "procedure", "run", "smoke")
    assert proc.code == 1 and "`marmctl procedure run` will run a procedure" in proc.err


def test_the_simulator_never_asks(marm_server: object) -> None:
    port = marm_server.address[1]  # type: ignore[attr-defined]
    done = run_cli(port, "motors", "start", "16", "--mode", "position")
    assert done.code == 0, done.err


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _spawn(port: int, tmp_path: Path, *args: str) -> pexpect.spawn:
    env = dict(os.environ, NO_COLOR="1", TERM="dumb", HOME=str(tmp_path))
    env.pop("MARM_YES", None)
    return pexpect.spawn(str(MARMCTL), ["--port", str(port), *args], cwd=ROOT, env=env,
                         encoding="utf-8", timeout=30, preexec_fn=_default_sigint)


def test_on_a_terminal_it_asks(real_port: int, tmp_path: Path) -> None:
    before = scratch_value(real_port)
    value = str(before ^ 0x0F)
    child = _spawn(real_port, tmp_path, "sdo", "write", "16", "user_data.uint8_value",
                   value)
    child.expect(r"runs a real robot .* will write to a device's object dictionary\. "
                 r"Continue\? \[y/N\]")
    child.sendline("n")
    child.expect("not confirmed: `marmctl sdo write` did nothing")
    child.expect(pexpect.EOF)
    child.close()
    assert child.exitstatus == 1
    assert scratch_value(real_port) == before  # declined: nothing written

    child = _spawn(real_port, tmp_path, "sdo", "write", "16", "user_data.uint8_value",
                   value)
    child.expect(r"Continue\? \[y/N\]")
    child.sendline("y")
    child.expect(pexpect.EOF)
    child.close()
    assert child.exitstatus == 0, child.before
    assert scratch_value(real_port) == int(value)  # confirmed: written


def test_a_procedure_is_refused_at_its_own_connection(real_port: int) -> None:
    """The run's connect step repeats the check (the CLI's probe may not have reached
    the server): refused there, nothing after it runs."""
    from marmctl.cli.context import CliContext
    from marmctl.cli.gating import confirm_real_robot
    from marmctl.procedures.report import StepStatus
    from marmctl.procedures.runner import run_procedure
    from marmctl.procedures.schema import load_procedure

    def confirm(info: object) -> None:
        confirm_real_robot(CliContext(port=real_port), info,  # type: ignore[arg-type]
                           "procedure run", interactive=False)

    with MarmClient("127.0.0.1", real_port) as client:
        report = run_procedure(client, load_procedure(ROOT / "configs" / "procedures" /
                                                      "smoke.yaml"), confirm=confirm)
        assert client.started_motors == {}
    first = report.steps[0]
    assert first.kind == "connect" and first.status is StepStatus.ERROR
    assert "NotConfirmed: refused:" in first.message
    assert all(s.status is StepStatus.SKIPPED for s in report.steps[1:]
               if not s.stop_procedure)


def test_a_scripted_shell_is_gated_per_command(real_port: int) -> None:
    """Commands typed in the shell are gated like one-shot commands: off a terminal a
    write or a start is refused without --yes (nothing sent), reads run."""
    before = scratch_value(real_port)
    script = (f"sdo read 16 user_data.uint8_value\n"
              f"sdo write 16 user_data.uint8_value {before ^ 0x33}\n"
              f"motors start 16 --mode position\n")
    refused = run_cli(real_port, "shell", "--history-file", os.devnull, input=script)
    assert refused.code == 1, refused.err  # the last line: not confirmed
    assert "`marmctl sdo write` will write to a device's object dictionary" in refused.err
    assert "`marmctl motors start` will start motors" in refused.err
    assert "motors started" not in refused.out
    assert scratch_value(real_port) == before  # nothing written
    allowed = run_cli(real_port, "--yes", "shell", "--history-file", os.devnull,
                      input=f"sdo write 16 user_data.uint8_value {before ^ 0x33}\n")
    assert allowed.code == 0, allowed.err
    assert scratch_value(real_port) == before ^ 0x33


def test_an_interactive_shell_asks_once(real_port: int, tmp_path: Path) -> None:
    before = scratch_value(real_port)
    child = _spawn(real_port, tmp_path, "shell", "--history-file", os.devnull)
    child.expect("runs a real robot .*asks first")
    child.expect(r"marm\[SLAVES_DESCRIBED\]> ")
    child.sendline(f"sdo write 16 user_data.uint8_value {before ^ 0x0C}")
    child.expect(r"will write to a device's object dictionary\. Continue\? \[y/N\]")
    child.sendline("n")
    child.expect("not confirmed: `marmctl sdo write` did nothing")
    child.expect(r"marm\[SLAVES_DESCRIBED\]> ")
    assert scratch_value(real_port) == before  # declined: nothing written
    child.sendline(f"sdo write 16 user_data.uint8_value {before ^ 0x0C}")
    child.expect(r"Continue\? \[y/N\]")
    child.sendline("y")
    child.expect("node 16: written")
    child.expect(r"marm\[SLAVES_DESCRIBED\]> ")
    child.sendline(f"sdo write 16 user_data.uint8_value {before}")  # confirmed: no question
    assert child.expect([r"Continue\?", "node 16: written"]) == 1
    child.expect(r"marm\[SLAVES_DESCRIBED\]> ")
    child.sendeof()
    child.expect(pexpect.EOF)
    child.close()
    assert child.exitstatus == 0
    assert scratch_value(real_port) == before
