"""The marmctl pytest plugin: a simulated MARM and a connected client as fixtures.

Registered through the ``pytest11`` entry point (``marmctl = "marmctl.testing.plugin"``
in ``pyproject.toml``): installing marmctl is enough, nothing to put in a conftest.

Fixtures
========

``marm_target``
    (session) the :class:`~marmctl.testing.MarmTarget` given with
    ``--marm-target udp://HOST:PORT`` (or ``$MARM_TARGET``), else ``None``.
``marm_server``
    (function) without a target: a lockstep simulated MARM with its server
    (``MarmServer(sim=True)``) on a free UDP port of 127.0.0.1, in a child process of
    its own (:class:`~marmctl.testing.SimServerProcess`: the server does not share the
    test's interpreter lock), a fresh robot for every test, closed after it. With
    ``--marm-target``: the real server (an object with ``address`` and ``emulator =
    None``; nothing is started).
``marm_emulator``
    (function) the emulated robot of ``marm_server`` for fault injection
    (``marm_emulator.faults.brake_fails(12)``); the test is skipped against a real target.
``marm_client``
    (function) a :class:`~marmctl.client.MarmClient` connected to ``marm_server`` at
    ``--marm-period-ms`` (default 4 ms) with the slaves retrieved (Slaves Mapped,
    telemetry flowing). The test itself and the client's receive thread run with
    SCHED_FIFO when the system allows it (:func:`marmctl.control.realtime.realtime_scope`):
    a test that streams references keeps its period on a busy machine
    (``--marm-no-realtime`` turns that off). On teardown: LAST_REF (if still Motors
    Controlled), brakes engaged, motors stopped, then ``stop_client``.

Options: ``--marm-target udp://HOST:PORT``, ``--marm-config FILE`` (the topology of the
simulated robot), ``--marm-period-ms MS``, ``--marm-no-realtime``.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from marmctl.extras import require_simulator
from marmctl.testing import MarmTarget, SimServerProcess, parse_target

__all__ = ["RemoteServer"]


@dataclass(frozen=True)
class RemoteServer:
    """``marm_server`` against ``--marm-target``: a server this plugin did not start."""

    target: MarmTarget
    emulator: Any = None  #: no emulator to inject faults into
    sim: bool = False

    @property
    def address(self) -> tuple[str, int]:
        """``(host, port)`` of the real server."""
        return self.target.address


def pytest_addoption(parser: pytest.Parser) -> None:
    """The plugin's command-line options."""
    group = parser.getgroup("marmctl", "MARM robot (marmctl)")
    group.addoption("--marm-target", metavar="udp://HOST:PORT", default=None,
                    help="run the MARM tests against this server instead of a simulated "
                         "robot [env MARM_TARGET]")
    group.addoption("--marm-config", metavar="FILE", default=None,
                    help="robot topology of the simulated MARM (default: MARM_CONFIG or "
                         "configs/marm.yaml)")
    group.addoption("--marm-period-ms", metavar="MS", type=float, default=4.0,
                    help="client period of the marm_client fixture (2.0-4.44, default 4)")
    group.addoption("--marm-no-realtime", action="store_true", default=False,
                    help="do not run marm_client tests (and the client's receive thread) "
                         "with SCHED_FIFO")


def pytest_configure(config: pytest.Config) -> None:
    """Register the ``marm`` marker."""
    config.addinivalue_line("markers", "marm: a test that drives the MARM (or its simulator)")


def pytest_report_header(config: pytest.Config) -> str | None:
    """One header line saying where the MARM tests run."""
    target = config.getoption("--marm-target") or os.environ.get("MARM_TARGET")
    if target:
        return f"marmctl: tests against the real server {target}"
    return None


@pytest.fixture(scope="session")
def marm_target(pytestconfig: pytest.Config) -> MarmTarget | None:
    """The real server given with ``--marm-target`` (or ``$MARM_TARGET``), else None."""
    text = pytestconfig.getoption("--marm-target") or os.environ.get("MARM_TARGET")
    if not text:
        return None
    try:
        return parse_target(str(text))
    except ValueError as exc:
        raise pytest.UsageError(str(exc)) from None


@pytest.fixture
def marm_server(marm_target: MarmTarget | None,
                pytestconfig: pytest.Config) -> Iterator[Any]:
    """A lockstep simulated MARM and its server on a free port (or the real target)."""
    if marm_target is not None:
        yield RemoteServer(marm_target)
        return
    require_simulator("the marm_server fixture's simulated MARM (or give --marm-target)")
    config = pytestconfig.getoption("--marm-config")
    server = SimServerProcess(Path(config) if config else None).start()
    try:
        yield server
    finally:
        server.close()


@pytest.fixture
def marm_emulator(marm_server: Any) -> Any:
    """The emulated robot of the simulated MARM (fault injection); skips on a target."""
    emulator = getattr(marm_server, "emulator", None)
    if emulator is None:
        pytest.skip("fault injection needs the simulated MARM (not with --marm-target)")
    return emulator


@pytest.fixture
def marm_client(marm_server: Any, pytestconfig: pytest.Config) -> Iterator[Any]:
    """A MarmClient connected to ``marm_server`` with the slaves retrieved."""
    from marmctl.client import MarmClient
    from marmctl.control.realtime import realtime_scope

    period_s = float(pytestconfig.getoption("--marm-period-ms")) / 1000.0
    realtime = not pytestconfig.getoption("--marm-no-realtime")
    host, port = marm_server.address
    client = MarmClient(host, port, period_s=period_s, client_name="pytest-marmctl")
    scope = realtime_scope() if realtime else contextlib.nullcontext(False)
    with scope:  # the receive thread inherits SCHED_FIFO, and the test runs with it
        client.connect()
        try:
            client.retrieve_slave_info()
            deadline = time.monotonic() + 3.0
            while client.motor_status() is None and time.monotonic() < deadline:
                time.sleep(0.01)
            yield client
        finally:
            safe_teardown(client)


def safe_teardown(client: Any) -> None:
    """What ``marm_client`` does after the test: hold, brakes engaged, motors stopped,
    disconnect. Errors are swallowed (the test's outcome is already decided) -- the
    server's DISCONNECT handling stops the motors safely anyway."""
    from marmctl.errors import MarmError
    from marmctl.protocol.messages import RefFlag
    from marmctl.protocol.states import ClientState

    try:
        state = client.state
        if state == ClientState.MOTORS_CONTROLLED:
            started = list(client.started_motors)
            positions = {}
            for jid in started:
                status = client.motor(jid)
                if status is not None:
                    positions[jid] = status.position_ref_fb_rad
            with contextlib.suppress(MarmError):
                if positions:
                    client.feed_motors(positions, RefFlag.LAST_REF)
        if client.state in (ClientState.MOTORS_STARTED, ClientState.MOTORS_CONTROLLED,
                            ClientState.MOTORS_STOPPED):
            with contextlib.suppress(MarmError):
                client.engage_brakes()
        if client.state in (ClientState.MOTORS_STARTED, ClientState.MOTORS_CONTROLLED):
            with contextlib.suppress(MarmError):
                client.stop_motors()
    finally:
        with contextlib.suppress(MarmError, OSError):
            client.stop_client()
