"""Gravity compensation's pure parts: the gain ramp and the per-period references.

Theory of operation
===================

The motors run in IMPEDANCE mode, whose law is
``tau = K*(q_ref - q) + D*(v_ref - v) + tau_ref``. Gravity compensation keeps the mode
and ramps the stiffness ``K`` and damping ``D`` (gains 1 and 2 of 5) smoothly to zero
while ``tau_ref`` carries the gravity torque of the controller's own model at the
measured joint positions: with zero gains that is pure torque control. The inner
torque-loop gains (tau_p, tau_f, tau_d, gains 3..5) are never ramped -- zeroing them
would switch the drive's torque loop off, not the impedance.

:class:`GainRamp` is the scale ``s`` (1 = the configured gains, 0 = pure torque) as a
function of time: a quintic smoothstep (continuous first and second derivative,
zero slope at both ends) or a cosine (zero slope at both ends). A ramp interrupted half
way (Ctrl-C during the ramp down) turns back from where it is, and every ramp lasts
``ramp_time_s * |change of s|`` so the rate never exceeds that of a full ramp.

:class:`GravityCompensation` sequences one run, driven by the caller's clock (no I/O,
no sleeping)::

    IDLE --start()--> RAMP_DOWN --(ramp done)--> COMPENSATING --(duration or stop())-->
    RAMP_UP --(ramp done)--> DONE            RAMP_DOWN --stop()--> RAMP_UP

Each :meth:`GravityCompensation.step` returns the references of one period: the
position reference is the pose latched when a ramp starts (so the impedance holds the
arm where it was while its gains change; during the ramp up, where the arm was when
compensation ended), the measured pose while compensating (the gains are zero then),
zero velocity, the gravity torques and the ramped gains. The first step in DONE is
flagged ``is_last`` (send it as LAST_REF, then engage the brakes and stop the motors).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum

from marmctl.apps.model import RobotModel
from marmctl.apps.usecase_config import GravityConfig

__all__ = [
    "RAMP_PROFILES",
    "GainRamp",
    "GravityCompensation",
    "GravityReferences",
    "Phase",
    "gravity_reference",
    "ramp_profile",
]

Gains = tuple[float, float, float, float, float]

#: The ramp shapes :class:`GainRamp` knows.
RAMP_PROFILES = ("quintic", "cosine")
#: Indices of the gains that are ramped: stiffness and damping.
_RAMPED = (0, 1)


def ramp_profile(u: float, profile: str = "quintic") -> float:
    """The normalised ramp ``0 -> 1`` at ``u`` in ``[0, 1]`` (clamped outside).

    ``quintic``: ``10u^3 - 15u^4 + 6u^5`` (zero first and second derivative at both
    ends); ``cosine``: ``(1 - cos(pi u)) / 2`` (zero first derivative at both ends).

    :raises ValueError: an unknown profile.
    """
    u = min(max(u, 0.0), 1.0)
    if profile == "quintic":
        return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))
    if profile == "cosine":
        return 0.5 * (1.0 - math.cos(math.pi * u))
    raise ValueError(f"unknown ramp profile {profile!r} (expected one of: "
                     f"{', '.join(RAMP_PROFILES)})")


class GainRamp:
    """A smooth scale of stiffness and damping between the start gains and zero.

    Starts settled at ``scale`` (default 1.0 = the start gains) at time 0.

    :param gains: the 5 start gains (impedance: stiffness, damping, tau_p, tau_f, tau_d).
    :param ramp_time_s: the time of a full ramp (scale 1 -> 0 or 0 -> 1), > 0.
    :param profile: ``"quintic"`` (default) or ``"cosine"``.
    :param scale: the initial scale, 0..1.
    :raises ValueError: not 5 finite gains, a non-positive ramp time, an unknown
        profile or a scale outside 0..1.
    """

    def __init__(self, gains: Sequence[float], ramp_time_s: float, *,
                 profile: str = "quintic", scale: float = 1.0) -> None:
        values = tuple(float(g) for g in gains)
        if len(values) != 5 or not all(math.isfinite(g) for g in values):
            raise ValueError(f"gains must be 5 finite numbers, got {tuple(gains)!r}")
        if not (math.isfinite(ramp_time_s) and ramp_time_s > 0):
            raise ValueError(f"ramp_time_s must be a finite number > 0, got {ramp_time_s!r}")
        ramp_profile(0.0, profile)
        if not 0.0 <= scale <= 1.0:
            raise ValueError(f"scale must be within 0..1, got {scale!r}")
        self.start_gains: Gains = (values[0], values[1], values[2], values[3], values[4])
        self.ramp_time_s = float(ramp_time_s)
        self.profile = profile
        self._from = float(scale)
        self._to = float(scale)
        self._t0 = 0.0
        self._duration = 0.0

    @property
    def target(self) -> float:
        """The scale the current (or last) ramp goes to."""
        return self._to

    @property
    def ends_at_s(self) -> float:
        """When the current (or last) ramp ends."""
        return self._t0 + self._duration

    def ramp_to(self, target: float, now: float) -> None:
        """Ramp from the scale at ``now`` to ``target``, in ``ramp_time_s * |change|``.

        :raises ValueError: ``target`` outside 0..1 or ``now`` not finite.
        """
        if not 0.0 <= target <= 1.0:
            raise ValueError(f"target scale must be within 0..1, got {target!r}")
        if not math.isfinite(now):
            raise ValueError(f"now must be finite, got {now!r}")
        current = self.scale(now)
        self._from, self._to, self._t0 = current, float(target), float(now)
        self._duration = self.ramp_time_s * abs(self._to - current)

    def ramp_down(self, now: float) -> None:
        """Ramp stiffness and damping to zero from ``now``.

        :raises ValueError: ``now`` is not finite.
        """
        self.ramp_to(0.0, now)

    def ramp_up(self, now: float) -> None:
        """Ramp stiffness and damping back to the start gains from ``now``.

        :raises ValueError: ``now`` is not finite.
        """
        self.ramp_to(1.0, now)

    def scale(self, now: float) -> float:
        """The scale (0..1) of stiffness and damping at ``now``."""
        if self._duration <= 0.0 or now >= self._t0 + self._duration:
            return self._to
        if now <= self._t0:
            return self._from
        u = (now - self._t0) / self._duration
        return self._from + (self._to - self._from) * ramp_profile(u, self.profile)

    def settled(self, now: float) -> bool:
        """Whether the current ramp has ended at ``now``."""
        return now >= self._t0 + self._duration

    def gains(self, now: float) -> Gains:
        """The 5 gains at ``now``: stiffness and damping scaled, the others unchanged."""
        s = self.scale(now)
        g = list(self.start_gains)
        for i in _RAMPED:
            g[i] *= s
        return (g[0], g[1], g[2], g[3], g[4])


def gravity_reference(model: RobotModel, measured_positions: Mapping[int, float],
                      joints: Sequence[int] | None = None) -> dict[int, float]:
    """The torque references of one period: the model's gravity at the measured pose.

    :param model: the controller's model (its URDF, not the simulator's).
    :param measured_positions: link positions (rad) of every joint of the model.
    :param joints: the compensated joints (default: all of the model's).
    :returns: ``{drive id: torque (Nm)}`` for ``joints``.
    :raises KeyError: a measured position is missing, or a joint is not in the model.
    :raises ValueError: a position is not finite.
    """
    torques = model.gravity_torques(measured_positions)
    ids = model.joint_ids if joints is None else joints
    return {jid: float(torques[model.index(jid)]) for jid in ids}


class Phase(Enum):
    """The phases of one gravity-compensation run."""

    IDLE = "idle"
    RAMP_DOWN = "ramp_down"
    COMPENSATING = "compensating"
    RAMP_UP = "ramp_up"
    DONE = "done"


@dataclass(frozen=True)
class GravityReferences:
    """The impedance references of one period, per compensated joint.

    :ivar positions: position references (rad): the held pose during the ramps, the
        measured pose while compensating.
    :ivar torques: the gravity torques (Nm), the torque feed-forward.
    :ivar gains: the 5 gains of every compensated joint this period.
    :ivar is_last: the first reference after the ramp up: send it as LAST_REF.
    """

    phase: Phase
    positions: Mapping[int, float]
    torques: Mapping[int, float]
    gains: Gains
    is_last: bool

    @property
    def velocities(self) -> dict[int, float]:
        """Velocity references: zero (the damping brakes any motion)."""
        return dict.fromkeys(self.positions, 0.0)


class GravityCompensation:
    """One gravity-compensation run, as a function of the caller's clock.

    :param model: the controller's model.
    :param gains: the impedance gains the motors start with (and return to).
    :param ramp_time_s: the time of each gain ramp.
    :param duration_s: time at zero gains before ramping back; ``None`` = until
        :meth:`stop`.
    :param joints: the compensated joints (default all of the model's).
    :param profile: the ramp shape (``"quintic"`` or ``"cosine"``).
    :raises ValueError: bad gains, ramp time, duration or profile.
    :raises KeyError: a joint is not in the model.
    """

    def __init__(self, model: RobotModel, gains: Sequence[float], ramp_time_s: float,
                 duration_s: float | None = None, joints: Sequence[int] | None = None,
                 *, profile: str = "quintic") -> None:
        if duration_s is not None and not (math.isfinite(duration_s) and duration_s >= 0):
            raise ValueError(f"duration_s must be a finite number >= 0 or None, "
                             f"got {duration_s!r}")
        self.model = model
        self.joints: tuple[int, ...] = tuple(model.joint_ids if joints is None else joints)
        for jid in self.joints:
            model.index(jid)
        self.ramp = GainRamp(gains, ramp_time_s, profile=profile)
        self.duration_s = duration_s
        self.phase = Phase.IDLE
        self._hold: dict[int, float] = {}
        self._compensating_since = math.inf
        self._last_sent = False

    @classmethod
    def from_config(cls, config: GravityConfig, model: RobotModel) -> GravityCompensation:
        """From a loaded :class:`~marmctl.apps.usecase_config.GravityConfig`.

        :raises ValueError: bad gains, ramp time or duration.
        :raises KeyError: a configured joint is not in the model.
        """
        return cls(model, config.gains, config.ramp_time_s, config.duration_s,
                   config.joints)

    def gravity_reference(self, measured_positions: Mapping[int, float]) -> dict[int, float]:
        """The gravity torques of the compensated joints at the measured pose.

        :raises KeyError: a measured position is missing.
        :raises ValueError: a position is not finite.
        """
        return gravity_reference(self.model, measured_positions, self.joints)

    def _latch(self, measured_positions: Mapping[int, float]) -> None:
        missing = [j for j in self.joints if j not in measured_positions]
        if missing:
            raise KeyError(f"no measured position for joint(s) {missing}")
        self._hold = {j: float(measured_positions[j]) for j in self.joints}

    def start(self, now: float, measured_positions: Mapping[int, float]) -> None:
        """Hold the measured pose and start ramping the gains down.

        Call it once the brakes are released (the impedance holds the arm meanwhile).

        :raises RuntimeError: not in IDLE.
        :raises KeyError: a measured position is missing.
        """
        if self.phase is not Phase.IDLE:
            raise RuntimeError(f"start() in phase {self.phase.name}: only from IDLE")
        self._latch(measured_positions)
        self.ramp.ramp_down(now)
        self.phase = Phase.RAMP_DOWN

    def stop(self, now: float, measured_positions: Mapping[int, float]) -> None:
        """End compensation (Ctrl-C): hold the measured pose and ramp the gains back.

        A no-op in RAMP_UP or DONE (a second Ctrl-C changes nothing).

        :raises RuntimeError: in IDLE (nothing was started).
        :raises KeyError: a measured position is missing.
        """
        if self.phase is Phase.IDLE:
            raise RuntimeError("stop() before start()")
        if self.phase in (Phase.RAMP_UP, Phase.DONE):
            return
        self._latch(measured_positions)
        self.ramp.ramp_up(now)
        self.phase = Phase.RAMP_UP

    def step(self, now: float, measured_positions: Mapping[int, float]) -> GravityReferences:
        """The references of the period at ``now`` (advances the phase first).

        :raises RuntimeError: before :meth:`start`.
        :raises KeyError: a measured position is missing.
        :raises ValueError: a position is not finite.
        """
        if self.phase is Phase.IDLE:
            raise RuntimeError("step() before start()")
        if self.phase is Phase.RAMP_DOWN and self.ramp.settled(now):
            self.phase = Phase.COMPENSATING
            self._compensating_since = self.ramp.ends_at_s
        if (self.phase is Phase.COMPENSATING and self.duration_s is not None
                and now >= self._compensating_since + self.duration_s):
            self.stop(now, measured_positions)
        if self.phase is Phase.RAMP_UP and self.ramp.settled(now):
            self.phase = Phase.DONE
        torques = self.gravity_reference(measured_positions)
        if self.phase is Phase.COMPENSATING:
            positions = {j: float(measured_positions[j]) for j in self.joints}
        else:
            positions = dict(self._hold)
        is_last = self.phase is Phase.DONE and not self._last_sent
        self._last_sent = self._last_sent or is_last
        return GravityReferences(self.phase, positions, torques, self.ramp.gains(now),
                                 is_last)

    @property
    def finished(self) -> bool:
        """Whether the run is DONE (gains back, last reference produced)."""
        return self.phase is Phase.DONE
