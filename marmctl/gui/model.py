"""What the GUI does, without the GUI: every action goes through :class:`MarmClient`.

:class:`GuiModel` holds one connected client and offers the actions of the three pages
as blocking methods (the app runs them in a worker thread, one at a time). Each returns
a one-line message for the UI or raises :class:`~marmctl.errors.MarmError` with one;
the app shows either, never a traceback. The telemetry data model is the control
layer's (:class:`~marmctl.control.telemetry.MonitorFeed` and its
:class:`~marmctl.control.telemetry.Snapshot`); :class:`TelemetryHistory` adds the
short history the live plots draw. Safety events and a failed reference stream are
queued as notices (:meth:`GuiModel.drain_notices`).

Safety stays the server's: the model never retries a refused command, never keeps
streaming after a failed send, and stops the references (LAST_REF) before it stops
controllers.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from marmctl.control.ids import format_ids
from marmctl.control.sdo import sdo_read
from marmctl.control.telemetry import MonitorFeed, Snapshot
from marmctl.errors import MarmError, SdoAbortError, SdoValidationError
from marmctl.gui.streamer import DEFAULT_SPEED_RAD_S, ReferenceStreamer
from marmctl.protocol.messages import (
    BrakeStatus,
    ControlMode,
    MessageType,
    SafetyAction,
    SdoInfoReply,
    SdoKey,
    SdoObjectInfo,
    SdoResult,
    SdoValue,
)
from marmctl.protocol.states import ClientState

if TYPE_CHECKING:
    from marmctl.client import MarmClient
    from marmctl.protocol.session import SafetyEventReceived, TelemetryReceived

__all__ = ["GUI_MODES", "GuiModel", "JointLimits", "Notice", "TelemetryHistory",
           "gain_labels", "parse_sdo_value"]

#: The control modes the Motor Reference page offers (the paper's GUI: position,
#: impedance, idle).
GUI_MODES = (ControlMode.POSITION, ControlMode.IMPEDANCE, ControlMode.IDLE)
_MOVABLE = (ControlMode.POSITION, ControlMode.IMPEDANCE)
_MOTORS_ON = (ClientState.MOTORS_STARTED, ClientState.MOTORS_CONTROLLED)


def gain_labels(mode: ControlMode) -> tuple[str, str, str, str, str]:
    """What the 5 gains mean in a control mode."""
    if mode == ControlMode.POSITION:
        return ("Kp", "Ki", "Kd", "g4 (0)", "g5 (0)")
    if mode == ControlMode.IMPEDANCE:
        return ("stiffness", "damping", "tau_p", "tau_f", "tau_d")
    return ("g1", "g2", "g3", "g4", "g5")


def _ids_text(ids: Sequence[int]) -> str:
    return format_ids(ids) if ids else "none"


@dataclass(frozen=True)
class Notice:
    """One line for the message area: ``level`` is ``info``, ``warning`` or ``error``."""

    level: str
    text: str


@dataclass(frozen=True)
class JointLimits:
    """A joint's limits (the URDF's, :attr:`MarmClient.motion_limits`); NaN: unknown."""

    low_rad: float = -math.inf
    high_rad: float = math.inf
    velocity_max_rad_s: float = math.nan

    @property
    def bounded(self) -> bool:
        """Both position limits are known."""
        return math.isfinite(self.low_rad) and math.isfinite(self.high_rad)


class TelemetryHistory:
    """A few seconds of MOTOR_STATUS, sampled every ``interval_s`` (the handler only
    keeps a reference to the received, read-only records)."""

    def __init__(self, client: MarmClient, *, interval_s: float = 0.05,
                 length: int = 400) -> None:
        self.client = client
        self.interval_s = interval_s
        self._samples: deque[tuple[float, Any]] = deque(maxlen=length)
        self._lock = threading.Lock()
        self._last = -math.inf
        client.register_handler(MessageType.MOTOR_STATUS, self._on_motors)

    def close(self) -> None:
        """Stop sampling."""
        self.client.unregister_handler(MessageType.MOTOR_STATUS, self._on_motors)

    def _on_motors(self, event: TelemetryReceived) -> None:
        now = time.monotonic()
        if now - self._last < self.interval_s:
            return
        self._last = now
        with self._lock:
            self._samples.append((now, event.body.records))

    def series(self, joint: int, field: str) -> list[float]:
        """The sampled values of one field of one joint, oldest first."""
        return self.series_many([joint], [field]).get((joint, field), [])

    def series_many(self, joints: Sequence[int], fields: Sequence[str]
                    ) -> dict[tuple[int, str], list[float]]:
        """``{(joint, field): values}``, oldest first (one stacked array per field: cheap
        enough for every redraw)."""
        import numpy as np

        with self._lock:
            samples = [rec for _, rec in self._samples]
        if not samples:
            return {}
        ids = samples[-1]["motor_id"]
        same = [r for r in samples if len(r) == len(ids) and np.array_equal(r["motor_id"], ids)]
        column = {int(m): k for k, m in enumerate(ids)}
        out: dict[tuple[int, str], list[float]] = {}
        for field in fields:
            stacked = np.stack([r[field] for r in same]).astype(float)  # (samples, motors)
            for j in joints:
                k = column.get(j)
                out[(j, field)] = [] if k is None else stacked[:, k].tolist()
        return out


def parse_sdo_value(info: SdoObjectInfo, text: str, eds_name: str = "the EDS") -> SdoValue:
    """Convert typed text to the value of an object as the server describes it (access,
    data type and EDS limits checked, as ``marmctl sdo write`` does).

    :raises SdoValidationError: read-only, unknown type, does not convert or out of range.
    """
    from marmctl.od.dictionary import ObjectEntry
    from marmctl.od.tables import DataType
    from marmctl.od.values import to_python

    try:
        data_type = DataType[info.data_type]
    except KeyError:
        raise SdoValidationError(f"{info.name}: unknown data type {info.data_type}") \
            from None
    low = info.low if isinstance(info.low, (int, float)) else None
    high = info.high if isinstance(info.high, (int, float)) else None
    entry = ObjectEntry(info.index, info.sub, info.name, data_type, info.access, low, high,
                        None, info.pdo_mappable, info.stored,
                        info.sub != 0 or "." in info.name, eds_name)
    if not entry.writable:
        raise SdoValidationError(f"{entry.describe()} is read-only; write refused")
    value: SdoValue = to_python(entry, text)
    return value


class GuiModel:
    """The GUI's actions on one connected client.

    :param client: connected, slaves retrieved (telemetry flowing).
    :param names: joint names by node id (default: the slaves description's).
    :param drive_ids: the drives when the client has no slaves description (an
        observer); default: none.
    """

    def __init__(self, client: MarmClient, *, names: Mapping[int, str] | None = None,
                 drive_ids: Sequence[int] = ()) -> None:
        self.client = client
        self.feed = MonitorFeed(client)
        self.history = TelemetryHistory(client)
        slaves = client.slaves
        described = {s.node_id: s.name for s in slaves.slaves} if slaves else {}
        self.names: dict[int, str] = {**(names or {}), **described}
        self._drive_ids = tuple(drive_ids)
        self.limits: dict[int, JointLimits] = {}
        self.streamer: ReferenceStreamer | None = None
        self.speed_rad_s = DEFAULT_SPEED_RAD_S
        self._notices: deque[Notice] = deque(maxlen=200)
        self._stream_lock = threading.Lock()
        client.register_handler(MessageType.SAFETY_EVENT, self._on_safety)

    # -- queries ----------------------------------------------------------------------

    @property
    def drives(self) -> list[int]:
        """The drive ids on the bus (the description's order)."""
        slaves = self.client.slaves
        if slaves is None:
            return sorted(self._drive_ids)
        return sorted(s.node_id for s in slaves.slaves if s.device_class == "drive")

    @property
    def streaming(self) -> bool:
        """References are being streamed."""
        s = self.streamer
        return s is not None and s.running

    def snapshot(self) -> Snapshot:
        """The monitor's view of the telemetry now."""
        return self.feed.snapshot()

    def drain_notices(self) -> list[Notice]:
        """The notices queued since the last call (safety events, stream errors)."""
        out: list[Notice] = []
        while self._notices:
            out.append(self._notices.popleft())
        return out

    def _on_safety(self, event: SafetyEventReceived) -> None:
        ev = event.event
        level = "error" if ev.action == SafetyAction.RECOVERY else \
            "info" if ev.cause.name == "RATE_RECOVERED" else "warning"
        what = {SafetyAction.RECOVERY: "robot stopped (brakes engaged, actuators idle)",
                SafetyAction.ARM_STOPPED: f"arm {ev.arm} stopped (brakes engaged, actuators "
                                          "idle); the other arms run on",
                SafetyAction.REFERENCE_DROPPED: "reference dropped"}.get(ev.action,
                                                                       "reported")
        detail = ev.detail or "—"
        if ev.node_id and f"node {ev.node_id}" not in detail:
            detail = f"node {ev.node_id}: {detail}"
        self._notices.append(Notice(level, f"safety event {ev.cause.name}: {detail} — "
                                           f"{what}"))

    def _on_stream_error(self, exc: MarmError) -> None:
        self._notices.append(Notice("error", f"reference stream stopped: {exc}"))

    # -- Motor Reference --------------------------------------------------------------

    def start(self, ids: Sequence[int], mode: ControlMode,
              gains: Sequence[float]) -> str:
        """START_MOTORS of ``ids`` in ``mode`` with ``gains``, then read their limits.

        :raises MarmError: nothing picked, controllers already running, or the server's
            refusal.
        """
        c = self.client
        ids = sorted(ids)
        if not ids:
            raise MarmError("start: pick the joints first")
        if c.state in _MOTORS_ON:
            raise MarmError(f"start: controllers of {_ids_text(sorted(c.started_motors))} "
                            "are running; stop them first (START_MOTORS sets the whole "
                            "started set)")
        g = tuple(float(x) for x in gains)
        c.start_motors({i: (mode, g) for i in ids})
        msg = (f"controllers started: {_ids_text(ids)} in {mode.name} mode, gains "
               f"{', '.join(f'{x:g}' for x in g)}")
        if mode in _MOVABLE:
            try:
                self._read_limits(ids)
            except MarmError as exc:
                self._notices.append(Notice("warning", f"joint limits unknown: {exc}"))
        return msg

    def _read_limits(self, ids: Sequence[int]) -> None:
        """The joints' limits for the sliders: the client's URDF limits, the ones every
        target is checked against (:attr:`MarmClient.motion_limits`)."""
        joints = self.client.motion_limits.joints
        for i in ids:
            lim = joints.get(i)
            if lim is not None:
                self.limits[i] = JointLimits(lim.lower_rad, lim.upper_rad,
                                             lim.velocity_rad_s)

    def set_gains(self, ids: Sequence[int], gains: Sequence[float]) -> str:
        """SET_GAINS of started joints (``ids`` empty: every started joint).

        :raises MarmError: no started joint among ``ids``, or the server's refusal.
        """
        targets = self._started_among(ids, "set gains")
        g = tuple(float(x) for x in gains)
        self.client.set_gains({i: g for i in targets})
        return f"gains of {_ids_text(targets)} set to {', '.join(f'{x:g}' for x in g)}"

    def _started_among(self, ids: Sequence[int], what: str) -> list[int]:
        started = sorted(self.client.started_motors)
        if not started:
            raise MarmError(f"{what}: no controllers are running; start them first")
        if not ids:
            return started
        chosen = [i for i in sorted(ids) if i in started]
        if not chosen:
            raise MarmError(f"{what}: joint(s) {_ids_text(sorted(ids))} are not started "
                            f"(started: {_ids_text(started)})")
        return chosen

    def release_brakes(self, ids: Sequence[int]) -> str:
        """RELEASE_BRAKES (acknowledged once every brake reads RELEASED).

        :raises MarmError: no started joint among ``ids``, or the server's refusal.
        """
        targets = self._started_among(ids, "release brakes")
        self.client.release_brakes(targets)
        return f"brakes released: {_ids_text(targets)}"

    def engage_brakes(self, ids: Sequence[int]) -> str:
        """ENGAGE_BRAKES (acknowledged once every brake reads ENGAGED).

        :raises MarmError: no started joint among ``ids``, or the server's refusal.
        """
        targets = self._started_among(ids, "engage brakes")
        self.client.engage_brakes(targets)
        return f"brakes engaged: {_ids_text(targets)}"

    def reset_faults(self, ids: Sequence[int]) -> str:
        """RESET_FAULTS: a CiA 402 fault reset of ``ids`` (empty: every drive), done once
        their fault bits and the FAULT state are gone.

        :raises MarmError: controllers are running (stop them first), or the server's
            refusal (a fault whose cause is still there names the drive).
        """
        c = self.client
        if c.state in _MOTORS_ON:
            raise MarmError(f"reset faults: controllers of "
                            f"{_ids_text(sorted(c.started_motors))} are running; stop them "
                            "first (a fault reset never runs under a controller)")
        targets = sorted(ids)
        c.reset_faults(targets or None)
        return f"fault reset: {_ids_text(targets) if targets else 'every drive'} " \
               "(no fault left)"

    def set_target(self, joint: int, target_rad: float) -> str:
        """Move ``joint`` smoothly to ``target_rad`` (starting the reference stream of
        every started position/impedance joint at their measured positions if needed).

        :raises MarmError: the joint is not started, not movable in its mode, braked,
            the target is outside its limits, or the stream cannot start.
        """
        c = self.client
        if not math.isfinite(target_rad):
            raise MarmError(f"joint {joint}: the target must be a finite number of rad")
        started = c.started_motors
        spec = started.get(joint)
        if spec is None:
            raise MarmError(f"joint {joint} is not started: start its controller first")
        if spec.control_mode not in _MOVABLE:
            raise MarmError(f"joint {joint} runs in {spec.control_mode.name} mode: it takes "
                            "no position references (start it in position or impedance)")
        status = c.motor(joint)
        if status is None or status.brake_status != BrakeStatus.RELEASED:
            brake = "unknown" if status is None else status.brake_status.name
            raise MarmError(f"joint {joint}: brake {brake}; release it first")
        # the shared check: the target against the URDF limits, and the follower's
        # speed kept under the velocity limit (it never exceeds its v_max)
        c.motion_limits.check_targets({joint: target_rad}, f"joint {joint}")
        lim = self.limits.get(joint, JointLimits())
        speed = self.speed_rad_s
        if math.isfinite(lim.velocity_max_rad_s) and lim.velocity_max_rad_s > 0:
            speed = min(speed, lim.velocity_max_rad_s)
        with self._stream_lock:
            streamer = self.streamer
            if streamer is None or not streamer.running:
                ids = [i for i, s in started.items() if s.control_mode in _MOVABLE]
                streamer = ReferenceStreamer(
                    c, ids, limits={i: (lm.low_rad, lm.high_rad) for i, lm in
                                    self.limits.items()}, on_error=self._on_stream_error)
                for tr in streamer.trackers.values():
                    tr.v_max = speed
                streamer.set_target(joint, target_rad, speed_rad_s=speed)
                streamer.start()
                self.streamer = streamer
                begun = f" (streaming {_ids_text(streamer.ids)} every " \
                        f"{streamer.period_s * 1e3:.1f} ms)"
            else:
                streamer.set_target(joint, target_rad, speed_rad_s=speed)
                begun = ""
        return f"joint {joint} → {target_rad:+.4f} rad at ≤ {speed:.2f} rad/s{begun}"

    def stop_references(self) -> str:
        """End the reference stream with LAST_REF (the joints hold where they are).

        :raises MarmError: the LAST_REF could not be sent.
        """
        with self._stream_lock:
            streamer, self.streamer = self.streamer, None
        if streamer is None or not streamer.running:
            return "no references are being streamed"
        streamer.stop(last_ref=True)
        refs = streamer.references()
        return "references stopped (LAST_REF): " + ", ".join(
            f"{i} holds {q:+.4f} rad" for i, q in sorted(refs.items()))

    def stop_motors(self, ids: Sequence[int]) -> str:
        """Stop the references (LAST_REF), engage the brakes, then STOP_MOTORS of ``ids``
        (empty: every started joint).

        :raises MarmError: no controllers are running, or the server's refusal.
        """
        targets = self._started_among(ids, "stop controllers")
        every = not ids or set(targets) == set(self.client.started_motors)
        done: list[str] = []
        if self.streaming:
            done.append(self.stop_references().split(":")[0])
        free = sorted(self.client.brakes_maybe_released.intersection(targets))
        if free:
            self.client.engage_brakes(free)
            done.append(f"brakes engaged ({_ids_text(free)})")
        self.client.stop_motors(None if every else targets)
        done.append(f"controllers stopped: {_ids_text(targets)}")
        return ", ".join(done)

    # -- Bus --------------------------------------------------------------------------

    def sdo_info(self, node: int) -> SdoInfoReply:
        """SDO_INFO: the object dictionary of ``node`` (EDS names, types, limits).

        :raises MarmError: the server's refusal or a timeout.
        """
        return self.client.sdo_info(node)

    def read_sdo(self, node: int, obj: str) -> SdoResult:
        """SDO_READ of one object by EDS name or address (retried once on an SDO
        timeout: :data:`marmctl.control.sdo.COMMAND_READ`).

        :raises MarmError: the device's abort (code and CiA text), the server's refusal.
        """
        obj = obj.strip()
        if not obj:
            raise MarmError("read: name an object (an EDS name or 0xINDEX[:SUB])")
        try:
            (result,) = sdo_read(self.client, [SdoKey(node, obj)])
        except SdoAbortError as exc:
            raise MarmError(f"node {node} {obj}: SDO abort 0x{exc.code:08X} {exc.text}") \
                from exc
        return result

    def write_sdo(self, node: int, obj: str, text: str,
                  info: SdoObjectInfo | None = None) -> SdoResult:
        """SDO_WRITE of one object; ``text`` is checked against ``info`` (access, type,
        EDS limits) first when given, else sent as a number or string.

        :raises MarmError: refused before sending (nothing written), the device's abort,
            the server's refusal (WRONG_STATE while motors run).
        """
        obj = obj.strip()
        if not obj:
            raise MarmError("write: name an object (an EDS name or 0xINDEX[:SUB])")
        value: SdoValue
        if info is not None:
            try:
                value = parse_sdo_value(info, text)
            except SdoValidationError as exc:
                raise MarmError(f"node {node}: {exc}; nothing was written") from None
        else:
            value = _guess_value(text)
        try:
            results = self.client.write_sdo(node, {obj: value})
        except SdoAbortError as exc:
            raise MarmError(f"node {node} {obj}: SDO abort 0x{exc.code:08X} {exc.text}") \
                from exc
        return results[0]

    # -- lifecycle --------------------------------------------------------------------

    def close(self) -> list[str]:
        """Stop the stream (LAST_REF) and the collectors; what was done, for the log.

        Never raises: the server's own recovery runs on disconnect anyway.
        """
        done: list[str] = []
        try:
            if self.streaming:
                done.append(self.stop_references())
        except MarmError as exc:
            done.append(f"stopping the references failed: {exc}")
        self.client.unregister_handler(MessageType.SAFETY_EVENT, self._on_safety)
        self.history.close()
        self.feed.close()
        return done


def _guess_value(text: str) -> SdoValue:
    t = text.strip()
    try:
        return int(t, 0)
    except ValueError:
        pass
    try:
        return float(t)
    except ValueError:
        return t
