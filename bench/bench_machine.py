"""What this machine charges for a short burst of Python work after a sleep.

A cyclic thread sleeps most of its period and wakes for a few hundred microseconds of
work. On a shared VM the same work costs more right after a sleep than back to back
(caches and branch predictors refilled, the vCPU woken). This measures it on one piece
of the server's per-cycle work, the decode of an 18-motor SET_MOTOR_REFS datagram, so
that the CPU figures of the other benchmarks can be read against this machine:

* ``machine.decode_back_to_back_us``: median thread CPU time of one decode, in a loop;
* ``machine.decode_after_sleep_us``: the same, each decode after a 2 ms sleep (the
  rhythm of a 500 Hz loop);
* ``machine.wake_cost_factor``: the ratio of the two.

:class:`StallWatch` is this machine's other floor, for the benchmarks that count missed
cycles (``bench_master``): one canary process per CPU, pinned to it at SCHED_FIFO 60 (above
every thread of ours), wakes every millisecond and notes each time it woke more than
0.5 ms late. Nothing of ours can delay it, so such a stall is the machine's (the
hypervisor took the vCPU, an interrupt storm); a missed cycle during one is the machine's
too.

Run: ``python -m bench.bench_machine`` (or ``python -m bench machine``). Benchmarks
measure, they never assert.
"""

from __future__ import annotations

import contextlib
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Iterable
from types import TracebackType
from typing import Any

from bench import write_results
from marmctl.protocol import messages as m
from marmctl.protocol.codec import Codec

_CANARY = r"""
import json, os, sys, threading, time
cpu, period, floor = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
try:
    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(60))
except (AttributeError, OSError):
    pass
stop = threading.Event()
def wait_for_eof():
    sys.stdin.read()
    stop.set()
threading.Thread(target=wait_for_eof, daemon=True).start()
stalls = []
clock = time.perf_counter
print("ready", flush=True)
deadline = clock() + period
while not stop.is_set():
    delay = deadline - clock()
    if delay > 0:
        time.sleep(delay)
    now = clock()
    if now - deadline > floor:
        stalls.append((deadline, now))
        deadline = now
    deadline += period
print(json.dumps(stalls), flush=True)
"""


class StallWatch:
    """Stalls of this machine while the block runs: ``(start, end, cpu)`` in
    ``time.perf_counter`` seconds (the same clock in every process), in :attr:`stalls`
    after the block. Without SCHED_FIFO or affinity (not permitted), the canaries still
    run and see more: then a stall may be ours as well."""

    def __init__(self, period_s: float = 0.001, floor_s: float = 0.0005) -> None:
        self.period_s = period_s
        self.floor_s = floor_s
        self.stalls: list[tuple[float, float, int]] = []
        self._procs: list[tuple[int, subprocess.Popen[str]]] = []

    def __enter__(self) -> StallWatch:
        for cpu in sorted(os.sched_getaffinity(0)):
            proc = subprocess.Popen(
                [sys.executable, "-c", _CANARY, str(cpu), str(self.period_s),
                 str(self.floor_s)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                text=True)
            self._procs.append((cpu, proc))
        for _cpu, proc in self._procs:
            assert proc.stdout is not None
            proc.stdout.readline()  # "ready"
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        for cpu, proc in self._procs:
            try:
                out, _ = proc.communicate("", timeout=10)
                self.stalls += [(a, b, cpu) for a, b in json.loads(out or "[]")]
            except (subprocess.TimeoutExpired, ValueError):
                proc.kill()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(5)
        self.stalls.sort()

    def overlapping(self, start: float, end: float) -> bool:
        """Some stall overlaps [start, end]."""
        return any(a <= end and b >= start for a, b, _cpu in self.stalls)

    def longest_ms(self) -> float:
        return max(((b - a) * 1e3 for a, b, _cpu in self.stalls), default=0.0)


def attribute_misses(watch: StallWatch, missed_at: Iterable[Any], period_s: float
                     ) -> dict[str, int]:
    """The missed cycles of a cyclic exchange's ``stats.missed_at``, split by cause:
    ``machine`` (a stall of the machine overlaps the two periods around the SYNC of an
    incomplete cycle, or the time skipped slots cover before the loop noticed), else
    ``master`` (slots the master skipped) or ``nodes`` (a TPDO late or missing)."""
    split = {"machine": 0, "master": 0, "nodes": 0}
    for t, slots, skipped in missed_at:
        before = (slots + 2) * period_s if skipped else 2 * period_s
        if watch.overlapping(t - before, t + 2 * period_s):
            split["machine"] += slots
        else:
            split["master" if skipped else "nodes"] += slots
    return split


SAMPLES = 2000
SLEEP_S = 0.002
MOTORS = (11, 12, 13, 14, 15, 16, 21, 22, 23, 24, 25, 26, 31, 32, 33, 34, 35, 36)


def _decode_cpu_us(sleep_s: float) -> float:
    """Median thread CPU time (µs) of one decode, each after ``sleep_s`` (0: none)."""
    records = m.make_records(m.MOTOR_REF_DTYPE, len(MOTORS), motor_id=MOTORS,
                             control_mode=m.ControlMode.POSITION, position_ref_rad=0.1)
    codec = Codec()
    datagram = codec.encode(m.SetMotorRefs(m.RefFlag.MULTI_REF, records), seq=1,
                            session_id=1, timestamp_s=0.0)
    decode, cpu, sleep = codec.decode, time.thread_time, time.sleep
    for _ in range(100):
        decode(datagram)
    samples = []
    for _ in range(SAMPLES):
        if sleep_s:
            sleep(sleep_s)
        t0 = cpu()
        decode(datagram)
        samples.append(cpu() - t0)
    return statistics.median(samples) * 1e6


def run(results: dict[str, Any]) -> None:
    """Add the ``machine.*`` figures to ``results``."""
    warm = _decode_cpu_us(0.0)
    woken = _decode_cpu_us(SLEEP_S)
    results["machine.decode_back_to_back_us"] = warm
    results["machine.decode_after_sleep_us"] = woken
    results["machine.wake_cost_factor"] = woken / warm if warm > 0 else float("nan")
    print(f"   decode of an 18-motor SET_MOTOR_REFS: {warm:.1f} µs CPU back to back, "
          f"{woken:.1f} µs after a {SLEEP_S * 1e3:g} ms sleep "
          f"({results['machine.wake_cost_factor']:.1f}×: what a cyclic thread's work "
          "costs here after it slept)", flush=True)


def main() -> None:
    results: dict[str, Any] = {}
    run(results)
    write_results(results)


if __name__ == "__main__":
    main()
