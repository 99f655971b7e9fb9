"""The one place for realtime tuning of a marmctl process on the client side.

Three knobs, each tried and undone here and nowhere else (the server's and the
emulators' own processes keep theirs: :mod:`marmctl.server` is its own room and
``slave_emulators`` never imports marmctl):

* **SCHED_FIFO** for the calling thread (:func:`try_fifo`, :func:`realtime_scope`),
  falling back silently where the system does not allow it. Threads started inside
  :func:`realtime_scope` inherit it (POSIX); a child process can start under it
  (:func:`fifo_preexec`), and otherwise starts under the ordinary policy
  (:func:`ordinary_scheduling`), whatever its parent thread runs at.
* **the interpreter's switch interval**, shortened while streaming so that no other
  thread of the process holds the interpreter lock for long;
* **the garbage collector**: the long-lived heap is frozen out of its scans
  (``gc.freeze``: a full collection of a big heap stops every thread for tens of
  milliseconds), and optionally the oldest generation's threshold is raised so that no
  full collection runs at all (the GUI: textual's heap is large).

:func:`streaming_tuning` applies all three for the duration of a reference stream.
"""

from __future__ import annotations

import contextlib
import gc
import os
import sys
from collections.abc import Callable, Iterator

from marmctl.scheduling import ordinary_scheduling

__all__ = [
    "FIFO_PRIORITY",
    "STREAM_SWITCH_INTERVAL_S",
    "fifo_preexec",
    "freeze_heap",
    "ordinary_scheduling",
    "realtime_scope",
    "streaming_tuning",
    "try_fifo",
]

#: The SCHED_FIFO priority marmctl asks for (its client-side threads and children).
FIFO_PRIORITY = 20
#: The interpreter switches threads at least this often while a stream runs.
STREAM_SWITCH_INTERVAL_S = 0.0005
_NO_FULL_COLLECTION = 1_000_000  #: gen-2 threshold that is never reached


def try_fifo(restore: list[Callable[[], None]], priority: int = FIFO_PRIORITY) -> bool:
    """SCHED_FIFO for the calling thread if the system allows it; the undo goes into
    ``restore``.

    A thread that is already SCHED_FIFO (maybe at a higher priority) keeps its policy.

    :returns: the thread runs under SCHED_FIFO.
    """
    getter = getattr(os, "sched_getscheduler", None)
    setter = getattr(os, "sched_setscheduler", None)
    if getter is None or setter is None:
        return False
    try:
        policy = getter(0)
        if policy == os.SCHED_FIFO:  # already realtime (maybe higher): keep it
            return True
        param = os.sched_getparam(0)
        setter(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, ValueError):
        return False
    restore.append(lambda: setter(0, policy, param))
    return True


def _undo(restore: list[Callable[[], None]]) -> None:
    while restore:
        with contextlib.suppress(Exception):
            restore.pop()()


@contextlib.contextmanager
def realtime_scope(priority: int = FIFO_PRIORITY) -> Iterator[bool]:
    """Run the block with SCHED_FIFO for the calling thread (if the system allows it).

    Threads started inside the block inherit the policy (POSIX): connect a
    :class:`~marmctl.client.MarmClient` inside it and its receive thread is realtime
    too. That matters on a busy machine: an ordinary thread of the process that holds
    the interpreter lock when the kernel preempts it for another process holds up every
    realtime thread of the process (priority inversion), and the reference stream
    stutters. Yields whether FIFO was obtained; the old policy is restored at the end.
    """
    restore: list[Callable[[], None]] = []
    got = try_fifo(restore, priority)
    try:
        yield got
    finally:
        _undo(restore)


@contextlib.contextmanager
def streaming_tuning(*, full_collections: bool = True) -> Iterator[bool]:
    """While a reference stream runs: SCHED_FIFO for its thread (when allowed), a short
    switch interval (:data:`STREAM_SWITCH_INTERVAL_S`) and the heap frozen out of the
    garbage collector; all undone at the end (but a heap the process had frozen before
    stays frozen: ``gc.unfreeze`` cannot thaw only what the stream froze).

    :param full_collections: False also raises the oldest generation's threshold so
        that no full collection runs while streaming (garbage cycles that reach the old
        generation meanwhile are collected after the stream).
    :returns: (yields) SCHED_FIFO was obtained.
    """
    restore: list[Callable[[], None]] = []
    fifo = try_fifo(restore)
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(min(old_switch, STREAM_SWITCH_INTERVAL_S))
    restore.append(lambda: sys.setswitchinterval(old_switch))
    frozen_before = gc.get_freeze_count() > 0
    gc.freeze()
    if not frozen_before:
        # gc.unfreeze() thaws everything: a heap the process froze itself (a server
        # after start, the test suite per module) stays frozen
        restore.append(gc.unfreeze)
    if not full_collections:
        old_threshold = gc.get_threshold()
        gc.set_threshold(old_threshold[0], old_threshold[1], _NO_FULL_COLLECTION)
        restore.append(lambda: gc.set_threshold(*old_threshold))
    try:
        yield fifo
    finally:
        _undo(restore)


def freeze_heap() -> None:
    """Move everything allocated so far out of the garbage collector's scans, for a
    long-running process once it is set up (models, dictionaries, codecs)."""
    gc.freeze()


def fifo_preexec(priority: int = FIFO_PRIORITY) -> Callable[[], None]:
    """A ``preexec_fn`` for :class:`subprocess.Popen`: the child starts under SCHED_FIFO
    at ``priority`` when the system allows it (its threads inherit it), as it is
    otherwise."""

    def realtime() -> None:  # in the child, before exec
        with contextlib.suppress(AttributeError, OSError, ValueError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))

    return realtime
