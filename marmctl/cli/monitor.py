"""``marmctl monitor``: a live view of the robot as an observer.

The monitor connects with role OBSERVER (it never takes the robot; the server refuses
anything but PING, GET_SERVER_STATUS and DISCONNECT from it) and redraws ~4 times a
second: per joint the CiA 402 state, control mode, position, velocity, torque,
temperature, brake status and fault bits; the FT6 wrenches, IMU and power board; and the
link figures (reference rate and its rolling mean from SERVER_STATUS, telemetry gaps
counted from the cycle numbers, RTT from pings).

:class:`~marmctl.control.telemetry.MonitorFeed` collects what the client receives;
:func:`render_frame` turns its :class:`~marmctl.control.telemetry.Snapshot` into a rich
renderable (pure: tests render it with ``Console(record=True)``).
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any

import click
from rich.console import Group, RenderableType
from rich.table import Table
from rich.text import Text

from marmctl.cli.connection import open_client
from marmctl.cli.context import CliContext
from marmctl.cli.output import dump_json, print_table
from marmctl.cli.telemetry import warn_if_no_telemetry
from marmctl.control.telemetry import (
    FIRST_TELEMETRY_WAIT_S,
    MOTOR_COLUMNS,
    TONE_STYLES,
    Cell,
    MonitorFeed,
    Snapshot,
    link_segments,
    motor_fields,
    sensor_views,
    wait_first_data,
)

if TYPE_CHECKING:
    from marmctl.client.client import Telemetry

__all__ = ["link_summary", "monitor", "motor_cells", "render_frame", "rich_cell",
           "sensor_tables", "snapshot_document"]


def rich_cell(cell: Cell) -> Text | str:
    """A cell of the control layer's views as rich shows it (plain text when untoned)."""
    return Text(cell.text, style=TONE_STYLES[cell.tone]) if cell.tone else cell.text


def motor_cells(r: Any) -> tuple[Text | str, ...]:
    """The :data:`MOTOR_COLUMNS` cells of one MOTOR_STATUS record, styled: the CiA 402
    state and the brake in colour, fault bits as ``0xHHHH NAME|NAME`` on red."""
    return tuple(rich_cell(c) for c in motor_fields(r))


_NUMERIC = frozenset({"id", "pos rad", "vel rad/s", "torque Nm", "T motor °C"})


def _motors_table(snap: Snapshot) -> RenderableType:
    t = snap.motors
    table = Table(title="joints" + (f" (cycle {t.cycle})" if t is not None else ""),
                  title_justify="left")
    names = dict(snap.names)
    for col in ("id", *(("name",) if names else ()), *MOTOR_COLUMNS):
        table.add_column(col, justify="right" if col in _NUMERIC else "left")
    if t is None:
        table.add_row("—", "no telemetry yet", *[""] * (8 if names else 7))
        return table
    for r in t.records:
        mid = int(r["motor_id"])
        bits = int(r["fault_bits"])
        table.add_row(str(mid), *((names.get(mid, ""),) if names else ()), *motor_cells(r),
                      style="on grey15" if bits else "")
    return table


def sensor_tables(snap: Snapshot) -> list[RenderableType]:
    """The FT6, IMU and power-board tables of a snapshot (those with data)."""
    out: list[RenderableType] = []
    for view in sensor_views(snap):
        table = Table(title=view.title, title_justify="left")
        for col in view.columns:
            table.add_column(col, justify="right")
        for row in view.rows:
            table.add_row(*(rich_cell(c) for c in row))
        out.append(table)
    return out


def link_summary(snap: Snapshot) -> Text:
    """Server state, reference rate and rolling mean, telemetry gaps and RTT."""
    return Text.assemble(*((c.text, TONE_STYLES[c.tone]) for c in link_segments(snap)))


def render_frame(snapshot: Snapshot) -> RenderableType:
    """One frame of the monitor (pure: depends on ``snapshot`` only)."""
    return Group(link_summary(snapshot), _motors_table(snapshot), *sensor_tables(snapshot))


def snapshot_document(snap: Snapshot) -> dict[str, Any]:
    """The snapshot as JSON-friendly data (``--json --once``)."""
    def rows(t: Telemetry | None) -> list[dict[str, Any]]:
        if t is None:
            return []
        return [{k: r[k].tolist() for k in t.records.dtype.names or ()} for r in t.records]

    st = snap.status
    return {
        "server": None if st is None else {
            "state": st.state.name, "cycle": st.cycle, "uptime_s": st.uptime_s,
            "ref_period_mean_s": st.ref_period_mean_s, "refs_received": st.refs_received,
            "refs_rejected": st.refs_rejected, "rate_violations": st.rate_violations,
            "comm_breaks": st.comm_breaks},
        "alive": snap.alive, "ref_rate_hz": snap.ref_rate_hz, "rtt_s": snap.rtt_s,
        "telemetry_messages": snap.telemetry_messages,
        "telemetry_gaps": snap.telemetry_gaps,
        "motors": rows(snap.motors), "ft6": rows(snap.ft6), "imu": rows(snap.imu),
        "power": rows(snap.power),
    }


@click.command()
@click.option("--once", is_flag=True, help="Print one frame and exit (scripts, tests).")
@click.option("--duration", "duration_s", type=click.FloatRange(0.0), default=None,
              help="Stop after this many seconds (default: until Ctrl-C).")
@click.option("--fps", type=click.FloatRange(0.5, 30.0), default=4.0, show_default=True,
              help="Frames per second.")
@click.pass_obj
def monitor(obj: CliContext, once: bool, duration_s: float | None, fps: float) -> None:
    """Watch the robot live as an observer (never takes control).

    Per joint: CiA 402 state, control mode, position, velocity, torque, temperature,
    brake status and fault bits (faults and engaged/error brakes in colour); FT6, IMU,
    power board; reference rate, its rolling mean, telemetry gaps and the RTT.
    """
    from rich.live import Live

    with open_client(obj, describe=False, role="observer") as client:
        feed = MonitorFeed(client)
        try:
            wait_first_data(feed, max(FIRST_TELEMETRY_WAIT_S, 3 * obj.timeout_s)
                            if once else FIRST_TELEMETRY_WAIT_S)
            warn_if_no_telemetry(obj, client, "monitor")
            feed.ping(obj.timeout_s)
            if once or obj.json:
                if obj.json:
                    click.echo(dump_json(snapshot_document(feed.snapshot())))
                else:
                    print_table(obj, render_frame(feed.snapshot()))
                return
            end = math.inf if duration_s is None else time.monotonic() + duration_s
            with Live(render_frame(feed.snapshot()), console=obj.out, refresh_per_second=fps,
                      auto_refresh=False) as live:
                try:
                    while time.monotonic() < end:
                        time.sleep(min(1.0 / fps, max(0.0, end - time.monotonic())))
                        feed.ping(obj.timeout_s)
                        live.update(render_frame(feed.snapshot()), refresh=True)
                except KeyboardInterrupt:
                    pass
        finally:
            feed.close()
