"""A fixed-rate loop helper for applications that stream references at the period.

(marmctl's own loops -- the jobs, the procedures, ``marmctl move``, the GUI -- use the
control layer's :class:`marmctl.control.stream.ReferenceStream`, which owns the timing
and catches up *gradually*; :class:`Rate` is the client-level helper for applications
that keep their own loop.)

The house rule for cyclic loops: sleep to *absolute* deadlines (``deadline += period``),
never ``sleep(period)`` after the work (that drifts by the work's duration every cycle),
and never busy-spin. :class:`Rate` does exactly that::

    rate = Rate(client.period_s)
    while moving:
        client.feed_motors(next_reference())
        rate.sleep()

Why a late loop *catches up* instead of skipping ticks: the server's safety check is a
rolling mean of the reference inter-arrival time over a window (100 samples), and that
mean is the window's time span divided by its sample count. A loop that skips the ticks
it missed makes the span longer for the same count: at 4 ms, a dozen hiccups in 100
samples push the mean past 4.44 ms and the robot is stopped, although the application
kept its pace on average. Catching up (returning at once until the schedule is met
again) keeps the long-run rate exactly ``1 / period_s``. A loop that fell behind by more
than ``max_lag_periods`` does not try to catch up (that would be a burst of stale
references, and a window of them shorter than the server allows at the band's fast
edge): the schedule restarts from the next tick and the skipped ticks are counted in
:attr:`Rate.overruns`. (The server's comm-break watchdog trips after period + 10 ms of
silence anyway.)
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

__all__ = ["Rate"]


class Rate:
    """Sleep to absolute deadlines ``start + k * period_s``.

    :param period_s: the loop period (> 0).
    :param max_lag_periods: how many periods late the loop may be and still catch up
        (>= 0; 0: never catch up, skip every missed tick).
    :param clock: a monotonic clock (tests pass a fake one).
    :param sleep: the sleep function (tests pass a fake one).
    :raises ValueError: ``period_s`` is not a positive finite number, or
        ``max_lag_periods`` is negative.
    """

    def __init__(self, period_s: float, *, max_lag_periods: float = 3.0,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s must be a positive finite number, got {period_s!r}")
        if not max_lag_periods >= 0:
            raise ValueError(f"max_lag_periods must be >= 0, got {max_lag_periods!r}")
        self.period_s = period_s
        self.max_lag_periods = max_lag_periods
        self._clock = clock
        self._sleep = sleep
        self._deadline = clock() + period_s
        self.ticks = 0  #: completed calls of :meth:`sleep`
        self.late = 0  #: calls that found their deadline already passed
        self.overruns = 0  #: ticks skipped because the loop was too far behind

    @property
    def deadline(self) -> float:
        """The next absolute deadline (on the clock given at construction)."""
        return self._deadline

    def reset(self) -> None:
        """Restart the schedule from now (after a deliberate pause)."""
        self._deadline = self._clock() + self.period_s

    def sleep(self) -> float:
        """Sleep until the next deadline; return how late we woke (s, >= 0).

        Late by up to ``max_lag_periods``: return at once (the next calls catch up).
        Later than that: skip the missed ticks (counted in :attr:`overruns`); the next
        deadline is then one period from the last missed one, in the future. So the work
        after a call never starts more than ``max_lag_periods`` behind its deadline: a
        window of ``N`` references spans at least ``N - max_lag_periods`` periods, which
        is what the server's rate check allows at the band's fast edge.
        """
        now = self._clock()
        delay = self._deadline - now
        if delay > 0:
            self._sleep(delay)
            now = self._clock()
        late = max(0.0, now - self._deadline)
        if late > 0:
            self.late += 1
        if late > self.max_lag_periods * self.period_s:
            missed = math.floor(late / self.period_s)
            self.overruns += missed
            self._deadline += missed * self.period_s
        self._deadline += self.period_s
        self.ticks += 1
        return late
