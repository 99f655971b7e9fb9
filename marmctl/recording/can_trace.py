"""CAN trace recording: every fieldbus frame to a python-can log file (BLF, ASC, LOG).

Theory of operation
-------------------
The server feeds :meth:`CanTraceRecorder.on_frame` from its master network's receive path
(a :meth:`MasterNetwork.add_tap <marmctl.master.network.MasterNetwork.add_tap>` tap) and
:meth:`CanTraceRecorder.on_sent` from its own sends. Each call snapshots the frame into a
small tuple (the cyclic loop reuses its RPDO messages and rewrites their data in place, so
a reference would record later data) and appends it to a bounded deque: no lock, no I/O,
about half a microsecond. A full queue drops the frame and counts it.

Formatting frames is expensive in Python — python-can's writers cost about 7 µs (BLF),
12 µs (canutils LOG) and 40 µs (ASC) per frame on this machine kind, and the full MARM
puts 25k–47k frames/s on the bus — so by default (``writer="process"``) the formatting
runs in a separate process: a writer thread sends batches of tuples (pickled: ~0.3 µs per
frame) over a pipe to ``python -m marmctl.recording.can_trace --child``, which owns the
:func:`can.Logger`. The server process then spends ~1 µs per frame and never shares the
GIL with the formatting. If the server dies (even ``kill -9``), the child sees the end of
its input and closes the log properly; if the child dies, the server goes on and counts
the frames as dropped. ``writer="thread"`` formats in a thread of the caller's process
(simpler; fine for tests and light traffic; it yields the GIL every half millisecond).

Every ``flush_interval_s`` the log is flushed (BLF: the current container is written), so
a crash of the writer itself loses at most that much. BLF, ASC and LOG all carry CAN FD
frames (64-byte data, BRS/ESI flags) and the direction (Rx/Tx) in python-can 4.6.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import pickle
import signal
import struct
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Literal

import can

from marmctl.recording import RecordingError

__all__ = ["TRACE_SUFFIXES", "CanTraceRecorder", "CanTraceStats", "read_can_trace"]

#: The log formats a trace can be written in (python-can's writer by suffix).
TRACE_SUFFIXES = (".blf", ".asc", ".log")

# frame tuple: (timestamp, arbitration_id, flags, dlc, data)
_EXT, _FD, _BRS, _ESI, _REMOTE, _ERROR, _RX = 1, 2, 4, 8, 16, 32, 64
Frame = tuple[float, int, int, int, bytes]

_HEADER = struct.Struct("<I")  # length of the pickled batch that follows (0: flush)
_BATCH = 1024  #: frames per batch (bounds the time the GIL is held to pickle one)
_SLICE_S = 0.0005  #: the thread writer holds the GIL at most about this long
_YIELD_S = 0.0001
_POLL_S = 0.01
_READY = b"marmctl-can-trace ready\n"


@dataclass(frozen=True)
class CanTraceStats:
    """What a CAN trace recorder did."""

    received: int  #: frames handed to :meth:`CanTraceRecorder.on_frame` and queued
    sent: int  #: frames handed to :meth:`CanTraceRecorder.on_sent` and queued
    dropped: int  #: frames dropped: queue full, or the writer had failed
    written: int  #: frames the writer wrote to the log (known exactly after close)
    max_queue_depth: int
    error: str | None = None  #: why the writer failed, None if it did not

    def as_dict(self) -> dict[str, Any]:
        """Plain data (JSON-ready)."""
        return {"received": self.received, "sent": self.sent, "dropped": self.dropped,
                "written": self.written, "max_queue_depth": self.max_queue_depth,
                "error": self.error}


def check_trace_path(path: Path) -> None:
    """Refuse a CAN trace path whose suffix python-can cannot write here.

    :raises ValueError: the suffix is not one of :data:`TRACE_SUFFIXES`.
    """
    if path.suffix.lower() not in TRACE_SUFFIXES:
        raise ValueError(f"{path}: a CAN trace is a {', '.join(TRACE_SUFFIXES)} file, "
                         f"got {path.suffix!r}")


def _message(frame: Frame, channel: Any) -> can.Message:
    ts, can_id, flags, dlc, data = frame
    return can.Message(timestamp=ts, arbitration_id=can_id, is_extended_id=bool(flags & _EXT),
                       is_fd=bool(flags & _FD), bitrate_switch=bool(flags & _BRS),
                       error_state_indicator=bool(flags & _ESI),
                       is_remote_frame=bool(flags & _REMOTE),
                       is_error_frame=bool(flags & _ERROR), is_rx=bool(flags & _RX),
                       dlc=dlc if flags & _REMOTE else None, data=data, channel=channel,
                       check=False)


def _flush_logger(logger: Any) -> None:
    """Make the log readable up to now: BLF writes its current container, text writers
    flush their file."""
    flush = getattr(logger, "_flush", None)  # BLFWriter: compress + write the container
    if callable(flush):
        flush()
    f = getattr(logger, "file", None)
    if f is not None and not f.closed:
        f.flush()


class _FrameWriter:
    """Writes frame tuples with a python-can logger (in a thread or in the child)."""

    def __init__(self, path: Path, channel: Any) -> None:
        self.logger = can.Logger(str(path))
        self.channel = channel
        self.written = 0

    def write(self, frames: Iterable[Frame]) -> None:
        on_message = self.logger.on_message_received
        channel = self.channel
        for frame in frames:
            on_message(_message(frame, channel))
            self.written += 1

    def flush(self) -> None:
        _flush_logger(self.logger)

    def close(self) -> None:
        self.logger.stop()


class CanTraceRecorder:
    """Record CAN frames to a python-can log file without blocking the caller.

    :param path: ``.blf``, ``.asc`` or ``.log`` (python-can's BLF, ASC, canutils writers).
    :param writer: ``"process"`` (default: format in a child process) or ``"thread"``.
    :param queue_size: frames queued before new ones are dropped (default: ~1.4 s of the
        full MARM bus).
    :param flush_interval_s: how often the log is made readable up to now.
    :param channel: the channel written with every frame (None: the writer's default).
    :param restamp: stamp every frame with ``time.time()`` when it is handed over
        (default: keep ``msg.timestamp``; a frame with timestamp 0, as built for
        sending, is stamped with ``time.time()``).
    :param start_timeout_s: how long the child process may take to open the log.
    :raises ValueError: an unsupported suffix or parameter.
    :raises RecordingError: the writer process could not open the log (its message says
        why).
    :raises OSError: the log cannot be created (thread writer).
    """

    def __init__(self, path: Path | str, *, writer: Literal["process", "thread"] = "process",
                 queue_size: int = 65536, flush_interval_s: float = 0.5,
                 channel: str | int | None = None, restamp: bool = False,
                 start_timeout_s: float = 30.0) -> None:
        self.path = Path(path)
        check_trace_path(self.path)
        if writer not in ("process", "thread"):
            raise ValueError(f"writer must be 'process' or 'thread', got {writer!r}")
        if queue_size < 1 or not flush_interval_s > 0:
            raise ValueError("queue_size must be >= 1 and flush_interval_s > 0")
        self.mode = writer
        self.queue_size = queue_size
        self.flush_interval_s = flush_interval_s
        self.channel = channel
        self.restamp = restamp
        self._queue: deque[Frame] = deque()
        self._lock = threading.Lock()  # counters of the producer side
        self._received = 0
        self._sent = 0
        self._dropped = 0
        self._max_depth = 0
        self._written = 0
        self._error: BaseException | str | None = None
        self._closing = threading.Event()
        self._closed_stats: CanTraceStats | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        self._frames: _FrameWriter | None = None
        if writer == "process":
            self._proc = self._start_child(start_timeout_s)
        else:
            self._frames = _FrameWriter(self.path, channel)
        self._thread = threading.Thread(target=self._run, name="marmctl-can-trace",
                                        daemon=True)
        self._thread.start()

    def _start_child(self, timeout_s: float) -> subprocess.Popen[bytes]:
        cmd = [sys.executable, "-m", "marmctl.recording.can_trace", "--child", str(self.path),
               "--flush-interval", repr(self.flush_interval_s)]
        if self.channel is not None:
            cmd += ["--channel", str(self.channel)]
        # the child imports this package from where this process found it
        root = str(Path(__file__).resolve().parents[2])
        path = os.environ.get("PYTHONPATH")
        env = dict(os.environ, PYTHONPATH=root + (os.pathsep + path if path else ""))
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, env=env)
        out = proc.stdout
        assert out is not None
        ready: list[bytes] = []
        reader = threading.Thread(target=lambda: ready.append(out.readline()), daemon=True)
        reader.start()
        reader.join(timeout_s)
        if not ready or ready[0] != _READY:
            with contextlib.suppress(OSError):
                proc.kill()
            try:
                _, err = proc.communicate(timeout=5.0)
            except subprocess.TimeoutExpired:
                err = b""
            why = err.decode(errors="replace").strip().splitlines()
            raise RecordingError(f"{self.path}: the CAN trace writer did not start: "
                                 f"{why[-1] if why else 'no answer in time'}")
        return proc

    # -- producer side (any thread) ----------------------------------------------------

    def _put(self, msg: can.Message, rx: bool) -> bool:
        q = self._queue
        if len(q) >= self.queue_size or self._error is not None or self._closing.is_set():
            with self._lock:
                self._dropped += 1
            return False
        ts = msg.timestamp
        if self.restamp or not ts:
            ts = time.time()
        flags = ((_EXT if msg.is_extended_id else 0) | (_FD if msg.is_fd else 0)
                 | (_BRS if msg.bitrate_switch else 0)
                 | (_ESI if msg.error_state_indicator else 0)
                 | (_REMOTE if msg.is_remote_frame else 0)
                 | (_ERROR if msg.is_error_frame else 0) | (_RX if rx else 0))
        q.append((ts, msg.arbitration_id, flags, msg.dlc, bytes(msg.data)))
        return True

    def on_frame(self, msg: can.Message) -> bool:
        """A frame received from the bus (a network tap). Never blocks.

        :returns: False if it was dropped (queue full, writer failed, closed).
        """
        ok = self._put(msg, True)
        if ok:
            self._received += 1
        return ok

    def on_sent(self, msg: can.Message) -> bool:
        """A frame this node sent (recorded as Tx; its data is copied now). Never blocks.

        :returns: False if it was dropped.
        """
        ok = self._put(msg, False)
        if ok:
            self._sent += 1
        return ok

    def on_sent_batch(self, msgs: Sequence[can.Message]) -> int:
        """Several sent frames (``MasterNetwork.send_batch``).

        :returns: how many were queued.
        """
        return sum(self.on_sent(m) for m in msgs)

    def attach(self, network: Any) -> None:
        """Record a :class:`~marmctl.master.network.MasterNetwork`: its received frames
        through ``add_tap``, its sent frames through ``add_tx_tap`` when the network has
        one (the hook the master needs for a complete trace)."""
        network.add_tap(self.on_frame)
        add_tx = getattr(network, "add_tx_tap", None)
        if callable(add_tx):
            add_tx(self.on_sent)

    def detach(self, network: Any) -> None:
        """Undo :meth:`attach`."""
        network.remove_tap(self.on_frame)
        remove_tx = getattr(network, "remove_tx_tap", None)
        if callable(remove_tx):
            remove_tx(self.on_sent)

    # -- state -------------------------------------------------------------------------

    @property
    def error(self) -> str | None:
        """Why the writer failed (None: it did not)."""
        return None if self._error is None else str(self._error)

    def stats(self) -> CanTraceStats:
        """Counters so far (``written`` is exact after :meth:`close`)."""
        if self._closed_stats is not None:
            return self._closed_stats
        with self._lock:
            dropped = self._dropped
        return CanTraceStats(self._received, self._sent, dropped, self._written,
                             max(self._max_depth, len(self._queue)), self.error)

    def close(self, timeout_s: float = 30.0) -> CanTraceStats:
        """Write what is queued and close the log (BLF: its header is written).

        Safe to call again.

        :returns: the final statistics.
        :raises RecordingError: the writer failed or did not finish in time (the log is
            readable up to its last flush).
        """
        if self._closed_stats is None:
            self._closing.set()
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                raise RecordingError(f"{self.path}: the CAN trace writer did not finish "
                                     f"within {timeout_s} s")
            if self._proc is not None:
                self._finish_child(timeout_s)
            with self._lock:
                self._dropped += len(self._queue)
                self._queue.clear()
            self._closed_stats = self.stats()
        if self._closed_stats.error is not None:
            raise RecordingError(f"{self.path}: CAN trace failed: {self._closed_stats.error}")
        return self._closed_stats

    def _finish_child(self, timeout_s: float) -> None:
        proc = self._proc
        assert proc is not None
        try:
            out, err = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
            self._error = self._error or "the writer process did not finish in time"
        except (BrokenPipeError, ValueError):
            proc.wait(timeout_s)
            out, err = b"", b""
        try:
            self._written = int(json.loads(out.decode().strip().splitlines()[-1])["written"])
        except (ValueError, IndexError, KeyError):
            if self._error is None:
                tail = err.decode(errors="replace").strip().splitlines()
                self._error = (f"the writer process exited with {proc.returncode}"
                               + (f": {tail[-1]}" if tail else ""))

    def __enter__(self) -> CanTraceRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"CanTraceRecorder({str(self.path)!r}, writer={self.mode!r})"

    # -- writer thread -----------------------------------------------------------------

    def _take(self) -> list[Frame]:
        q = self._queue
        depth = len(q)
        if depth > self._max_depth:
            self._max_depth = depth
        return [q.popleft() for _ in range(min(depth, _BATCH))]

    def _run(self) -> None:
        last_flush = time.monotonic()
        pipe = self._proc.stdin if self._proc is not None else None
        try:
            while True:
                batch = self._take()
                if batch:
                    if pipe is not None:
                        data = pickle.dumps(batch, protocol=pickle.HIGHEST_PROTOCOL)
                        pipe.write(_HEADER.pack(len(data)) + data)
                        self._written += len(batch)  # handed over; exact count at close
                    else:
                        self._write_sliced(batch)
                elif self._closing.is_set():
                    break
                now = time.monotonic()
                if now - last_flush >= self.flush_interval_s:
                    if pipe is not None:
                        pipe.write(_HEADER.pack(0))  # "flush now"
                        pipe.flush()
                    else:
                        assert self._frames is not None
                        self._frames.flush()
                    last_flush = now
                if not batch:
                    time.sleep(_POLL_S)
                elif self._queue:
                    time.sleep(_YIELD_S)
        except BaseException as exc:  # the child died, the disk is full: stop, count drops
            self._error = f"{type(exc).__name__}: {exc}"
        finally:
            if pipe is not None:
                with contextlib.suppress(OSError, ValueError):
                    pipe.flush()
            elif self._frames is not None:
                try:
                    self._frames.close()
                except Exception as exc:
                    self._error = self._error or f"{type(exc).__name__}: {exc}"

    def _write_sliced(self, batch: list[Frame]) -> None:
        assert self._frames is not None
        t_end = time.perf_counter() + _SLICE_S
        for i in range(0, len(batch), 32):
            self._frames.write(batch[i:i + 32])
            if time.perf_counter() >= t_end:
                time.sleep(_YIELD_S)
                t_end = time.perf_counter() + _SLICE_S
        self._written = self._frames.written


def read_can_trace(path: Path | str) -> tuple[list[can.Message], str | None]:
    """Read a CAN trace with python-can's :class:`can.LogReader`, tolerating a damaged
    tail (a writer that was killed).

    :returns: the frames, and None or why reading stopped early.
    :raises ValueError: an unsupported suffix.
    :raises OSError: the file cannot be read.
    """
    p = Path(path)
    check_trace_path(p)
    frames: list[can.Message] = []
    try:
        for msg in can.LogReader(str(p)):
            frames.append(msg)
    except OSError:
        raise
    except Exception as exc:  # python-can raises assorted errors on a truncated tail
        return frames, f"{type(exc).__name__}: {exc}"
    return frames, None


# --- the writer process ---------------------------------------------------------------------


def _read_exact(f: IO[bytes], n: int) -> bytes | None:
    data = f.read(n)
    return data if len(data) == n else None


def _child_main(argv: Sequence[str] | None = None) -> int:
    """``python -m marmctl.recording.can_trace --child PATH``: read pickled frame batches
    from stdin until it closes, write them with :func:`can.Logger`, print the count."""
    ap = argparse.ArgumentParser(prog="marmctl.recording.can_trace")
    ap.add_argument("--child", required=True, type=Path, help="the log to write")
    ap.add_argument("--flush-interval", type=float, default=0.5)
    ap.add_argument("--channel", default=None)
    args = ap.parse_args(argv)
    # Ctrl-C reaches the whole process group: the parent decides when the trace ends
    # (it closes our stdin); we drain and close the log.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    channel: Any = args.channel
    if channel is not None and channel.isdigit():
        channel = int(channel)
    try:
        frames = _FrameWriter(args.child, channel)
    except Exception as exc:
        print(f"cannot open {args.child}: {exc}", file=sys.stderr)
        return 1
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    stdout.write(_READY)
    stdout.flush()
    last_flush = time.monotonic()
    try:
        while True:
            head = _read_exact(stdin, _HEADER.size)
            if head is None:
                break  # the parent closed the pipe (or died): finish
            (size,) = _HEADER.unpack(head)
            if size:
                data = _read_exact(stdin, size)
                if data is None:
                    break
                frames.write(pickle.loads(data))  # our parent's own batches
            now = time.monotonic()
            if not size or now - last_flush >= args.flush_interval:
                frames.flush()
                last_flush = now
    finally:
        frames.close()
    stdout.write(json.dumps({"written": frames.written}).encode() + b"\n")
    stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(_child_main())
