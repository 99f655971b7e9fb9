"""The marmsim hub: a tiny TCP relay that makes several processes share one CAN bus.

Theory of operation
-------------------
One thread runs a ``selectors`` loop over non-blocking sockets. When a participant's
socket is readable the loop reads what is there, cuts it into whole batches
(:class:`~slave_emulators.marmsim.wire.BatchSplitter`), checks every frame header
(:func:`~slave_emulators.marmsim.wire.validate_body`, so one broken client cannot poison
the others' streams) and hands each batch to every other participant, and to the sender
as an ECHO batch if it asked for ``receive_own_messages``.

Handing a batch to a TCP peer is one non-blocking ``send`` when nothing is queued for
it. What the kernel does not take is queued per peer and flushed with ``sendmsg`` when
the socket becomes writable. The queue is bounded (frames and bytes): a batch that does
not fit is dropped whole for that peer only and counted, so a stalled listener loses its
own frames but never stalls the bus. Batches are never split, so every peer's stream
stays well framed.

In-process participants (:meth:`Hub.local_bus`) skip TCP: their sends fan out directly in
the caller's thread under the hub lock, and frames for them are decoded into a bounded
deque. This is the hop the emulator hosting the hub saves.
"""

from __future__ import annotations

import collections
import contextlib
import ipaddress
import logging
import selectors
import socket
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import can
from can.bus import CanProtocol

from ..os_threads import os_named
from . import wire

__all__ = ["DEFAULT_PORT", "Hub", "HubLocalBus", "PeerStats"]

LOG = logging.getLogger(__name__)

DEFAULT_PORT = 29536

#: Seconds a new connection may take to send its HELLO before it is closed.
HANDSHAKE_TIMEOUT_S = 5.0
#: Bytes asked of one recv(). Not more: CPython allocates the whole size for every
#: call, and glibc serves 128 KiB or more with mmap/munmap (~45 us a call, against
#: ~3 us for 64 KiB); a longer burst just takes several reads.
_RECV_SIZE = 1 << 16
#: Linux caps one sendmsg at IOV_MAX (1024) buffers.
_IOV_MAX = 1024


@dataclass(frozen=True)
class PeerStats:
    """Counters for one participant of the hub.

    ``frames_relayed`` counts frames handed to this participant (sent, or queued to be
    sent); ``frames_dropped`` the ones it lost because its queue was full;
    ``frames_received`` the ones it sent to the hub.
    """

    name: str
    kind: str
    frames_received: int
    frames_relayed: int
    frames_dropped: int
    queued_frames: int
    receive_own_messages: bool


class _Participant:
    """Common bookkeeping of a TCP peer or a local bus."""

    kind = "?"

    def __init__(self, name: str, receive_own: bool) -> None:
        self.name = name
        self.receive_own = receive_own
        self.frames_received = 0
        self.frames_relayed = 0
        self.frames_dropped = 0

    def queued_frames(self) -> int:
        return 0

    def stats(self) -> PeerStats:
        return PeerStats(
            name=self.name,
            kind=self.kind,
            frames_received=self.frames_received,
            frames_relayed=self.frames_relayed,
            frames_dropped=self.frames_dropped,
            queued_frames=self.queued_frames(),
            receive_own_messages=self.receive_own,
        )


class _TcpPeer(_Participant):
    kind = "tcp"

    def __init__(self, sock: socket.socket, name: str) -> None:
        super().__init__(name, receive_own=False)
        self.sock = sock
        self.splitter = wire.BatchSplitter()
        self.hello_buf = b""
        self.handshaken = False
        self.deadline = time.monotonic() + HANDSHAKE_TIMEOUT_S
        # Pending output: whole wire batches with their frame counts; the first may be
        # partly sent (out_offset bytes of it already went out).
        self.out: collections.deque[tuple[bytes, int]] = collections.deque()
        self.out_offset = 0
        self.out_frames = 0
        self.out_bytes = 0
        self.want_write = False
        self.closed = False

    def queued_frames(self) -> int:
        return self.out_frames


class _LocalParticipant(_Participant):
    kind = "local"

    def __init__(self, name: str, receive_own: bool, rx_queue_size: int) -> None:
        super().__init__(name, receive_own)
        self.rx: collections.deque[can.Message] = collections.deque()
        self.rx_limit = rx_queue_size
        self.cond = threading.Condition(threading.Lock())
        self.detached = False

    def queued_frames(self) -> int:
        return len(self.rx)

    def deliver(self, msgs: list[can.Message]) -> None:
        with self.cond:
            rx = self.rx
            rx.extend(msgs)
            # Drop the oldest: a control loop wants the newest state, like a CAN
            # controller's overwrite mode.
            overflow = len(rx) - self.rx_limit
            if overflow > 0:
                for _ in range(overflow):
                    rx.popleft()
                self.frames_dropped += overflow
            self.frames_relayed += len(msgs)
            self.cond.notify()


def _is_loopback(host: str) -> bool:
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except socket.gaierror:
        return False
    return bool(infos) and all(
        ipaddress.ip_address(info[4][0]).is_loopback for info in infos
    )


class Hub:
    """A marmsim TCP hub (see the module docstring).

    :param host: address to listen on; loopback only unless ``allow_remote``.
    :param port: TCP port; 0 picks a free one (read :attr:`port` after :meth:`start`).
    :param allow_remote: permit a non-loopback ``host``. The hub has no authentication:
        anyone who can reach the port can put frames on the simulated bus.
    :param max_queue_frames: per-peer send queue bound in frames (beyond the kernel's
        socket buffer); a full queue drops new batches for that peer.
    :param max_queue_bytes: per-peer send queue bound in bytes.
    :param send_buffer_bytes: ``SO_SNDBUF`` for accepted sockets, ``None`` for the kernel
        default. Small values make the hub's own queue bound the one that decides.
    :param validate: check every frame of every batch before relaying (recommended).
    :raises ValueError: ``host`` is not a loopback address and ``allow_remote`` is False.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        allow_remote: bool = False,
        max_queue_frames: int = 4096,
        max_queue_bytes: int = 1 << 20,
        send_buffer_bytes: int | None = None,
        validate: bool = True,
    ) -> None:
        if not allow_remote and not _is_loopback(host):
            raise ValueError(
                f"marmsim hub refuses to listen on non-loopback address {host!r}: it has no "
                "authentication; pass allow_remote=True (--allow-remote) if you mean it"
            )
        if not 0 <= port <= 65535:
            raise ValueError(f"port must be 0..65535, got {port}")
        if max_queue_frames < 1 or max_queue_bytes < 1:
            raise ValueError("max_queue_frames and max_queue_bytes must be positive")
        self._host = host
        self._port = port
        self._max_frames = max_queue_frames
        self._max_bytes = max_queue_bytes
        self._sndbuf = send_buffer_bytes
        self._validate = validate
        # One lock guards the participant list and every peer's output queue: fan-out
        # happens both in the loop thread and in local buses' send() threads.
        self._lock = threading.RLock()
        self._participants: list[_Participant] = []
        self._pending: dict[socket.socket, _TcpPeer] = {}
        self._listener: socket.socket | None = None
        self._selector: selectors.BaseSelector | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._local_seq = 0
        self._write_requests: set[_TcpPeer] = set()
        # Counters of participants that have left, so totals() covers the hub's lifetime.
        self._gone = {"participants": 0, "frames_received": 0, "frames_relayed": 0,
                      "frames_dropped": 0}

    # ------------------------------------------------------------------ lifecycle

    @property
    def port(self) -> int:
        """The TCP port: the actual one once started (useful with ``port=0``)."""
        return self._port

    @property
    def host(self) -> str:
        """The listening host."""
        return self._host

    @property
    def address(self) -> str:
        """``"host:port"``, usable as a MarmSimBus ``channel``."""
        host = f"[{self._host}]" if ":" in self._host else self._host
        return f"{host}:{self._port}"

    @property
    def running(self) -> bool:
        """True between :meth:`start` and :meth:`stop`."""
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> Hub:
        """Bind, listen and start the relay thread. Returns ``self``.

        :raises OSError: the address cannot be bound (e.g. port in use).
        :raises RuntimeError: already started, or started again after :meth:`stop`.
        """
        if self._thread is not None:
            raise RuntimeError("hub already started (a stopped hub cannot restart: make a new one)")
        family = socket.getaddrinfo(self._host, self._port, type=socket.SOCK_STREAM)[0][0]
        listener = socket.socket(family, socket.SOCK_STREAM)
        try:
            # REUSEADDR: a restarted hub must get its port back while old connections
            # sit in TIME_WAIT (Linux still refuses two live listeners on one port).
            listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            listener.bind((self._host, self._port))
            listener.listen(64)
            listener.setblocking(False)
        except OSError:
            listener.close()
            raise
        self._port = listener.getsockname()[1]
        self._listener = listener
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._selector = selectors.DefaultSelector()
        self._selector.register(listener, selectors.EVENT_READ, None)
        self._selector.register(self._wake_r, selectors.EVENT_READ, None)
        self._thread = threading.Thread(target=os_named(self._run, "marmsim-hub"),
                                        name=f"marmsim-hub-{self._port}",
                                        daemon=True)
        self._thread.start()
        LOG.info("marmsim hub listening on %s", self.address)
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop relaying, close every connection and detach local buses. Idempotent."""
        if self._thread is None or self._stopping.is_set():
            return
        self._stopping.set()
        self._wake()
        self._thread.join(timeout)
        with self._lock:
            for part in list(self._participants):
                if isinstance(part, _LocalParticipant):
                    with part.cond:
                        part.detached = True
                        part.cond.notify_all()
                elif isinstance(part, _TcpPeer):
                    part.closed = True
                    self._close_sock(part.sock)
                self._retire(part)
            for sock in self._pending:
                self._close_sock(sock)
            self._pending.clear()
        for own in (self._listener, self._wake_r, self._wake_w):
            if own is not None:
                self._close_sock(own)
        if self._selector is not None:
            self._selector.close()
        LOG.info("marmsim hub on %s stopped", self.address)

    def __enter__(self) -> Hub:
        if self._thread is None:
            self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def stats(self) -> dict[str, PeerStats]:
        """Counters per connected participant, keyed by name (``"127.0.0.1:PORT"`` of the
        peer's socket, or ``"local-N"``)."""
        with self._lock:
            return {p.name: p.stats() for p in self._participants}

    def totals(self) -> dict[str, int]:
        """Counters summed over every participant since start, including departed ones:
        ``participants``, ``frames_received``, ``frames_relayed``, ``frames_dropped``."""
        with self._lock:
            out = dict(self._gone)
            for p in self._participants:
                out["participants"] += 1
                out["frames_received"] += p.frames_received
                out["frames_relayed"] += p.frames_relayed
                out["frames_dropped"] += p.frames_dropped
            return out

    def _retire(self, part: _Participant) -> None:
        """Remove ``part`` from the relay list, keeping its counters (lock held)."""
        try:
            self._participants.remove(part)
        except ValueError:
            return
        gone = self._gone
        gone["participants"] += 1
        gone["frames_received"] += part.frames_received
        gone["frames_relayed"] += part.frames_relayed
        gone["frames_dropped"] += part.frames_dropped

    def local_bus(
        self, receive_own_messages: bool = False, rx_queue_size: int = 65536
    ) -> HubLocalBus:
        """An in-process participant: a ``can.BusABC`` that talks to the hub without TCP.

        :param receive_own_messages: also receive own frames (``is_rx=False``).
        :param rx_queue_size: receive queue bound; the oldest frames are dropped beyond it.
        :raises RuntimeError: the hub is not running.
        """
        if not self.running:
            raise RuntimeError("start the hub before asking for a local bus")
        with self._lock:
            self._local_seq += 1
            part = _LocalParticipant(f"local-{self._local_seq}", receive_own_messages,
                                     rx_queue_size)
            self._participants.append(part)
        return HubLocalBus(self, part)

    # ------------------------------------------------------------------ relay core

    def _fan_out(self, source: _Participant, count: int, body: bytes) -> None:
        """Give one batch to every participant but ``source`` (and to it if it echoes).

        Called with ``self._lock`` held.
        """
        source.frames_received += count
        wire_batch: bytes | None = None
        for part in self._participants:
            echo = part is source
            if echo and not part.receive_own:
                continue
            if isinstance(part, _TcpPeer):
                if echo:
                    data = wire.batch_header(len(body), count, wire.BATCH_FLAG_ECHO) + body
                else:
                    if wire_batch is None:
                        wire_batch = wire.batch_header(len(body), count) + body
                    data = wire_batch
                self._queue_to_peer(part, data, count)
            elif isinstance(part, _LocalParticipant):
                # Decoded per local receiver: Message objects are mutable, sharing them
                # between two consumers would let one corrupt the other's copy.
                part.deliver(wire.decode_batch(body, count, is_rx=not echo,
                                               channel=self.address))

    def _queue_to_peer(self, peer: _TcpPeer, data: bytes, count: int) -> None:
        if peer.closed:
            return
        if not peer.out:
            # Fast path: nothing queued, let the kernel take it right now.
            try:
                sent = peer.sock.send(data)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError as exc:
                self._drop_peer(peer, f"send failed: {exc}")
                return
            peer.frames_relayed += count
            if sent == len(data):
                return
            peer.out.append((data, count))
            peer.out_offset = sent
            peer.out_frames = count
            peer.out_bytes = len(data) - sent
            self._request_write(peer)
            return
        # Slow path: the peer is behind. Accept while under both bounds.
        if (peer.out_frames + count > self._max_frames
                or peer.out_bytes + len(data) > self._max_bytes):
            if peer.frames_dropped == 0:
                LOG.warning("marmsim hub: peer %s is not keeping up, dropping its frames",
                            peer.name)
            peer.frames_dropped += count
            return
        peer.out.append((data, count))
        peer.out_frames += count
        peer.out_bytes += len(data)
        peer.frames_relayed += count

    def _request_write(self, peer: _TcpPeer) -> None:
        if peer.want_write:
            return
        peer.want_write = True
        if threading.current_thread() is self._thread:
            self._set_events(peer)
        else:
            # selectors are not thread-safe: ask the loop thread to register interest.
            self._write_requests.add(peer)
            self._wake()

    def _set_events(self, peer: _TcpPeer) -> None:
        assert self._selector is not None
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if peer.want_write else 0)
        with contextlib.suppress(KeyError, ValueError, OSError):
            self._selector.modify(peer.sock, events, peer)

    def _flush(self, peer: _TcpPeer) -> None:
        """Send as much queued output as the kernel takes (loop thread, lock held)."""
        while peer.out:
            bufs: list[memoryview | bytes] = []
            for i, (data, _count) in enumerate(peer.out):
                if i >= _IOV_MAX:
                    break
                bufs.append(memoryview(data)[peer.out_offset:] if i == 0 else data)
            try:
                sent = peer.sock.sendmsg(bufs)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self._drop_peer(peer, f"send failed: {exc}")
                return
            peer.out_bytes -= sent
            # Retire the batches that went out completely.
            while sent and peer.out:
                data, count = peer.out[0]
                left = len(data) - peer.out_offset
                if sent >= left:
                    sent -= left
                    peer.out.popleft()
                    peer.out_offset = 0
                    peer.out_frames -= count
                else:
                    peer.out_offset += sent
                    sent = 0
            if peer.out:
                # The kernel took less than offered: wait for the next writable event.
                return
        peer.want_write = False
        self._set_events(peer)

    def _drop_peer(self, peer: _TcpPeer, reason: str) -> None:
        """Remove a TCP peer (lock held). The socket is unregistered by the loop."""
        if peer.closed:
            return
        peer.closed = True
        LOG.info("marmsim hub: peer %s left (%s); received %d, relayed %d, dropped %d",
                 peer.name, reason, peer.frames_received, peer.frames_relayed,
                 peer.frames_dropped)
        self._retire(peer)
        peer.out.clear()
        peer.out_frames = peer.out_bytes = 0
        if threading.current_thread() is self._thread:
            self._unregister_and_close(peer.sock)
        else:
            # Only shut the socket down here; the loop notices and closes it.
            with contextlib.suppress(OSError):
                peer.sock.shutdown(socket.SHUT_RDWR)
            self._write_requests.add(peer)
            self._wake()

    def _unregister_and_close(self, sock: socket.socket) -> None:
        if self._selector is not None:
            with contextlib.suppress(KeyError, ValueError, OSError):
                self._selector.unregister(sock)
        self._close_sock(sock)

    @staticmethod
    def _close_sock(sock: socket.socket) -> None:
        with contextlib.suppress(OSError):
            sock.close()

    def _wake(self) -> None:
        if self._wake_w is not None:
            with contextlib.suppress(OSError):
                self._wake_w.send(b"\0")

    # ------------------------------------------------------------------ event loop

    def _run(self) -> None:
        assert self._selector is not None
        selector = self._selector
        try:
            while not self._stopping.is_set():
                events = selector.select(timeout=0.5)
                for key, mask in events:
                    sock = key.fileobj
                    if sock is self._listener:
                        self._accept()
                    elif sock is self._wake_r:
                        self._on_wake()
                    elif isinstance(key.data, _TcpPeer):
                        peer = key.data
                        if peer.closed:
                            # Dropped earlier in this same round (e.g. a failed send).
                            continue
                        if mask & selectors.EVENT_WRITE:
                            with self._lock:
                                if not peer.closed:
                                    self._flush(peer)
                        if mask & selectors.EVENT_READ:
                            self._on_readable(peer)
                self._expire_handshakes()
        except Exception:  # pragma: no cover - a bug; log it rather than die silently
            LOG.exception("marmsim hub loop crashed")
            raise

    def _on_wake(self) -> None:
        assert self._wake_r is not None
        with contextlib.suppress(BlockingIOError, InterruptedError):
            while self._wake_r.recv(4096):
                pass
        with self._lock:
            requests, self._write_requests = self._write_requests, set()
            for peer in requests:
                if peer.closed:
                    self._unregister_and_close(peer.sock)
                else:
                    self._set_events(peer)

    def _accept(self) -> None:
        assert self._listener is not None and self._selector is not None
        while True:
            try:
                sock, addr = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                LOG.warning("marmsim hub: accept failed: %s", exc)
                return
            sock.setblocking(False)
            # Latency over throughput: never let Nagle hold back a small batch.
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if self._sndbuf is not None:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self._sndbuf)
            name = f"{addr[0]}:{addr[1]}" if sock.family == socket.AF_INET \
                else f"[{addr[0]}]:{addr[1]}"
            peer = _TcpPeer(sock, name)
            with self._lock:
                self._pending[sock] = peer
            self._selector.register(sock, selectors.EVENT_READ, peer)

    def _expire_handshakes(self) -> None:
        if not self._pending:
            return
        now = time.monotonic()
        with self._lock:
            for sock, peer in list(self._pending.items()):
                if now > peer.deadline:
                    LOG.warning("marmsim hub: %s sent no handshake in %.0f s, closing",
                                peer.name, HANDSHAKE_TIMEOUT_S)
                    del self._pending[sock]
                    self._unregister_and_close(sock)

    def _on_readable(self, peer: _TcpPeer) -> None:
        try:
            chunk = peer.sock.recv(_RECV_SIZE)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._leave(peer, f"recv failed: {exc}")
            return
        if not chunk:
            self._leave(peer, "connection closed")
            return
        if not peer.handshaken:
            chunk = self._handshake(peer, chunk)
            if not chunk:
                return
        try:
            batches = peer.splitter.feed(chunk)
            if self._validate:
                for batch in batches:
                    wire.validate_body(batch.body, batch.frame_count)
        except wire.WireError as exc:
            # A broken stream cannot be resynchronised: drop this peer, keep the bus.
            LOG.warning("marmsim hub: protocol error from %s: %s", peer.name, exc)
            self._leave(peer, f"protocol error: {exc}")
            return
        if not batches:
            return
        with self._lock:
            if peer.closed:
                return
            for batch in batches:
                self._fan_out(peer, batch.frame_count, batch.body)

    def _leave(self, peer: _TcpPeer, reason: str) -> None:
        with self._lock:
            self._pending.pop(peer.sock, None)
            if peer.closed:
                self._unregister_and_close(peer.sock)
            else:
                self._drop_peer(peer, reason)

    def _handshake(self, peer: _TcpPeer, chunk: bytes) -> bytes:
        """Consume the HELLO from ``chunk``; return what follows it (maybe frames)."""
        size = wire.HANDSHAKE.size
        data = peer.hello_buf + chunk
        if len(data) < size:
            peer.hello_buf = data
            return b""
        hello_bytes, rest = data[:size], data[size:]
        peer.hello_buf = b""
        try:
            hello = wire.unpack_hello(hello_bytes)
        except wire.WireError as exc:
            LOG.warning("marmsim hub: bad handshake from %s: %s", peer.name, exc)
            self._refuse(peer, wire.STATUS_BAD_HELLO)
            return b""
        if hello.version != wire.PROTOCOL_VERSION:
            LOG.warning("marmsim hub: %s speaks protocol version %d, hub speaks %d; refused",
                        peer.name, hello.version, wire.PROTOCOL_VERSION)
            self._refuse(peer, wire.STATUS_VERSION_MISMATCH)
            return b""
        peer.receive_own = hello.receive_own_messages
        with self._lock:
            self._pending.pop(peer.sock, None)
            try:
                # 8 bytes into an empty socket buffer: never short.
                peer.sock.send(wire.pack_welcome(wire.STATUS_OK))
            except OSError as exc:
                self._unregister_and_close(peer.sock)
                LOG.info("marmsim hub: %s vanished during handshake: %s", peer.name, exc)
                return b""
            peer.handshaken = True
            # Joined only after WELCOME went out, under the lock: every batch relayed
            # from now on reaches it, none before.
            self._participants.append(peer)
        LOG.info("marmsim hub: %s joined (receive_own_messages=%s)", peer.name,
                 peer.receive_own)
        return rest

    def _refuse(self, peer: _TcpPeer, status: int) -> None:
        with self._lock:
            self._pending.pop(peer.sock, None)
            with contextlib.suppress(OSError):
                peer.sock.send(wire.pack_welcome(status))
            self._unregister_and_close(peer.sock)

    # ------------------------------------------------------------------ local buses

    def _local_send(self, part: _LocalParticipant, msgs: Sequence[can.Message]) -> None:
        now = time.time()
        for start in range(0, len(msgs), wire.MAX_BATCH_FRAMES):
            chunk = msgs[start:start + wire.MAX_BATCH_FRAMES]
            body = wire.encode_body(chunk, timestamp=now)
            with self._lock:
                if part.detached or self._stopping.is_set():
                    raise can.CanOperationError(
                        f"marmsim hub {self.address} is stopped; the local bus is detached")
                self._fan_out(part, len(chunk), body)

    def _local_leave(self, part: _LocalParticipant) -> None:
        with self._lock:
            self._retire(part)
            with part.cond:
                part.detached = True
                part.cond.notify_all()


class HubLocalBus(can.BusABC):
    """An in-process hub participant (see :meth:`Hub.local_bus`). Always CAN FD capable.

    ``send`` fans the frame out in the caller's thread; it never blocks on a slow peer.
    """

    def __init__(self, hub: Hub, part: _LocalParticipant, **kwargs: Any) -> None:
        self._hub = hub
        self._part = part
        self.channel_info = f"marmsim hub {hub.address} (in-process, {part.name})"
        self._can_protocol = CanProtocol.CAN_FD
        self.channel = hub.address
        super().__init__(channel=hub.address, **kwargs)

    @property
    def name(self) -> str:
        """This participant's name in :meth:`Hub.stats`."""
        return self._part.name

    @property
    def rx_dropped(self) -> int:
        """Frames dropped because the receive queue was full."""
        return self._part.frames_dropped

    @property
    def pending(self) -> int:
        """Frames received and not read yet."""
        return self._part.queued_frames()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Put ``msg`` on the bus, stamped with ``time.time()``.

        :raises ValueError: the frame is invalid (:class:`wire.WireError`).
        :raises can.CanOperationError: the hub is stopped or this bus is shut down.
        """
        if self._is_shutdown:
            raise can.CanOperationError("marmsim local bus is shut down")
        self._hub._local_send(self._part, (msg,))

    def send_batch(self, msgs: Sequence[can.Message], timeout: float | None = None) -> None:
        """Put several frames on the bus as one batch (one relay per peer).

        :raises ValueError: a frame is invalid; nothing is sent.
        :raises can.CanOperationError: the hub is stopped or this bus is shut down.
        """
        if self._is_shutdown:
            raise can.CanOperationError("marmsim local bus is shut down")
        if msgs:
            self._hub._local_send(self._part, msgs)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        part = self._part
        rx = part.rx
        try:
            return rx.popleft(), False
        except IndexError:
            pass
        deadline = None if timeout is None else time.monotonic() + timeout
        with part.cond:
            while not rx:
                if part.detached:
                    # Raise rather than return None: BusABC.recv(timeout=None) would
                    # otherwise spin forever on a bus that can never deliver again.
                    if self._is_shutdown:
                        raise can.CanOperationError("marmsim local bus is shut down")
                    raise can.CanOperationError(
                        f"marmsim hub {self._hub.address} stopped; the local bus is detached")
                if deadline is None:
                    part.cond.wait()
                else:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        return None, False
                    part.cond.wait(remaining)
            return rx.popleft(), False

    def flush_tx_buffer(self) -> None:
        """Nothing to flush: sends are relayed synchronously."""

    def shutdown(self) -> None:
        """Leave the hub. Idempotent."""
        if self._is_shutdown:
            return
        super().shutdown()
        self._hub._local_leave(self._part)

    @staticmethod
    def _detect_available_configs() -> list[Any]:
        return []
