"""The layout of the use-case files (``trajectory.yaml``, ``gravity_comp.yaml``) as pydantic
models, in the reference implementation's key names.

The models check types, ranges, unknown and missing keys, and the joint ids against the
robot topology (passed as the validation context); the loaders here then check what
spans keys (the URDF and its limits, times of at least two periods, the same joints in
``homing_position`` and ``trajectory``, the shared gain check) and build the frozen
dataclasses of :mod:`marmctl.apps.usecase_config`, which imports this module when it
reads a file (pydantic is not imported at start-up).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from types import MappingProxyType
from typing import Annotated, Any

from annotated_types import Ge, Interval, Len

from marmctl.apps.model import JointLimits, read_joint_limits
from marmctl.apps.usecase_config import (
    MIN_PERIODS_PER_MOVE,
    TRAJECTORY_CONTROL_MODES,
    Gains,
    GravityConfig,
    ModelConfig,
    NetworkConfig,
    TrajectoryConfig,
    expand_path_variables,
)
from marmctl.config import RobotConfig
from marmctl.errors import ConfigError
from marmctl.protocol.messages import PERIOD_MAX_S, PERIOD_MIN_S, ControlMode
from marmctl.yaml_models import (
    UNSET,
    Document,
    FileModel,
    NonEmpty,
    check,
    finite_positive,
    period_band,
)

__all__ = ["GravityFile", "TrajectoryFile", "read_gravity_config", "read_trajectory_config"]

#: a client period in ms, inside the server's safety band (2.0-4.44 ms)
PeriodMs = Annotated[float, period_band(PERIOD_MIN_S * 1000.0, PERIOD_MAX_S * 1000.0)]


def _drive_id(value: Any, robot: RobotConfig) -> Any:
    """A joint id that is a drive of the robot."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"expected a joint id (integer), got {value!r}")
    drives = robot.drive_ids
    if value not in drives:
        try:
            what = f"node {value} is a {robot.node(value).device_class.value}, not a drive"
        except KeyError:
            what = f"{value} is not a joint of the robot"
        raise ValueError(f"{what} ({robot.source_path}; drives: {_ranges(drives)})")
    return value


def _control_mode(value: Any, context: Any) -> Any:
    if not isinstance(value, str) or value.lower() not in TRAJECTORY_CONTROL_MODES:
        raise ValueError(f"unknown control mode {value!r} (expected one of: "
                         f"{', '.join(TRAJECTORY_CONTROL_MODES)})")
    return value.lower()


def _all_drives(value: Any, robot: RobotConfig) -> Any:
    return list(robot.drive_ids) if value == "all" else value


DriveId = Annotated[int, check(_drive_id)]
Seconds = Annotated[float, finite_positive("s")]
GainList = Annotated[list[float], Len(5, 5)]


class _Network(FileModel):
    hostname: NonEmpty
    port: Annotated[int, Interval(ge=1, le=65535)]
    timeout: Annotated[float, finite_positive("ms")]


class _TrajectoryModel(FileModel):
    urdf_path: NonEmpty
    gravity_feedforward: bool = False


class _GravityModel(FileModel):
    urdf_path: NonEmpty


class TrajectoryFile(FileModel):
    network: _Network
    control_mode: Annotated[str, check(_control_mode)]
    gains: GainList
    UDP_period_ms: PeriodMs
    homing_position: dict[DriveId, float]
    homing_time_sec: Seconds
    trajectory: dict[DriveId, float]
    trajectory_time_sec: Seconds
    repeat_trj: Annotated[int, Ge(0)]
    slave_id_led: list[DriveId]
    model: _TrajectoryModel


class GravityFile(FileModel):
    network: _Network
    UDP_period_ms: PeriodMs
    gains: GainList
    ramp_time_sec: Seconds
    #: null: until interrupted
    duration_sec: Seconds | None
    model: _GravityModel
    #: ``all`` (or omitted): every drive
    joints: Annotated[list[DriveId], check(_all_drives)] = UNSET


# --------------------------------------------------------------------------- loaders
def read_trajectory_config(path: Path, robot: RobotConfig) -> TrajectoryConfig:
    """See :func:`marmctl.apps.usecase_config.load_trajectory_config`."""
    doc = Document(path)
    f = doc.validate(TrajectoryFile, context=robot)
    mode = TRAJECTORY_CONTROL_MODES[f.control_mode]
    urdf = _urdf(doc, f.model.urdf_path)
    limits = _limits(doc, urdf)
    if f.model.gravity_feedforward:
        _urdf_joints_on_robot(doc, limits, robot)
    homing = _positions(doc, "homing_position", f.homing_position, limits, urdf)
    trajectory = _positions(doc, "trajectory", f.trajectory, limits, urdf)
    gains = _gains(doc, f.gains, mode, tuple(homing), robot)
    missing = [j for j in homing if j not in trajectory]
    extra = [j for j in trajectory if j not in homing]
    if missing or extra:
        text = "must name the same joints as homing_position"
        text += f"; missing: {missing}" if missing else ""
        text += f"; not in homing_position: {extra}" if extra else ""
        raise doc.error(("trajectory",), text)
    period_ms = f.UDP_period_ms
    return TrajectoryConfig(
        network=_network(f.network),
        control_mode=mode,
        gains=gains,
        period_ms=period_ms,
        homing_position=MappingProxyType(homing),
        homing_time_s=_duration(doc, "homing_time_sec", f.homing_time_sec, period_ms),
        trajectory=MappingProxyType({j: trajectory[j] for j in homing}),
        trajectory_time_s=_duration(doc, "trajectory_time_sec", f.trajectory_time_sec,
                                    period_ms),
        repeat_trj=f.repeat_trj,
        led_ids=_unique(doc, "slave_id_led", f.slave_id_led),
        model=ModelConfig(urdf, f.model.gravity_feedforward),
        joint_limits=MappingProxyType({j: limits[j] for j in homing}),
        source_path=path,
    )


def read_gravity_config(path: Path, robot: RobotConfig) -> GravityConfig:
    """See :func:`marmctl.apps.usecase_config.load_gravity_config`."""
    doc = Document(path)
    f = doc.validate(GravityFile, context=robot)
    urdf = _urdf(doc, f.model.urdf_path)
    limits = _limits(doc, urdf)
    _urdf_joints_on_robot(doc, limits, robot)
    if f.joints is None:
        joints = robot.drive_ids
    else:
        if not f.joints:
            raise doc.error(("joints",), "no joints given (use 'all' for every drive)")
        joints = _unique(doc, "joints", f.joints)
    for i, joint_id in enumerate(joints):
        if joint_id not in limits:
            listed = isinstance(doc.data.get("joints"), list)
            loc = ("joints", i) if listed else ("model", "urdf_path")
            raise doc.error(loc, f"joint {joint_id} is not in the URDF {urdf}")
    gains = _gains(doc, f.gains, ControlMode.IMPEDANCE, joints, robot)
    period_ms = f.UDP_period_ms
    return GravityConfig(
        network=_network(f.network),
        period_ms=period_ms,
        gains=gains,
        ramp_time_s=_duration(doc, "ramp_time_sec", f.ramp_time_sec, period_ms),
        duration_s=None if f.duration_sec is None else _duration(
            doc, "duration_sec", f.duration_sec, period_ms),
        joints=joints,
        model=ModelConfig(urdf),
        source_path=path,
    )


def _network(n: _Network) -> NetworkConfig:
    return NetworkConfig(hostname=n.hostname, port=n.port, timeout_ms=n.timeout)


def _duration(doc: Document, key: str, value: float, period_ms: float) -> float:
    shortest = MIN_PERIODS_PER_MOVE * period_ms / 1000.0
    if value < shortest - 1e-12:
        raise doc.error((key,), f"{value!r} s is shorter than {MIN_PERIODS_PER_MOVE} periods "
                        f"({MIN_PERIODS_PER_MOVE} x {period_ms:g} ms = {shortest:g} s)")
    return value


def _gains(doc: Document, values: Sequence[float], mode: ControlMode,
           joints: Sequence[int], robot: RobotConfig) -> Gains:
    """The shared gain check (:mod:`marmctl.motion_limits`: the EDS limits of 0x2002 and
    the mode's meaning), at the first gain that fails."""
    from marmctl.motion_limits import MotionLimits

    limits = MotionLimits.default(robot.source_path)
    for k, value in enumerate(values):
        problems = dict.fromkeys(p.split(": ", 1)[1] for j in joints
                                 if (p := limits.gain_problem(j, mode, k, value)))
        if problems:
            raise doc.error(("gains", k), "; ".join(problems))
    return (values[0], values[1], values[2], values[3], values[4])


def _urdf(doc: Document, text: str) -> Path:
    loc = ("model", "urdf_path")
    try:
        expanded = expand_path_variables(text, doc.base)
    except (KeyError, ValueError) as exc:
        raise doc.error(loc, f"{exc.args[0]} (in {text!r})") from None
    path = (doc.base / Path(expanded).expanduser()).resolve()
    if not path.is_file():
        raise doc.error(loc, f"file not found: {path}")
    return path


def _limits(doc: Document, urdf: Path) -> dict[int, JointLimits]:
    try:
        return read_joint_limits(urdf)
    except ConfigError as exc:
        raise doc.error(("model", "urdf_path"), str(exc)) from None


def _urdf_joints_on_robot(doc: Document, limits: Mapping[int, JointLimits],
                          robot: RobotConfig) -> None:
    """Every moving joint of the URDF must be a drive (the model needs them all)."""
    foreign = sorted(set(limits) - set(robot.drive_ids))
    if foreign:
        raise doc.error(("model", "urdf_path"), f"the URDF's joint(s) {foreign} are not "
                        f"drives of the robot ({robot.source_path})")


def _positions(doc: Document, key: str, values: Mapping[int, float],
               limits: Mapping[int, JointLimits], urdf: Path) -> dict[int, float]:
    if not values:
        raise doc.error((key,), "no joints given")
    for joint_id, value in values.items():
        if joint_id not in limits:
            raise doc.error((key, joint_id), f"joint {joint_id} is not in the URDF {urdf}",
                            at_key=True)
        lim = limits[joint_id]
        if not lim.contains(value):
            raise doc.error((key, joint_id), f"{value!r} rad is outside the limits of "
                            f"{lim.name} [{lim.lower_rad:g}, {lim.upper_rad:g}] rad ({urdf})")
    return dict(values)


def _unique(doc: Document, key: str, ids: Sequence[int]) -> tuple[int, ...]:
    seen: dict[int, int] = {}
    for i, joint_id in enumerate(ids):
        if joint_id in seen:
            raise doc.error((key, i), f"duplicate id {joint_id} (also {key}[{seen[joint_id]}])")
        seen[joint_id] = i
    return tuple(seen)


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
