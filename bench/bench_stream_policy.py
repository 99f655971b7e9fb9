"""The reference stream's catch-up policy against the one ``marmctl move`` and the GUI
used before (a replay on a fake clock: the figures are the policy's, not the machine's).

Before, ``move`` and the GUI slept with :class:`marmctl.client.Rate` and caught up in a
burst of up to ``max_lag_periods_for(period, 100)`` references (26 at 3 ms, 1 at 2 ms);
now every loop runs on :class:`marmctl.control.stream.ReferenceStream`, which catches up
gradually (never two references closer than 0.99 x 2.0 ms nor 55 % of the period). For a
few stall patterns it prints what the server's rate check sees: the rolling mean of the
reference period over 100 intervals (min / max), the closest two references, the
long-run mean period, and ticks skipped.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from marmctl.client import Rate
from marmctl.control.stream import CatchUpPolicy, Schedule
from marmctl.protocol.messages import PERIOD_MIN_S

WINDOW = 100
WORK_S = 0.0003  #: the loop's own work per period


class _Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now

    def sleep(self, dt: float) -> None:
        self.now += dt


def _old_max_lag(period_s: float) -> float:
    """``cli.motion.max_lag_periods_for(period_s, 100)`` as it was."""
    budget = WINDOW * (1.0 - PERIOD_MIN_S / period_s) * 0.8
    return float(max(1, min(math.floor(budget), math.floor(0.1 / period_s))))


def _replay(policy: str, period_s: float, n: int, stalls: dict[int, float]
            ) -> tuple[np.ndarray, int]:
    """The send times, and the ticks skipped."""
    clock = _Clock()
    sends: list[float] = []
    if policy == "burst":
        rate = Rate(period_s, max_lag_periods=_old_max_lag(period_s), clock=clock,
                    sleep=clock.sleep)
        for k in range(n):
            sends.append(clock.now)
            clock.now += WORK_S + stalls.get(k, 0.0)
            rate.sleep()
        return np.asarray(sends), rate.overruns
    sched = Schedule(CatchUpPolicy.for_period(period_s), clock=clock, sleep=clock.sleep)
    for k in range(n):
        sends.append(clock.now)
        clock.now += WORK_S + stalls.get(k, 0.0)
        sched.wait()
    return np.asarray(sends), sched.overruns


def _figures(sends: np.ndarray, skipped: int) -> dict[str, Any]:
    gaps = np.diff(sends)
    csum = np.concatenate(([0.0], np.cumsum(gaps)))
    rolling = (csum[WINDOW:] - csum[:-WINDOW]) / WINDOW
    return {"rolling_min_ms": float(rolling.min() * 1e3),
            "rolling_max_ms": float(rolling.max() * 1e3),
            "closest_ms": float(gaps.min() * 1e3),
            "mean_ms": float(gaps.mean() * 1e3), "skipped": skipped,
            "in_band": bool(rolling.min() >= 0.98 * PERIOD_MIN_S
                            and rolling.max() <= 1.02 / 225.0)}


SCENARIOS: dict[str, tuple[float, int, dict[int, float]]] = {
    "3ms_one_40ms_stall": (0.003, 2000, {500: 0.040}),
    "3ms_15ms_every_150": (0.003, 3000, {k: 0.015 for k in range(100, 3000, 150)}),
    "4ms_one_40ms_stall": (0.004, 2000, {500: 0.040}),
    "2ms_7ms_every_230": (0.002, 4000, {k: 0.007 for k in range(100, 4000, 230)}),
}


def run(results: dict[str, Any]) -> None:
    """Print and record the figures of every scenario under both policies."""
    out: dict[str, Any] = {}
    print(f"{'scenario':<22} {'policy':<8} {'rolling ms':>14} {'closest ms':>11} "
          f"{'mean ms':>8} {'skipped':>7}  band")
    for name, (period, n, stalls) in SCENARIOS.items():
        for policy in ("burst", "gradual"):
            f = _figures(*_replay(policy, period, n, stalls))
            out[f"{name}/{policy}"] = f
            print(f"{name:<22} {policy:<8} {f['rolling_min_ms']:6.3f}-"
                  f"{f['rolling_max_ms']:6.3f} {f['closest_ms']:11.3f} {f['mean_ms']:8.4f}"
                  f" {f['skipped']:7d}  {'in' if f['in_band'] else 'OUT'}")
    results["stream_policy"] = out


if __name__ == "__main__":
    run({})
