"""marmsim under the MARM load, as the HIL set-up runs it (``marmctl sim`` + a server).

Processes: a slave-side emulator (this module with ``--role slave``) hosting the hub and
using its in-process bus, as ``python -m slave_emulators`` does, and the master side (this
process) joined over TCP as ``marmctl server --bus marmsim:HOST:PORT`` is. Every 2 ms the
master sends 1 SYNC + 23 CAN FD 64-byte frames (RPDOs) in one ``send_batch``; on each
SYNC the slave answers with 18 CAN FD 48-byte frames (TPDOs) in one ``send_batch``, as
the server's master and the emulator do. Each data frame carries a sequence number and
``time.monotonic_ns()`` at send (CLOCK_MONOTONIC is system-wide on Linux, so the
receiving process can compute the one-way latency). Latency is measured where the
application gets the frame back from ``bus.recv``.

Scheduling as in the real programs: the slave process shortens the GIL switch interval
and tries SCHED_FIFO before it starts the hub (``slave_emulators.__main__``), the master
tries SCHED_FIFO before it opens its bus (the server's cyclic and receive threads). A
canary process measures meanwhile how late a 1 ms sleep wakes at normal priority: a high
canary figure says the machine was busy, not the bus. The first ``WARMUP_S`` of the run
are not counted (connections, first allocations).

A second, shorter run is a plain python-can program's view (``marmsim.generic_*``): one
``send`` per frame, the hub in a process of its own, normal priority.

Figures (keys in ``results``): ``marmsim.frames_per_s`` (frames delivered per second,
both directions), ``marmsim.lost``, ``marmsim.latency_p50_us``, ``marmsim.latency_p99_us``
(both directions pooled), plus per-direction percentiles, late cycles, out-of-order and
hub drop counts, ``marmsim.fifo`` (1 if both sides got SCHED_FIFO) and
``marmsim.canary_late_p99_us``.

    python -m bench.bench_marmsim [--duration 10] [--per-frame] [--own-hub] [--normal]
        [--listeners N] [--emulator-load-us US]

The candidates for the transport itself are compared by ``python -m bench.bus_transports``.
"""

from __future__ import annotations

import argparse
import contextlib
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
from typing import Any

import can

from slave_emulators.__main__ import SWITCH_INTERVAL_S
from slave_emulators.emulated_robot import RECEIVE_PRIORITY, try_realtime_priority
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
#: Seconds at the start of a run whose frames are not counted in the latency figures.
WARMUP_S = 0.5
#: SCHED_FIFO priority of the master side (the server's receive thread runs at 40).
MASTER_PRIORITY = 40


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
        #: frames stamped before this monotonic_ns are counted but not timed (warm-up)
        self.timed_from_ns = time.monotonic_ns() + int(WARMUP_S * 1e9)

    def data_frame(self, msg: can.Message) -> None:
        now = time.monotonic_ns()
        seq, sent_ns = STAMP.unpack_from(msg.data)
        self.frames += 1
        if sent_ns >= self.timed_from_ns:
            self.latencies_us.append((now - sent_ns) / 1000.0)
        if seq != self._next_seq:
            self.out_of_order += 1
        self._next_seq = seq + 1


# --------------------------------------------------------------------------- slave side


def _burn_cpu(seconds: float) -> None:
    """Hold the CPU (and the GIL) this long, as the emulator's work after a SYNC does."""
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def _slave(channel: str, batched: bool, host_hub: bool, realtime: bool,
           load_s: float) -> int:
    """Answer every SYNC with 18 TPDOs; report what arrived as one JSON line.

    With ``host_hub`` the hub runs in this process and the slave uses its local bus, as
    the emulator does in the real set-up (one hop less). ``realtime``: the emulator
    process's scheduling (switch interval, SCHED_FIFO tried before any thread starts).
    ``load_s``: CPU burnt after each SYNC's answer, standing in for the emulator's own.
    """
    fifo = False
    if realtime:
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        fifo = try_realtime_priority(RECEIVE_PRIORITY)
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
                if load_s:
                    _burn_cpu(load_s)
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
                      "hub_dropped": hub_dropped, "fifo": fifo}),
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


def _canary() -> int:
    """Sleep 1 ms at a time at normal priority until stdin closes; report the lateness."""
    late_us: list[float] = []
    print("ready", flush=True)
    while not select.select([sys.stdin], [], [], 0)[0]:
        t0 = time.monotonic()
        time.sleep(0.001)
        late_us.append((time.monotonic() - t0 - 0.001) * 1e6)
    late_us.sort()
    print(json.dumps({"late_p99_us": _percentile(late_us, 99),
                      "late_max_us": late_us[-1] if late_us else float("nan")}), flush=True)
    return 0


# --------------------------------------------------------------------------- master side


def _ready(child: subprocess.Popen[str], what: str, timeout: float = 30.0) -> str:
    """The child's ready line; a child that dies or stays silent is killed and reported
    with the end of its stderr."""
    assert child.stdout is not None
    ready, _, _ = select.select([child.stdout], [], [], timeout)
    line = child.stdout.readline() if ready else ""
    if line:
        return line
    if child.poll() is None:
        child.kill()
    child.wait(10)
    err = child.stderr.read() if child.stderr is not None else ""
    state = "exited early" if ready else f"did not answer within {timeout:.0f} s"
    raise RuntimeError(f"{what} {state}; its stderr:\n{err.strip()[-2000:] or '(empty)'}")


def _normal_priority() -> None:
    """preexec_fn: a child at SCHED_OTHER whatever its parent runs at."""
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def _spawn(args: list[str], stdin: int | None = None) -> subprocess.Popen[str]:
    # Every participant starts at normal priority; the slave raises its own.
    return subprocess.Popen([sys.executable, *args], cwd=REPO, stdin=stdin,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_normal_priority)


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


def measure(duration_s: float = 10.0, period_s: float = 0.002, batched: bool = True,
            listeners: int = 0, hub_in_slave: bool = True, realtime: bool = True,
            emulator_load_s: float = 0.0) -> dict[str, Any]:
    """Run the load once and return the figures (keys without the ``marmsim.`` prefix).

    The defaults are the HIL set-up (see the module docstring).

    :param batched: one ``send_batch`` per burst (the server and the emulator) instead of
        one ``send`` per frame (a plain python-can program).
    :param hub_in_slave: host the hub in the slave process (its local bus) instead of a
        process of its own.
    :param realtime: both sides schedule as the real programs do (SCHED_FIFO if
        permitted, short GIL switch interval); else normal priority, Python defaults.
    :param emulator_load_s: CPU the slave burns after answering each SYNC.
    :raises RuntimeError: a participant did not start or did not report (its stderr
        is in the message).
    """
    policy = os.sched_getscheduler(0)
    param = os.sched_getparam(0)
    switch_interval = sys.getswitchinterval()
    with ExitStack() as stack:
        outputs: dict[int, tuple[str, str]] = {}
        children: list[subprocess.Popen[str]] = []

        def reap_children() -> None:
            for child in children:
                if child.pid not in outputs:
                    outputs[child.pid] = _reap(child, interrupt=True)

        def restore_scheduling() -> None:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, policy, param)
            sys.setswitchinterval(switch_interval)

        stack.callback(restore_scheduling)
        stack.callback(reap_children)
        flags = ["--batched"] if batched else []
        flags += ["--realtime"] if realtime else []
        flags += ["--emulator-load-us", str(emulator_load_s * 1e6)]
        canary = _spawn(["-m", "bench.bench_marmsim", "--role", "canary"],
                        stdin=subprocess.PIPE)
        children.append(canary)
        _ready(canary, "the canary")
        if hub_in_slave:
            hub = slave = _spawn(["-m", "bench.bench_marmsim", "--role", "slave",
                                  "--host-hub", *flags])
            children.insert(0, slave)
            channel = _ready(slave, "the slave").split()[1]
        else:
            hub = _spawn(["-m", "slave_emulators.marmsim", "--port", "0"])
            children.append(hub)
            channel = _ready(hub, "the hub").rsplit(" ", 1)[1].strip()
            slave = _spawn(["-m", "bench.bench_marmsim", "--channel", channel,
                            "--role", "slave", *flags])
            children.insert(0, slave)  # reaped before the hub
            _ready(slave, "the slave")
        others = [_spawn(["-m", "bench.bench_marmsim", "--channel", channel,
                          "--role", "listener"]) for _ in range(listeners)]
        children[1:1] = others
        for child in others:
            _ready(child, "a listener")

        master_fifo = False
        if realtime:
            # As the server: FIFO before the bus opens, so its reader thread inherits it.
            sys.setswitchinterval(SWITCH_INTERVAL_S)
            master_fifo = try_realtime_priority(MASTER_PRIORITY)
        bus = can.Bus(interface="marmsim", channel=channel, fd=True)
        stack.callback(bus.shutdown)
        rx = _Rx()
        stop_rx = threading.Event()
        rx_error: list[BaseException] = []

        def receive() -> None:
            try:
                while True:
                    msg = bus.recv(0.2)
                    if msg is None:
                        if stop_rx.is_set():
                            return
                        continue
                    if TPDO_BASE <= msg.arbitration_id < TPDO_BASE + N_TPDO:
                        rx.data_frame(msg)
            except can.CanError as exc:  # the hub went away: reported below
                rx_error.append(exc)

        receiver = threading.Thread(target=receive, name="bench-rx", daemon=True)
        receiver.start()

        sync = can.Message(arbitration_id=SYNC_ID, is_extended_id=False)
        frames = [sync, *_templates(RPDO_BASE, N_RPDO, RPDO_LEN)]
        cycles = round(duration_s / period_s)
        late = 0
        worst_late_s = 0.0
        send_times_us: list[float] = []
        seq = 0
        sent = 0
        start = time.monotonic() + 0.05
        warmup_cycles = round(WARMUP_S / period_s)
        cpu0: dict[str, float] = {}
        timed_start = start
        for cycle in range(cycles):
            deadline = start + cycle * period_s
            now = time.monotonic()
            if deadline > now:
                time.sleep(deadline - now)
            woke = time.monotonic()
            if cycle == warmup_cycles:
                cpu0 = {"hub": _cpu_s(hub.pid), "slave": _cpu_s(slave.pid),
                        "master": _cpu_s(os.getpid())}
                timed_start = woke
            lateness = woke - deadline
            if cycle >= warmup_cycles:
                worst_late_s = max(worst_late_s, lateness)
                if lateness > period_s / 2:
                    late += 1
            # The SYNC carries no stamp: the sequence numbers count data frames only.
            _send_burst(bus, frames, seq - 1, batched)
            seq += N_RPDO
            sent += len(frames)
            if cycle >= warmup_cycles:
                send_times_us.append((time.monotonic() - woke) * 1e6)
        loop_end = time.monotonic()
        elapsed = loop_end - timed_start
        cpu1 = {"hub": _cpu_s(hub.pid), "slave": _cpu_s(slave.pid), "master": _cpu_s(os.getpid())}
        cpu_pct = {k: 100.0 * (cpu1[k] - cpu0.get(k, cpu1[k])) / elapsed for k in cpu1}

        time.sleep(0.5)  # let the last answers arrive
        stop_rx.set()
        receiver.join(5)
        bus.send(can.Message(arbitration_id=STOP_ID, is_extended_id=False))
        bus.shutdown()  # before the slave's hub closes: no "lost hub" warning
        for child in [slave, *others]:
            outputs[child.pid] = _reap(child, interrupt=False)
        outputs[canary.pid] = canary.communicate(input="stop\n", timeout=20)
    if rx_error:
        raise RuntimeError(f"the master's bus failed during the run: {rx_error[0]}")

    def report(child: subprocess.Popen[str], what: str) -> dict[str, Any]:
        out, err = outputs[child.pid]
        try:
            parsed: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
        except (IndexError, ValueError):
            raise RuntimeError(f"{what} produced no report; its stderr:\n{err}") from None
        return parsed

    s = report(slave, "the slave")
    listener_frames = [report(child, "a listener")["frames"] for child in others]
    canary_report = report(canary, "the canary")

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
        "frames_per_s": delivered / (loop_end - start),
        "lost": lost,
        "latency_p50_us": _percentile(both, 50),
        "latency_p99_us": _percentile(both, 99),
        "latency_max_us": both[-1] if both else float("nan"),
        "m2s_latency_p50_us": _percentile(m2s, 50),
        "m2s_latency_p99_us": _percentile(m2s, 99),
        "s2m_latency_p50_us": _percentile(s2m, 50),
        "s2m_latency_p99_us": _percentile(s2m, 99),
        "over_2ms": sum(1 for v in both if v > 2000.0),
        "cycles": cycles - warmup_cycles,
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
        "fifo": int(bool(s["fifo"]) and master_fifo),
        "hub_in_slave": hub_in_slave,
        "canary_late_p99_us": canary_report["late_p99_us"],
        "canary_late_max_us": canary_report["late_max_us"],
    }


def _print(title: str, r: dict[str, Any]) -> None:
    print(f"{title}: {r['frames_per_s']:.0f} frames/s delivered, lost {r['lost']}, "
          f"out of order {r['out_of_order']}, hub drops {r['hub_dropped']}")
    print(f"  one-way latency p50 {r['latency_p50_us']:.0f} us, p99 {r['latency_p99_us']:.0f} us,"
          f" max {r['latency_max_us']:.0f} us, {r['over_2ms']} frames over 2 ms "
          f"(master->slave p50/p99 {r['m2s_latency_p50_us']:.0f}/{r['m2s_latency_p99_us']:.0f},"
          f" slave->master {r['s2m_latency_p50_us']:.0f}/{r['s2m_latency_p99_us']:.0f})")
    print(f"  {r['cycles']} cycles, {r['late_cycles']} late (> half a period), worst "
          f"{r['worst_lateness_ms']:.2f} ms; sending one cycle p99 {r['cycle_send_p99_us']:.0f} us")
    cpu = ", ".join(f"{k} {v:.0f}%" for k, v in r["cpu_percent"].items()
                    if not (k == "hub" and r["hub_in_slave"]))
    print(f"  CPU (of one core): {cpu}; SCHED_FIFO on both sides: {'yes' if r['fifo'] else 'no'}")
    print(f"  the machine meanwhile: a 1 ms sleep at normal priority woke p99 "
          f"{r['canary_late_p99_us']:.0f} us, max {r['canary_late_max_us']:.0f} us late")
    if r["listener_frames"]:
        print(f"  passive listeners got {r['listener_frames']} of "
              f"{r['expected_per_listener']} frames each")


#: Keys written for the HIL set-up's run (``marmsim.KEY``).
_KEYS = ("frames_per_s", "lost", "latency_p50_us", "latency_p99_us", "m2s_latency_p99_us",
         "s2m_latency_p99_us", "late_cycles", "out_of_order", "hub_dropped", "fifo",
         "canary_late_p99_us")
#: Keys written for the plain python-can program's run (``marmsim.generic_KEY``).
_GENERIC_KEYS = ("lost", "latency_p50_us", "latency_p99_us")


def run(results: dict[str, Any], duration_s: float = 10.0, generic_duration_s: float = 5.0,
        listeners: int = 0) -> None:
    """Measure the MARM load and store ``marmsim.*`` figures in ``results``.

    First the HIL set-up (``marmsim.*``), then a plain python-can program's view
    (``marmsim.generic_*``: one send per frame, a hub process of its own, normal
    priority), unless ``generic_duration_s`` is 0.
    """
    r = measure(duration_s=duration_s, listeners=listeners)
    _print("marmsim, the HIL set-up (hub in the emulator process, send_batch, "
           "the programs' scheduling)", r)
    for key in _KEYS:
        results[f"marmsim.{key}"] = r[key]
    if generic_duration_s > 0:
        g = measure(duration_s=generic_duration_s, batched=False, hub_in_slave=False,
                    realtime=False)
        _print("marmsim, a plain python-can program (1 frame per send, hub process, "
               "normal priority)", g)
        for key in _GENERIC_KEYS:
            results[f"marmsim.generic_{key}"] = g[key]


def main(argv: list[str] | None = None) -> int:
    """Command line: run the benchmark, or one of its participant roles."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--role", choices=("master", "slave", "listener", "canary"),
                        default="master")
    parser.add_argument("--channel", default="")
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--per-frame", action="store_true",
                        help="one send per frame (a plain python-can program) instead of "
                        "one send_batch per burst")
    parser.add_argument("--own-hub", action="store_true",
                        help="the hub in a process of its own instead of the slave's")
    parser.add_argument("--normal", action="store_true",
                        help="normal priority and Python's switch interval on both sides")
    parser.add_argument("--emulator-load-us", type=float, default=0.0,
                        help="CPU the slave burns after answering each SYNC (the "
                        "emulator's own work; ~1200 us before the vectorised drives)")
    parser.add_argument("--listeners", type=int, default=0,
                        help="extra passive participants (like a can.logger)")
    parser.add_argument("--both", action="store_true",
                        help="as make bench: the HIL set-up, then a plain program's run")
    parser.add_argument("--batched", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--realtime", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--host-hub", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.role == "slave":
        return _slave(args.channel, args.batched, args.host_hub, args.realtime,
                      args.emulator_load_us / 1e6)
    if args.role == "listener":
        return _listener(args.channel)
    if args.role == "canary":
        return _canary()
    results: dict[str, Any] = {}
    if args.both:
        run(results, duration_s=args.duration, listeners=args.listeners)
    else:
        r = measure(duration_s=args.duration, batched=not args.per_frame,
                    listeners=args.listeners, hub_in_slave=not args.own_hub,
                    realtime=not args.normal, emulator_load_s=args.emulator_load_us / 1e6)
        _print("marmsim", r)
        results = {f"marmsim.{key}": r[key] for key in _KEYS}
    print(json.dumps(results, indent=2, sort_keys=True))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
