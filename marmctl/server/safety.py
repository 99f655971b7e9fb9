"""The server's two communication safety checks of the paper (section 3, figure 7).

Theory of operation. Both monitors are fed the arrival time of every streamed reference
message (``now`` in seconds from a monotonic clock, passed in by the caller: no clock is
read here) and polled once per cycle.

* :class:`ReferenceRateMonitor` keeps a rolling mean of the reference inter-arrival time
  over a window (default 100 samples, as boost's ``rolling_mean`` in the original). Once
  the window is full, a mean period outside the allowed band — 2.0 ms to 4.44 ms, i.e.
  225 Hz to 500 Hz — is a trip (with a slack: 2 % at the slow edge, at the fast edge
  the lag a client's ``Rate`` may catch up, 4.5 periods over the window: 1.91 ms at
  100). Before the window is full nothing is judged: a handful of samples says nothing
  about a rate. The rolling mean telescopes to the window's span
  over its sample count, ``(t[N] - t[0]) / N``: only its two end arrivals count, so one
  reference that arrived late by ``d`` (a client hiccup its ``Rate`` then catches up)
  moves the mean by ``d / N`` while it sits at the window's start, e.g. 2.0 -> 1.92 ms
  for 8 ms. At the band's edge that is a false trip. So a mean outside the band is
  confirmed by the least-squares period of the same window (the slope of arrival time
  over sample number, through all ``N + 1`` arrivals): one late arrival moves it by at
  most ``~6 d / N**2``, a steady rate gives both the same figure. A trip needs both
  outside the band: never more trips than the paper's own rolling mean.
* :class:`CommBreakWatchdog` trips when the time since the last reference exceeds the
  client's period by more than a threshold (default 10 ms).
* :class:`CommBreakLadder` is what the server runs: the watchdog's detection followed by
  a configurable recovery ladder (:class:`CommBreakPolicy`). With ``t0`` the arrival of
  the last reference, ``P`` the period and ``T`` the threshold:

  ====================  ==========================================  ====================
  stage                 entered at                                  the drives
  ====================  ==========================================  ====================
  ``HOLD``              ``t0 + P + T`` (the break is detected)      keep the last
                                                                    reference
  ``CONTROLLED_STOP``   ``t0 + P + T + N·P`` (``hold_periods`` N)   brought to rest at
                                                                    the measured position
  ``BRAKES``            the controlled stop's start + its duration  brakes engaged, idle
  ====================  ==========================================  ====================

  A reference that arrives during ``HOLD`` ends the break: the gap is *absorbed*
  (:class:`GapAbsorbed`, counted by the caller) and nothing trips. Once the controlled
  stop has begun the motion is over: references are ignored here (the caller refuses
  them) and only the brakes follow. A stage of length zero is skipped, so the default
  policy (no hold, no controlled stop) is exactly the paper's: brakes and idle at
  ``t0 + P + T``. :meth:`CommBreakLadder.poll` is called once per cycle; when it runs
  late it enters every stage that is due at once (a hold that elapsed while nobody
  looked is not served again), and a controlled stop always gets its full duration from
  the moment it really started. The times each stage was entered are kept
  (:class:`LadderTimings`) for the safety event.

A trip is reported once (the caller runs the recovery: brakes, idle, Motors Stopped) and
the monitors are re-armed by :meth:`reset` when motors are started again.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
import numpy.typing as npt

from marmctl.protocol.messages import RATE_BAND_TOLERANCE

MIN_PERIOD_S = 1.0 / 500.0  # 2.0 ms: the fastest allowed reference rate
MAX_PERIOD_S = 1.0 / 225.0  # 4.44 ms: the slowest allowed reference rate
DEFAULT_WINDOW = 100
DEFAULT_COMM_BREAK_THRESHOLD_S = 0.010
# A mean sitting exactly on the band's edge must not trip from float noise or from the
# scheduling quantum of a loop that aims at 500 Hz: allow this relative slack.
BAND_TOLERANCE = RATE_BAND_TOLERANCE
#: At the fast edge, the lag a client loop may catch up: marmctl.client.Rate never lets
#: the work after a call start more than 4 periods behind its deadline, so a window of
#: N references spans at least N - 4 periods; half a period more for the path's jitter.
#: The fast edge allows this many periods over the window (4.5 % at 100), at least
#: BAND_TOLERANCE.
CATCH_UP_PERIODS = 4.5


@dataclass(frozen=True)
class RateTrip:
    """The rolling mean left the allowed band (confirmed by the window's fitted period)."""

    mean_period_s: float
    window: int
    min_period_s: float
    max_period_s: float
    #: the least-squares period of the same window (NaN: not computed)
    fitted_period_s: float = math.nan

    def describe(self) -> str:
        """One line for logs and safety events."""
        fitted = "" if math.isnan(self.fitted_period_s) else \
            f" (least-squares fit {self.fitted_period_s * 1e3:.3f} ms)"
        return (
            f"reference rate out of band: rolling mean period {self.mean_period_s * 1e3:.3f} ms "
            f"over {self.window} samples{fitted}, allowed {self.min_period_s * 1e3:.2f}–"
            f"{self.max_period_s * 1e3:.2f} ms"
        )


def _fit_weights(window: int) -> npt.NDArray[np.float64]:
    """Weights that turn ``window + 1`` arrival times into their least-squares slope."""
    k = np.arange(window + 1, dtype=np.float64) - window / 2.0
    return k / float(np.dot(k, k))


@dataclass(frozen=True)
class CommBreakTrip:
    """No reference for longer than the period plus the threshold."""

    silence_s: float
    period_s: float
    threshold_s: float

    def describe(self) -> str:
        """One line for logs and safety events."""
        return (
            f"communication break: no reference for {self.silence_s * 1e3:.1f} ms "
            f"(period {self.period_s * 1e3:.2f} ms + threshold {self.threshold_s * 1e3:.1f} ms)"
        )


class ReferenceRateMonitor:
    """Rolling mean of the reference inter-arrival time over a fixed window."""

    def __init__(
        self,
        window: int = DEFAULT_WINDOW,
        min_period_s: float = MIN_PERIOD_S,
        max_period_s: float = MAX_PERIOD_S,
        tolerance: float = BAND_TOLERANCE,
        catch_up_periods: float = CATCH_UP_PERIODS,
    ) -> None:
        if window < 2:
            raise ValueError(f"rolling window must be at least 2 samples, got {window}")
        if not 0 < min_period_s < max_period_s:
            raise ValueError(f"bad period band {min_period_s}..{max_period_s} s")
        self.window = window
        self.min_period_s = min_period_s
        self.max_period_s = max_period_s
        self._low = min_period_s * (1.0 - max(tolerance, catch_up_periods / window))
        self._high = max_period_s * (1.0 + tolerance)
        self._intervals: deque[float] = deque(maxlen=window)
        self._arrivals: deque[float] = deque(maxlen=window + 1)
        self._fit = _fit_weights(window)
        self._sum = 0.0
        self._last_arrival: float | None = None

    def reset(self) -> None:
        """Forget all samples (a new motion session starts)."""
        self._intervals.clear()
        self._arrivals.clear()
        self._sum = 0.0
        self._last_arrival = None

    @property
    def samples(self) -> int:
        """Inter-arrival intervals currently in the window."""
        return len(self._intervals)

    @property
    def mean_period_s(self) -> float | None:
        """The rolling mean period, or None before the first interval."""
        n = len(self._intervals)
        return self._sum / n if n else None

    @property
    def window_full(self) -> bool:
        """Whether the window holds enough samples to be judged."""
        return len(self._intervals) == self.window

    def fitted_period_s(self) -> float | None:
        """The least-squares period of the window's arrivals (None: not full)."""
        arrivals = self._arrivals
        if len(arrivals) <= self.window:
            return None
        t = np.fromiter(arrivals, dtype=np.float64, count=self.window + 1)
        return float(np.dot(t - t[0], self._fit))

    def _out_of_band(self, period_s: float) -> bool:
        return period_s < self._low or period_s > self._high

    def on_reference(self, now: float) -> RateTrip | None:
        """Record a reference arrival; return a trip when the full window is out of band."""
        last, self._last_arrival = self._last_arrival, now
        self._arrivals.append(now)
        if last is None:
            return None
        interval = now - last
        if len(self._intervals) == self.window:
            self._sum -= self._intervals[0]
        self._intervals.append(interval)
        self._sum += interval
        if len(self._intervals) < self.window:
            return None
        # Re-sum now and then would cure drift; the window is short enough that the
        # running sum's error stays far below a microsecond over hours.
        mean = self._sum / self.window
        if not self._out_of_band(mean):
            return None
        # rare: the fit runs only when the paper's mean is already out of band
        fitted = self.fitted_period_s()
        if fitted is not None and not self._out_of_band(fitted):
            return None  # the window's end samples' jitter, not its rate
        return RateTrip(mean, self.window, self.min_period_s, self.max_period_s,
                        math.nan if fitted is None else fitted)


class CommBreakWatchdog:
    """Trips when references stop for longer than period + threshold."""

    def __init__(self, period_s: float, threshold_s: float = DEFAULT_COMM_BREAK_THRESHOLD_S):
        if period_s <= 0 or threshold_s <= 0:
            raise ValueError("period and threshold must be positive")
        self.period_s = period_s
        self.threshold_s = threshold_s
        self._last_reference: float | None = None

    def arm(self, now: float) -> None:
        """Start watching from ``now`` (the first reference of a motion)."""
        self._last_reference = now

    def disarm(self) -> None:
        """Stop watching (no motion in progress)."""
        self._last_reference = None

    @property
    def armed(self) -> bool:
        """Whether references are expected."""
        return self._last_reference is not None

    def on_reference(self, now: float) -> None:
        """Record a reference arrival."""
        self._last_reference = now

    def deadline(self) -> float | None:
        """When the watchdog trips if no reference arrives before, or None if disarmed."""
        if self._last_reference is None:
            return None
        return self._last_reference + self.period_s + self.threshold_s

    def poll(self, now: float) -> CommBreakTrip | None:
        """Check the silence; return a trip (and disarm) when it exceeds the limit."""
        if self._last_reference is None:
            return None
        silence = now - self._last_reference
        if silence > self.period_s + self.threshold_s:
            self._last_reference = None
            return CommBreakTrip(silence, self.period_s, self.threshold_s)
        return None


# --- the comm-break ladder ---------------------------------------------------------------


@dataclass(frozen=True)
class CommBreakPolicy:
    """How the server recovers from a communication break (the ladder's configuration).

    The default is the paper's recovery: brakes engaged and drives idle as soon as the
    silence exceeds the period plus ``threshold_s``.

    :param threshold_s: a break is a silence longer than the period plus this.
    :param hold_periods: after the detection, hold the last reference for up to this many
        periods; references resuming within the hold absorb the gap (0: no hold).
    :param controlled_stop_s: then bring the drives to rest at their measured position
        over this long before the brakes (0: no controlled stop).
    :raises ValueError: a threshold that is not > 0, a negative or non-integer hold, a
        negative or non-finite controlled stop.
    """

    threshold_s: float = DEFAULT_COMM_BREAK_THRESHOLD_S
    hold_periods: int = 0
    controlled_stop_s: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.threshold_s) and self.threshold_s > 0):
            raise ValueError(f"comm-break threshold must be > 0 s, got {self.threshold_s!r}")
        if isinstance(self.hold_periods, bool) or not isinstance(self.hold_periods, int) \
                or self.hold_periods < 0:
            raise ValueError(f"hold_periods must be an integer >= 0, got "
                             f"{self.hold_periods!r}")
        if not (math.isfinite(self.controlled_stop_s) and self.controlled_stop_s >= 0):
            raise ValueError(f"controlled_stop_s must be a finite time >= 0 s, got "
                             f"{self.controlled_stop_s!r}")

    @property
    def is_paper(self) -> bool:
        """No hold and no controlled stop: brakes and idle at the threshold."""
        return self.hold_periods == 0 and self.controlled_stop_s == 0

    def describe(self, period_s: float) -> str:
        """One line: the stages and their thresholds at ``period_s``."""
        detect = (period_s + self.threshold_s) * 1e3
        if self.is_paper:
            return f"brakes + idle at {detect:.1f} ms of silence"
        parts = [f"detect at {detect:.1f} ms"]
        if self.hold_periods:
            parts.append(f"hold {self.hold_periods} periods "
                         f"({self.hold_periods * period_s * 1e3:.1f} ms)")
        if self.controlled_stop_s:
            parts.append(f"controlled stop {self.controlled_stop_s * 1e3:.1f} ms")
        parts.append("brakes + idle")
        return " -> ".join(parts)


class LadderStage(IntEnum):
    """Where the comm-break ladder is."""

    DISARMED = 0  #: no motion: nothing expected
    STREAMING = 1  #: references are expected every period
    HOLD = 2  #: break detected: the drives hold the last reference
    CONTROLLED_STOP = 3  #: the drives are brought to rest at the measured position
    BRAKES = 4  #: brakes engaged, drives idle (entered once, then DISARMED)


@dataclass(frozen=True)
class StageEntered:
    """:meth:`CommBreakLadder.poll` entered ``stage`` at ``at_s`` (it was due at
    ``due_s``); ``silence_s`` is the time since the last reference then."""

    stage: LadderStage
    at_s: float
    due_s: float
    silence_s: float


@dataclass(frozen=True)
class GapAbsorbed:
    """References resumed during the hold: no trip. ``gap_s`` is the silence that ended,
    ``held_s`` how long the hold had lasted."""

    gap_s: float
    held_s: float


@dataclass
class LadderTimings:
    """When each stage of one break was entered (seconds on the caller's clock; None: the
    stage was skipped or not reached)."""

    last_reference_s: float
    detected_s: float | None = None
    hold_end_s: float | None = None  #: the controlled stop (or the brakes) began
    brakes_s: float | None = None

    def figures(self) -> dict[str, float]:
        """The timings relative to the last reference, for the safety event (s)."""
        out: dict[str, float] = {}
        t0 = self.last_reference_s
        for key, value in (("detected_after_s", self.detected_s),
                           ("hold_end_after_s", self.hold_end_s),
                           ("brakes_after_s", self.brakes_s)):
            if value is not None:
                out[key] = value - t0
        return out


@dataclass(frozen=True)
class CommBreakTripStaged(CommBreakTrip):
    """A comm break that went down the whole ladder (the brakes are due)."""

    hold_periods: int = 0
    controlled_stop_s: float = 0.0
    timings: LadderTimings = field(default_factory=lambda: LadderTimings(0.0))

    def describe(self) -> str:
        """One line for logs and safety events."""
        text = super().describe()
        if self.hold_periods == 0 and self.controlled_stop_s == 0:
            return text
        f = self.timings.figures()
        stages = []
        if "detected_after_s" in f:
            stages.append(f"detected at {f['detected_after_s'] * 1e3:.1f} ms")
        if self.hold_periods and "hold_end_after_s" in f:
            stages.append(f"held {self.hold_periods} periods to "
                          f"{f['hold_end_after_s'] * 1e3:.1f} ms")
        if self.controlled_stop_s and "hold_end_after_s" in f:
            stages.append(f"controlled stop {self.controlled_stop_s * 1e3:.1f} ms")
        if "brakes_after_s" in f:
            stages.append(f"brakes at {f['brakes_after_s'] * 1e3:.1f} ms")
        return f"{text}; " + ", ".join(stages)


class CommBreakLadder:
    """The comm-break watchdog with the staged recovery of :class:`CommBreakPolicy`.

    Sans-IO: the caller passes ``now`` everywhere. Typical use, once per cycle::

        for entered in ladder.poll(now):
            if entered.stage is LadderStage.CONTROLLED_STOP: start the ramp
            elif entered.stage is LadderStage.BRAKES: run the recovery with ladder.trip()

    :param period_s: the client's period (settable: :attr:`period_s`).
    :param policy: the ladder (default: the paper's recovery).
    :raises ValueError: a period that is not > 0.
    """

    def __init__(self, period_s: float, policy: CommBreakPolicy | None = None) -> None:
        if not period_s > 0:
            raise ValueError("period must be positive")
        self.policy = policy or CommBreakPolicy()
        self._period_s = period_s
        self._stage = LadderStage.DISARMED
        self._last: float = 0.0
        self._detect_due = 0.0  #: nominal detection time of the current silence
        self._hold_end_due = 0.0
        self._stop_end_due = 0.0
        self._timings = LadderTimings(0.0)
        self._trip: CommBreakTripStaged | None = None
        self.gaps_absorbed = 0  #: references resumed within the hold (since creation)

    # -- properties

    @property
    def period_s(self) -> float:
        """The period the silence is measured against."""
        return self._period_s

    @period_s.setter
    def period_s(self, value: float) -> None:
        if not value > 0:
            raise ValueError("period must be positive")
        self._period_s = value

    @property
    def threshold_s(self) -> float:
        """The detection threshold beyond the period."""
        return self.policy.threshold_s

    @property
    def stage(self) -> LadderStage:
        """The current stage."""
        return self._stage

    @property
    def armed(self) -> bool:
        """Whether references are expected (a motion is in progress, maybe on hold)."""
        return self._stage in (LadderStage.STREAMING, LadderStage.HOLD)

    @property
    def stopping(self) -> bool:
        """The controlled stop is in progress (references must be refused)."""
        return self._stage is LadderStage.CONTROLLED_STOP

    @property
    def active(self) -> bool:
        """Anything still to do (streaming, holding or stopping)."""
        return self._stage in (LadderStage.STREAMING, LadderStage.HOLD,
                               LadderStage.CONTROLLED_STOP)

    @property
    def timings(self) -> LadderTimings:
        """The stage times of the current (or last) break."""
        return self._timings

    # -- feeding

    def arm(self, now: float) -> None:
        """Expect references from ``now`` (the first reference of a motion)."""
        self._stage = LadderStage.STREAMING
        self._last = now
        self._timings = LadderTimings(now)
        self._trip = None

    def disarm(self) -> None:
        """Nothing expected any more (LAST_REF, motors stopped, recovery done)."""
        self._stage = LadderStage.DISARMED

    def on_reference(self, now: float) -> GapAbsorbed | None:
        """Record a reference arrival; a reference during the hold absorbs the gap.

        Ignored while disarmed or during the controlled stop (the motion is over).
        """
        stage = self._stage
        if stage is LadderStage.STREAMING:
            self._last = now
            return None
        if stage is LadderStage.HOLD:
            detected = self._timings.detected_s
            gap = GapAbsorbed(now - self._last, now - (detected if detected is not None
                                                        else now))
            self.gaps_absorbed += 1
            self._stage = LadderStage.STREAMING
            self._last = now
            self._timings = LadderTimings(now)
            return gap
        return None

    # -- timers

    def deadline(self) -> float | None:
        """When :meth:`poll` has something to do next (None: nothing timed)."""
        stage = self._stage
        if stage is LadderStage.STREAMING:
            return self._last + self._period_s + self.policy.threshold_s
        if stage is LadderStage.HOLD:
            return self._hold_end_due
        if stage is LadderStage.CONTROLLED_STOP:
            return self._stop_end_due
        return None

    def next_stage(self) -> LadderStage | None:
        """The stage the next deadline leads to (None: disarmed). HOLD does nothing to the
        drives; CONTROLLED_STOP and BRAKES do."""
        stage = self._stage
        if stage is LadderStage.STREAMING:
            if self.policy.hold_periods:
                return LadderStage.HOLD
            return LadderStage.CONTROLLED_STOP if self.policy.controlled_stop_s else \
                LadderStage.BRAKES
        if stage is LadderStage.HOLD:
            return LadderStage.CONTROLLED_STOP if self.policy.controlled_stop_s else \
                LadderStage.BRAKES
        if stage is LadderStage.CONTROLLED_STOP:
            return LadderStage.BRAKES
        return None

    def poll(self, now: float) -> list[StageEntered]:
        """Enter every stage that is due at ``now`` (in order); after BRAKES the ladder
        is disarmed and :meth:`trip` describes the break."""
        out: list[StageEntered] = []
        policy = self.policy
        while True:
            stage = self._stage
            if stage is LadderStage.STREAMING:
                due = self._last + self._period_s + policy.threshold_s
                if not now > due:
                    return out
                self._detect_due = due
                self._timings = LadderTimings(self._last, detected_s=now)
                self._hold_end_due = due + policy.hold_periods * self._period_s
                if policy.hold_periods:
                    self._enter(LadderStage.HOLD, now, due, out)
                    continue
                self._start_stop(now, due, out)
            elif stage is LadderStage.HOLD:
                if not now >= self._hold_end_due:
                    return out
                self._start_stop(now, self._hold_end_due, out)
            elif stage is LadderStage.CONTROLLED_STOP:
                if not now >= self._stop_end_due:
                    return out
                self._brakes(now, self._stop_end_due, out)
            else:
                return out

    def _enter(self, stage: LadderStage, now: float, due: float,
               out: list[StageEntered]) -> None:
        self._stage = stage
        out.append(StageEntered(stage, now, due, now - self._last))

    def _start_stop(self, now: float, due: float, out: list[StageEntered]) -> None:
        self._timings.hold_end_s = now
        if self.policy.controlled_stop_s:
            self._stop_end_due = now + self.policy.controlled_stop_s
            self._enter(LadderStage.CONTROLLED_STOP, now, due, out)
        else:
            self._brakes(now, due, out)

    def _brakes(self, now: float, due: float, out: list[StageEntered]) -> None:
        self._timings.brakes_s = now
        policy = self.policy
        self._trip = CommBreakTripStaged(
            now - self._last, self._period_s, policy.threshold_s, policy.hold_periods,
            policy.controlled_stop_s, self._timings)
        self._enter(LadderStage.BRAKES, now, due, out)
        self._stage = LadderStage.DISARMED

    def trip(self) -> CommBreakTripStaged | None:
        """The break that reached the brakes (None: none since the last :meth:`arm`)."""
        return self._trip
