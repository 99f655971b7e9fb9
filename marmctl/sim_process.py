"""The realtime simulator in its own process, as a context manager.

``SimProcess`` runs ``python -m slave_emulators`` (the emulated MARM on a marmsim bus
hub, or some of its nodes on a bus given with ``bus``) as a child process, waits for its
ready line and stops it on exit, leaving no process behind. It talks to the emulator only
through the process boundary — the bus and the fault-injection lines on stdin — so
marmctl never imports the emulator here.
"""

from __future__ import annotations

import collections
import contextlib
import math
import os
import queue
import re
import signal
import subprocess
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import can

from marmctl.errors import MarmError

_READY = re.compile(r"(?:marmsim|sim) ready: interface=(\S+) channel=(\S+) fd=(\w+)")


class SimulatorError(MarmError):
    """The simulator process did not start, or died."""


class SimProcess:
    """A realtime emulated MARM in a child process.

    :param config_path: robot topology (default: the emulator's own default).
    :param port: marmsim hub TCP port on 127.0.0.1 (0 = pick a free one).
    :param state_dir: where the emulated nodes store parameters.
    :param startup_timeout_s: how long to wait for the ready line.
    :param module: the module run with ``python -m`` (another program that prints the
        same ready line, e.g. a benchmark's lean responder).
    :param extra_args: more arguments for it.
    :param fifo_priority: start the child under SCHED_FIFO at this priority when the OS
        allows it (its threads inherit it), silently as is otherwise.
    :param bus: ``IFACE:CHANNEL`` of a python-can bus to join instead of hosting a hub
        (``marmsim:127.0.0.1:29536``: another simulator's hub); ``port`` is then unused.
    :param nodes: emulate only these node ids (partial hardware in the loop).
    """

    def __init__(
        self,
        config_path: Path | None = None,
        port: int = 0,
        state_dir: Path | None = None,
        startup_timeout_s: float = 30.0,
        module: str = "slave_emulators",
        extra_args: Sequence[str] = (),
        fifo_priority: int | None = None,
        bus: str | None = None,
        nodes: Sequence[int] | None = None,
    ) -> None:
        self.config_path = config_path
        self.port = port
        self.state_dir = state_dir
        self.startup_timeout_s = startup_timeout_s
        self.module = module
        self.extra_args = tuple(extra_args)
        self.fifo_priority = fifo_priority
        self.bus = bus
        self.nodes = None if nodes is None else tuple(nodes)
        self.channel = ""
        self.interface = "marmsim"
        self._proc: subprocess.Popen[str] | None = None
        self._lines: queue.Queue[str] = queue.Queue()
        self._reader: threading.Thread | None = None
        # the child's stderr is drained all the time (a full pipe would stall it); the
        # tail is kept for the error messages
        self._stderr: collections.deque[str] = collections.deque(maxlen=100)
        self._stderr_reader: threading.Thread | None = None

    def start(self) -> SimProcess:
        """Start the child and wait until every emulated node has booted.

        :raises SimulatorError: the process exited or stayed silent.
        """
        cmd = [sys.executable, "-m", self.module]
        cmd += ["--port", str(self.port)] if self.bus is None else ["--bus", self.bus]
        if self.nodes is not None:
            cmd += ["--nodes", ",".join(str(i) for i in self.nodes)]
        if self.config_path is not None:
            cmd += ["--config", str(self.config_path)]
        if self.state_dir is not None:
            cmd += ["--state-dir", str(self.state_dir)]
        cmd += self.extra_args
        priority = self.fifo_priority

        def realtime() -> None:  # in the child, before exec
            with contextlib.suppress(AttributeError, OSError):
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority or 1))

        self._proc = subprocess.Popen(
            cmd,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            bufsize=1,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
            preexec_fn=realtime if priority is not None else None,
        )
        self._reader = threading.Thread(target=self._read_stdout, daemon=True)
        self._reader.start()
        self._stderr_reader = threading.Thread(target=self._read_stderr, daemon=True)
        self._stderr_reader.start()
        while True:
            try:
                line = self._lines.get(timeout=self.startup_timeout_s)
            except queue.Empty:
                self.stop()
                raise SimulatorError(
                    f"the simulator printed no ready line within {self.startup_timeout_s:.0f} s"
                ) from None
            if line == "":  # EOF: the child died
                err = self._stderr_tail()
                self.stop()
                raise SimulatorError(f"the simulator exited during start-up: {err}")
            match = _READY.search(line)
            if match:
                self.interface, self.channel = match.group(1), match.group(2)
                return self

    def _read_stdout(self) -> None:
        assert self._proc is not None and self._proc.stdout is not None
        for line in self._proc.stdout:
            self._lines.put(line.rstrip("\n"))
        self._lines.put("")

    def _read_stderr(self) -> None:
        assert self._proc is not None and self._proc.stderr is not None
        with contextlib.suppress(ValueError, OSError):  # closed by stop()
            for line in self._proc.stderr:
                self._stderr.append(line.rstrip("\n"))

    def _stderr_tail(self) -> str:
        if self._proc is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._proc.wait(timeout=2)
        if self._stderr_reader is not None:
            self._stderr_reader.join(2.0)
        return "\n".join(self._stderr).strip()[-2000:] or "no output"

    @property
    def pid(self) -> int | None:
        """The child's process id (None when not running)."""
        return None if self._proc is None else self._proc.pid

    def cpu_s(self) -> float:
        """CPU time the child has used so far, user + system (Linux; NaN elsewhere)."""
        if self._proc is None:
            return math.nan
        try:
            stat = Path(f"/proc/{self._proc.pid}/stat").read_text()
        except OSError:
            return math.nan
        fields = stat.rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def join(self, **kwargs: Any) -> can.BusABC:
        """A new python-can bus joined to the simulator's hub (``kwargs`` override
        :attr:`bus_kwargs`, e.g. ``reconnect=False``)."""
        return can.Bus(**{**self.bus_kwargs, **kwargs})

    @property
    def bus_kwargs(self) -> dict[str, object]:
        """python-can parameters to join the simulated bus."""
        return {"interface": self.interface, "channel": self.channel, "fd": True}

    @property
    def bus_spec(self) -> str:
        """The ``--bus`` argument of ``marmctl server`` for this simulator."""
        return f"{self.interface}:{self.channel}"

    def inject(self, command: str, timeout_s: float = 5.0) -> str:
        """Send one fault-injection line (``drop_node 12``) and return the reply line.

        :raises SimulatorError: not running, no reply, or the emulator refused it.
        """
        proc = self._proc
        if proc is None or proc.stdin is None or proc.poll() is not None:
            raise SimulatorError("the simulator is not running")
        proc.stdin.write(command.strip() + "\n")
        proc.stdin.flush()
        try:
            reply = self._lines.get(timeout=timeout_s)
        except queue.Empty:
            raise SimulatorError(f"no reply to {command!r} within {timeout_s} s") from None
        if reply.startswith("error"):
            raise SimulatorError(f"the simulator refused {command!r}: {reply}")
        return reply

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop the child (SIGTERM, then SIGKILL) and reap it."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=timeout_s)
        for stream in (proc.stdin, proc.stdout, proc.stderr):
            with contextlib.suppress(Exception):
                if stream is not None:
                    stream.close()

    def __enter__(self) -> SimProcess:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()
