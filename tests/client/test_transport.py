"""The client's UDP socket: a buffer for a paused receive thread, and the kernel's count
of what it dropped when even that was not enough (Linux's /proc/net/udp)."""

from __future__ import annotations

import socket
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from marmctl.client.transport import RCVBUF_BYTES, UdpTransport


@pytest.fixture
def peer() -> Iterator[socket.socket]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    try:
        yield sock
    finally:
        sock.close()


@pytest.fixture
def transport(peer: socket.socket) -> Iterator[UdpTransport]:
    link = UdpTransport(*peer.getsockname())
    link.open()
    try:
        yield link
    finally:
        link.close()


def _rmem_max() -> int:
    return int(Path("/proc/sys/net/core/rmem_max").read_text())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux socket figures")
def test_the_receive_buffer_is_what_was_asked_for_up_to_the_kernels_cap(
        transport: UdpTransport) -> None:
    granted = transport.receive_buffer_bytes
    assert granted is not None
    # Linux grants twice the request (its bookkeeping), capped at twice rmem_max
    assert granted == 2 * min(RCVBUF_BYTES, _rmem_max())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc/net/udp")
def test_kernel_drops_count_what_a_full_buffer_lost(transport: UdpTransport,
                                                    peer: socket.socket) -> None:
    assert transport.kernel_drops() == 0
    # the client's address, as the server sees it: send without the client reading
    transport.send(b"hello")
    _, client_address = peer.recvfrom(64)
    granted = transport.receive_buffer_bytes
    assert granted is not None
    payload = b"x" * 60_000
    sent = 2 * granted // len(payload) + 10  # more than the buffer can hold
    for _ in range(sent):
        peer.sendto(payload, client_address)
    drops = transport.kernel_drops()
    assert drops is not None and 0 < drops < sent
    received = len(transport.receive(0.5))
    while True:
        batch = transport.receive(0.0)
        if not batch:
            break
        received += len(batch)
    assert received + drops == sent
