"""Tests of marmctl.apps.model: the controller's own pinocchio model vs the simulator's."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from marmctl.apps.model import JointLimits, RobotModel, joint_id_of, read_joint_limits
from marmctl.errors import ConfigError
from slave_emulators.physics import physics_from_config

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "configs" / "marm.yaml"
URDF = ROOT / "configs" / "urdf" / "marm.urdf"
JOINTS = tuple(10 * a + j for a in (1, 2, 3) for j in range(1, 7))

ARM_POSES = [
    (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),  # stretched out horizontally
    (-0.75, -1.0, -1.0, -0.75, 1.0, -0.75),  # the paper's homing pose
    (0.0, -1.6, -2.0, 0.0, -0.4, 0.0),  # trajectory.yaml
    (2.5, 1.9, 2.4, -2.9, -1.9, 2.9),  # near the limits
]


def _pose(arm_pose: tuple[float, ...], arm_offsets: tuple[float, ...] = (0.0, 0.1, -0.2)
          ) -> dict[int, float]:
    """The same arm pose on all three arms, slightly different per arm."""
    out = {}
    for a, offset in zip((1, 2, 3), arm_offsets, strict=True):
        for j, value in enumerate(arm_pose, start=1):
            limit = 1.95 if j in (2, 5) else 2.55
            out[10 * a + j] = float(np.clip(value + offset, -limit, limit))
    return out


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return RobotModel.from_urdf(URDF, JOINTS)


@pytest.mark.parametrize("arm_pose", ARM_POSES)
def test_gravity_matches_the_simulator(model: RobotModel, arm_pose: tuple[float, ...]) -> None:
    pose = _pose(arm_pose)
    physics = physics_from_config(CONFIG, initial_positions=pose)
    expected = physics.gravity_torques()  # the simulator's model, armature and all
    got = model.gravity_torques_by_id(pose)
    assert set(got) == set(expected)
    for jid in JOINTS:
        assert got[jid] == pytest.approx(expected[jid], abs=1e-9), jid
    vector = model.gravity_torques(pose)
    assert vector.shape == (18,)
    assert np.allclose(vector, [expected[j] for j in JOINTS], atol=1e-9)


def test_zero_pose_loads(model: RobotModel) -> None:
    """The horizontal arm loads joints 2, 3 and 5; joints 1, 4 and 6 carry nothing."""
    g = model.gravity_torques_by_id(dict.fromkeys(JOINTS, 0.0))
    for a in (1, 2, 3):
        assert abs(g[10 * a + 2]) > 80.0
        assert abs(g[10 * a + 3]) > 30.0
        assert abs(g[10 * a + 5]) > 1.0
        for j in (1, 4, 6):
            assert abs(g[10 * a + j]) < 1e-9


def test_joint_order_follows_joint_ids() -> None:
    reordered = tuple(reversed(JOINTS))
    model = RobotModel.from_urdf(URDF, reordered)
    assert model.joint_ids == reordered
    pose = _pose(ARM_POSES[1])
    by_id = RobotModel.from_urdf(URDF).gravity_torques_by_id(pose)
    vector = model.gravity_torques(np.array([pose[j] for j in reordered]))
    assert np.allclose(vector, [by_id[j] for j in reordered])
    assert model.index(11) == 17 and model.index(36) == 0


def test_default_order_is_by_id() -> None:
    assert RobotModel.from_urdf(URDF).joint_ids == JOINTS


def test_mass_scale_scales_gravity(model: RobotModel) -> None:
    pose = _pose(ARM_POSES[1])
    light = RobotModel.from_urdf(URDF, JOINTS, mass_scale=0.95)
    assert light.mass_scale == 0.95
    assert np.allclose(light.gravity_torques(pose), 0.95 * model.gravity_torques(pose))


def test_no_armature(model: RobotModel) -> None:
    """The controller's model is the URDF alone: the armature belongs to the simulator."""
    assert np.all(np.asarray(model.pinocchio_model.armature) == 0.0)


def test_joint_limits(model: RobotModel) -> None:
    physics = physics_from_config(CONFIG)
    from_xml = read_joint_limits(URDF)
    assert tuple(sorted(from_xml)) == JOINTS
    for jid in JOINTS:
        lim = model.joint_limits(jid)
        assert isinstance(lim, JointLimits)
        assert lim == from_xml[jid]
        assert (lim.lower_rad, lim.upper_rad) == physics.position_limits(jid)
        assert lim.effort_Nm == physics.effort_limit(jid)
        assert lim.velocity_rad_s == physics.velocity_limit(jid)
        assert lim.name == f"arm{jid // 10}_joint{jid % 10}"
    assert model.joint_limits(12).contains(-2.0)
    assert not model.joint_limits(12).contains(-2.0001)
    with pytest.raises(KeyError):
        model.joint_limits(17)


def test_joint_id_of() -> None:
    assert joint_id_of("arm2_joint5") == 25
    assert joint_id_of("arm1_ft_joint") is None
    assert joint_id_of("imu_joint") is None
    assert joint_id_of("arm1_joint0") is None


def test_bad_inputs(model: RobotModel) -> None:
    pose = _pose(ARM_POSES[0])
    del pose[23]
    with pytest.raises(KeyError, match="23"):
        model.gravity_torques(pose)
    with pytest.raises(ValueError):
        model.gravity_torques(np.zeros(17))
    with pytest.raises(ValueError):
        model.gravity_torques(np.full(18, np.nan))


def test_bad_models(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="do not match"):
        RobotModel.from_urdf(URDF, JOINTS[:-1])
    with pytest.raises(ConfigError, match="duplicates"):
        RobotModel.from_urdf(URDF, (*JOINTS[:-1], 11))
    with pytest.raises(ConfigError, match="not found"):
        RobotModel.from_urdf(tmp_path / "nope.urdf")
    with pytest.raises(ValueError):
        RobotModel.from_urdf(URDF, mass_scale=0.0)
    bad = tmp_path / "bad.urdf"
    bad.write_text(URDF.read_text().replace('"arm1_joint1"', '"shoulder"'))
    with pytest.raises(ConfigError, match="shoulder"):
        RobotModel.from_urdf(bad)


def test_read_joint_limits_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot><joint")
    with pytest.raises(ConfigError, match="invalid URDF"):
        read_joint_limits(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        read_joint_limits(tmp_path / "nope.urdf")
    text = URDF.read_text()
    bad.write_text(text.replace('name="arm1_joint1" type="revolute"',
                                'name="arm1_joint1" type="continuous"'))
    with pytest.raises(ConfigError, match="continuous"):
        read_joint_limits(bad)
    bad.write_text(text.replace('lower="-2.9" upper="2.9"', 'lower="2.9" upper="-2.9"', 1))
    with pytest.raises(ConfigError, match="lower limit"):
        read_joint_limits(bad)


def test_marmctl_never_imports_slave_emulators() -> None:
    pattern = re.compile(r"^\s*(from|import)\s+slave_emulators", re.MULTILINE)
    for source in (ROOT / "marmctl" / "apps").glob("*.py"):
        assert not pattern.search(source.read_text()), source
