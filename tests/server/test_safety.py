"""The paper's two safety checks, driven by a fake clock."""

from __future__ import annotations

import math
import random
from typing import Any

import pytest

from marmctl.server.safety import (
    BAND_TOLERANCE,
    CommBreakWatchdog,
    ReferenceRateMonitor,
)


def feed(monitor: ReferenceRateMonitor, period_s: float, count: int, start: float = 0.0):
    trips = []
    now = start
    for _ in range(count):
        trip = monitor.on_reference(now)
        if trip is not None:
            trips.append(trip)
        now += period_s
    return trips, now


@pytest.mark.parametrize("rate_hz", [225.0, 300.0, 500.0])
def test_allowed_rates_never_trip(rate_hz: float) -> None:
    trips, _ = feed(ReferenceRateMonitor(window=100), 1.0 / rate_hz, 1000)
    assert trips == []


@pytest.mark.parametrize("rate_hz", [200.0, 600.0])
def test_out_of_band_rate_trips_exactly_when_the_window_fills(rate_hz: float) -> None:
    monitor = ReferenceRateMonitor(window=100)
    now = 0.0
    first_trip_at = None
    for i in range(300):
        if monitor.on_reference(now) is not None and first_trip_at is None:
            first_trip_at = i
        now += 1.0 / rate_hz
    # Sample 0 opens the first interval: the window holds 100 intervals at sample 100.
    assert first_trip_at == 100
    assert monitor.mean_period_s == pytest.approx(1.0 / rate_hz)


def test_jittered_500hz_stream_with_random_intervals_stays_in_band() -> None:
    # Figure 7 of the paper: 2 ms samples drawn at random around the period.
    rng = random.Random(7)
    monitor = ReferenceRateMonitor(window=100)
    now = 0.0
    for _ in range(2000):
        assert monitor.on_reference(now) is None
        now += rng.uniform(0.0015, 0.0035)


def test_short_burst_of_slow_samples_is_absorbed_by_the_window() -> None:
    monitor = ReferenceRateMonitor(window=100)
    _, now = feed(monitor, 0.003, 200)
    trips, _ = feed(monitor, 0.008, 5, start=now)
    assert trips == []


def rate_client_arrivals(period_s: float, count: int, hiccups: dict[int, float],
                         rng: random.Random) -> list[float]:
    """Send times of a client loop on :class:`marmctl.client.Rate` (default catch-up)
    whose work takes 50-150 us, stalled by ``hiccups[i]`` seconds before sample ``i``."""
    from marmctl.client import Rate

    clock = [100.0]

    def sleep(dt: float) -> None:
        clock[0] += dt

    rate = Rate(period_s, clock=lambda: clock[0], sleep=sleep)
    out = []
    for i in range(count):
        clock[0] += hiccups.get(i, 0.0)
        out.append(clock[0])
        clock[0] += rng.uniform(50e-6, 150e-6)
        rate.sleep()
    return out


def lowest_mean_without_a_trip(arrivals: list[float], on_full_window: Any = None) -> float:
    """Feed a window-100 monitor; no arrival may trip it. The lowest rolling mean of its
    full windows (``on_full_window(monitor)`` runs at each)."""
    monitor = ReferenceRateMonitor(window=100)
    lowest = math.inf
    for now in arrivals:
        assert monitor.on_reference(now) is None
        if monitor.window_full:
            lowest = min(lowest, monitor.mean_period_s or math.inf)
            if on_full_window is not None:
                on_full_window(monitor)
    return lowest


def test_rate_catch_up_after_a_hiccup_at_the_band_edge_does_not_trip() -> None:
    # A 2.0 ms client stalled for 7 ms now and then catches up (Rate): while the late
    # sample opens the window the rolling mean is 2.0 - 7/100 = 1.93 ms, beyond a 2 %
    # tolerance; the fitted period of the same window stays at 2.0 ms.
    rng = random.Random(3)
    arrivals = rate_client_arrivals(0.002, 3000, {i: 0.007 for i in range(150, 3000, 230)},
                                    rng)
    def fit_stays_at_the_period(monitor: ReferenceRateMonitor) -> None:
        fitted = monitor.fitted_period_s()
        assert fitted is not None and abs(fitted - 0.002) < 0.002 * 0.01

    lowest = lowest_mean_without_a_trip(arrivals, fit_stays_at_the_period)
    assert lowest < 0.002 * (1 - BAND_TOLERANCE)  # the paper's mean alone would trip


@pytest.mark.parametrize(("extra_s", "stretch"), [(0.0001, 40), (0.0002, 30), (0.0003, 26),
                                                 (0.001, 8), (0.0015, 5)])
def test_a_starved_rate_client_at_the_fast_edge_never_trips(extra_s: float,
                                                             stretch: int) -> None:
    # A 2.0 ms Rate client starved for a while: every iteration takes the period plus a
    # little, its lag grows until Rate catches up (or skips), then it runs on time again;
    # single stalls of up to 12 ms besides. Its windows are never shorter than 96
    # periods (Rate's 3 periods of lag plus a stall inside one iteration), inside the
    # fast edge's 4.5 periods: nothing trips. (The loaded bench of 2026-12-25 03:43 had 7
    # trips of this kind in 600 s with the 2 % tolerance alone.)
    rng = random.Random(int(extra_s * 1e6) + stretch)
    hiccups = {i: 0.002 + extra_s for i in range(300, 300 + stretch)}
    hiccups.update({rng.randint(500, 1100): rng.uniform(0.001, 0.012) for _ in range(6)})
    arrivals = rate_client_arrivals(0.002, 1300, hiccups, rng)
    assert lowest_mean_without_a_trip(arrivals) >= 0.002 * (1 - 4 / 100) - 1e-9


@pytest.mark.parametrize("period_s", [0.0019, 0.0046])
def test_steady_streams_just_outside_the_band_trip_when_the_window_fills(
        period_s: float) -> None:
    rng = random.Random(5)
    arrivals = rate_client_arrivals(period_s, 400, {}, rng)
    monitor = ReferenceRateMonitor(window=100)
    trips = [(i, t) for i, now in enumerate(arrivals)
             if (t := monitor.on_reference(now)) is not None]
    assert trips and trips[0][0] == 100
    trip = trips[0][1]
    assert trip.mean_period_s == pytest.approx(period_s, rel=0.01)
    assert trip.fitted_period_s == pytest.approx(period_s, rel=0.01)
    assert "least-squares fit" in trip.describe()


def test_a_slowed_down_stream_trips_although_it_started_fast() -> None:
    # degradation: 2.5 ms, then the client slows to 6 ms; both figures follow the rate
    monitor = ReferenceRateMonitor(window=100)
    _, now = feed(monitor, 0.0025, 300)
    trips, _ = feed(monitor, 0.006, 200, start=now)
    assert trips


def test_reset_forgets_the_window() -> None:
    monitor = ReferenceRateMonitor(window=10)
    feed(monitor, 0.01, 50)
    monitor.reset()
    assert monitor.samples == 0
    assert monitor.mean_period_s is None
    trips, _ = feed(monitor, 0.003, 50)
    assert trips == []


def test_window_size_is_validated() -> None:
    with pytest.raises(ValueError, match="at least 2"):
        ReferenceRateMonitor(window=1)


def test_comm_break_trips_after_period_plus_threshold_once() -> None:
    wd = CommBreakWatchdog(period_s=0.002, threshold_s=0.010)
    assert wd.poll(0.0) is None  # disarmed: nothing expected
    wd.arm(1.0)
    assert wd.deadline() == pytest.approx(1.012)
    assert wd.poll(1.0119) is None
    trip = wd.poll(1.0121)
    assert trip is not None
    assert trip.silence_s == pytest.approx(0.0121)
    assert "communication break" in trip.describe()
    assert wd.poll(2.0) is None  # reported once, then disarmed
    assert not wd.armed


def test_references_keep_the_watchdog_quiet() -> None:
    wd = CommBreakWatchdog(period_s=0.004)
    wd.arm(0.0)
    now = 0.0
    for _ in range(1000):
        now += 0.004
        wd.on_reference(now)
        assert wd.poll(now + 0.0139) is None
