"""The comm-break ladder (hold -> controlled stop -> brakes), driven by a fake clock."""

from __future__ import annotations

import pytest

from marmctl.server.safety import (
    CommBreakLadder,
    CommBreakPolicy,
    CommBreakWatchdog,
    GapAbsorbed,
    LadderStage,
)

P = 0.002  # 500 Hz
T = 0.010

S = LadderStage


def run(ladder: CommBreakLadder, start: float, end: float, dt: float = 0.0005
        ) -> list[tuple[float, LadderStage]]:
    """Poll every ``dt`` (a cyclic loop) from ``start`` to ``end``: (time, stage entered)."""
    out = []
    now = start
    while now <= end + 1e-12:
        for e in ladder.poll(now):
            out.append((now, e.stage))
        now += dt
    return out


def test_default_policy_is_the_papers_recovery_exactly() -> None:
    """No hold, no controlled stop: the brakes are due when the silence exceeds period +
    threshold, at the same instant as the plain watchdog trips."""
    ladder = CommBreakLadder(P)
    assert ladder.policy == CommBreakPolicy() and ladder.policy.is_paper
    watchdog = CommBreakWatchdog(P, T)
    ladder.arm(1.0)
    watchdog.arm(1.0)
    assert ladder.deadline() == pytest.approx(watchdog.deadline())
    assert ladder.next_stage() is S.BRAKES
    now = 1.0
    while True:
        now += 0.0001
        entered = ladder.poll(now)
        trip = watchdog.poll(now)
        assert bool(entered) == (trip is not None), now
        if trip is not None:
            break
    (e,) = entered
    assert e.stage is S.BRAKES and e.due_s == pytest.approx(1.0 + P + T)
    staged = ladder.trip()
    assert staged is not None
    assert staged.silence_s == pytest.approx(trip.silence_s)
    assert staged.describe() == trip.describe()  # the same line as before the ladder
    assert ladder.stage is S.DISARMED and not ladder.armed and ladder.deadline() is None
    assert ladder.poll(now + 1.0) == []  # reported once


def test_references_keep_the_ladder_streaming() -> None:
    ladder = CommBreakLadder(P, CommBreakPolicy(T, hold_periods=5, controlled_stop_s=0.02))
    ladder.arm(0.0)
    now = 0.0
    for _ in range(2000):
        now += P
        assert ladder.on_reference(now) is None
        assert ladder.poll(now + P + T - 1e-6) == []
    assert ladder.stage is S.STREAMING and ladder.gaps_absorbed == 0


def test_full_ladder_stage_times() -> None:
    policy = CommBreakPolicy(T, hold_periods=10, controlled_stop_s=0.050)
    ladder = CommBreakLadder(P, policy)
    ladder.arm(0.0)
    ladder.on_reference(0.5)  # the last reference
    assert ladder.next_stage() is S.HOLD
    seen = run(ladder, 0.5, 0.7, dt=0.0001)
    stages = [s for _, s in seen]
    assert stages == [S.HOLD, S.CONTROLLED_STOP, S.BRAKES]
    t_hold, t_stop, t_brakes = (t for t, _ in seen)
    assert t_hold == pytest.approx(0.5 + P + T, abs=2e-4)
    assert t_stop == pytest.approx(0.5 + P + T + 10 * P, abs=2e-4)
    assert t_brakes == pytest.approx(t_stop + 0.050, abs=2e-4)
    trip = ladder.trip()
    assert trip is not None
    f = trip.timings.figures()
    assert f["detected_after_s"] == pytest.approx(P + T, abs=2e-4)
    assert f["hold_end_after_s"] == pytest.approx(P + T + 10 * P, abs=2e-4)
    assert f["brakes_after_s"] == pytest.approx(P + T + 10 * P + 0.050, abs=2e-4)
    text = trip.describe()
    assert "held 10 periods" in text and "controlled stop 50.0 ms" in text
    assert "brakes at" in text


def test_references_resuming_within_the_hold_absorb_the_gap() -> None:
    ladder = CommBreakLadder(P, CommBreakPolicy(T, hold_periods=10, controlled_stop_s=0.05))
    ladder.arm(0.0)
    ladder.on_reference(1.0)
    (e,) = ladder.poll(1.0 + P + T + 0.0001)
    assert e.stage is S.HOLD and ladder.armed and not ladder.stopping
    assert e.silence_s == pytest.approx(P + T + 0.0001)
    gap = ladder.on_reference(1.0 + P + T + 5 * P)  # within the 10 periods of the hold
    assert isinstance(gap, GapAbsorbed)
    assert gap.gap_s == pytest.approx(P + T + 5 * P)
    assert gap.held_s == pytest.approx(5 * P - 0.0001)
    assert ladder.stage is S.STREAMING and ladder.gaps_absorbed == 1
    # nothing trips afterwards while references flow
    now = 1.0 + P + T + 5 * P
    for _ in range(100):
        now += P
        ladder.on_reference(now)
        assert ladder.poll(now) == []
    assert ladder.trip() is None
    # a second gap is absorbed (and counted) the same way
    assert [s for s in (x.stage for x in ladder.poll(now + P + T + 0.001))] == [S.HOLD]
    assert isinstance(ladder.on_reference(now + P + T + 0.002), GapAbsorbed)
    assert ladder.gaps_absorbed == 2


def test_a_reference_after_the_hold_is_too_late() -> None:
    ladder = CommBreakLadder(P, CommBreakPolicy(T, hold_periods=3, controlled_stop_s=0.02))
    ladder.arm(0.0)
    assert [e.stage for e in ladder.poll(P + T + 3 * P + 0.0001)] == [
        S.HOLD, S.CONTROLLED_STOP]  # a late poll enters both
    assert ladder.stopping and not ladder.armed and ladder.active
    assert ladder.on_reference(P + T + 3 * P + 0.001) is None  # ignored: the motion is over
    assert ladder.stage is S.CONTROLLED_STOP and ladder.gaps_absorbed == 0
    assert ladder.next_stage() is S.BRAKES
    assert ladder.poll(P + T + 3 * P + 0.0199) == []
    (e,) = ladder.poll(P + T + 3 * P + 0.0201)
    assert e.stage is S.BRAKES


def test_controlled_stop_gets_its_full_duration_after_a_late_poll() -> None:
    ladder = CommBreakLadder(P, CommBreakPolicy(T, controlled_stop_s=0.030))
    ladder.arm(0.0)
    late = P + T + 0.020  # the cyclic loop stalled for 20 ms
    (e,) = ladder.poll(late)
    assert e.stage is S.CONTROLLED_STOP and e.due_s == pytest.approx(P + T)
    assert ladder.deadline() == pytest.approx(late + 0.030)


def test_hold_only_goes_straight_to_the_brakes() -> None:
    ladder = CommBreakLadder(P, CommBreakPolicy(T, hold_periods=4))
    ladder.arm(0.0)
    seen = run(ladder, 0.0, 0.1, dt=0.0001)
    assert [s for _, s in seen] == [S.HOLD, S.BRAKES]
    assert seen[1][0] == pytest.approx(P + T + 4 * P, abs=2e-4)


def test_disarm_and_rearm() -> None:
    ladder = CommBreakLadder(P, CommBreakPolicy(T, hold_periods=2, controlled_stop_s=0.01))
    ladder.arm(0.0)
    ladder.poll(P + T + 0.001)
    assert ladder.stage is S.HOLD
    ladder.disarm()  # LAST_REF, STOP_MOTORS or a recovery of another cause
    assert ladder.poll(10.0) == [] and ladder.deadline() is None
    ladder.arm(20.0)
    assert ladder.stage is S.STREAMING and ladder.timings.last_reference_s == 20.0
    assert ladder.trip() is None


def test_period_changes_apply_to_the_next_deadline() -> None:
    ladder = CommBreakLadder(0.004)
    ladder.arm(0.0)
    assert ladder.deadline() == pytest.approx(0.014)
    ladder.period_s = P
    assert ladder.deadline() == pytest.approx(0.012)
    with pytest.raises(ValueError):
        ladder.period_s = 0.0


@pytest.mark.parametrize("kwargs", [
    {"threshold_s": 0.0}, {"threshold_s": float("nan")}, {"hold_periods": -1},
    {"hold_periods": 1.5}, {"hold_periods": True}, {"controlled_stop_s": -0.001},
    {"controlled_stop_s": float("inf")},
])
def test_policy_is_validated(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        CommBreakPolicy(**kwargs)  # type: ignore[arg-type]


def test_policy_describes_itself() -> None:
    assert CommBreakPolicy().describe(0.004) == "brakes + idle at 14.0 ms of silence"
    text = CommBreakPolicy(T, 5, 0.05).describe(0.002)
    assert text == ("detect at 12.0 ms -> hold 5 periods (10.0 ms) -> controlled stop "
                    "50.0 ms -> brakes + idle")


def test_the_receive_clock_offset_is_read_without_bias() -> None:
    """The kernel's receive timestamps are wall-clock time; the server maps them onto the
    monotonic clock with this offset (a biased one would date references too early)."""
    import time

    from marmctl.server.core import _clock_offset

    offsets = [_clock_offset() for _ in range(50)]
    direct = time.time() - time.monotonic()
    assert max(offsets) - min(offsets) < 1e-3
    assert abs(offsets[-1] - direct) < 1e-3
