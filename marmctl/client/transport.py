"""The client's UDP link: one socket connected to the server, and a wake-up pair.

Sends never wait (a full buffer or an ICMP error is counted, the session retries
commands; a lost reference stays lost). :meth:`UdpTransport.receive` waits until a
datagram comes, :meth:`UdpTransport.wake` is called (a command changed the session's next
deadline) or the time is up, then reads what the socket holds, up to a batch.

The receive buffer is asked for :data:`RCVBUF_BYTES`: at 500 Hz the server sends four
telemetry datagrams a cycle, and the kernel's default buffer (208 KiB) holds only about
25 ms of them, so a client thread paused that long by its own machine (another process,
the interpreter lock) lost telemetry the kernel had already received.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import selectors
import socket
import time
from pathlib import Path

__all__ = ["UdpTransport"]

log = logging.getLogger("marmctl.client")

_RECV_BATCH = 64  #: datagrams read per wake-up before the timers run
_RECV_SIZE = 65536
#: receive buffer asked for (the kernel caps it at net.core.rmem_max): about a second of
#: the full MARM's 500 Hz telemetry
RCVBUF_BYTES = 4 << 20


class UdpTransport:
    """A UDP socket connected to ``(host, port)``; :meth:`open` creates it."""

    def __init__(self, host: str, port: int) -> None:
        self.host = host
        self.port = port
        self._sock: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._selector: selectors.BaseSelector | None = None
        #: datagrams that could not be sent (full buffer, ICMP refused)
        self.send_errors = 0
        #: ``time.monotonic()`` of the last send (the keep-alive's clock)
        self.last_tx = -math.inf

    @property
    def is_open(self) -> bool:
        return self._sock is not None

    def open(self) -> None:
        """Create the socket and the wake-up pair (nothing if already open).

        :raises OSError: the host cannot be resolved or the socket not connected.
        """
        if self._sock is not None:
            return
        infos = socket.getaddrinfo(self.host, self.port, type=socket.SOCK_DGRAM)
        family, kind, proto, _, addr = infos[0]
        sock = socket.socket(family, kind, proto)
        try:
            with contextlib.suppress(OSError):  # the kernel's default, then
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
            sock.connect(addr)
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._sock = sock

    def close(self) -> None:
        """Close the sockets (the receiving thread must have stopped)."""
        if self._selector is not None:
            self._selector.close()
            self._selector = None
        for s in (self._sock, self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        self._sock = self._wake_r = self._wake_w = None

    @property
    def receive_buffer_bytes(self) -> int | None:
        """The receive buffer the kernel granted (it doubles what was asked for, up to
        twice net.core.rmem_max); None when closed."""
        sock = self._sock
        if sock is None:
            return None
        return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))

    def kernel_drops(self) -> int | None:
        """Datagrams the kernel dropped for this socket because its receive buffer was
        full (the ``drops`` column of /proc/net/udp, Linux); None when it cannot say."""
        sock = self._sock
        if sock is None:
            return None
        inode = str(os.fstat(sock.fileno()).st_ino)
        for table in ("/proc/net/udp", "/proc/net/udp6"):
            try:
                lines = Path(table).read_text().splitlines()[1:]
            except OSError:
                continue
            for line in lines:
                fields = line.split()
                if len(fields) >= 13 and fields[9] == inode:
                    return int(fields[-1])
        return None

    def send(self, data: bytes) -> None:
        """Send one datagram now; a failure is counted (:attr:`send_errors`)."""
        sock = self._sock
        if sock is None:
            self.send_errors += 1
            return
        self.last_tx = time.monotonic()
        try:
            sock.send(data)
        except OSError as exc:  # full buffer, ICMP port unreachable, ...
            self.send_errors += 1
            log.debug("send failed: %s", exc)

    def wake(self) -> None:
        """End a :meth:`receive` that is waiting."""
        w = self._wake_w
        if w is None:
            return
        with contextlib.suppress(OSError):  # full (already awake) or closed
            w.send(b"\0")

    def receive(self, wait_s: float) -> list[bytes]:
        """Wait up to ``wait_s`` for datagrams (or a :meth:`wake`); return those read."""
        sock, wake_r = self._sock, self._wake_r
        assert sock is not None and wake_r is not None, "open() first"
        if self._selector is None:
            self._selector = selectors.DefaultSelector()
            self._selector.register(sock, selectors.EVENT_READ)
            self._selector.register(wake_r, selectors.EVENT_READ)
        datagrams: list[bytes] = []
        for key, _ in self._selector.select(wait_s):
            if key.fileobj is wake_r:
                try:
                    while wake_r.recv(256):
                        pass
                except OSError:
                    pass
                continue
            for _ in range(_RECV_BATCH):
                try:
                    datagrams.append(sock.recv(_RECV_SIZE))
                except (BlockingIOError, InterruptedError):
                    break
                except ConnectionRefusedError:  # ICMP: nobody at the server port
                    continue
        return datagrams
