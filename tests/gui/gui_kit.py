"""Helpers of the GUI tests: a simulated MARM in its own process, clients, and waits that
suit a loaded machine (generous bounds, no timing assertions).

The server runs in a child process (:class:`marmctl.testing.SimServerProcess`): the GUI,
its client and its reference thread share this process's interpreter lock with
textual's loop, and the server must not. Its comm-break threshold is 300 ms and its
reference-rate window never fills, so a scheduling hiccup of this process does not stop
the robot; the safety checks are the server tests' business.
"""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

from marmctl.client import MarmClient

JOINT = 16  #: the wrist of arm 1
COMM_BREAK_S = 0.3


def start_server() -> Any:
    """A started :class:`SimServerProcess` describing all 23 nodes."""
    from marmctl.testing import SimServerProcess

    srv = SimServerProcess(comm_break_threshold_s=COMM_BREAK_S, rolling_window=1_000_000,
                           client_silence_s=5.0).start()
    try:
        warm_up(int(srv.address[1]))
    except BaseException:
        srv.close()
        raise
    return srv


def warm_up(port: int, timeout_s: float = 60.0) -> None:
    """Wait until the server on ``port`` describes all 23 nodes, then leave it idle."""
    from marmctl.testing import wait_until_described

    wait_until_described(("127.0.0.1", port), 23, timeout_s)


def controller(port: int, period_s: float = 0.003) -> MarmClient:
    """A connected controlling client, slaves retrieved, telemetry flowing."""
    client = MarmClient("127.0.0.1", port, period_s=period_s, client_name="pytest gui",
                        timeout_s=2.0)
    client.connect()
    client.retrieve_slave_info()
    wait_for(lambda: client.motor_status() is not None and client.motor(JOINT) is not None)
    return client


def wait_for(cond: Callable[[], Any], timeout_s: float = 20.0) -> None:
    """Wait (threads) until ``cond()`` is truthy."""
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            raise AssertionError("condition not met in time")
        time.sleep(0.01)


async def until(pilot: Any, cond: Callable[[], Any], timeout_s: float = 30.0,
                what: str = "condition") -> None:
    """Let the app run until ``cond()`` is truthy (bounded, generous)."""
    from textual.css.query import QueryError

    end = time.monotonic() + timeout_s
    while True:
        try:
            if cond():
                return
        except (LookupError, AttributeError, TypeError, QueryError):  # not there yet
            pass
        if time.monotonic() > end:
            app = pilot.app
            said = "\n".join(f"  {m.level}: {m.text}" for m in getattr(app, "messages", []))
            raise AssertionError(f"{what}: not met within {timeout_s:g} s; messages:\n{said}")
        await pilot.pause(0.05)


async def click(pilot: Any, selector: str, timeout_s: float = 30.0) -> None:
    """Click the widget ``selector`` once it is laid out and nothing covers it.

    A widget just mounted (a joint row after Start) can be in the DOM before it has a
    region on screen: textual's ``pilot.click`` then lands elsewhere and returns False,
    and the test would wait for a reaction to a click that never happened.
    """
    from textual.css.query import QueryError

    end = time.monotonic() + timeout_s
    while True:
        screen = pilot.app.screen
        try:
            widget = screen.query_one(selector)
            region = widget.region
            if region.area and region.center in screen.size.region and \
                    screen.get_widget_at(*region.center)[0] is widget:
                break
        except (QueryError, LookupError):  # not mounted or not under the pointer yet
            pass
        if time.monotonic() > end:
            raise AssertionError(f"{selector}: not on screen within {timeout_s:g} s")
        await pilot.pause(0.05)
    assert await pilot.click(selector, offset=(region.width // 2, region.height // 2)), \
        f"the click on {selector} landed on another widget"


def run(coro: Any) -> Any:
    """Run an async scenario (the tests are plain functions)."""
    return asyncio.run(coro)


def said(app: Any, text: str, level: str | None = None) -> bool:
    """Some message of the app contains ``text`` (at ``level``)."""
    return any(text in m.text and (level is None or m.level == level)
               for m in app.messages)


class Recorder:
    """Records one joint's telemetry as an observer sees it: (cycle, reference fed
    back by the drive, measured position)."""

    def __init__(self, client: MarmClient, joint: int = JOINT) -> None:
        from marmctl.protocol.messages import MessageType

        self.client = client
        self.joint = joint
        self.samples: list[tuple[int, float, float]] = []
        self._lock = threading.Lock()
        self._on = False
        client.register_handler(MessageType.MOTOR_STATUS, self._record)

    def _record(self, event: Any) -> None:
        if not self._on:
            return
        rec = event.body.records
        rows = rec[rec["motor_id"] == self.joint]
        if len(rows):
            with self._lock:
                self.samples.append((int(event.body.cycle),
                                     float(rows[0]["position_ref_fb_rad"]),
                                     float(rows[0]["link_position_rad"])))

    def start(self) -> None:
        """Start recording."""
        self._on = True

    def stop(self) -> list[tuple[int, float, float]]:
        """Stop; the samples in cycle order."""
        self._on = False
        with self._lock:
            return sorted(self.samples)


def free_udp_port() -> int:
    """A UDP port nobody listens on."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])

