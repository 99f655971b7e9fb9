"""The one child-process supervisor: ready line, lines both ways, stop and reap."""

from __future__ import annotations

import re
import signal
import sys

import pytest

from marmctl.control.supervisor import ChildFailed, ChildProcess

_ECHO = ("import sys\nprint('booting')\nprint('ready: port=4242')\n"
         "for line in sys.stdin:\n    print('echo ' + line.strip())\n")


def test_ready_line_then_lines_both_ways_then_stop() -> None:
    child = ChildProcess([sys.executable, "-c", _ECHO], stdin=True)
    child.start()
    try:
        match = child.wait_for_line(re.compile(r"ready: port=(\d+)"), 20.0, "the echo")
        assert match.group(1) == "4242"
        assert child.running and child.pid is not None
        child.write_line("hello")
        assert child.read_line(10.0) == "echo hello"
        assert list(child.log)[:2] == ["booting", "ready: port=4242"]
    finally:
        child.stop()
    assert not child.running and child.pid is None
    child.stop()  # idempotent
    with pytest.raises(ChildFailed):
        child.write_line("nobody there")


def test_a_child_that_dies_during_start_up_says_why() -> None:
    child = ChildProcess([sys.executable, "-c", "import sys; sys.exit('no config here')"])
    child.start()
    with pytest.raises(ChildFailed, match="the thing exited during start-up: no config") \
            as info:
        child.wait_for_line(re.compile("ready"), 20.0, "the thing")
    assert info.value.exited
    assert child.pid is None  # stopped and reaped


def test_a_child_that_ignores_the_signal_is_killed() -> None:
    stubborn = ("import signal, time\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\n"
                "print('ready', flush=True)\ntime.sleep(60)\n")
    child = ChildProcess([sys.executable, "-c", stubborn], stop_signal=signal.SIGINT,
                         stderr="stdout")
    child.start()
    child.wait_for_line(re.compile("ready"), 20.0, "the stubborn one")
    proc = child.process
    assert proc is not None
    child.stop(timeout_s=0.5)
    assert proc.returncode is not None  # reaped: SIGINT ignored, SIGTERM ended it
    assert proc.returncode == -signal.SIGTERM


def test_a_silent_child_is_stopped_after_the_timeout() -> None:
    child = ChildProcess([sys.executable, "-c", "import time; time.sleep(60)"])
    child.start()
    proc = child.process
    with pytest.raises(ChildFailed, match=r"printed no ready line within 0\.5 s") as info:
        child.wait_for_line(re.compile("ready"), 0.5, "the quiet one")
    assert not info.value.exited
    assert proc is not None and proc.returncode == -signal.SIGTERM
