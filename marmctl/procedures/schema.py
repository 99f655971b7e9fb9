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
steps[4].move_to.positions[17]: node 17 is the ft6 arm1_wrist_ft, not a drive``):
unknown / missing / duplicate keys, types, units and ranges, ids against the robot topology, literal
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

This module holds the step types and the sequence check; the file's layout (one pydantic
model per step kind) is :mod:`marmctl.procedures.step_models`, imported when a file is
read.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, ClassVar, Protocol

from marmctl.config import RobotConfig, load_robot_config
from marmctl.motion_limits import QUINTIC_PEAK_VELOCITY_FACTOR, MotionLimits
from marmctl.protocol.messages import (
    BrakeStatus,
    ControlMode,
    FaultKind,
    SafetyCause,
)

__all__ = [
    "BRAKES",
    "CONTROL_MODES",
    "DRIVE_FAULTS",
    "FAULTS",
    "SAFETY_CAUSES",
    "STATES",
    "STEP_TYPES",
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
    "check_sequence",
    "load_procedure",
]

#: Control modes by their YAML name.
CONTROL_MODES: Mapping[str, ControlMode] = MappingProxyType({
    "position": ControlMode.POSITION, "velocity": ControlMode.VELOCITY,
    "impedance": ControlMode.IMPEDANCE, "torque": ControlMode.TORQUE,
    "current": ControlMode.CURRENT, "idle": ControlMode.IDLE,
})
BRAKES = {"released": BrakeStatus.RELEASED, "engaged": BrakeStatus.ENGAGED}
STATES = ("connected", "slaves_mapped", "motors_started", "motors_controlled",
           "motors_stopped")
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
DRIVE_FAULTS = frozenset({FaultKind.ENCODER, FaultKind.OVER_TEMPERATURE,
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
#: The step dataclass of each kind.
STEP_TYPES: Mapping[str, type[Step]] = MappingProxyType({cls.kind: cls for cls in (
    ConnectStep, DisconnectStep, DiscoverStep, StartMotorsStep, StopMotorsStep,
    ResetFaultsStep, ReleaseBrakesStep, EngageBrakesStep, MoveToStep, HoldStep,
    TorqueTrajectoryStep, GravityCompStep, SdoReadStep, SdoWriteStep, WaitStep,
    ExpectStep, RecordStep, InjectStep)})


def load_procedure(path: Path | str, robot: RobotConfig | None = None) -> Procedure:
    """Load and validate a procedure file (see the module docstring).

    :param robot: the topology ids are checked against (default
        :func:`~marmctl.config.load_robot_config`).
    :raises ConfigError: the file cannot be read, is not valid YAML or fails checks;
        the message has one line per error (the whole file is checked), each naming
        the file, the line and the key.
    """
    from marmctl.procedures.step_models import read_procedure  # pydantic: on reading

    return read_procedure(Path(path), robot or load_robot_config())


class _Reader(Protocol):
    """What the sequence check needs of the loader."""

    limits: MotionLimits

    def problem(self, loc: tuple[Any, ...], text: str, key: str | None = None) -> None: ...


def check_sequence(reader: _Reader, steps: Sequence[Step | None],
                   kinds: Sequence[str | None]) -> None:
    """The steps against the client's state machine (figure 5); ``kinds``: the kind
    each step names, also for those that could not be read (None: none)."""
    _SequenceCheck(reader).run(steps, kinds)


class _SequenceCheck:
    """Walks the steps through the client's state machine (figure 5) without a robot,
    reporting every error (the state goes on as if the step had been right). A step
    that could not be read ends the walk when it would change the state (what follows
    it cannot be judged)."""

    _STATEFUL = frozenset({"connect", "disconnect", "discover", "start_motors",
                           "stop_motors"})

    def __init__(self, reader: _Reader) -> None:
        self.reader = reader

    def run(self, steps: Sequence[Step | None], kinds: Sequence[str | None]) -> None:
        connected = described = False
        started: dict[int, ControlMode] = {}
        stopped_once = False
        #: where each joint is after the literal moves so far, and the line of that
        #: move (for a move's peak speed)
        known: dict[int, tuple[float, int]] = {}

        def fail(i: int, text: str) -> None:
            step = steps[i]
            assert step is not None
            self.reader.problem(("steps", i), text, key=f"steps[{i}] {step.kind}")

        for i, step in enumerate(steps):
            if step is None:
                if kinds[i] in self._STATEFUL | {None}:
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
                        reader.problem(("steps", i, "move_to", "positions", j),
                                       f"from {start:+.4f} rad (the move of line {line}): "
                                       f"{text}")
            if end is None or limits.target_problem(j, end) is not None:
                known.pop(j, None)  # unknown, or refused: not where the joint will be
            else:
                known[j] = (end, step.line)

