"""The one child-process supervisor: start a program, wait for its ready line, talk to it
in lines, stop it and reap it, leaving no process behind.

:class:`ChildProcess` is what the simulator (:class:`marmctl.sim_process.SimProcess`),
the demo's server (:class:`marmctl.demo.ServerProcess`) and the pytest plugin's simulated
server (:class:`marmctl.testing.SimServerProcess`) are built on. Its stdout is read by a
thread of its own into a queue of lines (a full pipe would stall the child); stderr is
either merged into stdout, drained into a tail kept for error messages, or left to the
parent's. Stopping asks first (a signal, or the program's own quit line), waits, then
SIGTERM, then SIGKILL, and always reaps.
"""

from __future__ import annotations

import collections
import contextlib
import os
import queue
import re
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from marmctl.control.realtime import ordinary_scheduling

__all__ = ["STDERR_MODES", "ChildFailed", "ChildProcess"]

#: Where the child's stderr goes: into stdout, drained into :meth:`ChildProcess.stderr_tail`,
#: or the parent's stderr.
STDERR_MODES = ("stdout", "tail", "inherit")


class ChildFailed(RuntimeError):
    """The child exited during start-up, stayed silent, or is gone.

    :ivar exited: it exited (False: it stayed silent, or is not running).
    :ivar output: its last output (:meth:`ChildProcess.stderr_tail`) when it exited.
    """

    def __init__(self, message: str, *, exited: bool = False, output: str = "") -> None:
        super().__init__(message)
        self.exited = exited
        self.output = output


class ChildProcess:
    """A supervised child process.

    :param cmd: the program and its arguments.
    :param stdin: give the child a stdin pipe (:meth:`write_line`); else /dev/null.
    :param stderr: ``"stdout"``, ``"tail"`` or ``"inherit"`` (see :data:`STDERR_MODES`).
    :param preexec_fn: run in the child before exec (e.g.
        :func:`marmctl.control.realtime.fifo_preexec`).
    :param stop_signal: the signal :meth:`stop` asks with (None: :meth:`stop`'s ``ask``).
    :param log_lines: keep this many stdout lines in :attr:`log` (all: None).
    :param cwd: the child's working directory (default: this process's).
    :raises ValueError: an unknown ``stderr`` mode.
    """

    def __init__(self, cmd: Sequence[str], *, stdin: bool = False, stderr: str = "tail",
                 preexec_fn: Callable[[], None] | None = None,
                 stop_signal: int | None = signal.SIGTERM,
                 log_lines: int | None = None, cwd: Path | str | None = None) -> None:
        if stderr not in STDERR_MODES:
            raise ValueError(f"stderr must be one of {STDERR_MODES}, got {stderr!r}")
        self.cmd = list(cmd)
        self.stdin = stdin
        self.stderr = stderr
        self.preexec_fn = preexec_fn
        self.stop_signal = stop_signal
        self.cwd = cwd
        self.log: collections.deque[str] = collections.deque(maxlen=log_lines)
        self._proc: subprocess.Popen[str] | None = None
        self._lines: queue.Queue[str | None] = queue.Queue()
        self._tail: collections.deque[str] = collections.deque(maxlen=100)
        self._readers: list[threading.Thread] = []
        self._write_lock = threading.Lock()
        self._eof = threading.Event()  #: the child's stdout closed

    # -- life cycle
    def start(self) -> None:
        """Start the child (do not wait for anything: :meth:`wait_for_line`)."""
        self._lines = queue.Queue()
        self._eof.clear()
        self._tail.clear()
        err: int | None = {"stdout": subprocess.STDOUT, "tail": subprocess.PIPE,
                           "inherit": None}[self.stderr]
        # a child starts under the ordinary policy unless its preexec_fn says otherwise,
        # even when started from a realtime thread (a controller's, a test's)
        with ordinary_scheduling():
            self._proc = subprocess.Popen(
                self.cmd, stdin=subprocess.PIPE if self.stdin else subprocess.DEVNULL,
                stdout=subprocess.PIPE, stderr=err, text=True, bufsize=1,
                env={**os.environ, "PYTHONUNBUFFERED": "1"}, preexec_fn=self.preexec_fn,
                cwd=self.cwd)
        self._readers = [threading.Thread(target=self._read_stdout, daemon=True)]
        if self.stderr == "tail":
            self._readers.append(threading.Thread(target=self._read_stderr, daemon=True))
        for t in self._readers:
            t.start()

    def wait_for_line(self, pattern: re.Pattern[str], timeout_s: float, what: str
                      ) -> re.Match[str]:
        """The first stdout line that matches ``pattern`` (earlier lines are skipped).

        :raises ChildFailed: no such line within ``timeout_s``, or the child
            exited first (the message names ``what`` and the child's last output); the
            child is stopped then.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            line = self.read_line(max(0.0, deadline - time.monotonic()))
            if line is None:
                exited = self._eof.is_set() or not self.running  # its stdout closed: it ends
                tail = self.stderr_tail() if exited else ""
                self.stop()
                if exited:
                    raise ChildFailed(f"{what} exited during start-up: {tail}", exited=True,
                                      output=tail)
                raise ChildFailed(f"{what} printed no ready line within {timeout_s:g} s")
            match = pattern.search(line)
            if match:
                return match

    def read_line(self, timeout_s: float) -> str | None:
        """The next stdout line; None on a timeout or once the child's stdout closed."""
        try:
            line = self._lines.get(timeout=timeout_s)
        except queue.Empty:
            return None
        if line is None:
            self._lines.put(None)  # stays closed for the next readers
        return line

    def write_line(self, text: str) -> None:
        """One line to the child's stdin.

        :raises ChildFailed: not running, or its stdin is closed.
        """
        proc = self._proc
        if proc is None or proc.stdin is None or proc.poll() is not None:
            raise ChildFailed("the child process is not running")
        try:
            with self._write_lock:
                proc.stdin.write(text.rstrip("\n") + "\n")
                proc.stdin.flush()
        except (BrokenPipeError, OSError, ValueError) as exc:
            raise ChildFailed(f"the child process is gone ({exc})") from None

    def stop(self, timeout_s: float = 10.0, *,
             ask: Callable[[subprocess.Popen[str]], None] | None = None) -> None:
        """Stop the child and reap it: ``ask`` it (default: :attr:`stop_signal`), wait up
        to ``timeout_s``, then SIGTERM (3 s), then SIGKILL. Idempotent."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        if proc.poll() is None:
            with contextlib.suppress(Exception):
                if ask is not None:
                    ask(proc)
                elif self.stop_signal is not None:
                    proc.send_signal(self.stop_signal)
            try:
                proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                if self.stop_signal != signal.SIGTERM or ask is not None:
                    proc.terminate()
                    with contextlib.suppress(subprocess.TimeoutExpired):
                        proc.wait(timeout=3.0)
                if proc.poll() is None:
                    proc.kill()
                    proc.wait(timeout=timeout_s)
        for stream in (proc.stdin, proc.stdout, proc.stderr):
            with contextlib.suppress(Exception):
                if stream is not None:
                    stream.close()

    # -- state
    @property
    def process(self) -> subprocess.Popen[str] | None:
        """The child (None when not running)."""
        return self._proc

    @property
    def running(self) -> bool:
        """Started and not exited."""
        return self._proc is not None and self._proc.poll() is None

    @property
    def pid(self) -> int | None:
        """The child's process id (None when not running)."""
        return None if self._proc is None else self._proc.pid

    def cpu_s(self) -> float:
        """CPU time the child has used so far, user + system (Linux; NaN elsewhere)."""
        if self._proc is None:
            return float("nan")
        try:
            stat = Path(f"/proc/{self._proc.pid}/stat").read_text()
        except OSError:
            return float("nan")
        fields = stat.rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def stderr_tail(self) -> str:
        """The child's last output (its stderr tail, or its last stdout lines when
        stderr is merged), once it exited (waits up to 2 s for it)."""
        if self._proc is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._proc.wait(timeout=2)
        for t in self._readers[1:]:
            t.join(2.0)
        lines = self._tail if self.stderr == "tail" else list(self.log)[-5:]
        return "\n".join(lines).strip()[-2000:] or "no output"

    # -- readers
    def _read_stdout(self) -> None:
        proc = self._proc
        assert proc is not None and proc.stdout is not None
        with contextlib.suppress(ValueError, OSError):  # closed by stop()
            for line in proc.stdout:
                line = line.rstrip("\n")
                self.log.append(line)
                self._lines.put(line)
        self._eof.set()
        self._lines.put(None)

    def _read_stderr(self) -> None:
        proc = self._proc
        assert proc is not None and proc.stderr is not None
        with contextlib.suppress(ValueError, OSError):  # closed by stop()
            for line in proc.stderr:
                self._tail.append(line.rstrip("\n"))
