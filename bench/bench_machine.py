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

Run: ``python -m bench.bench_machine`` (or ``python -m bench machine``). Benchmarks
measure, they never assert.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

from bench import write_results
from marmctl.protocol import messages as m
from marmctl.protocol.codec import Codec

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
