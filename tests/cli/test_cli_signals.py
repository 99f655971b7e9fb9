"""A ``marmctl move`` stopped by a signal (a script's ``kill``): the same safe stop and
DISCONNECT as Ctrl-C, checked on the emulated drive, and the robot free for the next
client at once."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Iterator
from typing import Any

import pytest
from cli_fixtures import MARMCTL, ROOT, in_process_server, ready_port

from marmctl.client import MarmClient
from marmctl.protocol.messages import BrakeStatus
from marmctl.protocol.states import ServerState
from marmctl.testing import wait_until

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def sim_server() -> Iterator[Any]:
    with in_process_server() as srv:
        yield srv


def _brake(srv: Any, node: int) -> BrakeStatus:
    return BrakeStatus(int(srv.emulator.physics.joint_state(node).brake_status))


def _ignore_sigint() -> None:
    """What a shell without job control does to a job started with ``&``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.mark.parametrize(("sig", "code", "ignored_sigint"), [
    (signal.SIGTERM, 143, False),
    (signal.SIGHUP, 129, False),
    (signal.SIGINT, 130, True),  # SIGINT left ignored by the parent: restored
], ids=["SIGTERM", "SIGHUP", "SIGINT-ignored-by-parent"])
def test_a_signalled_move_stops_safely_and_frees_the_robot(
        sim_server: Any, sig: signal.Signals, code: int, ignored_sigint: bool) -> None:
    port = ready_port(sim_server)
    node = 16
    proc = subprocess.Popen(
        [str(MARMCTL), "--port", str(port), "move", str(node), "--by", "0.3", "--time",
         "20"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=dict(os.environ, NO_COLOR="1"),
        preexec_fn=_ignore_sigint if ignored_sigint else None)
    try:
        wait_until(lambda: sim_server.session.state == ServerState.MOTORS_CONTROLLED
              and _brake(sim_server, node) == BrakeStatus.RELEASED, 30.0,
              "the move streaming with the brake released")
        proc.send_signal(sig)
        _out, err = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert proc.returncode == code, err
    if sig != signal.SIGINT:
        assert f"marmctl: terminated by {sig.name}" in err
    assert "move interrupted: references stopped, brakes engaged (16), motors stopped" \
        in err
    # the safe stop ran before the exit: the drive's brake is engaged on the emulator
    wait_until(lambda: _brake(sim_server, node) == BrakeStatus.ENGAGED, 1.0, "brake engaged")
    # and the session ended with a DISCONNECT: the next client connects at once
    signalled = time.monotonic()
    with MarmClient("127.0.0.1", port, client_name="next") as client:
        client.connect()
        assert time.monotonic() - signalled < 5.0


def test_a_signalled_shell_stops_safely(sim_server: Any) -> None:
    """SIGTERM while a shell holds a released brake: the shell leaves the safe way."""
    port = ready_port(sim_server)
    node = 26
    proc = subprocess.Popen(
        [str(MARMCTL), "--port", str(port), "shell", "--history-file", os.devnull],
        cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True, env=dict(os.environ, NO_COLOR="1"))
    try:
        assert proc.stdin is not None
        proc.stdin.write(f"motors start {node} --mode position\nbrakes release {node}\n")
        proc.stdin.flush()  # stdin stays open: the shell waits for the next line
        wait_until(lambda: _brake(sim_server, node) == BrakeStatus.RELEASED, 30.0,
                   "the brake released")
        proc.send_signal(signal.SIGTERM)
        _out, err = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert proc.returncode == 143, err
    assert "marmctl: shell terminated by SIGTERM" in err
    assert f"brakes engaged ({node}), motors stopped" in err
    wait_until(lambda: _brake(sim_server, node) == BrakeStatus.ENGAGED, 1.0, "brake engaged")
    wait_until(lambda: sim_server.session.controller is None, 5.0, "the session ended")
