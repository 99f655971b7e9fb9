"""Test helpers for the server: a small UDP client driver on ClientSession, raw request
bytes, a CAN sniffer, and the subprocess server.

The driver talks real UDP to a real server on 127.0.0.1. It is deliberately small (the
public client is ``marmctl.client``); what it adds for tests is visibility: every
reply, status, telemetry message and safety event is kept with its arrival time.
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from marmctl.config import load_robot_config
from marmctl.errors import CommandError, IllegalTransition
from marmctl.master.cyclic import try_realtime_scheduling
from marmctl.protocol import messages as m
from marmctl.protocol.codec import Codec, Message
from marmctl.protocol.messages import ControlMode, RefFlag
from marmctl.protocol.session import (
    ClientSession,
    CommandFailed,
    ReplyReceived,
    SafetyEventReceived,
    StatusReceived,
    TelemetryReceived,
)
from marmctl.sim_process import SimProcess
from marmctl.testing.bus_recorder import BusRecorder

ROOT = Path(__file__).resolve().parents[2]
CONFIG_PATH = ROOT / "configs" / "marm.yaml"
IDS = (11, 12, 13, 14, 15, 16, 21, 22, 23, 24, 25, 26, 31, 32, 33, 34, 35, 36)
POSITION_GAINS = (200.0, 0.0, 10.0, 0.0, 0.0)
IMPEDANCE_GAINS = (1000.0, 10.0, 1.0, 0.7, 0.007)


@contextlib.contextmanager
def realtime(priority: int = 30) -> Iterator[bool]:
    """SCHED_FIFO for the calling thread (threads it starts inherit it) if permitted, back
    to the normal policy afterwards: a test client on a loaded machine must not be
    starved for longer than the comm-break threshold."""
    got = try_realtime_scheduling(priority)
    try:
        yield got
    finally:
        if got:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


@dataclass
class Received:
    """What the driver has received, with arrival times (monotonic)."""

    statuses: list[tuple[float, m.ServerStatus]] = field(default_factory=list)
    safety: list[tuple[float, m.SafetyEvent]] = field(default_factory=list)
    motor: list[tuple[float, m.MotorStatus]] = field(default_factory=list)
    other_telemetry: int = 0


class Driver:
    """A UDP client on :class:`ClientSession` with a receive thread.

    :param address: the server (host, port).
    :param name: the client name sent in CONNECT.
    :param keep_motor_status: how many MOTOR_STATUS messages to keep.
    """

    def __init__(self, address: tuple[str, int], name: str = "pytest",
                 keep_motor_status: int = 2000, **session_kwargs: Any) -> None:
        self.address = address
        self.session = ClientSession(client_name=name, **session_kwargs)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.02)
        self.cond = threading.Condition(threading.RLock())
        self.results: dict[int, ReplyReceived | CommandFailed] = {}
        self.got = Received()
        self.keep = keep_motor_status
        self.last_motor: m.MotorStatus | None = None
        self.telemetry_count = 0
        self.raw_replies: list[m.Reply] = []
        self._codec = Codec()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    # -- plumbing
    def _run(self) -> None:
        try_realtime_scheduling(30)  # a loaded machine must not starve the test client
        while not self._stop.is_set():
            try:
                data, _ = self.sock.recvfrom(65536)
            except TimeoutError:
                data = None
            except OSError:
                return
            now = time.monotonic()
            with self.cond:
                events: list[Any] = []
                if data is not None:
                    if len(data) > 2 and data[2] == m.MessageType.REPLY:
                        with contextlib.suppress(Exception):
                            self.raw_replies.append(self._codec.decode(data).body)
                    events.extend(self.session.receive(data, now))
                deadline = self.session.next_deadline()
                if deadline is not None and now >= deadline:
                    events.extend(self.session.poll(now))
                for e in events:
                    if isinstance(e, bytes):
                        self.sock.sendto(e, self.address)
                    elif isinstance(e, (ReplyReceived, CommandFailed)):
                        self.results[e.seq] = e
                    elif isinstance(e, StatusReceived):
                        self.got.statuses.append((now, e.status))
                    elif isinstance(e, SafetyEventReceived):
                        self.got.safety.append((now, e.event))
                    elif isinstance(e, TelemetryReceived):
                        self.telemetry_count += 1
                        if isinstance(e.body, m.MotorStatus):
                            self.last_motor = e.body
                            if len(self.got.motor) < self.keep:
                                self.got.motor.append((now, e.body))
                        else:
                            self.got.other_telemetry += 1
                self.cond.notify_all()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.sock.close()

    # -- requests
    def send(self, body: Any, timeout_s: float | None = None) -> int:
        with self.cond:
            sent = self.session.request(body, time.monotonic(), timeout_s=timeout_s)
            self.sock.sendto(sent.data, self.address)
            return sent.seq

    def wait(self, seq: int, timeout_s: float = 15.0) -> ReplyReceived | CommandFailed:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while seq not in self.results:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise AssertionError(f"no reply to request {seq}")
                self.cond.wait(remaining)
            return self.results.pop(seq)

    def call(self, body: Any, timeout_s: float | None = None) -> m.Reply:
        """Send a request and wait; raise the typed error on NACK/timeout."""
        result = self.wait(self.send(body, timeout_s))
        if isinstance(result, CommandFailed):
            raise result.error
        return result.reply

    def fail(self, body: Any) -> CommandFailed:
        """Send a request that must fail; return the failure."""
        result = self.wait(self.send(body))
        assert isinstance(result, CommandFailed), f"{body} succeeded"
        return result

    def connect(self, period_s: float = 0.004) -> m.Reply:
        with self.cond:
            sent = self.session.connect(period_s, time.monotonic())
            self.sock.sendto(sent.data, self.address)
        result = self.wait(sent.seq)
        if isinstance(result, CommandFailed):
            raise result.error
        return result.reply

    def refs(self, refs: m.SetMotorRefs, copies: int = 1) -> None:
        """Stream one reference message (``copies`` times the same datagram: the server
        applies one, drops the others as duplicates)."""
        with self.cond:
            data = self.session.send_references(refs, time.monotonic())
        for _ in range(copies):
            self.sock.sendto(data, self.address)

    # -- waiting on streams
    def wait_for(self, predicate: Callable[[], bool], timeout_s: float = 5.0,
                 what: str = "condition") -> None:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while not predicate():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise AssertionError(f"timed out waiting for {what}")
                self.cond.wait(remaining)

    def wait_motor_status(self, after: float | None = None, timeout_s: float = 2.0
                          ) -> m.MotorStatus:
        after = time.monotonic() if after is None else after
        box: list[m.MotorStatus] = []

        def fresh() -> bool:
            for t, body in reversed(self.got.motor):
                if t > after:
                    box.append(body)
                    return True
                break
            return False

        self.wait_for(fresh, timeout_s, "a MOTOR_STATUS")
        return box[0]

    def wait_safety(self, cause: m.SafetyCause, timeout_s: float = 5.0) -> m.SafetyEvent:
        box: list[m.SafetyEvent] = []

        def seen() -> bool:
            for _, ev in self.got.safety:
                if ev.cause == cause:
                    box.append(ev)
                    return True
            return False

        self.wait_for(seen, timeout_s, f"a {cause.name} safety event")
        return box[0]

    def last_status(self) -> m.ServerStatus:
        with self.cond:
            assert self.got.statuses, "no server status yet"
            return self.got.statuses[-1][1]

    def positions(self) -> dict[int, float]:
        body = self.wait_motor_status()
        return {int(r["motor_id"]): float(r["link_position_rad"]) for r in body.records}

    # -- streaming references
    def stream(self, period_s: float, duration_s: float,
               target: Callable[[float], dict[int, float]], modes: dict[int, ControlMode],
               gains: dict[int, Sequence[float]], last: bool = False,
               stop: Callable[[], bool] | None = None, last_copies: int = 1) -> list[float]:
        """Send MULTI_REF references every ``period_s`` for ``duration_s`` (LAST_REF at
        the end if ``last``); ``target(t)`` gives each motor's position at time t.

        References follow the period's grid (absolute deadlines). What a stall does to
        the server's rolling mean depends on the side of the band the period is on: near
        500 Hz a slot that is missed is skipped (a skip lengthens the mean, away from the
        2.0 ms edge; a late burst would shorten it), near 225 Hz the missed references
        are sent at once (catching up keeps the mean off the 4.44 ms edge). A stall of
        more than five periods is skipped either way. The thread tries SCHED_FIFO.

        :return: the send times (``time.time()``).
        """
        with realtime():
            return self._stream(period_s, duration_s, target, modes, gains, last, stop,
                                last_copies)

    def _stream(self, period_s: float, duration_s: float,
                target: Callable[[float], dict[int, float]], modes: dict[int, ControlMode],
                gains: dict[int, Sequence[float]], last: bool,
                stop: Callable[[], bool] | None, last_copies: int = 1) -> list[float]:
        ids = sorted(modes)
        mode_col = [int(modes[i]) for i in ids]
        gain_rows = np.array([list(gains[i]) for i in ids], dtype=np.float32)
        times: list[float] = []
        start = time.monotonic()
        deadline = start
        catch_up = period_s > 0.003
        while True:
            now = time.monotonic()
            late = now - deadline
            if late > period_s / 2 and (not catch_up or late > 5 * period_s):
                deadline += math.ceil(late / period_s) * period_s  # skip to the next slot
                time.sleep(max(0.0, deadline - now))
                continue
            t = now - start
            if t >= duration_s or (stop is not None and stop()):
                break
            q = target(t)
            rec = m.make_records(m.MOTOR_REF_DTYPE, len(ids), motor_id=ids,
                                 control_mode=mode_col,
                                 position_ref_rad=[q[i] for i in ids], gains=gain_rows)
            try:
                self.refs(m.SetMotorRefs(RefFlag.MULTI_REF, rec))
            except IllegalTransition:  # the server stopped the motors (safety)
                return times
            times.append(time.time())
            deadline += period_s
            delay = deadline - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        if last:
            q = target(duration_s)
            rec = m.make_records(m.MOTOR_REF_DTYPE, len(ids), motor_id=ids,
                                 control_mode=mode_col,
                                 position_ref_rad=[q[i] for i in ids], gains=gain_rows)
            try:
                self.refs(m.SetMotorRefs(RefFlag.LAST_REF, rec), copies=last_copies)
            except IllegalTransition:  # stopped (safety) after the last MULTI_REF
                return times
            times.append(time.time())
        return times


def first_out_of_band(times: list[float], window: int = 100) -> int | None:
    """How many references a client had sent when the server's rate check, fed the
    client's own send times, would first trip (the band with its slack, the
    least-squares confirmation); None if the client's own stream never left the band."""
    from marmctl.server.safety import ReferenceRateMonitor

    monitor = ReferenceRateMonitor(window)
    for k, sent in enumerate(times):
        if monitor.on_reference(sent) is not None:
            return k + 1
    return None


def hold(q0: dict[int, float]) -> Callable[[float], dict[int, float]]:
    """A target that holds ``q0``."""
    return lambda t: q0


def min_jerk(q0: dict[int, float], delta: dict[int, float], duration_s: float
             ) -> Callable[[float], dict[int, float]]:
    """q0 -> q0 + delta along a minimum-jerk profile over ``duration_s``."""

    def target(t: float) -> dict[int, float]:
        s = min(max(t / duration_s, 0.0), 1.0)
        b = 10 * s**3 - 15 * s**4 + 6 * s**5
        return {i: q + b * delta.get(i, 0.0) for i, q in q0.items()}

    return target


def raw_request(codec: Codec, body: Any, seq: int, session_id: int) -> bytes:
    """Request bytes built without the client's state check."""
    return codec.encode(body, seq=seq, session_id=session_id, timestamp_s=time.monotonic(),
                        validate=True)


class RawPeer:
    """A bare UDP socket that sends raw request bytes and decodes the replies."""

    def __init__(self, address: tuple[str, int]) -> None:
        self.address = address
        self.codec = Codec()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(2.0)

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.address)

    def reply(self, timeout_s: float = 3.0) -> Message:
        """The next REPLY (streams in between are skipped)."""
        deadline = time.monotonic() + timeout_s
        while True:
            self.sock.settimeout(max(0.01, deadline - time.monotonic()))
            data, _ = self.sock.recvfrom(65536)
            msg = self.codec.decode(data)
            if msg.msg_type == m.MessageType.REPLY:
                return msg
            if time.monotonic() > deadline:
                raise AssertionError("no reply")

    def close(self) -> None:
        self.sock.close()


class Sniffer:
    """Records drive RPDO brake commands and TPDO brake statuses on a bus, with their bus
    timestamps (``time.time()`` of the sender: virtual and marmsim both stamp so)."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.frames: list[tuple[float, int, int]] = []  # (timestamp, cob id, value)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        # SCHED_FIFO (below the client's 30): this thread handles every frame of the bus;
        # preempted by other processes while it holds the GIL it would stall the client
        try_realtime_scheduling(20)
        while not self._stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is None:
                continue
            cob = msg.arbitration_id
            node = cob & 0x7F
            if node not in IDS:
                continue
            if cob - node == 0x200 and len(msg.data) >= 4:  # RPDO: brake_command byte 3
                self.frames.append((msg.timestamp, cob, msg.data[3]))
            elif cob - node == 0x180 and len(msg.data) >= 39:  # TPDO: brake_status byte 38
                self.frames.append((msg.timestamp, cob, msg.data[38]))

    def first(self, kind: int, value: int, after: float, nodes: Sequence[int] = IDS
              ) -> float | None:
        """When every node in ``nodes`` first had ``value`` in its RPDO (kind 0x200) or
        TPDO (kind 0x180) after ``after`` (None: not all of them)."""
        times = {}
        for ts, cob, v in list(self.frames):
            node = cob - kind
            if node in nodes and node not in times and ts > after and v == value:
                times[node] = ts
        if len(times) < len(nodes):
            return None
        return max(times.values())

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.bus.shutdown()


def start_holding(d: Driver) -> dict[int, float]:
    """Every drive started in position mode with :data:`POSITION_GAINS`, the brakes
    released, the motor-status log cleared (a Driver keeps its first 2000 only): the
    measured positions, where the references must start."""
    d.call(m.StartMotors(tuple(m.MotorStart(i, ControlMode.POSITION, POSITION_GAINS)
                               for i in IDS)))
    d.call(m.ReleaseBrakes())
    with d.cond:
        d.got.motor.clear()
    return d.positions()


def ready_holding(d: Driver, period_s: float) -> dict[int, float]:
    """Connect at ``period_s``, describe the slaves, then :func:`start_holding`."""
    d.connect(period_s)
    d.call(m.GetSlavesDescription())
    return start_holding(d)


class EmulatorProcess(SimProcess):
    """The realtime emulated robot in its own process (``python -m slave_emulators``) on a
    marmsim hub, started: the project's :class:`~marmctl.sim_process.SimProcess` with the
    names these tests use (:meth:`command` injects a fault, :meth:`close` stops it)."""

    def __init__(self, timeout_s: float = 60.0) -> None:
        super().__init__(CONFIG_PATH, startup_timeout_s=timeout_s)
        self.start()

    def command(self, line: str) -> str:
        """One fault-injection command; the emulator's reply line."""
        return self.inject(line)

    def close(self) -> None:
        self.stop()


class ServerProcess(subprocess.Popen[str]):
    """A ``marmctl server`` process; :attr:`lines` collects its stderr."""

    lines: list[str]


@contextlib.contextmanager
def server_process(*args: str, sim: bool = True, global_args: Sequence[str] = (),
                   ready_timeout_s: float = 60.0
                   ) -> Iterator[tuple[ServerProcess, tuple[str, int]]]:
    """``marmctl GLOBAL_ARGS server [--sim] --port 0 ARGS`` in its own process; yields
    (process, address) once its ready line is on stderr (``process.lines``: every line
    of its stderr so far, the ready line included)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-c", "import sys; from marmctl.cli import main; sys.exit(main())",
           *global_args, "server", *(["--sim"] if sim else []), "--port", "0", *args]
    proc = ServerProcess(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env=env)
    proc.lines = []
    try:
        assert proc.stderr is not None
        deadline = time.monotonic() + ready_timeout_s
        address = None
        while time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            proc.lines.append(line.rstrip("\n"))
            if line.startswith("marmctl server listening on udp://"):
                hostport = line.split("udp://", 1)[1].split()[0]
                host, port = hostport.rsplit(":", 1)
                address = (host, int(port))
                break
        if address is None:
            proc.kill()
            _out, err = proc.communicate(timeout=5)
            raise AssertionError(f"the server did not start: {err}")
        def drain(stream: Any = proc.stderr) -> None:
            for text in stream:
                proc.lines.append(text.rstrip("\n"))

        threading.Thread(target=drain, daemon=True).start()
        yield proc, address
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)


def is_error(exc: BaseException, status: m.Status) -> bool:
    """A CommandRejected with ``status``."""
    return isinstance(exc, CommandError) and getattr(exc, "status", None) == status


# --- a bus recorder and a rig with server options (the comm-break ladder, faults) ---------

class ServerRig:
    """The realtime emulator in its own process, ``marmctl -v server --bus marmsim:...
    ARGS`` in another, and a :class:`BusRecorder` here on the same bus."""

    def __init__(self, *server_args: str) -> None:
        self.emulator = EmulatorProcess()
        try:
            self._server = server_process("--bus", f"marmsim:{self.emulator.channel}",
                                          *server_args, sim=False, global_args=["-v"])
            self.proc, self.address = self._server.__enter__()
        except BaseException:
            self.emulator.close()
            raise
        self.recorder = BusRecorder(self.emulator.join(), load_robot_config(CONFIG_PATH))

    def log_tail(self, n: int = 40) -> str:
        return "\n".join(self.proc.lines[-n:])

    def close(self) -> None:
        self.recorder.close()
        self._server.__exit__(None, None, None)
        self.emulator.close()


@contextlib.contextmanager
def server_rig(*server_args: str) -> Iterator[ServerRig]:
    """A :class:`ServerRig` with the short GIL switch interval the recorder needs (it
    handles every frame of the bus in this process)."""
    switch = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    rig = ServerRig(*server_args)
    try:
        yield rig
    finally:
        rig.close()
        sys.setswitchinterval(switch)
