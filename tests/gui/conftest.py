"""Fixtures of the GUI tests (helpers in gui_kit.py)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import textual.app
import textual.pilot
from textual._wait import wait_for_idle

#: the longest a pilot pause waits for this process to go idle
IDLE_WAIT_S = 0.1


async def _bounded_idle(min_sleep: float = 0.0, max_sleep: float = 1.0) -> None:
    await wait_for_idle(min_sleep, min(max_sleep, IDLE_WAIT_S))


@pytest.fixture(autouse=True)
def quick_pilot(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """The pilot waits up to 1 s for the process to go CPU-idle in every pause (four per
    click) and twice per key press. The GUI's client and reference stream run in this
    process, so it never goes idle and every wait took the full second. The screen waits
    (queued messages processed) stay; the idle wait is bounded (a click's pauses still
    outlast a button's 0.2 s press effect, during which a second press is ignored)."""
    monkeypatch.setattr(textual.pilot, "wait_for_idle", _bounded_idle)
    monkeypatch.setattr(textual.app, "wait_for_idle", _bounded_idle)
    yield
