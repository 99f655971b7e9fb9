"""Signals of a marmctl process: SIGTERM and SIGHUP stop a command the way Ctrl-C does.

A command that holds the robot (``move``, ``motors start --hold``, ``run``, ``procedure
run``, ``shell``, ``gui``) must never leave it to the server's comm-break watchdog when it
is killed politely: :func:`terminate_like_ctrl_c` makes SIGTERM and SIGHUP raise
:class:`Terminated`, a :class:`KeyboardInterrupt`, so every Ctrl-C path runs (the
references end with LAST_REF, the brakes are engaged, the motors stopped, DISCONNECT),
and the process then exits with 128 + the signal number. :func:`restore_sigint` undoes
an inherited "ignore SIGINT" (a job started in the background by a shell without job
control), so that ``kill -INT`` stops a command as Ctrl-C does.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from typing import Any

from marmctl.control.signals import TERMINATING_SIGNALS

__all__ = ["TERMINATING_SIGNALS", "Terminated", "interruption_message", "restore_sigint",
           "terminate_like_ctrl_c"]



class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP: the command stops as on Ctrl-C (safe stop, disconnect), then the
    process exits with 128 + :attr:`signum`."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"terminated by {signal.Signals(signum).name}")
        self.signum = signum


def restore_sigint() -> None:
    """SIGINT raises KeyboardInterrupt again if the parent left it ignored (Python keeps
    an inherited SIG_IGN); main thread only."""
    if threading.current_thread() is not threading.main_thread():
        return
    with contextlib.suppress(ValueError):
        if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
            signal.signal(signal.SIGINT, signal.default_int_handler)


@contextlib.contextmanager
def terminate_like_ctrl_c() -> Iterator[list[int]]:
    """While the block runs, SIGTERM and SIGHUP raise :class:`Terminated`; yields the list
    of the signals received (the first decides the exit status). Main thread only;
    elsewhere nothing is installed."""
    received: list[int] = []

    def raise_terminated(signum: int, frame: object) -> None:
        received.append(signum)
        raise Terminated(signum)

    previous: dict[signal.Signals, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in TERMINATING_SIGNALS:
            try:
                previous[sig] = signal.signal(sig, raise_terminated)
            except (ValueError, OSError):  # not in the main interpreter
                break
    try:
        yield received
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def interruption_message(exc: BaseException) -> tuple[str, int] | None:
    """``("terminated by SIGTERM", 143)`` when ``exc`` is (or was caused by) a
    :class:`Terminated`, else None (a plain Ctrl-C)."""
    seen: BaseException | None = exc
    for _ in range(4):
        if seen is None:
            return None
        if isinstance(seen, Terminated):
            return str(seen), 128 + seen.signum
        seen = seen.__cause__ or seen.__context__
    return None
