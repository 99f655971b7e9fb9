"""Use cases built on the client API: trajectory generator, gravity compensation, GMV.

The pure parts (no sockets, threads or clocks; callers pass the time), imported here:

* :mod:`marmctl.apps.usecase_config` -- the configuration files of the paper's figure
  10 (``configs/trajectory.yaml``, ``configs/gravity_comp.yaml``), validated;
* :mod:`marmctl.apps.model` -- the controller's own pinocchio model from the URDF
  (gravity torques, joint limits), joints ordered by drive id;
* :mod:`marmctl.apps.trajectory` -- quintic (minimum-jerk) profiles, the homing /
  trajectory plan sampled at the period, tracking-error statistics;
* :mod:`marmctl.apps.gravity` -- the smooth gain ramp and the per-period
  gravity-compensation references.

The jobs, one module each, on the control layer's job template and reference stream
(:mod:`marmctl.control.jobs`, :mod:`marmctl.control.stream`):
:mod:`marmctl.apps.trajectory_job`, :mod:`marmctl.apps.gravity_job`,
:mod:`marmctl.apps.gmv` (figure 11), and their torque-control building blocks
:mod:`marmctl.apps.torque`.

They never import ``slave_emulators``: the controller model is built from the URDF.
"""

from marmctl.apps.gravity import (
    GainRamp,
    GravityCompensation,
    GravityReferences,
    Phase,
    gravity_reference,
)
from marmctl.apps.model import JointLimits, RobotModel, read_joint_limits
from marmctl.apps.trajectory import (
    Segment,
    TrackingStats,
    TrajectoryPlan,
    TrajectorySample,
    quintic,
)
from marmctl.apps.usecase_config import (
    GravityConfig,
    ModelConfig,
    NetworkConfig,
    TrajectoryConfig,
    load_gravity_config,
    load_trajectory_config,
)

__all__ = [
    "GainRamp",
    "GravityCompensation",
    "GravityConfig",
    "GravityReferences",
    "JointLimits",
    "ModelConfig",
    "NetworkConfig",
    "Phase",
    "RobotModel",
    "Segment",
    "TrackingStats",
    "TrajectoryConfig",
    "TrajectoryPlan",
    "TrajectorySample",
    "gravity_reference",
    "load_gravity_config",
    "load_trajectory_config",
    "quintic",
    "read_joint_limits",
]
