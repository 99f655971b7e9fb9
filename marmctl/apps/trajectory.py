"""The joint-space trajectory generator's pure parts: profiles, the plan, tracking stats.

No I/O and no clock: callers pass the time. Joint-space vectors are numpy arrays in the
plan's :attr:`TrajectoryPlan.joint_ids` order.

* :func:`quintic` -- the minimum-jerk (quintic) move ``q0 -> q1`` in ``duration_s``
  with zero velocity and acceleration at both ends, vectorised over joints:
  ``s(u) = 10u^3 - 15u^4 + 6u^5``. Consecutive segments therefore join with continuous
  position, velocity (zero) and acceleration (zero).
* :class:`TrajectoryPlan` -- from a :class:`~marmctl.apps.usecase_config.TrajectoryConfig`
  and the measured start positions: ``start -> homing`` in ``homing_time_s``, then
  ``repeat_trj`` times ``homing -> trajectory -> homing`` (each way in
  ``trajectory_time_s``). Iterating it yields one :class:`TrajectorySample` per period,
  ``t = period, 2*period, ...``, the last one exactly at the end (the final pose, zero
  velocity) and flagged ``is_last``: stream the others as MULTI_REF, the last as
  LAST_REF.
* :class:`TrackingStats` -- per joint max and RMS of ``reference - measured``.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import numpy.typing as npt

from marmctl.motion_limits import QUINTIC_PEAK_VELOCITY_FACTOR

if TYPE_CHECKING:
    from marmctl.apps.usecase_config import TrajectoryConfig
    from marmctl.motion_limits import JointLimits

__all__ = [
    "QUINTIC_PEAK_VELOCITY_FACTOR",
    "Segment",
    "TrackingStats",
    "TrajectoryPlan",
    "TrajectorySample",
    "VelocityViolation",
    "quintic",
]

FloatArray = npt.NDArray[np.float64]


def quintic(q0: npt.ArrayLike, q1: npt.ArrayLike, duration_s: float,
            t: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Position, velocity and acceleration of the minimum-jerk move at time ``t``.

    ``q(t) = q0 + (q1 - q0) * s(t / T)`` with ``s(u) = 10u^3 - 15u^4 + 6u^5``: velocity
    and acceleration are zero at ``t = 0`` and ``t = T``. Before 0 the move rests at
    ``q0``, after ``T`` at ``q1``.

    :param q0: start position(s), scalar or one per joint.
    :param q1: end position(s), same shape as ``q0``.
    :param duration_s: ``T``, > 0.
    :param t: time since the start of the move (s).
    :returns: ``(q, qd, qdd)`` arrays of the shape of ``q0``.
    :raises ValueError: ``duration_s`` is not a finite number > 0, ``t`` is not
        finite, or ``q0`` and ``q1`` differ in shape.
    """
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s must be a finite number > 0, got {duration_s!r}")
    if not math.isfinite(t):
        raise ValueError(f"t must be finite, got {t!r}")
    a = np.asarray(q0, dtype=float)
    b = np.asarray(q1, dtype=float)
    if a.shape != b.shape:
        raise ValueError(f"q0 and q1 differ in shape: {a.shape} != {b.shape}")
    u = min(max(t / duration_s, 0.0), 1.0)
    s = u * u * u * (10.0 + u * (-15.0 + 6.0 * u))
    ds = u * u * (30.0 + u * (-60.0 + 30.0 * u)) / duration_s
    dds = u * (60.0 + u * (-180.0 + 120.0 * u)) / (duration_s * duration_s)
    delta = b - a
    # exactly q0 / q1 at the ends (a + (b - a) * 1 may differ from b in the last bit)
    q = a.copy() if u <= 0.0 else b.copy() if u >= 1.0 else a + delta * s
    return q, delta * ds, delta * dds


@dataclass(frozen=True)
class Segment:
    """One quintic move of a plan.

    :ivar kind: ``"homing"`` (start -> homing), ``"trajectory"`` (homing ->
        trajectory) or ``"return"`` (trajectory -> homing).
    :ivar repetition: 0 for the homing move, 1..repeat_trj for the round trips.
    """

    kind: str
    repetition: int
    start_s: float
    duration_s: float
    q0: FloatArray = field(repr=False)
    q1: FloatArray = field(repr=False)

    @property
    def end_s(self) -> float:
        """When the segment ends (plan time, s)."""
        return self.start_s + self.duration_s

    @property
    def peak_velocity_rad_s(self) -> FloatArray:
        """Per joint peak speed of this segment (reached half way)."""
        return QUINTIC_PEAK_VELOCITY_FACTOR * np.abs(self.q1 - self.q0) / self.duration_s


class TrajectorySample(NamedTuple):
    """One reference of the stream: unpacks as ``t, positions, velocities, is_last``."""

    t_s: float
    positions: FloatArray
    velocities: FloatArray
    is_last: bool


class VelocityViolation(NamedTuple):
    """A segment whose peak speed exceeds a joint's URDF velocity limit."""

    joint_id: int
    segment: int
    kind: str
    peak_rad_s: float
    limit_rad_s: float


class TrajectoryPlan:
    """A sequence of quintic segments sampled at a fixed period.

    Build it with :meth:`from_config` (or directly from segments for tests).

    :param joint_ids: the drive ids, in the order of every vector.
    :param segments: consecutive segments (each starts where the previous ended).
    :param period_s: the streaming period.
    :raises ValueError: no segments, a non-positive period, vectors of the wrong
        length, or segments that do not follow each other in time.
    """

    def __init__(self, joint_ids: Sequence[int], segments: Sequence[Segment],
                 period_s: float) -> None:
        if not segments:
            raise ValueError("a plan needs at least one segment")
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s must be a finite number > 0, got {period_s!r}")
        self.joint_ids: tuple[int, ...] = tuple(int(j) for j in joint_ids)
        n = len(self.joint_ids)
        clock = 0.0
        for i, seg in enumerate(segments):
            if seg.q0.shape != (n,) or seg.q1.shape != (n,):
                raise ValueError(f"segment {i}: expected {n} joint values")
            if not math.isclose(seg.start_s, clock, rel_tol=0.0, abs_tol=1e-9):
                raise ValueError(f"segment {i} starts at {seg.start_s} s, expected {clock} s")
            clock = seg.end_s
        self.segments: tuple[Segment, ...] = tuple(segments)
        self.period_s = float(period_s)
        self._starts = [seg.start_s for seg in self.segments]

    @classmethod
    def from_config(cls, config: TrajectoryConfig,
                    start_positions: Mapping[int, float] | npt.ArrayLike) -> TrajectoryPlan:
        """The plan of a trajectory configuration from the measured start positions.

        :param config: the loaded configuration (its joints, poses, times, period).
        :param start_positions: measured link positions, by drive id (every configured
            joint must be there; others are ignored) or a vector in
            ``config.joint_ids`` order.
        :raises KeyError: a configured joint has no start position.
        :raises ValueError: a start vector of the wrong length or with non-finite values.
        """
        ids = config.joint_ids
        start = _vector(start_positions, ids)
        homing = np.array([config.homing_position[j] for j in ids], dtype=float)
        target = np.array([config.trajectory[j] for j in ids], dtype=float)
        segments = [Segment("homing", 0, 0.0, config.homing_time_s, start, homing)]
        clock = config.homing_time_s
        for rep in range(1, config.repeat_trj + 1):
            segments.append(Segment("trajectory", rep, clock, config.trajectory_time_s,
                                    homing, target))
            clock += config.trajectory_time_s
            segments.append(Segment("return", rep, clock, config.trajectory_time_s,
                                    target, homing))
            clock += config.trajectory_time_s
        return cls(ids, segments, config.period_s)

    # ------------------------------------------------------------------ queries
    @property
    def duration_s(self) -> float:
        """Total duration of the plan (s)."""
        return self.segments[-1].end_s

    @property
    def n_samples(self) -> int:
        """How many samples iterating the plan yields (the last one is LAST_REF)."""
        return max(1, math.ceil(self.duration_s / self.period_s - 1e-9))

    def segment_at(self, t: float) -> int:
        """Index of the segment active at plan time ``t`` (clamped to the plan)."""
        i = bisect.bisect_right(self._starts, t) - 1
        return min(max(i, 0), len(self.segments) - 1)

    def state(self, t: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Reference position, velocity and acceleration at plan time ``t``.

        Before 0 the plan rests at the start, after the end at the final pose.

        :raises ValueError: ``t`` is not finite.
        """
        seg = self.segments[self.segment_at(t)]
        # at or past the segment's end exactly its end pose ((start + T) - start != T)
        local = seg.duration_s if t >= seg.end_s else t - seg.start_s
        return quintic(seg.q0, seg.q1, seg.duration_s, local)

    def sample(self, t: float) -> TrajectorySample:
        """The reference at plan time ``t``; ``is_last`` once ``t`` reaches the end.

        :raises ValueError: ``t`` is not finite.
        """
        q, qd, _ = self.state(t)
        return TrajectorySample(float(t), q, qd, t >= self.duration_s - 1e-12)

    def __iter__(self) -> Iterator[TrajectorySample]:
        """One sample per period from ``t = period``; the last at exactly the end."""
        n = self.n_samples
        for k in range(1, n + 1):
            if k == n:
                q, qd, _ = self.state(self.duration_s)
                yield TrajectorySample(self.duration_s, q, qd, True)
            else:
                q, qd, _ = self.state(k * self.period_s)
                yield TrajectorySample(k * self.period_s, q, qd, False)

    def __len__(self) -> int:
        return self.n_samples

    def as_mapping(self, values: npt.ArrayLike) -> dict[int, float]:
        """A vector in :attr:`joint_ids` order as ``{drive id: value}``.

        :raises ValueError: the vector has the wrong length.
        """
        arr = np.asarray(values, dtype=float).reshape(-1)
        if arr.shape != (len(self.joint_ids),):
            raise ValueError(f"expected {len(self.joint_ids)} values, got {arr.shape}")
        return {j: float(v) for j, v in zip(self.joint_ids, arr, strict=True)}

    def velocity_limit_violations(
        self, limits: Mapping[int, JointLimits]
    ) -> list[VelocityViolation]:
        """Segments whose peak speed exceeds a joint's velocity limit (check before moving).

        Joints without an entry in ``limits`` are not checked.
        """
        out: list[VelocityViolation] = []
        for i, seg in enumerate(self.segments):
            peaks = seg.peak_velocity_rad_s
            for k, jid in enumerate(self.joint_ids):
                lim = limits.get(jid)
                if lim is not None and peaks[k] > lim.velocity_rad_s:
                    out.append(VelocityViolation(jid, i, seg.kind, float(peaks[k]),
                                                 lim.velocity_rad_s))
        return out


class TrackingStats:
    """Accumulates the tracking error ``reference - measured`` per joint.

    :param joint_ids: the drive ids, in the order of vectors passed to :meth:`add`.
    """

    def __init__(self, joint_ids: Sequence[int]) -> None:
        self.joint_ids: tuple[int, ...] = tuple(int(j) for j in joint_ids)
        n = len(self.joint_ids)
        self.samples = 0
        self._max = np.zeros(n)
        self._sum_sq = np.zeros(n)

    def add(self, reference: Mapping[int, float] | npt.ArrayLike,
            measured: Mapping[int, float] | npt.ArrayLike) -> FloatArray:
        """Add one sample; returns its error vector.

        :raises KeyError: a mapping lacks one of the joints.
        :raises ValueError: a vector has the wrong length or non-finite values.
        """
        error = _vector(reference, self.joint_ids) - _vector(measured, self.joint_ids)
        np.maximum(self._max, np.abs(error), out=self._max)
        self._sum_sq += error * error
        self.samples += 1
        return error

    @property
    def max_abs_error_rad(self) -> FloatArray:
        """Per joint maximum of ``|reference - measured|`` (0 before any sample)."""
        return self._max.copy()

    @property
    def rms_error_rad(self) -> FloatArray:
        """Per joint RMS of ``reference - measured`` (0 before any sample)."""
        if self.samples == 0:
            return np.zeros_like(self._sum_sq)
        return np.sqrt(self._sum_sq / self.samples)

    def summary(self) -> dict[str, Any]:
        """Plain (JSON-ready) dict: sample count, overall and per joint max / RMS (rad).

        ``{"samples": n, "max_abs_error_rad": x, "rms_error_rad": y,
        "joints": {id: {"max_abs_error_rad": ..., "rms_error_rad": ...}}}``; the overall
        RMS is over all joints and samples.
        """
        rms = self.rms_error_rad
        overall_rms = float(np.sqrt(np.mean(rms * rms))) if rms.size else 0.0
        return {
            "samples": self.samples,
            "max_abs_error_rad": float(self._max.max()) if self._max.size else 0.0,
            "rms_error_rad": overall_rms,
            "joints": {
                jid: {"max_abs_error_rad": float(self._max[i]),
                      "rms_error_rad": float(rms[i])}
                for i, jid in enumerate(self.joint_ids)
            },
        }


def _vector(values: Mapping[int, float] | npt.ArrayLike,
            joint_ids: Sequence[int]) -> FloatArray:
    """A vector in ``joint_ids`` order from a mapping by id or an ordered sequence.

    :raises KeyError: a mapping lacks one of the joints.
    :raises ValueError: a sequence has the wrong length or a value is not finite.
    """
    if isinstance(values, Mapping):
        missing = [j for j in joint_ids if j not in values]
        if missing:
            raise KeyError(f"no value for joint(s) {missing}")
        out = np.array([float(values[j]) for j in joint_ids], dtype=float)
    else:
        out = np.array(values, dtype=float).reshape(-1)
        if out.shape != (len(joint_ids),):
            raise ValueError(f"expected {len(joint_ids)} joint values, got shape "
                             f"{np.shape(values)}")
    if not np.all(np.isfinite(out)):
        raise ValueError("joint values must be finite")
    return out
