"""Tests of the shared multi-body physics and the drives' inner controllers.

Findings recorded here (design facts of the MARM model, zero pose = arms stretched out
horizontally):

* Gravity loads at the zero pose: joint 2 (shoulder pitch) -91.9 Nm, joint 3 (elbow)
  -33.6 Nm, joint 5 (wrist pitch) -2.1 Nm; joints 1, 4, 6 carry none.
* Drive laws as the real drive applies them (module doc of ``physics``): POSITION
  (0x3B) and VELOCITY (0x71) are motor-side loops whose output torque the gearbox
  multiplies by N = 100, so the default position gains 200 / 0 / 10 hold the link with
  20 000 Nm/rad and 1 000 Nm s/rad; IMPEDANCE (0xD4) is link side (1000 Nm/rad is a
  1000 Nm/rad spring at the link).
* With the default gains and no feed-forward, every loaded joint sags by gravity / 20 000
  when its brake opens: measured 4.6 mrad at the shoulder pitch (91.9 Nm), 1.7 mrad at
  the elbow, 0.1 mrad at the wrist pitch, without overshoot (damping ratio ~1.1 on the
  extended arm, inertia ~10 kg m^2). A wrist roll settles a 0.2 rad step within
  0.01 rad in ~0.16 s; a 0.2 rad step of the loaded shoulder saturates the 120 Nm
  effort limit (4000 Nm demanded) and overshoots: steps are not what the drive is for.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import yaml

from slave_emulators.physics import (
    ActuatorParams,
    BrakeStatus,
    ControlMode,
    JointCommand,
    RobotPhysics,
    actuator_params_from_config,
    physics_from_config,
)

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "configs" / "marm.yaml"
URDF = ROOT / "configs" / "urdf" / "marm.urdf"
JOINTS = [10 * a + j for a in (1, 2, 3) for j in range(1, 7)]
DT = 0.002
TOOL_MASS_KG = 0.5
G = 9.81


def make(initial: dict[int, float] | None = None, **kwargs: object) -> RobotPhysics:
    if not kwargs:
        return physics_from_config(CONFIG, initial_positions=initial)
    config = yaml.safe_load(CONFIG.read_text())
    return RobotPhysics(
        URDF, JOINTS, actuator_params_from_config(config, JOINTS),
        initial_positions=initial, **kwargs,  # type: ignore[arg-type]
    )


def command_all(
    phys: RobotPhysics, make_cmd: Callable[[int], JointCommand]
) -> None:
    for jid in phys.joint_ids:
        phys.set_command(jid, make_cmd(jid))


def run(phys: RobotPhysics, seconds: float, dt: float = DT) -> None:
    for _ in range(round(seconds / dt)):
        phys.step(dt)


def torque_cmd(tau: float = 0.0, release: bool = True) -> JointCommand:
    return JointCommand(enabled=True, mode=ControlMode.TORQUE, torque_ref_Nm=tau,
                        brake_release=release)


class GravityFeedForward:
    """What a controller would do: gravity from its OWN model, at the measured state."""

    def __init__(self) -> None:
        self.model = pin.buildModelFromUrdf(str(URDF))
        self.data = self.model.createData()

    def __call__(self, phys: RobotPhysics) -> dict[int, float]:
        q = np.array([phys.joint_state(j).link_position_rad for j in JOINTS])
        g = pin.computeGeneralizedGravity(self.model, self.data, q)
        return {j: float(g[n]) for n, j in enumerate(JOINTS)}


# ------------------------------------------------------------------ model and start state
def test_model_starts_at_rest_with_brakes_engaged() -> None:
    phys = make()
    assert phys.joint_ids == tuple(JOINTS)
    for jid in JOINTS:
        state = phys.joint_state(jid)
        assert state.brake_status is BrakeStatus.ENGAGED
        assert state.link_position_rad == 0.0
        assert state.link_velocity_rad_s == 0.0
        assert state.motor_temperature_degC == 25.0
    # The brakes hold gravity from the start: the torque sensor shows it.
    assert phys.joint_state(12).torque_Nm == pytest.approx(-91.86, abs=0.05)
    assert phys.joint_state(13).torque_Nm == pytest.approx(-33.59, abs=0.05)
    assert phys.joint_state(11).torque_Nm == pytest.approx(0.0, abs=1e-9)


def test_limits_come_from_the_urdf() -> None:
    phys = make()
    assert phys.position_limits(12) == (-2.0, 2.0)
    assert phys.effort_limit(11) == 120.0
    assert phys.effort_limit(23) == 60.0
    assert phys.effort_limit(36) == 25.0
    assert phys.velocity_limit(16) == 3.0
    with pytest.raises(KeyError):
        phys.effort_limit(17)  # the FT sensor node is not a joint


def test_bad_construction_is_rejected() -> None:
    import yaml

    config = yaml.safe_load(CONFIG.read_text())
    params = actuator_params_from_config(config, JOINTS)
    with pytest.raises(ValueError, match="do not match"):
        RobotPhysics(URDF, JOINTS[:-1], params)
    with pytest.raises(ValueError, match="outside"):
        RobotPhysics(URDF, JOINTS, params, initial_positions={12: 3.0})
    with pytest.raises(ValueError, match="unknown actuator parameter"):
        ActuatorParams.from_mapping({**config["actuators"][1], "bogus": 1})


# ------------------------------------------------------------------ gravity and brakes
def test_released_joint_falls_under_gravity() -> None:
    phys = make()
    command_all(phys, lambda j: torque_cmd(0.0, release=(j == 12)))
    run(phys, 0.5)
    state = phys.joint_state(12)
    assert state.brake_status is BrakeStatus.RELEASED
    assert state.link_position_rad > 0.3  # falls (positive = tip down) noticeably
    assert state.link_velocity_rad_s > 1.0
    # joints whose brakes stayed engaged did not move at all
    assert phys.joint_state(13).link_position_rad == 0.0
    assert phys.joint_state(22).link_position_rad == 0.0


def test_engaged_brakes_hold() -> None:
    phys = make()
    command_all(phys, lambda j: torque_cmd(0.0, release=False))
    run(phys, 0.5)
    for jid in JOINTS:
        assert abs(phys.joint_state(jid).link_position_rad) < 1e-6
    # disabled drives with engaged brakes hold too
    phys2 = make()
    run(phys2, 0.5)
    assert abs(phys2.joint_state(12).link_position_rad) < 1e-6


def test_brake_timing_reports_the_old_state_during_transitions() -> None:
    phys = make()  # release 60 ms, engage 40 ms
    phys.set_command(12, torque_cmd(0.0, release=True))
    run(phys, 0.050)
    assert phys.joint_state(12).brake_status is BrakeStatus.ENGAGED
    assert phys.joint_state(12).link_position_rad == 0.0
    run(phys, 0.012)
    assert phys.joint_state(12).brake_status is BrakeStatus.RELEASED
    run(phys, 0.1)
    phys.set_command(12, torque_cmd(0.0, release=False))
    run(phys, 0.030)
    assert phys.joint_state(12).brake_status is BrakeStatus.RELEASED
    run(phys, 0.012)
    assert phys.joint_state(12).brake_status is BrakeStatus.ENGAGED
    # engaging on a moving joint slips it to rest (kinetic 120 Nm against ~90 Nm of
    # gravity: a slow stop), then holds
    assert phys.joint_state(12).link_velocity_rad_s > 0.5
    run(phys, 1.0)
    held = phys.joint_state(12).link_position_rad
    run(phys, 0.2)
    assert phys.joint_state(12).link_position_rad == held
    assert phys.joint_state(12).link_velocity_rad_s == 0.0


def test_brake_slips_above_holding_torque_and_sticks_again() -> None:
    # Joint 12: gravity pushes +91.9 Nm; the brake holds 150 Nm, slips at 0.8 x 150.
    phys = make()
    command_all(phys, lambda j: torque_cmd(50.0 if j == 12 else 0.0, release=False))
    run(phys, 0.3)
    assert phys.joint_state(12).link_position_rad == 0.0  # 141.9 Nm < 150 Nm: holds
    # motor (+50) and brake (-141.9) both act before the torque sensor: it reads gravity
    assert phys.joint_state(12).torque_Nm == pytest.approx(-91.86, abs=0.05)
    phys.set_command(12, torque_cmd(120.0, release=False))  # 211.9 Nm > 150 Nm: slips
    run(phys, 0.2)
    state = phys.joint_state(12)
    assert state.link_position_rad > 0.01
    assert state.brake_status is BrakeStatus.ENGAGED
    # net (120 + 91.9 - 120 kinetic) / I accelerates it; removing the motor torque
    # leaves 91.9 Nm < 120 Nm kinetic: it decelerates and sticks again
    phys.set_command(12, torque_cmd(0.0, release=False))
    run(phys, 0.5)
    stuck_at = phys.joint_state(12).link_position_rad
    run(phys, 0.2)
    assert phys.joint_state(12).link_position_rad == stuck_at
    assert phys.joint_state(12).link_velocity_rad_s == 0.0


def test_brake_fault_never_releases() -> None:
    phys = make()
    phys.set_brake_fault(12, fails_to_release=True)
    command_all(phys, lambda j: torque_cmd(0.0, release=(j == 12)))
    seen = set()
    for _ in range(250):
        phys.step(DT)
        seen.add(phys.joint_state(12).brake_status)
    assert seen == {BrakeStatus.ENGAGED}
    assert phys.joint_state(12).link_position_rad == 0.0
    # the variant with brake monitoring reports ERROR once the release time is over
    phys.set_brake_fault(13, fails_to_release=True, report_error=True)
    phys.set_command(13, torque_cmd(0.0, release=True))
    run(phys, 0.05)
    assert phys.joint_state(13).brake_status is BrakeStatus.ENGAGED
    run(phys, 0.02)
    assert phys.joint_state(13).brake_status is BrakeStatus.ERROR
    assert phys.joint_state(13).link_position_rad == 0.0
    # clearing the fault with release still demanded releases after the release time
    phys.set_brake_fault(12, fails_to_release=False)
    run(phys, 0.07)
    assert phys.joint_state(12).brake_status is BrakeStatus.RELEASED


# ------------------------------------------------------------------ control modes
@pytest.mark.parametrize("jid", [14, 16, 34])
def test_position_step_default_gains_wrist(jid: int) -> None:
    """Wrist roll joints (no gravity load), default gains 200/0/10: a 0.2 rad step is
    within 0.001 rad after 0.3 s (measured: within 0.01 rad after ~0.16 s)."""
    phys = make()
    ff = GravityFeedForward()(phys)
    command_all(phys, lambda j: JointCommand(enabled=True, mode=ControlMode.POSITION,
                                             torque_ref_Nm=ff[j], brake_release=True))
    run(phys, 0.1)
    phys.set_command(jid, JointCommand(enabled=True, mode=ControlMode.POSITION,
                                       position_ref_rad=0.2, brake_release=True))
    run(phys, 0.3)
    assert phys.joint_state(jid).link_position_rad == pytest.approx(0.2, abs=0.001)


@pytest.mark.parametrize("jid", [11, 12])
def test_position_move_default_gains_shoulder(jid: int) -> None:
    """Shoulder yaw (11) and the gravity-loaded shoulder pitch (12) of the extended arm,
    default gains, gravity feed-forward from a separate pinocchio model evaluated at the
    measured positions every cycle: a 0.2 rad minimum-jerk move in 1 s (position and
    velocity references) tracks within 1 mrad all along and ends within 0.1 mrad."""
    phys = make()
    gff = GravityFeedForward()

    def cycle(target: float, speed: float) -> None:
        ff = gff(phys)
        command_all(phys, lambda j: JointCommand(
            enabled=True, mode=ControlMode.POSITION, brake_release=True, torque_ref_Nm=ff[j],
            position_ref_rad=target if j == jid else 0.0,
            velocity_ref_rad_s=speed if j == jid else 0.0))
        phys.step(DT)

    for _ in range(50):
        cycle(0.0, 0.0)
    errors = []
    for k in range(round(1.5 / DT)):
        u = min(k * DT / 1.0, 1.0)
        target = 0.2 * u**3 * (10 - 15 * u + 6 * u**2)
        speed = 0.2 * 30 * u**2 * (1 - u) ** 2 / 1.0
        cycle(target, speed)
        errors.append(abs(phys.joint_state(jid).link_position_rad - target))
    assert max(errors) < 1e-3
    assert errors[-1] < 1e-4


def test_gains_are_scaled_by_the_gear_ratio() -> None:
    """A 10 Nm feed-forward on an unloaded wrist roll in POSITION mode deflects it by
    10 / (N * Kp): the motor-side loop's torque reaches the link multiplied by N (100 in
    the config; 160 here, as on the reference's CE0101/2 boards). IMPEDANCE is link side:
    the same torque deflects a 1000 Nm/rad stiffness by 10 mrad whatever N is."""
    config = yaml.safe_load(CONFIG.read_text())
    config["actuators"][4]["gear_ratio_motor_rad_per_link_rad"] = 160
    for ratio, phys in ((100.0, make()), (160.0, RobotPhysics(
            URDF, JOINTS, actuator_params_from_config(config, JOINTS)))):
        for mode, gains, stiffness in (
                (ControlMode.POSITION, (200.0, 0.0, 10.0, 0.0, 0.0), ratio * 200.0),
                (ControlMode.IMPEDANCE, (1000.0, 10.0, 1.0, 0.7, 0.007), 1000.0)):
            command_all(phys, lambda j, m=mode, g=gains: JointCommand(
                enabled=True, mode=m, gains=g, torque_ref_Nm=10.0 if j == 14 else 0.0,
                brake_release=(j == 14)))
            run(phys, 1.5)
            assert phys.joint_state(14).link_position_rad == pytest.approx(
                10.0 / stiffness, rel=1e-3), (ratio, mode)


def test_default_gains_hold_every_loaded_joint_when_the_brakes_open() -> None:
    """POSITION mode, the paper's defaults, no feed-forward, references at the braked
    pose: for 2 s after the brakes open no joint leaves it by more than gravity / (N Kp)
    (4.6 mrad at the loaded shoulder pitch), the 0.01 rad of the issue with margin."""
    phys = make()
    start = {j: phys.joint_state(j).link_position_rad for j in JOINTS}
    gravity = phys.gravity_torques()
    command_all(phys, lambda j: JointCommand(enabled=True, mode=ControlMode.POSITION,
                                             position_ref_rad=start[j], brake_release=True))
    worst = dict.fromkeys(JOINTS, 0.0)
    for _ in range(round(2.0 / DT)):
        phys.step(DT)
        for j in JOINTS:
            worst[j] = max(worst[j], abs(phys.joint_state(j).link_position_rad - start[j]))
    for j in JOINTS:
        assert phys.joint_state(j).brake_status is BrakeStatus.RELEASED
        assert worst[j] <= abs(gravity[j]) / 20000.0 * 1.02 + 1e-6, (j, worst[j])
    assert max(worst[j] for j in JOINTS if j % 10 in (2, 3)) < 0.005


def test_impedance_is_a_link_side_spring_under_gravity() -> None:
    """IMPEDANCE with the paper's gains (1000, 10, ...) on the loaded shoulder pitch,
    reference 0, no feed-forward: it gives way to gravity as a 1000 Nm/rad spring would
    (~0.09 rad: K * (q_ref - q) balances the gravity torque at the pose reached), and
    with the gravity torque as feed-forward it holds the pose (compliant, not stiff)."""
    phys = make()
    command_all(phys, lambda j: JointCommand(enabled=True, mode=ControlMode.IMPEDANCE,
                                             gains=(1000.0, 10.0, 1.0, 0.7, 0.007),
                                             brake_release=(j == 12)))
    run(phys, 12.0)  # damping ratio ~0.05 on the extended arm: let the ringing decay
    q = phys.joint_state(12).link_position_rad
    g = phys.gravity_torques()[12]
    assert 0.08 < q < 0.1
    assert 1000.0 * (0.0 - q) == pytest.approx(g, abs=0.5)
    assert abs(phys.joint_state(12).link_velocity_rad_s) < 1e-3
    # the brakes of the neighbours held through the swing: only joint 12 moved
    assert all(phys.joint_state(j).link_position_rad == 0.0 for j in JOINTS if j != 12)


@pytest.mark.parametrize("substeps", [4, 1])
def test_stiff_gains_are_stable_on_the_wrist(substeps: int) -> None:
    """Kp 3000 / Kd 60 on the light wrist: stable at 0.5 ms (4 substeps of the 2 ms
    cycle) and even at a 2 ms substep, thanks to the linearly-implicit PD."""
    phys = make(substeps_per_cycle=substeps)
    gff = GravityFeedForward()
    stiff = (3000.0, 0.0, 60.0, 0.0, 0.0)
    ff = gff(phys)
    command_all(phys, lambda j: JointCommand(enabled=True, mode=ControlMode.POSITION,
                                             gains=stiff, torque_ref_Nm=ff[j],
                                             brake_release=True))
    run(phys, 0.1)
    for jid in (15, 16):
        phys.set_command(jid, JointCommand(enabled=True, mode=ControlMode.POSITION,
                                           gains=stiff, position_ref_rad=0.3,
                                           torque_ref_Nm=gff(phys)[jid], brake_release=True))
    peak = 0.0
    for _ in range(round(0.5 / DT)):
        phys.step(DT)
        peak = max(peak, abs(phys.joint_state(16).link_position_rad))
    assert peak < 0.45  # no blow-up
    for jid in (15, 16):
        state = phys.joint_state(jid)
        assert np.isfinite(state.link_position_rad)
        assert state.link_position_rad == pytest.approx(0.3, abs=0.003)
        assert abs(state.link_velocity_rad_s) < 1e-3


def test_velocity_mode_tracks() -> None:
    phys = make()
    command_all(phys, lambda j: torque_cmd(0.0, release=False))
    phys.set_command(11, JointCommand(enabled=True, mode=ControlMode.VELOCITY,
                                      gains=(0.5, 0.0, 0.0, 0.0, 0.0),
                                      velocity_ref_rad_s=0.3, brake_release=True))
    run(phys, 2.5)
    # P-only motor speed loop (0.5 Nm s/rad of motor torque, N = 100: 50 Nm s/rad at the
    # link) against friction: 50 (0.3 - v) = 2 v + 1.5
    assert phys.joint_state(11).link_velocity_rad_s == pytest.approx(13.5 / 52.0, abs=1e-3)


def test_impedance_and_current_modes() -> None:
    phys = make()
    command_all(phys, lambda j: torque_cmd(0.0, release=False))
    phys.set_command(14, JointCommand(enabled=True, mode=ControlMode.IMPEDANCE,
                                      gains=(1000.0, 10.0, 1.0, 0.7, 0.007),
                                      position_ref_rad=-0.1, brake_release=True))
    phys.set_command(16, JointCommand(enabled=True, mode=ControlMode.CURRENT,
                                      torque_ref_Nm=1.5, brake_release=False))
    run(phys, 1.0)
    assert phys.joint_state(14).link_position_rad == pytest.approx(-0.1, abs=1e-3)
    state = phys.joint_state(16)  # braked: the current flows, kt * i = 3 Nm is held
    assert state.current_A == pytest.approx(1.5)
    assert state.torque_Nm == pytest.approx(0.0, abs=1e-6)  # by the brake, before the sensor
    assert state.link_position_rad == 0.0


def test_idle_or_disabled_means_no_torque() -> None:
    phys = make()
    phys.set_command(16, JointCommand(enabled=False, mode=ControlMode.TORQUE,
                                      torque_ref_Nm=10.0, brake_release=True))
    phys.set_command(14, JointCommand(enabled=True, mode=ControlMode.IDLE,
                                      torque_ref_Nm=10.0, brake_release=True))
    run(phys, 0.3)
    for jid in (14, 16):
        assert phys.joint_state(jid).current_A == 0.0
        assert abs(phys.joint_state(jid).link_position_rad) < 1e-9


def test_torque_saturates_at_the_effort_limit() -> None:
    phys = make()
    phys.set_command(14, torque_cmd(500.0, release=False))
    run(phys, 0.1)
    state = phys.joint_state(14)
    assert state.current_A == pytest.approx(25.0 / 3.0)  # 25 Nm limit, kt 3 Nm/A
    assert state.link_position_rad == 0.0  # 25 Nm < 40 Nm holding: the brake holds


def test_joint_limit_stop() -> None:
    phys = make()
    phys.set_command(16, torque_cmd(20.0))
    run(phys, 1.5)
    _lo, hi = phys.position_limits(16)
    state = phys.joint_state(16)
    assert hi - 2e-3 < state.link_position_rad < hi + 2e-3
    assert abs(state.link_velocity_rad_s) < 0.05


# ------------------------------------------------------------------ sensors and faults
def test_temperature_rises_under_sustained_torque() -> None:
    phys = make()
    command_all(phys, lambda j: torque_cmd(100.0 if j == 11 else 0.0, release=False))
    run(phys, 5.0)
    hot, cold = phys.joint_state(11), phys.joint_state(21)
    assert hot.current_A == pytest.approx(12.5)
    assert hot.link_position_rad == 0.0  # the brake holds 100 Nm
    assert hot.motor_temperature_degC > 26.0  # measured ~26.5 after 5 s
    assert hot.board_temperature_degC > 25.0
    assert cold.motor_temperature_degC == 25.0
    phys.set_temperature_offset(21, 60.0)
    assert phys.joint_state(21).motor_temperature_degC == 85.0


def test_encoder_fault_freezes_the_link_reading() -> None:
    phys = make()
    command_all(phys, lambda j: torque_cmd(0.0, release=(j == 12)))
    run(phys, 0.2)
    phys.set_encoder_fault(12, True)
    assert phys.encoder_fault(12)
    frozen = phys.joint_state(12).link_position_rad
    run(phys, 0.2)
    state = phys.joint_state(12)
    assert state.link_position_rad == frozen
    assert state.link_velocity_rad_s == 0.0
    assert np.isfinite(state.motor_position_rad)
    assert state.motor_position_rad > frozen + 0.05  # the motor encoder still works
    phys.set_encoder_fault(12, False)
    assert not phys.encoder_fault(12)
    assert phys.joint_state(12).link_position_rad == pytest.approx(phys.true_position(12))


def test_link_encoder_fault_blinds_only_the_law_that_reads_it() -> None:
    """POSITION is a motor-side loop (motor encoder): with the link reading frozen it
    still follows a new reference. IMPEDANCE reads the link encoder: blind, its spring
    pushes a constant K * 0.02 Nm and nothing stops the joint."""
    phys = make()
    gravity = phys.gravity_torques()
    impedance = (1000.0, 10.0, 1.0, 0.7, 0.007)

    def command(target: float) -> None:
        command_all(phys, lambda j: JointCommand(
            enabled=True, mode=ControlMode.IMPEDANCE if j == 22 else ControlMode.POSITION,
            gains=impedance if j == 22 else (200.0, 0.0, 10.0, 0.0, 0.0),
            position_ref_rad=target if j in (12, 22) else 0.0, torque_ref_Nm=gravity[j],
            brake_release=(j in (12, 22))))

    command(0.0)
    run(phys, 0.5)
    phys.set_encoder_fault(12, True)
    phys.set_encoder_fault(22, True)
    command(0.02)
    run(phys, 0.5)
    assert phys.true_position(12) == pytest.approx(0.02, abs=1e-3)
    assert phys.true_position(22) > 0.1


def test_motor_position_shows_the_gearbox_deflection() -> None:
    phys = make()
    state = phys.joint_state(12)  # braked, holding -91.9 Nm through a 20 000 Nm/rad drive
    assert state.motor_position_rad - state.link_position_rad == pytest.approx(
        state.torque_Nm / 20000.0)


def test_wrist_wrench_at_rest_is_the_tool_weight() -> None:
    phys = make()
    run(phys, 0.05)
    fx, fy, fz, tx, ty, tz = phys.wrist_wrench(1)
    # zero pose: the sensor frame is aligned with the world for arm 1
    assert (fx, fy, tx, tz) == pytest.approx((0.0, 0.0, 0.0, 0.0), abs=1e-9)
    assert fz == pytest.approx(-TOOL_MASS_KG * G)
    assert ty == pytest.approx(0.06 * TOOL_MASS_KG * G)  # centre of mass 6 cm out
    for arm in (2, 3):
        force = np.array(phys.wrist_wrench(arm)[:3])
        assert np.linalg.norm(force) == pytest.approx(TOOL_MASS_KG * G)
    with pytest.raises(KeyError):
        phys.wrist_wrench(4)


def test_wrist_wrench_includes_the_inertial_load() -> None:
    """While the wrist swings, F (world) = -m (a_com - g), a_com by finite differences."""
    phys = make()
    command_all(phys, lambda j: torque_cmd(5.0 if j in (11, 15) else 0.0,
                                           release=j in (11, 15)))
    ctrl = pin.buildModelFromUrdf(str(URDF))
    data = ctrl.createData()
    fid = ctrl.getFrameId("arm1_ft_sensor")
    history = []
    for _ in range(90):
        phys.step(DT)
        q = np.array([phys.true_position(j) for j in JOINTS])
        pin.framesForwardKinematics(ctrl, data, q)
        placement = data.oMf[fid].copy()
        history.append((placement.act(np.array([0.06, 0.0, 0.0])), placement.rotation,
                        np.array(phys.wrist_wrench(1)[:3])))
    k = 80
    a_com = (history[k + 1][0] - 2 * history[k][0] + history[k - 1][0]) / DT**2
    expected = -TOOL_MASS_KG * (a_com - np.array([0.0, 0.0, -G]))
    measured = history[k][1] @ history[k][2]
    assert np.linalg.norm(expected - np.array([0.0, 0.0, -TOOL_MASS_KG * G])) > 1.0
    np.testing.assert_allclose(measured, expected, atol=0.1)


def test_imu_static_reads_gravity() -> None:
    phys = make()
    run(phys, 0.02)
    imu = phys.imu()
    assert imu.acceleration_m_s2 == pytest.approx((0.0, 0.0, 9.81))
    assert imu.angular_rate_rad_s == (0.0, 0.0, 0.0)
    assert imu.orientation_wxyz == pytest.approx((1.0, 0.0, 0.0, 0.0))
    assert 20.0 < imu.temperature_degC < 40.0


def test_power_current_grows_with_motor_load() -> None:
    idle = make()
    run(idle, 0.5)
    loaded = make()
    command_all(loaded, lambda j: torque_cmd(100.0 if j % 10 == 1 else 0.0, release=False))
    run(loaded, 0.5)
    p_idle, p_loaded = idle.power(), loaded.power()
    assert p_idle.battery_voltage_V == pytest.approx(48.0, abs=0.2)
    assert p_idle.load_current_A == pytest.approx(0.8, abs=0.01)  # quiescent
    assert p_loaded.load_current_A > p_idle.load_current_A + 2.0
    assert p_loaded.battery_voltage_V < p_idle.battery_voltage_V
    assert p_loaded.load_voltage_V < p_loaded.battery_voltage_V
    assert p_loaded.heatsink_temperature_degC > p_idle.heatsink_temperature_degC


def test_identical_runs_are_bit_identical() -> None:
    def scenario() -> list[object]:
        phys = make()
        gff = GravityFeedForward()
        out: list[object] = []
        for k in range(400):
            ff = gff(phys)
            command_all(phys, lambda j, k=k, ff=ff: JointCommand(
                enabled=True, mode=ControlMode.POSITION, brake_release=True,
                gains=(800.0, 5.0, 20.0, 0.0, 0.0), torque_ref_Nm=ff[j],
                position_ref_rad=0.3 * np.sin(0.01 * k) if j % 10 in (1, 2, 6) else 0.0))
            if k == 200:
                phys.set_command(33, torque_cmd(200.0, release=False))  # saturates, slips
            phys.step(DT)
        out.extend(phys.joint_state(j) for j in JOINTS)
        out.extend(phys.wrist_wrench(a) for a in (1, 2, 3))
        out.append(phys.power())
        out.append(phys.time_s)
        return out

    first, second = scenario(), scenario()
    assert first == second  # float == float: bit for bit (no NaN anywhere)


def test_bad_commands_are_rejected_and_change_nothing() -> None:
    phys = make()
    good = JointCommand(enabled=True, mode=ControlMode.TORQUE, torque_ref_Nm=5.0,
                        brake_release=True)
    phys.set_command(16, good)
    with pytest.raises(ValueError):
        phys.set_command(16, JointCommand(enabled=True, mode=ControlMode.TORQUE,
                                          torque_ref_Nm=float("nan"), brake_release=True))
    with pytest.raises(ValueError):
        phys.set_command(16, JointCommand(gains=(1.0, 2.0)))  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        phys.set_command(16, JointCommand(mode=0x42))  # type: ignore[arg-type]
    with pytest.raises(KeyError):
        phys.set_command(17, good)
    run(phys, 0.2)
    assert phys.joint_state(16).current_A == pytest.approx(2.5)  # still 5 Nm / kt 2
    # a plain int mode (as read from the object dictionary) is accepted
    phys.set_command(16, JointCommand(enabled=True, mode=0xCC, torque_ref_Nm=2.0,  # type: ignore[arg-type]
                                      brake_release=True))
    phys.step(DT)
    assert phys.joint_state(16).current_A == pytest.approx(1.0)
