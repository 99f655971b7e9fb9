"""A UDP fault-injection proxy between MARM clients and a server (the I/O shell).

::

    client ──► listen socket ─[up ChaosLink]─► per-client upstream socket ──► server
    client ◄── listen socket ◄─[down ChaosLink]─ per-client upstream socket ◄── server

Each client address gets its own upstream socket (as a NAT would), so the server sees one
peer per client and its replies and streams find their way back. Two threads: the
*receiver* waits on every socket, asks the direction's :class:`~marmctl.chaos.link.ChaosLink`
for each datagram's fate and queues the copies (or sends at once when nothing is
queued and no delay applies); the *scheduler* sends queued copies when they are due. All
decisions are in the sans-IO link (seeded, fake-clock tested); this module only moves
bytes. Sending errors (the server's port closed: ICMP port unreachable) are counted,
never raised.
"""

from __future__ import annotations

import contextlib
import selectors
import socket
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from types import TracebackType
from typing import Literal

from marmctl.chaos.link import ChaosLink, ChaosProfile, profile_named

__all__ = ["ChaosProxy", "Direction"]

Direction = Literal["up", "down", "both"]
Address = tuple[str, int]
_MAX_DATAGRAM = 65535
#: each socket's receive buffer: room for bursts while the proxy's thread is held up
#: (the default 208 KiB holds ~270 small datagrams: a 15 ms hold-up of a paced 20
#: datagrams/ms lost 48 of 2000 before the proxy saw them; the kernel caps it at
#: net.core.rmem_max)
_RCVBUF_BYTES = 4 << 20


@dataclass
class _ShellCounters:
    sent: int = 0  #: copies actually transmitted
    send_errors: int = 0
    discarded: int = 0  #: copies still queued when the proxy stopped


@dataclass(frozen=True)
class _Out:
    sock: socket.socket
    data: bytes
    addr: Address | None  #: None: the socket is connected (upstream)


def _datagram_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF_BYTES)
    return sock


class ChaosProxy:
    """A UDP proxy that loses, delays, jitters, duplicates and reorders datagrams.

    :param upstream: the server's address.
    :param profile: a :class:`ChaosProfile` or a profile name (``clean``, ``lossy5``,
        ``loss20``, ``bursty``, ``wan``) for the client → server direction.
    :param listen: where clients send to (port 0: any free port; see :attr:`address`).
    :param profile_down: the server → client direction (default: the same as ``profile``).
    :param seed: seeds both directions (``2 * seed`` up, ``2 * seed + 1`` down).
    :param max_clients: client addresses remembered (least recently active forgotten).
    :raises KeyError: an unknown profile name.
    :raises OSError: the upstream host cannot be resolved, or the listen address cannot
        be bound (the message names the address).
    """

    def __init__(self, upstream: Address, profile: ChaosProfile | str = "clean", *,
                 listen: Address = ("127.0.0.1", 0),
                 profile_down: ChaosProfile | str | None = None, seed: int = 0,
                 max_clients: int = 64) -> None:
        up = profile_named(profile) if isinstance(profile, str) else profile
        down = up if profile_down is None else (
            profile_named(profile_down) if isinstance(profile_down, str) else profile_down)
        try:
            self.upstream = (socket.gethostbyname(upstream[0]), int(upstream[1]))
        except OSError as exc:
            raise OSError(exc.errno, f"cannot resolve the upstream host {upstream[0]!r} "
                                     f"(of {upstream[0]}:{upstream[1]}): "
                                     f"{exc.strerror or exc}") from exc
        self.seed = seed
        self.max_clients = max(1, max_clients)
        self._links: dict[str, ChaosLink[_Out]] = {
            "up": ChaosLink(up, seed * 2), "down": ChaosLink(down, seed * 2 + 1)}
        self._shell = {"up": _ShellCounters(), "down": _ShellCounters()}
        self._lock = threading.Lock()
        self._wake_cv = threading.Condition(self._lock)
        self._listen = _datagram_socket()
        try:
            self._listen.bind(listen)
        except OSError as exc:
            self._listen.close()
            raise OSError(exc.errno, f"cannot listen on {listen[0]}:{listen[1]}: "
                                     f"{exc.strerror or exc}") from exc
        self._listen.setblocking(False)
        self._clients: OrderedDict[Address, socket.socket] = OrderedDict()
        self._by_sock: dict[socket.socket, Address] = {}
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._listen, selectors.EVENT_READ)
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._sel.register(self._wake_r, selectors.EVENT_READ)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._unknown_down = 0

    # -- properties and control --------------------------------------------------------

    @property
    def address(self) -> Address:
        """The address clients send to."""
        host, port = self._listen.getsockname()[:2]
        return host, port

    @property
    def clients(self) -> tuple[Address, ...]:
        """The client addresses currently remembered."""
        with self._lock:
            return tuple(self._clients)

    def profile(self, direction: Literal["up", "down"] = "up") -> ChaosProfile:
        """The profile of one direction."""
        return self._links[direction].profile

    def set_profile(self, profile: ChaosProfile | str, direction: Direction = "both") -> None:
        """Change the profile of one or both directions (takes effect at once).

        :raises KeyError: an unknown profile name.
        """
        p = profile_named(profile) if isinstance(profile, str) else profile
        with self._lock:
            for d in self._directions(direction):
                self._links[d].profile = p

    def outage(self, duration_s: float, direction: Direction = "both") -> None:
        """Drop everything for ``duration_s`` from now (a cable pulled and plugged back).

        :raises ValueError: a negative duration.
        """
        now = time.monotonic()
        with self._lock:
            for d in self._directions(direction):
                self._links[d].outage(now, duration_s)

    def counters(self) -> dict[str, object]:
        """Per direction: the link's decisions and what was sent; plus the clients."""
        with self._lock:
            out: dict[str, object] = {
                d: {**self._links[d].counters.as_dict(), **vars(self._shell[d]),
                    "queued": len(self._links[d])}
                for d in ("up", "down")}
            out["clients"] = len(self._clients)
            out["unknown_down"] = self._unknown_down
        return out

    @staticmethod
    def _directions(direction: Direction) -> tuple[str, ...]:
        if direction not in ("up", "down", "both"):
            raise ValueError(f"direction must be up, down or both, got {direction!r}")
        return ("up", "down") if direction == "both" else (direction,)

    # -- lifecycle ------------------------------------------------------------------------

    def start(self) -> ChaosProxy:
        """Start the receiver and scheduler threads (idempotent); returns ``self``."""
        if self._threads:
            return self
        self._threads = [
            threading.Thread(target=self._receive_loop, name="chaos-rx", daemon=True),
            threading.Thread(target=self._schedule_loop, name="chaos-tx", daemon=True)]
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        """Stop the threads, discard what is still queued and close every socket."""
        self._stop.set()
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")
        with self._lock:
            self._wake_cv.notify_all()
        for t in self._threads:
            t.join(timeout=2.0)
        with self._lock:
            for d in ("up", "down"):
                self._shell[d].discarded += self._links[d].clear()
            socks = [self._listen, self._wake_r, self._wake_w, *self._clients.values()]
            self._clients.clear()
            self._by_sock.clear()
        with contextlib.suppress(Exception):
            self._sel.close()
        for s in socks:
            with contextlib.suppress(OSError):
                s.close()

    def __enter__(self) -> ChaosProxy:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    # -- the receiver -------------------------------------------------------------------

    def _upstream_for(self, client: Address) -> socket.socket:
        """The upstream socket of a client (created on first sight). Holds the lock."""
        sock = self._clients.get(client)
        if sock is not None:
            self._clients.move_to_end(client)
            return sock
        sock = _datagram_socket()
        sock.bind((self._listen.getsockname()[0], 0))
        sock.connect(self.upstream)
        sock.setblocking(False)
        self._clients[client] = sock
        self._by_sock[sock] = client
        self._sel.register(sock, selectors.EVENT_READ)
        while len(self._clients) > self.max_clients:
            _, old = self._clients.popitem(last=False)
            del self._by_sock[old]
            with contextlib.suppress(Exception):
                self._sel.unregister(old)
            old.close()
        return sock

    def _receive_loop(self) -> None:
        while not self._stop.is_set():
            try:
                ready = self._sel.select(timeout=0.5)
            except (OSError, ValueError):
                if self._stop.is_set():
                    return
                continue
            for key, _ in ready:
                sock = key.fileobj
                assert isinstance(sock, socket.socket)
                if sock is self._wake_r:
                    return
                self._drain(sock)

    def _drain(self, sock: socket.socket) -> None:
        for _ in range(256):  # bounded: let the other sockets have their turn
            try:
                data, addr = sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ICMP port unreachable on a connected socket, closed socket
                if sock is not self._listen:
                    with self._lock:
                        self._shell["up"].send_errors += 1
                return
            now = time.monotonic()
            with self._lock:
                if sock is self._listen:
                    direction = "up"
                    out = _Out(self._upstream_for((addr[0], addr[1])), data, None)
                else:
                    client = self._by_sock.get(sock)
                    if client is None:
                        self._unknown_down += 1
                        continue
                    direction = "down"
                    out = _Out(self._listen, data, client)
                link = self._links[direction]
                was_idle = link.next_due() is None
                fate = link.submit(out, now)
                if fate.dropped:
                    continue
                if was_idle and fate.deliver_at <= now:  # nothing to overtake: send now
                    due = link.pop_due(now)
                else:
                    due = []
                    self._wake_cv.notify()
            for item in due:
                self._send(direction, item)

    # -- the scheduler --------------------------------------------------------------------

    def _schedule_loop(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                now = time.monotonic()
                due = [(d, item) for d in ("up", "down")
                       for item in self._links[d].pop_due(now)]
                if not due:
                    nexts = [t for t in (self._links[d].next_due() for d in ("up", "down"))
                             if t is not None]
                    wait = min(nexts) - now if nexts else 0.5
                    self._wake_cv.wait(timeout=max(0.0, min(wait, 0.5)))
                    continue
            for d, item in due:
                self._send(d, item)

    def _send(self, direction: str, item: _Out) -> None:
        try:
            if item.addr is None:
                item.sock.send(item.data)
            else:
                item.sock.sendto(item.data, item.addr)
        except OSError:
            with self._lock:
                self._shell[direction].send_errors += 1
            return
        with self._lock:
            self._shell[direction].sent += 1
