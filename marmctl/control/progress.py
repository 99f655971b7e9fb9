"""Progress of a running job, for a live display (the CLI's and the demo's).

A job calls a :class:`ProgressThrottle` every period; the application's
:data:`ProgressCallback` gets a :class:`JobProgress` at most every
:data:`PROGRESS_INTERVAL_S` (and at every phase change).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

__all__ = ["PROGRESS_INTERVAL_S", "JobProgress", "ProgressCallback", "ProgressThrottle"]

#: Progress callbacks are called at most this often (and at every phase change).
PROGRESS_INTERVAL_S = 0.1


@dataclass(frozen=True)
class JobProgress:
    """Where a job is, for a live display.

    :ivar job: ``"trajectory"``, ``"gravity-comp"``, ``"gmv"``.
    :ivar phase: ``"homing"``, ``"trajectory 1/3"``, ``"ramp_down"``, ...
    :ivar t_s: time since the motion started.
    :ivar total_s: the planned duration (None: until interrupted).
    :ivar values: figures so far (``max_error_rad``, ``drift_rad``, ``rate_hz``).
    """

    job: str
    phase: str
    t_s: float
    total_s: float | None
    values: Mapping[str, float] = field(default_factory=dict)


ProgressCallback = Callable[[JobProgress], None]


class ProgressThrottle:
    """Calls ``callback`` with a :class:`JobProgress` at most every
    :data:`PROGRESS_INTERVAL_S` of job time, and at every phase change (or ``force``).

    ``values`` is a function so that the figures are computed only when they are sent.
    """

    def __init__(self, callback: ProgressCallback | None) -> None:
        self.callback = callback
        self._last = -math.inf
        self._phase = ""

    def __call__(self, job: str, phase: str, t_s: float, total_s: float | None,
                 values: Callable[[], Mapping[str, float]], force: bool = False) -> None:
        if self.callback is None:
            return
        if not force and phase == self._phase and t_s - self._last < PROGRESS_INTERVAL_S:
            return
        self._last, self._phase = t_s, phase
        self.callback(JobProgress(job, phase, t_s, total_s, dict(values())))
