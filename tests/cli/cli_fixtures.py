"""Helpers of the CLI tests: an in-process simulated MARM server, a runner that goes
through ``marmctl.cli.main`` (so exceptions become exit codes exactly as in the console
script), and a ``marmctl server --sim`` subprocess.

Import explicitly (``from cli_fixtures import ...``); each test module defines its own
module-scoped fixture on :func:`in_process_server`, so each module starts one server.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from click.testing import CliRunner

from marmctl.control.supervisor import ChildFailed, ChildProcess

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "configs" / "marm.yaml"
MARMCTL = ROOT / ".venv" / "bin" / "marmctl"


@dataclass
class Result:
    """What one marmctl invocation produced."""

    code: int
    out: str
    err: str

    def json(self) -> Any:
        """stdout parsed as JSON."""
        return json.loads(self.out)


def run_cli(port: int | None, *args: str, input: str | None = None,
            env: dict[str, str] | None = None) -> Result:
    """``marmctl [--port P] ARGS`` in this process, through ``marmctl.cli.main``."""
    from marmctl.cli import main

    argv = [*(["--port", str(port)] if port is not None else []), *args]
    runner = CliRunner()
    with runner.isolation(input=input, env=env) as (out, err, _):
        code = main(argv)
    return Result(int(code), out.getvalue().decode(), err.getvalue().decode())


def free_udp_port() -> int:
    """A UDP port nobody listens on (bound then released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


#: comm-break threshold of the in-process server (see :func:`in_process_server`)
COMM_BREAK_S = 0.25
#: reference-rate window of the in-process server: never full in these tests
RATE_WINDOW = 10_000


def warm_up(port: int, timeout_s: float = 30.0) -> None:
    """Wait until the server on ``port`` describes all 23 nodes, then leave it idle."""
    from marmctl.testing import wait_until_described

    wait_until_described(("127.0.0.1", port), 23, timeout_s)


@contextlib.contextmanager
def in_process_server() -> Iterator[Any]:
    """A started ``MarmServer(sim=True)`` on a free port of 127.0.0.1, warmed up.

    Client, server and physics share this process (and the GIL) on a test machine that
    may be loaded, so the reference loop of ``move`` cannot keep 250-333 Hz for sure:
    the comm-break threshold is :data:`COMM_BREAK_S` instead of 10 ms and the
    reference-rate window :data:`RATE_WINDOW` samples (never full here) so that
    scheduling does not stop the robot. The safety checks are the server tests' business
    (a test here stalls on purpose for longer than the threshold); the subprocess tests
    run the real reference-rate check.
    """
    from marmctl.config import load_robot_config
    from marmctl.server.core import MarmServer

    srv = MarmServer(load_robot_config(CONFIG), sim=True, port=0, switch_interval_s=0.0005,
                     comm_break_threshold_s=COMM_BREAK_S, rolling_window=RATE_WINDOW)
    with srv:
        warm_up(int(srv.address[1]))
        wait_idle(srv)
        yield srv


def wait_idle(srv: Any, timeout_s: float = 5.0) -> None:
    """Wait until the in-process server has no session (the previous command left)."""
    from marmctl.protocol.states import ServerState

    end = time.monotonic() + timeout_s
    while srv.session.state != ServerState.IDLE:
        if time.monotonic() > end:
            raise AssertionError(f"server still in {srv.session.state.name}")
        time.sleep(0.01)


def ready_port(srv: Any) -> int:
    """The in-process server's port, once it is idle (no session left over)."""
    wait_idle(srv)
    return int(srv.address[1])


_LISTENING = re.compile(r"listening on udp://\S*:(\d+)")


@contextlib.contextmanager
def server_process(*args: str, ready_timeout_s: float = 60.0
                   ) -> Iterator[tuple[ChildProcess, int]]:
    """``marmctl server --sim --port 0 ARGS`` (the real console script) in a subprocess,
    once its ready line is on stderr; terminated (SIGTERM) at the end."""
    child = ChildProcess([str(MARMCTL), "server", "--sim", "--port", "0", *args],
                         stderr="stdout", log_lines=200, cwd=ROOT)
    child.start()
    try:
        try:
            match = child.wait_for_line(_LISTENING, ready_timeout_s, "the server")
        except ChildFailed as exc:
            raise AssertionError(f"the server did not start: {exc}") from None
        port = int(match.group(1))
        warm_up(port)
        yield child, port
    finally:
        child.stop(10.0)


_shared: dict[str, Any] = {}
_shared_lock = threading.Lock()


def shared_server_process() -> int:
    """The port of ONE ``marmctl server --sim`` subprocess shared by the test modules
    that need a real server process (started on first use, stopped after the CLI
    tests).

    A loaded test machine may pause a client process for more than the real 10 ms (or
    a second), or slow its reference loop: this server runs with a 250 ms comm-break
    threshold, a rate window that does not fill in these tests and a 5 s client-silence
    limit. The safety checks are the server tests' business; these tests are about the
    command line.
    """
    import atexit

    with _shared_lock:
        if "port" not in _shared:
            cm = server_process("--comm-break-ms", "250", "--rolling-window", "100000",
                                "--client-silence-ms", "5000")
            _proc, port = cm.__enter__()
            _shared["port"] = port
            _shared["cm"] = cm
            atexit.register(stop_shared_server_process)
        return int(_shared["port"])


def stop_shared_server_process() -> None:
    """Stop the shared server if it was started (``tests/cli/conftest.py`` calls this once
    the CLI tests are done: its simulated robot costs a quarter of a core, which the
    later timing tests of the suite must not share)."""
    with _shared_lock:
        cm = _shared.pop("cm", None)
        _shared.pop("port", None)
    if cm is not None:
        cm.__exit__(None, None, None)


def run_marmctl(args: Sequence[str], *, env: dict[str, str] | None = None,
                timeout_s: float = 30.0, input: str | None = None) -> Result:
    """The real console script in a subprocess."""
    full_env = dict(os.environ, NO_COLOR="1", **(env or {}))
    proc = subprocess.run([str(MARMCTL), *args], cwd=ROOT, capture_output=True, text=True,
                          env=full_env, timeout=timeout_s, input=input)
    return Result(proc.returncode, proc.stdout, proc.stderr)


def python() -> str:
    """The interpreter of the test run."""
    return sys.executable
