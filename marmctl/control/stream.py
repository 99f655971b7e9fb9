"""The one reference stream of marmctl: the layer owns the timing, the application gives
the next reference (in the spirit of libfranka's ``Robot::control(callback)``).

Theory of operation
===================

:meth:`ReferenceStream.control` calls the application's ``next_reference(t)`` once per
period, sends what it returns (MULTI_REF, or LAST_REF when the application says it is
the last one) and sleeps to the next *absolute* deadline ``start + k * period``
(``time.sleep(deadline - now)``, never a busy spin). ``t`` is the time on that schedule
since the call, ``k * period``: a reference is a function of where the schedule is, not
of when this process happened to be scheduled. Loops that need their own shape use the
same parts, :meth:`ReferenceStream.send` and :meth:`ReferenceStream.wait`. Before
anything moves, :func:`check_move` and :func:`check_segments` run the shared checks of
:mod:`marmctl.motion_limits` over the whole motion.

The catch-up policy (:class:`CatchUpPolicy`, the only one). The server stops the robot
when the rolling mean of the reference period (window 100) leaves 2.0-4.44 ms, so a loop
that was held up (the machine was busy) catches up on the ticks it missed, which keeps
the long-run rate -- and the server's rolling mean -- at ``1 / period``. It catches up
*gradually*: two ticks never begin closer than 0.99 x 2.0 ms nor than 55 % of the
period (so their references go out as far apart, give or take the jitter of the work
before each send), because a burst of back-to-back references would make the rolling
mean of the window that follows the hold-up too fast (at a 2 ms period any burst trips
the server). The spacing is between the ticks' starts, not from a send to the next start:
counted from the send, the work before every send added itself to every interval, and a
loop at 2 ms with 0.8 ms of work ran at 360 Hz for good.
At 2 ms there is next to no room to catch up: the stream then runs a little late. A loop
more than ``max_lag_periods`` (25) behind does not catch up at all: the missed ticks are
skipped (:attr:`ReferenceStream.overruns`; the comm-break watchdog guards such stalls).

While a stream runs (``with stream:``) its thread gets the tuning of
:func:`marmctl.control.realtime.streaming_tuning` (SCHED_FIFO when allowed, a short
switch interval, a frozen heap). :meth:`ReferenceStream.stats` gives the figures of the
stream as the server sees them: the rolling-mean rate (min/max over the run, same window
as the server), the longest gap.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from marmctl.control.realtime import streaming_tuning
from marmctl.errors import MarmError, MotionRefused
from marmctl.protocol.messages import PERIOD_MAX_S, PERIOD_MIN_S, RATE_BAND_TOLERANCE, RefFlag

if TYPE_CHECKING:
    from marmctl.client import MarmClient

__all__ = [
    "CATCH_UP_MIN_FRACTION",
    "DEFAULT_MAX_LAG_PERIODS",
    "RATE_MAX_ALLOWED_HZ",
    "RATE_MAX_HZ",
    "RATE_MIN_ALLOWED_HZ",
    "RATE_MIN_HZ",
    "CatchUpPolicy",
    "Reference",
    "ReferenceStream",
    "Schedule",
    "StreamStats",
    "check_move",
    "check_segments",
    "stream_stats",
]

#: The allowed reference rate (the server's safety band).
RATE_MIN_HZ = 1.0 / PERIOD_MAX_S
RATE_MAX_HZ = 1.0 / PERIOD_MIN_S
#: ... with the slack the server's rate check allows at its edges (220.6-510.2 Hz): a
#: stream catching up at 2 ms (1.98 ms apart) is in band.
RATE_MIN_ALLOWED_HZ = RATE_MIN_HZ / (1.0 + RATE_BAND_TOLERANCE)
RATE_MAX_ALLOWED_HZ = RATE_MAX_HZ / (1.0 - RATE_BAND_TOLERANCE)
#: Catching up, two ticks never begin closer than this fraction of the period (nor
#: than the server's 2.0 ms floor minus 1 %).
CATCH_UP_MIN_FRACTION = 0.55
#: A loop further behind than this many periods skips the ticks it missed.
DEFAULT_MAX_LAG_PERIODS = 25.0


@dataclass(frozen=True)
class CatchUpPolicy:
    """When the next reference may go out (pure: the caller passes the times).

    :ivar period_s: the reference period.
    :ivar min_interval_s: catching up, two ticks never begin closer than this.
    :ivar max_lag_periods: further behind than this, the missed ticks are skipped.
    """

    period_s: float
    min_interval_s: float
    max_lag_periods: float = DEFAULT_MAX_LAG_PERIODS

    @classmethod
    def for_period(cls, period_s: float,
                   max_lag_periods: float = DEFAULT_MAX_LAG_PERIODS) -> CatchUpPolicy:
        """The policy at ``period_s`` (see the module docstring).

        :raises ValueError: a period that is not a positive finite number, or a negative
            ``max_lag_periods``.
        """
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s must be a positive finite number, got {period_s!r}")
        if not max_lag_periods >= 0:
            raise ValueError(f"max_lag_periods must be >= 0, got {max_lag_periods!r}")
        floor = 0.99 * PERIOD_MIN_S
        min_interval = min(period_s, max(floor, CATCH_UP_MIN_FRACTION * period_s))
        return cls(period_s, min_interval, max_lag_periods)

    def schedule(self, now: float, deadline: float, last_wake: float
                 ) -> tuple[float, int]:
        """When to wake for the tick due at ``deadline``, and how many ticks to skip.

        :param now: the time now.
        :param deadline: the tick's absolute deadline.
        :param last_wake: when the last tick began (the loop woke for it).
        :returns: ``(wake, missed)``: sleep until ``wake`` (no sleep when it has passed);
            ``missed`` ticks are skipped (the deadline moves on by as many periods).
        """
        period = self.period_s
        missed = 0
        lag = now - deadline
        if lag > self.max_lag_periods * period:
            missed = math.floor(lag / period)
            deadline += missed * period
        return max(deadline, last_wake + self.min_interval_s), missed


class Schedule:
    """The absolute deadlines ``start + k * period`` of a stream, kept by the one
    :class:`CatchUpPolicy` (the clock and the sleep are given: tests pass fake ones).

    :param policy: the catch-up policy (and the period).
    :param clock: a monotonic clock.
    :param sleep: the sleep function.
    """

    def __init__(self, policy: CatchUpPolicy, *,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.policy = policy
        self._clock = clock
        self._sleep = sleep
        self.t0 = clock()
        self.tick = 0  #: deadlines passed so far (skipped ones included)
        self.late = 0  #: ticks that found their deadline passed
        self.overruns = 0  #: ticks skipped (the loop fell more than max_lag_periods behind)
        self._last_wake = self.t0

    def start(self) -> None:
        """(Re)start the schedule from now."""
        self.t0 = self._last_wake = self._clock()
        self.tick = 0

    def deadline(self) -> float:
        """The absolute deadline of the current tick."""
        return self.t0 + self.tick * self.policy.period_s

    def wait(self) -> None:
        """Sleep to the next deadline (the policy decides when a late loop goes on); the
        next tick begins when this returns."""
        self.tick += 1
        now = self._clock()
        wake, missed = self.policy.schedule(now, self.deadline(), self._last_wake)
        self.tick += missed
        self.overruns += missed
        if now > self.deadline():
            self.late += 1
        if wake > now:
            self._sleep(wake - now)
            now = self._clock()
        self._last_wake = now


@dataclass(frozen=True)
class Reference:
    """What the application gives :meth:`ReferenceStream.control` for one period.

    :ivar refs: what :meth:`~marmctl.client.MarmClient.feed_motors` takes
        (``{motor_id: position_rad}``, ``MotorRef`` s, ``MOTOR_REF_DTYPE`` records).
    :ivar last: the last one: it goes out as LAST_REF and the stream ends.
    """

    refs: Any
    last: bool = False


@dataclass(frozen=True)
class StreamStats:
    """Figures of one reference stream.

    :ivar rolling_min_hz: the lowest rolling-mean reference rate over the stream (mean
        over ``rolling_window`` consecutive intervals, like the server's check; the
        whole stream if shorter).
    :ivar max_gap_s: the longest time between two references (the last one may be a try
        the client refused: a hold-up that made the server stop).
    :ivar late: ticks that found their deadline passed (the loop then caught up).
    :ivar overruns: ticks skipped because the loop was too far behind.
    :ivar realtime: SCHED_FIFO was obtained for the streaming thread.
    """

    period_s: float
    sent: int
    duration_s: float
    mean_period_s: float
    rolling_window: int
    rolling_min_hz: float
    rolling_max_hz: float
    max_gap_s: float
    late: int
    overruns: int
    realtime: bool
    period_p99_s: float = 0.0  #: the 99th percentile of the intervals between references

    def within(self, low_hz: float = RATE_MIN_ALLOWED_HZ,
               high_hz: float = RATE_MAX_ALLOWED_HZ) -> bool:
        """The rolling-mean rate stayed within ``low_hz..high_hz`` (default: the server's
        band of 225-500 Hz with the slack its rate check allows, 220.6-510.2 Hz)."""
        if self.sent < 2:
            return True
        return low_hz <= self.rolling_min_hz and self.rolling_max_hz <= high_hz

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready figures."""
        return {
            "period_s": self.period_s, "sent": self.sent, "duration_s": self.duration_s,
            "mean_period_s": self.mean_period_s, "rolling_window": self.rolling_window,
            "rolling_min_hz": self.rolling_min_hz, "rolling_max_hz": self.rolling_max_hz,
            "max_gap_s": self.max_gap_s, "late": self.late, "overruns": self.overruns,
            "realtime": self.realtime, "within_band": self.within(),
            "period_p99_s": self.period_p99_s,
        }


class ReferenceStream:
    """Stream references at the client's period, to absolute deadlines.

    Give it the next reference (see the module docstring)::

        with ReferenceStream(client) as stream:
            stream.control(lambda t: Reference(plan(t), last=t >= duration))

    or drive it yourself with the same timing::

        with ReferenceStream(client) as stream:
            for k in range(n):
                stream.send(records)          # MULTI_REF
                stream.wait()                 # to the next deadline
            stream.send(records, RefFlag.LAST_REF)

    :param client: a client in Motors Started / Controlled.
    :param window: the rolling-mean window of :meth:`stats` (the server's is 100).
    :param max_lag_periods: how far behind the loop may fall and still catch up.
    :param realtime: the thread's realtime tuning while the stream runs
        (:func:`~marmctl.control.realtime.streaming_tuning`).
    :param full_collections: with ``realtime``, False also keeps full garbage collections
        from running while streaming (a process with a large heap: the GUI).
    :param clock: a monotonic clock (tests pass a fake one).
    :param sleep: the sleep function (tests pass a fake one).
    :raises ValueError: a window < 2, or a bad period / ``max_lag_periods``.
    """

    def __init__(self, client: MarmClient, *, window: int = 100,
                 max_lag_periods: float = DEFAULT_MAX_LAG_PERIODS, realtime: bool = True,
                 full_collections: bool = True,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        if window < 2:
            raise ValueError(f"window must be >= 2, got {window}")
        self._clock = clock
        self.client = client
        self.period_s = client.period_s
        self.policy = CatchUpPolicy.for_period(self.period_s, max_lag_periods)
        self.window = window
        self.realtime = realtime
        self.full_collections = full_collections
        self.schedule = Schedule(self.policy, clock=clock, sleep=sleep)
        self._sent: list[float] = []
        self._refused: list[float] = []  #: tries the client refused
        self._fifo = False
        self._tuning: contextlib.ExitStack | None = None
        self.last_refs: Any = None  #: the last references sent

    @property
    def max_lag_periods(self) -> float:
        """How far behind the loop may fall and still catch up (periods)."""
        return self.policy.max_lag_periods

    @property
    def min_interval_s(self) -> float:
        """Catching up, two ticks never begin closer than this."""
        return self.policy.min_interval_s

    # -- life cycle
    def __enter__(self) -> ReferenceStream:
        if self.realtime:
            self._tuning = contextlib.ExitStack()
            self._fifo = self._tuning.enter_context(
                streaming_tuning(full_collections=self.full_collections))
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        tuning, self._tuning = self._tuning, None
        if tuning is not None:
            with contextlib.suppress(Exception):
                tuning.close()

    def start(self) -> None:
        """(Re)start the schedule from now (``__enter__`` does it)."""
        self.schedule.start()

    # -- the loop
    def control(self, next_reference: Callable[[float], Reference | None]) -> Reference | None:
        """Stream ``next_reference(t)`` every period until it returns the last one.

        ``t`` is the schedule's time since this call (``ticks * period``, skipped ticks
        included). A :class:`Reference` with ``last`` goes out as LAST_REF and ends the
        stream; None ends it without sending anything (the caller holds the pose with
        its own LAST_REF, e.g. from another thread).

        :returns: the last reference sent (None if none).
        :raises SafetyStop: the server stopped the robot.
        :raises MarmError: a reference could not be sent (see :meth:`send`); whatever
            ``next_reference`` raises.
        """
        tick0 = self.schedule.tick
        sent: Reference | None = None
        while True:
            ref = next_reference((self.schedule.tick - tick0) * self.period_s)
            if ref is None:
                return sent
            self.send(ref.refs, RefFlag.LAST_REF if ref.last else RefFlag.MULTI_REF)
            sent = ref
            if ref.last:
                return sent
            self.wait()

    def now(self) -> float:
        """Seconds since the stream started."""
        return self._clock() - self.schedule.t0

    def send(self, refs: Any, flag: RefFlag = RefFlag.MULTI_REF) -> None:
        """Stream one SET_MOTOR_REFS (never waits).

        :raises SafetyStop: the server stopped the robot.
        :raises NotAliveError: the server is not alive.
        :raises IllegalTransition: references are not allowed in the client state.
        :raises MessageError: bad records.
        """
        try:
            self.client.feed_motors(refs, flag)
        except MarmError:
            # the time of this try ends the last interval of the figures: a hold-up of
            # this process right after the last reference sent is then seen as one
            self._refused.append(self._clock())
            raise
        now = self._clock()
        self._sent.append(now)
        self.last_refs = refs

    def wait(self) -> None:
        """Sleep to the next absolute deadline ``start + k * period`` (the catch-up
        policy decides when a late loop goes on: :meth:`CatchUpPolicy.schedule`)."""
        self.schedule.wait()

    @property
    def ticks(self) -> int:
        """Deadlines passed so far (skipped ones included): ``t = ticks * period``."""
        return self.schedule.tick

    @property
    def late(self) -> int:
        """Ticks that found their deadline passed (the loop then caught up)."""
        return self.schedule.late

    @property
    def overruns(self) -> int:
        """Ticks skipped (the loop fell more than ``max_lag_periods`` behind)."""
        return self.schedule.overruns

    @property
    def sent(self) -> int:
        """References sent so far."""
        return len(self._sent)

    # -- figures
    def stats(self) -> StreamStats:
        """The figures of the stream so far (the intervals end with the last try, sent
        or refused)."""
        return stream_stats(self._sent + self._refused, self.period_s, window=self.window,
                            sent=len(self._sent), late=self.late, overruns=self.overruns,
                            realtime=self._fifo)


def stream_stats(times: Iterable[float], period_s: float, *, window: int = 100,
                 sent: int | None = None, late: int = 0, overruns: int = 0,
                 realtime: bool = False) -> StreamStats:
    """The figures of a reference stream from the times its references were sent.

    :param times: the send times (s, one clock; any order).
    :param window: the rolling-mean window (the server's is 100).
    :param sent: how many of them went out (default: all).
    """
    stamps = np.sort(np.asarray(list(times), dtype=float))
    n = len(stamps) if sent is None else sent
    if len(stamps) < 2:
        return StreamStats(period_s, n, 0.0, 0.0, window, 0.0, 0.0, 0.0, late, overruns,
                           realtime)
    intervals = np.diff(stamps)
    w = min(window, len(intervals))
    csum = np.concatenate(([0.0], np.cumsum(intervals)))
    rolling = (csum[w:] - csum[:-w]) / w
    return StreamStats(
        period_s=period_s, sent=n, duration_s=float(stamps[-1] - stamps[0]),
        mean_period_s=float(intervals.mean()), rolling_window=w,
        rolling_min_hz=float(1.0 / rolling.max()),
        rolling_max_hz=float(1.0 / max(rolling.min(), 1e-9)),
        max_gap_s=float(intervals.max()), late=late, overruns=overruns, realtime=realtime,
        period_p99_s=float(np.percentile(intervals, 99)))


# --------------------------------------------------------------------------- limits
def check_move(client: MarmClient, start: Mapping[int, float], target: Mapping[int, float],
               duration_s: float, what: str = "move") -> None:
    """The shared check (:attr:`MarmClient.motion_limits`) of one minimum-jerk move:
    its target inside the joint limits, its peak speed under the velocity limits.

    :raises MotionRefused: every problem, before anything moves.
    """
    client.motion_limits.check_move(start, target, duration_s, what)


def check_segments(client: MarmClient,
                   segments: Iterable[tuple[str, Mapping[int, float], Mapping[int, float],
                                            float]],
                   what: str) -> None:
    """:func:`check_move` of every ``(label, start, target, duration_s)`` segment of a
    motion, all problems at once (each prefixed with its label).

    :raises MotionRefused: every problem, segment by segment, before anything moves.
    """
    limits = client.motion_limits
    problems: list[str] = []
    for label, q0, q1, duration in segments:
        found = limits.target_problems(q1) + limits.profile_problems(q0, q1, duration)
        problems += [f"{label}: {p}" for p in found]
    if problems:
        raise MotionRefused(what, problems, "nothing was moved")
