"""The layout of a procedure file as pydantic models: the file, and the parameters of each
step kind (in the YAML's key names).

:func:`read_procedure` validates the file, then each step on its own (every error of
every step is collected, the file is checked to the end), builds the frozen step
dataclasses of :mod:`marmctl.procedures.schema` and hands them to its sequence check.
Node ids are checked against the robot topology, passed as the validation context.
:func:`marmctl.procedures.schema.load_procedure` imports this module when it reads a
file (pydantic is not imported at start-up).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Annotated, Any

from annotated_types import Interval, Len
from pydantic import create_model

from marmctl.config import RobotConfig
from marmctl.errors import ConfigError
from marmctl.motion_limits import QUINTIC_PEAK_VELOCITY_FACTOR, MotionLimits
from marmctl.procedures import schema as s
from marmctl.protocol.messages import PERIOD_MAX_S, PERIOD_MIN_S, ControlMode, FaultKind
from marmctl.yaml_models import (
    UNSET,
    Document,
    FileModel,
    NonEmpty,
    Scalar,
    check,
    finite_positive,
    period_band,
    where,
)

__all__ = ["PARAMETERS", "ProcedureFile", "read_procedure"]

#: a client period in ms, inside the server's safety band (2.0-4.44 ms)
PeriodMs = Annotated[float, period_band(PERIOD_MIN_S * 1000.0, PERIOD_MAX_S * 1000.0)]


# --------------------------------------------------------------------------- field types
def _node_of(device_class: str | None) -> Callable[[Any, RobotConfig], Any]:
    def node_id(value: Any, robot: RobotConfig) -> Any:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"expected a node id (integer), got {value!r}")
        try:
            cfg = robot.node(value)
        except KeyError:
            raise ValueError(f"node {value} is not in the robot topology "
                             f"({robot.source_path})") from None
        if device_class is not None and cfg.device_class.value != device_class:
            raise ValueError(f"node {value} is the {cfg.device_class.value} {cfg.name}, "
                             f"not a {device_class}")
        return value

    return node_id


def _all_or_one(device_class: str) -> Callable[[Any, RobotConfig], Any]:
    """``all``, one id, or a list of ids of ``device_class``."""
    one = _node_of(device_class)

    def expand(value: Any, robot: RobotConfig) -> Any:
        if value == "all":
            return [n.node_id for n in robot.nodes if n.device_class.value == device_class]
        if not isinstance(value, list):
            return [one(value, robot)]
        if not value:
            raise ValueError("empty list (use 'all' for every one)")
        return value

    return expand


def _distinct(ids: list[int], context: Any) -> list[int]:
    seen = [j for i, j in enumerate(ids) if j in ids[:i]]
    if seen:
        raise ValueError(f"duplicate id {seen[0]}")
    return ids


def _choice(options: tuple[str, ...]) -> Callable[[Any, Any], Any]:
    def test(value: Any, context: Any) -> Any:
        if not isinstance(value, str) or value.lower() not in options:
            raise ValueError(f"{value!r} is not one of: {', '.join(options)}")
        return value.lower()

    return test


def _object_name(value: Any, context: Any) -> Any:
    if isinstance(value, int) and not isinstance(value, bool):
        return f"0x{value:04X}"
    if not isinstance(value, str) or not value.strip():
        raise ValueError(f"expected an object (EDS name or 0xINDEX:SUB), got {value!r}")
    return value.strip()


def _written(value: Any, context: Any) -> Any:
    if value is None or isinstance(value, dict | list) or (
            isinstance(value, float) and not math.isfinite(value)):
        raise ValueError(f"{value!r} is not a value to write")
    return value


def _bounds(value: Any, context: Any) -> Any:
    if not isinstance(value, list) or len(value) != 2:
        raise ValueError("expected [low, high]")
    return value


def _ordered(value: list[float], context: Any) -> list[float]:
    if not value[0] <= value[1]:
        raise ValueError(f"low {value[0]:g} > high {value[1]:g}")
    return value


def _as(key: str, when: Callable[[Any], bool]) -> Any:
    """A shorthand: a value for which ``when`` holds is ``{key: value}``."""
    return check(lambda value, context: {key: value} if when(value) else value)


def _scalar(value: Any) -> bool:
    return not isinstance(value, dict | list)


def _no_faults_short(value: Any, context: Any) -> Any:
    if value is True:
        return {}
    return value if isinstance(value, dict) else {"joints": value}


Positive = Annotated[float, finite_positive()]
PositiveOrZero = Annotated[float, finite_positive(allow_zero=True)]
Drives = Annotated[list[Annotated[int, check(_node_of("drive"))]],
                   check(_all_or_one("drive")), check(_distinct, after=True)]
Ft6s = Annotated[list[Annotated[int, check(_node_of("ft6"))]],
                 check(_all_or_one("ft6")), check(_distinct, after=True)]
NodeId = Annotated[int, check(_node_of(None))]
DriveId = Annotated[int, check(_node_of("drive"))]
Gains = Annotated[list[float], Len(5, 5)]
Bounds = Annotated[list[float], check(_bounds), check(_ordered, True)]
ObjectName = Annotated[str, check(_object_name)]
Positions = dict[DriveId, float]


# --------------------------------------------------------------------------- parameters
class _Connect(FileModel):
    period_ms: PeriodMs = UNSET


class _NoParameters(FileModel):
    pass


class _Discover(FileModel):
    expect: Any = UNSET
    exact: bool = UNSET


class _StartMotors(FileModel):
    joints: Drives
    mode: Annotated[str, check(_choice(tuple(s.CONTROL_MODES)))] = UNSET
    gains: Gains = UNSET


class _Joints(FileModel):
    joints: Drives = UNSET


class _ReleaseBrakes(FileModel):
    joints: Drives = UNSET
    confirm: Annotated[str, check(_choice(("ack", "telemetry")))] = UNSET
    gravity_torque: bool = UNSET
    timeout_s: Positive = UNSET
    expect_refusal: bool = UNSET


class _MoveTo(FileModel):
    positions: Positions
    duration_s: Positive = UNSET
    relative: bool = UNSET
    tolerance_rad: Positive | None = UNSET
    settle_s: PositiveOrZero = UNSET
    gravity_feedforward: bool = UNSET


class _Hold(FileModel):
    duration_s: Positive
    joints: Drives = UNSET
    gravity_feedforward: bool = UNSET


class _Offset(FileModel):
    amplitude_Nm: float
    frequency_hz: Positive


class _GravityComp(FileModel):
    duration_s: Positive
    ramp_s: Positive = UNSET
    joints: Drives = UNSET
    drift_limit_rad: Positive | None = UNSET


class _TorqueTrajectory(_GravityComp):
    gravity: bool = UNSET
    offsets: dict[DriveId, _Offset] = UNSET


class _SdoExpect(FileModel):
    equals: Any = UNSET
    tolerance: PositiveOrZero = UNSET
    min: float = UNSET
    max: float = UNSET
    one_of: list[Any] = UNSET


class _SdoRead(FileModel):
    node: NodeId
    object: ObjectName
    expect: Annotated[_SdoExpect, _as("equals", _scalar)] = UNSET


class _SdoWrite(FileModel):
    node: NodeId
    values: dict[ObjectName, Annotated[Any, check(_written)]]


class _Wait(FileModel):
    seconds: PositiveOrZero


class _PositionCheck(FileModel):
    joints: Positions
    tolerance_rad: Positive = 0.01


class _NoFaultsCheck(FileModel):
    joints: Drives = UNSET
    ignore: Annotated[int, Interval(ge=0, le=0xFFFF)] = 0


class _BrakesCheck(FileModel):
    status: Annotated[str, check(_choice(tuple(s.BRAKES)))]
    joints: Drives = UNSET


class _TemperatureCheck(FileModel):
    below_degC: float
    joints: Drives = UNSET


class _FtCheck(FileModel):
    nodes: Ft6s = UNSET
    force_N: Bounds = UNSET
    torque_Nm: Bounds = UNSET


class _SafetyEventCheck(FileModel):
    cause: Annotated[str, check(_choice(tuple(s.SAFETY_CAUSES)))]
    node: NodeId = UNSET


class _Expect(FileModel):
    within_s: PositiveOrZero = 0.0
    position: _PositionCheck = UNSET
    no_faults: Annotated[_NoFaultsCheck, check(_no_faults_short)] = UNSET
    brakes: Annotated[_BrakesCheck, _as("status", _scalar)] = UNSET
    temperature: Annotated[_TemperatureCheck, _as("below_degC", _scalar)] = UNSET
    ft: _FtCheck = UNSET
    state: Annotated[str, check(_choice(s.STATES))] = UNSET
    safety_event: Annotated[_SafetyEventCheck, _as("cause", _scalar)] = UNSET


class _Record(FileModel):
    path: NonEmpty
    duration_s: Positive | None = UNSET


class _Inject(FileModel):
    fault: Annotated[str, check(_choice(tuple(s.FAULTS)))]
    node: Any = UNSET
    clear: bool = False
    delta_degC: Positive = UNSET
    code: Annotated[int, Interval(ge=1, le=0xFFFF)] = UNSET


#: The parameters of each step kind.
PARAMETERS: Mapping[str, type[FileModel]] = MappingProxyType({
    "connect": _Connect, "disconnect": _NoParameters, "discover": _Discover,
    "start_motors": _StartMotors, "stop_motors": _NoParameters, "reset_faults": _Joints,
    "release_brakes": _ReleaseBrakes, "engage_brakes": _Joints, "move_to": _MoveTo,
    "hold": _Hold, "torque_trajectory": _TorqueTrajectory, "gravity_comp": _GravityComp,
    "sdo_read": _SdoRead, "sdo_write": _SdoWrite, "wait": _Wait, "expect": _Expect,
    "record": _Record, "inject": _Inject,
})


class ProcedureFile(FileModel):
    steps: list[Any]
    name: NonEmpty = UNSET
    description: Scalar = ""
    period_ms: PeriodMs = 4.0


# --------------------------------------------------------------------------- loading
@dataclass
class _Step:
    """Where a step is and what kind it names (for the sequence check)."""

    loc: tuple[Any, ...]
    line: int
    kind: str | None


class _Reader:
    def __init__(self, path: Path, robot: RobotConfig) -> None:
        self.doc = Document(path)
        self.robot = robot
        self.limits = MotionLimits.default(robot.source_path)
        #: every error found, by line (the file is checked to the end)
        self.problems: list[tuple[int, ConfigError]] = []

    def problem(self, loc: tuple[Any, ...], text: str, key: str | None = None) -> None:
        """Record an error and go on checking."""
        self.problems.append((self.doc.line(loc), self.doc.error(loc, text, key=key)))

    def procedure(self) -> s.Procedure:
        doc = self.doc
        f = doc.validate(ProcedureFile)
        if not f.steps:
            raise doc.error(("steps",), "no steps")
        parsed: list[s.Step | None] = []
        where: list[_Step] = []
        for i, item in enumerate(f.steps):
            loc = ("steps", i)
            where.append(_Step(loc, doc.line(loc), _kind_of(item)))
            try:
                parsed.append(self.step(item, loc))
            except ConfigError as exc:  # report it with the others, check on
                self.problems.append((doc.line(loc), exc))
                parsed.append(None)
        s.check_sequence(self, parsed, [w.kind for w in where])
        if self.problems:
            ordered = sorted(self.problems, key=lambda p: p[0])
            raise ConfigError("\n".join(str(e) for _, e in ordered))
        steps = tuple(p for p in parsed if p is not None)
        name = doc.path.stem if f.name is None else f.name
        return s.Procedure(name, f.description, f.period_ms, steps, doc.path)

    def step(self, item: Any, loc: tuple[Any, ...]) -> s.Step:
        doc = self.doc
        kinds = ", ".join(PARAMETERS)
        if not isinstance(item, dict):
            if not isinstance(item, str) or item not in PARAMETERS:
                raise doc.error(loc, f"unknown step {item!r} (steps: {kinds})")
            return self.build(item, None, (*loc, item), item.replace("_", " "))
        name = None
        found = []
        for key, value in item.items():
            if key == "name":
                if not isinstance(value, str) or not value:
                    raise doc.error((*loc, key), f"expected a non-empty string, got {value!r}")
                name = value
            elif isinstance(key, str) and key in PARAMETERS:
                found.append((key, value))
            else:
                raise doc.error((*loc, key), f"unknown step {key!r} (steps: {kinds}; and an "
                                "optional 'name')", at_key=True)
        if len(found) != 1:
            got = f" (got {len(found)}: {', '.join(k for k, _ in found)})" if found else ""
            raise doc.error(loc, f"a step is exactly one of: {kinds}{got}")
        kind, params = found[0]
        return self.build(kind, params, (*loc, kind), name or kind.replace("_", " "))

    def build(self, kind: str, params: Any, loc: tuple[Any, ...], name: str) -> s.Step:
        doc = self.doc
        line = doc.line(loc[:2])
        if kind == "wait" and params is not None and not isinstance(params, dict):
            params = {"seconds": params}  # wait: 0.25
        if kind == "expect" and params is None:
            raise doc.error(loc, "expect needs at least one check (position, no_faults, "
                            "brakes, temperature, ft, state, safety_event)")
        p = doc.validate(PARAMETERS[kind], {} if params is None else params, loc,
                         context=self.robot)
        given = {k: _frozen(v) for k, v in p.model_dump(exclude_unset=True).items()}
        cls: Any = s.STEP_TYPES[kind]
        if isinstance(p, _StartMotors):
            given["mode"] = s.CONTROL_MODES[p.mode or "position"]
            if p.gains is not None:
                self.check_gains(loc, given["joints"], given["mode"], given["gains"])
        elif isinstance(p, _ReleaseBrakes) and p.expect_refusal and p.confirm not in (
                None, "ack"):
            raise doc.error((*loc, "expect_refusal"), "only with confirm: ack")
        elif isinstance(p, _MoveTo):
            if not p.positions:
                raise doc.error((*loc, "positions"), "no joints given")
            step = cls(name, line, **given)
            self.check_move(step, loc)
            return step
        elif isinstance(p, _TorqueTrajectory) and p.offsets is not None:
            given["offsets"] = MappingProxyType({j: (o.amplitude_Nm, o.frequency_hz)
                                                 for j, o in p.offsets.items()})
        elif isinstance(p, _Discover):
            given["expect"] = self.expected_slaves(p.expect, (*loc, "expect"))
        elif isinstance(p, _SdoRead) and p.expect is not None:
            if not p.expect.model_fields_set:
                raise doc.error((*loc, "expect"), "give equals, min, max or one_of")
            given["expect"] = s.SdoExpectation(**_frozen(
                p.expect.model_dump(exclude_unset=True)))
        elif isinstance(p, _SdoWrite) and not p.values:
            raise doc.error((*loc, "values"), "no values given")
        elif isinstance(p, _Expect):
            given = {"checks": self.checks(p, loc), "within_s": p.within_s}
        elif isinstance(p, _Inject):
            given = self.inject(p, loc, params)
        elif isinstance(p, _Record):
            given["path"] = Path(p.path)
            if given["path"].suffix.lower() not in (".mcap", ".csv"):
                raise doc.error((*loc, "path"), f"{p.path!r}: the suffix must be .mcap or "
                                ".csv")
        return cls(name, line, **given)

    # -- the checks that span keys or need the robot's limits
    def check_gains(self, loc: tuple[Any, ...], joints: tuple[int, ...], mode: ControlMode,
                    gains: s.Gains) -> None:
        """The shared gain check (EDS 0x2002 limits, the mode's meaning), once per
        problem for all the joints it concerns."""
        found: dict[str, list[int]] = {}
        for j in joints:
            for text in self.limits.gain_problems(j, mode, gains):
                found.setdefault(text.removeprefix(f"joint {j}: "), []).append(j)
        for text, ids in found.items():
            who = f"joint {ids[0]}" if len(ids) == 1 else f"joints {ids}"
            self.problem((*loc, "gains"), f"{who}: {text}")

    def check_move(self, step: s.MoveToStep, loc: tuple[Any, ...]) -> None:
        """A literal move_to: targets against the URDF limits, relative moves' peak
        speed against the velocity limits."""
        for j, value in step.positions.items():
            if step.relative:
                text = self.limits.speed_problem(
                    j, QUINTIC_PEAK_VELOCITY_FACTOR * value / step.duration_s, value)
            else:
                text = self.limits.target_problem(j, value)
            if text is not None:
                self.problem((*loc, "positions", j), text)

    def expected_slaves(self, value: Any, loc: tuple[Any, ...]
                        ) -> Mapping[str, tuple[int, ...]] | None:
        if value is None:
            return None
        nodes = self.robot.nodes
        classes = sorted({n.device_class.value for n in nodes})
        if value == "robot":
            return MappingProxyType({c: tuple(n.node_id for n in nodes
                                              if n.device_class.value == c)
                                     for c in classes})
        if not isinstance(value, dict):
            raise self.doc.error(loc, f"expected 'robot' or a mapping, got {value!r}")
        unknown = [k for k in value if k not in classes]
        if unknown:
            raise self.doc.error((*loc, unknown[0]), "unknown device class (expected "
                                 f"'robot' or a mapping of: {', '.join(classes)})", at_key=True)
        fields: dict[str, Any] = {c: (Annotated[
            list[Annotated[int, check(_node_of(c))]], check(_all_or_one(c)),
            check(_distinct, after=True)], UNSET) for c in value}
        model = create_model("expect", __base__=FileModel, **fields)
        got = self.doc.validate(model, value, loc, context=self.robot)
        return MappingProxyType({c: getattr(got, c) for c in value})

    def checks(self, p: _Expect, loc: tuple[Any, ...]) -> tuple[s.Check, ...]:
        drives = self.robot.drive_ids
        out: list[s.Check] = []
        if p.position is not None:
            out.append(s.PositionCheck(MappingProxyType(dict(p.position.joints)),
                                       p.position.tolerance_rad))
        if p.no_faults is not None:
            out.append(s.NoFaultsCheck(_frozen(p.no_faults.joints) or drives,
                                       p.no_faults.ignore))
        if p.brakes is not None:
            out.append(s.BrakesCheck(_frozen(p.brakes.joints) or drives,
                                     s.BRAKES[p.brakes.status]))
        if p.temperature is not None:
            out.append(s.TemperatureCheck(_frozen(p.temperature.joints) or drives,
                                          p.temperature.below_degC))
        if p.ft is not None:
            if p.ft.force_N is None and p.ft.torque_Nm is None:
                raise self.doc.error((*loc, "ft"), "give force_N and/or torque_Nm bounds")
            nodes = _frozen(p.ft.nodes) or tuple(n.node_id for n in self.robot.nodes
                                        if n.device_class.value == "ft6")
            out.append(s.FtCheck(nodes, _frozen(p.ft.force_N), _frozen(p.ft.torque_Nm)))
        if p.state is not None:
            out.append(s.StateCheck(p.state))
        if p.safety_event is not None:
            out.append(s.SafetyEventCheck(s.SAFETY_CAUSES[p.safety_event.cause],
                                          p.safety_event.node))
        if not out:
            raise self.doc.error(loc, "expect needs at least one check (position, "
                                 "no_faults, brakes, temperature, ft, state, safety_event)")
        return tuple(out)

    def inject(self, p: _Inject, loc: tuple[Any, ...], params: Any) -> dict[str, Any]:
        doc = self.doc
        fault = s.FAULTS[p.fault]
        if fault is FaultKind.ALL:
            if not p.clear:
                raise doc.error((*loc, "fault"), "'all' only clears faults: add 'clear: true'")
            if p.node is not None:
                raise doc.error((*loc, "node"), "'all' takes no node")
            return {"fault": fault, "node": 0, "clear": True}
        if p.node is None:
            raise doc.error(loc, "missing key 'node'", key=f"{where(loc)}.node")
        try:
            node = _node_of("drive" if fault in s.DRIVE_FAULTS else None)(p.node, self.robot)
        except ValueError as exc:
            raise doc.error((*loc, "node"), str(exc)) from None
        out: dict[str, Any] = {"fault": fault, "node": node, "clear": p.clear}
        if p.delta_degC is not None:
            if fault is not FaultKind.OVER_TEMPERATURE:
                raise doc.error((*loc, "delta_degC"), "only for fault over_temperature")
            if p.delta_degC > 1000:
                raise doc.error((*loc, "delta_degC"), f"{p.delta_degC:g} degC: at most 1000")
            out["delta_degC"] = p.delta_degC
        out["code"] = 0 if fault is FaultKind.SDO_TIMEOUT else s.InjectStep.code
        if p.code is not None:
            if fault not in (FaultKind.EMCY, FaultKind.SDO_TIMEOUT):
                raise doc.error((*loc, "code"), "only for faults emcy and sdo_timeout")
            out["code"] = p.code
        elif fault is FaultKind.SDO_TIMEOUT and not p.clear:
            raise doc.error(loc, "sdo_timeout needs 'code' (the object index, e.g. 0x6041)",
                            key=f"{where(loc)}.code")
        return out


def _frozen(value: Any) -> Any:
    """Lists as tuples, mappings as read-only mappings (the step dataclasses are frozen)."""
    if isinstance(value, list | tuple):
        return tuple(_frozen(v) for v in value)
    if isinstance(value, dict):
        return MappingProxyType({k: _frozen(v) for k, v in value.items()})
    return value


def _kind_of(item: Any) -> str | None:
    """The step kind an item names, if it names one (for a step that could not be read)."""
    if isinstance(item, str) and item in PARAMETERS:
        return item
    if isinstance(item, dict):
        return next((k for k in item if isinstance(k, str) and k in PARAMETERS), None)
    return None


def read_procedure(path: Path, robot: RobotConfig) -> s.Procedure:
    """See :func:`marmctl.procedures.schema.load_procedure`."""
    return _Reader(path, robot).procedure()
