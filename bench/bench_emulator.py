"""Benchmark of the emulated robot itself (``slave_emulators``), driven by a lean master.

The master here is deliberately lean (raw python-can, precompiled structs, no canopen,
nothing from ``marmctl``), so that the figures are the emulator's:

* **realtime**, the emulator in its own process (``python -m slave_emulators --port 0``,
  exactly as ``bench_master`` starts it) on its marmsim hub; this process joins over
  TCP and runs the 500 Hz cycle for ``MARM_BENCH_EMULATOR_SECONDS`` (default 10) s:
  SYNC, wait for the 23 TPDOs (until 0.8 × period after the SYNC, as the master does),
  then the 18 drive RPDOs. The 18 drives are enabled in POSITION mode with their brakes
  released, each following its own slow sine (the references change every cycle, so
  nothing in the emulator can skip them). Figures: the time from our SYNC to the emulator's
  *send* time of the last of the 23 TPDOs (marmsim frames carry the sender's
  ``time.time()``; same machine, same clock) p50/p99/max, the cycles in which a TPDO
  was missing or sent after the 0.8 × period deadline, the round trip seen here, and
  the emulator's own counters (``stats`` on its stdin).
* **diagnostic** (only with ``MARM_BENCH_EMULATOR_DIAGNOSTIC_SECONDS`` > 0), the same run
  again for that long with a canary per CPU (:class:`bench.bench_machine.StallWatch`,
  SCHED_FIFO above every thread of ours): a missed cycle within two periods of one of
  its stalls was the machine's. The canaries disturb this run a lot (measured: 169 of
  5000 missed with them, 0 without, minutes apart), so it is not the figure run and is
  off by default. Figures: ``emulator.diagnostic_missed_cycles``,
  ``emulator.diagnostic_missed_in_machine_stalls``, ``emulator.diagnostic_machine_stalls``,
  ``emulator.diagnostic_machine_stall_max_ms``.
* **lockstep**, in process on a ``marmlocal`` bus, as ``marmctl server --sim`` runs the
  emulator: the same cycle back to back for ``MARM_BENCH_EMULATOR_CYCLES`` (default 2000)
  cycles of 0x1006 = 2 ms. ``marmlocal`` hands the lockstep emulator its frames in the
  sender's thread (no receive thread), so the emulator's work per cycle is the CPU time
  of this thread inside its two sends (the SYNC, which returns with the 23 TPDOs queued
  and the physics stepped, and the 18 RPDOs): ``lockstep_bench_cpu_us``. Also wall time
  per cycle (lean master included) and realtime factor (2 ms / wall per cycle).
* **lockstep on ``virtual``**, the same on python-can's ``virtual`` bus (the emulator
  then has a receive thread: its CPU time per cycle is the figure), for comparison with
  any python-can in-process set-up: ``lockstep_virtual_*``.

Results: ``emulator.sync_to_last_tpdo_{p50,p99,max}_us``, ``emulator.realtime_*``,
``emulator.lockstep_cycle_us``, ``emulator.lockstep_realtime_factor``,
``emulator.lockstep_bench_cpu_us``, ``emulator.lockstep_virtual_*``, and the load average
around the runs. A ``bench`` inside a key (``realtime_bench_*``, ``lockstep_bench_cpu_us``)
is the emulator's former name, kept so that the figures stay comparable across runs.

Run: ``python -m bench.bench_emulator [--realtime-only | --lockstep-only]`` (or
``python -m bench emulator``). Benchmarks measure, they never assert.
"""

from __future__ import annotations

import bisect
import contextlib
import json
import math
import os
import struct
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import can

from bench import write_results
from bench.bench_machine import StallWatch
from marmctl.sim_process import SimProcess

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "configs" / "marm.yaml"
PERIOD_S = 0.002
TPDO_DEADLINE = 0.8
SECONDS = float(os.environ.get("MARM_BENCH_EMULATOR_SECONDS", "10"))
LOCKSTEP_CYCLES = int(os.environ.get("MARM_BENCH_EMULATOR_CYCLES", "2000"))
DIAGNOSTIC_SECONDS = float(os.environ.get("MARM_BENCH_EMULATOR_DIAGNOSTIC_SECONDS", "0"))

DRIVE_IDS = tuple(10 * arm + j for arm in (1, 2, 3) for j in range(1, 7))
SENSOR_IDS = (17, 27, 37, 40, 41)
NODE_IDS = tuple(sorted(DRIVE_IDS + SENSOR_IDS))
TPDO_COBS = frozenset(0x180 + n for n in NODE_IDS)
SYNC_COB = 0x080
POSITION = 0x3B
#: Default drive RPDO1 (docs/object-dictionary.md): controlword, control_mode,
#: brake_command, references x3, gains x5, led; 37 bytes padded to 48.
RPDO_DRIVE = struct.Struct("<HBB3f5fB11x")
GAINS = (200.0, 0.0, 10.0, 0.0, 0.0)
#: SCHED_FIFO priority of the lean master's cyclic thread (marmctl's cyclic thread: 50).
MASTER_PRIORITY = 50


def _fifo(priority: int) -> bool:
    """SCHED_FIFO for the calling thread if permitted."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError, PermissionError):
        return False
    return True


def _percentiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {"p50": 0.0, "p99": 0.0, "max": 0.0}
    ordered = sorted(values)

    def pct(p: float) -> float:
        return ordered[min(len(ordered) - 1, round(p * (len(ordered) - 1)))]

    return {"p50": pct(0.5), "p99": pct(0.99), "max": ordered[-1]}


class LeanMaster:
    """SYNC, TPDOs, RPDOs on a raw python-can bus (one thread does everything)."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self._send_batch = getattr(bus, "send_batch", None)
        self.sync_msg = can.Message(arbitration_id=SYNC_COB, is_extended_id=False)
        self.rpdo_msgs = [
            can.Message(arbitration_id=0x200 + n, data=bytes(RPDO_DRIVE.size),
                        is_extended_id=False, is_fd=True, bitrate_switch=True)
            for n in DRIVE_IDS
        ]
        self.phase = {n: 0.37 * i for i, n in enumerate(DRIVE_IDS)}
        #: count this thread's CPU time in :meth:`send` into :attr:`send_cpu_s` (on a
        #: bus that delivers in the sender's thread: the receivers' work on our frames)
        self.count_send_cpu = False
        self.send_cpu_s = 0.0

    def send(self, msgs: list[can.Message]) -> None:
        if self.count_send_cpu:
            started = time.thread_time()
            self._send(msgs)
            self.send_cpu_s += time.thread_time() - started
        else:
            self._send(msgs)

    def _send(self, msgs: list[can.Message]) -> None:
        if self._send_batch is not None:
            self._send_batch(msgs)
        else:
            for msg in msgs:
                self.bus.send(msg, timeout=1.0)

    def nmt(self, command: int, node: int = 0) -> None:
        self.send([can.Message(arbitration_id=0, data=bytes((command, node)),
                               is_extended_id=False)])

    def wait_boot(self, timeout: float = 10.0) -> None:
        """Wait until every node has sent a boot-up or a heartbeat."""
        seen: set[int] = set()
        deadline = time.monotonic() + timeout
        while seen < set(NODE_IDS) and time.monotonic() < deadline:
            msg = self.bus.recv(0.1)
            if msg is not None and 0x700 < msg.arbitration_id < 0x780:
                seen.add(msg.arbitration_id - 0x700)
        if seen < set(NODE_IDS):
            raise RuntimeError(f"nodes missing: {sorted(set(NODE_IDS) - seen)}")

    def fill_rpdos(self, cycle: int, t_s: float) -> None:
        """Shutdown, switch on, enable; then POSITION mode on a slow sine per joint."""
        controlword = (0x06, 0x07, 0x0F)[min(cycle, 2)]
        for msg, node in zip(self.rpdo_msgs, DRIVE_IDS, strict=True):
            ref = 0.05 * math.sin(2.0 * math.pi * 0.5 * t_s + self.phase[node])
            # bytes, not python-can's bytearray: the virtual bus deep-copies every frame
            msg.data = RPDO_DRIVE.pack(  # type: ignore[assignment]
                controlword, POSITION, 1, ref, 0.0, 0.0, *GAINS, 0)

    def cycle(self, timeout_s: float) -> tuple[list[float], float | None]:
        """One cycle: SYNC, the TPDOs until all 23 or ``timeout_s``, nothing sent after.

        :return: the TPDO timestamps of this cycle and the perf time the last one came.
        """
        recv = self.bus.recv
        # whatever queued since the last cycle (heartbeats, late TPDOs) is stale
        stale = []
        while (msg := recv(0.0)) is not None:
            if msg.arbitration_id in TPDO_COBS:
                stale.append(msg.timestamp)
        self.stale_stamps.extend(stale)
        stamps: list[float] = []
        got: set[int] = set()
        start = time.perf_counter()
        end = start + timeout_s
        sync_time = time.time()
        self.sync_times.append(sync_time)
        self.send([self.sync_msg])
        last_perf = None
        while len(got) < len(TPDO_COBS):
            remaining = end - time.perf_counter()
            if remaining <= 0:
                break
            msg = recv(remaining)
            if msg is None:
                break
            cob = msg.arbitration_id
            if cob in TPDO_COBS:
                if msg.timestamp < sync_time:  # sent before this SYNC: a late answer
                    self.stale_stamps.append(msg.timestamp)
                    continue
                got.add(cob)
                stamps.append(msg.timestamp)
                last_perf = time.perf_counter() - start
        return stamps, last_perf

    def reset_records(self) -> None:
        self.sync_times: list[float] = []
        self.stale_stamps: list[float] = []


def _response_figures(master: LeanMaster, all_stamps: list[float]) -> dict[str, Any]:
    """Pair every TPDO (by its send stamp) with the latest SYNC sent before it.

    ``missed_at``: the wall-clock times of the SYNCs of the incomplete and late cycles."""
    syncs = master.sync_times
    per_cycle: list[list[float]] = [[] for _ in syncs]
    for stamp in all_stamps:
        i = bisect.bisect_right(syncs, stamp) - 1
        if i >= 0:
            per_cycle[i].append(stamp - syncs[i])
    deadline = TPDO_DEADLINE * PERIOD_S
    last = [max(c) for c in per_cycle if len(c) >= len(NODE_IDS)]
    incomplete = sum(1 for c in per_cycle if len(c) < len(NODE_IDS))
    late = sum(1 for c in per_cycle if len(c) >= len(NODE_IDS) and max(c) > deadline)
    missed_at = [sync for sync, c in zip(syncs, per_cycle, strict=True)
                 if len(c) < len(NODE_IDS) or max(c) > deadline]
    pct = _percentiles([x * 1e6 for x in last])
    return {"p50_us": pct["p50"], "p99_us": pct["p99"], "max_us": pct["max"],
            "cycles": float(len(syncs)), "incomplete": float(incomplete),
            "late": float(late), "missed_at": missed_at}


def realtime(seconds: float = SECONDS, *, watch_machine: bool = False) -> dict[str, Any]:
    """The emulator in its own process, 500 Hz for ``seconds`` (``watch_machine``: with the
    stall canaries, and which missed cycles fell in the machine's stalls)."""
    emulator = SimProcess(CONFIG).start()
    try:
        bus = emulator.join(reconnect=False)
        try:
            result: dict[str, Any] = {}

            def loop() -> None:
                result["fifo"] = _fifo(MASTER_PRIORITY)
                master = LeanMaster(bus)
                master.wait_boot()
                master.nmt(0x01)
                time.sleep(0.05)
                master.reset_records()
                stamps: list[float] = []
                rtt: list[float] = []
                cycles = int(seconds / PERIOD_S)
                warmup = int(1.0 / PERIOD_S)
                period = PERIOD_S
                deadline = time.monotonic() + period
                t0 = time.monotonic()
                skipped = 0
                skipped_at: list[tuple[float, int]] = []  # (perf time, slots)
                for cycle in range(warmup + cycles):
                    if cycle == warmup:
                        master.reset_records()
                        stamps.clear()
                        rtt.clear()
                        skipped = 0
                        skipped_at.clear()
                        cpu0 = time.thread_time()
                        wall0 = time.monotonic()
                        emulator_cpu0 = emulator.cpu_s()
                    delay = deadline - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    got, last = master.cycle(max(0.0, deadline + TPDO_DEADLINE * period
                                                 - time.monotonic()))
                    stamps.extend(got)
                    if last is not None and len(got) >= len(NODE_IDS):
                        rtt.append(last * 1e6)
                    master.fill_rpdos(cycle, time.monotonic() - t0)
                    master.send(master.rpdo_msgs)
                    deadline += period
                    late = time.monotonic() - deadline
                    if late > period:
                        skipped += int(late // period)
                        skipped_at.append((time.perf_counter(), int(late // period)))
                        deadline += int(late // period) * period
                time.sleep(0.01)
                while (msg := bus.recv(0.0)) is not None:
                    if msg.arbitration_id in TPDO_COBS:
                        master.stale_stamps.append(msg.timestamp)
                result["resp"] = _response_figures(master, stamps + master.stale_stamps)
                result["rtt"] = _percentiles(rtt)
                result["skipped"] = skipped
                result["skipped_at"] = skipped_at
                wall = time.monotonic() - wall0
                result["master_cpu_pct"] = 100.0 * (time.thread_time() - cpu0) / wall
                result["emulator_cpu_pct"] = 100.0 * (emulator.cpu_s() - emulator_cpu0) / wall

            watch = StallWatch()
            with watch if watch_machine else contextlib.nullcontext():
                thread = threading.Thread(target=loop, name="lean-master")
                thread.start()
                thread.join()
            reply = emulator.inject("stats")
            stats = dict(json.loads(reply.split(" ", 1)[1])) if reply.startswith("stats ") else {}
        finally:
            bus.shutdown()
    finally:
        emulator.stop()
    resp = result["resp"]
    # which missed cycles fell in a stall of the machine (perf_counter is the canaries'
    # clock; the SYNC times are wall-clock)
    offset = time.time() - time.perf_counter()
    window = 2 * PERIOD_S
    in_stalls = sum(1 for t in resp["missed_at"]
                    if watch.overlapping(t - offset - window, t - offset + window))
    in_stalls += sum(slots for t, slots in result["skipped_at"]
                     if watch.overlapping(t - (slots + 2) * PERIOD_S, t))
    return {
        "sync_to_last_tpdo_p50_us": resp["p50_us"],
        "sync_to_last_tpdo_p99_us": resp["p99_us"],
        "sync_to_last_tpdo_max_us": resp["max_us"],
        "realtime_cycles": resp["cycles"],
        "realtime_missed_cycles": resp["incomplete"] + resp["late"] + result["skipped"],
        "realtime_incomplete_cycles": resp["incomplete"],
        "realtime_late_cycles": resp["late"],
        "realtime_master_skipped_slots": float(result["skipped"]),
        "realtime_missed_in_machine_stalls": float(in_stalls),
        "realtime_machine_stalls": float(len(watch.stalls)),
        "realtime_machine_stall_max_ms": watch.longest_ms(),
        "realtime_round_trip_p50_us": result["rtt"]["p50"],
        "realtime_round_trip_p99_us": result["rtt"]["p99"],
        "realtime_round_trip_max_us": result["rtt"]["max"],
        "realtime_master_fifo": result["fifo"],
        "realtime_bench_cpu_pct": result["emulator_cpu_pct"],
        "realtime_bench_sync_response": stats.get("sync_response", {}),
        "realtime_bench_late_steps": stats.get("late_steps"),
        "realtime_bench_send_errors": stats.get("send_errors"),
    }


def lockstep(cycles: int = LOCKSTEP_CYCLES, interface: str = "marmlocal") -> dict[str, float]:
    """The lockstep emulator in process, cycles back to back, on ``interface``: ``marmlocal``
    (the emulator works in the sender's thread: its CPU is ours inside the sends) or
    ``virtual`` (the emulator's receive thread does it all: its CPU time)."""
    from slave_emulators.emulated_robot import EmulatedRobot

    channel = f"bench-emulator-{uuid.uuid4().hex[:8]}"
    emulator_bus = can.Bus(interface=interface, channel=channel, fd=True)
    master_bus = can.Bus(interface=interface, channel=channel, fd=True)
    try:
        with EmulatedRobot(CONFIG, emulator_bus, mode="lockstep") as emulator:
            master = LeanMaster(master_bus)
            master.wait_boot()
            master.nmt(0x01)
            master.reset_records()
            rx = next((t for t in emulator._threads if t.name == "emulator-rx"), None)
            if rx is not None:
                assert rx.ident is not None
                clock = time.pthread_getcpuclockid(rx.ident)

                def emulator_cpu() -> float:
                    return time.clock_gettime(clock)
            else:  # delivered in our thread: the emulator's work is inside our sends
                master.count_send_cpu = True

                def emulator_cpu() -> float:
                    return master.send_cpu_s
            sim_t = 0.0

            def run(n: int, first: int) -> int:
                nonlocal sim_t
                incomplete = 0
                for cycle in range(first, first + n):
                    got, _ = master.cycle(1.0)
                    if len(got) < len(NODE_IDS):
                        incomplete += 1
                    master.fill_rpdos(cycle, sim_t)
                    master.send(master.rpdo_msgs)
                    sim_t += PERIOD_S
                return incomplete

            run(100, 0)
            master.reset_records()
            cpu0 = emulator_cpu()
            t0 = time.perf_counter()
            incomplete = run(cycles, 100)
            wall = time.perf_counter() - t0
            cpu = emulator_cpu() - cpu0
    finally:
        master_bus.shutdown()
        emulator_bus.shutdown()
    return {
        "lockstep_cycle_us": wall / cycles * 1e6,
        "lockstep_realtime_factor": cycles * PERIOD_S / wall,
        "lockstep_bench_cpu_us": cpu / cycles * 1e6,
        "lockstep_cycles": float(cycles),
        "lockstep_incomplete_cycles": float(incomplete),
    }


def run(results: dict[str, Any], *, do_realtime: bool = True, do_lockstep: bool = True) -> None:
    """Run the emulator benchmark and add its figures (``emulator.*``) to ``results``."""
    load_before = os.getloadavg()
    figures: dict[str, Any] = {}
    if do_realtime:
        rt = realtime()
        figures.update({k: v for k, v in rt.items() if "machine" not in k})
        emulator_resp = rt["realtime_bench_sync_response"]
        print(f"   realtime, emulator in its own process, {SECONDS:g} s at "
              f"{1 / PERIOD_S:.0f} Hz, 18 drives enabled on sines: SYNC -> last of 23 TPDOs "
              f"sent p50 {rt['sync_to_last_tpdo_p50_us']:.0f} µs, p99 "
              f"{rt['sync_to_last_tpdo_p99_us']:.0f} µs, max "
              f"{rt['sync_to_last_tpdo_max_us']:.0f} µs; missed cycles "
              f"{rt['realtime_missed_cycles']:.0f} of {rt['realtime_cycles']:.0f} "
              f"({rt['realtime_incomplete_cycles']:.0f} incomplete, "
              f"{rt['realtime_late_cycles']:.0f} late, "
              f"{rt['realtime_master_skipped_slots']:.0f} slots skipped here); round trip "
              f"here p50 {rt['realtime_round_trip_p50_us']:.0f} µs p99 "
              f"{rt['realtime_round_trip_p99_us']:.0f} µs; emulator pick-up -> sent "
              f"p50 {emulator_resp.get('p50_us', 0):.0f} µs p99 "
              f"{emulator_resp.get('p99_us', 0):.0f} µs; emulator late physics steps "
              f"{rt['realtime_bench_late_steps']}; emulator process CPU "
              f"{rt['realtime_bench_cpu_pct']:.0f}% of one core", flush=True)
        if DIAGNOSTIC_SECONDS > 0:
            diag = realtime(DIAGNOSTIC_SECONDS, watch_machine=True)
            figures["diagnostic_cycles"] = diag["realtime_cycles"]
            figures["diagnostic_missed_cycles"] = diag["realtime_missed_cycles"]
            for key in ("missed_in_machine_stalls", "machine_stalls", "machine_stall_max_ms"):
                figures[f"diagnostic_{key}"] = diag[f"realtime_{key}"]
            print(f"   diagnostic, the same for {DIAGNOSTIC_SECONDS:g} s with a canary per CPU "
                  f"at SCHED_FIFO 60 (which disturbs it): missed cycles "
                  f"{diag['realtime_missed_cycles']:.0f} of {diag['realtime_cycles']:.0f}, "
                  f"{diag['realtime_missed_in_machine_stalls']:.0f} of them in a stall of the "
                  f"machine (the canaries woke > 0.5 ms late {diag['realtime_machine_stalls']:.0f}"
                  f" times, the longest {diag['realtime_machine_stall_max_ms']:.1f} ms)",
                  flush=True)
    if do_lockstep:
        lk = lockstep()
        figures.update(lk)
        print(f"   lockstep, in process on marmlocal (as marmctl server --sim), "
              f"{LOCKSTEP_CYCLES} cycles: {lk['lockstep_cycle_us']:.0f} µs wall per 2 ms "
              f"cycle with the lean master ({lk['lockstep_realtime_factor']:.2f}× real time), "
              f"emulator {lk['lockstep_bench_cpu_us']:.0f} µs CPU per cycle; "
              f"{lk['lockstep_incomplete_cycles']:.0f} incomplete", flush=True)
        lv = lockstep(interface="virtual")
        figures.update({k.replace("lockstep_", "lockstep_virtual_"): v for k, v in lv.items()})
        print(f"   lockstep, in process on python-can's virtual bus, {LOCKSTEP_CYCLES} cycles: "
              f"{lv['lockstep_cycle_us']:.0f} µs wall per cycle "
              f"({lv['lockstep_realtime_factor']:.2f}× real time), emulator receive thread "
              f"{lv['lockstep_bench_cpu_us']:.0f} µs CPU per cycle; "
              f"{lv['lockstep_incomplete_cycles']:.0f} incomplete", flush=True)
    load_after = os.getloadavg()
    figures["load_avg_1min_before"] = load_before[0]
    figures["load_avg_1min_after"] = load_after[0]
    print(f"   load average (1 min) before {load_before[0]:.2f}, after {load_after[0]:.2f} "
          f"({os.cpu_count()} CPUs)", flush=True)
    for key, value in figures.items():
        results[f"emulator.{key}"] = value


def main(argv: list[str]) -> None:
    """``python -m bench.bench_emulator``: run, print, merge into .bench/results.json."""
    results: dict[str, Any] = {}
    run(results, do_realtime="--lockstep-only" not in argv,
        do_lockstep="--realtime-only" not in argv)
    write_results(results)
    print(json.dumps(results, indent=2, sort_keys=True))


if __name__ == "__main__":
    main(sys.argv[1:])
