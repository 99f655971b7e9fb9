"""Tests of marmctl.apps.gravity: the gain ramp, the references, and compensation on the
simulated robot (exact model: the arm stays put; 5 % too light: it falls)."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from marmctl.apps.gravity import (
    GainRamp,
    GravityCompensation,
    Phase,
    gravity_reference,
    ramp_profile,
)
from marmctl.apps.model import RobotModel
from marmctl.apps.usecase_config import load_gravity_config
from slave_emulators.physics import ControlMode, JointCommand, RobotPhysics, physics_from_config

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "configs" / "marm.yaml"
URDF = ROOT / "configs" / "urdf" / "marm.urdf"
JOINTS = tuple(10 * a + j for a in (1, 2, 3) for j in range(1, 7))
GAINS = (1000.0, 10.0, 1.0, 0.7, 0.007)
POSE = {10 * a + j: v for a in (1, 2, 3)
        for j, v in zip(range(1, 7), (0.3, -0.5, 0.8, 0.2, 0.6, 0.0), strict=True)}


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return RobotModel.from_urdf(URDF, JOINTS)


# --- ramp profile and GainRamp ------------------------------------------------------------


@pytest.mark.parametrize("profile", ["quintic", "cosine"])
def test_ramp_profile(profile: str) -> None:
    assert ramp_profile(0.0, profile) == 0.0 and ramp_profile(1.0, profile) == 1.0
    assert ramp_profile(-1.0, profile) == 0.0 and ramp_profile(2.0, profile) == 1.0
    assert ramp_profile(0.5, profile) == pytest.approx(0.5)
    u = np.linspace(0, 1, 1001)
    s = np.array([ramp_profile(x, profile) for x in u])
    assert np.all(np.diff(s) >= 0)
    h = 1e-6  # zero slope at both ends
    assert ramp_profile(h, profile) / h < 1e-4
    assert (1.0 - ramp_profile(1 - h, profile)) / h < 1e-4
    with pytest.raises(ValueError, match="unknown ramp profile"):
        ramp_profile(0.5, "linear")


@pytest.mark.parametrize("profile", ["quintic", "cosine"])
def test_ramp_down_is_monotone_smooth_and_ends_at_zero(profile: str) -> None:
    ramp = GainRamp(GAINS, 2.0, profile=profile)
    assert ramp.gains(0.0) == GAINS
    ramp.ramp_down(1.0)
    assert ramp.ends_at_s == pytest.approx(3.0) and ramp.target == 0.0
    times = np.linspace(0.0, 4.0, 4001)  # 1 ms
    gains = np.array([ramp.gains(t) for t in times])
    stiffness, damping = gains[:, 0], gains[:, 1]
    assert np.all(np.diff(stiffness) <= 0) and np.all(np.diff(damping) <= 0)
    assert stiffness[0] == 1000.0 and stiffness[-1] == 0.0 and damping[-1] == 0.0
    assert ramp.gains(3.0)[:2] == (0.0, 0.0)
    assert np.all(gains[:, 2:] == GAINS[2:])  # tau_p, tau_f, tau_d never ramp
    # smooth: the rate is continuous (small steps everywhere, also at the ends)
    rate = np.diff(stiffness) / 1e-3
    assert np.max(np.abs(np.diff(rate))) < 5.0  # Nm/rad/s per ms
    assert abs(rate[999]) < 1.0 and abs(rate[3000]) < 1.0  # ~0 at start and end
    assert not ramp.settled(2.9) and ramp.settled(3.0)


def test_ramp_up_returns_to_the_start_gains() -> None:
    ramp = GainRamp(GAINS, 1.0)
    ramp.ramp_down(0.0)
    assert ramp.gains(1.0)[:2] == (0.0, 0.0)
    ramp.ramp_up(5.0)
    scales = [ramp.scale(t) for t in np.linspace(5.0, 6.0, 101)]
    assert all(b >= a for a, b in itertools.pairwise(scales))
    assert ramp.gains(6.0) == GAINS
    assert ramp.gains(100.0) == GAINS


def test_ramp_reversal_is_continuous_and_proportional() -> None:
    """Ctrl-C half way down: back up from where it is, in the time of the change."""
    ramp = GainRamp(GAINS, 2.0)
    ramp.ramp_down(0.0)
    s_mid = ramp.scale(1.0)
    assert s_mid == pytest.approx(0.5)
    ramp.ramp_up(1.0)
    assert ramp.scale(1.0) == s_mid
    assert ramp.scale(1.0 + 1e-6) == pytest.approx(s_mid, abs=1e-9)
    assert ramp.ends_at_s == pytest.approx(1.0 + 2.0 * 0.5)
    assert ramp.gains(2.0) == GAINS


def test_ramp_errors() -> None:
    with pytest.raises(ValueError):
        GainRamp(GAINS[:4], 1.0)
    with pytest.raises(ValueError):
        GainRamp((math.nan, *GAINS[1:]), 1.0)
    with pytest.raises(ValueError):
        GainRamp(GAINS, 0.0)
    with pytest.raises(ValueError):
        GainRamp(GAINS, 1.0, profile="linear")
    with pytest.raises(ValueError):
        GainRamp(GAINS, 1.0, scale=1.5)
    with pytest.raises(ValueError):
        GainRamp(GAINS, 1.0).ramp_to(-0.1, 0.0)


# --- references ----------------------------------------------------------------------------


def test_gravity_reference(model: RobotModel) -> None:
    refs = gravity_reference(model, POSE)
    assert tuple(refs) == JOINTS
    assert refs == model.gravity_torques_by_id(POSE)
    subset = gravity_reference(model, POSE, (13, 12))
    assert tuple(subset) == (13, 12) and subset[12] == refs[12]
    with pytest.raises(KeyError):
        gravity_reference(model, {11: 0.0})


def test_phases_and_held_positions(model: RobotModel) -> None:
    gc = GravityCompensation(model, GAINS, ramp_time_s=1.0, duration_s=2.0, joints=(12, 13))
    assert gc.phase is Phase.IDLE
    with pytest.raises(RuntimeError):
        gc.step(0.0, POSE)
    gc.start(0.0, POSE)
    moved = {**POSE, 12: POSE[12] + 0.01}
    r = gc.step(0.5, moved)
    assert r.phase is Phase.RAMP_DOWN and r.positions == {12: POSE[12], 13: POSE[13]}
    assert 0.0 < r.gains[0] < GAINS[0] and r.gains[2:] == GAINS[2:]
    assert r.torques == gravity_reference(model, moved, (12, 13))
    assert r.velocities == {12: 0.0, 13: 0.0} and not r.is_last
    r = gc.step(1.5, moved)
    assert r.phase is Phase.COMPENSATING and r.gains[:2] == (0.0, 0.0)
    assert r.positions[12] == moved[12]  # follows the arm while the gains are zero
    r = gc.step(3.2, moved)  # 2 s after the ramp down ended: ramp back up
    assert r.phase is Phase.RAMP_UP and r.positions[12] == moved[12]
    r = gc.step(3.5, POSE)
    assert r.positions[12] == moved[12]  # held where compensation ended
    r = gc.step(4.2, POSE)
    assert r.phase is Phase.DONE and r.is_last and r.gains == GAINS and gc.finished
    assert not gc.step(4.3, POSE).is_last  # flagged once


def test_stop_during_ramp_down(model: RobotModel) -> None:
    gc = GravityCompensation(model, GAINS, ramp_time_s=1.0, duration_s=None)
    gc.start(0.0, POSE)
    gc.step(0.5, POSE)
    gc.stop(0.5, POSE)
    assert gc.phase is Phase.RAMP_UP
    gc.stop(0.6, POSE)  # a second Ctrl-C changes nothing
    assert gc.step(0.99, POSE).phase is Phase.RAMP_UP
    assert gc.step(1.01, POSE).is_last


def test_no_duration_runs_until_stopped(model: RobotModel) -> None:
    gc = GravityCompensation(model, GAINS, ramp_time_s=0.1, duration_s=None)
    gc.start(0.0, POSE)
    assert gc.step(1e6, POSE).phase is Phase.COMPENSATING


def test_from_config(model: RobotModel) -> None:
    cfg = load_gravity_config()
    gc = GravityCompensation.from_config(cfg, model)
    assert gc.joints == cfg.joints and gc.ramp.start_gains == cfg.gains
    assert gc.ramp.ramp_time_s == cfg.ramp_time_s and gc.duration_s == cfg.duration_s


def test_bad_compensation(model: RobotModel) -> None:
    with pytest.raises(KeyError):
        GravityCompensation(model, GAINS, 1.0, joints=(17,))
    with pytest.raises(ValueError):
        GravityCompensation(model, GAINS, 1.0, duration_s=-1.0)
    gc = GravityCompensation(model, GAINS, 1.0)
    with pytest.raises(RuntimeError):
        gc.stop(0.0, POSE)
    with pytest.raises(KeyError):
        gc.start(0.0, {11: 0.0})
    gc.start(0.0, POSE)
    with pytest.raises(RuntimeError):
        gc.start(0.0, POSE)


# --- on the simulated robot -------------------------------------------------------------------


def _run_on_physics(model: RobotModel) -> float:
    """Impedance hold, brakes released, compensation; the largest deviation (rad)."""
    physics = physics_from_config(CONFIG, initial_positions=POSE)
    dt = 0.002

    def measured(p: RobotPhysics) -> dict[int, float]:
        return {j: p.joint_state(j).link_position_rad for j in JOINTS}

    def send(positions: dict[int, float], torques: dict[int, float],
             gains: tuple[float, ...]) -> None:
        for j in JOINTS:
            physics.set_command(j, JointCommand(
                enabled=True, mode=ControlMode.IMPEDANCE, gains=tuple(gains),  # type: ignore[arg-type]
                position_ref_rad=positions[j], velocity_ref_rad_s=0.0,
                torque_ref_Nm=torques[j], brake_release=True))

    gc = GravityCompensation(model, GAINS, ramp_time_s=0.5, duration_s=1.0)
    start = measured(physics)
    now = 0.0
    for _ in range(50):  # brakes release (60 ms) under the impedance controller
        send(start, gc.gravity_reference(measured(physics)), GAINS)
        physics.step(dt)
        now += dt
    gc.start(now, measured(physics))
    worst = 0.0
    for _ in range(5000):
        refs = gc.step(now, measured(physics))
        send(dict(refs.positions), dict(refs.torques), refs.gains)
        physics.step(dt)
        now += dt
        q = measured(physics)
        worst = max(worst, max(abs(q[j] - start[j]) for j in JOINTS))
        if refs.is_last:
            break
    assert gc.finished
    return worst


def test_exact_model_holds_the_arm(model: RobotModel) -> None:
    assert _run_on_physics(model) < 1e-9


def test_five_percent_light_model_lets_the_arm_fall() -> None:
    light = RobotModel.from_urdf(URDF, JOINTS, mass_scale=0.95)
    assert _run_on_physics(light) > 0.1
