"""``marmctl gui``: the terminal GUI (textual) with the pages of the paper's GUI.

The GUI is one session, like ``marmctl shell``: it connects as the controlling client
(``--observer``: watch only), retrieves the slaves, sets the reference period and runs
:class:`~marmctl.gui.app.MarmGui` until Ctrl+Q. On the way out — also after an error —
the references are stopped (LAST_REF), the brakes engaged and the controllers stopped
(:func:`~marmctl.cli.connection.open_client`) before it disconnects.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
import threading
from collections.abc import Iterator
from typing import Any

import click

from marmctl.cli.connection import open_client
from marmctl.cli.context import CliContext
from marmctl.cli.robot_config import robot_config
from marmctl.cli.signals import TERMINATING_SIGNALS, Terminated
from marmctl.errors import MarmError
from marmctl.extras import require


@contextlib.contextmanager
def _exit_on_termination(app: Any) -> Iterator[list[int]]:
    """SIGTERM/SIGHUP while the app runs: leave it as Ctrl+Q does (an exception raised in
    its event loop would not unwind it cleanly); yields the signals received."""
    received: list[int] = []

    def leave(signum: int, frame: object) -> None:
        received.append(signum)
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:  # the app's loop is not running: nothing to unwind
            raise Terminated(signum) from None
        loop.call_soon_threadsafe(app.exit)

    previous: dict[signal.Signals, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in TERMINATING_SIGNALS:
            previous[sig] = signal.signal(sig, leave)
    try:
        yield received
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


@click.command()
@click.option("--period-ms", "period_ms", type=click.FloatRange(2.2, 4.4), default=3.0,
              show_default=True,
              help="Reference period of the GUI's moves. The server allows a rolling mean "
                   "of 2.0-4.44 ms; 3 ms leaves a margin on both sides.")
@click.option("--observer", is_flag=True,
              help="Watch only (telemetry pages, the bus, SDO reads): never takes the "
                   "robot, so it runs next to another controlling client; actions that "
                   "move or write are refused by the server.")
@click.option("--refresh-ms", "refresh_ms", type=click.FloatRange(50.0, 5000.0),
              default=250.0, show_default=True, help="Redraw period of the pages.")
@click.pass_obj
def gui(obj: CliContext, period_ms: float, observer: bool, refresh_ms: float) -> None:
    """The MARM GUI in the terminal: Motor Reference, Motor Measured Data, Bus.

    \b
    F1 Motor Reference: pick joints, start their controllers in position, impedance or
       idle mode with the 5 gains, release/engage brakes, move joints with sliders or
       typed targets (streamed smoothly every --period-ms from where they are), stop
       the references (LAST_REF), stop the controllers.
    F2 Motor Measured Data: per joint CiA 402 state, mode, position, velocity, torque,
       temperature, brake and fault bits (in red); FT6, IMU, power board; link figures;
       live plots of the chosen joints (Enter on a row).
    F3 Bus: the slaves; an SDO browser by EDS name (load, filter, read, write).
    Ctrl+Q quits: references stopped, brakes engaged, controllers stopped.

    Errors (NACK, timeout, SDO abort, safety event) appear in the message area at the
    bottom. The global --host/--port/--key-file/--timeout/--config apply.
    """
    require("textual", "marmctl gui")
    from marmctl.gui.app import MarmGui
    from marmctl.gui.model import GuiModel
    from marmctl.protocol.states import ClientState

    config = robot_config(obj)
    configured = {n.node_id: (n.name, n.device_class.value, n.eds_path.name)
                  for n in config.nodes}
    names = {n.node_id: n.name for n in config.nodes}
    role = "observer" if observer else "controller"
    with open_client(obj, describe=not observer, role=role) as client:
        if observer:  # an observer may read the description too (never takes control)
            with contextlib.suppress(MarmError):  # an older server refuses it
                client.retrieve_slave_info()
        period_s = period_ms / 1e3
        if client.role.name == "CONTROLLER" and abs(client.period_s - period_s) > 1e-9 and \
                client.state in (ClientState.CONNECTED, ClientState.SLAVES_DESCRIBED,
                                 ClientState.MOTORS_STARTED, ClientState.MOTORS_STOPPED):
            client.set_period(period_s)
        model = GuiModel(client, names=names, drive_ids=config.drive_ids)
        app = MarmGui(model, server=f"{obj.host}:{obj.port}", refresh_s=refresh_ms / 1e3,
                      configured=configured)
        try:
            with _exit_on_termination(app) as received:
                app.run()
        finally:
            for line in app.shutdown():
                obj.progress(f"gui: {line}")
        if received:  # leave like Ctrl+Q, then stop safely (open_client) and exit 128+N
            raise Terminated(received[0])
