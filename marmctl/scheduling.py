"""Scheduling policy helpers shared by the server's processes and the client side (which
may not import each other): a child process that must not start under SCHED_FIFO."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

__all__ = ["ordinary_scheduling"]


@contextlib.contextmanager
def ordinary_scheduling() -> Iterator[None]:
    """SCHED_OTHER for the calling thread while the block runs, then its policy again.

    A process started in the block inherits it: its start-up (imports, EDS files, a
    second or more of CPU) does not run under SCHED_FIFO, where it would preempt every
    ordinary thread of the machine and spend the realtime budget that running servers
    and controllers need (six server starts from a FIFO thread cost a controller
    streaming to another server 7 comm breaks; docs/performance.md).
    """
    try:
        policy = os.sched_getscheduler(0)
        param = os.sched_getparam(0)
        changed = policy != os.SCHED_OTHER
        if changed:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError, ValueError):
        changed = False
    try:
        yield
    finally:
        if changed:
            with contextlib.suppress(OSError, ValueError):
                os.sched_setscheduler(0, policy, param)
