"""The cross-process bus candidates side by side, under the MARM load, without the hub.

Two processes, the load of ``bench_marmsim``: every 2 ms the master sends 1 SYNC + 23
CAN FD 64-byte frames as one batch; the slave answers every SYNC with 18 48-byte frames.
Both sides encode and decode with the marmsim wire format and build ``can.Message``
objects, so each candidate pays the same Python per frame and differs only in how the
bytes travel and how the receiver is woken:

* ``tcp``: a TCP loopback connection, TCP_NODELAY (the marmsim hub's transport);
* ``unix``: a Unix stream socket (abstract namespace);
* ``iceoryx2``: shared memory (iceoryx2 publish-subscribe, one sample per batch) and an
  iceoryx2 event per sample to wake the receiver (skipped when iceoryx2 is not
  installed: ``pip install iceoryx2``).

Each runs at normal priority and under SCHED_FIFO (when the OS allows it), and a canary
process measures how late a 1 ms sleep wakes meanwhile: the machine's own tail.

    python -m bench.bus_transports [--duration 5] [--transport tcp unix iceoryx2]

Not part of ``make bench`` (it is the record of a design decision, see docs/marmsim.md).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import select
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

from slave_emulators.marmsim import wire

REPO = Path(__file__).resolve().parents[1]
SYNC_ID = 0x080
STAMP = struct.Struct("<IQ")  # sequence number, monotonic_ns at send
N_RPDO, RPDO_LEN, N_TPDO, TPDO_LEN = 23, 64, 18, 48
FIFO_PRIORITY = 10


def _frames(base: int, count: int, length: int) -> list[can.Message]:
    return [can.Message(arbitration_id=base + i, is_extended_id=False, is_fd=True,
                        bitrate_switch=True, data=bytearray(length)) for i in range(count)]


def _stamp(frames: list[can.Message], seq: int) -> bytes:
    now = time.monotonic_ns()
    for i, frame in enumerate(frames):
        if frame.data:
            STAMP.pack_into(frame.data, 0, seq + i, now)
    return wire.encode(frames, timestamp=time.time())


class _Link:
    """One end of a candidate transport: whole wire batches in, ``can.Message`` out."""

    def send(self, data: bytes) -> None:
        raise NotImplementedError

    def receive(self, timeout_s: float) -> list[can.Message]:
        """Wait at most ``timeout_s`` for frames; return what arrived (maybe nothing)."""
        raise NotImplementedError

    def close(self) -> None:
        """Release the transport."""


class _StreamLink(_Link):
    def __init__(self, sock: socket.socket) -> None:
        if sock.family != socket.AF_UNIX:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        self.sock = sock
        self.decoder = wire.StreamDecoder()
        self.poller = select.poll()
        self.poller.register(sock, select.POLLIN)

    def send(self, data: bytes) -> None:
        self.sock.setblocking(True)
        self.sock.sendall(data)
        self.sock.setblocking(False)

    def receive(self, timeout_s: float) -> list[can.Message]:
        if not self.poller.poll(max(0.0, timeout_s) * 1e3):
            return []
        try:
            chunk = self.sock.recv(1 << 16)
        except BlockingIOError:
            return []
        if not chunk:
            raise EOFError
        return self.decoder.feed(chunk)

    def close(self) -> None:
        self.sock.close()


class _IceoryxLink(_Link):
    """Publish on ``tx``, subscribe to ``rx``; an event per sample wakes the receiver."""

    def __init__(self, tx: str, rx: str) -> None:
        import iceoryx2 as iox  # type: ignore[import-untyped,import-not-found,unused-ignore]

        self.iox = iox
        self.node = iox.NodeBuilder.new().create(iox.ServiceType.Ipc)

        def pubsub(name: str) -> Any:
            return (self.node.service_builder(iox.ServiceName.new(name))
                    .publish_subscribe(iox.Slice[ctypes.c_uint8])
                    .subscriber_max_buffer_size(64).open_or_create())

        def event(name: str) -> Any:
            return self.node.service_builder(iox.ServiceName.new(name + "-ev")).event() \
                .open_or_create()

        self.publisher = pubsub(tx).publisher_builder().initial_max_slice_len(4096) \
            .allocation_strategy(iox.AllocationStrategy.PowerOfTwo).create()
        self.notifier = event(tx).notifier_builder().create()
        self.subscriber = pubsub(rx).subscriber_builder().create()
        self.listener = event(rx).listener_builder().create()

    def send(self, data: bytes) -> None:
        sample = self.publisher.loan_slice_uninit(len(data))
        ctypes.memmove(sample.payload_ptr, data, len(data))
        sample.assume_init().send()
        self.notifier.notify()

    def receive(self, timeout_s: float) -> list[can.Message]:
        self.listener.timed_wait(self.iox.Duration.from_micros(max(0, int(timeout_s * 1e6))))
        out: list[can.Message] = []
        while True:
            sample = self.subscriber.receive()
            if sample is None:
                return out
            data = ctypes.string_at(sample.payload_ptr, sample.header.number_of_elements)
            sample.delete()
            count = wire.BATCH.unpack_from(data)[1]
            out.extend(wire.decode_batch(data[wire.BATCH.size:], count))


def _connect(transport: str, address: str, master: bool, server: socket.socket | None
             ) -> _Link:
    if transport == "iceoryx2":
        return _IceoryxLink(f"{address}-m2s", f"{address}-s2m") if master \
            else _IceoryxLink(f"{address}-s2m", f"{address}-m2s")
    if master:
        assert server is not None
        server.settimeout(15)
        return _StreamLink(server.accept()[0])
    if transport == "unix":
        sock = socket.socket(socket.AF_UNIX)
        sock.connect("\0" + address)
    else:
        host, port = address.rsplit(":", 1)
        sock = socket.create_connection((host, int(port)))
    return _StreamLink(sock)


def _latency_us(msg: can.Message, now_ns: int, seen: list[float]) -> None:
    _seq, sent_ns = STAMP.unpack_from(msg.data)
    seen.append((now_ns - sent_ns) / 1e3)


def _slave(transport: str, address: str) -> int:
    link = _connect(transport, address, master=False, server=None)
    tpdos = _frames(0x181, N_TPDO, TPDO_LEN)
    latencies: list[float] = []
    seq = 0
    print("ready", flush=True)
    last = time.monotonic()
    try:
        while time.monotonic() - last < 3.0:
            msgs = link.receive(0.5)  # a wake-up may find nothing (iceoryx2: an event
            if not msgs:              # whose sample an earlier wake-up already took)
                continue
            last = time.monotonic()
            now = time.monotonic_ns()
            for msg in msgs:
                if msg.arbitration_id == SYNC_ID:
                    link.send(_stamp(tpdos, seq))
                    seq += N_TPDO
                elif msg.arbitration_id == 0x7E0:
                    raise EOFError
                else:
                    _latency_us(msg, now, latencies)
    except EOFError:
        pass
    finally:
        link.close()
    print(json.dumps({"latencies_us": latencies, "sent": seq}), flush=True)
    return 0


def _canary(duration_s: float) -> int:
    late: list[float] = []
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        t0 = time.monotonic()
        time.sleep(0.001)
        late.append((time.monotonic() - t0 - 0.001) * 1e6)
    print(json.dumps({"late_us": late}), flush=True)
    return 0


def _pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    values = sorted(values)
    return values[min(len(values) - 1, round(q / 100 * (len(values) - 1)))]


def _fifo_prefix(fifo: bool) -> Callable[[], None] | None:
    if not fifo:
        return None
    return lambda: os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))


def measure(transport: str, duration_s: float, fifo: bool) -> dict[str, Any]:
    """One two-process run; figures in microseconds, both directions pooled."""
    preexec = _fifo_prefix(fifo)
    server: socket.socket | None = None
    address = f"marm-bench-{os.getpid()}-{transport}-{int(fifo)}"
    if transport == "tcp":
        server = socket.create_server(("127.0.0.1", 0))
        address = f"127.0.0.1:{server.getsockname()[1]}"
    elif transport == "unix":
        server = socket.socket(socket.AF_UNIX)
        server.bind("\0" + address)
        server.listen(1)
    if preexec is not None:
        preexec()
    link: _Link | None = None
    try:
        if transport == "iceoryx2":
            link = _connect(transport, address, master=True, server=None)
        canary = subprocess.Popen([sys.executable, "-m", "bench.bus_transports", "--role",
                                   "canary", "--duration", str(duration_s)], cwd=REPO,
                                  stdout=subprocess.PIPE, text=True)
        slave = subprocess.Popen([sys.executable, "-m", "bench.bus_transports", "--role",
                                  "slave", "--transport", transport, "--address", address],
                                 cwd=REPO, stdout=subprocess.PIPE, text=True,
                                 preexec_fn=preexec)
        if link is None:
            link = _connect(transport, address, master=True, server=server)
        assert slave.stdout is not None
        slave.stdout.readline()
        if isinstance(link, _IceoryxLink):
            time.sleep(0.2)  # let both publishers see the other side's subscriber
            link.publisher.update_connections()
        frames = [can.Message(arbitration_id=SYNC_ID, is_extended_id=False),
                  *_frames(0x201, N_RPDO, RPDO_LEN)]
        latencies: list[float] = []
        start = time.monotonic() + 0.05
        cycles = round(duration_s / 0.002)
        for cycle in range(cycles):
            deadline = start + cycle * 0.002
            while (left := deadline - time.monotonic()) > 0:
                msgs = link.receive(left)
                now = time.monotonic_ns()
                for msg in msgs:
                    _latency_us(msg, now, latencies)
            link.send(_stamp(frames, cycle * N_RPDO))
        end = time.monotonic() + 0.3
        while (left := end - time.monotonic()) > 0:
            now_msgs = link.receive(left)
            now = time.monotonic_ns()
            for msg in now_msgs:
                _latency_us(msg, now, latencies)
        link.send(wire.encode([can.Message(arbitration_id=0x7E0, is_extended_id=False)]))
        out, _ = slave.communicate(timeout=20)
        link.close()
        canary_out, _ = canary.communicate(timeout=duration_s + 20)
    finally:
        if fifo:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        if server is not None:
            server.close()
    report = json.loads(out.strip().splitlines()[-1])
    both = latencies + report["latencies_us"]
    expected = cycles * N_RPDO + report["sent"]
    late = json.loads(canary_out.strip().splitlines()[-1])["late_us"]
    return {"p50_us": _pct(both, 50), "p99_us": _pct(both, 99), "max_us": max(both),
            "lost": expected - len(both), "canary_p99_us": _pct(late, 99)}


def main(argv: list[str] | None = None) -> int:
    """Command line: the comparison table, or one of its roles."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--role", choices=("master", "slave", "canary"), default="master")
    parser.add_argument("--transport", nargs="+", default=["tcp", "unix", "iceoryx2"])
    parser.add_argument("--address", default="")
    parser.add_argument("--duration", type=float, default=5.0)
    args = parser.parse_args(argv)
    if args.role == "slave":
        return _slave(args.transport[0], args.address)
    if args.role == "canary":
        return _canary(args.duration)
    print(f"{'transport':10} {'priority':8} {'p50 us':>7} {'p99 us':>7} {'max us':>7} "
          f"{'lost':>5} {'canary p99 us':>14}")
    for transport in args.transport:
        if transport == "iceoryx2":
            try:
                import iceoryx2  # type: ignore[import-untyped,import-not-found,unused-ignore]  # noqa: F401
            except ImportError:
                print("iceoryx2   skipped: not installed (pip install iceoryx2)")
                continue
        for fifo in (False, True):
            try:
                r = measure(transport, args.duration, fifo)
            except PermissionError:
                print(f"{transport:10} FIFO     skipped: SCHED_FIFO not permitted")
                continue
            print(f"{transport:10} {'FIFO' if fifo else 'normal':8} {r['p50_us']:7.0f} "
                  f"{r['p99_us']:7.0f} {r['max_us']:7.0f} {r['lost']:5d} "
                  f"{r['canary_p99_us']:14.0f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
