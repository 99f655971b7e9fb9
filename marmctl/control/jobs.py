"""The one job template: connect -> start -> stream -> stop, with the stop procedure on
any failure (paper figure 6).

Theory of operation
===================

Every job (trajectory, gravity compensation, the GMV procedure) is written on
:class:`Job`: connect (if the client is not connected yet), retrieve the slave info, start
the motors, release the brakes, stream references at the period
(:class:`~marmctl.control.stream.ReferenceStream`), LAST_REF, engage the brakes, stop
the motors. Each step is logged (:class:`~marmctl.procedures.report.StepLog`) so a job
ends with a step-by-step report, and any failure on the way runs
:func:`~marmctl.control.stop_procedure.stop_procedure` (hold with a LAST_REF of the last
references sent, brakes engaged, motors stopped, both checked in the telemetry).
Expected failures (a NACK, a timeout, a safety stop of the server) end up in the report
(``report.error`` / ``report.exception``), not as exceptions; :class:`KeyboardInterrupt`
runs the stop procedure and propagates. The SAFETY_EVENTs received meanwhile and the
server's counters (before/after) are collected for the report.
"""

from __future__ import annotations

import contextlib
import math
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from marmctl.control.motor_state import MotorSnapshot, wait_for
from marmctl.control.progress import ProgressCallback, ProgressThrottle
from marmctl.control.realtime import realtime_scope
from marmctl.control.steps import StepFailed, StepLog, StepResult, render_steps
from marmctl.control.stop_procedure import stop_procedure
from marmctl.control.stream import RATE_MAX_HZ, RATE_MIN_HZ, ReferenceStream, StreamStats
from marmctl.errors import MarmError
from marmctl.protocol.messages import (
    RATE_BAND_TOLERANCE,
    FaultBits,
    MessageType,
    RefFlag,
    SafetyEvent,
)
from marmctl.protocol.states import ClientState

if TYPE_CHECKING:
    from rich.console import RenderableType

    from marmctl.client import MarmClient
    from marmctl.control.refs import Records
    from marmctl.protocol.messages import ControlMode
    from marmctl.protocol.session import SafetyEventReceived

__all__ = [
    "FaultLog",
    "Job",
    "JobReport",
    "SafetyLog",
    "connect_realtime",
    "fault_names",
    "figures_delta",
    "interrupt_event",
    "mrad",
    "prepare_client",
    "server_figures",
]


# --------------------------------------------------------------------------- building blocks
def connect_realtime(client: MarmClient, period_s: float | None = None) -> None:
    """``client.connect(period_s)`` inside
    :func:`~marmctl.control.realtime.realtime_scope` (its receive thread is then
    SCHED_FIFO when the system allows it).

    :raises MarmError: as :meth:`MarmClient.connect`.
    """
    with realtime_scope():
        client.connect(period_s)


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


class SafetyLog:
    """Collects the SAFETY_EVENTs received while a job runs (a context manager)."""

    def __init__(self, client: MarmClient) -> None:
        self.client = client
        self.events: list[SafetyEvent] = []
        self._lock = threading.Lock()

    def __enter__(self) -> SafetyLog:
        self.client.register_handler(MessageType.SAFETY_EVENT, self._on_event)
        return self

    def __exit__(self, *exc: object) -> None:
        self.client.unregister_handler(MessageType.SAFETY_EVENT, self._on_event)

    def _on_event(self, ev: SafetyEventReceived) -> None:
        with self._lock:
            self.events.append(ev.event)

    def lines(self) -> list[str]:
        """One line per event: ``CAUSE (ACTION): detail``."""
        with self._lock:
            return [f"{e.cause.name} ({e.action.name}): {e.detail}" for e in self.events]


class FaultLog:
    """The fault bits seen per joint over a job (ORed): :meth:`add` a snapshot a period."""

    def __init__(self, joints: Sequence[int]) -> None:
        self.joints = tuple(joints)
        self.bits: dict[int, int] = {}

    def add(self, snap: MotorSnapshot) -> None:
        """OR in the fault bits of ``snap``."""
        for j in self.joints:
            bits = snap.faults.get(j, 0)
            if bits:
                self.bits[j] = self.bits.get(j, 0) | bits


def server_figures(client: MarmClient) -> dict[str, float]:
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


def figures_delta(after: Mapping[str, float], before: Mapping[str, float]
                  ) -> dict[str, float]:
    """``after - before`` for the counters (the mean period as it is after)."""
    out: dict[str, float] = {}
    for key, value in after.items():
        if key in before and key != "ref_period_mean_s":
            out[key] = value - before[key]
        else:
            out[key] = value
    return out


def fault_names(bits: int) -> str:
    """``LINK_ENCODER|OVER_TEMPERATURE`` (``0`` for none)."""
    return "|".join(f.name or "" for f in FaultBits if bits & f) or "0"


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


# --------------------------------------------------------------------------- the report
@dataclass
class JobReport:
    """What every job report has: the steps, the stream's and the server's figures, the
    safety events, the outcome."""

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

    def common_dict(self) -> dict[str, Any]:
        """The JSON-ready part every job report shares."""
        return {
            "ok": self.ok, "error": self.error, "interrupted": self.interrupted,
            "stopped_safely": self.stopped_safely,
            "stream": self.stream.to_dict() if self.stream is not None else None,
            "server": self.server, "safety_events": self.safety_events,
            "fault_bits": {str(k): v for k, v in self.fault_bits.items()},
            "steps": [s.to_dict() for s in self.steps],
        }

    def render_common(self) -> list[RenderableType]:
        """The rich renderables every job report shares (steps, stream, verdict)."""
        from rich.text import Text

        parts: list[RenderableType] = [render_steps(self.steps, title="steps")]
        s = self.stream
        if s is not None:
            style = "green" if s.within() else "red"
            parts.append(Text(
                f"reference stream: {s.sent} refs in {s.duration_s:.2f} s, rolling mean "
                f"{s.rolling_min_hz:.1f}-{s.rolling_max_hz:.1f} Hz (window "
                f"{s.rolling_window}; allowed {RATE_MIN_HZ:.0f}-{RATE_MAX_HZ:.0f} ± "
                f"{RATE_BAND_TOLERANCE:.0%}), longest "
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
            parts.append(Text(f"fault bits seen on {jid}: {fault_names(bits)}",
                              style="yellow"))
        if self.error:
            parts.append(Text(f"error: {self.error}", style="bold red"))
        verdict = "PASSED" if self.ok else "FAILED"
        parts.append(Text(verdict + (" (interrupted)" if self.interrupted else ""),
                          style="bold green" if self.ok else "bold red"))
        return parts


# --------------------------------------------------------------------------- the template
class Job:
    """The connect -> start -> stream -> stop skeleton of every job.

    ::

        job = Job(client, ids, report=report)
        def body() -> None:
            snap = job.prepare(period_s)
            if snap is None:
                return                      # the step failed: nothing moved
            job.start_motors({j: (mode, gains) for j in ids}, "start motors")
            job.release_brakes(builder.build(...))
            with job.step("stream", "stream"), job.streaming() as stream:
                stream.control(next_reference)
            job.finish()
        job.run(body)

    :param client: a client, connected or not (:meth:`prepare` connects it).
    :param joints: the joints of the job (brakes, the stop procedure's checks).
    :param report: a :class:`JobReport` to fill (steps, outcome, figures), if any.
    :param log: the step log (default: a new one; ``report.steps`` when a report is
        given).
    :param progress: the application's progress callback (throttled: :attr:`progress`).
    :param server_counters: read the server's counters before and after (one
        GET_SERVER_STATUS each) into :attr:`server`.
    """

    def __init__(self, client: MarmClient, joints: Sequence[int], *,
                 report: JobReport | None = None, log: StepLog | None = None,
                 progress: ProgressCallback | None = None,
                 server_counters: bool = True) -> None:
        self.client = client
        self.joints = tuple(joints)
        self.log = log if log is not None else StepLog()
        self.report = report
        if report is not None:
            report.steps = self.log.steps
        self.progress = ProgressThrottle(progress)
        self.server_counters = server_counters
        self.hold: Records | None = None  #: what the stop procedure holds (LAST_REF)
        self.stream_stats: StreamStats | None = None
        self.error: str | None = None
        self.exception: BaseException | None = None
        self.interrupted = False
        self.stopped_safely = True
        self.safety_events: list[str] = []
        self.server: dict[str, float] = {}
        self._before: dict[str, float] = {}
        self._cleanups: list[Callable[[], None]] = []

    @property
    def step(self) -> Callable[..., contextlib.AbstractContextManager[StepResult]]:
        """:meth:`StepLog.step` of the job's log."""
        return self.log.step

    # -- the skeleton's steps
    def prepare(self, period_s: float, telemetry_joints: Sequence[int] | None = None
                ) -> MotorSnapshot | None:
        """The step "connect and retrieve the slave info" (:func:`prepare_client`).

        :param telemetry_joints: wait for telemetry of these (default: the job's).
        :returns: the first snapshot; None when the step failed (no telemetry).
        :raises MarmError: a command failed.
        """
        snap: MotorSnapshot | None = None
        with self.step(f"connect and retrieve the slave info ({period_s * 1e3:g} ms)",
                       "prepare"):
            snap = prepare_client(self.client, period_s,
                                  self.joints if telemetry_joints is None
                                  else telemetry_joints)
        if snap is not None and self.server_counters:
            self._before = server_figures(self.client)
        return snap

    def start_motors(self, motors: Mapping[int, tuple[ControlMode, Sequence[float]]],
                     label: str) -> StepResult:
        """The step ``label``: START_MOTORS.

        :raises MarmError: refused, timed out.
        """
        with self.step(label, "start_motors") as st:
            self.client.start_motors(motors)
        return st

    def release_brakes(self, hold: Records) -> None:
        """The step "release brakes": ``hold`` once as LAST_REF (the controllers hold the
        measured pose while the brakes open), then RELEASE_BRAKES (waits for RELEASED).

        :raises MarmError: refused, timed out.
        """
        with self.step("release brakes", "release_brakes") as st:
            self.hold = hold
            self.client.feed_motors(hold, RefFlag.LAST_REF)
            self.client.release_brakes(self.joints)
            st.message = "brake status RELEASED on every joint"

    @contextlib.contextmanager
    def streaming(self, **kwargs: Any) -> Iterator[ReferenceStream]:
        """A :class:`ReferenceStream` for the block (``kwargs``: its options); when the
        block ends, also by an exception, its figures go into :attr:`stream_stats`
        (and the report) and its last references become :attr:`hold`."""
        stream = ReferenceStream(self.client, **kwargs)
        try:
            with stream:
                yield stream
        finally:
            self.stream_stats = stream.stats()
            if self.report is not None:
                self.report.stream = self.stream_stats
            if stream.last_refs is not None:
                self.hold = stream.last_refs

    def finish(self) -> None:
        """The steps "engage brakes" and "stop motors" (the job's normal end).

        :raises MarmError: refused, timed out.
        """
        with self.step("engage brakes", "engage_brakes"):
            self.client.engage_brakes(self.joints)
        with self.step("stop motors", "stop_motors"):
            self.client.stop_motors()

    def at_exit(self, cleanup: Callable[[], None]) -> None:
        """Run ``cleanup`` when :meth:`run` ends, after the stop procedure (a
        :class:`MarmError` it raises is ignored)."""
        self._cleanups.append(cleanup)

    # -- the frame
    def run(self, body: Callable[[], None], *,
            on_failure: Callable[[BaseException], None] | None = None) -> None:
        """Run ``body`` (the job's steps); on a :class:`MarmError` or Ctrl-C, the stop
        procedure. Never raises for an expected failure: it is in :attr:`error`.

        :param on_failure: called with the exception before the stop procedure.
        :raises KeyboardInterrupt: after the stop procedure.
        """
        with SafetyLog(self.client) as safety:
            try:
                body()
            except MarmError as exc:
                self.error = f"{type(exc).__name__}: {exc}"
                self.exception = exc
                if on_failure is not None:
                    on_failure(exc)
                self.stopped_safely = stop_procedure(self.client, self.log, self.joints,
                                                     self.hold)
            except KeyboardInterrupt as exc:
                self.interrupted = True
                if on_failure is not None:
                    on_failure(exc)
                self.stopped_safely = stop_procedure(self.client, self.log, self.joints,
                                                     self.hold)
                raise
            finally:
                for cleanup in reversed(self._cleanups):
                    with contextlib.suppress(MarmError):
                        cleanup()
                self.safety_events = safety.lines()
                if self.server_counters:
                    self.server = figures_delta(server_figures(self.client), self._before)
                self._fill_report()

    def stop_procedure(self) -> bool:
        """Run the stop procedure now (a job's own "otherwise" branch)."""
        self.stopped_safely = stop_procedure(self.client, self.log, self.joints, self.hold)
        return self.stopped_safely

    def _fill_report(self) -> None:
        report = self.report
        if report is None:
            return
        if self.error is not None:
            report.error, report.exception = self.error, self.exception
        report.interrupted = report.interrupted or self.interrupted
        report.stopped_safely = self.stopped_safely
        report.safety_events = self.safety_events
        report.server = self.server


def mrad(value: float | None) -> str:
    """``12.34`` (mrad, two decimals) for a value in rad; ``-`` for None."""
    return "-" if value is None else f"{value * 1e3:.2f}"
