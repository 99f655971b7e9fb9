"""The sans-IO chaos link with a fake clock: loss rates, bursts, delay and jitter bounds,
duplication, reordering, outages, determinism."""

from __future__ import annotations

import itertools
import math
import statistics

import pytest

from marmctl.chaos import PROFILES, ChaosLink, ChaosProfile, profile_named

N = 100_000
PERIOD_S = 0.002  # one datagram every 2 ms, as the references at 500 Hz


def run(profile: ChaosProfile, n: int = N, seed: int = 7) -> tuple[ChaosLink[int], list]:
    link: ChaosLink[int] = ChaosLink(profile, seed)
    fates = [link.decide(i * PERIOD_S) for i in range(n)]
    return link, fates


def tolerance(p: float, n: int = N) -> float:
    """Five standard deviations of a binomial proportion."""
    return 5 * math.sqrt(p * (1 - p) / n)


@pytest.mark.parametrize("p", [0.01, 0.05, 0.20, 0.5])
def test_random_loss_rate_within_tolerance(p: float) -> None:
    link, fates = run(ChaosProfile(loss=p))
    lost = sum(f.dropped for f in fates) / N
    assert abs(lost - p) < tolerance(p), lost
    assert link.counters.dropped_loss == sum(f.dropped for f in fates)
    assert link.counters.offered == N and link.counters.delivered == N - link.counters.dropped
    assert all(f.cause == "loss" for f in fates if f.dropped)


def test_named_profiles() -> None:
    assert set(PROFILES) >= {"clean", "lossy5", "loss20", "bursty", "wan"}
    assert PROFILES["lossy5"].loss == 0.05 and PROFILES["lossy5"].jitter_s == 0.001
    assert PROFILES["loss20"].loss == 0.20
    assert (PROFILES["wan"].delay_s, PROFILES["wan"].jitter_s) == (0.005, 0.002)
    assert PROFILES["clean"].describe() == "clean"
    assert "loss=0.05" in PROFILES["lossy5"].describe()
    assert profile_named("bursty") is PROFILES["bursty"]
    with pytest.raises(KeyError, match="known: clean"):
        profile_named("nope")
    _, fates = run(PROFILES["clean"], 1000)
    assert all(f.copies == 1 and f.deliver_at == i * PERIOD_S for i, f in enumerate(fates))


def _runs(fates: list) -> list[int]:
    runs, cur = [], 0
    for f in fates:
        if f.dropped:
            cur += 1
        elif cur:
            runs.append(cur)
            cur = 0
    return runs


def test_gilbert_elliott_bursts() -> None:
    prof = PROFILES["bursty"]
    link, fates = run(prof)
    lost = sum(f.dropped for f in fates) / N
    assert abs(lost - prof.mean_loss) < tolerance(prof.mean_loss) * 3, (lost, prof.mean_loss)
    runs = _runs(fates)
    mean_burst = statistics.fmean(runs)
    assert 3.2 < mean_burst < 4.8  # 1 / burst_exit = 4
    assert max(runs) >= 15  # long bursts happen
    assert all(f.cause == "burst" for f in fates if f.dropped)
    # the same loss rate at random gives far shorter runs
    _, iid = run(ChaosProfile(loss=prof.mean_loss))
    assert statistics.fmean(_runs(iid)) < 1.2 < mean_burst
    assert link.counters.bad_state == link.counters.dropped_burst  # burst_loss = 1


def test_gilbert_elliott_with_partial_loss_in_both_states() -> None:
    prof = ChaosProfile(burst_enter=0.05, burst_exit=0.2, burst_loss=0.5,
                        burst_loss_good=0.01)
    bad = 0.05 / 0.25
    assert prof.mean_loss == pytest.approx(bad * 0.5 + (1 - bad) * 0.01)
    _, fates = run(prof)
    assert abs(sum(f.dropped for f in fates) / N - prof.mean_loss) < 0.01


def test_delay_and_uniform_jitter_bounds() -> None:
    prof = ChaosProfile(delay_s=0.005, jitter_s=0.002)
    _, fates = run(prof)
    lat = [f.deliver_at - i * PERIOD_S for i, f in enumerate(fates)]
    assert min(lat) >= 0.005 - 1e-12 and max(lat) <= 0.007 + 1e-12
    assert statistics.fmean(lat) == pytest.approx(0.006, abs=2e-5)
    assert statistics.pstdev(lat) == pytest.approx(0.002 / math.sqrt(12), rel=0.02)


def test_normal_jitter_is_half_normal_and_capped() -> None:
    prof = ChaosProfile(delay_s=0.001, jitter_s=0.0005, jitter_dist="normal")
    _, fates = run(prof)
    extra = [f.deliver_at - i * PERIOD_S - 0.001 for i, f in enumerate(fates)]
    assert min(extra) >= -1e-12 and max(extra) <= 4 * 0.0005 + 1e-12
    assert statistics.fmean(extra) == pytest.approx(0.0005 * math.sqrt(2 / math.pi),
                                                    rel=0.02)


def test_duplication() -> None:
    link, fates = run(ChaosProfile(duplicate=0.1))
    dup = sum(f.copies == 2 for f in fates) / N
    assert abs(dup - 0.1) < tolerance(0.1)
    assert link.counters.duplicated == sum(f.copies == 2 for f in fates)
    assert link.counters.delivered == N + link.counters.duplicated


def test_reordering_is_observed_through_the_queue() -> None:
    link: ChaosLink[int] = ChaosLink(ChaosProfile(reorder=0.05, reorder_s=0.005), seed=3)
    delivered: list[int] = []
    n = 20_000
    for i in range(n):
        now = i * PERIOD_S
        delivered += link.pop_due(now)
        link.submit(i, now)
    delivered += link.pop_due(math.inf)
    assert sorted(delivered) == list(range(n))  # nothing lost, nothing duplicated
    late = sum(1 for a, b in itertools.pairwise(delivered) if b < a)
    held = link.counters.held_back
    assert abs(held / n - 0.05) < tolerance(0.05, n)
    assert late > 0.8 * held  # a held-back datagram is overtaken by the next ones
    # with jitter larger than the spacing, jitter alone reorders too
    jl: ChaosLink[int] = ChaosLink(ChaosProfile(jitter_s=0.01), seed=3)
    order: list[int] = []
    for i in range(2000):
        order += jl.pop_due(i * PERIOD_S)
        jl.submit(i, i * PERIOD_S)
    order += jl.pop_due(math.inf)
    assert order != sorted(order) and sorted(order) == list(range(2000))


def test_queue_delivers_in_time_order_and_reports_next_due() -> None:
    link: ChaosLink[str] = ChaosLink(ChaosProfile(delay_s=0.01, duplicate=1.0))
    assert link.next_due() is None and len(link) == 0
    link.submit("a", 0.0)
    link.submit("b", 0.001)
    assert link.next_due() == pytest.approx(0.01) and len(link) == 4
    assert link.pop_due(0.0099) == []
    assert link.pop_due(0.0105) == ["a", "a"]
    assert link.pop_due(1.0) == ["b", "b"]
    link.submit("c", 2.0)
    assert link.clear() == 2 and link.next_due() is None


def test_outage_drops_everything_for_its_duration() -> None:
    link: ChaosLink[int] = ChaosLink(ChaosProfile(), seed=1)
    link.outage(1.0, 0.050)  # the "50 ms outage"
    fates = {round(t, 4): link.decide(t) for t in (0.999, 1.0, 1.025, 1.0499, 1.050, 1.2)}
    assert [f.dropped for f in fates.values()] == [False, True, True, True, False, False]
    assert fates[1.0].cause == "outage" and link.counters.dropped_outage == 3
    link.outage(2.0, 0.01)
    link.outage(2.005, 0.001)  # a shorter one inside does not shorten it
    assert link.outage_window == pytest.approx((2.0, 2.01))
    link.outage(2.009, 0.01)  # overlapping: extends
    assert link.outage_window == pytest.approx((2.0, 2.019))
    with pytest.raises(ValueError):
        link.outage(0.0, -1.0)
    # during a trajectory at 500 Hz, a 50 ms outage drops exactly 25 datagrams
    tl: ChaosLink[int] = ChaosLink(ChaosProfile())
    tl.outage(0.101, 0.05)
    assert sum(tl.decide(i * PERIOD_S).dropped for i in range(500)) == 25


def test_same_seed_same_fates_and_fates_do_not_depend_on_outcomes() -> None:
    prof = ChaosProfile(loss=0.1, burst_enter=0.02, burst_exit=0.3, jitter_s=0.001,
                        duplicate=0.05, reorder=0.05)
    _, a = run(prof, 5000, seed=11)
    _, b = run(prof, 5000, seed=11)
    _, c = run(prof, 5000, seed=12)
    assert a == b and a != c
    # an outage in the middle does not change the fate of the datagrams after it
    link: ChaosLink[int] = ChaosLink(prof, seed=11)
    link.outage(1000 * PERIOD_S, 100 * PERIOD_S)
    d = [link.decide(i * PERIOD_S) for i in range(5000)]
    assert d[1100:] == a[1100:] and d[:1000] == a[:1000]
    assert all(f.cause == "outage" for f in d[1000:1100])


def test_profile_validation() -> None:
    for bad in ({"loss": 1.5}, {"loss": -0.1}, {"duplicate": math.nan}, {"delay_s": -1.0},
                {"jitter_s": math.inf}, {"jitter_dist": "pareto"},
                {"burst_enter": 0.1, "burst_exit": 0.0}):
        with pytest.raises(ValueError):
            ChaosProfile(**bad)
    p = PROFILES["wan"].with_changes(loss=0.01)
    assert p.loss == 0.01 and p.delay_s == 0.005
    with pytest.raises(ValueError):
        p.with_changes(loss=2.0)
