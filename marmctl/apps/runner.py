"""The use cases as jobs on a :class:`~marmctl.client.MarmClient`: the streaming loop, the
trajectory generator and gravity compensation (paper section 4, figures 9 and 10).

Theory of operation
===================

Every job follows the paper's figure 6 and is built on the client API only: connect (if
the client is not connected yet), retrieve the slave info, start the motors, release the
brakes, stream references at the period, LAST_REF, engage the brakes, stop the motors.
Each step is logged (:class:`~marmctl.procedures.report.StepLog`) so a job ends with a
step-by-step report, and any failure on the way runs :func:`stop_procedure` (hold with a
LAST_REF, brakes engaged, motors stopped, both checked in the telemetry) before the job
returns its report. Expected failures (a NACK, a timeout, a safety stop of the server)
end up in the report (``report.error`` / ``report.exception``), not as exceptions;
:class:`KeyboardInterrupt` runs the stop procedure and propagates.

:class:`ReferenceStream` is the one streaming loop of all jobs. It sends, then sleeps to
the next *absolute* deadline ``start + k * period`` (:class:`~marmctl.client.Rate`:
``time.sleep(deadline - now)``, never a busy spin), at the client's period. The server
stops the robot when the rolling mean of the reference period (window 100) leaves
2.0-4.44 ms, so a loop that was held up (the machine was busy) catches up on the ticks it
missed (up to ``max_lag_periods``), which keeps the long-run rate -- and the server's
rolling mean -- at ``1 / period``. It catches up *gradually*: two references are never
closer than :data:`CATCH_UP_MIN_INTERVAL_S` (0.99 x 2.0 ms) nor than 55 % of the period,
because a burst of back-to-back references would make the rolling mean of the window
that follows the hold-up too fast (at a 2 ms period any burst trips the server). At a
2 ms period there is next to no room to catch up: the stream then runs a little late
(at most ``max_lag_periods``, then the missed ticks are skipped).

While streaming, the calling thread tries SCHED_FIFO (falls back silently), the
interpreter's switch interval is shortened and the long-lived heap is frozen out of the
garbage collector (a full collection of a big heap stops every thread for tens of
milliseconds); all three are undone at the end.
:meth:`ReferenceStream.stats` gives the figures of the stream as the server sees them:
the rolling-mean rate (min/max over the run, same window as the server), the longest gap.

Joint ids are drive ids; references are numpy ``MOTOR_REF_DTYPE`` records built by
:class:`RefBuilder` (positions clamped to the URDF limits, torques to the effort limits:
the server refuses a whole message with one value out of range).

Tracking error (trajectory). Two figures per joint, both max and RMS:

* ``tracking`` -- the drive's: the position reference the drive applies
  (``position_ref_fb_rad``) minus the measured link position, both from the same
  telemetry record (same cycle). This is the controller's tracking error.
* ``end_to_end`` -- the reference the job sent last minus the latest measured position:
  it adds the loop latency (client -> server -> RPDO -> drive -> TPDO -> server -> client,
  3-6 cycles), about ``velocity x latency`` more.
"""

from __future__ import annotations

import contextlib
import functools
import gc
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from marmctl.apps.gravity import GravityCompensation, Phase
from marmctl.apps.model import JointLimits, RobotModel
from marmctl.apps.trajectory import TrackingStats, TrajectoryPlan
from marmctl.client import MarmClient
from marmctl.control.motor_state import MotorSnapshot, snapshot, wait_for
from marmctl.control.stop_procedure import stop_procedure
from marmctl.errors import MarmError, MotionRefused, SafetyStop
from marmctl.procedures.report import StepFailed, StepLog, StepResult, render_steps
from marmctl.protocol.messages import (
    MOTOR_REF_DTYPE,
    PERIOD_MAX_S,
    PERIOD_MIN_S,
    AuxOp,
    BrakeStatus,
    ControlMode,
    FaultBits,
    MessageType,
    RefFlag,
    SafetyEvent,
    make_records,
)
from marmctl.protocol.states import ClientState

if TYPE_CHECKING:
    from rich.console import RenderableType

    from marmctl.apps.usecase_config import GravityConfig, TrajectoryConfig
    from marmctl.protocol.session import SafetyEventReceived

__all__ = [
    "GravityReport",
    "JobProgress",
    "MotorSnapshot",
    "ProgressCallback",
    "RefBuilder",
    "ReferenceStream",
    "ReleaseOutcome",
    "StreamStats",
    "TorqueOutcome",
    "TrajectoryReport",
    "check_plan",
    "interrupt_event",
    "prepare_client",
    "realtime_scope",
    "release_brakes_unconfirmed",
    "run_gravity_comp",
    "run_trajectory",
    "snapshot",
    "stop_procedure",
    "torque_trajectory",
    "wait_for",
]

Records = npt.NDArray[np.void]
FloatArray = npt.NDArray[np.float64]

#: Position references stay this far inside the URDF limits.
JOINT_LIMIT_MARGIN_RAD = 1e-3
#: The allowed reference rate (the server's safety band).
RATE_MIN_HZ = 1.0 / PERIOD_MAX_S
RATE_MAX_HZ = 1.0 / PERIOD_MIN_S
#: Catching up, two references are never closer than this (the server allows a rolling
#: mean down to 2.0 ms minus 2 %).
CATCH_UP_MIN_INTERVAL_S = 0.99 * PERIOD_MIN_S
#: ... nor closer than this fraction of the period.
CATCH_UP_MIN_FRACTION = 0.55
#: Progress callbacks are called at most this often (and at every phase change).
PROGRESS_INTERVAL_S = 0.1
_FIFO_PRIORITY = 20
_SWITCH_INTERVAL_S = 0.0005


# --------------------------------------------------------------------------- progress
@dataclass(frozen=True)
class JobProgress:
    """Where a job is, for a live display.

    :ivar job: ``"trajectory"``, ``"gravity-comp"``, ``"gmv"``.
    :ivar phase: ``"homing"``, ``"trajectory 1/3"``, ``"ramp_down"``, ...
    :ivar t_s: time since the motion started.
    :ivar total_s: the planned duration (None: until interrupted).
    :ivar values: figures so far (``max_error_rad``, ``drift_rad``, ``rate_hz``).
    """

    job: str
    phase: str
    t_s: float
    total_s: float | None
    values: Mapping[str, float] = field(default_factory=dict)


ProgressCallback = Callable[[JobProgress], None]


class _Throttle:
    def __init__(self, callback: ProgressCallback | None) -> None:
        self.callback = callback
        self._last = -math.inf
        self._phase = ""

    def __call__(self, job: str, phase: str, t_s: float, total_s: float | None,
                 values: Callable[[], Mapping[str, float]], force: bool = False) -> None:
        if self.callback is None:
            return
        if not force and phase == self._phase and t_s - self._last < PROGRESS_INTERVAL_S:
            return
        self._last, self._phase = t_s, phase
        self.callback(JobProgress(job, phase, t_s, total_s, dict(values())))


# --------------------------------------------------------------------------- streaming
@dataclass(frozen=True)
class StreamStats:
    """Figures of one reference stream.

    :ivar rolling_min_hz: the lowest rolling-mean reference rate over the stream (mean
        over ``rolling_window`` consecutive intervals, like the server's check; the
        whole stream if shorter).
    :ivar max_gap_s: the longest time between two references (the last one may be a try
        the client refused after a safety stop: a hold-up that made the server stop).
    :ivar late: ticks that found their deadline passed (the loop then caught up).
    :ivar overruns: ticks skipped because the loop was too far behind.
    :ivar realtime: SCHED_FIFO was obtained for the streaming thread.
    """

    period_s: float
    sent: int
    duration_s: float
    mean_period_s: float
    rolling_window: int
    rolling_min_hz: float
    rolling_max_hz: float
    max_gap_s: float
    late: int
    overruns: int
    realtime: bool
    period_p99_s: float = 0.0  #: the 99th percentile of the intervals between references

    def within(self, low_hz: float = RATE_MIN_HZ, high_hz: float = RATE_MAX_HZ) -> bool:
        """The rolling-mean rate stayed within ``low_hz..high_hz`` (default 225-500 Hz)."""
        if self.sent < 2:
            return True
        return low_hz <= self.rolling_min_hz and self.rolling_max_hz <= high_hz

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready figures."""
        return {
            "period_s": self.period_s, "sent": self.sent, "duration_s": self.duration_s,
            "mean_period_s": self.mean_period_s, "rolling_window": self.rolling_window,
            "rolling_min_hz": self.rolling_min_hz, "rolling_max_hz": self.rolling_max_hz,
            "max_gap_s": self.max_gap_s, "late": self.late, "overruns": self.overruns,
            "realtime": self.realtime, "within_band": self.within(),
            "period_p99_s": self.period_p99_s,
        }


class ReferenceStream:
    """Stream references at the client's period, to absolute deadlines.

    Use it as a context manager around the loop (see the module docstring for what
    entering and leaving do)::

        with ReferenceStream(client) as stream:
            for k in range(n):
                stream.send(records)          # MULTI_REF
                stream.wait()                 # to the next deadline
            stream.send(records, RefFlag.LAST_REF)

    :param client: a client in Motors Started / Controlled.
    :param window: the rolling-mean window of :meth:`stats` (the server's is 100).
    :param max_lag_periods: how far behind the loop may fall and still catch up.
    :param realtime: try SCHED_FIFO, a short switch interval and a frozen GC heap.
    :param clock: a monotonic clock (tests pass a fake one).
    :param sleep: the sleep function (tests pass a fake one).
    :raises ValueError: a window < 2.
    """

    def __init__(self, client: MarmClient, *, window: int = 100,
                 max_lag_periods: float = 25.0, realtime: bool = True,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        if window < 2:
            raise ValueError(f"window must be >= 2, got {window}")
        self._clock = clock
        self._sleep = sleep
        self.client = client
        self.period_s = client.period_s
        self.window = window
        self.max_lag_periods = max_lag_periods
        self.realtime = realtime
        self.min_interval_s = min(self.period_s, max(CATCH_UP_MIN_INTERVAL_S,
                                                     CATCH_UP_MIN_FRACTION * self.period_s))
        self._sent: list[float] = []
        self._refused: list[float] = []  #: tries the client refused (SafetyStop)
        self._t0 = clock()
        self._tick = 0
        self._last_send = -math.inf
        self.late = 0  #: ticks that found their deadline passed
        self.overruns = 0  #: ticks skipped (the loop fell more than max_lag_periods behind)
        self._fifo = False
        self._restore: list[Callable[[], None]] = []
        self.last_refs: Records | None = None  #: the last records sent

    # -- life cycle
    def __enter__(self) -> ReferenceStream:
        if self.realtime:
            self._fifo = _try_fifo(self._restore)
            old = sys.getswitchinterval()
            sys.setswitchinterval(min(old, _SWITCH_INTERVAL_S))
            self._restore.append(lambda: sys.setswitchinterval(old))
            gc.freeze()
            self._restore.append(gc.unfreeze)
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        while self._restore:
            with contextlib.suppress(Exception):
                self._restore.pop()()

    def start(self) -> None:
        """(Re)start the schedule from now (``__enter__`` does it)."""
        self._t0 = self._clock()
        self._tick = 0

    # -- the loop
    def now(self) -> float:
        """Seconds since the stream started."""
        return self._clock() - self._t0

    def send(self, refs: Records, flag: RefFlag = RefFlag.MULTI_REF) -> None:
        """Stream one SET_MOTOR_REFS (never waits).

        :raises SafetyStop: the server stopped the robot.
        :raises NotAliveError: the server is not alive.
        :raises IllegalTransition: references are not allowed in the client state.
        :raises MessageError: bad records.
        """
        try:
            self.client.feed_motors(refs, flag)
        except SafetyStop:
            # the time of this try ends the last interval of the figures: a hold-up of
            # this process right after the last reference sent is then seen as one
            self._refused.append(self._clock())
            raise
        now = self._clock()
        self._sent.append(now)
        self._last_send = now
        self.last_refs = refs

    def wait(self) -> None:
        """Sleep to the next absolute deadline ``start + k * period``.

        Late: no sleep, except to keep :attr:`min_interval_s` since the last reference
        (a gradual catch-up); more than ``max_lag_periods`` late: the missed ticks are
        skipped (:attr:`overruns`).
        """
        self._tick += 1
        period = self.period_s
        now = self._clock()
        deadline = self._t0 + self._tick * period
        lag = now - deadline
        if lag > self.max_lag_periods * period:
            missed = math.floor(lag / period)
            self._tick += missed
            self.overruns += missed
            deadline += missed * period
        if now > deadline:
            self.late += 1
        wake = max(deadline, self._last_send + self.min_interval_s)
        if wake > now:
            self._sleep(wake - now)

    @property
    def ticks(self) -> int:
        """Deadlines passed so far (skipped ones included): ``t = ticks * period``."""
        return self._tick

    # -- figures
    def stats(self) -> StreamStats:
        """The figures of the stream so far (the intervals end with the last try, sent
        or refused after a safety stop)."""
        sent = np.sort(np.asarray(self._sent + self._refused, dtype=float))
        n = len(self._sent)
        if len(sent) < 2:
            return StreamStats(self.period_s, n, 0.0, 0.0, self.window, 0.0, 0.0, 0.0,
                               self.late, self.overruns, self._fifo)
        intervals = np.diff(sent)
        w = min(self.window, len(intervals))
        csum = np.concatenate(([0.0], np.cumsum(intervals)))
        rolling = (csum[w:] - csum[:-w]) / w
        return StreamStats(
            period_s=self.period_s, sent=n, duration_s=float(sent[-1] - sent[0]),
            mean_period_s=float(intervals.mean()), rolling_window=w,
            rolling_min_hz=float(1.0 / rolling.max()),
            rolling_max_hz=float(1.0 / max(rolling.min(), 1e-9)),
            max_gap_s=float(intervals.max()), late=self.late,
            overruns=self.overruns, realtime=self._fifo,
            period_p99_s=float(np.percentile(intervals, 99)))


@contextlib.contextmanager
def realtime_scope() -> Iterator[bool]:
    """Run the block with SCHED_FIFO for the calling thread (if the system allows it).

    Threads started inside the block inherit the policy (POSIX): connect a
    :class:`~marmctl.client.MarmClient` inside it and its receive thread is realtime
    too. That matters on a busy machine: an ordinary thread of the process that holds
    the interpreter lock when the kernel preempts it for another process holds up every
    realtime thread of the process (priority inversion), and the reference stream
    stutters. Yields whether FIFO was obtained; the old policy is restored at the end.
    """
    restore: list[Callable[[], None]] = []
    got = _try_fifo(restore)
    try:
        yield got
    finally:
        for undo in reversed(restore):
            with contextlib.suppress(Exception):
                undo()


def connect_realtime(client: MarmClient, period_s: float | None = None) -> None:
    """``client.connect(period_s)`` inside :func:`realtime_scope` (its receive thread is
    then SCHED_FIFO when the system allows it).

    :raises MarmError: as :meth:`MarmClient.connect`.
    """
    with realtime_scope():
        client.connect(period_s)


def _try_fifo(restore: list[Callable[[], None]]) -> bool:
    """SCHED_FIFO for the calling thread if the system allows it; undo in ``restore``.

    Only the streaming thread: it sleeps between references, so it cannot starve the
    machine. (The client's receive thread stays as it is: it is not ours to change.)
    """
    getter = getattr(os, "sched_getscheduler", None)
    setter = getattr(os, "sched_setscheduler", None)
    if getter is None or setter is None:
        return False
    try:
        policy = getter(0)
        if policy == os.SCHED_FIFO:  # already realtime (maybe higher): keep it
            return True
        param = os.sched_getparam(0)
        setter(0, os.SCHED_FIFO, os.sched_param(_FIFO_PRIORITY))
    except (OSError, ValueError):
        return False
    restore.append(lambda: setter(0, policy, param))
    return True


class RefBuilder:
    """``MOTOR_REF_DTYPE`` records for a fixed set of motors, one message per period.

    :param joint_ids: the motors, in the order of every vector passed to :meth:`build`.
    :param mode: their control mode (as started).
    :param gains: their 5 gains (as started; :meth:`build` may override per message).
    :param limits: URDF limits: positions are clamped inside them (by
        :data:`JOINT_LIMIT_MARGIN_RAD`), velocities and torques to their limits.
    """

    def __init__(self, joint_ids: Sequence[int], mode: ControlMode, gains: Sequence[float],
                 limits: Mapping[int, JointLimits] | None = None) -> None:
        self.joint_ids: tuple[int, ...] = tuple(int(j) for j in joint_ids)
        n = len(self.joint_ids)
        self.mode = ControlMode(mode)
        self._template = make_records(MOTOR_REF_DTYPE, n, motor_id=self.joint_ids,
                                      control_mode=int(self.mode),
                                      gains=np.asarray(gains, dtype=float))
        lim = limits or {}
        inf = math.inf
        self._lo = np.array([lim[j].lower_rad + JOINT_LIMIT_MARGIN_RAD if j in lim else -inf
                             for j in self.joint_ids])
        self._hi = np.array([lim[j].upper_rad - JOINT_LIMIT_MARGIN_RAD if j in lim else inf
                             for j in self.joint_ids])
        self._vmax = np.array([lim[j].velocity_rad_s if j in lim else inf
                               for j in self.joint_ids])
        self._tmax = np.array([lim[j].effort_Nm if j in lim else inf for j in self.joint_ids])

    def build(self, positions: npt.ArrayLike, velocities: npt.ArrayLike | None = None,
              torques: npt.ArrayLike | None = None, gains: npt.ArrayLike | None = None,
              aux_op: AuxOp = AuxOp.NONE) -> Records:
        """One message's records (a new array); ``gains``: 5 for every motor or one row
        of 5 per motor.

        :raises ValueError: a vector of the wrong length.
        """
        rec = self._template.copy()
        rec["position_ref_rad"] = np.clip(np.asarray(positions, dtype=float), self._lo,
                                          self._hi)
        if velocities is not None:
            rec["velocity_ref_rad_s"] = np.clip(np.asarray(velocities, dtype=float),
                                                -self._vmax, self._vmax)
        if torques is not None:
            rec["torque_ref_Nm"] = np.clip(np.asarray(torques, dtype=float), -self._tmax,
                                           self._tmax)
        if gains is not None:
            rec["gains"] = np.asarray(gains, dtype=float)
        if aux_op != AuxOp.NONE:
            rec["aux_op"] = int(aux_op)
        return rec


# --------------------------------------------------------------------------- telemetry
def prepare_client(client: MarmClient, period_s: float, joints: Sequence[int],
                   timeout_s: float = 3.0) -> MotorSnapshot:
    """Figure 6 up to Slaves Mapped: connect (if needed) at ``period_s``, set the period
    (if it differs), retrieve the slave info, wait for telemetry of every joint.

    :raises MarmError: a command failed (timeout, NACK, not alive ...).
    :raises StepFailed: no telemetry of some joint within ``timeout_s``.
    """
    if client.state == ClientState.IDLE:
        connect_realtime(client, period_s)
    elif not math.isclose(client.period_s, period_s, rel_tol=0.0, abs_tol=1e-9):
        client.set_period(period_s)
    if client.state == ClientState.CONNECTED or client.slaves is None:
        client.retrieve_slave_info()
    snap = wait_for(client, lambda s: all(j in s.positions for j in joints), timeout_s)
    if snap is None or not all(j in snap.positions for j in joints):
        have = sorted(snap.positions) if snap is not None else []
        missing = [j for j in joints if j not in have]
        raise StepFailed(f"no telemetry for joint(s) {missing} within {timeout_s:g} s")
    return snap


# --------------------------------------------------------------------------- safety
class _SafetyLog:
    """Collects the SAFETY_EVENTs received while a job runs."""

    def __init__(self, client: MarmClient) -> None:
        self.client = client
        self.events: list[SafetyEvent] = []
        self._lock = threading.Lock()

    def __enter__(self) -> _SafetyLog:
        self.client.register_handler(MessageType.SAFETY_EVENT, self._on_event)
        return self

    def __exit__(self, *exc: object) -> None:
        self.client.unregister_handler(MessageType.SAFETY_EVENT, self._on_event)

    def _on_event(self, ev: SafetyEventReceived) -> None:
        with self._lock:
            self.events.append(ev.event)

    def lines(self) -> list[str]:
        with self._lock:
            return [f"{e.cause.name} ({e.action.name}): {e.detail}" for e in self.events]


def _server_figures(client: MarmClient) -> dict[str, float]:
    """The server's counters now (GET_SERVER_STATUS; the last periodic status if that
    fails)."""
    try:
        st = client.get_server_status()
    except MarmError:
        st = client.server_status()  # type: ignore[assignment]
    if st is None:
        return {}
    return {"rate_violations": st.rate_violations, "comm_breaks": st.comm_breaks,
            "refs_received": st.refs_received, "refs_rejected": st.refs_rejected,
            "ref_period_mean_s": st.ref_period_mean_s, "overruns": st.overruns}


def _delta(after: Mapping[str, float], before: Mapping[str, float]) -> dict[str, float]:
    out: dict[str, float] = {}
    for key, value in after.items():
        if key in before and key != "ref_period_mean_s":
            out[key] = value - before[key]
        else:
            out[key] = value
    return out


def _fault_names(bits: int) -> str:
    return "|".join(f.name or "" for f in FaultBits if bits & f) or "0"


# --------------------------------------------------------------------------- reports
@dataclass
class _JobReport:
    """What both job reports share."""

    steps: list[StepResult] = field(default_factory=list)
    stream: StreamStats | None = None
    server: dict[str, float] = field(default_factory=dict)
    safety_events: list[str] = field(default_factory=list)
    fault_bits: dict[int, int] = field(default_factory=dict)
    error: str | None = None
    exception: BaseException | None = field(default=None, repr=False)
    interrupted: bool = False
    stopped_safely: bool = True

    @property
    def ok(self) -> bool:
        """No error, no safety event, every step passed, the rate stayed in band."""
        return (self.error is None and not self.safety_events and self.stopped_safely
                and all(s.passed for s in self.steps)
                and (self.stream is None or self.stream.within()))

    def _common(self) -> dict[str, Any]:
        return {
            "ok": self.ok, "error": self.error, "interrupted": self.interrupted,
            "stopped_safely": self.stopped_safely,
            "stream": self.stream.to_dict() if self.stream is not None else None,
            "server": self.server, "safety_events": self.safety_events,
            "fault_bits": {str(k): v for k, v in self.fault_bits.items()},
            "steps": [s.to_dict() for s in self.steps],
        }

    def _render_common(self) -> list[RenderableType]:
        from rich.text import Text

        parts: list[RenderableType] = [render_steps(self.steps, title="steps")]
        s = self.stream
        if s is not None:
            style = "green" if s.within() else "red"
            parts.append(Text(
                f"reference stream: {s.sent} refs in {s.duration_s:.2f} s, rolling mean "
                f"{s.rolling_min_hz:.1f}-{s.rolling_max_hz:.1f} Hz (window "
                f"{s.rolling_window}; allowed {RATE_MIN_HZ:.0f}-{RATE_MAX_HZ:.0f}), longest "
                f"gap {s.max_gap_s * 1e3:.1f} ms, SCHED_FIFO {'yes' if s.realtime else 'no'}",
                style=style))
        if self.server:
            parts.append(Text(
                f"server: rate violations {self.server.get('rate_violations', 0):.0f}, comm "
                f"breaks {self.server.get('comm_breaks', 0):.0f}, refs rejected "
                f"{self.server.get('refs_rejected', 0):.0f}"))
        for line in self.safety_events:
            parts.append(Text(f"safety event: {line}", style="red"))
        for jid, bits in sorted(self.fault_bits.items()):
            parts.append(Text(f"fault bits seen on {jid}: {_fault_names(bits)}",
                              style="yellow"))
        if self.error:
            parts.append(Text(f"error: {self.error}", style="bold red"))
        verdict = "PASSED" if self.ok else "FAILED"
        parts.append(Text(verdict + (" (interrupted)" if self.interrupted else ""),
                          style="bold green" if self.ok else "bold red"))
        return parts


@dataclass
class TrajectoryReport(_JobReport):
    """The report of :func:`run_trajectory`.

    :ivar tracking: the drive's tracking error (``TrackingStats.summary()``: max and
        RMS, overall and per joint), see the module docstring.
    :ivar end_to_end: the sent reference minus the latest measured position.
    :ivar final_error_rad: per joint ``target - measured`` after the settle time.
    """

    config_path: str = ""
    joint_ids: tuple[int, ...] = ()
    control_mode: str = ""
    gains: tuple[float, ...] = ()
    period_s: float = 0.0
    plan_duration_s: float = 0.0
    samples_planned: int = 0
    samples_sent: int = 0
    repetitions: int = 0
    tracking: dict[str, Any] = field(default_factory=dict)
    end_to_end: dict[str, Any] = field(default_factory=dict)
    final_error_rad: dict[int, float] = field(default_factory=dict)

    @property
    def max_error_rad(self) -> dict[int, float]:
        """Per joint max drive tracking error (rad)."""
        joints = self.tracking.get("joints", {})
        return {int(j): float(v["max_abs_error_rad"]) for j, v in joints.items()}

    @property
    def rms_error_rad(self) -> dict[int, float]:
        """Per joint RMS drive tracking error (rad)."""
        joints = self.tracking.get("joints", {})
        return {int(j): float(v["rms_error_rad"]) for j, v in joints.items()}

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict."""
        return {
            "job": "trajectory", "config": self.config_path,
            "joint_ids": list(self.joint_ids), "control_mode": self.control_mode,
            "gains": list(self.gains), "period_s": self.period_s,
            "plan_duration_s": self.plan_duration_s, "repetitions": self.repetitions,
            "samples_planned": self.samples_planned, "samples_sent": self.samples_sent,
            "tracking": _str_keys(self.tracking), "end_to_end": _str_keys(self.end_to_end),
            "final_error_rad": {str(k): v for k, v in self.final_error_rad.items()},
            **self._common(),
        }

    def render(self) -> RenderableType:
        """A rich renderable: the per-joint errors, the stream figures, the steps."""
        from rich.console import Group
        from rich.table import Table

        table = Table(title=f"trajectory: tracking error per joint ({self.control_mode}, "
                      f"gains {list(self.gains)}, {self.period_s * 1e3:g} ms)",
                      title_justify="left")
        for col in ("joint", "max (mrad)", "RMS (mrad)", "end-to-end max (mrad)",
                    "final (mrad)"):
            table.add_column(col, justify="right")
        e2e = self.end_to_end.get("joints", {})
        for jid in self.joint_ids:
            t = self.tracking.get("joints", {}).get(jid, {})
            e = e2e.get(jid, {})
            table.add_row(str(jid), _mrad(t.get("max_abs_error_rad")),
                          _mrad(t.get("rms_error_rad")), _mrad(e.get("max_abs_error_rad")),
                          _mrad(self.final_error_rad.get(jid)))
        return Group(table, *self._render_common())


@dataclass
class GravityReport(_JobReport):
    """The report of :func:`run_gravity_comp`.

    :ivar drift_rad: per joint max ``|q - q0|`` while compensating at zero gains
        (``q0``: the pose when the gains reached zero).
    :ivar compensating_s: how long the gains were zero.
    :ivar gravity: the gravity torque was sent (False: the "arm falls" check).
    """

    config_path: str = ""
    joint_ids: tuple[int, ...] = ()
    gains: tuple[float, ...] = ()
    period_s: float = 0.0
    ramp_time_s: float = 0.0
    duration_s: float | None = None
    gravity: bool = True
    compensating_s: float = 0.0
    drift_rad: dict[int, float] = field(default_factory=dict)
    final_offset_rad: dict[int, float] = field(default_factory=dict)
    max_torque_Nm: dict[int, float] = field(default_factory=dict)
    phases: list[tuple[str, float]] = field(default_factory=list)

    @property
    def max_drift_rad(self) -> float:
        """The largest drift of any joint (rad)."""
        return max(self.drift_rad.values(), default=0.0)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict."""
        return {
            "job": "gravity-comp", "config": self.config_path,
            "joint_ids": list(self.joint_ids), "gains": list(self.gains),
            "period_s": self.period_s, "ramp_time_s": self.ramp_time_s,
            "duration_s": self.duration_s, "gravity": self.gravity,
            "compensating_s": self.compensating_s, "max_drift_rad": self.max_drift_rad,
            "drift_rad": {str(k): v for k, v in self.drift_rad.items()},
            "final_offset_rad": {str(k): v for k, v in self.final_offset_rad.items()},
            "max_torque_Nm": {str(k): v for k, v in self.max_torque_Nm.items()},
            "phases": [{"phase": p, "t_s": t} for p, t in self.phases],
            **self._common(),
        }

    def render(self) -> RenderableType:
        """A rich renderable: drift per joint, the stream figures, the steps."""
        from rich.console import Group
        from rich.table import Table

        what = "gravity torque ON" if self.gravity else "gravity torque OFF"
        table = Table(title=f"gravity compensation ({what}): drift at zero stiffness and "
                      f"damping over {self.compensating_s:.2f} s", title_justify="left")
        for col in ("joint", "max drift (mrad)", "max |gravity torque| (Nm)"):
            table.add_column(col, justify="right")
        for jid in self.joint_ids:
            table.add_row(str(jid), _mrad(self.drift_rad.get(jid)),
                          f"{self.max_torque_Nm.get(jid, 0.0):.2f}")
        return Group(table, *self._render_common())


def _mrad(value: float | None) -> str:
    return "-" if value is None else f"{value * 1e3:.2f}"


def _str_keys(summary: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(summary)
    if "joints" in out:
        out["joints"] = {str(k): v for k, v in out["joints"].items()}
    return out


# --------------------------------------------------------------------------- trajectory
def check_plan(client: MarmClient, plan: TrajectoryPlan) -> None:
    """The shared check (:attr:`MarmClient.motion_limits`) of every segment of a plan:
    its end inside the joint limits, its peak speed under the velocity limits.

    :raises MotionRefused: every problem, segment by segment, before anything moves.
    """
    limits = client.motion_limits
    problems: list[str] = []
    for k, seg in enumerate(plan.segments):
        q0 = dict(zip(plan.joint_ids, seg.q0.tolist(), strict=True))
        q1 = dict(zip(plan.joint_ids, seg.q1.tolist(), strict=True))
        found = limits.target_problems(q1) + limits.profile_problems(q0, q1, seg.duration_s)
        problems += [f"{seg.kind} segment {k}: {p}" for p in found]
    if problems:
        raise MotionRefused("trajectory plan", problems, "nothing was moved")


def run_trajectory(client: MarmClient, cfg: TrajectoryConfig,
                   progress: ProgressCallback | None = None, *,
                   stop_event: threading.Event | None = None,
                   settle_s: float = 0.5) -> TrajectoryReport:
    """The joint-space trajectory generator (paper section 4) on a client.

    From the measured pose a quintic move to the homing pose, then ``repeat_trj`` times
    homing -> trajectory -> homing, streamed as MULTI_REF at the configured period
    (LAST_REF at the end), with the configured control mode and gains (and the gravity
    torque of the reference pose as feed-forward when ``model.gravity_feedforward``);
    LEDs of ``slave_id_led`` on during the motion; brakes released before, engaged
    after; motors stopped.

    :param client: a client, connected or not (it is connected at the configured period
        and the slaves are retrieved when needed). It stays connected.
    :param cfg: the loaded configuration (:func:`~marmctl.apps.load_trajectory_config`).
    :param progress: called with a :class:`JobProgress` about 10 times a second.
    :param stop_event: set it (Ctrl-C) to end the motion early: the current reference
        is sent as LAST_REF, then brakes and motors as usual (``report.interrupted``).
    :param settle_s: after the last reference, wait this long before measuring the
        final error.
    :returns: the report; expected failures are in it (``error``), after the stop
        procedure ran.
    :raises KeyboardInterrupt: after the stop procedure.
    """
    ids = cfg.joint_ids
    report = TrajectoryReport(config_path=str(cfg.source_path), joint_ids=ids,
                              control_mode=cfg.control_mode.name.lower(),
                              gains=tuple(cfg.gains), period_s=cfg.period_s,
                              repetitions=cfg.repeat_trj)
    log = StepLog()
    report.steps = log.steps
    throttle = _Throttle(progress)
    model = (RobotModel.from_urdf(cfg.model.urdf_path) if cfg.model.gravity_feedforward
             else None)
    builder = RefBuilder(ids, cfg.control_mode, cfg.gains, cfg.joint_limits)
    hold: Records | None = None
    leds_on = False
    before: dict[str, float] = {}
    with _SafetyLog(client) as safety:
        try:
            with log.step(f"connect and retrieve the slave info ({cfg.period_ms:g} ms)",
                          "prepare"):
                snap = prepare_client(client, cfg.period_s, ids)
            before = _server_figures(client)
            plan = TrajectoryPlan.from_config(cfg, snap.positions)
            report.plan_duration_s = plan.duration_s
            report.samples_planned = plan.n_samples
            with log.step("check the plan against the URDF joint and velocity limits",
                          "plan") as st:
                check_plan(client, plan)
                st.message = (f"{len(plan.segments)} segments, {plan.duration_s:.2f} s, "
                              f"{plan.n_samples} references")
            if not log.ok:
                return report
            with log.step(f"start motors ({report.control_mode}, gains {list(cfg.gains)})",
                          "start_motors"):
                client.start_motors({j: (cfg.control_mode, cfg.gains) for j in ids})
            if cfg.led_ids:
                with log.step(f"LEDs on {list(cfg.led_ids)}", "set_leds"):
                    client.set_leds(cfg.led_ids, True)
                    leds_on = True
            start_q = snap.vector(snap.positions, ids)
            with log.step("release brakes", "release_brakes") as st:
                hold = builder.build(start_q, torques=_feedforward(model, snap.positions,
                                                                   ids, start_q))
                # hold the measured pose (with the gravity feed-forward) while they open
                client.feed_motors(hold, RefFlag.LAST_REF)
                client.release_brakes(ids)
                st.message = "brake status RELEASED on every joint"
            with log.step(f"stream {plan.n_samples} references ({plan.duration_s:.1f} s, "
                          f"{cfg.repeat_trj} round trips)", "stream") as st:
                hold = _stream_trajectory(client, plan, builder, model, report, throttle,
                                          stop_event)
                st.message = (f"max tracking error {report.tracking['max_abs_error_rad']:.4f}"
                              f" rad, RMS {report.tracking['rms_error_rad']:.4f} rad")
                if report.interrupted:
                    st.message += " (interrupted)"
            with log.step("settle and measure the final error", "settle") as st:
                time.sleep(settle_s)
                end = snapshot(client)
                target = plan.state(plan.duration_s)[0] if not report.interrupted else (
                    np.asarray(hold["position_ref_rad"], dtype=float))
                if end is not None:
                    report.final_error_rad = {
                        j: float(target[k] - end.positions[j]) for k, j in enumerate(ids)}
                worst = max((abs(v) for v in report.final_error_rad.values()), default=0.0)
                st.message = f"max final error {worst:.4f} rad"
            with log.step("engage brakes", "engage_brakes"):
                client.engage_brakes(ids)
            with log.step("stop motors", "stop_motors"):
                client.stop_motors()
            if leds_on:
                with log.step("LEDs off", "set_leds"):
                    client.set_leds(cfg.led_ids, False)
                    leds_on = False
        except MarmError as exc:
            report.error = f"{type(exc).__name__}: {exc}"
            report.exception = exc
            report.stopped_safely = stop_procedure(client, log, ids, hold)
        except KeyboardInterrupt:
            report.interrupted = True
            report.stopped_safely = stop_procedure(client, log, ids, hold)
            raise
        finally:
            if leds_on:
                with contextlib.suppress(MarmError):
                    client.set_leds(cfg.led_ids, False)
            report.safety_events = safety.lines()
            report.server = _delta(_server_figures(client), before)
    return report


@contextlib.contextmanager
def _keep_stats(report: _JobReport, stream: ReferenceStream) -> Iterator[None]:
    """``report.stream = stream.stats()`` when the block ends, also by an exception."""
    try:
        yield
    finally:
        report.stream = stream.stats()


def _feedforward(model: RobotModel | None, measured: Mapping[int, float],
                 ids: Sequence[int], q: FloatArray) -> FloatArray | None:
    """The gravity torque at the pose ``q`` of ``ids`` (others: measured), or None."""
    if model is None:
        return None
    pose = dict(measured)
    for k, j in enumerate(ids):
        pose[j] = float(q[k])
    g = model.gravity_torques(pose)
    return np.array([g[model.index(j)] for j in ids], dtype=float)


def _phase_name(plan: TrajectoryPlan, t: float) -> str:
    seg = plan.segments[plan.segment_at(t)]
    if seg.kind == "homing":
        return "homing"
    n = sum(1 for s in plan.segments if s.kind == "trajectory")
    return f"{'to trajectory' if seg.kind == 'trajectory' else 'back to homing'} " \
           f"{seg.repetition}/{n}"


def _stream_trajectory(client: MarmClient, plan: TrajectoryPlan, builder: RefBuilder,
                       model: RobotModel | None, report: TrajectoryReport,
                       throttle: _Throttle, stop_event: threading.Event | None) -> Records:
    """The streaming loop of :func:`run_trajectory`; returns the last records sent."""
    ids = plan.joint_ids
    drive = TrackingStats(ids)
    e2e = TrackingStats(ids)
    faults: dict[int, int] = {}
    last_cycle = -1
    sent_q: FloatArray | None = None
    samples = list(plan)
    last: Records | None = None
    stream = ReferenceStream(client)
    with stream, _keep_stats(report, stream):
        while True:
            sample = samples[min(stream.ticks, len(samples) - 1)]
            snap = snapshot(client)
            if snap is not None and snap.cycle != last_cycle:
                last_cycle = snap.cycle
                q = snap.vector(snap.positions, ids)
                drive.add(snap.vector(snap.ref_feedback, ids), q)
                if sent_q is not None:
                    e2e.add(sent_q, q)
                for j in ids:
                    bits = snap.faults.get(j, 0)
                    if bits:
                        faults[j] = faults.get(j, 0) | bits
            stopping = stop_event is not None and stop_event.is_set()
            is_last = sample.is_last or stopping
            if stopping and last is not None:
                # hold where the reference is now
                positions = np.asarray(last["position_ref_rad"], dtype=float)
                velocities = np.zeros(len(ids))
                report.interrupted = True
            else:
                positions, velocities = sample.positions, sample.velocities
            measured = snap.positions if snap is not None else {}
            rec = builder.build(positions, velocities,
                                _feedforward(model, measured, ids, positions))
            stream.send(rec, RefFlag.LAST_REF if is_last else RefFlag.MULTI_REF)
            last = rec
            sent_q = np.asarray(positions, dtype=float)
            report.samples_sent += 1
            throttle("trajectory", _phase_name(plan, sample.t_s), sample.t_s,
                     plan.duration_s, lambda: {
                         "max_error_rad": float(drive.max_abs_error_rad.max())
                         if drive.samples else 0.0,
                         "rate_hz": 1.0 / stream.period_s})
            if is_last:
                break
            stream.wait()
    report.tracking = drive.summary()
    report.end_to_end = e2e.summary()
    report.fault_bits = faults
    assert last is not None
    return last


# --------------------------------------------------------------------------- gravity
def run_gravity_comp(client: MarmClient, cfg: GravityConfig, duration_s: float | None = None,
                     stop_event: threading.Event | None = None, *, gravity: bool = True,
                     model: RobotModel | None = None,
                     progress: ProgressCallback | None = None,
                     extra_torque: Callable[[float], Mapping[int, float]] | None = None,
                     ) -> GravityReport:
    """Gravity compensation (paper section 4) on a client.

    Motors started in impedance mode with the configured gains; the measured pose held
    (impedance + the gravity torque as feed-forward) while the brakes are released;
    stiffness and damping ramped smoothly to zero while the gravity torques of the
    URDF model at the measured joint positions are sent every period (pure torque
    mode: impedance with zero gains); at the end of the duration, or when
    ``stop_event`` is set (Ctrl-C), the gains are ramped back, the impedance controller
    holds the pose (LAST_REF), the brakes engage and the motors stop.

    :param client: a client, connected or not (see :func:`run_trajectory`).
    :param cfg: the loaded configuration (:func:`~marmctl.apps.load_gravity_config`).
    :param duration_s: time at zero gains; None = ``cfg.duration_s`` (which may be
        None too: until ``stop_event``).
    :param stop_event: set it to end the compensation (the gains ramp back).
    :param gravity: False sends zero torque instead of the gravity torque (everything
        else the same): the arm falls -- the proof that the compensation is real.
    :param model: the controller model (default: from ``cfg.model.urdf_path``); e.g. a
        ``mass_scale`` model to test a wrong one.
    :param progress: called with a :class:`JobProgress` about 10 times a second.
    :param extra_torque: ``f(t) -> {joint: Nm}`` added to the torque references (a
        torque trajectory on top of gravity; ``t`` since the stream started).
    :returns: the report (expected failures in ``error``, after the stop procedure).
    :raises ValueError: no duration and no ``stop_event`` (it would never end).
    :raises KeyboardInterrupt: after the stop procedure.
    """
    duration = cfg.duration_s if duration_s is None else duration_s
    if duration is None and stop_event is None:
        raise ValueError("gravity compensation without a duration needs a stop_event")
    ids = cfg.joints
    report = GravityReport(config_path=str(cfg.source_path), joint_ids=ids,
                           gains=tuple(cfg.gains), period_s=cfg.period_s,
                           ramp_time_s=cfg.ramp_time_s, duration_s=duration, gravity=gravity)
    log = StepLog()
    report.steps = log.steps
    throttle = _Throttle(progress)
    model = model or RobotModel.from_urdf(cfg.model.urdf_path)
    limits = {j: model.joint_limits(j) for j in ids}
    builder = RefBuilder(ids, ControlMode.IMPEDANCE, cfg.gains, limits)
    hold: Records | None = None
    before: dict[str, float] = {}
    with _SafetyLog(client) as safety:
        try:
            with log.step(f"connect and retrieve the slave info ({cfg.period_ms:g} ms)",
                          "prepare"):
                snap = prepare_client(client, cfg.period_s, model.joint_ids)
            before = _server_figures(client)
            with log.step(f"start motors (impedance, gains {list(cfg.gains)})",
                          "start_motors"):
                client.start_motors({j: (ControlMode.IMPEDANCE, cfg.gains) for j in ids})
            with log.step("release brakes", "release_brakes") as st:
                q = snap.vector(snap.positions, ids)
                tau = _gravity_vector(model, snap.positions, ids) if gravity else None
                hold = builder.build(q, np.zeros(len(ids)), tau)
                client.feed_motors(hold, RefFlag.LAST_REF)
                client.release_brakes(ids)
                st.message = "brake status RELEASED on every joint"
            comp = GravityCompensation(model, cfg.gains, cfg.ramp_time_s, duration, ids)
            what = "gravity torques" if gravity else "ZERO torques (gravity switched off)"
            with log.step(f"ramp gains to zero, send {what}, ramp back", "compensate") as st:
                hold = _stream_gravity(client, comp, builder, gravity, report, throttle,
                                       stop_event, extra_torque)
                st.message = (f"max drift {report.max_drift_rad:.4f} rad over "
                              f"{report.compensating_s:.2f} s at zero gains")
                if report.interrupted:
                    st.message += " (stopped early)"
            with log.step("engage brakes", "engage_brakes"):
                client.engage_brakes(ids)
            with log.step("stop motors", "stop_motors"):
                client.stop_motors()
        except MarmError as exc:
            report.error = f"{type(exc).__name__}: {exc}"
            report.exception = exc
            report.stopped_safely = stop_procedure(client, log, ids, hold)
        except KeyboardInterrupt:
            report.interrupted = True
            report.stopped_safely = stop_procedure(client, log, ids, hold)
            raise
        finally:
            report.safety_events = safety.lines()
            report.server = _delta(_server_figures(client), before)
    return report


def _gravity_vector(model: RobotModel, measured: Mapping[int, float],
                    ids: Sequence[int]) -> FloatArray:
    g = model.gravity_torques(measured)
    return np.array([g[model.index(j)] for j in ids], dtype=float)


def _stream_gravity(client: MarmClient, comp: GravityCompensation, builder: RefBuilder,
                    gravity: bool, report: GravityReport, throttle: _Throttle,
                    stop_event: threading.Event | None,
                    extra_torque: Callable[[float], Mapping[int, float]] | None) -> Records:
    """The streaming loop of :func:`run_gravity_comp`; returns the last records sent."""
    ids = comp.joints
    n = len(ids)
    period = client.period_s
    drift = np.zeros(n)
    q0: FloatArray | None = None
    q_last = np.zeros(n)
    tmax = np.zeros(n)
    comp_start = comp_end = None
    faults: dict[int, int] = {}
    phase = None
    stopped = False
    last: Records | None = None
    total = (None if comp.duration_s is None
             else 2 * comp.ramp.ramp_time_s + comp.duration_s)
    stream = ReferenceStream(client)
    with stream, _keep_stats(report, stream):
        snap = snapshot(client)
        assert snap is not None
        comp.start(0.0, snap.positions)
        while True:
            now = stream.ticks * period
            snap = snapshot(client) or snap
            if stop_event is not None and stop_event.is_set() and not stopped:
                stopped = True
                if comp.phase in (Phase.RAMP_DOWN, Phase.COMPENSATING):
                    report.interrupted = True
                comp.stop(now, snap.positions)
            refs = comp.step(now, snap.positions)
            if refs.phase is not phase:
                phase = refs.phase
                report.phases.append((phase.value, now))
            q = snap.vector(snap.positions, ids)
            if refs.phase is Phase.COMPENSATING:
                if q0 is None:
                    q0, comp_start = q.copy(), now
                np.maximum(drift, np.abs(q - q0), out=drift)
                comp_end = now
                q_last = q
            for j in ids:
                bits = snap.faults.get(j, 0)
                if bits:
                    faults[j] = faults.get(j, 0) | bits
            positions = np.array([refs.positions[j] for j in ids])
            g = np.array([refs.torques[j] for j in ids])
            np.maximum(tmax, np.abs(g), out=tmax)
            torques = g if gravity else np.zeros(n)
            if extra_torque is not None:
                extra = extra_torque(now)
                torques = torques + np.array([extra.get(j, 0.0) for j in ids])
            rec = builder.build(positions, np.zeros(n), torques, refs.gains)
            stream.send(rec, RefFlag.LAST_REF if refs.is_last else RefFlag.MULTI_REF)
            last = rec
            figures = {"drift_rad": float(drift.max()), "stiffness": float(refs.gains[0])}
            throttle("gravity-comp", refs.phase.value, now, total,
                     functools.partial(dict, figures))
            if refs.is_last:
                break
            stream.wait()
    if q0 is not None and comp_start is not None and comp_end is not None:
        report.compensating_s = comp_end - comp_start
        report.drift_rad = {j: float(drift[i]) for i, j in enumerate(ids)}
        report.final_offset_rad = {j: float(q_last[i] - q0[i]) for i, j in enumerate(ids)}
    report.max_torque_Nm = {j: float(tmax[i]) for i, j in enumerate(ids)}
    report.fault_bits = faults
    assert last is not None
    return last


@contextlib.contextmanager
def interrupt_event() -> Iterator[threading.Event]:
    """A ``threading.Event`` set by the first Ctrl-C (SIGINT) while the block runs.

    A second Ctrl-C raises :class:`KeyboardInterrupt` as usual. Only in the main
    thread; elsewhere the event is never set by a signal.
    """
    import signal

    event = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield event
        return

    def on_sigint(signum: int, frame: object) -> None:
        if event.is_set():
            raise KeyboardInterrupt
        event.set()

    previous = signal.signal(signal.SIGINT, on_sigint)
    try:
        yield event
    finally:
        signal.signal(signal.SIGINT, previous)


# --------------------------------------------------------------------------- building blocks
@dataclass
class ReleaseOutcome:
    """What :func:`release_brakes_unconfirmed` saw.

    :ivar problem: why the brakes are not released (empty when they are).
    """

    released: bool
    last: Records
    waited_s: float
    references: int
    problem: str = ""


def release_brakes_unconfirmed(client: MarmClient, stream: ReferenceStream,
                               builder: RefBuilder, model: RobotModel | None,
                               measured: Mapping[int, float], timeout_s: float
                               ) -> ReleaseOutcome:
    """Release the brakes without waiting for the brake status (the GMV way, figure 11).

    The aux operation BRAKE_RELEASE rides on the references (the first one at once);
    every period the references hold ``measured`` with the gravity torque of the model
    at the measured pose (none without a model) and repeat the aux op (a level demand:
    a lost datagram changes nothing), while the brake status of ``builder``'s joints is
    watched in the telemetry, up to ``timeout_s``. A safety stop of the server (a brake
    that does not open makes its drive send an EMCY) ends the watch too. The stream
    stays in Motors Controlled (no LAST_REF): the caller goes on streaming.

    :raises MarmError: a reference could not be sent for another reason.
    """
    ids = builder.joint_ids
    n = len(ids)
    hold = np.array([measured[j] for j in ids], dtype=float)

    def torques(pos: Mapping[int, float]) -> FloatArray | None:
        return _gravity_vector(model, pos, ids) if model is not None else None

    last = builder.build(hold, np.zeros(n), torques(measured), aux_op=AuxOp.BRAKE_RELEASE)
    stream.send(last)
    sent = 1
    t0 = time.monotonic()
    while True:
        stream.wait()
        snap = snapshot(client)
        if snap is not None and all(snap.brakes.get(j) == BrakeStatus.RELEASED for j in ids):
            return ReleaseOutcome(True, last, time.monotonic() - t0, sent)
        waited = time.monotonic() - t0
        if waited > timeout_s:
            return ReleaseOutcome(False, last, waited, sent,
                                  _brake_problem(snap, ids, timeout_s))
        pos = snap.positions if snap is not None else measured
        rec = builder.build(hold, np.zeros(n), torques(pos), aux_op=AuxOp.BRAKE_RELEASE)
        try:
            stream.send(rec)
        except SafetyStop as exc:
            return ReleaseOutcome(False, last, time.monotonic() - t0, sent,
                                  f"the server stopped the robot: {exc.reason}")
        last = rec
        sent += 1


def _brake_problem(snap: MotorSnapshot | None, ids: Sequence[int], timeout_s: float) -> str:
    if snap is None:
        return f"no telemetry within {timeout_s:g} s"
    bad = []
    for j in ids:
        status = snap.brakes.get(j)
        if status != BrakeStatus.RELEASED:
            bits = snap.faults.get(j, 0)
            bad.append(f"{j} {status.name if status is not None else 'missing'}"
                       + (f" (fault bits {_fault_names(bits)})" if bits else ""))
    return f"brake status not RELEASED after {timeout_s:g} s: " + ", ".join(bad)


@dataclass
class TorqueOutcome:
    """What :func:`torque_trajectory` did.

    :ivar drift_rad: per joint max ``|q - q0|`` at zero gains.
    """

    last: Records
    drift_rad: dict[int, float]
    compensating_s: float
    interrupted: bool

    @property
    def max_drift_rad(self) -> float:
        """The largest drift (rad)."""
        return max(self.drift_rad.values(), default=0.0)


def torque_trajectory(client: MarmClient, stream: ReferenceStream, builder: RefBuilder,
                      model: RobotModel, start_gains: npt.ArrayLike, ramp_time_s: float,
                      duration_s: float, *, gravity: bool = True,
                      offsets: Mapping[int, tuple[float, float]] | None = None,
                      stop_event: threading.Event | None = None,
                      progress: ProgressCallback | None = None,
                      job: str = "torque-trajectory") -> TorqueOutcome:
    """Pure torque control for a time on an open stream (figure 11's torque trajectory).

    Stiffness and damping of ``builder``'s joints (impedance) ramp smoothly from
    ``start_gains`` (5 gains, or one row of 5 per joint) to zero while the references
    carry the gravity torque at the measured pose (zero when ``gravity`` is False) plus
    ``offsets`` (``{joint: (amplitude_Nm, frequency_Hz)}`` sines, at zero gains only);
    ``duration_s`` at zero gains (or until ``stop_event``); the gains ramp back with
    the pose held where it is; the last reference goes out as LAST_REF.

    :raises MarmError: a reference could not be sent (a safety stop ...).
    :raises ValueError: bad gains or times (see :class:`GravityCompensation`).
    """
    ids = builder.joint_ids
    n = len(ids)
    gains = np.broadcast_to(np.asarray(start_gains, dtype=float), (n, 5)).copy()
    comp = GravityCompensation(model, gains[0], ramp_time_s, duration_s, ids)
    waves = [(ids.index(j), a, f) for j, (a, f) in (offsets or {}).items()]
    throttle = _Throttle(progress)
    snap = snapshot(client)
    if snap is None:
        raise StepFailed("no telemetry")
    period = stream.period_s
    tick0 = stream.ticks
    comp.start(0.0, snap.positions)
    drift = np.zeros(n)
    q0: FloatArray | None = None
    t_first = t_last = 0.0
    total = 2 * ramp_time_s + duration_s
    stopped = interrupted = False
    scale_mask = np.array([1.0, 1.0, 0.0, 0.0, 0.0])
    while True:
        now = (stream.ticks - tick0) * period
        snap = snapshot(client) or snap
        if stop_event is not None and stop_event.is_set() and not stopped:
            stopped = True
            interrupted = comp.phase in (Phase.RAMP_DOWN, Phase.COMPENSATING)
            comp.stop(now, snap.positions)
        refs = comp.step(now, snap.positions)
        q = np.array([snap.positions[j] for j in ids])
        if refs.phase is Phase.COMPENSATING:
            if q0 is None:
                q0, t_first = q.copy(), now
            np.maximum(drift, np.abs(q - q0), out=drift)
            t_last = now
        torques = (np.array([refs.torques[j] for j in ids]) if gravity else np.zeros(n))
        if refs.phase is Phase.COMPENSATING:
            for k, amplitude, freq in waves:
                torques[k] += amplitude * math.sin(2 * math.pi * freq * (now - t_first))
        s = comp.ramp.scale(now)
        row_gains = gains * (1.0 - scale_mask + s * scale_mask)
        positions = np.array([refs.positions[j] for j in ids])
        rec = builder.build(positions, np.zeros(n), torques, row_gains)
        stream.send(rec, RefFlag.LAST_REF if refs.is_last else RefFlag.MULTI_REF)
        throttle(job, refs.phase.value, now, total,
                 functools.partial(dict, drift_rad=float(drift.max()), stiffness_scale=s))
        if refs.is_last:
            return TorqueOutcome(rec, {j: float(drift[i]) for i, j in enumerate(ids)},
                                 t_last - t_first, interrupted)
        stream.wait()
