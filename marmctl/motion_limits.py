"""The one check of everything that would move the robot, made before anything is sent.

Theory of operation
-------------------
Every path that turns a wish into motion -- ``marmctl move``, the shell, the procedures
(``move_to``, ``start_motors``), the use cases (trajectory, gravity compensation, GMV),
the GUI and the client API itself -- asks :class:`MotionLimits` first, and nothing is
sent when it says no (:class:`~marmctl.errors.MotionRefused`, every problem listed):

* **targets** against the URDF joint limits (``<limit lower upper>``);
* **the velocity profile of a move** against the URDF velocity limit: a quintic
  (minimum-jerk) move of ``d`` rad in ``T`` s peaks at ``1.875 d / T``
  (:data:`QUINTIC_PEAK_VELOCITY_FACTOR`);
* **gains** against the EDS limits of the drive's gains object 0x2002:1..5 and the
  meaning of the gains in the control mode (a negative spring, damper or time constant
  makes the controller unstable: :data:`NON_NEGATIVE_GAINS`).

:class:`~marmctl.client.MarmClient` holds one (``client.motion_limits``) and checks
every START_MOTORS, SET_GAINS and SET_MOTOR_REFS with it (:meth:`MotionLimits.check_records`,
vectorised: a few µs per message); the callers that plan a motion check the plan
itself with :meth:`MotionLimits.check_move` before the first reference goes out, so a
move that would end past a limit is refused before the joint moves at all (checking
only each reference would stop it half-way). ``procedure check`` runs the same
problems on literal values, offline (:meth:`MotionLimits.target_problems`,
:meth:`MotionLimits.profile_problems`, :meth:`MotionLimits.gain_problems`).

Reference positions are in the telemetry frame, as the drive's own check after its
encoder offset 0x2011:1 is: with the factory offset 0 both frames coincide with the
URDF's. The server and the drives keep their own checks (0x2010); this one is the
earlier, clearer one.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from marmctl.errors import ConfigError, MotionRefused
from marmctl.protocol.messages import AuxOp, ControlMode

if TYPE_CHECKING:
    from marmctl.config import RobotConfig

__all__ = [
    "GAINS_INDEX",
    "NON_NEGATIVE_GAINS",
    "QUINTIC_PEAK_VELOCITY_FACTOR",
    "GainLimit",
    "JointLimits",
    "MotionLimits",
    "gain_names",
    "joint_id_of",
    "read_gain_limits",
    "read_joint_limits",
]

#: Peak speed of a quintic (minimum-jerk) rest-to-rest move: ``1.875 * distance / T``.
QUINTIC_PEAK_VELOCITY_FACTOR = 1.875
#: The drive's gains object (0x2002:1..5).
GAINS_INDEX = 0x2002
#: Gains that must not be negative in a mode, by 0-based position: a negative spring
#: (Kp, stiffness) pushes away from the target, a negative damper (Kd, damping) feeds
#: energy in, a negative integral gain or time constant (tau_p, tau_f, tau_d) diverges.
NON_NEGATIVE_GAINS: Mapping[ControlMode, tuple[int, ...]] = {
    ControlMode.POSITION: (0, 1, 2),
    ControlMode.IMPEDANCE: (0, 1, 2, 3, 4),
}
_BRAKE_RELEASE = int(AuxOp.BRAKE_RELEASE)
_IDLE = int(ControlMode.IDLE)
_JOINT_NAME = re.compile(r"^arm(\d+)_joint(\d)$")
#: Positions of references may exceed a limit by this much (float32 on the wire).
_WIRE_TOLERANCE = 1e-5


def gain_names(mode: ControlMode | int) -> tuple[str, str, str, str, str]:
    """What the 5 gains mean in a control mode (paper: position Kp, Ki, Kd, 0, 0;
    impedance stiffness, damping, tau_p, tau_f, tau_d)."""
    if mode == ControlMode.POSITION:
        return ("Kp", "Ki", "Kd", "gain_4", "gain_5")
    if mode == ControlMode.IMPEDANCE:
        return ("stiffness", "damping", "tau_p", "tau_f", "tau_d")
    return ("gain_1", "gain_2", "gain_3", "gain_4", "gain_5")


# --------------------------------------------------------------------------- URDF
def joint_id_of(name: str) -> int | None:
    """The drive id of a URDF joint name: ``arm{a}_joint{j}`` -> ``10*a + j``.

    :returns: ``None`` for a name that does not follow the pattern (fixed joints such
        as ``arm1_ft_joint`` or ``imu_joint``) or has joint index 0.
    """
    match = _JOINT_NAME.match(name)
    if match is None or match.group(2) == "0":
        return None
    return 10 * int(match.group(1)) + int(match.group(2))


@dataclass(frozen=True)
class JointLimits:
    """The limits of one joint as the URDF states them."""

    joint_id: int
    name: str
    lower_rad: float
    upper_rad: float
    velocity_rad_s: float
    effort_Nm: float

    def contains(self, position_rad: float) -> bool:
        """Whether a position lies within ``[lower_rad, upper_rad]`` (bounds included)."""
        return self.lower_rad <= position_rad <= self.upper_rad


def read_joint_limits(urdf_path: Path | str) -> dict[int, JointLimits]:
    """The limits of every ``arm{a}_joint{j}`` joint of a URDF, by drive id.

    Only ``revolute`` and ``prismatic`` joints with a ``<limit>`` count; other joints
    (fixed, or not named ``arm{a}_joint{j}``) are skipped.

    :raises ConfigError: the file cannot be read or parsed, a named joint is
        ``continuous`` or lacks a complete ``<limit>``, two joints map to one id, or a
        lower limit exceeds its upper limit.
    """
    path = Path(urdf_path)
    try:
        root = ET.parse(path).getroot()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    except ET.ParseError as exc:
        raise ConfigError(f"{path}: invalid URDF XML: {exc}") from exc
    limits: dict[int, JointLimits] = {}
    for joint in root.iter("joint"):
        name = joint.get("name", "")
        joint_id = joint_id_of(name)
        kind = joint.get("type", "")
        if joint_id is None or kind == "fixed":
            continue
        if kind not in ("revolute", "prismatic"):
            raise ConfigError(f"{path}: joint {name!r}: type {kind!r} has no position "
                              "limits (use 'revolute')")
        limit = joint.find("limit")
        if limit is None:
            raise ConfigError(f"{path}: joint {name!r} has no <limit>")
        try:
            values = {k: float(limit.get(k, "nan"))
                      for k in ("lower", "upper", "velocity", "effort")}
        except ValueError as exc:
            raise ConfigError(f"{path}: joint {name!r}: bad <limit>: {exc}") from None
        if not all(math.isfinite(v) for v in values.values()):
            raise ConfigError(f"{path}: joint {name!r}: <limit> needs finite lower, upper, "
                              "velocity and effort")
        if values["lower"] > values["upper"]:
            raise ConfigError(f"{path}: joint {name!r}: lower limit {values['lower']} > "
                              f"upper limit {values['upper']}")
        if joint_id in limits:
            raise ConfigError(f"{path}: joints {limits[joint_id].name!r} and {name!r} "
                              f"both map to id {joint_id}")
        limits[joint_id] = JointLimits(joint_id, name, values["lower"], values["upper"],
                                       values["velocity"], values["effort"])
    return limits


# --------------------------------------------------------------------------- EDS
@dataclass(frozen=True)
class GainLimit:
    """The EDS limits of one gain 0x2002:``sub`` (None: no limit given)."""

    sub: int
    name: str
    low: float | None
    high: float | None


def read_gain_limits(eds_path: Path | str) -> tuple[GainLimit, ...]:
    """The LowLimit/HighLimit of the 5 gains 0x2002:1..5 of a drive EDS.

    The only place this module reads an EDS (the object-dictionary layer does the
    parsing).

    :raises ConfigError: the EDS cannot be read or has no 0x2002:1..5.
    """
    from marmctl.master.od import load_eds

    try:
        eds = load_eds(eds_path)
    except Exception as exc:  # the OD layer's own errors: one message here
        raise ConfigError(f"{eds_path}: cannot read the gains 0x2002: {exc}") from exc
    out = []
    for sub in range(1, 6):
        entry = eds.get(GAINS_INDEX, sub)
        if entry is None:
            raise ConfigError(f"{eds_path}: no gains object 0x{GAINS_INDEX:04X}:{sub}")
        out.append(GainLimit(sub, entry.name,
                             None if entry.low is None else float(entry.low),
                             None if entry.high is None else float(entry.high)))
    return tuple(out)


# --------------------------------------------------------------------------- checks
class MotionLimits:
    """Joint limits (URDF) and gain limits (EDS 0x2002) of a robot; see the module
    docstring. Joints it has no limits for are not checked.

    :param joints: URDF limits by drive id.
    :param gains: the 5 gain limits of the drives' EDS, by drive id (or one tuple for
        every drive under the key ``None``).
    :param source: where the limits come from (named in the messages).
    """

    def __init__(self, joints: Mapping[int, JointLimits],
                 gains: Mapping[int | None, Sequence[GainLimit]] | None = None,
                 source: str = "") -> None:
        self.joints: Mapping[int, JointLimits] = dict(joints)
        self._gains: dict[int | None, tuple[GainLimit, ...]] = {
            k: tuple(v) for k, v in (gains or {}).items()}
        self.source = source
        inf = math.inf
        self._lo = np.full(256, -inf)
        self._hi = np.full(256, inf)
        self._vmax = np.full(256, inf)
        for j, lim in self.joints.items():
            if 0 <= j < 256:
                self._lo[j], self._hi[j] = lim.lower_rad, lim.upper_rad
                self._vmax[j] = lim.velocity_rad_s
        self._glo = np.full((256, 5), -inf)
        self._ghi = np.full((256, 5), inf)
        #: by control mode (its low byte): which of the 5 gains must not be negative
        self._nonneg = np.zeros((256, 5), dtype=bool)
        for mode, positions in NON_NEGATIVE_GAINS.items():
            self._nonneg[int(mode) & 0xFF, list(positions)] = True
        self._rows: dict[bytes, tuple[Any, ...]] = {}
        self._gain_rows: dict[bytes, tuple[Any, ...]] = {}
        for j in range(256):
            table = self._gains.get(j, self._gains.get(None, ()))
            for k, g in enumerate(table[:5]):
                if g.low is not None:
                    self._glo[j, k] = g.low
                if g.high is not None:
                    self._ghi[j, k] = g.high

    @classmethod
    def from_robot(cls, robot: RobotConfig, *, urdf: bool = True) -> MotionLimits:
        """The limits of a robot configuration: its URDF and its drives' EDS.

        :param urdf: False: the gains only (the server, whose drives check positions
            and speeds against their own 0x2010 limits).
        :raises ConfigError: the URDF or an EDS cannot be read.
        """
        joints = read_joint_limits(robot.urdf_path) if urdf else {}
        by_eds: dict[Path, tuple[GainLimit, ...]] = {}
        gains: dict[int | None, Sequence[GainLimit]] = {}
        for node in robot.nodes:
            if node.device_class.value != "drive":
                continue
            if node.eds_path not in by_eds:
                by_eds[node.eds_path] = read_gain_limits(node.eds_path)
            gains[node.node_id] = by_eds[node.eds_path]
        return cls(joints, gains, source=str(robot.urdf_path.name) if urdf else "")

    @classmethod
    def default(cls, config_path: Path | str | None = None) -> MotionLimits:
        """The limits of a robot configuration file (None: ``$MARM_CONFIG`` or the
        packaged ``configs/marm.yaml``), read once per file.

        :raises ConfigError: the configuration, URDF or an EDS cannot be read.
        """
        import os

        from marmctl.config import DEFAULT_CONFIG_PATH, ENV_CONFIG, load_robot_config

        path = Path(config_path or os.environ.get(ENV_CONFIG) or DEFAULT_CONFIG_PATH
                    ).resolve()
        cached = _DEFAULTS.get(path)
        if cached is None:
            cached = _DEFAULTS[path] = cls.from_robot(load_robot_config(path))
        return cached

    # -- problems (texts; empty: fine) --------------------------------------------
    def target_problem(self, joint: int, target_rad: float) -> str | None:
        """What is wrong with a position target of ``joint`` (None: fine)."""
        if not math.isfinite(target_rad):
            return f"target {target_rad!r} of joint {joint} is not a finite number"
        lim = self.joints.get(joint)
        if lim is None or lim.contains(target_rad):
            return None
        return (f"target {target_rad:+.4f} rad of joint {joint} is outside its limits "
                f"{lim.lower_rad:+.4f}..{lim.upper_rad:+.4f} rad ({self._urdf(lim)})")

    def target_problems(self, targets: Mapping[int, float]) -> list[str]:
        """The problems of position targets ``{joint: rad}``."""
        return [p for j, q in targets.items()
                if (p := self.target_problem(int(j), float(q))) is not None]

    def speed_problem(self, joint: int, peak_rad_s: float, distance_rad: float = math.nan,
                      factor: float = QUINTIC_PEAK_VELOCITY_FACTOR) -> str | None:
        """What is wrong with a peak speed of ``joint`` (None: fine); with the
        distance of the move, the message says the shortest duration that fits."""
        lim = self.joints.get(joint)
        if lim is None or not abs(peak_rad_s) > lim.velocity_rad_s:
            return None
        text = (f"joint {joint} would peak at {abs(peak_rad_s):.3f} rad/s, above its "
                f"velocity limit {lim.velocity_rad_s:.3f} rad/s ({self._urdf(lim)})")
        if math.isfinite(distance_rad) and lim.velocity_rad_s > 0:
            need = factor * abs(distance_rad) / lim.velocity_rad_s
            text += f"; the move needs {math.ceil(need * 100) / 100:g} s or more"
        return text

    def profile_problems(self, start: Mapping[int, float], target: Mapping[int, float],
                         duration_s: float,
                         factor: float = QUINTIC_PEAK_VELOCITY_FACTOR) -> list[str]:
        """The velocity problems of a rest-to-rest move (quintic by default) from
        ``start`` to ``target`` in ``duration_s`` (joints missing from ``start`` are
        not checked)."""
        out = []
        if not (math.isfinite(duration_s) and duration_s > 0):
            return [f"the duration {duration_s!r} s of a move must be a finite number > 0"]
        for j, q1 in target.items():
            q0 = start.get(j)
            if q0 is None or not math.isfinite(q0):
                continue
            d = float(q1) - float(q0)
            p = self.speed_problem(int(j), factor * d / duration_s, d, factor)
            if p is not None:
                out.append(p)
        return out

    def gain_problems(self, joint: int, mode: ControlMode | int,
                      gains: Sequence[float]) -> list[str]:
        """The problems of 5 gains of ``joint`` in ``mode``: count, finite, the EDS
        limits of 0x2002:1..5 and the mode's meaning (:data:`NON_NEGATIVE_GAINS`)."""
        values = [float(g) for g in gains]
        if len(values) != 5:
            return [f"joint {joint}: gains are 5 numbers, got {len(values)}"]
        return [p for k, value in enumerate(values)
                if (p := self.gain_problem(joint, mode, k, value)) is not None]

    def gain_problem(self, joint: int, mode: ControlMode | int, index: int,
                     value: float) -> str | None:
        """What is wrong with gain ``index`` (0-based) of ``joint`` in ``mode`` (None:
        fine)."""
        try:
            mode = ControlMode(mode)
        except ValueError:
            return f"joint {joint}: unknown control mode {mode!r}"
        what = f"joint {joint}: {mode.name.lower()} gain {gain_names(mode)[index]} = {value:g}"
        if not math.isfinite(value):
            return f"{what} is not a finite number"
        table = self._gains.get(joint, self._gains.get(None, ()))
        if index < len(table):
            g = table[index]
            obj = f"EDS 0x{GAINS_INDEX:04X}:{g.sub} {g.name}"
            if g.low is not None and value < g.low:
                return f"{what} is below {g.low:g}, the low limit of {obj}"
            if g.high is not None and value > g.high:
                return f"{what} is above {g.high:g}, the high limit of {obj}"
        if index in NON_NEGATIVE_GAINS.get(mode, ()) and value < 0:
            return f"{what} is negative: it would make the controller unstable"
        return None

    @staticmethod
    def brake_release_problems(modes: Mapping[int, ControlMode | int],
                               joints: Iterable[int]) -> list[str]:
        """A brake released on a joint whose controller gives no torque (IDLE) lets it
        fall: the problems of releasing ``joints`` started in ``modes``."""
        idle = [int(j) for j in joints if modes.get(j) == ControlMode.IDLE]
        if not idle:
            return []
        return [f"joint(s) {', '.join(map(str, idle))} run in idle mode (enabled, no "
                "torque): a released brake would let them fall; start them in position "
                "or impedance mode to release the brakes"]

    def check_brake_release(self, modes: Mapping[int, ControlMode | int],
                            joints: Iterable[int], what: str = "release_brakes") -> None:
        """Refuse a brake release of joints that would fall (:meth:`brake_release_problems`).

        :raises MotionRefused: before anything is sent.
        """
        problems = self.brake_release_problems(modes, joints)
        if problems:
            raise MotionRefused(what, problems, "nothing was sent")

    # -- checks (raise) ------------------------------------------------------------
    def check_move(self, start: Mapping[int, float], target: Mapping[int, float],
                   duration_s: float, what: str = "move",
                   factor: float = QUINTIC_PEAK_VELOCITY_FACTOR) -> None:
        """Refuse a move whose target or velocity profile is past a limit.

        :raises MotionRefused: every problem, before anything is sent.
        """
        problems = self.target_problems(target)
        problems += self.profile_problems(start, target, duration_s, factor)
        if problems:
            raise MotionRefused(what, problems, "nothing was moved")

    def check_targets(self, targets: Mapping[int, float], what: str = "move") -> None:
        """Refuse position targets past a limit.

        :raises MotionRefused: every problem, before anything is sent.
        """
        problems = self.target_problems(targets)
        if problems:
            raise MotionRefused(what, problems, "nothing was moved")

    def check_gains(self, motors: Iterable[tuple[int, ControlMode | int, Sequence[float]]],
                    what: str = "gains") -> None:
        """Refuse gains ``(joint, mode, gains)`` outside the EDS limits or the mode's
        meaning.

        :raises MotionRefused: every problem, before anything is sent.
        """
        problems = [p for j, mode, g in motors for p in self.gain_problems(j, mode, g)]
        if problems:
            raise MotionRefused(what, problems, "nothing was sent")

    def record_gain_problems(self, ids: npt.NDArray[Any], modes: npt.NDArray[Any],
                             gains: npt.NDArray[Any]) -> list[str]:
        """The gain problems of reference or start records (motor ids, control modes,
        an ``(n, 5)`` array of gains), vectorised: empty, in a few µs, when every gain
        is a finite number within its EDS limits and the mode's meaning
        (:meth:`gain_problem`)."""
        key = ids.tobytes() + modes.tobytes()
        bounds = self._gain_rows.get(key)
        if bounds is None:  # the same motors and modes message after message: once
            rows = np.asarray(ids, dtype=np.intp) & 0xFF
            mode_rows = np.asarray(modes, dtype=np.intp) & 0xFF
            low = np.where(self._nonneg[mode_rows], np.maximum(self._glo[rows], 0.0),
                           self._glo[rows])
            bounds = (low, self._ghi[rows])
            if len(self._gain_rows) < 64:
                self._gain_rows[key] = bounds
        low, high = bounds
        bad = ~((gains >= low) & (gains <= high)).all(axis=1)  # NaN fails both
        if not bad.any():
            return []
        return [p for k in np.flatnonzero(bad)
                for p in self.gain_problems(int(ids[k]) & 0xFF, _mode_or_int(int(modes[k])),
                                            gains[k])]

    def check_records(self, records: npt.NDArray[np.void], what: str = "feed_motors"
                      ) -> None:
        """Refuse ``MOTOR_REF_DTYPE`` records with a position past a joint limit, a
        velocity above its limit, or gains outside their limits (vectorised).

        :raises MotionRefused: every problem, before anything is sent.
        """
        ids = records["motor_id"]
        key = ids.tobytes()
        bounds = self._rows.get(key)
        if bounds is None:  # the same motors message after message: index once
            rows = np.asarray(ids, dtype=np.intp) & 0xFF
            bounds = (rows, self._lo[rows] - _WIRE_TOLERANCE, self._hi[rows] + _WIRE_TOLERANCE,
                      self._vmax[rows] + _WIRE_TOLERANCE, self._glo[rows], self._ghi[rows])
            if len(self._rows) < 64:
                self._rows[key] = bounds
        rows, lo, hi, vmax, glo, ghi = bounds
        pos = records["position_ref_rad"]
        vel = records["velocity_ref_rad_s"]
        gains = records["gains"]
        bad_pos = (pos < lo) | (pos > hi)
        bad_vel = np.abs(vel) > vmax
        modes = np.asarray(records["control_mode"])
        bad_gain = ((gains < glo) | (gains > ghi)
                    | ((gains < 0) & self._nonneg[modes & 0xFF])).any(axis=1)
        falls = (records["aux_op"] == _BRAKE_RELEASE) & (modes == _IDLE)
        if not (bad_pos.any() or bad_vel.any() or bad_gain.any() or falls.any()):
            return
        problems: list[str] = []
        for k in np.flatnonzero(bad_pos | bad_vel | bad_gain):
            j = int(rows[k])
            if bad_pos[k]:
                problems.append(self.target_problem(j, float(pos[k])) or "")
            if bad_vel[k]:
                problems.append(self.speed_problem(j, float(vel[k])) or "")
            if bad_gain[k]:
                problems += self.gain_problems(j, _mode_or_int(int(modes[k])), gains[k])
        if falls.any():
            problems += self.brake_release_problems(
                {int(j): ControlMode.IDLE for j in rows[falls]}, rows[falls].tolist())
        raise MotionRefused(what, [p for p in problems if p], "nothing was sent")

    def _urdf(self, lim: JointLimits) -> str:
        return f"{lim.name} in {self.source}" if self.source else lim.name


def _mode_or_int(value: int) -> ControlMode | int:
    try:
        return ControlMode(value)
    except ValueError:
        return value


_DEFAULTS: dict[Path, MotionLimits] = {}
