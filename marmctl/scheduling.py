"""Scheduling helpers shared by the server's processes and the client side (which may not
import each other): a child process that must not start under SCHED_FIFO, and threads
that carry their names into the operating system."""

from __future__ import annotations

import contextlib
import ctypes
import functools
import os
import sys
from collections.abc import Callable, Iterator

__all__ = ["name_os_thread", "ordinary_scheduling", "os_named"]

_PR_SET_NAME = 15
#: the kernel keeps 15 bytes of a thread's name (``/proc/PID/task/TID/comm``)
_OS_NAME_BYTES = 15


@functools.cache
def _prctl() -> Callable[..., int] | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        # the interpreter is linked with the C library: no search (find_library runs
        # ldconfig in a subprocess)
        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None


def name_os_thread(name: str) -> None:
    """Give the calling thread ``name`` in the operating system too (Linux: its first 15
    bytes), so that ``top -H``, ``ps -L`` and profilers tell the server's threads apart
    (Python 3.11 leaves every thread named after the program); nothing elsewhere."""
    prctl = _prctl()
    if prctl is not None:
        prctl(_PR_SET_NAME, name.encode("ascii", "replace")[:_OS_NAME_BYTES], 0, 0, 0)


def os_named(target: Callable[[], None], name: str) -> Callable[[], None]:
    """``target`` that first names its thread ``name`` in the operating system: for
    ``threading.Thread(target=os_named(run, name), name=name)``."""

    def run() -> None:
        name_os_thread(name)
        target()

    return run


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
