"""The GUI's reference follower: smooth from where it is, limited, no real overshoot."""

from __future__ import annotations

import itertools
import math

import pytest

from marmctl.gui.streamer import JointTracker

DT = 0.003


def run(tr: JointTracker, seconds: float) -> list[tuple[float, float]]:
    out = []
    for _ in range(round(seconds / DT)):
        tr.step(DT)
        out.append((tr.q, tr.v))
    return out


def test_at_rest_it_stays_where_it_is() -> None:
    tr = JointTracker(0.4321)
    assert not tr.moving
    assert all(q == 0.4321 and v == 0.0 for q, v in run(tr, 0.1))


@pytest.mark.parametrize("distance", [0.001, 0.05, 0.3, -1.2])
def test_it_arrives_within_its_limits_without_overshoot(distance: float) -> None:
    tr = JointTracker(0.1, v_max=0.5, a_max=2.0)
    tr.target = 0.1 + distance
    trace = run(tr, 5.0)
    qs = [q for q, _ in trace]
    vs = [0.0, *(v for _, v in trace)]
    assert tr.q == tr.target and tr.v == 0.0 and not tr.moving
    assert max(abs(v) for v in vs) <= 0.5 + 1e-12
    assert max(abs(b - a) for a, b in itertools.pairwise(vs)) <= 2.0 * DT + 1e-12
    lo, hi = sorted((0.1, 0.1 + distance))
    # never beyond the target (by more than the discrete braking's few microradians)
    assert all(lo - 1e-5 <= q <= hi + 1e-5 for q in qs)
    # the first step is tiny (starts from rest where it was)
    assert abs(qs[0] - 0.1) <= 2.0 * DT * DT + 1e-12


def test_a_new_target_mid_move_keeps_position_and_velocity_continuous() -> None:
    tr = JointTracker(0.0, v_max=0.5, a_max=2.0)
    tr.target = 1.0
    first = run(tr, 0.5)
    q_mid, v_mid = tr.q, tr.v
    assert v_mid > 0.4
    tr.target = -0.5  # reverse
    second = run(tr, 4.0)
    q_next, v_next = second[0]
    assert abs(q_next - q_mid) <= v_mid * DT + 2.0 * DT * DT + 1e-12
    assert abs(v_next - v_mid) <= 2.0 * DT + 1e-12
    vs = [v for _, v in first + second]
    assert max(abs(b - a) for a, b in itertools.pairwise(vs)) <= 2.0 * DT + 1e-12
    assert tr.q == -0.5 and tr.v == 0.0


def test_hold_stops_at_once() -> None:
    tr = JointTracker(0.0)
    tr.target = 1.0
    run(tr, 0.2)
    tr.hold(0.05)
    assert (tr.q, tr.v, tr.target) == (0.05, 0.0, 0.05)
    assert not tr.moving
    assert not math.isnan(tr.step(DT))
