"""The Motor Measured Data page: the monitor's telemetry, and live plots.

Top: the monitor's link line (server state, reference rate and its rolling mean,
telemetry gaps, RTT). Then one table row per joint with the monitor's cells
(:func:`marmctl.control.telemetry.motor_fields`: CiA 402 state, mode, position, velocity,
torque, temperature, brake, fault bits on red). Enter (or a click) on a row toggles the
joint's plots: position, velocity and torque over the last ~20 s. Until a row is
toggled, the started joints are plotted. At the bottom, the monitor's FT6, IMU and
power-board tables.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, cast

from rich.console import Group
from rich.table import Column, Table
from rich.text import Text
from textual.app import ComposeResult
from textual.containers import Horizontal, Vertical, VerticalScroll
from textual.widget import Widget
from textual.widgets import DataTable, Label, Static

from marmctl.control.telemetry import (
    MOTOR_COLUMNS,
    TONE_STYLES,
    Cell,
    link_segments,
    motor_fields,
    sensor_views,
)
from marmctl.gui.widgets import Trace

if TYPE_CHECKING:
    from marmctl.control.telemetry import Snapshot
    from marmctl.gui.app import MarmGui

__all__ = ["JointPlots", "MeasuredPage"]

MAX_PLOTS = 6
_AUTO_PLOTS = 4
_FIELDS = (("link_position_rad", "pos", "rad", "{:+.4f}"),
           ("link_velocity_rad_s", "vel", "rad/s", "{:+.3f}"),
           ("torque_Nm", "torque", "Nm", "{:+.2f}"))


def _cell(cell: Cell) -> Text | str:
    """A view's cell as the tables show it (plain text when untoned)."""
    return Text(cell.text, style=TONE_STYLES[cell.tone]) if cell.tone else cell.text


def _sensors(snap: Snapshot) -> list[Table]:
    """The FT6, IMU and power-board tables (those with data)."""
    tables = []
    for view in sensor_views(snap):
        tables.append(Table(*(Column(c, justify="right") for c in view.columns),
                            title=view.title, title_justify="left"))
        for row in view.rows:
            tables[-1].add_row(*map(_cell, row))
    return tables


class JointPlots(Horizontal):
    """The live plots of one joint."""

    DEFAULT_CSS = """
    JointPlots { height: 2; }
    JointPlots > Label { width: 18; }
    """

    def __init__(self, joint: int, name: str) -> None:
        super().__init__(id=f"plots-{joint}")
        self.joint = joint
        self.joint_name = name

    def compose(self) -> ComposeResult:
        """A name and three traces."""
        yield Label(f"{self.joint} {self.joint_name}", markup=False)
        for field, title, unit, fmt in _FIELDS:
            yield Trace(title, unit, fmt=fmt, id=f"trace-{self.joint}-{field}")

    def update_from(self, series: dict[tuple[int, str], list[float]]) -> None:
        """Redraw from :meth:`~marmctl.gui.model.TelemetryHistory.series_many`."""
        for field, *_ in _FIELDS:
            self.query_one(f"#trace-{self.joint}-{field}", Trace).update_values(
                series.get((self.joint, field), []))


class MeasuredPage(Widget):
    """The Motor Measured Data page (see the module docstring)."""

    DEFAULT_CSS = """
    MeasuredPage { height: 1fr; }
    MeasuredPage > VerticalScroll { height: 1fr; }
    MeasuredPage #link { height: auto; padding: 0 1; }
    MeasuredPage #joint-table { height: auto; max-height: 22; }
    MeasuredPage #plots { height: auto; padding: 0 1; }
    MeasuredPage #plots-title { text-style: bold; }
    MeasuredPage #sensors { height: auto; }
    """

    def __init__(self) -> None:
        super().__init__()
        self.plotted: list[int] = []
        self.auto_plots = True  #: plot the started joints until the user picks

    def compose(self) -> ComposeResult:
        """Link line, joints table, plots, sensors."""
        with VerticalScroll():
            yield Static("", id="link")
            yield DataTable(id="joint-table", cursor_type="row", zebra_stripes=True)
            with Vertical(id="plots"):
                yield Label("Plots: Enter on a joint's row toggles them", id="plots-title")
            yield Static("", id="sensors")

    def on_mount(self) -> None:
        """The table's columns."""
        table = self.query_one("#joint-table", DataTable)
        table.add_column("plot", key="plot")
        table.add_column("id", key="id")
        table.add_column("name", key="name")
        for col in MOTOR_COLUMNS:
            table.add_column(col, key=col)

    def on_data_table_row_selected(self, event: DataTable.RowSelected) -> None:
        """Enter/click on a joint row toggles its plots."""
        if event.data_table.id != "joint-table" or event.row_key.value is None:
            return
        self.toggle_plot(int(event.row_key.value))

    def toggle_plot(self, joint: int) -> None:
        """Plot a joint, or stop plotting it."""
        self.auto_plots = False
        wanted = [j for j in self.plotted if j != joint] if joint in self.plotted else \
            [*self.plotted, joint][-MAX_PLOTS:]
        self._set_plots(wanted)

    def _set_plots(self, wanted: list[int]) -> None:
        if wanted == self.plotted:
            return
        self.plotted = wanted
        self.run_worker(self._rebuild_plots(list(wanted)), group="plots")

    async def _rebuild_plots(self, wanted: list[int]) -> None:
        box = self.query_one("#plots", Vertical)
        await box.remove_children(JointPlots)
        names = cast("MarmGui", self.app).model.names
        await box.mount_all([JointPlots(j, names.get(j, "")) for j in wanted])
        self.refresh_from(cast("MarmGui", self.app).model.snapshot())

    def refresh_from(self, snap: Snapshot) -> None:
        """Redraw from a snapshot (and the model's history for the plots)."""
        model = cast("MarmGui", self.app).model
        self.query_one("#link", Static).update(Text.assemble(
            *((c.text, TONE_STYLES[c.tone]) for c in link_segments(snap))))
        self._update_table(snap, model.names)
        if self.auto_plots:
            self._set_plots(sorted(model.client.started_motors)[:_AUTO_PLOTS])
        shown = list(self.query(JointPlots))
        if shown:
            series = model.history.series_many([p.joint for p in shown],
                                               [f for f, *_ in _FIELDS])
            for plots in shown:
                plots.update_from(series)
        sensors = _sensors(snap)
        self.query_one("#sensors", Static).update(Group(*sensors) if sensors else "")

    def _update_table(self, snap: Snapshot, names: dict[int, str]) -> None:
        t = snap.motors
        if t is None:
            return
        table = self.query_one("#joint-table", DataTable)
        keys = {str(k.value) for k in table.rows}
        for r in t.records:
            joint = int(r["motor_id"])
            key = str(joint)
            mark = Text("●", style="bold cyan") if joint in self.plotted else ""
            cells = tuple(map(_cell, motor_fields(r)))
            if key not in keys:
                table.add_row(mark, str(joint), names.get(joint, ""), *cells, key=key)
                continue
            table.update_cell(key, "plot", mark)
            for col, cell in zip(MOTOR_COLUMNS, cells, strict=True):
                table.update_cell(key, col, cell)

    def cell(self, joint: int, column: str) -> Any:
        """A cell of the joints table (tests, scripts)."""
        return self.query_one("#joint-table", DataTable).get_cell(str(joint), column)
