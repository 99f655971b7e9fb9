"""The YAML format of scripted test procedures: loading and validation with file:line errors.

A procedure file (``docs/procedures.md`` is the reference, ``configs/procedures/`` has
examples)::

    name: smoke                       # optional (default: the file name)
    description: one line             # optional
    period_ms: 4                      # optional, 2.0-4.44 (default 4)
    steps:
      - connect
      - discover: {expect: robot}
      - start_motors: {joints: [16], mode: position}
      - release_brakes: {joints: [16]}
      - name: wrist to +0.1 rad       # optional name of any step (the report's)
        move_to: {positions: {16: 0.1}, duration_s: 1.0, tolerance_rad: 0.01}
      - expect: {position: {joints: {16: 0.1}, tolerance_rad: 0.01}, no_faults: [16]}
      - engage_brakes
      - stop_motors

Every step is a one-key mapping ``{kind: parameters}`` (plus an optional ``name``), or
just ``kind`` when it takes no parameter. :func:`load_procedure` checks everything
before anything moves and raises :class:`~marmctl.errors.ConfigError` with every error
found, one per line, each naming the file, the line and the key (``smoke.yaml:12:
steps[4].move_to.positions[17]: node 17 is a ft6, not a drive``): unknown / missing /
duplicate keys, types, units and ranges, ids against the robot topology, literal
targets against the URDF joint limits and literal moves' peak speed against the
velocity limits, gains against the EDS limits of 0x2002 and the mode's meaning (the
shared check of :mod:`marmctl.motion_limits`), and the *sequence* against the client's
state machine (figure 5): ``discover`` before ``start_motors``, motion only on started
joints in a mode that fits (``move_to``: position or impedance; ``torque_trajectory``
and ``gravity_comp``: impedance), ``sdo_write`` and ``reset_faults`` only while the
motors are not started.

Fault steps (simulator only): ``inject: {node: 23, fault: node_lost}`` (``clear: true``
undoes it), then ``expect: {safety_event: {cause: node_lost, node: 23}, brakes: engaged,
state: motors_stopped, within_s: 0.5}`` times the reaction from the injection; an
expected ``state: motors_stopped`` ends the started motors for the sequence check.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, ClassVar

import yaml

from marmctl.config import RobotConfig, YamlReader, load_robot_config
from marmctl.errors import ConfigError
from marmctl.motion_limits import QUINTIC_PEAK_VELOCITY_FACTOR, MotionLimits
from marmctl.protocol.messages import (
    PERIOD_MAX_S,
    PERIOD_MIN_S,
    BrakeStatus,
    ControlMode,
    FaultKind,
    SafetyCause,
)

__all__ = [
    "CONTROL_MODES",
    "STEP_KINDS",
    "BrakesCheck",
    "Check",
    "ConnectStep",
    "DiscoverStep",
    "EngageBrakesStep",
    "ExpectStep",
    "FtCheck",
    "GravityCompStep",
    "HoldStep",
    "InjectStep",
    "MoveToStep",
    "NoFaultsCheck",
    "PositionCheck",
    "Procedure",
    "RecordStep",
    "ReleaseBrakesStep",
    "ResetFaultsStep",
    "SafetyEventCheck",
    "SdoExpectation",
    "SdoReadStep",
    "SdoWriteStep",
    "StartMotorsStep",
    "StateCheck",
    "Step",
    "StopMotorsStep",
    "TemperatureCheck",
    "TorqueTrajectoryStep",
    "WaitStep",
    "load_procedure",
]

#: Control modes by their YAML name.
CONTROL_MODES: Mapping[str, ControlMode] = MappingProxyType({
    "position": ControlMode.POSITION, "velocity": ControlMode.VELOCITY,
    "impedance": ControlMode.IMPEDANCE, "torque": ControlMode.TORQUE,
    "current": ControlMode.CURRENT, "idle": ControlMode.IDLE,
})
_BRAKES = {"released": BrakeStatus.RELEASED, "engaged": BrakeStatus.ENGAGED}
_STATES = ("connected", "slaves_mapped", "motors_started", "motors_controlled",
           "motors_stopped")
_Node = yaml.Node
Gains = tuple[float, float, float, float, float]


# --------------------------------------------------------------------------- steps
@dataclass(frozen=True)
class Step:
    """One step: ``kind``, the report's ``name``, the ``line`` in the file, and its
    parameters (a subclass per kind)."""

    kind: ClassVar[str] = ""
    name: str
    line: int

    @property
    def where(self) -> str:
        """``line 12``."""
        return f"line {self.line}"


@dataclass(frozen=True)
class ConnectStep(Step):
    """``connect``: CONNECT at the period (``period_ms``, default the procedure's)."""

    kind: ClassVar[str] = "connect"
    period_ms: float | None = None


@dataclass(frozen=True)
class DisconnectStep(Step):
    """``disconnect``: DISCONNECT (the server stops motors that still run)."""

    kind: ClassVar[str] = "disconnect"


@dataclass(frozen=True)
class DiscoverStep(Step):
    """``discover``: GET_SLAVES_DESCRIPTION, compared with the expected slaves.

    :ivar expect: ``{device class: node ids}`` (``expect: robot`` = every node of the
        topology); None = anything.
    :ivar exact: no other slave may be on the bus.
    """

    kind: ClassVar[str] = "discover"
    expect: Mapping[str, tuple[int, ...]] | None = None
    exact: bool = True


@dataclass(frozen=True)
class StartMotorsStep(Step):
    """``start_motors``: START_MOTORS of ``joints`` in ``mode`` (gains: the mode's default
    when not given)."""

    kind: ClassVar[str] = "start_motors"
    joints: tuple[int, ...] = ()
    mode: ControlMode = ControlMode.POSITION
    gains: Gains | None = None


@dataclass(frozen=True)
class StopMotorsStep(Step):
    """``stop_motors``: LAST_REF if needed, then STOP_MOTORS of every started motor."""

    kind: ClassVar[str] = "stop_motors"


@dataclass(frozen=True)
class ResetFaultsStep(Step):
    """``reset_faults``: a CiA 402 fault reset of ``joints`` (default every drive),
    acknowledged once their fault bits and the FAULT state are gone; refused while
    motors run."""

    kind: ClassVar[str] = "reset_faults"
    joints: tuple[int, ...] | None = None


@dataclass(frozen=True)
class ReleaseBrakesStep(Step):
    """``release_brakes``.

    :ivar joints: default every started motor.
    :ivar confirm: ``ack`` (RELEASE_BRAKES; the server acknowledges once every brake
        reads RELEASED) or ``telemetry`` (the GMV way, figure 11: the aux op
        BRAKE_RELEASE in the references, without waiting; references hold the pose --
        with the gravity torque when ``gravity_torque`` -- while the brake status is
        watched for ``timeout_s``).
    """

    kind: ClassVar[str] = "release_brakes"
    joints: tuple[int, ...] | None = None
    confirm: str = "ack"
    gravity_torque: bool = True
    timeout_s: float = 0.5
    #: (``confirm: ack``) a brake is known not to open (an injected ``brake_stuck``):
    #: the step passes when the server refuses the release (a NACK or a safety stop)
    #: and fails when it acknowledges; the next ``expect`` times the reaction from it
    expect_refusal: bool = False


@dataclass(frozen=True)
class EngageBrakesStep(Step):
    """``engage_brakes``: ENGAGE_BRAKES (default every started motor)."""

    kind: ClassVar[str] = "engage_brakes"
    joints: tuple[int, ...] | None = None


@dataclass(frozen=True)
class MoveToStep(Step):
    """``move_to``: a quintic move of started joints from where they are.

    :ivar positions: ``{joint: rad}`` (targets, or offsets when ``relative``).
    :ivar tolerance_rad: the step fails unless every joint ends within this of its
        target after at most ``settle_s`` (None: not checked).
    :ivar gravity_feedforward: send the gravity torque of the reference pose.
    """

    kind: ClassVar[str] = "move_to"
    positions: Mapping[int, float] = field(default_factory=dict)
    duration_s: float = 1.0
    relative: bool = False
    tolerance_rad: float | None = 0.01
    settle_s: float = 1.0
    gravity_feedforward: bool = True


@dataclass(frozen=True)
class HoldStep(Step):
    """``hold``: stream the current references of ``joints`` (default every started
    motor) for ``duration_s``."""

    kind: ClassVar[str] = "hold"
    duration_s: float = 1.0
    joints: tuple[int, ...] | None = None
    gravity_feedforward: bool = True


@dataclass(frozen=True)
class TorqueTrajectoryStep(Step):
    """``torque_trajectory``: impedance joints in pure torque: stiffness and damping
    ramped to zero in ``ramp_s``, the gravity torque (if ``gravity``) plus sine
    ``offsets`` (``{joint: (amplitude_Nm, frequency_Hz)}``) for ``duration_s``, gains
    ramped back. Fails when a joint drifts more than ``drift_limit_rad``."""

    kind: ClassVar[str] = "torque_trajectory"
    duration_s: float = 2.0
    ramp_s: float = 1.0
    joints: tuple[int, ...] | None = None
    gravity: bool = True
    offsets: Mapping[int, tuple[float, float]] = field(default_factory=dict)
    drift_limit_rad: float | None = None


@dataclass(frozen=True)
class GravityCompStep(TorqueTrajectoryStep):
    """``gravity_comp``: :class:`TorqueTrajectoryStep` without offsets (the gravity
    compensation use case for a time); ``drift_limit_rad`` defaults to 0.02."""

    kind: ClassVar[str] = "gravity_comp"
    drift_limit_rad: float | None = 0.02


@dataclass(frozen=True)
class SdoExpectation:
    """What an SDO value must be: any of ``equals`` (with ``tolerance`` for numbers),
    ``min``, ``max``, ``one_of``."""

    equals: Any = None
    tolerance: float = 0.0
    min: float | None = None
    max: float | None = None
    one_of: tuple[Any, ...] | None = None

    def check(self, value: Any) -> str | None:
        """None when ``value`` meets the expectation, else what is wrong."""
        number = isinstance(value, int | float) and not isinstance(value, bool)
        if self.equals is not None:
            if (number and isinstance(self.equals, int | float)
                    and not isinstance(self.equals, bool)):
                if not abs(float(value) - float(self.equals)) <= self.tolerance:
                    tol = f" ± {self.tolerance:g}" if self.tolerance else ""
                    return f"{value!r} != {self.equals!r}{tol}"
            elif value != self.equals:
                return f"{value!r} != {self.equals!r}"
        if self.min is not None and not (number and float(value) >= self.min):
            return f"{value!r} < min {self.min:g}"
        if self.max is not None and not (number and float(value) <= self.max):
            return f"{value!r} > max {self.max:g}"
        if self.one_of is not None and value not in self.one_of:
            return f"{value!r} not one of {list(self.one_of)!r}"
        return None

    def describe(self) -> str:
        """``== 1.0 ± 0.01``, ``in 0.5..2.0``."""
        parts = []
        if self.equals is not None:
            parts.append(f"== {self.equals!r}" + (f" ± {self.tolerance:g}"
                                                  if self.tolerance else ""))
        if self.min is not None or self.max is not None:
            lo = "-inf" if self.min is None else f"{self.min:g}"
            hi = "inf" if self.max is None else f"{self.max:g}"
            parts.append(f"in {lo}..{hi}")
        if self.one_of is not None:
            parts.append(f"one of {list(self.one_of)!r}")
        return ", ".join(parts) or "anything"


@dataclass(frozen=True)
class SdoReadStep(Step):
    """``sdo_read``: read ``object`` of ``node`` (EDS name or ``0xINDEX:SUB``), check it."""

    kind: ClassVar[str] = "sdo_read"
    node: int = 0
    object: str = ""
    expect: SdoExpectation | None = None


@dataclass(frozen=True)
class SdoWriteStep(Step):
    """``sdo_write``: write ``values`` (``{object: value}``, in order) to ``node``."""

    kind: ClassVar[str] = "sdo_write"
    node: int = 0
    values: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class WaitStep(Step):
    """``wait``: sleep ``seconds`` (no references are streamed)."""

    kind: ClassVar[str] = "wait"
    seconds: float = 0.0


#: Faults of an ``inject`` step by their YAML name.
FAULTS: Mapping[str, FaultKind] = MappingProxyType({f.name.lower(): f for f in FaultKind})
#: Faults that only a drive has.
_DRIVE_FAULTS = frozenset({FaultKind.ENCODER, FaultKind.OVER_TEMPERATURE,
                           FaultKind.BRAKE_STUCK})
#: Safety causes of a ``safety_event`` check by their YAML name.
SAFETY_CAUSES: Mapping[str, SafetyCause] = MappingProxyType(
    {c.name.lower(): c for c in SafetyCause})


@dataclass(frozen=True)
class InjectStep(Step):
    """``inject`` (simulator only): inject ``fault`` on ``node`` -- or undo it with
    ``clear`` -- through the server's embedded emulator. The next ``expect`` steps time
    their ``within_s`` from this injection (the reaction time).

    :ivar delta_degC: ``over_temperature``: the rise (default 80).
    :ivar code: ``emcy``: the error code (default 0x5000, device hardware);
        ``sdo_timeout``: the object index.
    """

    kind: ClassVar[str] = "inject"
    fault: FaultKind = FaultKind.NODE_LOST
    node: int = 0
    clear: bool = False
    delta_degC: float = 80.0
    code: int = 0x5000


@dataclass(frozen=True)
class PositionCheck:
    """Joints within ``tolerance_rad`` of their positions."""

    positions: Mapping[int, float]
    tolerance_rad: float


@dataclass(frozen=True)
class NoFaultsCheck:
    """No fault bit set on ``joints`` (``ignore``: a mask of bits that may be set)."""

    joints: tuple[int, ...]
    ignore: int = 0


@dataclass(frozen=True)
class BrakesCheck:
    """Every brake of ``joints`` reads ``status``."""

    joints: tuple[int, ...]
    status: BrakeStatus


@dataclass(frozen=True)
class TemperatureCheck:
    """Motor and board temperatures of ``joints`` below ``below_degC``."""

    joints: tuple[int, ...]
    below_degC: float


@dataclass(frozen=True)
class FtCheck:
    """Every force component of the FT6 ``nodes`` within ``force_N``, every torque
    component within ``torque_Nm`` (``(low, high)``; None: not checked)."""

    nodes: tuple[int, ...]
    force_N: tuple[float, float] | None
    torque_Nm: tuple[float, float] | None


@dataclass(frozen=True)
class StateCheck:
    """The client state (``motors_started`` ...)."""

    state: str


@dataclass(frozen=True)
class SafetyEventCheck:
    """The server sent a SAFETY_EVENT with ``cause`` (and about ``node``, when given)
    since the latest ``inject`` (or since the procedure started)."""

    cause: SafetyCause
    node: int | None = None


Check = (PositionCheck | NoFaultsCheck | BrakesCheck | TemperatureCheck | FtCheck
         | StateCheck | SafetyEventCheck)


@dataclass(frozen=True)
class ExpectStep(Step):
    """``expect``: every check holds on the latest telemetry (polled up to ``within_s``)."""

    kind: ClassVar[str] = "expect"
    checks: tuple[Check, ...] = ()
    within_s: float = 0.0


@dataclass(frozen=True)
class RecordStep(Step):
    """``record``: record the telemetry to ``path`` (``.mcap`` or ``.csv``) from now on,
    for ``duration_s`` (None: until the procedure ends)."""

    kind: ClassVar[str] = "record"
    path: Path = Path("recording.mcap")
    duration_s: float | None = None


@dataclass(frozen=True)
class Procedure:
    """A loaded, validated procedure."""

    name: str
    description: str
    period_ms: float
    steps: tuple[Step, ...]
    source_path: Path | None = None

    @property
    def period_s(self) -> float:
        """The client period in seconds."""
        return self.period_ms / 1000.0


# --------------------------------------------------------------------------- loader
#: Step kinds and their parameter keys (required, optional).
STEP_KINDS: Mapping[str, tuple[tuple[str, ...], tuple[str, ...]]] = MappingProxyType({
    "connect": ((), ("period_ms",)),
    "disconnect": ((), ()),
    "discover": ((), ("expect", "exact")),
    "start_motors": (("joints",), ("mode", "gains")),
    "stop_motors": ((), ()),
    "reset_faults": ((), ("joints",)),
    "release_brakes": ((), ("joints", "confirm", "gravity_torque", "timeout_s",
                            "expect_refusal")),
    "engage_brakes": ((), ("joints",)),
    "move_to": (("positions",), ("duration_s", "relative", "tolerance_rad", "settle_s",
                                 "gravity_feedforward")),
    "hold": (("duration_s",), ("joints", "gravity_feedforward")),
    "torque_trajectory": (("duration_s",), ("ramp_s", "joints", "gravity", "offsets",
                                            "drift_limit_rad")),
    "gravity_comp": (("duration_s",), ("ramp_s", "joints", "drift_limit_rad")),
    "sdo_read": (("node", "object"), ("expect",)),
    "sdo_write": (("node", "values"), ()),
    "wait": (("seconds",), ()),
    "expect": ((), ("within_s", "position", "no_faults", "brakes", "temperature",
                    "ft", "state", "safety_event")),
    "record": (("path",), ("duration_s",)),
    "inject": (("fault",), ("node", "clear", "delta_degC", "code")),
})


def load_procedure(path: Path | str, robot: RobotConfig | None = None) -> Procedure:
    """Load and validate a procedure file (see the module docstring).

    :param robot: the topology ids are checked against (default
        :func:`~marmctl.config.load_robot_config`).
    :raises ConfigError: the file cannot be read, is not valid YAML or fails checks;
        the message has one line per error (the whole file is checked), each naming
        the file, the line and the key.
    """
    return _ProcedureReader(Path(path), robot).procedure()


class _ProcedureReader(YamlReader):
    def __init__(self, path: Path, robot: RobotConfig | None) -> None:
        super().__init__(path)
        self._robot = robot
        self._limits: MotionLimits | None = None
        #: every error found, by line (the file is checked to the end)
        self.problems: list[tuple[int, ConfigError]] = []
        #: the YAML node of each literal move_to target, by (step line, joint)
        self.target_nodes: dict[tuple[int, int], _Node] = {}

    @property
    def limits(self) -> MotionLimits:
        """The robot's joint and gain limits (the client's own check, offline)."""
        if self._limits is None:
            self._limits = MotionLimits.default(self.robot.source_path)
        return self._limits

    def problem(self, node: _Node, where: str, text: str) -> None:
        """Record an error and go on checking."""
        self.problems.append((self.line(node), self.error(node, where, text)))

    @property
    def robot(self) -> RobotConfig:
        if self._robot is None:
            self._robot = load_robot_config()
        return self._robot

    # -- shapes
    def section(self, node: _Node, where: str, required: tuple[str, ...],
                optional: tuple[str, ...] = ()) -> dict[str, _Node]:
        names = required + optional
        values: dict[str, _Node] = {}
        if self.is_null(node):
            node = yaml.MappingNode("tag:yaml.org,2002:map", [], node.start_mark,
                                    node.end_mark)
        for key, key_node, value_node in self.mapping(node, where):
            if key not in names:
                expected = ", ".join(names) if names else "no parameters"
                raise self.error(key_node, self.join(where, key),
                                 f"unknown key (expected: {expected})")
            values[str(key)] = value_node
        missing = [n for n in required if n not in values]
        if missing:
            raise self.error(node, self.join(where, missing[0]),
                             f"missing key {missing[0]!r}")
        return values

    @staticmethod
    def is_null(node: _Node) -> bool:
        return isinstance(node, yaml.ScalarNode) and node.tag == "tag:yaml.org,2002:null"

    def sequence(self, node: _Node, where: str) -> list[_Node]:
        if not isinstance(node, yaml.SequenceNode):
            raise self.error(node, where, f"expected a list, got {self.kind(node)}")
        return list(node.value)

    def positive(self, node: _Node, where: str, allow_zero: bool = False) -> float:
        value = self.number(node, where)
        if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
            need = ">= 0" if allow_zero else "> 0"
            raise self.error(node, where, f"{value!r} must be a finite number {need}")
        return value

    def optional_positive(self, node: _Node, where: str) -> float | None:
        return None if self.is_null(node) else self.positive(node, where)

    def node_id(self, node: _Node, where: str, device_class: str | None = None) -> int:
        value = self.scalar(node, where)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(node, where, f"expected a node id (integer), got {value!r}")
        try:
            cfg = self.robot.node(value)
        except KeyError:
            raise self.error(node, where, f"node {value} is not in the robot topology "
                             f"({self.robot.source_path})") from None
        if device_class is not None and cfg.device_class.value != device_class:
            raise self.error(node, where, f"node {value} is the {cfg.device_class.value} "
                             f"{cfg.name}, not a {device_class}")
        return value

    def joint_list(self, node: _Node, where: str, device_class: str = "drive"
                   ) -> tuple[int, ...]:
        """``all``, one id, or a list of ids of ``device_class``."""
        if isinstance(node, yaml.ScalarNode):
            value = self.scalar(node, where)
            if value == "all":
                return tuple(n.node_id for n in self.robot.nodes
                             if n.device_class.value == device_class)
            return (self.node_id(node, where, device_class),)
        items = self.sequence(node, where)
        if not items:
            raise self.error(node, where, "empty list (use 'all' for every one)")
        seen: dict[int, int] = {}
        for i, item in enumerate(items):
            jid = self.node_id(item, f"{where}[{i}]", device_class)
            if jid in seen:
                raise self.error(item, f"{where}[{i}]", f"duplicate id {jid}")
            seen[jid] = i
        return tuple(seen)

    def positions(self, node: _Node, where: str,
                  nodes: dict[int, _Node] | None = None) -> dict[int, float]:
        out: dict[int, float] = {}
        items = self.mapping(node, where)
        if not items:
            raise self.error(node, where, "no joints given")
        for key, key_node, value_node in items:
            at = f"{where}[{key!r}]"
            jid = self.node_id(key_node, at, "drive")
            value = self.number(value_node, at)
            if not math.isfinite(value):
                raise self.error(value_node, at, f"{value!r} is not finite")
            out[jid] = value
            if nodes is not None:
                nodes[jid] = value_node
        return out

    def gains(self, node: _Node, where: str) -> Gains:
        items = self.sequence(node, where)
        if len(items) != 5:
            raise self.error(node, where, f"expected 5 gains, got {len(items)}")
        values = [self.number(item, f"{where}[{i}]") for i, item in enumerate(items)]
        for i, (v, item) in enumerate(zip(values, items, strict=True)):
            if not math.isfinite(v):
                raise self.error(item, f"{where}[{i}]", f"{v!r} must be finite")
        return (values[0], values[1], values[2], values[3], values[4])

    def check_gains(self, node: _Node, where: str, joints: tuple[int, ...],
                    mode: ControlMode, gains: Gains) -> None:
        """The shared gain check (EDS 0x2002 limits, the mode's meaning), once per
        problem for all the joints it concerns."""
        found: dict[str, list[int]] = {}
        for j in joints:
            for text in self.limits.gain_problems(j, mode, gains):
                found.setdefault(text.removeprefix(f"joint {j}: "), []).append(j)
        for text, ids in found.items():
            who = f"joint {ids[0]}" if len(ids) == 1 else f"joints {ids}"
            self.problem(node, where, f"{who}: {text}")

    def check_move(self, step: MoveToStep, where: str) -> None:
        """The shared check of a literal move_to: targets against the URDF limits,
        relative moves' peak speed against the velocity limits."""
        for j, value in step.positions.items():
            node = self.target_nodes[(step.line, j)]
            at = f"{where}.positions[{j}]"
            if step.relative:
                text = self.limits.speed_problem(
                    j, QUINTIC_PEAK_VELOCITY_FACTOR * value / step.duration_s, value)
            else:
                text = self.limits.target_problem(j, value)
            if text is not None:
                self.problem(node, at, text)

    def choice(self, node: _Node, where: str, options: tuple[str, ...]) -> str:
        value = self.scalar(node, where)
        if not isinstance(value, str) or value.lower() not in options:
            raise self.error(node, where, f"{value!r} is not one of: {', '.join(options)}")
        return value.lower()

    def bounds(self, node: _Node, where: str) -> tuple[float, float]:
        items = self.sequence(node, where)
        if len(items) != 2:
            raise self.error(node, where, "expected [low, high]")
        lo = self.number(items[0], f"{where}[0]")
        hi = self.number(items[1], f"{where}[1]")
        if not lo <= hi:
            raise self.error(node, where, f"low {lo:g} > high {hi:g}")
        return lo, hi

    # -- the document
    def procedure(self) -> Procedure:
        root = self.compose()
        f = self.section(root, "", ("steps",), ("name", "description", "period_ms"))
        name = self.string(f["name"], "name") if "name" in f else self.path.stem
        description = str(self.scalar(f["description"], "description")) \
            if "description" in f else ""
        period_ms = 4.0
        if "period_ms" in f:
            period_ms = self.period(f["period_ms"], "period_ms")
        items = self.sequence(f["steps"], "steps")
        if not items:
            raise self.error(f["steps"], "steps", "no steps")
        parsed: list[Step | None] = []
        for i, item in enumerate(items):
            try:
                parsed.append(self.step(item, f"steps[{i}]", i))
            except ConfigError as exc:  # report it with the others, check on
                self.problems.append((self.line(item), exc))
                parsed.append(None)
        _SequenceCheck(self).run(parsed, items)
        if self.problems:
            ordered = sorted(self.problems, key=lambda p: p[0])
            raise ConfigError("\n".join(str(e) for _, e in ordered))
        steps = tuple(s for s in parsed if s is not None)
        return Procedure(name, description, period_ms, steps, self.path)

    def period(self, node: _Node, where: str) -> float:
        value = self.number(node, where)
        lo, hi = PERIOD_MIN_S * 1e3, PERIOD_MAX_S * 1e3
        if not lo - 1e-9 <= value <= hi + 1e-9:
            raise self.error(node, where, f"{value!r} ms is outside {lo:.2f}..{hi:.2f} ms "
                             "(225..500 Hz)")
        return value

    def step(self, node: _Node, where: str, index: int) -> Step:
        line = self.line(node)
        if isinstance(node, yaml.ScalarNode):
            kind = self.scalar(node, where)
            if not isinstance(kind, str) or kind not in STEP_KINDS:
                raise self.error(node, where, f"unknown step {kind!r} (steps: "
                                 f"{', '.join(STEP_KINDS)})")
            params_node: _Node = yaml.ScalarNode("tag:yaml.org,2002:null", "",
                                                 node.start_mark, node.end_mark)
            name = kind.replace("_", " ")
            return self.build(kind, params_node, f"{where}.{kind}", name, line)
        items = self.mapping(node, where)
        name_node = None
        kinds: list[tuple[str, _Node, _Node]] = []
        for key, key_node, value_node in items:
            if key == "name":
                name_node = value_node
            elif isinstance(key, str) and key in STEP_KINDS:
                kinds.append((key, key_node, value_node))
            else:
                raise self.error(key_node, self.join(where, key),
                                 f"unknown step {key!r} (steps: {', '.join(STEP_KINDS)}; "
                                 "and an optional 'name')")
        if len(kinds) != 1:
            raise self.error(node, where, "a step is exactly one of: "
                             f"{', '.join(STEP_KINDS)}" + (f" (got {len(kinds)}: "
                             f"{', '.join(k for k, _, _ in kinds)})" if kinds else ""))
        kind, _, params_node = kinds[0]
        name = (self.string(name_node, f"{where}.name") if name_node is not None
                else kind.replace("_", " "))
        return self.build(kind, params_node, f"{where}.{kind}", name, line)

    def build(self, kind: str, node: _Node, where: str, name: str, line: int) -> Step:
        if kind == "wait" and isinstance(node, yaml.ScalarNode) and not self.is_null(node):
            return WaitStep(name, line, self.positive(node, where, allow_zero=True))
        if kind == "expect" and self.is_null(node):
            raise self.error(node, where, "expect needs at least one check (position, "
                             "no_faults, brakes, temperature, ft, state)")
        required, optional = STEP_KINDS[kind]
        f = self.section(node, where, required, optional)
        w = self.join

        def opt_joints(key: str) -> tuple[int, ...] | None:
            return self.joint_list(f[key], w(where, key)) if key in f else None

        if kind == "connect":
            period = self.period(f["period_ms"], w(where, "period_ms")) \
                if "period_ms" in f else None
            return ConnectStep(name, line, period)
        if kind == "disconnect":
            return DisconnectStep(name, line)
        if kind == "discover":
            return DiscoverStep(name, line, self.expected_slaves(f, where),
                                self.boolean(f["exact"], w(where, "exact"))
                                if "exact" in f else True)
        if kind == "start_motors":
            mode = ControlMode.POSITION
            if "mode" in f:
                mode = CONTROL_MODES[self.choice(f["mode"], w(where, "mode"),
                                                 tuple(CONTROL_MODES))]
            gains = self.gains(f["gains"], w(where, "gains")) if "gains" in f else None
            joints = self.joint_list(f["joints"], w(where, "joints"))
            if gains is not None:
                self.check_gains(f["gains"], w(where, "gains"), joints, mode, gains)
            return StartMotorsStep(name, line, joints, mode, gains)
        if kind == "stop_motors":
            return StopMotorsStep(name, line)
        if kind == "reset_faults":
            return ResetFaultsStep(name, line, opt_joints("joints"))
        if kind == "release_brakes":
            return ReleaseBrakesStep(
                name, line, opt_joints("joints"),
                self.choice(f["confirm"], w(where, "confirm"), ("ack", "telemetry"))
                if "confirm" in f else "ack",
                self.boolean(f["gravity_torque"], w(where, "gravity_torque"))
                if "gravity_torque" in f else True,
                self.positive(f["timeout_s"], w(where, "timeout_s"))
                if "timeout_s" in f else 0.5,
                self.expect_refusal(f, where))
        if kind == "engage_brakes":
            return EngageBrakesStep(name, line, opt_joints("joints"))
        if kind == "move_to":
            nodes: dict[int, _Node] = {}
            move = MoveToStep(
                name, line, MappingProxyType(self.positions(f["positions"],
                                                            w(where, "positions"), nodes)),
                self.positive(f["duration_s"], w(where, "duration_s"))
                if "duration_s" in f else 1.0,
                self.boolean(f["relative"], w(where, "relative")) if "relative" in f
                else False,
                self.optional_positive(f["tolerance_rad"], w(where, "tolerance_rad"))
                if "tolerance_rad" in f else 0.01,
                self.positive(f["settle_s"], w(where, "settle_s"), allow_zero=True)
                if "settle_s" in f else 1.0,
                self.boolean(f["gravity_feedforward"], w(where, "gravity_feedforward"))
                if "gravity_feedforward" in f else True)
            for j, value_node in nodes.items():
                self.target_nodes[(line, j)] = value_node
            self.check_move(move, where)
            return move
        if kind == "hold":
            return HoldStep(name, line, self.positive(f["duration_s"],
                                                      w(where, "duration_s")),
                            opt_joints("joints"),
                            self.boolean(f["gravity_feedforward"],
                                         w(where, "gravity_feedforward"))
                            if "gravity_feedforward" in f else True)
        if kind in ("torque_trajectory", "gravity_comp"):
            cls = TorqueTrajectoryStep if kind == "torque_trajectory" else GravityCompStep
            default_limit = cls.drift_limit_rad
            return cls(
                name, line, self.positive(f["duration_s"], w(where, "duration_s")),
                self.positive(f["ramp_s"], w(where, "ramp_s")) if "ramp_s" in f else 1.0,
                opt_joints("joints"),
                self.boolean(f["gravity"], w(where, "gravity")) if "gravity" in f else True,
                MappingProxyType(self.offsets(f["offsets"], w(where, "offsets")))
                if "offsets" in f else MappingProxyType({}),
                self.optional_positive(f["drift_limit_rad"], w(where, "drift_limit_rad"))
                if "drift_limit_rad" in f else default_limit)
        if kind == "sdo_read":
            obj = self.object_name(f["object"], w(where, "object"))
            expect = self.sdo_expectation(f["expect"], w(where, "expect")) \
                if "expect" in f else None
            return SdoReadStep(name, line, self.node_id(f["node"], w(where, "node")), obj,
                               expect)
        if kind == "sdo_write":
            values: dict[str, Any] = {}
            vw = w(where, "values")
            entries = self.mapping(f["values"], vw)
            if not entries:
                raise self.error(f["values"], vw, "no values given")
            for key, key_node, value_node in entries:
                obj = self.object_name(key_node, f"{vw}[{key!r}]")
                value = self.scalar(value_node, f"{vw}[{key!r}]")
                if value is None or (isinstance(value, float) and not math.isfinite(value)):
                    raise self.error(value_node, f"{vw}[{key!r}]",
                                     f"{value!r} is not a value to write")
                values[obj] = value
            return SdoWriteStep(name, line, self.node_id(f["node"], w(where, "node")),
                                MappingProxyType(values))
        if kind == "wait":
            return WaitStep(name, line, self.positive(f["seconds"], w(where, "seconds"),
                                                      allow_zero=True))
        if kind == "expect":
            return self.expect(f, where, name, line, node)
        if kind == "inject":
            return self.inject_step(f, where, name, line, node)
        if kind == "record":
            path = Path(self.string(f["path"], w(where, "path")))
            if path.suffix.lower() not in (".mcap", ".csv"):
                raise self.error(f["path"], w(where, "path"),
                                 f"{str(path)!r}: the suffix must be .mcap or .csv")
            duration = self.optional_positive(f["duration_s"], w(where, "duration_s")) \
                if "duration_s" in f else None
            return RecordStep(name, line, path, duration)
        raise AssertionError(kind)  # pragma: no cover - STEP_KINDS is exhaustive

    def expect_refusal(self, f: Mapping[str, _Node], where: str) -> bool:
        if "expect_refusal" not in f:
            return False
        at = self.join(where, "expect_refusal")
        value = self.boolean(f["expect_refusal"], at)
        if value and "confirm" in f and self.scalar(f["confirm"], at) != "ack":
            raise self.error(f["expect_refusal"], at, "only with confirm: ack")
        return value

    def inject_step(self, f: Mapping[str, _Node], where: str, name: str, line: int,
                    node: _Node) -> InjectStep:
        w = self.join
        fault = FAULTS[self.choice(f["fault"], w(where, "fault"), tuple(FAULTS))]
        clear = self.boolean(f["clear"], w(where, "clear")) if "clear" in f else False
        if fault is FaultKind.ALL:
            if not clear:
                raise self.error(f["fault"], w(where, "fault"),
                                 "'all' only clears faults: add 'clear: true'")
            if "node" in f:
                raise self.error(f["node"], w(where, "node"), "'all' takes no node")
            return InjectStep(name, line, fault, 0, True)
        if "node" not in f:
            raise self.error(node, w(where, "node"), "missing key 'node'")
        node_id = self.node_id(f["node"], w(where, "node"),
                               "drive" if fault in _DRIVE_FAULTS else None)
        delta = InjectStep.delta_degC
        if "delta_degC" in f:
            if fault is not FaultKind.OVER_TEMPERATURE:
                raise self.error(f["delta_degC"], w(where, "delta_degC"),
                                 "only for fault over_temperature")
            delta = self.positive(f["delta_degC"], w(where, "delta_degC"))
            if delta > 1000:
                raise self.error(f["delta_degC"], w(where, "delta_degC"),
                                 f"{delta:g} degC: at most 1000")
        code = 0 if fault is FaultKind.SDO_TIMEOUT else InjectStep.code
        if "code" in f:
            if fault not in (FaultKind.EMCY, FaultKind.SDO_TIMEOUT):
                raise self.error(f["code"], w(where, "code"),
                                 "only for faults emcy and sdo_timeout")
            code = self.integer(f["code"], w(where, "code"), 1, 0xFFFF)
        elif fault is FaultKind.SDO_TIMEOUT and not clear:
            raise self.error(node, w(where, "code"), "sdo_timeout needs 'code' (the "
                             "object index, e.g. 0x6041)")
        return InjectStep(name, line, fault, node_id, clear, delta, code)

    def safety_event_check(self, node: _Node, where: str) -> SafetyEventCheck:
        if isinstance(node, yaml.ScalarNode):  # safety_event: node_lost
            return SafetyEventCheck(SAFETY_CAUSES[self.choice(node, where,
                                                              tuple(SAFETY_CAUSES))])
        g = self.section(node, where, ("cause",), ("node",))
        cause = SAFETY_CAUSES[self.choice(g["cause"], self.join(where, "cause"),
                                          tuple(SAFETY_CAUSES))]
        node_id = self.node_id(g["node"], self.join(where, "node")) if "node" in g else None
        return SafetyEventCheck(cause, node_id)

    def object_name(self, node: _Node, where: str) -> str:
        value = self.scalar(node, where)
        if isinstance(value, int) and not isinstance(value, bool):
            return f"0x{value:04X}"
        if not isinstance(value, str) or not value.strip():
            raise self.error(node, where, f"expected an object (EDS name or 0xINDEX:SUB), "
                             f"got {value!r}")
        return value.strip()

    def expected_slaves(self, f: Mapping[str, _Node], where: str
                        ) -> Mapping[str, tuple[int, ...]] | None:
        if "expect" not in f:
            return None
        node = f["expect"]
        ew = self.join(where, "expect")
        classes = sorted({n.device_class.value for n in self.robot.nodes})
        if isinstance(node, yaml.ScalarNode) and self.scalar(node, ew) == "robot":
            return MappingProxyType({c: tuple(n.node_id for n in self.robot.nodes
                                              if n.device_class.value == c)
                                     for c in classes})
        out: dict[str, tuple[int, ...]] = {}
        for key, key_node, value_node in self.mapping(node, ew):
            if key not in classes:
                raise self.error(key_node, self.join(ew, key), f"unknown device class "
                                 f"(expected 'robot' or a mapping of: {', '.join(classes)})")
            out[str(key)] = self.joint_list(value_node, self.join(ew, key), str(key))
        return MappingProxyType(out)

    def offsets(self, node: _Node, where: str) -> dict[int, tuple[float, float]]:
        out: dict[int, tuple[float, float]] = {}
        for key, key_node, value_node in self.mapping(node, where):
            at = f"{where}[{key!r}]"
            jid = self.node_id(key_node, at, "drive")
            g = self.section(value_node, at, ("amplitude_Nm", "frequency_hz"))
            amp = self.number(g["amplitude_Nm"], self.join(at, "amplitude_Nm"))
            freq = self.positive(g["frequency_hz"], self.join(at, "frequency_hz"))
            out[jid] = (amp, freq)
        return out

    def sdo_expectation(self, node: _Node, where: str) -> SdoExpectation:
        if isinstance(node, yaml.ScalarNode):  # expect: 42  ==  expect: {equals: 42}
            return SdoExpectation(equals=self.scalar(node, where))
        f = self.section(node, where, (), ("equals", "tolerance", "min", "max", "one_of"))
        if not f:
            raise self.error(node, where, "give equals, min, max or one_of")
        one_of = None
        if "one_of" in f:
            one_of = tuple(self.scalar(n, f"{where}.one_of[{i}]")
                           for i, n in enumerate(self.sequence(f["one_of"],
                                                               self.join(where, "one_of"))))
        return SdoExpectation(
            equals=self.scalar(f["equals"], self.join(where, "equals"))
            if "equals" in f else None,
            tolerance=self.positive(f["tolerance"], self.join(where, "tolerance"),
                                    allow_zero=True) if "tolerance" in f else 0.0,
            min=self.number(f["min"], self.join(where, "min")) if "min" in f else None,
            max=self.number(f["max"], self.join(where, "max")) if "max" in f else None,
            one_of=one_of)

    def expect(self, f: Mapping[str, _Node], where: str, name: str, line: int,
               node: _Node) -> ExpectStep:
        checks: list[Check] = []
        w = self.join
        drives = self.robot.drive_ids
        if "position" in f:
            pw = w(where, "position")
            g = self.section(f["position"], pw, ("joints",), ("tolerance_rad",))
            checks.append(PositionCheck(
                MappingProxyType(self.positions(g["joints"], w(pw, "joints"))),
                self.positive(g["tolerance_rad"], w(pw, "tolerance_rad"))
                if "tolerance_rad" in g else 0.01))
        if "no_faults" in f:
            nw = w(where, "no_faults")
            node = f["no_faults"]
            if isinstance(node, yaml.MappingNode):
                g = self.section(node, nw, (), ("joints", "ignore"))
                joints = self.joint_list(g["joints"], w(nw, "joints")) if "joints" in g \
                    else drives
                ignore = self.integer(g["ignore"], w(nw, "ignore"), 0, 0xFFFF) \
                    if "ignore" in g else 0
                checks.append(NoFaultsCheck(joints, ignore))
            elif isinstance(node, yaml.ScalarNode) and self.scalar(node, nw) is True:
                checks.append(NoFaultsCheck(drives))
            else:
                checks.append(NoFaultsCheck(self.joint_list(node, nw)))
        if "brakes" in f:
            bw = w(where, "brakes")
            node = f["brakes"]
            if isinstance(node, yaml.ScalarNode):
                status = _BRAKES[self.choice(node, bw, tuple(_BRAKES))]
                checks.append(BrakesCheck(drives, status))
            else:
                g = self.section(node, bw, ("status",), ("joints",))
                status = _BRAKES[self.choice(g["status"], w(bw, "status"), tuple(_BRAKES))]
                joints = self.joint_list(g["joints"], w(bw, "joints")) if "joints" in g \
                    else drives
                checks.append(BrakesCheck(joints, status))
        if "temperature" in f:
            tw = w(where, "temperature")
            node = f["temperature"]
            if isinstance(node, yaml.ScalarNode):
                checks.append(TemperatureCheck(drives, self.number(node, tw)))
            else:
                g = self.section(node, tw, ("below_degC",), ("joints",))
                joints = self.joint_list(g["joints"], w(tw, "joints")) if "joints" in g \
                    else drives
                checks.append(TemperatureCheck(joints, self.number(g["below_degC"],
                                                                   w(tw, "below_degC"))))
        if "ft" in f:
            fw = w(where, "ft")
            g = self.section(f["ft"], fw, (), ("nodes", "force_N", "torque_Nm"))
            nodes = self.joint_list(g["nodes"], w(fw, "nodes"), "ft6") if "nodes" in g \
                else tuple(n.node_id for n in self.robot.nodes
                           if n.device_class.value == "ft6")
            force = self.bounds(g["force_N"], w(fw, "force_N")) if "force_N" in g else None
            torque = self.bounds(g["torque_Nm"], w(fw, "torque_Nm")) \
                if "torque_Nm" in g else None
            if force is None and torque is None:
                raise self.error(f["ft"], fw, "give force_N and/or torque_Nm bounds")
            checks.append(FtCheck(nodes, force, torque))
        if "state" in f:
            checks.append(StateCheck(self.choice(f["state"], w(where, "state"), _STATES)))
        if "safety_event" in f:
            checks.append(self.safety_event_check(f["safety_event"],
                                                  w(where, "safety_event")))
        if not checks:
            raise self.error(node, where, "expect needs at least one check (position, "
                             "no_faults, brakes, temperature, ft, state, safety_event)")
        within = self.positive(f["within_s"], w(where, "within_s"), allow_zero=True) \
            if "within_s" in f else 0.0
        return ExpectStep(name, line, tuple(checks), within)


class _SequenceCheck:
    """Walks the steps through the client's state machine (figure 5) without a robot,
    reporting every error (the state goes on as if the step had been right). A step
    that could not be read ends the walk when it would change the state (what follows
    it cannot be judged)."""

    _STATEFUL = frozenset({"connect", "disconnect", "discover", "start_motors",
                           "stop_motors"})

    def __init__(self, reader: _ProcedureReader) -> None:
        self.reader = reader

    def run(self, steps: Sequence[Step | None], nodes: list[_Node]) -> None:
        connected = described = False
        started: dict[int, ControlMode] = {}
        stopped_once = False
        #: where each joint is after the literal moves so far, and the line of that
        #: move (for a move's peak speed)
        known: dict[int, tuple[float, int]] = {}

        def fail(i: int, text: str) -> None:
            step = steps[i]
            assert step is not None
            self.reader.problem(nodes[i], f"steps[{i}] {step.kind}", text)

        for i, step in enumerate(steps):
            if step is None:
                if _kind_of(nodes[i]) in self._STATEFUL | {None}:
                    return
                continue
            kind = step.kind
            if kind == "connect":
                if connected:
                    fail(i, "already connected (a second connect)")
                connected = True
                continue
            if kind in ("wait", "record"):
                continue
            if not connected:
                fail(i, "needs a connection: put a 'connect' step first")
                connected = True
            if kind == "disconnect":
                connected = described = False
                started = {}
                known = {}
            elif kind == "discover":
                described = True
            elif kind == "reset_faults":
                if not described:
                    fail(i, "needs the slaves first: put a 'discover' step before")
                if started:
                    fail(i, "a fault reset is refused while motors run: stop_motors first")
            elif kind == "start_motors":
                assert isinstance(step, StartMotorsStep)
                if not described:
                    fail(i, "needs the slaves first: put a 'discover' step before "
                            "(state SLAVES_DESCRIBED)")
                if started:
                    fail(i, "motors are already started: stop_motors first")
                started = dict.fromkeys(step.joints, step.mode)
            elif kind in ("stop_motors", "release_brakes", "move_to", "hold",
                          "torque_trajectory", "gravity_comp"):
                if not started:
                    fail(i, "no motor is started here (start_motors first)")
                    continue
                if kind == "stop_motors":
                    started = {}
                    stopped_once = True
                    continue
                joints = getattr(step, "joints", None)
                if isinstance(step, MoveToStep):
                    joints = tuple(step.positions)
                    self.move(i, step, known)
                not_started = [j for j in (joints or ()) if j not in started]
                if not_started:
                    fail(i, f"joint(s) {not_started} are not started (started: "
                            f"{sorted(started)})")
                    continue
                wanted = joints or tuple(started)
                if kind == "move_to" or kind == "hold":
                    bad = [j for j in wanted if started[j] not in
                           (ControlMode.POSITION, ControlMode.IMPEDANCE)]
                    if bad:
                        fail(i, f"joint(s) {bad} are not in position or impedance mode")
                if kind in ("torque_trajectory", "gravity_comp"):
                    for j in wanted:  # they drift: where they end is not known
                        known.pop(j, None)
                    bad = [j for j in wanted if started[j] != ControlMode.IMPEDANCE]
                    if bad:
                        fail(i, f"joint(s) {bad} are not in impedance mode (pure "
                                "torque = impedance with zero gains)")
                    if isinstance(step, TorqueTrajectoryStep):
                        extra = [j for j in step.offsets if j not in wanted]
                        if extra:
                            fail(i, f"offsets for joint(s) {extra} that this step "
                                    "does not drive")
            elif kind == "engage_brakes":
                if not started and not stopped_once:
                    fail(i, "no motor was started (start_motors first)")
            elif kind == "sdo_write":
                if started:
                    fail(i, "SDO writes are refused while motors are started "
                            "(figure 5): stop_motors first")
            elif kind == "expect":
                assert isinstance(step, ExpectStep)
                if any(isinstance(c, StateCheck) and c.state == "motors_stopped"
                       for c in step.checks):
                    # it passes only once the server stopped them (a safety reaction)
                    started = {}
                    stopped_once = True
            elif kind == "sdo_read":
                continue

    def move(self, i: int, step: MoveToStep, known: dict[int, tuple[float, int]]) -> None:
        """The peak speed of an absolute move from where an earlier literal move left
        the joint (relative moves are checked when read); then where it ends."""
        reader = self.reader
        limits = reader.limits
        for j, value in step.positions.items():
            if step.relative:
                end = known[j][0] + value if j in known else None
            else:
                end = value
                if j in known:
                    start, line = known[j]
                    d = value - start
                    text = limits.speed_problem(
                        j, QUINTIC_PEAK_VELOCITY_FACTOR * d / step.duration_s, d)
                    if text is not None:
                        reader.problem(reader.target_nodes[(step.line, j)],
                                       f"steps[{i}].move_to.positions[{j}]",
                                       f"from {start:+.4f} rad (the move of line {line}): "
                                       f"{text}")
            if end is None or limits.target_problem(j, end) is not None:
                known.pop(j, None)  # unknown, or refused: not where the joint will be
            else:
                known[j] = (end, step.line)


def _kind_of(node: _Node) -> str | None:
    """The step kind a node names, if it names one (for a step that could not be read)."""
    if isinstance(node, yaml.ScalarNode) and node.value in STEP_KINDS:
        return str(node.value)
    if isinstance(node, yaml.MappingNode):
        for key_node, _ in node.value:
            if isinstance(key_node, yaml.ScalarNode) and key_node.value in STEP_KINDS:
                return str(key_node.value)
    return None
