"""The realtime simulator in its own process, as a context manager.

``SimProcess`` runs ``python -m slave_emulators`` (the emulated MARM on a marmsim bus
hub, or some of its nodes on a bus given with ``bus``) as a child process
(:class:`~marmctl.control.supervisor.ChildProcess`), waits for its ready line and stops
it on exit, leaving no process behind. It talks to the emulator only
through the process boundary — the bus and the fault-injection lines on stdin — so
marmctl never imports the emulator here.
"""

from __future__ import annotations

import math
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import can

from marmctl.control.realtime import fifo_preexec
from marmctl.control.supervisor import ChildFailed, ChildProcess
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
        self._child: ChildProcess | None = None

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
        # the child's stderr is drained all the time (a full pipe would stall it); the
        # tail is kept for the error messages
        child = ChildProcess(cmd, stdin=True, stderr="tail", log_lines=100,
                             preexec_fn=None if priority is None
                             else fifo_preexec(priority or 1))
        self._child = child
        child.start()
        try:
            match = child.wait_for_line(_READY, self.startup_timeout_s, "the simulator")
        except ChildFailed as exc:
            self._child = None
            raise SimulatorError(str(exc)) from None
        self.interface, self.channel = match.group(1), match.group(2)
        return self

    @property
    def pid(self) -> int | None:
        """The child's process id (None when not running)."""
        return None if self._child is None else self._child.pid

    def cpu_s(self) -> float:
        """CPU time the child has used so far, user + system (Linux; NaN elsewhere)."""
        return math.nan if self._child is None else self._child.cpu_s()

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
        child = self._child
        if child is None or not child.running:
            raise SimulatorError("the simulator is not running")
        try:
            child.write_line(command.strip())
        except ChildFailed:
            raise SimulatorError("the simulator is not running") from None
        reply = child.read_line(timeout_s)
        if reply is None:
            raise SimulatorError(f"no reply to {command!r} within {timeout_s} s")
        if reply.startswith("error"):
            raise SimulatorError(f"the simulator refused {command!r}: {reply}")
        return reply

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop the child (SIGTERM, then SIGKILL) and reap it."""
        child, self._child = self._child, None
        if child is not None:
            child.stop(timeout_s)

    def __enter__(self) -> SimProcess:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()
