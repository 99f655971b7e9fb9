"""The one catch-up policy of the reference stream, on a fake clock (no client needed:
the schedule is the stream's timing, and it is pure but for the clock)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marmctl.control.stream import CatchUpPolicy, Schedule


class FakeClock:
    """Time moves only when the loop works (``work``) or sleeps."""

    def __init__(self) -> None:
        self.now = 50.0
        self.slept: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, dt: float) -> None:
        assert dt > 0
        self.slept.append(dt)
        self.now += dt

    def work(self, dt: float) -> None:
        self.now += dt


def run(period_s: float, n: int, work_s: float, stalls: dict[int, float],
        max_lag_periods: float = 25.0, work_before_send_s: float = 0.0
        ) -> tuple[Schedule, np.ndarray]:
    """A loop that works ``work_before_send_s`` (computing the reference, as
    ``ReferenceStream.control``'s callback does), sends, works ``work_s`` (and a stall),
    then waits: the send times (the stream's)."""
    clock = FakeClock()
    sched = Schedule(CatchUpPolicy.for_period(period_s, max_lag_periods), clock=clock,
                     sleep=clock.sleep)
    sends: list[float] = []
    for k in range(n):
        clock.work(work_before_send_s)
        sends.append(clock.now)
        clock.work(work_s + stalls.get(k, 0.0))
        sched.wait()
    return sched, np.asarray(sends)


def test_the_policy_at_the_periods_of_the_band() -> None:
    assert CatchUpPolicy.for_period(0.004).min_interval_s == pytest.approx(0.0022)
    assert CatchUpPolicy.for_period(0.003).min_interval_s == pytest.approx(0.00198)
    assert CatchUpPolicy.for_period(0.002).min_interval_s == pytest.approx(0.00198)
    # a period faster than the floor is never slowed by it
    assert CatchUpPolicy.for_period(0.001).min_interval_s == pytest.approx(0.001)
    assert CatchUpPolicy.for_period(0.004).max_lag_periods == 25.0
    for bad in (0.0, -0.004, math.nan, math.inf):
        with pytest.raises(ValueError):
            CatchUpPolicy.for_period(bad)
    with pytest.raises(ValueError):
        CatchUpPolicy.for_period(0.004, max_lag_periods=-1)


def test_schedule_is_a_pure_decision() -> None:
    policy = CatchUpPolicy.for_period(0.004)
    # on time: wake at the deadline
    assert policy.schedule(10.0, 10.003, 9.999) == (pytest.approx(10.003), 0)
    # late: at once, but not closer than 2.2 ms to the last reference
    wake, missed = policy.schedule(10.010, 10.004, 10.009)
    assert wake == pytest.approx(10.0112) and missed == 0
    wake, missed = policy.schedule(10.010, 10.004, 10.000)
    assert wake == pytest.approx(10.004) and missed == 0  # passed: no sleep at all
    # more than 25 periods late: the missed ticks are skipped
    wake, missed = policy.schedule(10.5, 10.004, 10.0)
    assert missed == math.floor(0.496 / 0.004) == 124
    assert wake == pytest.approx(10.004 + 124 * 0.004)


def test_on_time_the_deadlines_are_absolute_and_do_not_drift() -> None:
    sched, sends = run(0.004, 1000, 0.0013, {})
    assert np.diff(sends) == pytest.approx(np.full(999, 0.004))
    assert sends[-1] - sends[0] == pytest.approx(999 * 0.004, abs=1e-9)
    assert sched.late == 0 and sched.overruns == 0 and sched.tick == 1000


def test_a_hold_up_is_caught_up_gradually_keeping_the_long_run_rate() -> None:
    sched, sends = run(0.004, 300, 0.0005, {100: 0.040})
    gaps = np.diff(sends)
    assert gaps.max() == pytest.approx(0.0405)
    assert gaps[101:].min() >= 0.0022 - 1e-12  # never a burst
    assert np.count_nonzero(gaps[101:] < 0.004 - 1e-9) > 0  # it did catch up
    assert gaps[-50:] == pytest.approx(np.full(50, 0.004))  # back on the grid
    assert sends[-1] - sends[0] == pytest.approx(299 * 0.004, abs=1e-9)
    assert sched.late > 0 and sched.overruns == 0
    # the server's rolling mean (window 100) never leaves 2.0-4.44 ms
    csum = np.concatenate(([0.0], np.cumsum(gaps)))
    rolling = (csum[100:] - csum[:-100]) / 100
    assert rolling.min() >= 0.002 and rolling.max() <= 1 / 225


def test_at_2_ms_there_is_no_burst_the_stream_runs_late_instead() -> None:
    sched, sends = run(0.002, 400, 0.0003, {150: 0.010})
    gaps = np.diff(sends)
    assert gaps.min() >= 0.00198 - 1e-12
    assert sched.overruns == 0
    # 1 % faster than the period at most: the 10 ms are still being made up at the end
    assert sends[-1] - sends[0] > 399 * 0.002


def test_the_work_before_each_send_does_not_slow_a_2_ms_stream() -> None:
    """The spacing is between the ticks' starts: counted from the last send, the 0.8 ms
    spent on each reference before its send added to every interval (360 Hz for good,
    the demo's trajectory tripped the rate check)."""
    sched, sends = run(0.002, 2000, 0.0002, {}, work_before_send_s=0.0008)
    assert np.diff(sends) == pytest.approx(np.full(1999, 0.002))
    assert sched.late == 0 and sched.overruns == 0
    # held up once: made up at 1 % a period, never closer than 1.98 ms, nothing skipped
    sched, sends = run(0.002, 2000, 0.0002, {500: 0.010}, work_before_send_s=0.0008)
    gaps = np.diff(sends)
    assert gaps.min() >= 0.00198 - 1e-12 and sched.overruns == 0
    assert gaps[-100:] == pytest.approx(np.full(100, 0.002))  # back on the grid
    assert sends[-1] - sends[0] == pytest.approx(1999 * 0.002, abs=1e-9)


def test_a_stall_beyond_the_lag_limit_skips_the_missed_ticks() -> None:
    sched, sends = run(0.004, 50, 0.0005, {10: 0.5})
    assert sched.overruns == math.floor((0.5 + 0.0005 - 0.004) / 0.004)
    # the schedule goes on from the skipped ticks: t = tick * period stays the
    # stream's time (what the application's reference is a function of)
    assert sched.tick == 50 + sched.overruns
    gaps = np.diff(sends)
    assert gaps[11:].min() >= 0.0022 - 1e-12
    assert gaps[-10:] == pytest.approx(np.full(10, 0.004))


def test_no_catch_up_with_a_zero_lag_limit() -> None:
    sched, sends = run(0.004, 40, 0.0005, {5: 0.0105}, max_lag_periods=0.0)
    # 7 ms late for the next deadline: the whole period missed is skipped, the rest
    # (3 ms) goes out at once, the next one 2.2 ms later, then back on the grid
    assert sched.overruns == 1
    gaps = np.diff(sends)
    assert gaps[5] == pytest.approx(0.011)
    assert gaps[6] == pytest.approx(0.0022)
    assert gaps[8:] == pytest.approx(np.full(31, 0.004))
    assert sends[-1] - sends[0] == pytest.approx(40 * 0.004, abs=1e-9)  # one tick fewer


def test_restart_begins_a_new_grid_from_now() -> None:
    clock = FakeClock()
    sched = Schedule(CatchUpPolicy.for_period(0.003), clock=clock, sleep=clock.sleep)
    clock.work(1.0)
    sched.start()
    start = clock.now
    sched.wait()
    assert sched.tick == 1 and clock.now == pytest.approx(start + 0.003)
