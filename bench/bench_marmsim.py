"""marmsim under the MARM load, across three processes.

Processes: the hub (``python -m slave_emulators.marmsim``), a slave-side emulator (this
module with ``--role slave``) and the master side (this process). Every 2 ms the master
sends 1 SYNC + 23 CAN FD 64-byte frames (RPDOs); on each SYNC the slave answers with
18 CAN FD 48-byte frames (TPDOs), as CANopen slaves do. Each data frame carries a
sequence number and ``time.monotonic_ns()`` at send (CLOCK_MONOTONIC is system-wide on
Linux, so the receiving process can compute the one-way latency). Latency is measured
where the application gets the frame back from ``bus.recv``.

Figures (keys in ``results``): ``marmsim.frames_per_s`` (frames delivered per second,
both directions), ``marmsim.lost``, ``marmsim.latency_p50_us``, ``marmsim.latency_p99_us``
(both directions pooled), plus per-direction percentiles, late cycles, out-of-order and
hub drop counts.

    python -m bench.bench_marmsim [--duration 10] [--batched] [--listeners N]
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import struct
import subprocess
import sys
import threading
import time
from contextlib import ExitStack
from pathlib import Path
from typing import IO, Any

import can

from slave_emulators.marmsim import Hub

REPO = Path(__file__).resolve().parents[1]

SYNC_ID = 0x080
RPDO_BASE = 0x201  # master -> slaves, 23 x 64 bytes
TPDO_BASE = 0x181  # slaves -> master, 18 x 48 bytes
STOP_ID = 0x7E0
N_RPDO = 23
N_TPDO = 18
RPDO_LEN = 64
TPDO_LEN = 48
STAMP = struct.Struct("<IQ")  # sequence number, monotonic_ns at send


def _percentile(sorted_values: list[float], q: float) -> float:
    if not sorted_values:
        return float("nan")
    index = min(len(sorted_values) - 1, max(0, round(q / 100.0 * (len(sorted_values) - 1))))
    return sorted_values[index]


def _templates(base_id: int, count: int, length: int) -> list[can.Message]:
    """Frames built once and re-stamped every cycle, as a cyclic PDO sender does."""
    return [can.Message(arbitration_id=base_id + i, is_extended_id=False, is_fd=True,
                        bitrate_switch=True, data=bytearray(length)) for i in range(count)]


def _send_burst(bus: can.BusABC, frames: list[can.Message], first_seq: int,
                batched: bool) -> None:
    """Stamp and send ``frames``: the stamp is taken as late as possible before sending."""
    if batched:
        now = time.monotonic_ns()
        for i, frame in enumerate(frames):
            if frame.data:
                STAMP.pack_into(frame.data, 0, first_seq + i, now)
        bus.send_batch(frames)  # type: ignore[attr-defined]
        return
    for i, frame in enumerate(frames):
        if frame.data:
            STAMP.pack_into(frame.data, 0, first_seq + i, time.monotonic_ns())
        bus.send(frame)


class _Rx:
    """Latency and sequence bookkeeping for one receiving side."""

    def __init__(self) -> None:
        self.latencies_us: list[float] = []
        self.frames = 0
        self.out_of_order = 0
        self._next_seq = 0

    def data_frame(self, msg: can.Message) -> None:
        now = time.monotonic_ns()
        seq, sent_ns = STAMP.unpack_from(msg.data)
        self.frames += 1
        self.latencies_us.append((now - sent_ns) / 1000.0)
        if seq != self._next_seq:
            self.out_of_order += 1
        self._next_seq = seq + 1


# --------------------------------------------------------------------------- slave side


def _slave(channel: str, batched: bool, host_hub: bool) -> int:
    """Answer every SYNC with 18 TPDOs; report what arrived as one JSON line.

    With ``host_hub`` the hub runs in this process and the slave uses its local bus, as
    the emulator does in the real set-up (one hop less).
    """
    hub: Hub | None = None
    bus: can.BusABC
    if host_hub:
        hub = Hub().start()
        bus = hub.local_bus()
        channel = hub.address
    else:
        bus = can.Bus(interface="marmsim", channel=channel, fd=True)
    rx = _Rx()
    syncs = 0
    sent = 0
    seq = 0
    tpdos = _templates(TPDO_BASE, N_TPDO, TPDO_LEN)
    print(f"ready {channel}", flush=True)
    try:
        while True:
            msg = bus.recv(5.0)
            if msg is None:
                break  # master gone
            can_id = msg.arbitration_id
            if can_id == SYNC_ID:
                syncs += 1
                _send_burst(bus, tpdos, seq, batched)
                seq += N_TPDO
                sent += N_TPDO
            elif RPDO_BASE <= can_id < RPDO_BASE + N_RPDO:
                rx.data_frame(msg)
            elif can_id == STOP_ID:
                break
    finally:
        bus.shutdown()
        hub_dropped = 0
        if hub is not None:
            hub_dropped = sum(st.frames_dropped for st in hub.stats().values())
            hub.stop()
    print(json.dumps({"syncs": syncs, "rpdo_frames": rx.frames, "sent": sent,
                      "out_of_order": rx.out_of_order, "latencies_us": rx.latencies_us,
                      "hub_dropped": hub_dropped}),
          flush=True)
    return 0


def _listener(channel: str) -> int:
    """A passive participant (like can.logger) that only counts frames."""
    bus = can.Bus(interface="marmsim", channel=channel, fd=True)
    count = 0
    print("ready", flush=True)
    try:
        while True:
            msg = bus.recv(5.0)
            if msg is None or msg.arbitration_id == STOP_ID:
                break
            count += 1
    finally:
        bus.shutdown()
    print(json.dumps({"frames": count}), flush=True)
    return 0


# --------------------------------------------------------------------------- master side


def _readline(stream: IO[str], timeout: float, what: str) -> str:
    ready, _, _ = select.select([stream], [], [], timeout)
    if not ready:
        raise RuntimeError(f"{what} did not answer within {timeout} s")
    line = stream.readline()
    if not line:
        raise RuntimeError(f"{what} exited early")
    return line


def _spawn(args: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, *args], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _cpu_s(pid: int) -> float:
    """User+system CPU seconds of a process so far (Linux /proc; NaN elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return float("nan")


def _reap(proc: subprocess.Popen[str], interrupt: bool) -> tuple[str, str]:
    if interrupt and proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        out, err = proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate(timeout=5)
    return out, err


def measure(duration_s: float = 10.0, period_s: float = 0.002, batched: bool = False,
            listeners: int = 0, hub_in_slave: bool = False) -> dict[str, Any]:
    """Run the load once and return the figures (keys without the ``marmsim.`` prefix).

    :param hub_in_slave: host the hub in the slave process (its local bus) instead of a
        process of its own.
    """
    with ExitStack() as stack:
        outputs: dict[int, tuple[str, str]] = {}
        children: list[subprocess.Popen[str]] = []

        def reap_children() -> None:
            for child in children:
                if child.pid not in outputs:
                    outputs[child.pid] = _reap(child, interrupt=True)

        stack.callback(reap_children)
        flags = ["--batched"] if batched else []
        if hub_in_slave:
            hub = slave = _spawn(["-m", "bench.bench_marmsim", "--role", "slave",
                                  "--host-hub", *flags])
            children.append(slave)
            assert slave.stdout is not None
            channel = _readline(slave.stdout, 15, "slave").split()[1]
        else:
            hub = _spawn(["-m", "slave_emulators.marmsim", "--port", "0"])
            children.append(hub)
            assert hub.stdout is not None
            channel = _readline(hub.stdout, 15, "hub").rsplit(" ", 1)[1].strip()
            slave = _spawn(["-m", "bench.bench_marmsim", "--channel", channel,
                            "--role", "slave", *flags])
            children.insert(0, slave)  # reaped before the hub
            assert slave.stdout is not None
            _readline(slave.stdout, 15, "slave")
        others = [_spawn(["-m", "bench.bench_marmsim", "--channel", channel,
                          "--role", "listener"]) for _ in range(listeners)]
        children[1:1] = others
        for child in others:
            assert child.stdout is not None
            _readline(child.stdout, 15, "listener")

        bus = can.Bus(interface="marmsim", channel=channel, fd=True)
        stack.callback(bus.shutdown)
        rx = _Rx()
        stop_rx = threading.Event()

        def receive() -> None:
            while True:
                msg = bus.recv(0.2)
                if msg is None:
                    if stop_rx.is_set():
                        return
                    continue
                if TPDO_BASE <= msg.arbitration_id < TPDO_BASE + N_TPDO:
                    rx.data_frame(msg)

        receiver = threading.Thread(target=receive, name="bench-rx", daemon=True)
        receiver.start()

        sync = can.Message(arbitration_id=SYNC_ID, is_extended_id=False)
        frames = [sync, *_templates(RPDO_BASE, N_RPDO, RPDO_LEN)]
        cpu0 = {"hub": _cpu_s(hub.pid), "slave": _cpu_s(slave.pid), "master": _cpu_s(os.getpid())}
        cycles = round(duration_s / period_s)
        late = 0
        worst_late_s = 0.0
        send_times_us: list[float] = []
        seq = 0
        sent = 0
        start = time.monotonic() + 0.05
        for cycle in range(cycles):
            deadline = start + cycle * period_s
            now = time.monotonic()
            if deadline > now:
                time.sleep(deadline - now)
            woke = time.monotonic()
            lateness = woke - deadline
            worst_late_s = max(worst_late_s, lateness)
            if lateness > period_s / 2:
                late += 1
            # The SYNC carries no stamp: the sequence numbers count data frames only.
            _send_burst(bus, frames, seq - 1, batched)
            seq += N_RPDO
            sent += len(frames)
            send_times_us.append((time.monotonic() - woke) * 1e6)
        elapsed = time.monotonic() - start
        cpu1 = {"hub": _cpu_s(hub.pid), "slave": _cpu_s(slave.pid), "master": _cpu_s(os.getpid())}
        cpu_pct = {k: 100.0 * (cpu1[k] - cpu0[k]) / elapsed for k in cpu0}

        time.sleep(0.5)  # let the last answers arrive
        bus.send(can.Message(arbitration_id=STOP_ID, is_extended_id=False))
        for child in [slave, *others]:
            outputs[child.pid] = _reap(child, interrupt=False)
        stop_rx.set()
        receiver.join(5)

    slave_out, slave_err = outputs[slave.pid]
    try:
        s = json.loads(slave_out.strip().splitlines()[-1])
    except (IndexError, ValueError):
        raise RuntimeError(f"slave produced no report; stderr:\n{slave_err}") from None
    listener_frames = []
    for child in others:
        out, _err = outputs[child.pid]
        listener_frames.append(json.loads(out.strip().splitlines()[-1])["frames"])

    hub_dropped = s["hub_dropped"]
    if not hub_in_slave:
        for hub_line in outputs[hub.pid][1].splitlines():
            if hub_line.startswith("total over"):
                hub_dropped += int(hub_line.rsplit("dropped", 1)[1].strip())

    slave_received = s["syncs"] + s["rpdo_frames"]
    lost = (sent - slave_received) + (s["sent"] - rx.frames)
    m2s = sorted(s["latencies_us"])
    s2m = sorted(rx.latencies_us)
    both = sorted(m2s + s2m)
    delivered = slave_received + rx.frames
    send_times_us.sort()
    return {
        "frames_per_s": delivered / elapsed,
        "lost": lost,
        "latency_p50_us": _percentile(both, 50),
        "latency_p99_us": _percentile(both, 99),
        "latency_max_us": both[-1] if both else float("nan"),
        "m2s_latency_p50_us": _percentile(m2s, 50),
        "m2s_latency_p99_us": _percentile(m2s, 99),
        "s2m_latency_p50_us": _percentile(s2m, 50),
        "s2m_latency_p99_us": _percentile(s2m, 99),
        "cycles": cycles,
        "late_cycles": late,
        "worst_lateness_ms": worst_late_s * 1e3,
        "cycle_send_p99_us": _percentile(send_times_us, 99),
        "out_of_order": s["out_of_order"] + rx.out_of_order,
        "hub_dropped": hub_dropped,
        "listener_frames": listener_frames,
        "expected_per_listener": sent + s["sent"],
        "frames_sent": sent + s["sent"],
        "elapsed_s": elapsed,
        "cpu_percent": cpu_pct,
    }


def _print(title: str, r: dict[str, Any]) -> None:
    print(f"{title}: {r['frames_per_s']:.0f} frames/s delivered, lost {r['lost']}, "
          f"out of order {r['out_of_order']}, hub drops {r['hub_dropped']}")
    print(f"  one-way latency p50 {r['latency_p50_us']:.0f} us, p99 {r['latency_p99_us']:.0f} us,"
          f" max {r['latency_max_us']:.0f} us "
          f"(master->slave p50/p99 {r['m2s_latency_p50_us']:.0f}/{r['m2s_latency_p99_us']:.0f},"
          f" slave->master {r['s2m_latency_p50_us']:.0f}/{r['s2m_latency_p99_us']:.0f})")
    print(f"  {r['cycles']} cycles, {r['late_cycles']} late (> half a period), worst "
          f"{r['worst_lateness_ms']:.2f} ms; sending one cycle p99 {r['cycle_send_p99_us']:.0f} us")
    cpu = ", ".join(f"{k} {v:.0f}%" for k, v in r["cpu_percent"].items())
    print(f"  CPU (of one core): {cpu}")
    if r["listener_frames"]:
        print(f"  passive listeners got {r['listener_frames']} of "
              f"{r['expected_per_listener']} frames each")


def run(results: dict[str, Any], duration_s: float = 10.0, batched: bool = False,
        listeners: int = 0) -> None:
    """Measure the MARM load and store ``marmsim.*`` figures in ``results``."""
    r = measure(duration_s=duration_s, batched=batched, listeners=listeners)
    title = "marmsim (1 frame per send)" if not batched else "marmsim (send_batch)"
    _print(title, r)
    for key in ("frames_per_s", "lost", "latency_p50_us", "latency_p99_us",
                "m2s_latency_p99_us", "s2m_latency_p99_us", "late_cycles",
                "out_of_order", "hub_dropped"):
        results[f"marmsim.{key}"] = r[key]


def main(argv: list[str] | None = None) -> int:
    """Command line: run the benchmark, or one of its participant roles."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--role", choices=("master", "slave", "listener"), default="master")
    parser.add_argument("--channel", default="")
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--batched", action="store_true",
                        help="one send_batch per burst instead of one send per frame")
    parser.add_argument("--listeners", type=int, default=0,
                        help="extra passive participants (like a can.logger)")
    parser.add_argument("--hub-in-slave", action="store_true",
                        help="host the hub in the slave process (the emulator set-up)")
    parser.add_argument("--host-hub", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.role == "slave":
        return _slave(args.channel, args.batched, args.host_hub)
    if args.role == "listener":
        return _listener(args.channel)
    results: dict[str, Any] = {}
    run(results, duration_s=args.duration, batched=args.batched, listeners=args.listeners)
    print(json.dumps(results, indent=2, sort_keys=True))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
