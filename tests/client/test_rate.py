"""Rate: absolute deadlines, no drift, missed ticks skipped (fake clock)."""

from __future__ import annotations

import pytest

from marmctl.client import Rate


class FakeClock:
    def __init__(self) -> None:
        self.now = 10.0
        self.slept: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, dt: float) -> None:
        self.slept.append(dt)
        self.now += dt


def test_sleeps_to_absolute_deadlines_without_drift() -> None:
    clock = FakeClock()
    rate = Rate(0.004, clock=clock, sleep=clock.sleep)
    for _ in range(1000):
        clock.now += 0.001  # the work
        assert rate.sleep() == 0.0
    assert clock.now == pytest.approx(10.0 + 1000 * 0.004)
    assert rate.ticks == 1000 and rate.overruns == 0


def test_a_short_hiccup_is_caught_up_keeping_the_long_run_rate() -> None:
    clock = FakeClock()
    rate = Rate(0.004, clock=clock, sleep=clock.sleep)
    clock.now += 0.015  # 11 ms late for the first deadline (10.004)
    assert rate.sleep() == pytest.approx(0.011)
    assert rate.sleep() == pytest.approx(0.007)  # 10.008 passed: at once
    assert rate.sleep() == pytest.approx(0.003)  # 10.012 passed: at once
    assert rate.sleep() == 0.0  # 10.016: sleeps again
    assert clock.now == pytest.approx(10.016)
    assert rate.late == 3 and rate.overruns == 0
    for _ in range(96):
        rate.sleep()
    assert clock.now == pytest.approx(10.0 + 100 * 0.004)  # 100 ticks in 100 periods


def test_a_long_stall_skips_instead_of_bursting() -> None:
    clock = FakeClock()
    rate = Rate(0.004, clock=clock, sleep=clock.sleep)
    clock.now += 0.034  # 30 ms late: 7.5 periods
    rate.sleep()
    assert rate.overruns == 7
    assert rate.deadline == pytest.approx(10.036)  # the next one, in the future
    assert rate.sleep() == 0.0 and clock.now == pytest.approx(10.036)
    never = Rate(0.004, max_lag_periods=0, clock=clock, sleep=clock.sleep)
    clock.now += 0.007  # late by 3 ms: the next deadline (now + 1 ms) is kept
    never.sleep()
    assert never.overruns == 0
    clock.now += 0.006  # 10.049: the deadline 10.048 has passed too: skipped
    never.sleep()
    assert never.overruns == 1 and never.deadline == pytest.approx(10.052)


def test_bad_period() -> None:
    with pytest.raises(ValueError):
        Rate(0.0)
    with pytest.raises(ValueError):
        Rate(float("nan"))
    with pytest.raises(ValueError):
        Rate(0.004, max_lag_periods=-1)
