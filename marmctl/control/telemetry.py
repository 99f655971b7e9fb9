"""The one telemetry feed and snapshot of the front-ends, with the node-fault view.

:class:`MonitorFeed` collects what a connected client receives (telemetry gaps counted
from the cycle numbers, the reference rate from SERVER_STATUS, the RTT from pings);
:meth:`MonitorFeed.snapshot` freezes it into a :class:`Snapshot`. The views of a
snapshot — :func:`motor_fields` (the :data:`MOTOR_COLUMNS` of one joint),
:func:`sensor_views` (FT6, IMU, power board), :func:`link_segments` (server state,
reference rate, gaps, RTT) — are text with a *tone* (``"ok"``, ``"warn"``, ``"fault"``,
...): each front-end draws them in its own widgets, in the colours of
:data:`TONE_STYLES`. :func:`telemetry_rows` and :func:`node_faults` give the latest
record of every node and the faults it shows (``marmctl slaves``, the GUI's Bus page).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NamedTuple

from marmctl.errors import MarmError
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

__all__ = [
    "FIRST_TELEMETRY_WAIT_S",
    "FRESH_S",
    "MOTOR_COLUMNS",
    "STALE_PERIODS",
    "TONE_STYLES",
    "Cell",
    "MonitorFeed",
    "Snapshot",
    "TableView",
    "bit_names",
    "fault_names",
    "link_segments",
    "motor_fields",
    "node_faults",
    "sensor_views",
    "stale_after_s",
    "telemetry_age_s",
    "telemetry_rows",
    "wait_first_data",
]

_RATE_WINDOW_S = 1.0  #: the reference rate is measured over this much server uptime
FRESH_S = 0.5  #: telemetry younger than this: the node's PDOs flow (OPERATIONAL)
#: telemetry older than this many periods (and 0.1 s) is shown as stale, with its age
STALE_PERIODS = 10
#: how long ``record`` and ``monitor`` wait for the first telemetry before saying so
FIRST_TELEMETRY_WAIT_S = 1.0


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


def wait_first_data(feed: MonitorFeed, timeout_s: float) -> None:
    """Wait (at most ``timeout_s``) for a status and the motor telemetry (an observer
    gets it in every server state, an idle robot's at a lower rate)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        snap = feed.snapshot()
        if snap.status is not None and snap.motors is not None:
            return
        time.sleep(0.02)


def stale_after_s(client: MarmClient) -> float:
    """The age above which telemetry is stale: :data:`STALE_PERIODS` periods, 0.1 s at
    least (the streams come every period; a loaded client may lag a few)."""
    return max(0.1, STALE_PERIODS * client.period_s)


def telemetry_age_s(client: MarmClient) -> float | None:
    """How old the latest motor telemetry is (s), None when there is none."""
    latest = client.motor_status()
    return None if latest is None else max(0.0, time.monotonic() - latest.received_at_s)


# --- the node-fault view -------------------------------------------------------------

_FT_STATUS_BITS = {0: "saturated", 1: "sensor fault"}
_POWER_STATUS_BITS = {0: "undervoltage", 1: "overcurrent", 2: "overtemperature"}


def bit_names(value: int, names: dict[int, str], what: str) -> list[str]:
    """``["ft: saturated", "ft: bit 5"]``: the set bits of a 16-bit status word."""
    return [f"{what}: {names.get(b, f'bit {b}')}" for b in range(16) if value >> b & 1]


def telemetry_rows(client: Any) -> dict[int, tuple[str, Any, float]]:
    """{node id: (stream, record, received_at_s)} from the latest telemetry."""
    out: dict[int, tuple[str, Any, float]] = {}
    for stream, getter, key in (("motor", client.motor_status, "motor_id"),
                                ("ft6", client.ft6, "node_id"),
                                ("imu", client.imu, "node_id"),
                                ("power", client.power, "node_id")):
        t = getter()
        if t is None:
            continue
        for rec in t.records:
            out[int(rec[key])] = (stream, rec, t.received_at_s)
    return out


def node_faults(stream: str, rec: Any) -> list[str]:
    """The faults one telemetry record shows (drive fault bits and CiA 402 fault state,
    FT6 and power-board status bits), as short texts; ``[]`` when there are none."""
    out: list[str] = []
    if stream == "motor":
        bits = int(rec["fault_bits"])
        out += [f"fault: {f.name}" for f in FaultBits if bits & int(f)]
        try:
            state = Cia402State(int(rec["cia402_state"]))
        except ValueError:
            state = Cia402State.UNKNOWN
        if state in (Cia402State.FAULT, Cia402State.FAULT_REACTION_ACTIVE):
            out.append(f"CiA 402 {state.name}")
    elif stream == "ft6":
        out += bit_names(int(rec["ft_status"]), _FT_STATUS_BITS, "ft")
    elif stream == "power":
        out += bit_names(int(rec["power_status"]), _POWER_STATUS_BITS, "power")
    return out


def fault_names(bits: int) -> str:
    """``LINK_ENCODER|HARDWARE`` (empty for 0)."""
    return "|".join(str(f.name) for f in FaultBits if bits & f)


# --- views: text with a tone ---------------------------------------------------------


class Cell(NamedTuple):
    """A piece of text and its tone (a key of :data:`TONE_STYLES`; ``""``: plain text,
    ``"plain"``: styled text without a colour, which a highlighter leaves alone)."""

    text: str
    tone: str = ""


#: the colour of each tone, in the style syntax that rich and textual share
TONE_STYLES: dict[str, str] = {
    "": "", "plain": "", "ok": "green", "warn": "yellow", "bad": "red", "fault": "bold red",
    "alarm": "bold white on red", "dim": "dim", "strong": "bold", "shade": "on grey15"}


@dataclass(frozen=True)
class TableView:
    """A titled table of cells (every column right-justified)."""

    title: str
    columns: tuple[str, ...]
    rows: list[tuple[Cell, ...]] = field(default_factory=list)


#: The per-joint columns after ``id`` (and ``name`` when names are known).
MOTOR_COLUMNS = ("CiA 402", "mode", "pos rad", "vel rad/s", "torque Nm", "T motor °C",
                 "brake", "faults")

_STATE_TONE = {Cia402State.OPERATION_ENABLED: "ok", Cia402State.FAULT: "fault",
               Cia402State.FAULT_REACTION_ACTIVE: "fault",
               Cia402State.QUICK_STOP_ACTIVE: "warn"}
_BRAKE_TONE = {BrakeStatus.RELEASED: "ok", BrakeStatus.ENGAGED: "warn",
               BrakeStatus.ERROR: "alarm", BrakeStatus.UNKNOWN: "dim"}


def _num(value: Any, fmt: str = "{:+.3f}") -> str:
    v = float(value)
    return "—" if math.isnan(v) else fmt.format(v)


def _enum_name(enum: type[Any], value: int) -> str:
    try:
        return str(enum(value).name)
    except ValueError:
        return f"0x{value:02X}"


def motor_fields(r: Any) -> tuple[Cell, ...]:
    """The :data:`MOTOR_COLUMNS` cells of one MOTOR_STATUS record: the CiA 402 state and
    the brake toned, fault bits as ``0xHHHH NAME|NAME`` (tone ``alarm``)."""
    state = _enum_name(Cia402State, int(r["cia402_state"]))
    state_tone = _STATE_TONE.get(Cia402State[state], "plain") if \
        state in Cia402State.__members__ else "bad"
    brake = BrakeStatus(int(r["brake_status"]) & 0b11)
    bits = int(r["fault_bits"])
    faults = Cell(f"0x{bits:04X} {fault_names(bits)}", "alarm") if bits else Cell("—", "dim")
    return (Cell(state, state_tone), Cell(_enum_name(ControlMode, int(r["control_mode"]))),
            Cell(_num(r["link_position_rad"], "{:+.4f}")),
            Cell(_num(r["link_velocity_rad_s"])), Cell(_num(r["torque_Nm"], "{:+.2f}")),
            Cell(_num(r["motor_temperature_degC"], "{:.1f}")),
            Cell(brake.name, _BRAKE_TONE[brake]), faults)


def _status_cell(text: str, status: int) -> Cell:
    return Cell(text or "ok", "fault" if status else "ok")


def sensor_views(snap: Snapshot) -> list[TableView]:
    """The FT6, IMU and power-board tables of a snapshot (those with data)."""
    out: list[TableView] = []
    if snap.ft6 is not None and len(snap.ft6.records):
        ft = TableView("FT6 wrenches", ("node", "Fx N", "Fy N", "Fz N", "Tx Nm", "Ty Nm",
                                        "Tz Nm", "status"))
        for r in snap.ft6.records:
            st = int(r["ft_status"])
            ft.rows.append((Cell(str(int(r["node_id"]))), *(Cell(_num(r[k], "{:+.2f}")) for k in (
                "force_x_N", "force_y_N", "force_z_N", "torque_x_Nm", "torque_y_Nm",
                "torque_z_Nm")),
                _status_cell(("SATURATED " if st & 1 else "") + ("FAULT" if st & 2 else ""), st)))
        out.append(ft)
    if snap.imu is not None and len(snap.imu.records):
        imu = TableView("IMU", ("node", "rate rad/s", "acc m/s²", "quat wxyz", "T °C"))
        for r in snap.imu.records:
            imu.rows.append((Cell(str(int(r["node_id"]))),
                             Cell(" ".join(_num(v, "{:+.2f}") for v in r["angular_rate_rad_s"])),
                             Cell(" ".join(_num(v, "{:+.2f}") for v in r["acceleration_m_s2"])),
                             Cell(" ".join(_num(v, "{:+.3f}") for v in r["orientation_wxyz"])),
                             Cell(_num(r["temperature_degC"], "{:.1f}"))))
        out.append(imu)
    if snap.power is not None and len(snap.power.records):
        pw = TableView("power board", ("node", "V batt", "V load", "I load A", "T pcb",
                                       "T heatsink", "T batt", "status"))
        for r in snap.power.records:
            st = int(r["power_status"])
            flags = [n for b, n in ((1, "UNDERVOLTAGE"), (2, "OVERCURRENT"),
                                    (4, "OVERTEMPERATURE")) if st & b]
            pw.rows.append((Cell(str(int(r["node_id"]))), *(Cell(_num(r[k], "{:.2f}")) for k in (
                "battery_voltage_V", "load_voltage_V", "load_current_A")),
                *(Cell(_num(r[k], "{:.1f}")) for k in ("pcb_temperature_degC",
                                                       "heatsink_temperature_degC",
                                                       "battery_temperature_degC")),
                _status_cell("|".join(flags), st)))
        out.append(pw)
    return out


def link_segments(snap: Snapshot) -> list[Cell]:
    """Server state, reference rate and rolling mean, telemetry gaps and RTT (three
    lines, as pieces of text with their tones)."""
    st = snap.status
    out: list[Cell] = []
    if st is None:
        out.append(Cell("server: no status yet", "warn"))
    else:
        out += [Cell("server "), Cell(st.state.name, "strong"),
                Cell(f"  cycle {st.cycle}  up {st.uptime_s:.1f} s  period "
                     f"{st.period_s * 1e3:.2f} ms")]
    if not snap.alive:
        out.append(Cell("  NOT ALIVE", "alarm"))
    out.append(Cell("\nrefs "))
    out.append(Cell(f"{snap.ref_rate_hz:.0f} Hz" if snap.ref_rate_hz is not None else "—"))
    if st is not None:
        mean = f"{1.0 / st.ref_period_mean_s:.0f} Hz ({st.ref_period_mean_s * 1e3:.2f} ms)" \
            if st.ref_period_mean_s > 0 else "—"
        out.append(Cell(f"  rolling mean {mean} over {st.ref_window}"))
        out.append(Cell(f"  received {st.refs_received} rejected {st.refs_rejected}"))
        bad = st.rate_violations or st.comm_breaks
        out.append(Cell(f"  rate violations {st.rate_violations} comm breaks "
                        f"{st.comm_breaks}", "fault" if bad else ""))
    out.append(Cell(f"\ntelemetry {snap.telemetry_messages} msgs, "))
    out.append(Cell(f"{snap.telemetry_gaps} missing cycles",
                    "warn" if snap.telemetry_gaps else ""))
    out.append(Cell("  rtt " + (f"{snap.rtt_s * 1e3:.2f} ms" if snap.rtt_s is not None
                                else "—")))
    return out
