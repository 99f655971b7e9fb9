"""Use-case configuration files (the paper's figure 10) -> frozen, validated dataclasses.

Two files, both in the format of the reference implementation (its key names are kept:
``UDP_period_ms``, ``homing_time_sec``, ``repeat_trj``, ``slave_id_led`` ...):

* ``configs/trajectory.yaml`` -> :func:`load_trajectory_config` -> :class:`TrajectoryConfig`
  (the joint-space trajectory generator);
* ``configs/gravity_comp.yaml`` -> :func:`load_gravity_config` -> :class:`GravityConfig`
  (gravity compensation).

The dataclass fields carry their unit in their name (``period_ms``, ``timeout_ms``,
``homing_time_s``); joint positions are ``{drive id: rad}`` mappings (read-only).

Paths (``model.urdf_path``) may contain variables: ``${PWD}`` is the directory of the
configuration file itself (not the shell's working directory -- as in the original,
whose configs say ``${PWD}/urdf/...``), any other ``${NAME}`` is the environment
variable ``NAME`` (an unset one is an error); ``~`` is the home directory. A relative
path is relative to the configuration file's directory.

The files' layout is a set of pydantic models in :mod:`marmctl.apps.usecase_schema`
(imported only when a file is read). Everything is checked before anything moves;
every problem raises
:class:`~marmctl.errors.ConfigError` naming the file, the line and the key::

    configs/trajectory.yaml:31: trajectory[12]: -2.5 rad is outside the limits of
    arm1_joint2 [-2.0, 2.0] rad (configs/urdf/marm.urdf)

Checked: unknown, missing and duplicate keys; wrong types; joint ids that are not
drives of the robot (topology from :func:`marmctl.config.load_robot_config`) or not in
the URDF; positions outside the URDF's joint limits; ``homing_position`` and
``trajectory`` naming different joints; times shorter than two periods; a period
outside 2.0-4.44 ms (225-500 Hz, the server's safety band); a control mode that is not
position/velocity/impedance/torque/idle; gains that are not 5 finite numbers, or outside
the EDS limits of 0x2002 or the mode's meaning (the shared check of
:mod:`marmctl.motion_limits`); LED ids that are not drives.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

from marmctl.apps.model import JointLimits
from marmctl.config import RobotConfig, load_robot_config
from marmctl.protocol.messages import ControlMode

__all__ = [
    "DEFAULT_GRAVITY_CONFIG_PATH",
    "DEFAULT_TRAJECTORY_CONFIG_PATH",
    "MIN_PERIODS_PER_MOVE",
    "TRAJECTORY_CONTROL_MODES",
    "Gains",
    "GravityConfig",
    "ModelConfig",
    "NetworkConfig",
    "TrajectoryConfig",
    "expand_path_variables",
    "load_gravity_config",
    "load_trajectory_config",
]

_CONFIGS = Path(__file__).resolve().parents[2] / "configs"
#: The shipped trajectory-generator configuration.
DEFAULT_TRAJECTORY_CONFIG_PATH = _CONFIGS / "trajectory.yaml"
#: The shipped gravity-compensation configuration.
DEFAULT_GRAVITY_CONFIG_PATH = _CONFIGS / "gravity_comp.yaml"

#: Every time (homing, trajectory, ramp, duration) must last at least this many periods.
MIN_PERIODS_PER_MOVE = 2
#: The control modes a trajectory configuration may name (by their lower-case name).
TRAJECTORY_CONTROL_MODES: Mapping[str, ControlMode] = MappingProxyType({
    "position": ControlMode.POSITION,
    "velocity": ControlMode.VELOCITY,
    "impedance": ControlMode.IMPEDANCE,
    "torque": ControlMode.TORQUE,
    "idle": ControlMode.IDLE,
})
#: The five gains of a motor reference (position: Kp, Ki, Kd, 0, 0; impedance:
#: stiffness, damping, tau_p, tau_f, tau_d).
Gains = tuple[float, float, float, float, float]

_VARIABLE = re.compile(r"\$\{([^}]*)\}")
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


# --------------------------------------------------------------------------- dataclasses
@dataclass(frozen=True)
class NetworkConfig:
    """Where the server is (``network``: ``hostname``, ``port``, ``timeout`` in ms)."""

    hostname: str
    port: int
    timeout_ms: float

    @property
    def timeout_s(self) -> float:
        """The reply timeout in seconds."""
        return self.timeout_ms / 1000.0


@dataclass(frozen=True)
class ModelConfig:
    """The robot model of a use case (``model``).

    :ivar urdf_path: the URDF, variables expanded, absolute.
    :ivar gravity_feedforward: (trajectory only, optional, default ``false``) send the
        gravity torque of the reference pose as the torque feed-forward of every
        reference; without it the default position gains let the extended shoulder sag
        ~5 mrad (92 Nm against the drive's 20 000 Nm/rad).
    """

    urdf_path: Path
    gravity_feedforward: bool = False


@dataclass(frozen=True)
class TrajectoryConfig:
    """The trajectory generator's configuration (``configs/trajectory.yaml``).

    YAML key -> field: ``UDP_period_ms`` -> ``period_ms``, ``homing_time_sec`` ->
    ``homing_time_s``, ``trajectory_time_sec`` -> ``trajectory_time_s``,
    ``slave_id_led`` -> ``led_ids``; the others keep their name.

    :ivar homing_position: ``{drive id: rad}``, in file order.
    :ivar trajectory: ``{drive id: rad}``, the same joints as ``homing_position``.
    :ivar repeat_trj: how many homing -> trajectory -> homing round trips.
    :ivar joint_limits: the URDF limits of the configured joints.
    """

    network: NetworkConfig
    control_mode: ControlMode
    gains: Gains
    period_ms: float
    homing_position: Mapping[int, float]
    homing_time_s: float
    trajectory: Mapping[int, float]
    trajectory_time_s: float
    repeat_trj: int
    led_ids: tuple[int, ...]
    model: ModelConfig
    joint_limits: Mapping[int, JointLimits]
    source_path: Path

    @property
    def period_s(self) -> float:
        """The reference period in seconds."""
        return self.period_ms / 1000.0

    @property
    def joint_ids(self) -> tuple[int, ...]:
        """The configured joints, in the order of ``homing_position``."""
        return tuple(self.homing_position)


@dataclass(frozen=True)
class GravityConfig:
    """The gravity compensation's configuration (``configs/gravity_comp.yaml``).

    YAML key -> field: ``UDP_period_ms`` -> ``period_ms``, ``ramp_time_sec`` ->
    ``ramp_time_s``, ``duration_sec`` -> ``duration_s``; the others keep their name.

    :ivar gains: the impedance gains the motors start with and return to (stiffness,
        damping, tau_p, tau_f, tau_d); stiffness and damping are ramped to zero.
    :ivar ramp_time_s: time of each gain ramp (down at the start, up at the end).
    :ivar duration_s: time at zero gains between the two ramps; ``None`` (YAML
        ``null``) = until interrupted (Ctrl-C).
    :ivar joints: the compensated joints (YAML ``all`` or omitted = every drive).
    """

    network: NetworkConfig
    period_ms: float
    gains: Gains
    ramp_time_s: float
    duration_s: float | None
    joints: tuple[int, ...]
    model: ModelConfig
    source_path: Path

    @property
    def period_s(self) -> float:
        """The reference period in seconds."""
        return self.period_ms / 1000.0


# --------------------------------------------------------------------------- loaders
def load_trajectory_config(path: Path | str | None = None,
                           robot: RobotConfig | None = None) -> TrajectoryConfig:
    """Load and validate a trajectory-generator configuration.

    :param path: the YAML file; ``None`` = the shipped ``configs/trajectory.yaml``.
    :param robot: the robot topology the ids are checked against; ``None`` =
        :func:`marmctl.config.load_robot_config` (``$MARM_CONFIG`` or the default).
    :raises ConfigError: the file (or the robot topology, or the URDF) cannot be read
        or parsed, or any check of the module docstring fails; the message names the
        file, the line and the key.
    """
    from marmctl.apps.usecase_schema import read_trajectory_config  # pydantic: on reading

    return read_trajectory_config(Path(path or DEFAULT_TRAJECTORY_CONFIG_PATH),
                                  robot or load_robot_config())


def load_gravity_config(path: Path | str | None = None,
                        robot: RobotConfig | None = None) -> GravityConfig:
    """Load and validate a gravity-compensation configuration.

    :param path: the YAML file; ``None`` = the shipped ``configs/gravity_comp.yaml``.
    :param robot: the robot topology the ids are checked against; ``None`` =
        :func:`marmctl.config.load_robot_config` (``$MARM_CONFIG`` or the default).
    :raises ConfigError: the file (or the robot topology, or the URDF) cannot be read
        or parsed, or any check of the module docstring fails; the message names the
        file, the line and the key.
    """
    from marmctl.apps.usecase_schema import read_gravity_config  # pydantic: on reading

    return read_gravity_config(Path(path or DEFAULT_GRAVITY_CONFIG_PATH),
                               robot or load_robot_config())


def expand_path_variables(text: str, config_dir: Path,
                          environ: Mapping[str, str] | None = None) -> str:
    """Expand ``${PWD}`` (= ``config_dir``) and ``${NAME}`` (environment) in a path.

    A ``$`` not followed by ``{`` is kept as it is.

    :raises KeyError: a variable is not set (the message names it).
    :raises ValueError: a ``${`` is not closed or names no valid variable.
    """
    env = os.environ if environ is None else environ

    def substitute(match: re.Match[str]) -> str:
        name = match.group(1)
        if not _NAME.match(name):
            raise ValueError(f"invalid variable name ${{{name}}}")
        if name == "PWD":
            return str(config_dir)
        if name not in env:
            raise KeyError(f"environment variable {name} is not set")
        return env[name]

    expanded = _VARIABLE.sub(substitute, text)
    if "${" in _VARIABLE.sub("", text):
        raise ValueError("unclosed '${' in path")
    return expanded
