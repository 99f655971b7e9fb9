"""The signals that stop a front-end the way Ctrl-C does, and a guard that keeps them
from interrupting a stop that must finish (:func:`defer_sigint`)."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from typing import Any

__all__ = ["TERMINATING_SIGNALS", "defer_sigint"]

#: the signals that stop a command like Ctrl-C (those this platform has)
TERMINATING_SIGNALS: tuple[signal.Signals, ...] = tuple(
    s for s in (getattr(signal, "SIGTERM", None), getattr(signal, "SIGHUP", None))
    if s is not None)


@contextlib.contextmanager
def defer_sigint() -> Iterator[None]:
    """Ignore Ctrl-C, SIGTERM and SIGHUP while a safe stop runs (only the main thread
    gets signals): the stop itself must not be interrupted."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pressed: list[int] = []

    def remember(signum: int, frame: object) -> None:
        pressed.append(signum)

    previous: dict[signal.Signals, Any] = {}
    try:
        for sig in (signal.SIGINT, *TERMINATING_SIGNALS):
            previous[sig] = signal.signal(sig, remember)
    except ValueError:  # not in the main interpreter
        pass
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
