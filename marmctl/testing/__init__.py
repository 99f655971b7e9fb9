"""Testing helpers for MARM applications: a pytest plugin and a simulated robot.

The pytest plugin (:mod:`marmctl.testing.plugin`) is registered through the ``pytest11``
entry point, so installing marmctl is enough: every pytest run gets the fixtures
``marm_server``, ``marm_client``, ``marm_target`` and ``marm_emulator`` and the option
``--marm-target udp://HOST:PORT`` (run the same tests against a real server). See
``docs/testing.md`` and ``examples/test_marm_example.py``.

Outside pytest, :class:`SimServerProcess` starts the same simulated robot as the
``marm_server`` fixture: a lockstep emulated MARM with its server (``MarmServer(sim=True)``)
on a free UDP port, in a child process of its own (the link; its realtime half and the
emulator in a process of their own below it, as ``marmctl server`` runs them);
:func:`start_sim_server` starts one in the calling process.

Why a child process: the server, its cyclic loop and the physics are Python threads;
in the test's process they would share one interpreter lock with the test's own
reference stream. On a loaded two-core machine that sharing alone makes the stream miss
its period (we measured rolling means of 4.5 ms at a 4 ms period, and the server rightly
stopped the robot). In its own process, like a real server, the server keeps its
period and the test keeps its own. Fault injection still works: ``server.emulator.faults``
forwards the calls to the child (``server.emulator.faults.brake_fails(12)``).
"""

from __future__ import annotations

import contextlib
import functools
import json
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, TypeVar
from urllib.parse import urlparse

from marmctl.control.realtime import freeze_heap, try_fifo
from marmctl.control.stream import StreamStats, stream_stats
from marmctl.control.supervisor import ChildFailed, ChildProcess

if TYPE_CHECKING:
    from marmctl.protocol.messages import SafetyEvent
    from marmctl.server.core import MarmServer

__all__ = [
    "DEFAULT_TEST_COMM_BREAK_S",
    "MarmTarget",
    "SentReferences",
    "SimServerProcess",
    "parse_target",
    "references_recorded",
    "retry_on_stall",
    "retry_while_stalled",
    "scheduling_stall",
    "start_sim_server",
    "wait_until",
    "wait_until_described",
]

#: The comm-break threshold of the simulated server in tests. The server's default is
#: 10 ms beyond the period; a test process shares its interpreter (one GIL) between the
#: test, the client, the server and the physics, and a shared CI machine can hold a
#: thread up for more than 10 ms: 50 ms keeps the safety check meaningful without
#: stopping the robot on a scheduling hiccup. (The server's own tests use the default.)
DEFAULT_TEST_COMM_BREAK_S = 0.05
_R = TypeVar("_R")


@dataclass(frozen=True)
class MarmTarget:
    """Where the tests' server is: ``udp://HOST:PORT``."""

    host: str
    port: int

    @property
    def address(self) -> tuple[str, int]:
        """``(host, port)``."""
        return self.host, self.port

    def __str__(self) -> str:
        return f"udp://{self.host}:{self.port}"


def parse_target(text: str) -> MarmTarget:
    """``udp://HOST:PORT`` (or ``HOST:PORT``) -> :class:`MarmTarget`.

    :raises ValueError: not of that form, or a port outside 1..65535.
    """
    spec = text.strip()
    if "://" not in spec:
        spec = "udp://" + spec
    url = urlparse(spec)
    if url.scheme != "udp" or not url.hostname or url.path not in ("", "/"):
        raise ValueError(f"--marm-target {text!r}: expected udp://HOST:PORT")
    try:
        port = url.port
    except ValueError:
        port = None
    if port is None or not 1 <= port <= 65535:
        raise ValueError(f"--marm-target {text!r}: expected a port 1..65535")
    return MarmTarget(url.hostname, port)


def start_sim_server(config_path: Path | str | None = None, *,
                     comm_break_threshold_s: float = DEFAULT_TEST_COMM_BREAK_S,
                     realtime: bool = True, **kwargs: Any) -> MarmServer:
    """Start ``MarmServer(sim=True)`` (a lockstep emulated MARM) on a free UDP port.

    The server is started from a short-lived helper thread that tries SCHED_FIFO first
    (falling back silently): the server's threads inherit the policy, so a busy machine
    does not hold up its receive thread while the robot is controlled. Close it with
    ``server.close()`` (or use it as a context manager).

    :param config_path: the robot topology (default: ``$MARM_CONFIG`` or
        ``configs/marm.yaml``).
    :param comm_break_threshold_s: see :data:`DEFAULT_TEST_COMM_BREAK_S`.
    :param realtime: try SCHED_FIFO for the server's threads.
    :param kwargs: more :class:`~marmctl.server.core.MarmServer` keyword arguments
        (``port`` defaults to 0, ``switch_interval_s`` to 0.5 ms).
    :raises ConfigError: the topology cannot be loaded.
    :raises MarmError: the server or the emulator failed to start.
    """
    from marmctl.config import load_robot_config
    from marmctl.server.core import MarmServer

    config = load_robot_config(config_path)
    kwargs.setdefault("port", 0)
    kwargs.setdefault("switch_interval_s", 0.0005)
    server = MarmServer(config, sim=True, comm_break_threshold_s=comm_break_threshold_s,
                        **kwargs)
    outcome: list[BaseException] = []

    def start() -> None:
        if realtime:  # this helper thread ends: nothing to undo
            try_fifo([])
        try:
            server.start()
        except BaseException as exc:  # re-raised in the caller's thread
            outcome.append(exc)

    helper = threading.Thread(target=start, name="marmctl-testing-start", daemon=True)
    helper.start()
    helper.join()
    if outcome:
        raise outcome[0]
    return server


def wait_until(predicate: Callable[[], object], timeout_s: float, what: str,
               interval_s: float = 0.01) -> None:
    """Poll ``predicate`` until it is true.

    :raises AssertionError: still false after ``timeout_s`` ("timed out waiting for
        WHAT"), so that a test fails with what it waited for.
    """
    end = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(interval_s)


def wait_until_described(address: tuple[str, int], nodes: int, timeout_s: float = 30.0,
                         client_name: str = "marmctl-testing-warm-up") -> None:
    """Connect, retrieve the slaves and leave, until the server describes ``nodes`` nodes.

    A server that has just started on a loaded machine can answer its first
    GET_SLAVES_DESCRIPTION before every node has booted and been found; a test that
    counts on the whole robot waits here first. The server is left idle (disconnected).

    :raises TimeoutError: still fewer (or more) nodes after ``timeout_s``; the message
        gives the last count.
    """
    from marmctl.client import MarmClient

    end = time.monotonic() + timeout_s
    found = -1
    while True:
        with MarmClient(address[0], address[1], client_name=client_name) as client:
            try:
                client.connect()
                found = len(client.retrieve_slave_info().slaves)
            except Exception:  # not ready yet: starting, or a discovery still short
                found = -1
        if found == nodes:
            return
        if time.monotonic() >= end:
            raise TimeoutError(f"the server at {address[0]}:{address[1]} describes "
                               f"{found} of {nodes} nodes after {timeout_s:g} s")
        time.sleep(0.2)


# --------------------------------------------------------------------------- flakiness
def _streams(report: Any) -> Iterable[Mapping[str, Any]]:
    """Every reference-stream figure set a job or procedure report carries (or the
    :class:`~marmctl.control.stream.StreamStats` given)."""
    if isinstance(report, StreamStats):
        yield report.to_dict()
    stream = getattr(report, "stream", None)
    if stream is not None and hasattr(stream, "to_dict"):
        yield stream.to_dict()
    details = getattr(report, "details", None)
    if isinstance(details, Mapping) and isinstance(details.get("stream"), Mapping):
        yield details["stream"]
    for step in getattr(report, "steps", ()) or ():
        figures = getattr(step, "details", {}).get("stream")
        if isinstance(figures, Mapping):
            yield figures


def scheduling_stall(report: Any, threshold_s: float = 0.9 * DEFAULT_TEST_COMM_BREAK_S
                     ) -> str | None:
    """Why a failed robot test is the machine's fault rather than the code's, or None.

    The test process's *own* figures of its reference stream decide: a gap between two
    references longer than ``threshold_s`` (the process was not scheduled: the streaming
    thread sleeps to absolute deadlines and catches up, so only a hold-up of the whole
    process makes such a gap), or a rolling-mean rate measured at the sender outside
    225-500 Hz and the slack the server allows (220.6-510.2 Hz). A server that trips
    while the sender's stream was in band is *not* a stall.
    """
    for figures in _streams(report):
        gap = float(figures.get("max_gap_s", 0.0))
        if gap > threshold_s:
            return f"the test process was held up {gap * 1e3:.0f} ms between two references"
        if figures.get("within_band") is False:
            return (f"the sender's own rolling-mean rate left 225-500 Hz ± 2 % "
                    f"({figures.get('rolling_min_hz', 0):.0f}-"
                    f"{figures.get('rolling_max_hz', 0):.0f} Hz)")
    return None


def retry_on_stall(run: Callable[[], _R], attempts: int = 3) -> _R:
    """Run a robot job, again (up to ``attempts`` times) while it failed because of a
    scheduling stall of the machine (:func:`scheduling_stall`); a warning names each
    retry. Any other outcome is returned as it is.

    For shared CI machines and laptops under load: a soft-realtime Python loop at 4 ms
    can be held up for 100 ms by the machine, and the server then rightly stops the
    robot. That is no verdict on the code under test.
    """
    for attempt in range(1, attempts + 1):
        report = run()
        ok = getattr(report, "ok", True)
        why = None if ok else scheduling_stall(report)
        if why is None or attempt == attempts:
            return report
        warnings.warn(f"robot job attempt {attempt} failed on a scheduling stall ({why}); "
                      "running it again", RuntimeWarning, stacklevel=2)
    raise AssertionError("unreachable")  # pragma: no cover


class SentReferences:
    """The references this process's clients sent while :func:`references_recorded` ran:
    the time of each :meth:`~marmctl.client.MarmClient.feed_motors` call."""

    def __init__(self) -> None:
        self.times: list[float] = []
        self.period_s = 0.0  #: the period of the client that sent the last one

    def stats(self) -> StreamStats:
        """The figures of what was sent, as the server's rolling-mean check sees them."""
        return stream_stats(self.times, self.period_s)


@contextlib.contextmanager
def references_recorded() -> Iterator[SentReferences]:
    """Note the time of every ``feed_motors`` call of any :class:`MarmClient` in this
    process while the block runs: the sender's own figures of a test that streams with
    its own loop (an example program, a ``Rate`` loop), for :func:`scheduling_stall`."""
    from marmctl.client import MarmClient

    record = SentReferences()
    feed = MarmClient.feed_motors

    def feed_noted(client: MarmClient, *args: Any, **kwargs: Any) -> Any:
        record.times.append(time.monotonic())
        record.period_s = client.period_s
        return feed(client, *args, **kwargs)

    setattr(MarmClient, "feed_motors", functools.wraps(feed)(feed_noted))  # noqa: B010
    try:
        yield record
    finally:
        setattr(MarmClient, "feed_motors", feed)  # noqa: B010


def retry_while_stalled(body: Callable[[], _R], attempts: int = 3) -> _R:
    """Run a test body that streams references with its own loop, again (up to
    ``attempts`` times) while it raised with its own stream stalled by the machine
    (:func:`scheduling_stall` of the references it sent, :func:`references_recorded`).
    Any other failure is raised at once; a body that stalled in every attempt is skipped
    (no verdict either way: the server rightly stopped a stream that was out of band).
    """
    import pytest

    stalls: list[str] = []
    for attempt in range(1, attempts + 1):
        with references_recorded() as sent:
            try:
                return body()
            except Exception:
                why = scheduling_stall(sent.stats())
                if why is None:
                    raise
        stalls.append(why)
        warnings.warn(f"attempt {attempt} failed on a scheduling stall ({why})",
                      RuntimeWarning, stacklevel=2)
    pytest.skip(f"this machine stalled the test's own reference stream in every one of "
                f"{attempts} attempts: {'; '.join(stalls)}")


# --------------------------------------------------------------------------- child process
class SimServerProcess:
    """``MarmServer(sim=True)`` in a child process (see the module docstring).

    ::

        with SimServerProcess() as server:
            server.emulator.faults.brake_fails(12)     # runs in the child
            client = MarmClient(*server.address)

    The child is ``python -c "from marmctl.testing import _child_main; _child_main()"``:
    it talks JSON lines on its stdin/stdout (requests: fault calls, the safety events,
    quit) and leaves stderr to the server's log. Closing (or the parent dying: its stdin
    closes) makes it safe-stop the robot and exit.

    :param config_path: the robot topology (default ``$MARM_CONFIG`` or the default).
    :param startup_timeout_s: how long the child may take to be ready.
    :param kwargs: :func:`start_sim_server` keyword arguments (JSON values).
    """

    def __init__(self, config_path: Path | str | None = None, *,
                 startup_timeout_s: float = 60.0, **kwargs: Any) -> None:
        self.config_path = None if config_path is None else str(config_path)
        self.startup_timeout_s = startup_timeout_s
        self.kwargs = kwargs
        self.sim = True
        self._address: tuple[str, int] | None = None
        self._child: ChildProcess | None = None
        self._lock = threading.Lock()
        self.emulator = _EmulatorProxy(self)

    @property
    def address(self) -> tuple[str, int]:
        """``(host, port)`` of the server.

        :raises RuntimeError: not started.
        """
        if self._address is None:
            raise RuntimeError("the simulated server is not started")
        return self._address

    @property
    def pid(self) -> int | None:
        """The child's process id (None before start)."""
        return None if self._child is None else self._child.pid

    def start(self) -> SimServerProcess:
        """Start the child and wait until its server listens.

        :raises RuntimeError: the child failed or stayed silent (its error message).
        """
        spec = json.dumps({"config": self.config_path, "kwargs": self.kwargs})
        # stderr is the server's log: left to the parent's
        self._child = ChildProcess(
            [sys.executable, "-c", "from marmctl.testing import _child_main; _child_main()",
             spec], stdin=True, stderr="inherit")
        self._child.start()
        reply = self._read(self.startup_timeout_s)
        if reply is None:
            self.close()
            raise RuntimeError(f"the simulated server did not start within "
                               f"{self.startup_timeout_s:g} s (or its process died)")
        if "error" in reply:
            self.close()
            raise RuntimeError(f"the simulated server failed to start: {reply['error']}")
        host, port = reply["ready"]
        self._address = (str(host), int(port))
        return self

    def _read(self, timeout_s: float) -> dict[str, Any] | None:
        child = self._child
        line = None if child is None else child.read_line(timeout_s)
        if not line:
            return None
        reply: dict[str, Any] = json.loads(line)
        return reply

    def call(self, op: str, **fields: Any) -> Any:
        """Send one request to the child and return its answer.

        :raises RuntimeError: the child is gone, or the call raised there (its message).
        """
        with self._lock:
            child = self._child
            if child is None:
                raise RuntimeError("the simulated server is not running")
            try:
                child.write_line(json.dumps({"op": op, **fields}))
            except ChildFailed as exc:
                raise RuntimeError(f"the simulated server process is gone ({exc})") \
                    from None
            reply = self._read(30.0)
        if reply is None:
            raise RuntimeError("the simulated server process did not answer")
        if "error" in reply:
            raise RuntimeError(str(reply["error"]))
        return reply.get("ok")

    @property
    def safety_events(self) -> list[SafetyEvent]:
        """Every safety event of the server so far, oldest first.

        :raises RuntimeError: the child is gone.
        """
        from marmctl.protocol.messages import (
            SafetyAction,
            SafetyCause,
            SafetyEvent,
        )
        from marmctl.protocol.states import ServerState

        return [SafetyEvent(SafetyCause(e["cause"]), SafetyAction(e["action"]),
                            ServerState(e["state"]), e["node_id"], e["emcy_code"],
                            e["detail"], dict(e["figures"]), arm=e.get("arm", 0),
                            motor_ids=tuple(e.get("motor_ids", ())))
                for e in self.call("safety_events")]

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop the server (safe stop) and the child; kill it if it does not exit."""
        child, self._child = self._child, None
        if child is None:
            return

        def quit_(proc: subprocess.Popen[str]) -> None:
            # the quit request, then EOF: the child safe-stops the robot and exits
            with contextlib.suppress(Exception), self._lock:
                if proc.stdin is not None:
                    proc.stdin.write(json.dumps({"op": "quit"}) + "\n")
                    proc.stdin.close()

        child.stop(timeout_s, ask=quit_)

    def __enter__(self) -> SimServerProcess:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


class _FaultsProxy:
    """``emulator.faults`` of the child: every method call is forwarded."""

    def __init__(self, owner: SimServerProcess) -> None:
        self._owner = owner

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)

        def forward(*args: Any, **kwargs: Any) -> Any:
            return self._owner.call("fault", name=name, args=list(args), kwargs=kwargs)

        forward.__name__ = name
        return forward


class _EmulatorProxy:
    """The child's ``server.emulator`` (fault injection only)."""

    def __init__(self, owner: SimServerProcess) -> None:
        self.faults = _FaultsProxy(owner)


def _child_main() -> None:
    """The child of :class:`SimServerProcess` (argv[1]: ``{"config", "kwargs"}`` JSON)."""
    spec = json.loads(sys.argv[1])
    out = sys.stdout

    def reply(**fields: Any) -> None:
        out.write(json.dumps(fields) + "\n")
        out.flush()

    kwargs = spec.get("kwargs", {})
    # the realtime half in a process of its own, as `marmctl server` runs it
    kwargs.setdefault("realtime_half", "process")
    try:
        server = start_sim_server(spec.get("config"), **kwargs)
    except BaseException as exc:  # reported to the parent
        reply(error=f"{type(exc).__name__}: {exc}")
        return
    freeze_heap()  # the long-lived heap (models, dictionaries) leaves the GC's scans
    try:
        reply(ready=list(server.address))
        for line in sys.stdin:
            try:
                request = json.loads(line)
                op = request.get("op")
                if op == "quit":
                    break
                if op == "fault":
                    value = getattr(server.emulator.faults, request["name"])(
                        *request.get("args", []), **request.get("kwargs", {}))
                elif op == "safety_events":
                    value = [{"cause": int(e.cause), "action": int(e.action),
                              "state": int(e.state), "node_id": e.node_id,
                              "emcy_code": e.emcy_code, "detail": e.detail,
                              "figures": dict(e.figures), "arm": e.arm,
                              "motor_ids": list(e.motor_ids)} for e in server.safety_events]
                elif op == "ping":
                    value = "pong"
                else:
                    raise ValueError(f"unknown request {op!r}")
                reply(ok=value)
            except Exception as exc:
                reply(error=f"{type(exc).__name__}: {exc}")
    finally:
        server.close()
