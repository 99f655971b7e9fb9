"""The server's two communication safety checks of the paper (section 3, figure 7).

Theory of operation. Both monitors are fed the arrival time of every streamed reference
message (``now`` in seconds from a monotonic clock, passed in by the caller: no clock is
read here) and polled once per cycle.

* :class:`ReferenceRateMonitor` keeps a rolling mean of the reference inter-arrival time
  over a window (default 100 samples, as boost's ``rolling_mean`` in the original). Once
  the window is full, a mean period outside the allowed band — 2.0 ms to 4.44 ms, i.e.
  225 Hz to 500 Hz — is a trip. Before the window is full nothing is judged: a handful of
  samples says nothing about a rate.
* :class:`CommBreakWatchdog` trips when the time since the last reference exceeds the
  client's period by more than a threshold (default 10 ms).

A trip is reported once (the caller runs the recovery: brakes, idle, Motors Stopped) and
the monitors are re-armed by :meth:`reset` when motors are started again.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

MIN_PERIOD_S = 1.0 / 500.0  # 2.0 ms: the fastest allowed reference rate
MAX_PERIOD_S = 1.0 / 225.0  # 4.44 ms: the slowest allowed reference rate
DEFAULT_WINDOW = 100
DEFAULT_COMM_BREAK_THRESHOLD_S = 0.010
# A mean sitting exactly on the band's edge must not trip from float noise or from the
# scheduling quantum of a loop that aims at 500 Hz: allow this relative slack.
BAND_TOLERANCE = 0.02


@dataclass(frozen=True)
class RateTrip:
    """The rolling mean left the allowed band."""

    mean_period_s: float
    window: int
    min_period_s: float
    max_period_s: float

    def describe(self) -> str:
        """One line for logs and safety events."""
        return (
            f"reference rate out of band: rolling mean period {self.mean_period_s * 1e3:.3f} ms "
            f"over {self.window} samples, allowed {self.min_period_s * 1e3:.2f}–"
            f"{self.max_period_s * 1e3:.2f} ms"
        )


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
    ) -> None:
        if window < 2:
            raise ValueError(f"rolling window must be at least 2 samples, got {window}")
        if not 0 < min_period_s < max_period_s:
            raise ValueError(f"bad period band {min_period_s}..{max_period_s} s")
        self.window = window
        self.min_period_s = min_period_s
        self.max_period_s = max_period_s
        self._low = min_period_s * (1.0 - tolerance)
        self._high = max_period_s * (1.0 + tolerance)
        self._intervals: deque[float] = deque(maxlen=window)
        self._sum = 0.0
        self._last_arrival: float | None = None

    def reset(self) -> None:
        """Forget all samples (a new motion session starts)."""
        self._intervals.clear()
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

    def on_reference(self, now: float) -> RateTrip | None:
        """Record a reference arrival; return a trip when the full window is out of band."""
        last, self._last_arrival = self._last_arrival, now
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
        if mean < self._low or mean > self._high:
            return RateTrip(mean, self.window, self.min_period_s, self.max_period_s)
        return None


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
