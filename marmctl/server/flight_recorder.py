"""The flight recorder: the last seconds before every safety trip, dumped to MCAP.

Theory of operation
-------------------
:class:`FlightRecorder` keeps the last ``seconds`` (plus the ``after_trip_s`` the dump
waits for) of three things in preallocated rings in memory:

* the **telemetry** of every cycle (the four record arrays of
  :meth:`~marmctl.server.telemetry.TelemetryEncoder.build`), written by the cyclic thread:
  one numpy row copy per stream and cycle;
* the **references** the server applied (each SET_MOTOR_REFS's records), written by the
  receive thread;
* the **bus frames** the master sent and received (a network tap and a send tap), one
  ``struct.pack_into`` per frame into a byte ring under a lock (several threads send).

Each ring has one counter of the entries written, raised only after an entry is
complete. On a trip (:meth:`FlightRecorder.dump`, called where the SAFETY_EVENT is made)
the recorder only names the file and queues a job: nothing is copied or written in the
caller. Its writer thread waits ``after_trip_s`` (the reaction is in the file too) and
until the robot stands still (at most 2 s more: the fork holds the interpreter lock for a
few ms), then forks: the child has the rings as they were at that instant (copy on
write), encodes them at nice 19 and exits, so the seconds of encoding share no
interpreter lock with the cyclic loop. Where the platform cannot fork, the thread itself
copies the rings in slices (at most 20 % of a CPU, the GIL released between them) while
the producers go on, drops the entries overwritten during the copy (counter before and
after), and encodes while the robot stands still. Either writes the MCAP file with the
recording's schemas (:mod:`marmctl.recording.writer`): ``/marm/motor_status``,
``/marm/ft6``, ``/marm/imu``, ``/marm/power``, ``/marm/motor_refs``,
``/marm/can_frames`` (columnar batches) and the trip's ``/marm/safety_events``. A write
that fails (a full disk, a directory that cannot be created) loses that dump — logged
and listed with its error — never the robot. A trip while the previous dump is still
waiting goes into that same file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import gc
import json
import logging
import math
import os
import re
import signal
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import can
import numpy as np
import numpy.typing as npt

from marmctl.protocol.messages import (
    FT6_DTYPE,
    IMU_DTYPE,
    MOTOR_REF_DTYPE,
    MOTOR_STATUS_DTYPE,
    POWER_DTYPE,
    Ft6Status,
    ImuStatus,
    MotorStatus,
    PowerStatus,
    SafetyEvent,
    SetMotorRefs,
    as_bytes,
)
from marmctl.scheduling import os_named

__all__ = ["CAN_FRAMES_TOPIC", "FRAME_DTYPE", "DumpRecord", "FlightRecorder",
           "default_flight_recorder_dir", "flight_recorder_file"]

LOG = logging.getLogger("marmctl.server")

#: one bus frame in the ring (80 bytes; ``_FRAME`` packs the same layout)
FRAME_DTYPE: np.dtype[np.void] = np.dtype([
    ("time_s", "<f8"),  # monotonic clock when the tap saw it
    ("arbitration_id", "<u4"),
    ("flags", "u1"),  # bit 0 extended id, 1 FD, 2 bitrate switch, 3 error frame
    ("dlc", "u1"),
    ("length", "u1"),  # bytes of data
    ("rx", "u1"),  # 1 received, 0 sent by the master
    ("data", "u1", (64,)),
])
_FRAME = struct.Struct("<dIBBBB64s")
assert _FRAME.size == FRAME_DTYPE.itemsize

#: the MCAP topic of the bus frames of a dump
CAN_FRAMES_TOPIC = "/marm/can_frames"
_FRAMES_PER_MESSAGE = 256
_CAN_FRAMES_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "marm.CanFrames",
    "description": "bus frames of the flight recorder, one entry per frame in every array "
                   "(see docs/recording.md)",
    "type": "object",
    "properties": {
        "time_s": {"type": "array", "items": {"type": "number"},
                   "description": "seconds since the Unix epoch"},
        "arbitration_id": {"type": "array", "items": {"type": "integer"}},
        "rx": {"type": "array", "items": {"type": "boolean"},
               "description": "true: received by the master, false: sent by it"},
        "flags": {"type": "array", "items": {"type": "integer"},
                  "description": "bit 0 extended id, 1 FD, 2 bitrate switch, 3 error"},
        "dlc": {"type": "array", "items": {"type": "integer"}},
        "data": {"type": "array", "items": {"type": "string"}, "description": "hex"},
    },
    "required": ["time_s", "arbitration_id", "rx", "flags", "dlc", "data"],
}

#: the shortest cycle period: the rings hold ``seconds`` at this rate
_MIN_PERIOD_S = 0.002
#: bus frames per cycle and node the frame ring is sized for (PDOs both ways, SYNC, SDO)
_FRAMES_PER_NODE_CYCLE = 3
_SLICE_ENTRIES = 256  #: ring entries copied or encoded per GIL hold of the writer
_MESSAGES_PER_SLICE = 16  #: MCAP messages encoded per GIL hold of the writer
_YIELD_S = 0.0002  #: the writer sleeps at least this long between slices
#: the writer's share of one CPU at most: it sleeps (1 - duty) / duty times the CPU time
#: of each slice. Unpaced, a dump on a loaded machine made the embedded simulator (and
#: its heartbeats) fall behind by 1.4 s (every node "lost"); paced, nothing was late
_WRITER_DUTY = 0.2
_MOVING_POLL_S = 0.05  #: how often a paused writer looks whether the motion has ended
#: a forked writer forks once the robot stands still (the fork holds the interpreter lock:
#: 6.7 ms of CPU in a 184 MB ``MarmServer(sim=True)``), at the latest this long after the
#: trip's ``after_trip_s``: the rings hold this much more, so that the trip's window is
#: still there
_STILL_WAIT_S = 2.0


def _pace(since: float, duty: float = _WRITER_DUTY) -> float:
    """Sleep so that the calling thread uses at most ``duty`` of a CPU since ``since``
    (its ``time.thread_time``); the new mark."""
    used = time.thread_time() - since
    time.sleep(max(_YIELD_S, used * (1.0 - duty) / duty))
    return time.thread_time()


Pace = Callable[[float], float]


def _no_pace(since: float) -> float:
    return since


class _WriterFailed(Exception):
    """The forked writer's own error message."""

_MAX_QUEUED = 4  #: dumps waiting at most (more trips in a burst share the last file)
_HISTORY = 16  #: dumps remembered for :attr:`FlightRecorder.dumps`
#: how a SAFETY_EVENT's detail names the dump (``flight_recorder_file`` parses it)
_MARK = "flight recorder: "
_MARK_RE = re.compile(r"flight recorder: (\S+\.mcap)")


def default_flight_recorder_dir() -> Path:
    """``$XDG_STATE_HOME/marmctl/flight-recorder`` (``~/.local/state/...`` without it):
    the server's state directory."""
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "marmctl" / "flight-recorder"


def flight_recorder_file(detail: str) -> str | None:
    """The flight-recorder file a SAFETY_EVENT's detail names, or None."""
    m = _MARK_RE.search(detail)
    return None if m is None else m.group(1)


def with_flight_recorder_file(detail: str, path: Path, limit: int = 512) -> str:
    """The detail with the dump's path appended (the detail is shortened, never the
    path: the event must name the file)."""
    suffix = f"; {_MARK}{path}"
    if len(suffix) > limit:  # an absurdly long directory: the name alone
        suffix = f"; {_MARK}{path.name}"
    return detail[:max(0, limit - len(suffix))] + suffix


# --- rings ---------------------------------------------------------------------------


class _Snapshot(NamedTuple):
    time_s: npt.NDArray[np.float64]
    cycle: npt.NDArray[np.int64]
    counts: npt.NDArray[np.int16]
    records: npt.NDArray[Any]


def _copy_ordered(arrays: Sequence[npt.NDArray[Any]], lo: int, hi: int, cap: int,
                  pace: Pace = _pace) -> list[npt.NDArray[Any]]:
    """Entries ``lo..hi-1`` (sequence numbers) of ring arrays, oldest first, copied in
    slices with a short sleep between them (the GIL goes back to the cyclic loop)."""
    parts: list[list[npt.NDArray[Any]]] = [[] for _ in arrays]
    mark = time.thread_time()
    for start in range(lo, hi, _SLICE_ENTRIES):
        idx = np.arange(start, min(hi, start + _SLICE_ENTRIES)) % cap
        for part, arr in zip(parts, arrays, strict=True):
            part.append(arr[idx])
        mark = pace(mark)
    return [np.concatenate(p) if p else arr[:0].copy() for p, arr in zip(parts, arrays,
                                                                         strict=True)]


class _RecordRing:
    """The last ``capacity`` record arrays of one stream (one producer thread)."""

    def __init__(self, dtype: np.dtype[np.void], capacity: int, rows: int) -> None:
        self.capacity = capacity
        self.rows = rows
        self.records = np.zeros((capacity, rows), dtype)
        # one structured row per entry, written in one assignment (4 pushes a cycle)
        self._meta = np.zeros(capacity, [("counts", np.int16), ("time_s", np.float64),
                                         ("cycle", np.int64)])
        self.counts = self._meta["counts"]
        self.time_s = self._meta["time_s"]
        self.cycle = self._meta["cycle"]
        self.written = 0  #: entries pushed; raised after the entry is complete
        # byte views (a view costs more than the copy): the ring's, and the last source's
        # (the telemetry encoder fills the same arrays every cycle)
        self._bytes = as_bytes(self.records)
        self._source: npt.NDArray[Any] | None = None
        self._source_bytes: npt.NDArray[Any] | None = None

    def push(self, records: npt.NDArray[Any], time_s: float, cycle: int) -> None:
        i = self.written % self.capacity
        n = min(len(records), self.rows)
        if records is not self._source:
            self._source = records
            self._source_bytes = as_bytes(records) if records.dtype == self.records.dtype \
                else None
        if self._source_bytes is not None:
            self._bytes[i, :n] = self._source_bytes[:n]
        else:
            self.records[i, :n] = records[:n]
        self._meta[i] = (n, time_s, cycle)
        self.written += 1

    def snapshot(self, pace: Pace = _pace) -> _Snapshot:
        """The entries still in the ring, oldest first (safe while the producer runs)."""
        cap = self.capacity
        end = self.written
        lo = max(0, end - cap)
        t, c, n, r = _copy_ordered((self.time_s, self.cycle, self.counts, self.records),
                                   lo, end, cap, pace)
        # entries overwritten while copying (and the one being written now) are dropped
        drop = max(0, self.written + 1 - cap - lo)
        return _Snapshot(t[drop:], c[drop:], n[drop:], r[drop:])


class _FrameRing:
    """The last ``capacity`` bus frames, both directions (any thread: a lock)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.frames = np.zeros(capacity, FRAME_DTYPE)
        self._buf = self.frames.view(np.uint8).data  # a writable memoryview
        self._lock = threading.Lock()
        self.written = 0

    def push(self, msg: can.Message, rx: int) -> None:
        data = msg.data
        flags = (msg.is_extended_id | (msg.is_fd << 1) | (msg.bitrate_switch << 2)
                 | (msg.is_error_frame << 3))
        with self._lock:
            i = self.written % self.capacity
            _FRAME.pack_into(self._buf, i * 80, time.monotonic(), msg.arbitration_id,
                             flags, msg.dlc, len(data), rx, data)
            self.written += 1

    def push_many(self, msgs: Sequence[can.Message], rx: int) -> None:
        """:meth:`push` for frames received or sent together: one lock, one time."""
        now = time.monotonic()
        pack, buf, cap = _FRAME.pack_into, self._buf, self.capacity
        with self._lock:
            for msg in msgs:
                data = msg.data
                flags = (msg.is_extended_id | (msg.is_fd << 1) | (msg.bitrate_switch << 2)
                         | (msg.is_error_frame << 3))
                # one entry at a time, as push: a snapshot drops only the entry in flight
                pack(buf, (self.written % cap) * 80, now, msg.arbitration_id, flags, msg.dlc,
                     len(data), rx, data)
                self.written += 1

    def on_received(self, msg: can.Message) -> None:
        self.push(msg, 1)

    def on_sent(self, msg: can.Message) -> None:
        self.push(msg, 0)

    def on_received_batch(self, msgs: Sequence[can.Message]) -> None:
        self.push_many(msgs, 1)

    def on_sent_batch(self, msgs: Sequence[can.Message]) -> None:
        self.push_many(msgs, 0)

    def snapshot(self, pace: Pace = _pace) -> npt.NDArray[Any]:
        cap = self.capacity
        end = self.written
        lo = max(0, end - cap)
        (frames,) = _copy_ordered((self.frames,), lo, end, cap, pace)
        return frames[max(0, self.written + 1 - cap - lo):]


# --- dumps ---------------------------------------------------------------------------


@dataclasses.dataclass
class DumpRecord:
    """One flight-recorder dump: queued, then written or failed."""

    path: Path
    cause: str
    trip_time: float  #: wall clock (s since the epoch) of the first trip in it
    events: list[SafetyEvent] = dataclasses.field(default_factory=list)
    state: str = "queued"  #: queued, written, failed
    error: str | None = None
    bytes_written: int = 0
    span_s: float = 0.0  #: seconds of telemetry before the trip it holds
    cpu_s: float = 0.0  #: CPU time of the writing (the forked child's, or the thread's)
    #: the CPU time of the fork, which holds this process's interpreter lock (0: written
    #: in a thread)
    fork_pause_s: float = 0.0
    _trip_mono: float = 0.0
    _taken: bool = False  #: the rings were copied: later trips need a new file


class _CycleRecords(NamedTuple):
    cycle: int
    records: npt.NDArray[Any]


class FlightRecorder:
    """The last seconds of references, telemetry and bus frames; an MCAP file per trip.

    :param seconds: how much before a trip every dump holds (> 0).
    :param directory: where the dumps go (created when the first one is written).
    :param motors: rows of the motor rings (the drives on the bus).
    :param ft6: rows of the FT6 ring; ``imu``, ``power`` likewise.
    :param nodes: nodes on the bus (sizes the frame ring).
    :param after_trip_s: how long after the trip the rings are copied (the reaction).
    :param metadata: ``str -> str`` items stored in every dump (MCAP metadata
        ``marmctl``: server version, robot name).
    :param moving: says the robot moves: a writer thread (no fork) waits before encoding.
    :param fork: write each dump in a forked child (None: where ``os.fork`` exists).
        In a thread, a writer that ordinary load preempted while it held the interpreter
        lock stalled every realtime thread of the process: under two CPU hogs the
        embedded simulator's heartbeats came 1-2 s late.
    :raises ValueError: a bad parameter.
    """

    def __init__(self, seconds: float, directory: Path | str, *, motors: int, ft6: int,
                 imu: int, power: int, nodes: int, after_trip_s: float = 0.5,
                 metadata: dict[str, str] | None = None,
                 moving: Callable[[], bool] | None = None,
                 fork: bool | None = None) -> None:
        if not (math.isfinite(seconds) and seconds > 0):
            raise ValueError(f"the flight recorder keeps > 0 s, got {seconds!r}")
        if not (math.isfinite(after_trip_s) and after_trip_s >= 0):
            raise ValueError(f"after_trip_s must be >= 0, got {after_trip_s!r}")
        self.seconds = seconds
        self.directory = Path(directory)
        self.after_trip_s = after_trip_s
        self.metadata = dict(metadata or {})
        #: while this says the robot moves, the writer does not encode: its Python work
        #: would share the interpreter lock with the cyclic loop and delay the next
        #: safety reaction (measured: a comm break 0.7-3.6 ms late while a dump was written)
        self._moving = moving
        self.fork = hasattr(os, "fork") if fork is None else fork
        cycles = math.ceil((seconds + after_trip_s + _STILL_WAIT_S) / _MIN_PERIOD_S) + 16
        self.motors = _RecordRing(MOTOR_STATUS_DTYPE, cycles, max(1, motors))
        self.ft6 = _RecordRing(FT6_DTYPE, cycles, max(1, ft6))
        self.imu = _RecordRing(IMU_DTYPE, cycles, max(1, imu))
        self.power = _RecordRing(POWER_DTYPE, cycles, max(1, power))
        self.refs = _RecordRing(MOTOR_REF_DTYPE, cycles, max(1, motors))
        self.frames = _FrameRing(cycles * max(1, nodes) * _FRAMES_PER_NODE_CYCLE)
        #: wall clock = monotonic + this (dump times are epoch based, as recordings')
        self._wall_offset = time.time() - time.monotonic()
        self._cycle = 0
        self._jobs: deque[DumpRecord] = deque()
        self._history: deque[DumpRecord] = deque(maxlen=_HISTORY)
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._closing = False
        self._network: Any = None
        self.lost = 0  #: trips whose dump was dropped (a burst beyond the queue)
        self._thread = threading.Thread(
            target=os_named(self._run, "marm-flight-recorder"), name="marmctl-flight-recorder",
            daemon=True)
        self._thread.start()

    # -- producers (never block) ---------------------------------------------------------

    def attach(self, network: Any) -> None:
        """Tap a :class:`~marmctl.master.network.MasterNetwork`: every frame received and
        sent goes into the frame ring."""
        network.add_tap(self.frames.on_received_batch, batch=True)
        network.add_tx_tap(self.frames.on_sent_batch, batch=True)
        self._network = network

    def on_telemetry(self, bodies: tuple[MotorStatus, Ft6Status, ImuStatus, PowerStatus],
                     now: float) -> None:
        """One cycle's telemetry (cyclic thread; the arrays are copied into the rings)."""
        motors, ft6, imu, power = bodies
        cycle = int(motors.cycle)
        self._cycle = cycle
        self.motors.push(motors.records, now, cycle)
        self.ft6.push(ft6.records, now, cycle)
        self.imu.push(imu.records, now, cycle)
        self.power.push(power.records, now, cycle)

    def on_references(self, refs: SetMotorRefs, now: float) -> None:
        """References the server applied (receive thread)."""
        self.refs.push(refs.records, now, self._cycle)

    def dump(self, cause: str, event_for: Any, now: float) -> tuple[Path | None, Any]:
        """A trip: name its file and queue the dump; never blocks, never raises.

        :param cause: the safety cause (the file name's end).
        :param event_for: ``event_for(path | None) -> SafetyEvent``: the event, made with
            the file's name (it is written into the dump too).
        :param now: the monotonic time of the trip.
        :returns: the file (None: dropped, too many trips at once) and the event.
        """
        with self._lock:
            job = self._jobs[-1] if self._jobs and not self._jobs[-1]._taken else None
            if job is None and len(self._jobs) >= _MAX_QUEUED:
                self.lost += 1
                return None, event_for(None)
            if job is None:
                wall = now + self._wall_offset
                job = DumpRecord(self._file_for(cause, wall), cause, wall, _trip_mono=now)
                self._jobs.append(job)
                self._history.append(job)
                self._wake.notify()
            event = event_for(job.path)
            job.events.append(event)
        return job.path, event

    def _file_for(self, cause: str, wall: float) -> Path:
        stamp = datetime.datetime.fromtimestamp(wall, datetime.UTC)
        name = f"{stamp:%Y%m%dT%H%M%S}.{stamp.microsecond // 1000:03d}Z-{cause.lower()}"
        path = self.directory / f"{name}.mcap"
        taken = {d.path for d in self._history}  # no file system call in the caller
        k = 1
        while path in taken:
            path = self.directory / f"{name}-{k}.mcap"
            k += 1
        return path

    # -- state ---------------------------------------------------------------------------

    @property
    def dumps(self) -> list[DumpRecord]:
        """The last dumps (at most 16), oldest first."""
        with self._lock:
            return list(self._history)

    def wait_idle(self, timeout_s: float = 30.0) -> bool:
        """Wait until every queued dump is written or failed (tests, close)."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            with self._lock:
                if not self._jobs:
                    return True
            time.sleep(0.02)
        return False

    def close(self, timeout_s: float = 30.0) -> None:
        """Finish the queued dumps (their wait after the trip is cut short), then stop."""
        network, self._network = self._network, None
        if network is not None:
            network.remove_tap(self.frames.on_received_batch)
            network.remove_tx_tap(self.frames.on_sent_batch)
        with self._lock:
            self._closing = True
            self._wake.notify()
        self._thread.join(timeout_s)

    # -- the writer thread ---------------------------------------------------------------

    def _pace(self, since: float) -> float:
        # once the server closes, the robot is being stopped: finish the dump sooner
        return _pace(since, 0.5 if self._closing else _WRITER_DUTY)

    def _encode_pace(self, since: float) -> float:
        """:meth:`_pace`, after waiting while the robot moves (the rings' copy is taken
        before, so what it holds no longer changes)."""
        while self._moving is not None and not self._closing and self._moving():
            time.sleep(_MOVING_POLL_S)
        return self._pace(since)

    def _run(self) -> None:
        while True:
            with self._lock:
                while not self._jobs and not self._closing:
                    self._wake.wait()
                if not self._jobs:
                    return
                job = self._jobs[0]
            wait = job._trip_mono + self.after_trip_s - time.monotonic()
            with self._lock:
                if wait > 0 and not self._closing:
                    self._wake.wait(wait)
                job._taken = True  # a trip from now on starts a new file
            try:
                if self.fork:
                    self._wait_until_still(job)
                    self._write_forked(job)
                else:
                    cpu = time.thread_time()
                    self._write(job, self._pace, self._encode_pace)
                    job.cpu_s = time.thread_time() - cpu
                job.state = "written"
                LOG.warning("flight recorder: %s written (%.1f s before the %s trip, "
                            "%d bytes)", job.path, job.span_s, job.cause, job.bytes_written)
            except Exception as exc:  # a full disk loses the dump, never the robot
                job.state = "failed"
                job.error = (str(exc) if isinstance(exc, _WriterFailed)
                             else f"{type(exc).__name__}: {exc}")
                LOG.error("flight recorder: %s lost: %s (the robot is unaffected)",
                          job.path, job.error)
                with contextlib.suppress(OSError):
                    job.path.unlink(missing_ok=True)
            with self._lock:
                self._jobs.popleft()

    def _wait_until_still(self, job: DumpRecord) -> None:
        """Until the robot stands still, or ``_STILL_WAIT_S`` is used up."""
        deadline = job._trip_mono + self.after_trip_s + _STILL_WAIT_S
        while (self._moving is not None and not self._closing and self._moving()
               and time.monotonic() < deadline):
            time.sleep(_MOVING_POLL_S)

    def _write_forked(self, job: DumpRecord) -> None:
        """:meth:`_write` in a forked child; its figures (or its error) come back through
        a pipe."""
        # imported before the fork: the child must take no import lock another thread held
        import mcap.writer  # noqa: F401

        import marmctl.recording.writer  # noqa: F401

        job.path.parent.mkdir(parents=True, exist_ok=True)  # fail before the fork
        read_fd, write_fd = os.pipe()
        forked = time.thread_time()  # CPU time: the wait for the lock afterwards is not
        pid = os.fork()
        if pid:
            job.fork_pause_s = time.thread_time() - forked
        else:  # the child: this thread only, the rings as they were at the fork
            code = 1
            try:
                os.close(read_fd)
                gc.disable()  # a collection would touch (and copy) the server's pages
                # a Ctrl-C of the terminal stops the server, which waits for this dump;
                # the server's own SIGTERM handler is not this process's
                signal.signal(signal.SIGINT, signal.SIG_IGN)
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
                with contextlib.suppress(OSError):
                    os.nice(19)  # its own process: the lowest priority costs nobody the lock
                self._write(job, _no_pace, _no_pace)
                report: dict[str, Any] = {"bytes": job.bytes_written, "span_s": job.span_s}
                code = 0
            except BaseException as exc:  # reported to the parent
                report = {"error": f"{type(exc).__name__}: {exc}"}
            finally:
                with contextlib.suppress(BaseException):
                    os.write(write_fd, json.dumps(report).encode())
                os._exit(code)
        os.close(write_fd)
        chunks: list[bytes] = []
        try:
            while chunk := os.read(read_fd, 4096):
                chunks.append(chunk)
        finally:
            os.close(read_fd)
            _, status, usage = os.wait4(pid, 0)
        job.cpu_s = usage.ru_utime + usage.ru_stime
        report = json.loads(b"".join(chunks) or b"{}")
        if "error" in report:
            raise _WriterFailed(str(report["error"]))
        if "bytes" not in report:
            raise _WriterFailed(f"the writer process died (wait status {status})")
        job.bytes_written, job.span_s = int(report["bytes"]), float(report["span_s"])

    def _write(self, job: DumpRecord, pace: Pace, encode_pace: Pace) -> None:
        from mcap.writer import CompressionType, Writer

        from marmctl.recording.writer import (
            FORMAT_VERSION,
            REFS_STREAM,
            encode_json,
            json_schema,
            stream_spec,
        )

        since = job._trip_mono - self.seconds
        job.path.parent.mkdir(parents=True, exist_ok=True)  # fail before the work
        telemetry = [(stream_spec(name), ring.snapshot(pace), body_type)
                     for name, ring, body_type
                     in (("motor_status", self.motors, MotorStatus),
                         ("ft6", self.ft6, Ft6Status), ("imu", self.imu, ImuStatus),
                         ("power", self.power, PowerStatus))]
        refs = self.refs.snapshot(pace)
        frames = self.frames.snapshot(pace)
        frames = frames[frames["time_s"] >= since]
        motor_t = telemetry[0][1].time_s
        kept = motor_t[motor_t >= since]
        job.span_s = float(job._trip_mono - kept[0]) if len(kept) else 0.0
        offset_ns = self._wall_offset * 1e9
        with open(job.path, "wb") as stream:
            w = Writer(stream, compression=CompressionType.ZSTD)
            w.start(profile="", library=f"marmctl-flight-recorder {FORMAT_VERSION}")

            def channel(topic: str, schema_name: str, schema: Any) -> int:
                sid = w.register_schema(name=schema_name, encoding="jsonschema",
                                        data=json.dumps(schema, indent=1).encode())
                return w.register_channel(topic=topic, message_encoding="json",
                                          schema_id=sid)

            written = 0
            mark = time.thread_time()
            for spec, snap, body_type in (*telemetry, (REFS_STREAM, refs, None)):
                ch = channel(spec.topic, spec.schema_name, json_schema(spec))
                for i in np.flatnonzero(snap.time_s >= since).tolist():
                    recs = snap.records[i, :snap.counts[i]]
                    body = (body_type(int(snap.cycle[i]), recs) if body_type is not None
                            else _CycleRecords(int(snap.cycle[i]), recs))
                    t_ns = int(snap.time_s[i] * 1e9 + offset_ns)
                    w.add_message(ch, log_time=t_ns, publish_time=t_ns, sequence=int(i),
                                  data=encode_json(spec, body, 0, t_ns / 1e9))
                    written += 1
                    if written % _MESSAGES_PER_SLICE == 0:
                        mark = encode_pace(mark)  # the GIL and the CPU go back to the robot
            ch = channel(CAN_FRAMES_TOPIC, "marm.CanFrames", _CAN_FRAMES_SCHEMA)
            for batch in _batches(frames, _FRAMES_PER_MESSAGE):
                t_ns = int(batch["time_s"][0] * 1e9 + offset_ns)
                w.add_message(ch, log_time=t_ns, publish_time=t_ns,
                              data=_frames_json(batch, offset_ns / 1e9))
                mark = encode_pace(mark)
            spec = stream_spec("safety_events")
            ch = channel(spec.topic, spec.schema_name, json_schema(spec))
            t_ns = int(job.trip_time * 1e9)
            for event in list(job.events):
                w.add_message(ch, log_time=t_ns, publish_time=t_ns,
                              data=encode_json(spec, event, 0, job.trip_time))
            w.add_metadata("marmctl", {
                "format_version": FORMAT_VERSION, "recorder": "flight recorder",
                **self.metadata})
            w.add_metadata("marmctl.flight_recorder", {
                "cause": job.cause, "trip_time_ns": str(t_ns),
                "seconds": repr(self.seconds), "span_s": repr(round(job.span_s, 6)),
                "after_trip_s": repr(self.after_trip_s),
                "detail": job.events[0].detail if job.events else "",
                "frames": str(len(frames))})
            w.finish()
            job.bytes_written = stream.tell()


def _batches(frames: npt.NDArray[Any], size: int) -> Iterator[npt.NDArray[Any]]:
    for start in range(0, len(frames), size):
        yield frames[start:start + size]


def _frames_json(batch: npt.NDArray[Any], offset_s: float) -> bytes:
    data = batch["data"]
    lengths = batch["length"].tolist()
    return json.dumps({
        "time_s": (batch["time_s"] + offset_s).tolist(),
        "arbitration_id": batch["arbitration_id"].tolist(),
        "rx": [bool(x) for x in batch["rx"].tolist()],
        "flags": batch["flags"].tolist(), "dlc": batch["dlc"].tolist(),
        "data": [data[i, :n].tobytes().hex() for i, n in enumerate(lengths)],
    }, separators=(",", ":")).encode()
