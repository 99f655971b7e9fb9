"""Tests of marmctl.apps.trajectory: quintic profile, the plan, tracking statistics."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from marmctl.apps.model import RobotModel
from marmctl.apps.trajectory import (
    QUINTIC_PEAK_VELOCITY_FACTOR,
    Segment,
    TrackingStats,
    TrajectoryPlan,
    quintic,
)
from marmctl.apps.usecase_config import TrajectoryConfig, load_trajectory_config
from slave_emulators.physics import ControlMode, JointCommand, physics_from_config

ROOT = Path(__file__).resolve().parents[2]
CONFIG = load_trajectory_config()
IDS = CONFIG.joint_ids


def _config(**changes: object) -> TrajectoryConfig:
    return dataclasses.replace(CONFIG, **changes)  # type: ignore[arg-type]


# --- quintic ------------------------------------------------------------------------------


def test_quintic_boundary_conditions() -> None:
    q0 = np.array([0.0, 1.0, -2.0])
    q1 = np.array([1.0, 1.0, 0.5])
    for t, expected in ((0.0, q0), (2.0, q1)):
        q, qd, qdd = quintic(q0, q1, 2.0, t)
        assert np.array_equal(q, expected)
        assert np.array_equal(qd, np.zeros(3))
        assert np.array_equal(qdd, np.zeros(3))
    q, qd, qdd = quintic(q0, q1, 2.0, 1.0)
    assert np.allclose(q, (q0 + q1) / 2)
    assert np.allclose(qd, QUINTIC_PEAK_VELOCITY_FACTOR * (q1 - q0) / 2.0)
    assert np.allclose(qdd, 0.0)  # inflection at mid-way


def test_quintic_clamps_outside_the_move() -> None:
    for t, expected in ((-1.0, 0.0), (5.0, 2.0)):
        q, qd, qdd = quintic(0.0, 2.0, 1.0, t)
        assert float(q) == expected and float(qd) == 0.0 and float(qdd) == 0.0


def test_quintic_derivatives_are_consistent() -> None:
    q0, q1, duration, h = np.array([0.3, -1.0]), np.array([-1.2, 2.0]), 1.5, 1e-6
    for t in np.linspace(0.05, 1.45, 15):
        q_plus, qd_plus, _ = quintic(q0, q1, duration, t + h)
        q_minus, qd_minus, _ = quintic(q0, q1, duration, t - h)
        _, qd, qdd = quintic(q0, q1, duration, t)
        assert np.allclose((q_plus - q_minus) / (2 * h), qd, atol=1e-6)
        assert np.allclose((qd_plus - qd_minus) / (2 * h), qdd, atol=1e-5)


def test_quintic_is_monotone() -> None:
    samples = [float(quintic(0.0, 1.0, 1.0, t)[0]) for t in np.linspace(0, 1, 101)]
    assert all(b >= a for a, b in itertools.pairwise(samples))


def test_quintic_errors() -> None:
    with pytest.raises(ValueError):
        quintic(0.0, 1.0, 0.0, 0.5)
    with pytest.raises(ValueError):
        quintic(0.0, 1.0, math.inf, 0.5)
    with pytest.raises(ValueError):
        quintic(0.0, 1.0, 1.0, math.nan)
    with pytest.raises(ValueError):
        quintic([0.0, 1.0], [1.0], 1.0, 0.5)


# --- the plan -------------------------------------------------------------------------------


def _start() -> dict[int, float]:
    return {jid: 0.1 * (i % 5) - 0.2 for i, jid in enumerate(IDS)}


def test_plan_segments_and_duration() -> None:
    cfg = _config(repeat_trj=2, homing_time_s=1.5, trajectory_time_s=1.0)
    plan = TrajectoryPlan.from_config(cfg, _start())
    kinds = [(s.kind, s.repetition) for s in plan.segments]
    assert kinds == [("homing", 0), ("trajectory", 1), ("return", 1),
                     ("trajectory", 2), ("return", 2)]
    assert plan.duration_s == pytest.approx(1.5 + 2 * 2 * 1.0)
    homing = np.array([cfg.homing_position[j] for j in IDS])
    target = np.array([cfg.trajectory[j] for j in IDS])
    start = np.array([_start()[j] for j in IDS])
    assert np.array_equal(plan.segments[0].q0, start)
    for seg in plan.segments:
        assert np.array_equal(seg.q1, homing if seg.kind != "trajectory" else target)
    for a, b in zip(plan.segments, plan.segments[1:], strict=False):
        assert b.start_s == pytest.approx(a.end_s)
        assert np.array_equal(b.q0, a.q1)
    assert plan.segment_at(0.0) == 0 and plan.segment_at(1.6) == 1
    assert plan.segment_at(-1.0) == 0 and plan.segment_at(99.0) == 4


def test_plan_without_repetitions_only_homes() -> None:
    plan = TrajectoryPlan.from_config(_config(repeat_trj=0), _start())
    assert [s.kind for s in plan.segments] == ["homing"]
    assert plan.duration_s == CONFIG.homing_time_s


def test_plan_is_continuous_across_segments() -> None:
    cfg = _config(repeat_trj=2, homing_time_s=1.0, trajectory_time_s=0.8)
    plan = TrajectoryPlan.from_config(cfg, _start())
    eps = 1e-9
    for seg in plan.segments[1:]:
        before = plan.state(seg.start_s - eps)
        after = plan.state(seg.start_s + eps)
        for x, y in zip(before, after, strict=True):
            assert np.allclose(x, y, atol=1e-6)
        _q, qd, qdd = plan.state(seg.start_s)
        assert np.allclose(qd, 0.0) and np.allclose(qdd, 0.0)
    # sampled at the period: no jump in the velocity or the acceleration anywhere
    times = np.arange(0.0, plan.duration_s, 0.001)
    vel = np.array([plan.state(t)[1] for t in times])
    acc = np.array([plan.state(t)[2] for t in times])
    assert np.max(np.abs(np.diff(vel, axis=0))) < 0.02
    assert np.max(np.abs(np.diff(acc, axis=0))) < 0.2


def test_iteration_at_the_period() -> None:
    cfg = _config(repeat_trj=1, homing_time_s=0.1, trajectory_time_s=0.05, period_ms=4.0)
    plan = TrajectoryPlan.from_config(cfg, _start())
    samples = list(plan)
    assert len(samples) == len(plan) == plan.n_samples == 50
    assert [s.is_last for s in samples] == [False] * 49 + [True]
    assert samples[0].t_s == pytest.approx(0.004)
    assert np.allclose(np.diff([s.t_s for s in samples]), 0.004)
    t, positions, velocities, is_last = samples[-1]
    assert is_last and t == plan.duration_s
    assert np.array_equal(positions, [cfg.homing_position[j] for j in IDS])
    assert np.array_equal(velocities, np.zeros(len(IDS)))
    assert plan.sample(plan.duration_s).is_last and not plan.sample(0.1).is_last


def test_iteration_with_a_duration_not_a_multiple_of_the_period() -> None:
    cfg = _config(repeat_trj=0, homing_time_s=0.0101, period_ms=4.0)
    samples = list(TrajectoryPlan.from_config(cfg, _start()))
    assert [round(s.t_s, 6) for s in samples] == [0.004, 0.008, 0.0101]
    assert samples[-1].is_last and not samples[-2].is_last


def test_start_positions() -> None:
    start = _start()
    vector = np.array([start[j] for j in IDS])
    a = TrajectoryPlan.from_config(CONFIG, start)
    b = TrajectoryPlan.from_config(CONFIG, vector)
    assert np.array_equal(a.segments[0].q0, b.segments[0].q0)
    del start[24]
    with pytest.raises(KeyError, match="24"):
        TrajectoryPlan.from_config(CONFIG, start)
    with pytest.raises(ValueError):
        TrajectoryPlan.from_config(CONFIG, vector[:-1])
    assert a.as_mapping(vector) == {j: float(v) for j, v in zip(IDS, vector, strict=True)}


def test_velocity_limit_violations() -> None:
    start = dict.fromkeys(IDS, 0.0)
    start[11] = 2.8  # far from homing (-0.75): 3.55 rad in the homing time
    slow = TrajectoryPlan.from_config(_config(homing_time_s=6.0), start)
    assert slow.velocity_limit_violations(CONFIG.joint_limits) == []
    fast = TrajectoryPlan.from_config(_config(homing_time_s=1.0), start)
    violations = fast.velocity_limit_violations(CONFIG.joint_limits)
    assert {(v.joint_id, v.kind) for v in violations} >= {(11, "homing")}
    v11 = next(v for v in violations if v.joint_id == 11)
    assert v11.peak_rad_s == pytest.approx(1.875 * 3.55) and v11.limit_rad_s == 2.0


def test_bad_plans() -> None:
    seg = Segment("homing", 0, 0.0, 1.0, np.zeros(2), np.ones(2))
    with pytest.raises(ValueError):
        TrajectoryPlan((11, 12), [], 0.004)
    with pytest.raises(ValueError):
        TrajectoryPlan((11, 12), [seg], 0.0)
    with pytest.raises(ValueError):
        TrajectoryPlan((11, 12, 13), [seg], 0.004)
    gap = Segment("trajectory", 1, 1.5, 1.0, np.ones(2), np.zeros(2))
    with pytest.raises(ValueError, match="starts at"):
        TrajectoryPlan((11, 12), [seg, gap], 0.004)


# --- tracking statistics ------------------------------------------------------------------


def test_tracking_stats() -> None:
    stats = TrackingStats((11, 12))
    assert stats.summary()["samples"] == 0
    assert np.array_equal(stats.rms_error_rad, [0.0, 0.0])
    stats.add([1.0, 0.0], [0.5, 0.0])
    stats.add({11: 0.0, 12: 1.0}, {11: 0.5, 12: 0.0, 99: 5.0})  # extra ids ignored
    assert np.allclose(stats.max_abs_error_rad, [0.5, 1.0])
    assert np.allclose(stats.rms_error_rad, [0.5, math.sqrt(0.5)])
    summary = stats.summary()
    assert summary["samples"] == 2
    assert summary["max_abs_error_rad"] == 1.0
    assert summary["rms_error_rad"] == pytest.approx(math.sqrt((0.25 + 0.5) / 2))
    assert summary["joints"][12] == {"max_abs_error_rad": 1.0,
                                     "rms_error_rad": pytest.approx(math.sqrt(0.5))}
    json.dumps(summary)  # plain types only
    with pytest.raises(KeyError):
        stats.add({11: 0.0}, {11: 0.0, 12: 0.0})
    with pytest.raises(ValueError):
        stats.add([0.0], [0.0])


# --- against the simulator -----------------------------------------------------------------


def test_plan_tracks_on_the_simulated_robot() -> None:
    """Stream the shipped plan (one round trip) in position mode with gravity
    feed-forward from the controller's own model; the arm stays inside its limits and
    tracks within 0.01 rad (measured max ~1 mrad: the drive's motor-side loop)."""
    cfg = _config(repeat_trj=1)
    physics = physics_from_config(ROOT / "configs" / "marm.yaml")
    model = RobotModel.from_urdf(cfg.model.urdf_path, IDS)
    measured = {j: physics.joint_state(j).link_position_rad for j in IDS}
    plan = TrajectoryPlan.from_config(cfg, measured)
    stats = TrackingStats(IDS)
    lower = np.array([cfg.joint_limits[j].lower_rad for j in IDS])
    upper = np.array([cfg.joint_limits[j].upper_rad for j in IDS])
    for t, positions, velocities, _is_last in plan:
        feedforward = model.gravity_torques(positions)
        for i, jid in enumerate(IDS):
            physics.set_command(jid, JointCommand(
                enabled=True, mode=ControlMode.POSITION, gains=cfg.gains,
                position_ref_rad=float(positions[i]), velocity_ref_rad_s=float(velocities[i]),
                torque_ref_Nm=float(feedforward[i]), brake_release=True))
        physics.step(plan.period_s)
        q = np.array([physics.joint_state(j).link_position_rad for j in IDS])
        stats.add(positions, q)
        assert np.all(q > lower) and np.all(q < upper), t
    summary = stats.summary()
    assert summary["samples"] == plan.n_samples
    assert summary["max_abs_error_rad"] < 0.01, summary
    assert summary["rms_error_rad"] < 0.003, summary


def test_the_plan_goes_through_the_shared_motion_check() -> None:
    """run_trajectory checks every segment with the client's limits (the check every
    motion path shares) and names every problem before anything moves."""
    from marmctl import MarmClient
    from marmctl.apps.trajectory_job import check_plan
    from marmctl.errors import MotionRefused

    start = dict.fromkeys(IDS, 0.0)
    start[11] = 2.8
    client = MarmClient()  # never connected: only its limits are used
    check_plan(client, TrajectoryPlan.from_config(_config(homing_time_s=6.0), start))
    with pytest.raises(MotionRefused) as info:
        check_plan(client, TrajectoryPlan.from_config(_config(homing_time_s=1.0), start))
    text = str(info.value)
    assert text.startswith("trajectory plan: homing segment 0: joint 11 would peak at "
                           "6.656 rad/s, above its velocity limit 2.000 rad/s")
    assert text.endswith("; nothing was moved")
