"""The layout of the robot topology file (``configs/marm.yaml``) as pydantic models.

:func:`read_robot_config` validates a file with these models (types, ranges, unknown and
missing keys) and then checks what spans entries (duplicate ids and names, EDS files
that exist, a drive's joint index in ``actuators``) before it builds the frozen
:class:`~marmctl.config.RobotConfig`. :func:`marmctl.config.load_robot_config` imports
this module when it reads a file (pydantic is not imported at start-up).
"""

from __future__ import annotations

from pathlib import Path
from types import MappingProxyType
from typing import Annotated

from annotated_types import Ge, Gt, Interval
from pydantic import Field

from marmctl.config import (
    JOINTS_PER_ARM,
    MAX_NODE_ID,
    MIN_NODE_ID,
    ActuatorConfig,
    BusConfig,
    DeviceClass,
    NodeConfig,
    RobotConfig,
    SafetyConfig,
    SafetyScope,
    SimulationConfig,
)
from marmctl.yaml_models import UNSET, Document, FileModel, NonEmpty, Scalar

__all__ = ["RobotFile", "read_robot_config"]

_S = SafetyConfig()


class _Robot(FileModel):
    name: NonEmpty
    urdf: NonEmpty


class _Bus(FileModel):
    interface: NonEmpty
    channel: Scalar
    fd: bool
    sync_cob_id: Annotated[int, Interval(ge=1, le=0x7FF)]
    heartbeat_period_ms: Annotated[int, Interval(ge=0, le=0xFFFF)]
    bitrate: Annotated[int, Interval(ge=10_000, le=1_000_000)] = 1_000_000
    data_bitrate: Annotated[int, Interval(ge=10_000, le=20_000_000)] = 5_000_000


class _Node(FileModel):
    id: Annotated[int, Interval(ge=MIN_NODE_ID, le=MAX_NODE_ID)]
    class_: NonEmpty = Field(alias="class")
    name: NonEmpty
    eds: NonEmpty
    check_identity: bool = True


class _Actuator(FileModel):
    armature_kgm2: Annotated[float, Ge(0.0)]
    viscous_Nms_per_rad: Annotated[float, Ge(0.0)]
    coulomb_Nm: Annotated[float, Ge(0.0)]
    brake_holding_Nm: Annotated[float, Ge(0.0)]
    #: >= 0 like the others (the same message), and then > 0
    torque_constant_Nm_per_A: Annotated[float, Ge(0.0), Gt(0)]
    gear_ratio_motor_rad_per_link_rad: Annotated[float, Ge(0.0), Gt(0)]


class _Simulation(FileModel):
    substeps_per_cycle: Annotated[int, Interval(ge=1, le=1000)]
    brake_release_time_ms: Annotated[float, Ge(0.0)]
    brake_engage_time_ms: Annotated[float, Ge(0.0)]
    ambient_temperature_degC: Annotated[float, Interval(ge=-50.0, le=150.0)]


class _Safety(FileModel):
    """Every key optional; the defaults are :class:`~marmctl.config.SafetyConfig`'s."""

    rolling_window: Annotated[int, Interval(ge=2, le=100_000)] = _S.rolling_window
    comm_break_threshold_ms: Annotated[float, Interval(ge=0.1, le=10_000.0)] = \
        _S.comm_break_threshold_ms
    comm_break_hold_periods: Annotated[int, Interval(ge=0, le=100_000)] = \
        _S.comm_break_hold_periods
    comm_break_controlled_stop_ms: Annotated[float, Interval(ge=0.0, le=10_000.0)] = \
        _S.comm_break_controlled_stop_ms
    first_ref_max_jump_rad: Annotated[float, Interval(ge=0.0, le=10.0)] = \
        _S.first_ref_max_jump_rad
    client_silence_after_trip_ms: Annotated[float, Interval(ge=100.0, le=600_000.0)] = \
        _S.client_silence_after_trip_ms
    flight_recorder_s: Annotated[float, Interval(ge=0.0, le=600.0)] = _S.flight_recorder_s
    #: relative to the file; absent: the server's state directory
    flight_recorder_dir: NonEmpty = UNSET
    scope: NonEmpty = _S.scope.value


class RobotFile(FileModel):
    """The whole file (``safety`` is optional, ``safety:`` with nothing under it too)."""

    robot: _Robot
    bus: _Bus
    nodes: Annotated[list[_Node], Field(min_length=1)]
    actuators: dict[Annotated[int, Interval(ge=1, le=JOINTS_PER_ARM)], _Actuator]
    simulation: _Simulation
    safety: _Safety | None = None


def read_robot_config(path: Path) -> RobotConfig:
    """Read, validate and check a topology file (see :func:`marmctl.config.load_robot_config`)."""
    doc = Document(path)
    f = doc.validate(RobotFile)
    nodes: list[NodeConfig] = []
    ids: dict[int, int] = {}
    names: dict[str, int] = {}
    classes = ", ".join(c.value for c in DeviceClass)
    for i, n in enumerate(f.nodes):
        at = ("nodes", i)
        if n.id in ids:
            raise doc.error((*at, "id"), f"duplicate node id {n.id} (first at line "
                            f"{doc.line(('nodes', ids[n.id], 'id'))})")
        ids[n.id] = i
        try:
            device_class = DeviceClass(n.class_)
        except ValueError:
            raise doc.error((*at, "class"), f"unknown device class {n.class_!r} "
                            f"(expected one of: {classes})") from None
        if n.name in names:
            raise doc.error((*at, "name"), f"duplicate node name {n.name!r} (first at line "
                            f"{doc.line(('nodes', names[n.name], 'name'))})")
        names[n.name] = i
        eds = (doc.base / n.eds).resolve()
        if not eds.is_file():
            raise doc.error((*at, "eds"), f"file not found: {eds}")
        if device_class is DeviceClass.DRIVE and n.id % 10 not in f.actuators:
            raise doc.error((*at, "id"), f"drive {n.id} has joint index {n.id % 10}, "
                            "which has no entry in actuators")
        nodes.append(NodeConfig(n.id, device_class, n.name, eds, n.check_identity))
    return RobotConfig(
        name=f.robot.name,
        urdf_path=(doc.base / f.robot.urdf).resolve(),
        bus=BusConfig(**f.bus.model_dump()),
        nodes=tuple(nodes),
        actuators=MappingProxyType({i: ActuatorConfig(joint_index=i, **a.model_dump())
                                    for i, a in f.actuators.items()}),
        simulation=SimulationConfig(**f.simulation.model_dump()),
        source_path=path,
        safety=_safety(doc, f.safety),
    )


def _safety(doc: Document, s: _Safety | None) -> SafetyConfig:
    if s is None:
        return SafetyConfig()
    try:
        scope = SafetyScope(s.scope)
    except ValueError:
        raise doc.error(("safety", "scope"), f"{s.scope!r} is not a safety scope "
                        "(expected robot or arm)") from None
    values = s.model_dump(exclude={"scope", "flight_recorder_dir"})
    directory = "" if s.flight_recorder_dir is None else str(
        (doc.base / s.flight_recorder_dir).resolve())
    return SafetyConfig(**values, flight_recorder_dir=directory, scope=scope)
