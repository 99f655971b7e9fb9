"""``MarmSimBus``: the python-can interface ``marmsim`` (a TCP participant of a marmsim hub).

Usage::

    bus = can.Bus(interface="marmsim", channel="127.0.0.1:29536", fd=True)

Theory of operation
-------------------
The socket is non-blocking. ``send`` encodes the frame and writes it from the caller's
thread (one ``send`` syscall in the common case, no thread hop).

Receiving: decoded frames go to a bounded deque that ``recv`` drains; when it is full the
oldest frames are dropped and counted (a control loop wants the newest state). Who reads
the socket: a ``recv`` that finds the deque empty waits on the socket and reads it in its
own thread (holding ``_io_lock``), because handing each frame over from another thread
costs one more thread wake-up, about 60 us on the 2-core machines we measure on. A daemon
reader thread drains the socket into the deque whenever the application has not called
``recv`` for ``_PARK_S``, so frames keep flowing (and a hang-up is noticed) while nobody
reads; while ``recv`` is being called it stays parked, so arrivals wake one thread only.

When the hub goes away whichever thread reads notices (EOF or error) and marks the bus
disconnected; the reader thread reconnects with exponential backoff; meanwhile ``send`` raises
``can.CanOperationError`` saying so. Frames sent while disconnected are not buffered:
a simulated bus that replays stale frames after a restart would be worse than one that
visibly lost them.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import select
import socket
import threading
import time
from collections.abc import Sequence
from typing import Any

import can
from can.bus import CanProtocol

from ..os_threads import os_named
from . import wire
from .hub import DEFAULT_PORT

__all__ = ["MarmSimBus", "parse_channel"]

LOG = logging.getLogger(__name__)

#: Bytes asked of one recv(). Not more: CPython allocates the whole size for every
#: call, and glibc serves 128 KiB or more with mmap/munmap (~45 us a call, against
#: ~3 us for 64 KiB); a longer burst just takes several reads.
_RECV_SIZE = 1 << 16
_READER_POLL_S = 0.25
#: The reader thread stays parked this long after a recv() last read the socket itself.
_PARK_S = 0.05


def parse_channel(channel: object) -> tuple[str, int]:
    """Turn a channel into ``(host, port)``.

    Accepts ``"host:port"``, ``"[v6addr]:port"``, ``"host"`` (default port), ``":port"``,
    a port number, or ``None`` (``127.0.0.1:DEFAULT_PORT``).

    :raises ValueError: the channel cannot be parsed.
    """
    if channel is None or channel == "":
        return "127.0.0.1", DEFAULT_PORT
    if isinstance(channel, int):
        host, port_text = "127.0.0.1", str(channel)
    elif isinstance(channel, str):
        text = channel.strip()
        if text.startswith("["):
            host, sep, rest = text[1:].partition("]")
            if not sep or (rest and not rest.startswith(":")):
                raise ValueError(f"bad marmsim channel {channel!r}")
            port_text = rest[1:] if rest else str(DEFAULT_PORT)
        elif text.count(":") == 1:
            host, port_text = text.split(":")
            host = host or "127.0.0.1"
        elif ":" in text:
            raise ValueError(f"bad marmsim channel {channel!r}: write IPv6 as [addr]:port")
        elif text.isdigit():
            host, port_text = "127.0.0.1", text
        else:
            host, port_text = text, str(DEFAULT_PORT)
    else:
        raise ValueError(f"bad marmsim channel {channel!r}: expected 'host:port'")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"bad marmsim channel {channel!r}: port {port_text!r}") from None
    if not 0 < port <= 65535:
        raise ValueError(f"bad marmsim channel {channel!r}: port {port} out of range")
    return host, port


class _HandshakeRefused(can.CanInitializationError):
    """The hub answered, but refused us (version mismatch, bad hello)."""


class _Connection:
    """One live TCP connection to the hub."""

    def __init__(self, sock: socket.socket, channel: str) -> None:
        self.sock = sock
        self.decoder = wire.StreamDecoder(channel=channel)
        # Two poll objects: select.poll refuses concurrent poll() calls on one object,
        # and the reader thread and a direct-reading recv() may both wait.
        self._pollers: list[Any] = []
        if hasattr(select, "poll"):
            for _ in range(2):
                poller = select.poll()
                poller.register(sock, select.POLLIN)
                self._pollers.append(poller)

    def wait_readable(self, timeout: float | None, which: int) -> bool:
        """Wait until the socket is readable (or hung up); ``which``: 0 reader, 1 recv."""
        if self._pollers:
            return bool(self._pollers[which].poll(None if timeout is None else timeout * 1e3))
        readable, _, _ = select.select([self.sock], [], [], timeout)
        return bool(readable)


def _wait_writable(sock: socket.socket, timeout: float | None) -> bool:
    if hasattr(select, "poll"):
        poller = select.poll()
        poller.register(sock, select.POLLOUT)
        return bool(poller.poll(None if timeout is None else max(0.0, timeout) * 1000.0))
    _, writable, _ = select.select([], [sock], [], timeout)
    return bool(writable)


class MarmSimBus(can.BusABC):
    """A python-can bus that joins a marmsim hub over TCP (interface name ``marmsim``).

    :param channel: the hub, ``"host:port"`` (default ``"127.0.0.1:29536"``).
    :param receive_own_messages: also receive the frames this bus sends (``is_rx=False``).
    :param fd: CAN FD mode. Like socketcan: without it, sending an FD frame raises and FD
        frames from others are not delivered (counted in :attr:`fd_frames_ignored`).
    :param rx_queue_size: receive queue bound in frames; beyond it the oldest are dropped
        (counted in :attr:`rx_dropped`).
    :param connect_timeout: seconds allowed for the first connection and handshake.
    :param reconnect: reconnect in the background when the hub goes away.
    :param reconnect_max_interval: upper bound of the reconnect backoff, in seconds.
    :param preserve_timestamps: send ``msg.timestamp`` as is instead of ``time.time()``
        (for replaying recorded traffic).
    :param can_filters: see :meth:`can.BusABC.set_filters`.
    :raises ValueError: the channel cannot be parsed.
    :raises can.CanInitializationError: the hub cannot be reached or refuses the
        handshake (for instance a protocol version mismatch).
    """

    def __init__(
        self,
        channel: Any = None,
        receive_own_messages: bool = False,
        fd: bool = False,
        rx_queue_size: int = 65536,
        connect_timeout: float = 2.0,
        reconnect: bool = True,
        reconnect_max_interval: float = 1.0,
        preserve_timestamps: bool = False,
        can_filters: can.typechecking.CanFilters | None = None,
        **kwargs: Any,
    ) -> None:
        self._host, self._port = parse_channel(channel)
        self._address = f"[{self._host}]:{self._port}" if ":" in self._host \
            else f"{self._host}:{self._port}"
        self.channel = self._address
        self.channel_info = f"marmsim hub at {self._address}"
        self._receive_own = bool(receive_own_messages)
        self._fd = bool(fd)
        self._can_protocol = CanProtocol.CAN_FD if self._fd else CanProtocol.CAN_20
        if rx_queue_size < 1:
            raise ValueError(f"rx_queue_size must be positive, got {rx_queue_size}")
        self._rx_limit = rx_queue_size
        self._connect_timeout = connect_timeout
        self._reconnect = reconnect
        self._reconnect_max = max(0.01, reconnect_max_interval)
        self._preserve_timestamps = preserve_timestamps
        self._rx: collections.deque[can.Message] = collections.deque()
        self._rx_cond = threading.Condition(threading.Lock())
        self._send_lock = threading.Lock()
        # Whoever holds _io_lock may read the socket and feed the decoder: the reader
        # thread, or a recv() caller that found the queue empty (see _recv_internal).
        self._io_lock = threading.Lock()
        self._direct_readers = 0
        self._last_direct = 0.0
        self._closing = threading.Event()
        self._last_error = ""
        #: Frames dropped because the receive queue was full.
        self.rx_dropped = 0
        #: FD frames not delivered because this bus is not in FD mode.
        self.fd_frames_ignored = 0
        #: Successful reconnections since the bus was created.
        self.reconnects = 0
        self._ignored_kwargs = {k: v for k, v in kwargs.items() if v is not None}
        if self._ignored_kwargs:
            # python-can's CLI passes bitrate, single_handle, ...: meaningless here.
            LOG.debug("marmsim: ignoring options %s", sorted(self._ignored_kwargs))

        try:
            conn = self._connect(connect_timeout)
        except _HandshakeRefused:
            raise
        except (OSError, wire.WireError) as exc:
            raise can.CanInitializationError(
                f"cannot join marmsim hub at {self._address}: {exc} (is the hub running? "
                f"start one with: python -m slave_emulators.marmsim --port {self._port})"
            ) from exc
        self._conn: _Connection | None = conn
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)
        self._reader = threading.Thread(
            target=os_named(self._read_loop, "marmsim-reader"),
            name=f"marmsim-reader-{self._address}", daemon=True
        )
        self._reader.start()

    # ------------------------------------------------------------------ connection

    @property
    def address(self) -> str:
        """The hub's ``host:port``."""
        return self._address

    @property
    def is_connected(self) -> bool:
        """True while the TCP link to the hub is up."""
        return self._conn is not None

    def _connect(self, timeout: float) -> _Connection:
        """Open a socket, exchange HELLO/WELCOME, return the connection."""
        sock = socket.create_connection((self._host, self._port), timeout=timeout)
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.sendall(wire.pack_hello(receive_own_messages=self._receive_own, fd=self._fd))
            reply = b""
            deadline = time.monotonic() + timeout
            while len(reply) < wire.HANDSHAKE.size:
                sock.settimeout(max(0.001, deadline - time.monotonic()))
                part = sock.recv(wire.HANDSHAKE.size - len(reply))
                if not part:
                    raise ConnectionError("the hub closed the connection during the handshake")
                reply += part
            welcome = wire.unpack_welcome(reply)
            if welcome.status == wire.STATUS_VERSION_MISMATCH or (
                welcome.status == wire.STATUS_OK and welcome.version != wire.PROTOCOL_VERSION
            ):
                raise _HandshakeRefused(
                    f"marmsim hub at {self._address} speaks protocol version "
                    f"{welcome.version}, this client speaks {wire.PROTOCOL_VERSION}: "
                    "use the same slave_emulators version on both sides"
                )
            if welcome.status != wire.STATUS_OK:
                raise _HandshakeRefused(
                    f"marmsim hub at {self._address} refused the handshake: "
                    f"{welcome.status_text}"
                )
            # Non-blocking from here on: send() and the reader do their own waiting, and
            # one syscall per send is the fast path.
            sock.setblocking(False)
        except BaseException:
            sock.close()
            raise
        return _Connection(sock, self.channel)

    def _disconnect(self, conn: _Connection, reason: str) -> None:
        """Forget ``conn`` if it is still current; safe from any thread."""
        with self._send_lock:
            if self._conn is conn:
                self._conn = None
                self._last_error = reason
                if not self._closing.is_set():
                    LOG.warning("marmsim: lost hub %s: %s", self._address, reason)
        with contextlib.suppress(OSError):
            conn.sock.shutdown(socket.SHUT_RDWR)

    def _read_loop(self) -> None:
        backoff = 0.02
        while not self._closing.is_set():
            conn = self._conn
            if conn is None:
                if not self._reconnect:
                    break
                try:
                    conn = self._connect(self._connect_timeout)
                except (OSError, can.CanError, wire.WireError) as exc:
                    self._last_error = f"reconnect failed: {exc}"
                    self._closing.wait(backoff)
                    backoff = min(backoff * 2.0, self._reconnect_max)
                    continue
                with self._send_lock:
                    if self._closing.is_set():
                        conn.sock.close()
                        break
                    self._conn = conn
                self.reconnects += 1
                with self._rx_cond:
                    self._rx_cond.notify_all()  # recv() callers waiting for the link
                backoff = 0.02
                LOG.warning("marmsim: reconnected to hub %s", self._address)
            if self._direct_readers or time.monotonic() - self._last_direct < _PARK_S:
                # The application is reading the socket itself through recv(): stay out
                # of its way, or every arrival would wake two threads fighting for the
                # GIL. Resume draining once it has not called recv() for a while.
                self._closing.wait(_PARK_S)
                continue
            try:
                if not conn.wait_readable(_READER_POLL_S, 0):
                    continue
            except (OSError, ValueError):
                pass  # a closed socket: _read_once below reports it
            # Never wait for the lock: if it is taken, a recv() is reading right now.
            if self._io_lock.acquire(blocking=False):
                try:
                    if self._conn is conn:
                        self._read_once(conn)
                finally:
                    self._io_lock.release()
        # Wake any recv() waiting forever so it can notice the bus is gone.
        with self._rx_cond:
            self._rx_cond.notify_all()

    def _read_once(self, conn: _Connection) -> bool:
        """Read what the socket holds and queue the frames (``_io_lock`` held).

        Returns False when the connection is gone (then already dropped).
        """
        try:
            chunk = conn.sock.recv(_RECV_SIZE)
        except (BlockingIOError, InterruptedError):
            return True
        except (OSError, ValueError) as exc:
            self._disconnect(conn, f"receive failed: {exc}")
            self._close_conn(conn)
            return False
        if not chunk:
            self._disconnect(conn, "the hub closed the connection")
            self._close_conn(conn)
            return False
        try:
            msgs = conn.decoder.feed(chunk)
        except wire.WireError as exc:
            self._disconnect(conn, f"protocol error from hub: {exc}")
            self._close_conn(conn)
            return False
        if msgs:
            self._deliver(msgs)
        return True

    def _close_conn(self, conn: _Connection) -> None:
        # Closed under the send lock so that no send() is using the socket right now.
        with self._send_lock, contextlib.suppress(OSError):
            conn.sock.close()

    def _deliver(self, msgs: list[can.Message]) -> None:
        if not self._fd:
            kept = [m for m in msgs if not m.is_fd]
            ignored = len(msgs) - len(kept)
            if ignored:
                if not self.fd_frames_ignored:
                    LOG.warning("marmsim: bus not in FD mode, ignoring CAN FD frames "
                                "(pass fd=True / --fd)")
                self.fd_frames_ignored += ignored
                msgs = kept
                if not msgs:
                    return
        with self._rx_cond:
            rx = self._rx
            rx.extend(msgs)
            overflow = len(rx) - self._rx_limit
            if overflow > 0:
                # Oldest first: a control loop cares about the newest state.
                if not self.rx_dropped:
                    LOG.warning("marmsim: receive queue full (%d), dropping oldest frames",
                                self._rx_limit)
                for _ in range(overflow):
                    rx.popleft()
                self.rx_dropped += overflow
            self._rx_cond.notify()

    # ------------------------------------------------------------------ BusABC API

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send one frame to every other participant, stamped with ``time.time()``.

        :param timeout: seconds to wait if the socket buffer is full; ``None`` waits.
        :raises ValueError: the frame is invalid (:class:`wire.WireError`), or an FD
            frame on a bus not in FD mode.
        :raises can.CanOperationError: not connected to the hub (reconnecting), the
            connection broke, or the timeout expired.
        """
        self._send_bytes(self._encode((msg,)), timeout)

    def send_batch(self, msgs: Sequence[can.Message], timeout: float | None = None) -> None:
        """Send several frames as one batch: one syscall, one relay per peer.

        Not part of python-can's API; the fast path for a cyclic sender.

        :raises ValueError: a frame is invalid; nothing is sent.
        :raises can.CanOperationError: as :meth:`send`.
        """
        if msgs:
            self._send_bytes(self._encode(msgs), timeout)

    def _encode(self, msgs: Sequence[can.Message]) -> bytes:
        if not self._fd:
            for msg in msgs:
                if msg.is_fd:
                    raise wire.WireError(
                        f"id 0x{msg.arbitration_id:X}: CAN FD frame on a marmsim bus "
                        "opened without fd=True"
                    )
        return wire.encode(msgs, timestamp=None if self._preserve_timestamps else time.time())

    def _send_bytes(self, data: bytes, timeout: float | None) -> None:
        if self._is_shutdown:
            raise can.CanOperationError("marmsim bus is shut down")
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._send_lock:
            conn = self._conn
            if conn is None:
                raise can.CanOperationError(
                    f"marmsim: not connected to hub {self._address} "
                    f"({self._last_error or 'disconnected'}); "
                    + ("reconnecting in the background" if self._reconnect
                       else "reconnect is disabled")
                )
            sock = conn.sock
            view = memoryview(data)
            sent = 0
            try:
                while True:
                    with contextlib.suppress(BlockingIOError, InterruptedError):
                        sent += sock.send(view[sent:])
                    if sent == len(data):
                        return
                    remaining = None if deadline is None else deadline - time.monotonic()
                    if remaining is not None and remaining <= 0:
                        break
                    _wait_writable(sock, remaining)
            except OSError as exc:
                reason = f"send failed: {exc}"
                failure: Exception = exc
            else:
                if sent == 0:
                    # Nothing went out: the stream is intact, the caller may retry.
                    raise can.CanOperationError(
                        f"marmsim: send to hub {self._address} timed out after {timeout} s"
                    )
                reason = f"send timed out after {timeout} s with a frame half sent"
                failure = TimeoutError(reason)
        # A half-sent batch desynchronises the stream: only a new connection repairs it.
        self._disconnect(conn, reason)
        raise can.CanOperationError(f"marmsim: {reason} (hub {self._address})") from failure

    @property
    def pending(self) -> int:
        """Frames received from the hub and not read yet."""
        return len(self._rx)

    def recv_batch(self, timeout: float | None = None) -> list[can.Message]:
        """Every frame received, waiting up to ``timeout`` (None: forever) for the first;
        an empty list when none came. Not part of python-can's API: the fast path of a
        cyclic receiver (one read of the socket usually holds a whole cycle's TPDOs).

        :raises can.CanOperationError: as :meth:`recv`.
        """
        first = self.recv(timeout)
        if first is None:
            return []
        frames = [first]
        rx = self._rx
        with contextlib.suppress(IndexError):
            while rx:
                frames.append(rx.popleft())  # atomic, as in _recv_internal
        if self._filters is not None and len(frames) > 1:
            frames[1:] = [f for f in frames[1:] if self._matches_filters(f)]
        return frames

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        rx = self._rx
        try:
            # Fast path without the lock: deque.popleft is atomic.
            return rx.popleft(), False
        except IndexError:
            pass
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                return None, False
            # Read the socket in this thread rather than wait for the reader thread: the
            # hand-off would cost one more thread wake-up per frame (~60 us on a 2-core
            # VM). The lock is only ever held briefly by the reader thread, or by another
            # recv() caller (then whoever reads first gets the frame, as from a queue).
            if not self._io_lock.acquire(timeout=-1 if remaining is None else remaining):
                return None, False
            try:
                msg = self._recv_direct(deadline)
            finally:
                self._io_lock.release()
            if msg is not None:
                return msg, False
            if self._closing.is_set():
                # BusABC.recv(None) would spin forever on a None: raise instead.
                raise can.CanOperationError("marmsim bus is shut down")
            if self._conn is not None:
                continue  # timed out (checked at the top) or spurious wake-up
            if not self._reconnect:
                raise can.CanOperationError(
                    f"marmsim: connection to hub {self._address} lost "
                    f"({self._last_error}) and reconnect is disabled")
            # Disconnected: wait for the reader thread to reconnect.
            with self._rx_cond:
                if self._conn is None and not rx and not self._closing.is_set():
                    self._rx_cond.wait(_PARK_S if remaining is None else min(remaining, _PARK_S))

    def _recv_direct(self, deadline: float | None) -> can.Message | None:
        """Wait for and read frames in the caller's thread (``_io_lock`` held).

        Returns None on timeout, or when the connection is down or the bus closing.
        """
        rx = self._rx
        self._direct_readers += 1
        try:
            while True:
                if rx:
                    return rx.popleft()
                conn = self._conn
                if conn is None or self._closing.is_set():
                    return None
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                # A closed socket raises here; _read_once then reports why.
                with contextlib.suppress(OSError, ValueError):
                    conn.wait_readable(remaining, 1)
                if not self._read_once(conn):
                    return None
        finally:
            self._direct_readers -= 1
            self._last_direct = time.monotonic()

    def flush_tx_buffer(self) -> None:
        """Nothing to flush: frames go to the socket in ``send``."""

    def shutdown(self) -> None:
        """Close the connection and stop the reader thread. Idempotent."""
        if self._is_shutdown:
            return
        super().shutdown()
        self._closing.set()
        with self._send_lock:
            conn, self._conn = self._conn, None
        if conn is not None:
            with contextlib.suppress(OSError):
                conn.sock.shutdown(socket.SHUT_RDWR)
        if self._reader.is_alive() and self._reader is not threading.current_thread():
            self._reader.join(2.0)
        if conn is not None:
            with contextlib.suppress(OSError):
                conn.sock.close()
        with self._rx_cond:
            self._rx_cond.notify_all()

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        """No discovery: a hub is wherever you started it."""
        return []
