"""``marmctl monitor``: a live view of the robot as an observer.

The monitor connects with role OBSERVER (it never takes the robot; the server refuses
anything but PING, GET_SERVER_STATUS and DISCONNECT from it) and redraws ~4 times a
second: per joint the CiA 402 state, control mode, position, velocity, torque,
temperature, brake status and fault bits; the FT6 wrenches, IMU and power board; and the
link figures (reference rate and its rolling mean from SERVER_STATUS, telemetry gaps
counted from the cycle numbers, RTT from pings).

:class:`MonitorFeed` collects what the client receives; :func:`render_frame` turns a
:class:`Snapshot` into a rich renderable (pure: tests render it with
``Console(record=True)``).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import click
from rich.console import Group, RenderableType
from rich.table import Table
from rich.text import Text

from marmctl.cli.context import CliContext
from marmctl.protocol.messages import (
    BrakeStatus,
    Cia402State,
    ControlMode,
    FaultBits,
    MessageType,
    ServerStatus,
)

if TYPE_CHECKING:
    from marmctl.client import MarmClient
    from marmctl.client.client import Telemetry
    from marmctl.protocol.session import StatusReceived, TelemetryReceived

__all__ = ["MOTOR_COLUMNS", "MonitorFeed", "Snapshot", "link_summary", "monitor", "motor_cells",
           "render_frame", "sensor_tables"]

_RATE_WINDOW_S = 1.0  #: the reference rate is measured over this much server uptime


@dataclass(frozen=True)
class Snapshot:
    """Everything one frame shows (immutable; the records are shared read-only)."""

    motors: Telemetry | None = None
    ft6: Telemetry | None = None
    imu: Telemetry | None = None
    power: Telemetry | None = None
    status: ServerStatus | None = None
    ref_rate_hz: float | None = None  #: refs applied per second over the last second
    telemetry_messages: int = 0  #: MOTOR_STATUS messages received
    telemetry_gaps: int = 0  #: cycles missing between consecutive MOTOR_STATUS
    rtt_s: float | None = None  #: the last PING round trip
    alive: bool = True
    names: tuple[tuple[int, str], ...] = ()  #: joint names, when known


#: server states in which observers get the telemetry at a lower rate (protocol.md)
_SAMPLED_STATES = frozenset({"IDLE", "CONNECTED"})


class MonitorFeed:
    """Collects the streams of a connected client for :meth:`snapshot` (handlers run in
    the client's receive thread and only count)."""

    def __init__(self, client: MarmClient) -> None:
        self.client = client
        self._lock = threading.Lock()
        self._last_cycle: int | None = None
        self._messages = 0
        self._gaps = 0
        self._refs: deque[tuple[float, int]] = deque()
        self.rtt_s: float | None = None
        client.register_handler(MessageType.MOTOR_STATUS, self._on_motors)
        client.register_handler(MessageType.SERVER_STATUS, self._on_status)

    def close(self) -> None:
        """Stop collecting."""
        self.client.unregister_handler(MessageType.MOTOR_STATUS, self._on_motors)
        self.client.unregister_handler(MessageType.SERVER_STATUS, self._on_status)

    def _on_motors(self, event: TelemetryReceived) -> None:
        cycle = int(event.body.cycle)
        status = self.client.server_status()
        # while nobody described the slaves the server streams to observers at a lower
        # rate: the cycles in between are skipped on purpose, not lost
        sampled = status is None or status.state.name in _SAMPLED_STATES
        with self._lock:
            self._messages += 1
            last = self._last_cycle
            if last is not None and cycle > last + 1 and not sampled:
                self._gaps += cycle - last - 1
            if last is None or cycle > last:
                self._last_cycle = cycle

    def _on_status(self, event: StatusReceived) -> None:
        st = event.status
        with self._lock:
            refs = self._refs
            if refs and st.uptime_s < refs[-1][0]:
                refs.clear()  # the server restarted (or reordered): start again
            refs.append((st.uptime_s, st.refs_received))
            while len(refs) > 2 and refs[-1][0] - refs[1][0] >= _RATE_WINDOW_S:
                refs.popleft()

    def ping(self, timeout_s: float | None = None) -> float | None:
        """Measure the RTT (kept for the next snapshot); None when the ping failed."""
        from marmctl.errors import MarmError

        try:
            self.rtt_s = self.client.ping(timeout_s=timeout_s)
        except MarmError:
            self.rtt_s = None
        return self.rtt_s

    def snapshot(self) -> Snapshot:
        """The current view."""
        c = self.client
        with self._lock:
            rate = None
            if len(self._refs) >= 2:
                (t0, n0), (t1, n1) = self._refs[0], self._refs[-1]
                if t1 > t0:
                    rate = (n1 - n0) / (t1 - t0)
            messages, gaps = self._messages, self._gaps
        slaves = c.slaves
        names = tuple((s.node_id, s.name) for s in slaves.slaves) if slaves else ()
        return Snapshot(c.motor_status(), c.ft6(), c.imu(), c.power(), c.server_status(), rate,
                        messages, gaps, self.rtt_s, c.alive, names)


# --- rendering --------------------------------------------------------------------


def _num(value: Any, fmt: str = "{:+.3f}") -> str:
    v = float(value)
    return "—" if math.isnan(v) else fmt.format(v)


def _enum_name(enum: type[Any], value: int) -> str:
    try:
        return str(enum(value).name)
    except ValueError:
        return f"0x{value:02X}"


_STATE_STYLE = {Cia402State.OPERATION_ENABLED: "green", Cia402State.FAULT: "bold red",
                Cia402State.FAULT_REACTION_ACTIVE: "bold red",
                Cia402State.QUICK_STOP_ACTIVE: "yellow"}
_BRAKE_STYLE = {BrakeStatus.RELEASED: "green", BrakeStatus.ENGAGED: "yellow",
                BrakeStatus.ERROR: "bold white on red", BrakeStatus.UNKNOWN: "dim"}


_NUMERIC = frozenset({"id", "pos rad", "vel rad/s", "torque Nm", "T motor °C"})


def fault_names(bits: int) -> str:
    """``LINK_ENCODER|HARDWARE`` (empty for 0)."""
    return "|".join(str(f.name) for f in FaultBits if bits & f)


#: The per-joint columns after ``id`` (and ``name`` when names are known).
MOTOR_COLUMNS = ("CiA 402", "mode", "pos rad", "vel rad/s", "torque Nm", "T motor °C",
                 "brake", "faults")


def motor_cells(r: Any) -> tuple[Text | str, ...]:
    """The :data:`MOTOR_COLUMNS` cells of one MOTOR_STATUS record, styled: the CiA 402
    state and the brake in colour, fault bits as ``0xHHHH NAME|NAME`` on red."""
    state = _enum_name(Cia402State, int(r["cia402_state"]))
    state_style = _STATE_STYLE.get(Cia402State[state], "") if \
        state in Cia402State.__members__ else "red"
    brake_v = int(r["brake_status"]) & 0b11
    bits = int(r["fault_bits"])
    faults = Text(f"0x{bits:04X} {fault_names(bits)}", style="bold white on red") if \
        bits else Text("—", style="dim")
    return (Text(state, style=state_style),
            _enum_name(ControlMode, int(r["control_mode"])),
            _num(r["link_position_rad"], "{:+.4f}"), _num(r["link_velocity_rad_s"]),
            _num(r["torque_Nm"], "{:+.2f}"), _num(r["motor_temperature_degC"], "{:.1f}"),
            Text(BrakeStatus(brake_v).name, style=_BRAKE_STYLE[BrakeStatus(brake_v)]),
            faults)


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
    if snap.ft6 is not None and len(snap.ft6.records):
        ft = Table(title="FT6 wrenches", title_justify="left")
        for col in ("node", "Fx N", "Fy N", "Fz N", "Tx Nm", "Ty Nm", "Tz Nm", "status"):
            ft.add_column(col, justify="right")
        for r in snap.ft6.records:
            st = int(r["ft_status"])
            ft.add_row(str(int(r["node_id"])), *(_num(r[k], "{:+.2f}") for k in (
                "force_x_N", "force_y_N", "force_z_N", "torque_x_Nm", "torque_y_Nm",
                "torque_z_Nm")),
                Text(("SATURATED " if st & 1 else "") + ("FAULT" if st & 2 else "")
                     or "ok", style="bold red" if st else "green"))
        out.append(ft)
    if snap.imu is not None and len(snap.imu.records):
        imu = Table(title="IMU", title_justify="left")
        for col in ("node", "rate rad/s", "acc m/s²", "quat wxyz", "T °C"):
            imu.add_column(col, justify="right")
        for r in snap.imu.records:
            imu.add_row(str(int(r["node_id"])),
                        " ".join(_num(v, "{:+.2f}") for v in r["angular_rate_rad_s"]),
                        " ".join(_num(v, "{:+.2f}") for v in r["acceleration_m_s2"]),
                        " ".join(_num(v, "{:+.3f}") for v in r["orientation_wxyz"]),
                        _num(r["temperature_degC"], "{:.1f}"))
        out.append(imu)
    if snap.power is not None and len(snap.power.records):
        pw = Table(title="power board", title_justify="left")
        for col in ("node", "V batt", "V load", "I load A", "T pcb", "T heatsink", "T batt",
                    "status"):
            pw.add_column(col, justify="right")
        for r in snap.power.records:
            st = int(r["power_status"])
            flags = [n for b, n in ((1, "UNDERVOLTAGE"), (2, "OVERCURRENT"),
                                    (4, "OVERTEMPERATURE")) if st & b]
            pw.add_row(str(int(r["node_id"])), *(_num(r[k], "{:.2f}") for k in (
                "battery_voltage_V", "load_voltage_V", "load_current_A")),
                *(_num(r[k], "{:.1f}") for k in ("pcb_temperature_degC",
                                                 "heatsink_temperature_degC",
                                                 "battery_temperature_degC")),
                Text("|".join(flags) or "ok", style="bold red" if st else "green"))
        out.append(pw)
    return out


def link_summary(snap: Snapshot) -> Text:
    """Server state, reference rate and rolling mean, telemetry gaps and RTT."""
    st = snap.status
    line = Text()
    if st is None:
        line.append("server: no status yet", style="yellow")
    else:
        line.append("server ")
        line.append(st.state.name, style="bold")
        line.append(f"  cycle {st.cycle}  up {st.uptime_s:.1f} s  period "
                    f"{st.period_s * 1e3:.2f} ms")
    if not snap.alive:
        line.append("  NOT ALIVE", style="bold white on red")
    line.append("\nrefs ")
    line.append(f"{snap.ref_rate_hz:.0f} Hz" if snap.ref_rate_hz is not None else "—")
    if st is not None:
        mean = f"{1.0 / st.ref_period_mean_s:.0f} Hz ({st.ref_period_mean_s * 1e3:.2f} ms)" \
            if st.ref_period_mean_s > 0 else "—"
        line.append(f"  rolling mean {mean} over {st.ref_window}")
        line.append(f"  received {st.refs_received} rejected {st.refs_rejected}")
        bad = st.rate_violations or st.comm_breaks
        line.append(f"  rate violations {st.rate_violations} comm breaks {st.comm_breaks}",
                    style="bold red" if bad else "")
    line.append(f"\ntelemetry {snap.telemetry_messages} msgs, ")
    line.append(f"{snap.telemetry_gaps} missing cycles",
                style="yellow" if snap.telemetry_gaps else "")
    line.append("  rtt " + (f"{snap.rtt_s * 1e3:.2f} ms" if snap.rtt_s is not None else "—"))
    return line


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


def wait_first_data(feed: MonitorFeed, timeout_s: float) -> None:
    """Wait (at most ``timeout_s``) for a status and the motor telemetry (an observer
    gets it in every server state, an idle robot's at a lower rate)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        snap = feed.snapshot()
        if snap.status is not None and snap.motors is not None:
            return
        time.sleep(0.02)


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

    from marmctl.cli.output import dump_json
    from marmctl.cli.session import (
        FIRST_TELEMETRY_WAIT_S,
        open_client,
        print_table,
        warn_if_no_telemetry,
    )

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
