"""``marmctl shell`` driven interactively through a pseudo-terminal (pexpect) against a
``marmctl server --sim`` subprocess: connect, Tab completion, start motors, move, Ctrl-C
(references stopped, brakes engaged, prompt back), engage, stop, Ctrl-D; the history."""

from __future__ import annotations

import contextlib
import io
import os
import re
import signal
import time
from pathlib import Path

import pexpect
import pytest
from cli_fixtures import MARMCTL, ROOT, run_cli, shared_server_process

pytestmark = pytest.mark.timeout(90)


@pytest.fixture
def server_port() -> int:
    return shared_server_process()


PROMPT = r"marm\[{}\]> "


def default_sigint() -> None:
    """In the child before exec: Ctrl-C back to its default. A test run started in the
    background by a shell without job control ignores SIGINT, and children inherit that."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_interactive_shell_through_a_pty(server_port: int, tmp_path: Path) -> None:
    history = tmp_path / "history"
    # faulthandler: on a hang the test sends SIGABRT and the log shows every thread's stack
    env = dict(os.environ, NO_COLOR="1", TERM="dumb", HOME=str(tmp_path),
               MARM_HISTORY=str(history), PYTHONFAULTHANDLER="1")
    child = pexpect.spawn(str(MARMCTL), ["--port", str(server_port), "shell"], cwd=ROOT,
                          env=env, encoding="utf-8", timeout=20, dimensions=(50, 200),
                          preexec_fn=default_sigint)
    log = io.StringIO()
    child.logfile_read = log
    try:
        child.expect(PROMPT.format("SLAVES_DESCRIBED"))
        # Tab completes an EDS object name of the chosen node
        child.send("sdo read 16 Statusw\t")
        child.expect("Statusword")
        child.sendline("")
        child.expect(r"0x6041")
        child.expect(PROMPT.format("SLAVES_DESCRIBED"))

        for attempt in range(2):
            child.sendline("motors start 16 --mode position")
            # on a very loaded machine the server may miss its enable deadline (its
            # business, tested in tests/server): then try once more
            if child.expect(["motors started: 16", r"START_MOTORS refused: TIMEOUT"]) == 0:
                break
            assert attempt == 0, log.getvalue()
            child.expect(PROMPT.format("SLAVES_DESCRIBED"))
        child.expect(PROMPT.format("MOTORS_STARTED"))

        child.sendline("move 16 --by 0.5 --time 30")
        child.expect(r"moving 16 [+-]\d\.\d{4} -> [+-]\d\.\d{4} rad in 30 s")
        time.sleep(1.0)  # well inside the move: references are streaming
        child.sendintr()
        child.expect(r"move interrupted: references stopped, brakes engaged \(16\)")
        child.expect("marmctl: interrupted")
        child.expect(PROMPT.format("MOTORS_STARTED"))  # the shell is still there

        child.sendline("--json motors status 16")
        child.expect(r'"started": (\w+)')
        assert child.match.group(1) == "true"
        child.expect(r'"brake": "(\w+)"')
        assert child.match.group(1) == "ENGAGED"
        child.expect(PROMPT.format("MOTORS_STARTED"))

        child.sendline("brakes engage 16")
        child.expect("brakes engaged: 16")
        child.expect(PROMPT.format("MOTORS_STARTED"))
        child.sendline("motors stop")
        child.expect(r"motors stopped: 16 \(brakes engaged\)")
        child.expect(PROMPT.format("MOTORS_STOPPED"))

        child.sendcontrol("c")  # at the prompt: a fresh line, nothing else
        child.expect(PROMPT.format("MOTORS_STOPPED"))
        child.sendeof()
        child.expect(pexpect.EOF)
    except (pexpect.TIMEOUT, pexpect.EOF) as exc:
        if child.isalive():  # where it hangs: faulthandler's dump of every thread
            child.kill(signal.SIGABRT)
            with contextlib.suppress(pexpect.TIMEOUT, pexpect.EOF):
                child.expect(pexpect.EOF, timeout=5)
        raise AssertionError(f"shell session failed:\n{log.getvalue()}") from exc
    finally:
        if child.isalive():
            child.kill(signal.SIGKILL)
        child.close(force=True)
    assert child.exitstatus == 0, log.getvalue()
    text = history.read_text()
    for line in ("motors start 16 --mode position", "move 16 --by 0.5 --time 30",
                 "motors stop"):
        assert line in text
    # the server is free again: the shell disconnected
    r = run_cli(server_port, "--json", "status")
    assert r.code == 0, r.err
    assert r.json()["state"] == "IDLE"  # status observes; nobody controls any more
    assert re.search(r"comm_breaks\": 0", r.out)
