"""Threads that carry their names into the operating system (Linux), so that ``top -H``,
``ps -L`` and profilers tell the emulator's threads apart (Python 3.11 leaves every thread
named after the program). The same helper as ``marmctl.scheduling``'s: the emulators
never import marmctl."""

from __future__ import annotations

import ctypes
import functools
import sys
from collections.abc import Callable

__all__ = ["name_os_thread", "os_named"]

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
    """Give the calling thread ``name`` in the operating system too (its first 15 bytes
    on Linux); nothing elsewhere."""
    prctl = _prctl()
    if prctl is not None:
        prctl(_PR_SET_NAME, name.encode("ascii", "replace")[:_OS_NAME_BYTES], 0, 0, 0)


def os_named(target: Callable[[], None], name: str) -> Callable[[], None]:
    """``target`` that first names its thread ``name`` in the operating system."""

    def run() -> None:
        name_os_thread(name)
        target()

    return run
