"""The GUI's reference stream: joints follow targets smoothly, one SET_MOTOR_REFS per period.

Theory of operation
-------------------
A joint moved from the GUI gets a new target at any time (a slider dragged, a value
typed while the previous move is still running). The quintic of
:mod:`marmctl.apps.trajectory` is a point-to-point move that starts and ends at rest: a
new target in the middle of a move would restart it from zero velocity (a velocity
step). So each joint here has a :class:`JointTracker`, a velocity- and
acceleration-limited follower: the reference ``q`` moves towards ``target`` with
``|v| <= v_max`` and ``|dv/dt| <= a_max``, braking in time (``v <= sqrt(2 a |e|)``) so
that it arrives without overshoot. Position and velocity of the reference are
continuous whatever the targets do; a joint at rest with its target at ``q`` sends
``q`` (no jump from where it is).

:class:`ReferenceStreamer` is the one thread that sends references: it runs the control
layer's :class:`~marmctl.control.stream.ReferenceStream` (its timing, catch-up policy and
realtime tuning, with no full garbage collection of the GUI's large heap while it
streams); at every tick it steps every tracker by one period and sends all of them in
one :meth:`~marmctl.client.MarmClient.feed_motors` (MULTI_REF). It starts every tracker
at the joint's *measured* position, and while a joint's brake is not released its
tracker follows the measured position (a braked joint cannot move; releasing it later
starts from where it is). :meth:`ReferenceStreamer.stop` ends the stream with LAST_REF
at the current references (the joints hold there). A failed send (the server's safety
stopped the robot, the server is not alive, the state no longer allows references) ends
the thread; :attr:`ReferenceStreamer.error` says why and ``on_error`` is called once
from the thread.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from marmctl.errors import MarmError

if TYPE_CHECKING:
    from marmctl.client import MarmClient
    from marmctl.control.stream import ReferenceStream

__all__ = ["DEFAULT_ACCEL_RAD_S2", "DEFAULT_SPEED_RAD_S", "JointTracker", "ReferenceStreamer"]

DEFAULT_SPEED_RAD_S = 0.5  #: default speed limit of a GUI move
DEFAULT_ACCEL_RAD_S2 = 2.0  #: default acceleration limit of a GUI move
_ARRIVED_RAD = 1e-9


@dataclass
class JointTracker:
    """A velocity- and acceleration-limited follower of a target (pure; no clock).

    :ivar q: the reference position (rad).
    :ivar v: the reference velocity (rad/s).
    :ivar target: where the reference goes (rad).
    :ivar v_max: speed limit (rad/s, > 0).
    :ivar a_max: acceleration limit (rad/s², > 0).
    """

    q: float
    v: float = 0.0
    target: float = math.nan
    v_max: float = DEFAULT_SPEED_RAD_S
    a_max: float = DEFAULT_ACCEL_RAD_S2

    def __post_init__(self) -> None:
        if math.isnan(self.target):
            self.target = self.q

    @property
    def moving(self) -> bool:
        """Not yet at rest on the target."""
        return self.v != 0.0 or self.q != self.target

    def hold(self, q: float) -> None:
        """Stop at ``q`` at once (the target becomes ``q``)."""
        self.q = self.target = float(q)
        self.v = 0.0

    def step(self, dt: float) -> float:
        """Advance by ``dt`` seconds; return the new reference position.

        Discrete braking: choosing the velocity ``m·a·dt`` now and ``(m-1)·a·dt, ...`` in
        the next steps covers ``a·dt²·m(m+1)/2``; the fastest ``m`` that still stops
        within the distance left is the speed allowed (and one step never passes the
        target).
        """
        e = self.target - self.q
        a_dt = self.a_max * dt
        if abs(e) <= _ARRIVED_RAD and abs(self.v) <= a_dt:
            self.q, self.v = self.target, 0.0
            return self.q
        m = math.sqrt(0.25 + 2.0 * abs(e) / (a_dt * dt)) - 0.5
        reachable = min(self.v_max, m * a_dt, abs(e) / dt)
        v_des = math.copysign(reachable, e)
        self.v += max(-a_dt, min(a_dt, v_des - self.v))
        self.q += self.v * dt
        return self.q


class _Measured:
    """Measured link positions and brake states of some joints from the latest
    MOTOR_STATUS (the row index is rebuilt only when the records change)."""

    def __init__(self, client: MarmClient) -> None:
        self.client = client
        self._records: Any = None
        self._rows: dict[int, int] = {}

    def read(self, ids: Iterable[int]) -> dict[int, tuple[float, int]]:
        """``{id: (position_rad, brake_status)}`` of the joints found in the telemetry."""
        t = self.client.motor_status()
        if t is None:
            return {}
        rec = t.records
        if rec is not self._records:
            self._rows = {int(m): k for k, m in enumerate(rec["motor_id"])}
            self._records = rec
        pos, brake = rec["link_position_rad"], rec["brake_status"]
        out: dict[int, tuple[float, int]] = {}
        for i in ids:
            k = self._rows.get(i)
            if k is not None:
                out[i] = (float(pos[k]), int(brake[k]) & 0b11)
        return out


class ReferenceStreamer:
    """Streams the references of some started joints at the client's period.

    :param client: a connected client whose motors are started (position or impedance).
    :param ids: the joints to stream (every one in each message).
    :param limits: optional ``{id: (low_rad, high_rad)}``: targets are clamped to them.
    :param on_error: called once, from the streaming thread, when a send failed.
    :raises MarmError: a joint has no telemetry yet (its start position is unknown).
    """

    def __init__(self, client: MarmClient, ids: Iterable[int], *,
                 limits: Mapping[int, tuple[float, float]] | None = None,
                 on_error: Callable[[MarmError], object] | None = None) -> None:
        self.client = client
        self.ids = tuple(sorted(ids))
        self.limits = dict(limits or {})
        self.on_error = on_error
        self.period_s = client.period_s
        self.error: MarmError | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._measured = _Measured(client)
        found = self._measured.read(self.ids)
        missing = [i for i in self.ids if i not in found]
        if missing:
            raise MarmError(f"no telemetry of joint(s) {', '.join(map(str, missing))} yet: "
                            "their position is unknown, nothing was sent")
        self.trackers = {i: JointTracker(found[i][0]) for i in self.ids}
        self._thread: threading.Thread | None = None
        self._stream: ReferenceStream | None = None

    @property
    def sent(self) -> int:
        """References sent so far (the LAST_REF of :meth:`stop` included)."""
        return 0 if self._stream is None else self._stream.sent

    @property
    def late_ticks(self) -> int:
        """Ticks that found their deadline passed (the stream then caught up)."""
        return 0 if self._stream is None else self._stream.late

    @property
    def max_gap_s(self) -> float:
        """The longest time between two sends (a stall shows here; the last interval
        ends with a try the client refused)."""
        return 0.0 if self._stream is None else self._stream.stats().max_gap_s

    # -- control (any thread) ---------------------------------------------------------

    @property
    def running(self) -> bool:
        """The streaming thread runs."""
        t = self._thread
        return t is not None and t.is_alive()

    def start(self) -> None:
        """Start the streaming thread (once)."""
        if self._thread is not None:
            return
        self._thread = threading.Thread(target=self._run, name="marmctl-gui-refs",
                                        daemon=True)
        self._thread.start()

    def set_target(self, joint: int, target_rad: float, *,
                   speed_rad_s: float | None = None) -> float:
        """Send ``joint`` to ``target_rad`` (clamped to its limits) smoothly.

        :returns: the target actually set.
        :raises MarmError: the joint is not streamed, or the target is not finite.
        """
        if joint not in self.trackers:
            raise MarmError(f"joint {joint} is not streamed (streaming: "
                            f"{', '.join(map(str, self.ids))})")
        if not math.isfinite(target_rad):
            raise MarmError(f"joint {joint}: the target must be a finite number")
        lo, hi = self.limits.get(joint, (-math.inf, math.inf))
        target = min(max(float(target_rad), lo), hi)
        with self._lock:
            tr = self.trackers[joint]
            tr.target = target
            if speed_rad_s is not None and speed_rad_s > 0 and math.isfinite(speed_rad_s):
                tr.v_max = float(speed_rad_s)
        return target

    def references(self) -> dict[int, float]:
        """The current reference of every streamed joint."""
        with self._lock:
            return {i: t.q for i, t in self.trackers.items()}

    def targets(self) -> dict[int, float]:
        """The current target of every streamed joint."""
        with self._lock:
            return {i: t.target for i, t in self.trackers.items()}

    def stop(self, *, last_ref: bool = True, timeout_s: float = 2.0) -> None:
        """End the stream: the thread stops and, if ``last_ref`` (and no error ended it),
        sends LAST_REF at the current references (the joints hold there).

        :raises MarmError: the LAST_REF could not be sent (the stream ended anyway).
        """
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout_s)
        if not last_ref or self.error is not None:
            return
        from marmctl.protocol.messages import RefFlag
        from marmctl.protocol.states import ClientState

        if self.client.state != ClientState.MOTORS_CONTROLLED:
            return
        if self._stream is not None:
            self._stream.send(self.references(), RefFlag.LAST_REF)
        else:
            self.client.feed_motors(self.references(), RefFlag.LAST_REF)

    # -- the thread -------------------------------------------------------------------

    def _run(self) -> None:
        from marmctl.control.stream import Reference, ReferenceStream
        from marmctl.protocol.messages import BrakeStatus

        period = self.period_s
        status = self.client.server_status()
        window = status.ref_window if status is not None and status.ref_window else 100
        # the GUI's heap is large: no full garbage collection while streaming
        stream = ReferenceStream(self.client, window=window, full_collections=False)
        self._stream = stream
        released = int(BrakeStatus.RELEASED)

        def next_reference(t: float) -> Reference | None:
            if self._stop.is_set():
                return None  # stop() holds the pose with its LAST_REF
            measured = self._measured.read(self.ids)
            with self._lock:
                refs: dict[int, float] = {}
                for i, tr in self.trackers.items():
                    m = measured.get(i)
                    if m is not None and m[1] != released:
                        tr.hold(m[0])  # braked: follow where it is
                        refs[i] = tr.q
                    else:
                        refs[i] = tr.step(period)
            return Reference(refs)

        try:
            with stream:
                stream.control(next_reference)
        except MarmError as exc:
            self.error = exc
            if self.on_error is not None:
                self.on_error(exc)
