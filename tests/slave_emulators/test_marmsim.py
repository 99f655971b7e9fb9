"""Tests of the marmsim python-can interface: wire format, hub, bus, cross-process use."""

from __future__ import annotations

import contextlib
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest

from slave_emulators.marmsim import DEFAULT_PORT, Hub, MarmSimBus, wire
from slave_emulators.marmsim import hub as hub_module
from slave_emulators.marmsim.bus import parse_channel

REPO = Path(__file__).resolve().parents[2]


# ---------------------------------------------------------------------- helpers


def default_sigint() -> None:
    """In a child before exec: SIGINT back to its default. A test run started in the
    background by a shell without job control ignores SIGINT, and children inherit that."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def msg(
    arbitration_id: int,
    data: bytes = b"",
    *,
    ext: bool = False,
    fd: bool = False,
    **kwargs: object,
) -> can.Message:
    return can.Message(
        arbitration_id=arbitration_id,
        is_extended_id=ext,
        is_fd=fd,
        data=data,
        **kwargs,  # type: ignore[arg-type]
    )


def recv_n(bus: can.BusABC, n: int, timeout: float = 5.0) -> list[can.Message]:
    """Receive up to ``n`` messages, giving up after ``timeout`` seconds in total."""
    out: list[can.Message] = []
    deadline = time.monotonic() + timeout
    while len(out) < n:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            break
        m = bus.recv(remaining)
        if m is not None:
            out.append(m)
    return out


def assert_quiet(bus: can.BusABC, wait: float = 0.1) -> None:
    extra = bus.recv(wait)
    assert extra is None, f"unexpected frame {extra}"


def wait_for(predicate: object, timeout: float = 5.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():  # type: ignore[operator]
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def same_frame(a: can.Message, b: can.Message) -> bool:
    return (
        a.arbitration_id == b.arbitration_id
        and a.is_extended_id == b.is_extended_id
        and a.is_remote_frame == b.is_remote_frame
        and a.is_error_frame == b.is_error_frame
        and a.is_fd == b.is_fd
        and a.bitrate_switch == b.bitrate_switch
        and a.error_state_indicator == b.error_state_indicator
        and a.dlc == b.dlc
        and bytes(a.data) == bytes(b.data)
    )


@pytest.fixture
def hub() -> Iterator[Hub]:
    with Hub() as h:
        yield h


@contextlib.contextmanager
def buses(*configs: dict[str, Any]) -> Iterator[list[can.BusABC]]:
    opened: list[can.BusABC] = []
    try:
        for cfg in configs:
            opened.append(can.Bus(interface="marmsim", **cfg))
        yield opened
    finally:
        for b in opened:
            b.shutdown()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def hub_process(port: int = 0) -> Iterator[tuple[subprocess.Popen[str], int]]:
    """Run ``python -m slave_emulators.marmsim`` and yield (process, actual port)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "slave_emulators.marmsim", "--port", str(port)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=default_sigint,  # stopped with Ctrl-C below
    )
    try:
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], 15.0)
        assert ready, "hub subprocess did not start"
        line = proc.stdout.readline()
        assert "listening on" in line, line
        yield proc, int(line.rsplit(":", 1)[1])
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()


def raw_join(address: tuple[str, int], *, version: int = wire.PROTOCOL_VERSION,
             rcvbuf: int | None = None) -> tuple[socket.socket, wire.Welcome]:
    sock = socket.socket()
    if rcvbuf is not None:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.settimeout(5)
    sock.connect(address)
    sock.sendall(wire.pack_hello(receive_own_messages=False, version=version))
    reply = b""
    while len(reply) < wire.HANDSHAKE.size:
        part = sock.recv(wire.HANDSHAKE.size - len(reply))
        assert part, "hub closed during handshake"
        reply += part
    return sock, wire.unpack_welcome(reply)


# ---------------------------------------------------------------------- wire format

SAMPLES = [
    msg(0x123, b"\x01\x02\x03", timestamp=1.5),
    msg(0x7FF, b""),
    msg(0x1ABCDEF0, bytes(range(8)), ext=True),
    msg(0x0, b"", ext=True),
    can.Message(arbitration_id=0x321, is_extended_id=False, is_remote_frame=True, dlc=3),
    can.Message(arbitration_id=0x1F, is_extended_id=True, is_remote_frame=True, dlc=8),
    can.Message(arbitration_id=0x00000004, is_extended_id=True, is_error_frame=True,
                data=bytes(8)),
    msg(0x181, bytes(range(64)), fd=True, bitrate_switch=True),
    msg(0x1FFFFFFF, bytes(range(48)), ext=True, fd=True, error_state_indicator=True),
    msg(0x200, b"", fd=True),
    msg(0x201, b"\xaa" * 8, fd=True, bitrate_switch=True, error_state_indicator=True),
]


@pytest.mark.timeout(30)
def test_wire_round_trip_preserves_every_field() -> None:
    blob = wire.encode(SAMPLES)
    out = wire.StreamDecoder(channel="x").feed(blob)
    assert len(out) == len(SAMPLES)
    for sent, got in zip(SAMPLES, out, strict=True):
        assert same_frame(sent, got), (sent, got)
        assert got.timestamp == sent.timestamp
        assert got.is_rx and got.channel == "x"
        # what the constructor would have built: mutable data, the DLC of the frame
        assert type(got.data) is bytearray and got.dlc == sent.dlc
    assert out[4].is_remote_frame and out[4].dlc == 3 and out[4].data == b""


@pytest.mark.timeout(30)
def test_wire_timestamp_override_and_fd_padding() -> None:
    frames = [msg(0x10 + n, bytes([n]) * n, fd=True) for n in range(65)]
    out = wire.StreamDecoder().feed(wire.encode(frames, timestamp=42.25))
    for n, got in enumerate(out):
        assert got.timestamp == 42.25
        assert got.dlc == len(got.data) == wire.padded_length(n)
        assert got.dlc in wire.FD_LENGTHS
        assert bytes(got.data[:n]) == bytes([n]) * n
        assert bytes(got.data[n:]) == bytes(got.dlc - n)  # zero padding
    assert [wire.padded_length(n) for n in (0, 8, 9, 12, 13, 33, 49, 64)] == [
        0, 8, 12, 12, 16, 48, 64, 64]


@pytest.mark.timeout(30)
def test_wire_chunked_decoding_at_every_split_point() -> None:
    # Three batches: the split points cover batch headers, frame headers and data.
    blob = wire.encode(SAMPLES[:4]) + wire.encode(SAMPLES[4:8]) + wire.encode(SAMPLES[8:])
    expected = wire.StreamDecoder().feed(blob)
    assert len(expected) == len(SAMPLES)
    for cut in range(len(blob) + 1):
        dec = wire.StreamDecoder()
        got = dec.feed(blob[:cut]) + dec.feed(blob[cut:])
        assert len(got) == len(expected), cut
        assert all(same_frame(a, b) for a, b in zip(got, expected, strict=True)), cut
    dec = wire.StreamDecoder()
    one_by_one = [m for i in range(len(blob)) for m in dec.feed(blob[i : i + 1])]
    assert all(same_frame(a, b) for a, b in zip(one_by_one, expected, strict=True))
    assert len(one_by_one) == len(expected)


@pytest.mark.timeout(30)
def test_wire_splits_long_lists_into_batches() -> None:
    n = wire.MAX_BATCH_FRAMES + 10
    frames = [msg(i & 0x7FF, struct.pack("<I", i), timestamp=float(i)) for i in range(n)]
    blob = wire.encode(frames)
    batches = wire.BatchSplitter().feed(blob)
    assert [b.frame_count for b in batches] == [wire.MAX_BATCH_FRAMES, 10]
    out = wire.StreamDecoder().feed(blob)
    assert [struct.unpack("<I", m.data)[0] for m in out] == list(range(n))
    assert wire.encode([]) == b""


@pytest.mark.parametrize(
    ("bad", "words"),
    [
        (msg(0x100, bytes(9)), "max 8"),
        (msg(0x100, bytes(65), fd=True), "max 64"),
        (msg(0x800, b""), "out of range"),
        (msg(0x20000000, b"", ext=True), "out of range"),
        (can.Message(arbitration_id=1, is_extended_id=False, is_fd=True,
                     is_remote_frame=True, check=False), "remote"),
        (msg(0x100, b"", bitrate_switch=True), "is_fd"),
        (can.Message(arbitration_id=1, is_extended_id=False, is_remote_frame=True, dlc=9,
                     check=False), "DLC"),
    ],
)
@pytest.mark.timeout(30)
def test_wire_rejects_invalid_frames_with_a_clear_value_error(
    bad: can.Message, words: str
) -> None:
    with pytest.raises(ValueError, match=words):
        wire.encode([msg(0x1, b"ok"), bad])


def _frame(flags: int, length: int, data: bytes, arbitration_id: int = 0x10) -> bytes:
    return wire.FRAME.pack(0.0, arbitration_id, flags, length) + data


@pytest.mark.parametrize(
    ("blob", "words"),
    [
        (wire.batch_header(0, 0), "frames"),
        (wire.batch_header(10, 1) + bytes(10), "cannot hold"),
        (wire.BATCH.pack(14, 1, 0x80, 0) + _frame(0, 0, b""), "reserved"),
        (wire.batch_header(14, 1) + _frame(0x40, 0, b""), "reserved flag"),
        (wire.batch_header(23, 1) + _frame(0, 9, bytes(9)), "classic"),
        (wire.batch_header(24, 1) + _frame(0x08, 10, bytes(10)), "FD length"),
        (wire.batch_header(14, 1) + _frame(0x0A, 0, b""), "remote"),
        (wire.batch_header(14, 1) + _frame(0, 0, b"", 0x800), "out of range"),
        (wire.batch_header(28, 2) + _frame(0, 6, bytes(6)) + bytes(8), "truncated"),
        (wire.batch_header(18, 1) + _frame(0, 2, bytes(4)), "after"),
    ],
)
@pytest.mark.timeout(30)
def test_wire_decoder_rejects_malformed_streams(blob: bytes, words: str) -> None:
    with pytest.raises(wire.WireError, match=words):
        wire.StreamDecoder().feed(blob)


@pytest.mark.timeout(30)
def test_wire_handshake_round_trip_and_errors() -> None:
    hello = wire.unpack_hello(wire.pack_hello(receive_own_messages=True, fd=False))
    assert hello == wire.Hello(wire.PROTOCOL_VERSION, True, False)
    assert wire.unpack_welcome(wire.pack_welcome(wire.STATUS_OK)).status_text == "ok"
    with pytest.raises(wire.WireError, match="magic"):
        wire.unpack_hello(b"HTTP/1.1")
    with pytest.raises(wire.WireError, match="not a marmsim hub"):
        wire.unpack_welcome(b"SSH-2.0-")


@pytest.mark.timeout(30)
def test_parse_channel_forms() -> None:
    assert parse_channel("127.0.0.1:1234") == ("127.0.0.1", 1234)
    assert parse_channel(None) == ("127.0.0.1", DEFAULT_PORT)
    assert parse_channel("localhost") == ("localhost", DEFAULT_PORT)
    assert parse_channel(":5000") == ("127.0.0.1", 5000)
    assert parse_channel(5000) == ("127.0.0.1", 5000)
    assert parse_channel("[::1]:7") == ("::1", 7)
    for bad in ("host:port", "1:2:3", "h:0", "h:70000"):
        with pytest.raises(ValueError, match="channel"):
            parse_channel(bad)


# ---------------------------------------------------------------------- hub + bus


@pytest.mark.timeout(30)
def test_entry_point_resolves_marmsim(hub: Hub) -> None:
    with can.Bus(interface="marmsim", channel=hub.address, fd=True) as bus:
        assert isinstance(bus, MarmSimBus)
        assert bus.protocol == can.CanProtocol.CAN_FD
        assert "marmsim" in bus.channel_info
        assert MarmSimBus._detect_available_configs() == []


@pytest.mark.timeout(30)
def test_hub_relays_between_three_tcp_participants_and_the_local_bus(hub: Hub) -> None:
    cfg = {"channel": hub.address, "fd": True}
    with buses(cfg, cfg, cfg) as tcp:
        local = hub.local_bus()
        everyone: list[can.BusABC] = [*tcp, local]
        try:
            for i, bus in enumerate(everyone):
                bus.send(msg(0x100 + i, bytes([i]) * 64, fd=True))
            for i, bus in enumerate(everyone):
                got = recv_n(bus, 3, timeout=5)
                ids = sorted(m.arbitration_id for m in got)
                assert ids == [0x100 + j for j in range(4) if j != i]
                assert all(m.is_rx and m.is_fd and len(m.data) == 64 for m in got)
                assert_quiet(bus)
            stats = hub.stats()
            assert len(stats) == 4
            assert all(s.frames_received == 1 and s.frames_relayed == 3 for s in stats.values())
            assert all(s.frames_dropped == 0 for s in stats.values())
        finally:
            local.shutdown()
    wait_for(lambda: not hub.stats(), what="peers to leave the hub")


@pytest.mark.timeout(30)
def test_receive_own_messages_tcp_and_local(hub: Hub) -> None:
    with buses({"channel": hub.address, "fd": True, "receive_own_messages": True},
               {"channel": hub.address, "fd": True}) as (own, other):
        local_own = hub.local_bus(receive_own_messages=True)
        try:
            own.send(msg(0x11, b"a"))
            echo = recv_n(own, 1)
            assert len(echo) == 1 and echo[0].arbitration_id == 0x11
            assert not echo[0].is_rx  # our own frame, as socketcan reports it
            assert [m.arbitration_id for m in recv_n(other, 1)] == [0x11]
            assert [m.arbitration_id for m in recv_n(local_own, 1)] == [0x11]

            local_own.send(msg(0x22, b"b"))
            got = recv_n(local_own, 1)
            assert got[0].arbitration_id == 0x22 and not got[0].is_rx
            assert recv_n(own, 1)[0].is_rx
            assert recv_n(other, 1)[0].arbitration_id == 0x22

            other.send(msg(0x33, b"c"))  # no echo asked: others only
            assert recv_n(own, 1)[0].arbitration_id == 0x33
            assert recv_n(local_own, 1)[0].arbitration_id == 0x33
            for bus in (own, other, local_own):
                assert_quiet(bus)
        finally:
            local_own.shutdown()


@pytest.mark.timeout(30)
def test_batches_filters_and_classic_mode(hub: Hub) -> None:
    with buses({"channel": hub.address, "fd": True},
               {"channel": hub.address, "fd": False,
                "can_filters": [{"can_id": 0x100, "can_mask": 0x700}]}) as (fd_bus, classic):
        assert isinstance(fd_bus, MarmSimBus) and isinstance(classic, MarmSimBus)
        assert classic.protocol == can.CanProtocol.CAN_20
        fd_bus.send_batch([msg(0x101, b"1"), msg(0x102, b"x", fd=True), msg(0x201, b"2"),
                           msg(0x103, b"3")])
        got = recv_n(classic, 2, timeout=3)
        assert [m.arbitration_id for m in got] == [0x101, 0x103]
        assert_quiet(classic)
        assert classic.fd_frames_ignored == 1
        with pytest.raises(ValueError, match="fd=True"):
            classic.send(msg(0x100, b"", fd=True))
        with pytest.raises(ValueError, match="max 8"):
            fd_bus.send(msg(0x100, bytes(9)))


def test_recv_batch_returns_what_one_read_brought(hub: Hub) -> None:
    with buses({"channel": hub.address, "fd": True},
               {"channel": hub.address, "fd": True,
                "can_filters": [{"can_id": 0x180, "can_mask": 0x780}]}) as (sender, bus):
        assert isinstance(bus, MarmSimBus)
        assert bus.recv_batch(0.02) == []
        sender.send_batch([msg(0x181, b"1"), msg(0x701, b"\x05"), msg(0x182, b"2"),
                           msg(0x183, b"3", fd=True)])
        got: list[can.Message] = []
        deadline = time.monotonic() + 3.0
        while len(got) < 3 and time.monotonic() < deadline:
            got += bus.recv_batch(0.5)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
            (0x181, b"1"), (0x182, b"2"), (0x183, b"3")]  # filtered, in order
        assert got[2].is_fd
        assert bus.recv_batch(0.05) == []


@pytest.mark.timeout(30)
def test_reader_thread_queues_while_nobody_reads_and_drops_oldest(hub: Hub) -> None:
    with buses({"channel": hub.address, "fd": True},
               {"channel": hub.address, "fd": True, "rx_queue_size": 100}) as (tx, rx):
        assert isinstance(tx, MarmSimBus) and isinstance(rx, MarmSimBus)
        tx.send_batch([msg(0x10, struct.pack("<I", i)) for i in range(150)])
        wait_for(lambda: rx.rx_dropped == 50, what="the reader thread to queue and drop")
        got = recv_n(rx, 100, timeout=3)
        assert [struct.unpack("<I", m.data)[0] for m in got] == list(range(50, 150))
        assert_quiet(rx)


@pytest.mark.timeout(30)
def test_concurrent_receivers_share_the_frames_and_shutdown_wakes_them(hub: Hub) -> None:
    with buses({"channel": hub.address, "fd": True},
               {"channel": hub.address, "fd": True}) as (tx, rx):
        n = 2000
        got: list[list[int]] = [[], []]
        errors: list[BaseException] = []

        def reader(k: int) -> None:
            try:
                while True:
                    m = rx.recv(None)  # blocks until a frame arrives or the bus shuts down
                    if m is not None:
                        got[k].append(struct.unpack("<I", m.data)[0])
            except can.CanOperationError as exc:
                errors.append(exc)

        threads = [threading.Thread(target=reader, args=(k,), daemon=True) for k in (0, 1)]
        for t in threads:
            t.start()
        for i in range(n):
            tx.send(msg(0x20, struct.pack("<I", i)))
        wait_for(lambda: len(got[0]) + len(got[1]) == n, what="both readers to drain")
        assert sorted(got[0] + got[1]) == list(range(n))
        assert got[0] == sorted(got[0]) and got[1] == sorted(got[1])
        rx.shutdown()
        for t in threads:
            t.join(5)
        assert not any(t.is_alive() for t in threads)
        assert len(errors) == 2 and all("shut down" in str(e) for e in errors)


@pytest.mark.timeout(30)
def test_stalled_peer_does_not_stall_others_and_its_drops_are_counted() -> None:
    # Small kernel buffers so that the hub's own queue bound decides, not the kernel's.
    with Hub(max_queue_frames=1024, send_buffer_bytes=16384) as hub:
        stalled, welcome = raw_join((hub.host, hub.port), rcvbuf=4096)
        assert welcome.status == wire.STATUS_OK
        stalled_name = "{}:{}".format(*stalled.getsockname())
        try:
            with buses({"channel": hub.address, "fd": True},
                       {"channel": hub.address, "fd": True}) as (tx, rx):
                assert isinstance(tx, MarmSimBus)
                n_batches, per_batch = 200, 25
                total = n_batches * per_batch
                received: list[can.Message] = []
                reader = threading.Thread(
                    target=lambda: received.extend(recv_n(rx, total, timeout=15)), daemon=True)
                reader.start()
                t0 = time.monotonic()
                for b in range(n_batches):
                    tx.send_batch([msg(0x200, struct.pack("<I", b * per_batch + i) + bytes(60),
                                       fd=True) for i in range(per_batch)])
                    # Paced like a cyclic sender (25 frames/ms, above the MARM's 21/ms).
                    time.sleep(0.001)
                send_time = time.monotonic() - t0
                reader.join(20)
                assert [struct.unpack_from("<I", m.data)[0] for m in received] == list(
                    range(total))
                assert send_time < 5, "the sender was held back by the stalled peer"
                stats = hub.stats()
                st = stats[stalled_name]
                assert st.frames_dropped > 0
                assert st.frames_relayed + st.frames_dropped == total
                assert st.queued_frames <= 1024
                others = [s for name, s in stats.items() if name != stalled_name]
                assert len(others) == 2
                assert all(s.frames_dropped == 0 for s in others)
        finally:
            stalled.close()
        wait_for(lambda: stalled_name not in hub.stats(), what="stalled peer removal")
        totals = hub.totals()  # departed peers still count
        assert totals["participants"] == 3
        assert totals["frames_dropped"] == st.frames_dropped
        assert totals["frames_received"] == total


@pytest.mark.timeout(30)
def test_protocol_error_drops_only_the_offender(hub: Hub) -> None:
    with buses({"channel": hub.address, "fd": True},
               {"channel": hub.address, "fd": True}) as (a, b):
        bad, welcome = raw_join((hub.host, hub.port))
        try:
            assert welcome.status == wire.STATUS_OK
            bad.sendall(wire.batch_header(14, 1) + _frame(0x40, 0, b""))  # reserved flag
            bad.settimeout(5)
            assert bad.recv(100) == b""  # the hub hung up on it
        finally:
            bad.close()
        a.send(msg(0x42, b"still ok"))
        assert [m.arbitration_id for m in recv_n(b, 1)] == [0x42]
        assert len(hub.stats()) == 2


@pytest.mark.timeout(30)
def test_reconnect_after_hub_restart() -> None:
    port = free_port()
    first = Hub(port=port).start()
    try:
        with buses({"channel": f"127.0.0.1:{port}", "fd": True,
                    "reconnect_max_interval": 0.1}) as (bus,):
            assert isinstance(bus, MarmSimBus)
            peer = first.local_bus()
            bus.send(msg(0x1, b"before"))
            assert recv_n(peer, 1)[0].data == b"before"
            first.stop()
            # Send raises once the bus has noticed; the first send after the hub died
            # may still be swallowed by the kernel.
            deadline = time.monotonic() + 5
            with pytest.raises(can.CanOperationError, match=r"not connected|send failed"):
                while time.monotonic() < deadline:
                    bus.send(msg(0x2, b"lost"))
                    time.sleep(0.01)
            assert not bus.is_connected
            with Hub(port=port) as second:
                peer2 = second.local_bus()
                wait_for(lambda: bus.is_connected, what="reconnect")
                bus.send(msg(0x3, b"after"))
                got = recv_n(peer2, 1)
                assert got and got[0].data == b"after"
                assert bus.reconnects == 1
                peer2.send(msg(0x4, b"back"))
                assert recv_n(bus, 1)[0].data == b"back"
                peer2.shutdown()
            peer.shutdown()
    finally:
        first.stop()


@pytest.mark.timeout(30)
def test_hub_refuses_a_bad_handshake_version(hub: Hub) -> None:
    sock, welcome = raw_join((hub.host, hub.port), version=wire.PROTOCOL_VERSION + 1)
    try:
        assert welcome.status == wire.STATUS_VERSION_MISMATCH
        assert welcome.version == wire.PROTOCOL_VERSION
        assert sock.recv(10) == b""  # and hangs up
    finally:
        sock.close()
    with socket.create_connection((hub.host, hub.port), timeout=5) as junk:
        junk.sendall(b"GET / HTTP/1.1\r\n\r\n")
        reply = junk.recv(64)
        assert wire.unpack_welcome(reply[:8]).status == wire.STATUS_BAD_HELLO
    assert hub.stats() == {}


@pytest.mark.timeout(30)
def test_silent_connection_is_closed_after_the_handshake_timeout(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(hub_module, "HANDSHAKE_TIMEOUT_S", 0.2)
    with Hub() as hub, socket.create_connection((hub.host, hub.port), timeout=5) as silent:
        assert silent.recv(10) == b""  # closed by the hub, not by our 5 s timeout
        assert hub.stats() == {}


@pytest.mark.timeout(30)
def test_client_reports_a_hub_of_another_version() -> None:
    """A fake hub speaking version+1: the bus must say so, not hang or misparse."""
    server = socket.create_server(("127.0.0.1", 0))
    port = server.getsockname()[1]

    def fake_hub() -> None:
        conn, _ = server.accept()
        with conn:
            conn.recv(8)
            conn.sendall(wire.pack_welcome(wire.STATUS_VERSION_MISMATCH,
                                           version=wire.PROTOCOL_VERSION + 1))

    thread = threading.Thread(target=fake_hub, daemon=True)
    thread.start()
    try:
        with pytest.raises(can.CanInitializationError, match="protocol version"):
            can.Bus(interface="marmsim", channel=f"127.0.0.1:{port}", fd=True)
    finally:
        thread.join(5)
        server.close()


@pytest.mark.timeout(30)
def test_no_hub_gives_a_clear_error() -> None:
    port = free_port()
    with pytest.raises(can.CanInitializationError, match="cannot join marmsim hub"):
        can.Bus(interface="marmsim", channel=f"127.0.0.1:{port}", connect_timeout=1)


@pytest.mark.timeout(30)
def test_non_loopback_bind_refused() -> None:
    for host in ("0.0.0.0", "::"):
        with pytest.raises(ValueError, match="allow_remote"):
            Hub(host)
    Hub("0.0.0.0", allow_remote=True)  # allowed when asked for (not started)
    Hub("localhost")


@pytest.mark.timeout(30)
def test_local_bus_detached_when_hub_stops() -> None:
    hub = Hub().start()
    local = hub.local_bus()
    hub.stop()
    with pytest.raises(can.CanOperationError, match="stopped"):
        local.send(msg(0x1, b""))
    with pytest.raises(can.CanOperationError, match="stopped"):
        local.recv(0.1)
    local.shutdown()
    with pytest.raises(RuntimeError):
        hub.local_bus()


# ---------------------------------------------------------------------- cross-process


@pytest.mark.timeout(60)
def test_cross_process_10000_frames_each_way_none_lost_order_kept() -> None:
    n = 10_000
    with hub_process() as (_proc, port), buses(
        {"channel": f"127.0.0.1:{port}", "fd": True},
        {"channel": f"127.0.0.1:{port}", "fd": True},
    ) as (a, b):
        results: dict[str, list[int]] = {}

        def receiver(name: str, bus: can.BusABC) -> None:
            results[name] = [struct.unpack_from("<I", m.data)[0]
                             for m in recv_n(bus, n, timeout=30)]

        threads = [threading.Thread(target=receiver, args=(name, bus), daemon=True)
                   for name, bus in (("a", a), ("b", b))]
        for t in threads:
            t.start()

        def sender(bus: can.BusABC, can_id: int) -> None:
            for i in range(n):
                bus.send(msg(can_id, struct.pack("<I", i) + bytes(60), fd=True))

        senders = [threading.Thread(target=sender, args=(a, 0x181), daemon=True),
                   threading.Thread(target=sender, args=(b, 0x201), daemon=True)]
        for t in senders:
            t.start()
        for t in senders + threads:
            t.join(40)
        assert results["a"] == list(range(n))
        assert results["b"] == list(range(n))


@pytest.mark.timeout(60)
def test_can_logger_joins_and_records(hub: Hub, tmp_path: Path) -> None:
    log_file = tmp_path / "trace.log"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "can.logger", "-i", "marmsim", "-c", hub.address, "--fd",
         "-f", str(log_file)],
        cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        preexec_fn=default_sigint,  # Ctrl-C is how can.logger stops
    )
    try:
        wait_for(lambda: len(hub.stats()) == 1 or proc.poll() is not None, timeout=20,
                 what="can.logger to join")
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        sent = [msg(0x100 + i, bytes([i]) * (64 if i % 2 else 5), fd=bool(i % 2))
                for i in range(20)]
        sent.append(msg(0x1234567, b"\x01\x02", ext=True))
        local = hub.local_bus()
        try:
            for m in sent:
                local.send(m)
            logger_peer = next(s for s in hub.stats().values() if s.kind == "tcp")
            assert logger_peer.frames_relayed == len(sent)
            time.sleep(0.3)  # let the logger drain its queue before we interrupt it
        finally:
            local.shutdown()
        proc.send_signal(signal.SIGINT)
        proc.wait(15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        if proc.stderr is not None:
            proc.stderr.close()
    with can.LogReader(log_file) as reader:
        recorded = list(reader)
    assert len(recorded) == len(sent)
    for a, b in zip(sent, recorded, strict=True):
        assert b.arbitration_id == a.arbitration_id
        assert b.is_extended_id == a.is_extended_id
        assert b.is_fd == a.is_fd
        assert bytes(b.data) == bytes(a.data)
