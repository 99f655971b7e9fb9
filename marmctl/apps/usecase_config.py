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

Everything is checked before anything moves; every problem raises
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

import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import yaml

from marmctl.apps.model import JointLimits, read_joint_limits
from marmctl.config import RobotConfig, YamlReader, load_robot_config
from marmctl.errors import ConfigError
from marmctl.protocol.messages import PERIOD_MAX_S, PERIOD_MIN_S, ControlMode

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

_PERIOD_MIN_MS = PERIOD_MIN_S * 1000.0
_PERIOD_MAX_MS = PERIOD_MAX_S * 1000.0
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
    reader = _UseCaseReader(Path(path or DEFAULT_TRAJECTORY_CONFIG_PATH), robot)
    return reader.trajectory()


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
    reader = _UseCaseReader(Path(path or DEFAULT_GRAVITY_CONFIG_PATH), robot)
    return reader.gravity()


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


# --------------------------------------------------------------------------- reader
_Node = yaml.Node


class _UseCaseReader(YamlReader):
    """The use-case checks on top of the topology loader's line-aware reader."""

    def __init__(self, path: Path, robot: RobotConfig | None) -> None:
        super().__init__(path)
        self._robot = robot

    @property
    def robot(self) -> RobotConfig:
        if self._robot is None:
            self._robot = load_robot_config()
        return self._robot

    # -- shapes
    def section(self, node: _Node, where: str, required: tuple[str, ...],
                optional: tuple[str, ...] = ()) -> dict[str, _Node]:
        """The values of a mapping with these required and optional string keys."""
        names = required + optional
        values: dict[str, _Node] = {}
        for key, key_node, value_node in self.mapping(node, where):
            if key not in names:
                raise self.error(key_node, self.join(where, key),
                                 f"unknown key (expected one of: {', '.join(names)})")
            values[str(key)] = value_node
        missing = [n for n in required if n not in values]
        if missing:
            raise self.error(node, self.join(where, missing[0]),
                             f"missing key {missing[0]!r}" + (f" (also missing: "
                             f"{', '.join(missing[1:])})" if missing[1:] else ""))
        return values

    def sequence(self, node: _Node, where: str) -> list[_Node]:
        if not isinstance(node, yaml.SequenceNode):
            raise self.error(node, where, f"expected a list, got {self.kind(node)}")
        return list(node.value)

    def is_null(self, node: _Node) -> bool:
        return isinstance(node, yaml.ScalarNode) and node.tag == "tag:yaml.org,2002:null"

    # -- common sections
    def network(self, node: _Node) -> NetworkConfig:
        f = self.section(node, "network", ("hostname", "port", "timeout"))
        return NetworkConfig(
            hostname=self.string(f["hostname"], "network.hostname"),
            port=self.integer(f["port"], "network.port", 1, 65535),
            timeout_ms=self.positive(f["timeout"], "network.timeout", "ms"),
        )

    def positive(self, node: _Node, where: str, unit: str) -> float:
        value = self.number(node, where)
        if not math.isfinite(value) or value <= 0:
            raise self.error(node, where, f"{value!r} {unit} must be a finite number > 0")
        return value

    def period(self, node: _Node) -> float:
        where = "UDP_period_ms"
        value = self.number(node, where)
        # a little tolerance so that 4.44 (the rounded 1/225 s) stays inside
        if not (_PERIOD_MIN_MS - 1e-9 <= value <= _PERIOD_MAX_MS + 1e-9):
            raise self.error(node, where, f"{value!r} ms is outside the allowed "
                             f"{_PERIOD_MIN_MS:.2f}..{_PERIOD_MAX_MS:.2f} ms "
                             "(225..500 Hz)")
        return value

    def duration(self, node: _Node, where: str, period_ms: float) -> float:
        value = self.positive(node, where, "s")
        shortest = MIN_PERIODS_PER_MOVE * period_ms / 1000.0
        if value < shortest - 1e-12:
            raise self.error(node, where, f"{value!r} s is shorter than "
                             f"{MIN_PERIODS_PER_MOVE} periods ({MIN_PERIODS_PER_MOVE} x "
                             f"{period_ms:g} ms = {shortest:g} s)")
        return value

    def gains(self, node: _Node, where: str = "gains") -> Gains:
        items = self.sequence(node, where)
        if len(items) != 5:
            raise self.error(node, where, f"expected 5 gains, got {len(items)}")
        values = []
        for i, item in enumerate(items):
            value = self.number(item, f"{where}[{i}]")
            if not math.isfinite(value):
                raise self.error(item, f"{where}[{i}]", f"{value!r} must be a finite number")
            values.append(value)
        return (values[0], values[1], values[2], values[3], values[4])

    def check_gains(self, node: _Node, mode: ControlMode, gains: Gains,
                    joints: Sequence[int], where: str = "gains") -> None:
        """The shared gain check (:mod:`marmctl.motion_limits`: the EDS limits of 0x2002
        and the mode's meaning), at the first gain that fails."""
        from marmctl.motion_limits import MotionLimits

        limits = MotionLimits.default(self.robot.source_path)
        for k, item in enumerate(self.sequence(node, where)):
            problems = dict.fromkeys(p.split(": ", 1)[1] for j in joints
                                     if (p := limits.gain_problem(j, mode, k, gains[k])))
            if problems:
                raise self.error(item, f"{where}[{k}]", "; ".join(problems))

    def drive_id(self, node: _Node, where: str) -> int:
        """A joint id that must be a drive of the robot."""
        value = self.scalar(node, where)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(node, where, f"expected a joint id (integer), got {value!r}")
        drives = self.robot.drive_ids
        if value not in drives:
            try:
                kind = f"node {value} is a {self.robot.node(value).device_class.value}, "
                kind += "not a drive"
            except KeyError:
                kind = f"{value} is not a joint of the robot"
            raise self.error(node, where, f"{kind} ({self.robot.source_path}; drives: "
                             f"{_ranges(drives)})")
        return value

    def model(self, node: _Node, allow_feedforward: bool) -> tuple[ModelConfig, _Node]:
        optional = ("gravity_feedforward",) if allow_feedforward else ()
        f = self.section(node, "model", ("urdf_path",), optional)
        urdf = self.path_value(f["urdf_path"], "model.urdf_path")
        feedforward = False
        if "gravity_feedforward" in f:
            feedforward = self.boolean(f["gravity_feedforward"], "model.gravity_feedforward")
        return ModelConfig(urdf, feedforward), f["urdf_path"]

    def path_value(self, node: _Node, where: str) -> Path:
        text = self.string(node, where)
        try:
            expanded = expand_path_variables(text, self.base)
        except (KeyError, ValueError) as exc:
            raise self.error(node, where, f"{exc.args[0]} (in {text!r})") from None
        path = (self.base / Path(expanded).expanduser()).resolve()
        if not path.is_file():
            raise self.error(node, where, f"file not found: {path}")
        return path

    def limits(self, urdf_node: _Node, urdf: Path) -> dict[int, JointLimits]:
        try:
            return read_joint_limits(urdf)
        except ConfigError as exc:
            raise self.error(urdf_node, "model.urdf_path", str(exc)) from None

    def urdf_joints_on_robot(self, urdf_node: _Node,
                             limits: Mapping[int, JointLimits]) -> None:
        """Every moving joint of the URDF must be a drive (the model needs them all)."""
        foreign = sorted(set(limits) - set(self.robot.drive_ids))
        if foreign:
            raise self.error(urdf_node, "model.urdf_path",
                             f"the URDF's joint(s) {foreign} are not drives of the robot "
                             f"({self.robot.source_path})")

    def positions(self, node: _Node, where: str,
                  limits: Mapping[int, JointLimits], urdf: Path) -> dict[int, float]:
        items = self.mapping(node, where)
        if not items:
            raise self.error(node, where, "no joints given")
        result: dict[int, float] = {}
        for key, key_node, value_node in items:
            # a mapping keyed by ids: homing_position[11], or homing_position['11']
            at = f"{where}[{key!r}]"
            joint_id = self.drive_id(key_node, at)
            if joint_id not in limits:
                raise self.error(key_node, at, f"joint {joint_id} is not in the URDF {urdf}")
            value = self.number(value_node, at)
            lim = limits[joint_id]
            if not math.isfinite(value) or not lim.contains(value):
                raise self.error(value_node, at, f"{value!r} rad is outside the limits of "
                                 f"{lim.name} [{lim.lower_rad:g}, {lim.upper_rad:g}] rad "
                                 f"({urdf})")
            result[joint_id] = value
        return result

    def led_ids(self, node: _Node) -> tuple[int, ...]:
        where = "slave_id_led"
        ids: dict[int, int] = {}
        for i, item in enumerate(self.sequence(node, where)):
            joint_id = self.drive_id(item, f"{where}[{i}]")
            if joint_id in ids:
                raise self.error(item, f"{where}[{i}]", f"duplicate id {joint_id} "
                                 f"(also {where}[{ids[joint_id]}])")
            ids[joint_id] = i
        return tuple(ids)

    def joints(self, node: _Node) -> tuple[int, ...]:
        where = "joints"
        if isinstance(node, yaml.ScalarNode) and self.scalar(node, where) == "all":
            return self.robot.drive_ids
        items = self.sequence(node, where)
        if not items:
            raise self.error(node, where, "no joints given (use 'all' for every drive)")
        ids: dict[int, int] = {}
        for i, item in enumerate(items):
            joint_id = self.drive_id(item, f"{where}[{i}]")
            if joint_id in ids:
                raise self.error(item, f"{where}[{i}]", f"duplicate id {joint_id} "
                                 f"(also {where}[{ids[joint_id]}])")
            ids[joint_id] = i
        return tuple(ids)

    # -- documents
    def trajectory(self) -> TrajectoryConfig:
        root = self.compose()
        f = self.section(root, "", (
            "network", "control_mode", "gains", "UDP_period_ms", "homing_position",
            "homing_time_sec", "trajectory", "trajectory_time_sec", "repeat_trj",
            "slave_id_led", "model"))
        network = self.network(f["network"])
        mode_value = self.scalar(f["control_mode"], "control_mode")
        mode = (TRAJECTORY_CONTROL_MODES.get(mode_value.lower())
                if isinstance(mode_value, str) else None)
        if mode is None:
            raise self.error(f["control_mode"], "control_mode",
                             f"unknown control mode {mode_value!r} (expected one of: "
                             f"{', '.join(TRAJECTORY_CONTROL_MODES)})")
        gains = self.gains(f["gains"])
        period_ms = self.period(f["UDP_period_ms"])
        model, urdf_node = self.model(f["model"], allow_feedforward=True)
        limits = self.limits(urdf_node, model.urdf_path)
        if model.gravity_feedforward:
            self.urdf_joints_on_robot(urdf_node, limits)
        homing = self.positions(f["homing_position"], "homing_position", limits,
                                model.urdf_path)
        trajectory = self.positions(f["trajectory"], "trajectory", limits,
                                    model.urdf_path)
        self.check_gains(f["gains"], mode, gains, tuple(homing))
        missing = [j for j in homing if j not in trajectory]
        extra = [j for j in trajectory if j not in homing]
        if missing or extra:
            text = "must name the same joints as homing_position"
            text += f"; missing: {missing}" if missing else ""
            text += f"; not in homing_position: {extra}" if extra else ""
            raise self.error(f["trajectory"], "trajectory", text)
        return TrajectoryConfig(
            network=network,
            control_mode=mode,
            gains=gains,
            period_ms=period_ms,
            homing_position=MappingProxyType(homing),
            homing_time_s=self.duration(f["homing_time_sec"], "homing_time_sec", period_ms),
            trajectory=MappingProxyType({j: trajectory[j] for j in homing}),
            trajectory_time_s=self.duration(f["trajectory_time_sec"], "trajectory_time_sec",
                                            period_ms),
            repeat_trj=self.integer(f["repeat_trj"], "repeat_trj", 0),
            led_ids=self.led_ids(f["slave_id_led"]),
            model=model,
            joint_limits=MappingProxyType({j: limits[j] for j in homing}),
            source_path=self.path,
        )

    def gravity(self) -> GravityConfig:
        root = self.compose()
        f = self.section(root, "", ("network", "UDP_period_ms", "gains", "ramp_time_sec",
                                    "duration_sec", "model"), ("joints",))
        network = self.network(f["network"])
        period_ms = self.period(f["UDP_period_ms"])
        gains = self.gains(f["gains"])
        model, urdf_node = self.model(f["model"], allow_feedforward=False)
        limits = self.limits(urdf_node, model.urdf_path)
        self.urdf_joints_on_robot(urdf_node, limits)
        joints = self.joints(f["joints"]) if "joints" in f else self.robot.drive_ids
        for i, joint_id in enumerate(joints):
            if joint_id not in limits:
                if "joints" in f and isinstance(f["joints"], yaml.SequenceNode):
                    node, where = f["joints"].value[i], f"joints[{i}]"
                else:
                    node, where = urdf_node, "model.urdf_path"
                raise self.error(node, where,
                                 f"joint {joint_id} is not in the URDF {model.urdf_path}")
        self.check_gains(f["gains"], ControlMode.IMPEDANCE, gains, joints)
        duration_node = f["duration_sec"]
        duration = (None if self.is_null(duration_node)
                    else self.duration(duration_node, "duration_sec", period_ms))
        return GravityConfig(
            network=network,
            period_ms=period_ms,
            gains=gains,
            ramp_time_s=self.duration(f["ramp_time_sec"], "ramp_time_sec", period_ms),
            duration_s=duration,
            joints=joints,
            model=model,
            source_path=self.path,
        )


def _ranges(ids: tuple[int, ...]) -> str:
    """``11..16, 21..26`` for consecutive runs of ids."""
    parts: list[str] = []
    run: list[int] = []
    for i in sorted(ids):
        if run and i != run[-1] + 1:
            parts.append(f"{run[0]}..{run[-1]}" if len(run) > 1 else str(run[0]))
            run = []
        run.append(i)
    if run:
        parts.append(f"{run[0]}..{run[-1]}" if len(run) > 1 else str(run[0]))
    return ", ".join(parts)
