"""Run a scripted procedure (:mod:`marmctl.procedures.schema`) on a MarmClient.

(Long because it is one interpreter: a ``do_*`` method for each step kind of the schema.)

Theory of operation
===================

Steps run in file order, each timed and logged as a
:class:`~marmctl.procedures.report.StepResult`. A step *fails* when its expectation is
not met (an ``expect``, an ``sdo_read`` with ``expect``, a ``move_to`` that does not
reach its tolerance, a drift limit, a ``discover`` that does not find the expected
slaves) and *errors* when it cannot be carried out (a NACK, a timeout, a safety stop of
the server). The first step that does not pass ends the run: the remaining steps are
reported as skipped, then the **stop procedure** runs (LAST_REF holding the pose if
references were streaming, brakes engaged, motors stopped, both checked in the
telemetry: :func:`marmctl.control.stop_procedure.stop_procedure`), and the report is returned.
When every step passed but motors are still on at the end, the same stop procedure
runs as a final tidy-up (and must pass too). The robot is never left with released
brakes by this runner.

Motion steps stream references at the client's period with
:class:`~marmctl.control.stream.ReferenceStream` and end with LAST_REF, so between steps
the server is in Motors Started (no comm-break watchdog) and the drives hold the last
reference. ``move_to`` / ``hold`` send the gravity torque of the reference pose as
feed-forward (the controller's pinocchio model from the robot's URDF) unless told not
to; ``torque_trajectory`` / ``gravity_comp`` are :func:`marmctl.apps.torque.torque_trajectory`.

The runner never raises for an expected failure; :class:`KeyboardInterrupt` (a second
Ctrl-C) runs the stop procedure, then propagates. A ``stop_event`` set during the run
(the first Ctrl-C) fails the running step as "interrupted" and stops safely.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from marmctl.apps.model import RobotModel
from marmctl.apps.torque import release_brakes_unconfirmed, torque_trajectory
from marmctl.apps.trajectory import quintic
from marmctl.client import MarmClient, SdoObject
from marmctl.config import RobotConfig, load_robot_config
from marmctl.control.jobs import connect_realtime
from marmctl.control.motor_state import MotorSnapshot, snapshot, wait_for
from marmctl.control.progress import ProgressCallback, ProgressThrottle
from marmctl.control.refs import Records, RefBuilder
from marmctl.control.stop_procedure import stop_procedure
from marmctl.control.stream import Reference, ReferenceStream, check_move
from marmctl.errors import CommandRejected, ConfigError, MarmError, SafetyStop
from marmctl.procedures.measure import link_quality, robot_identity
from marmctl.procedures.report import (
    Measurement,
    ProcedureReport,
    StepFailed,
    StepLog,
    StepResult,
    StepStatus,
)
from marmctl.procedures.schema import (
    BrakesCheck,
    Check,
    ConnectStep,
    DiscoverStep,
    EngageBrakesStep,
    ExpectStep,
    FtCheck,
    HoldStep,
    InjectStep,
    MoveToStep,
    NoFaultsCheck,
    PositionCheck,
    Procedure,
    RecordStep,
    ReleaseBrakesStep,
    ResetFaultsStep,
    SafetyEventCheck,
    SdoReadStep,
    SdoWriteStep,
    StartMotorsStep,
    StateCheck,
    Step,
    TemperatureCheck,
    TorqueTrajectoryStep,
    WaitStep,
)
from marmctl.protocol.messages import (
    ConnectReply,
    ControlMode,
    FaultBits,
    FaultKind,
    MessageType,
    RefFlag,
    SafetyEvent,
    ServerStatus,
)
from marmctl.protocol.states import ClientState

__all__ = ["StepCallback", "run_procedure"]

#: ``on_step(result, finished)``: called when a step starts (``finished`` False; the
#: result is still being filled in) and when it has ended.
StepCallback = Callable[[StepResult, bool], None]

_MOTORS_ON = (ClientState.MOTORS_STARTED, ClientState.MOTORS_CONTROLLED)


def run_procedure(client: MarmClient, procedure: Procedure, *,
                  robot: RobotConfig | None = None,
                  progress: ProgressCallback | None = None,
                  on_step: StepCallback | None = None,
                  stop_event: threading.Event | None = None,
                  dcf_paths: Sequence[Path] = (),
                  record_path: Path | None = None,
                  confirm: Callable[[ConnectReply], None] | None = None
                  ) -> ProcedureReport:
    """Run ``procedure`` on ``client``; see the module docstring.

    :param client: a client; the ``connect`` step connects it (a client already
        connected is fine: the step then only sets the period). Left connected unless
        the procedure disconnects.
    :param robot: the topology (for the URDF of the gravity model; default
        :func:`~marmctl.config.load_robot_config`).
    :param progress: live progress of the motion steps (about 10 Hz).
    :param on_step: called when each step starts and ends.
    :param stop_event: set it to interrupt (the running step fails, then the stop
        procedure).
    :param dcf_paths: the DCF files loaded on the robot (their SHA-256 go into the
        report's robot section, with the EDS files').
    :param record_path: record the whole run here (``.mcap``: the telemetry plus each
        step's start and end on ``/marm/procedure``; ``.csv``: the telemetry only).
    :param confirm: called with the CONNECT reply right after the connection, before
        anything moves (the CLI's real-robot gating); an exception it raises (a
        MarmError) fails the ``connect`` step and ends the run.
    :returns: the report; ``report.ok`` only if every step passed.
    :raises KeyboardInterrupt: after the stop procedure.
    :raises ValueError: ``record_path`` is not .mcap or .csv.
    :raises OSError: ``record_path`` cannot be created.
    """
    runner = _Runner(client, procedure, robot, progress, on_step, stop_event)
    runner.dcf_paths = tuple(Path(p) for p in dcf_paths)
    runner.confirm = confirm
    if record_path is not None:
        runner.start_run_recording(Path(record_path))
    return runner.run()


class _Interrupted(Exception):  # an outcome, never leaves the runner
    pass


class _Refused(Exception):  # the step cannot be carried out here (an ERROR outcome)
    pass


#: steps after which an ``expect`` still times its reaction from the latest injection
_REACTION_STEPS = frozenset({"inject", "expect", "wait"})


class _Runner:
    def __init__(self, client: MarmClient, procedure: Procedure, robot: RobotConfig | None,
                 progress: ProgressCallback | None, on_step: StepCallback | None,
                 stop_event: threading.Event | None) -> None:
        self.client = client
        self.procedure = procedure
        self._robot = robot
        self.progress = progress
        self.on_step = on_step
        self.stop_event = stop_event
        self.log = StepLog()
        self.report = ProcedureReport(
            name=procedure.name,
            source=str(procedure.source_path) if procedure.source_path else "")
        self.report.steps = self.log.steps
        self._model: RobotModel | None = None
        self._model_error: str | None = None
        self.last_refs: dict[int, float] = {}  # position reference per joint
        self.hold: Records | None = None
        self.recorders: list[tuple[Any, float | None]] = []  # (recorder, stop at)
        self.throttle = ProgressThrottle(progress)
        #: when the latest fault was injected (monotonic; None: no reaction is timed)
        self.injected_at: float | None = None
        #: safety events are checked from here on (the latest injection, or the start)
        self.events_since = time.monotonic()
        self.safety_events: list[tuple[float, SafetyEvent]] = []
        self.faults_in_force = False
        self.dcf_paths: tuple[Path, ...] = ()
        self.run_recorder: Any = None  #: the whole run's recorder (``record_path``)
        self.confirm: Callable[[ConnectReply], None] | None = None

    # ------------------------------------------------------------------ helpers
    @property
    def robot(self) -> RobotConfig:
        if self._robot is None:
            self._robot = load_robot_config()
        return self._robot

    def model(self) -> RobotModel | None:
        """The controller model from the robot's URDF (None if it cannot be built)."""
        if self._model is None and self._model_error is None:
            try:
                self._model = RobotModel.from_urdf(self.robot.urdf_path)
            except (ConfigError, ValueError) as exc:
                self._model_error = str(exc)
        return self._model

    def need_model(self) -> RobotModel:
        model = self.model()
        if model is None:
            raise StepFailed(f"no robot model for the gravity torque: {self._model_error}")
        return model

    def snap(self) -> MotorSnapshot:
        snap = wait_for(self.client, lambda s: True, 1.0)
        if snap is None:
            raise StepFailed("no motor telemetry (discover first)")
        return snap

    def started(self) -> dict[int, tuple[ControlMode, tuple[float, ...]]]:
        return {j: (ControlMode(m.control_mode), tuple(m.gains))
                for j, m in self.client.started_motors.items()}

    def builders(self, joints: Sequence[int]) -> tuple[list[tuple[RefBuilder, list[int]]],
                                                       list[int]]:
        """One RefBuilder per (mode, gains) group of started ``joints``."""
        started = self.started()
        model = self.model()
        groups: dict[tuple[ControlMode, tuple[float, ...]], list[int]] = {}
        for j in joints:
            groups.setdefault(started[j], []).append(j)
        out = []
        order: list[int] = []
        for (mode, gains), ids in groups.items():
            limits = ({j: model.joint_limits(j) for j in ids if j in model.joint_ids}
                      if model is not None else None)
            out.append((RefBuilder(ids, mode, gains, limits), ids))
            order.extend(ids)
        return out, order

    def records(self, groups: list[tuple[RefBuilder, list[int]]], q: Mapping[int, float],
                v: Mapping[int, float] | None, tau: Mapping[int, float] | None) -> Records:
        parts = []
        for builder, ids in groups:
            parts.append(builder.build(
                [q[j] for j in ids],
                None if v is None else [v[j] for j in ids],
                None if tau is None else [tau.get(j, 0.0) for j in ids]))
        return np.concatenate(parts) if len(parts) > 1 else parts[0]

    def feedforward(self, enabled: bool, snap: MotorSnapshot,
                    q: Mapping[int, float]) -> dict[int, float] | None:
        if not enabled:
            return None
        model = self.model()
        if model is None or not all(j in snap.positions for j in model.joint_ids):
            return None
        pose = {**snap.positions, **q}
        g = model.gravity_torques(pose)
        return {j: float(g[model.index(j)]) for j in q if j in model.joint_ids}

    def check_stop(self) -> None:
        if self.stop_event is not None and self.stop_event.is_set():
            raise _Interrupted

    def start_run_recording(self, path: Path) -> None:
        from marmctl.recording import TelemetryRecorder

        path.parent.mkdir(parents=True, exist_ok=True)
        recorder = TelemetryRecorder(path, metadata={
            "procedure": self.procedure.name,
            "source": str(self.procedure.source_path or "")})
        recorder.attach(self.client)
        self.run_recorder = recorder
        # closed (and its figures reported) with the step recorders at the end
        self.recorders.append((recorder, None))

    def record_phase(self, result: StepResult, finished: bool) -> None:
        """The step's start or end on the run recording's ``/marm/procedure``."""
        from marmctl.recording.writer import ProcedurePhase

        rec = self.run_recorder
        if rec is None:
            return
        phase = ProcedurePhase(result.index, result.name, result.kind, "start", "",
                               result.line or 0, result.stop_procedure)
        if not finished:
            rec.record_phase(phase, result.start_ns or None)
            return
        if result.start_ns == 0 or result.stop_procedure:  # never announced: do it now
            rec.record_phase(phase, result.start_ns or result.end_ns or None)
        rec.record_phase(dataclasses.replace(phase, phase="end",
                                             status=result.status.value),
                         result.end_ns or None)

    def _emit(self, result: StepResult, finished: bool) -> None:
        self.record_phase(result, finished)
        if self.on_step is not None:
            with contextlib.suppress(Exception):
                self.on_step(result, finished)

    # ------------------------------------------------------------------ the run
    def _on_safety_event(self, event: Any) -> None:
        self.safety_events.append((time.monotonic(), event.event))

    def run(self) -> ProcedureReport:
        t0 = time.monotonic()
        steps = self.procedure.steps
        failed: StepResult | None = None
        self.client.register_handler(MessageType.SAFETY_EVENT, self._on_safety_event)
        try:
            for i, step in enumerate(steps):
                if failed is not None:
                    break
                result = self.run_step(step)
                if not result.passed:
                    failed = result
                    for rest in steps[i + 1:]:
                        self.log.add(rest.name, rest.kind, StepStatus.SKIPPED,
                                     f"not run: {result.label} did not pass", line=rest.line)
            self.poll_recorders(force=False)
            if failed is not None:
                self.report.stop_reason = f"{failed.label}: {failed.message}"
                self.safe_stop()
            elif self.client.state in (*_MOTORS_ON,):
                self.safe_stop()
        except KeyboardInterrupt:
            self.report.stop_reason = "interrupted (Ctrl-C)"
            self.safe_stop()
            raise
        finally:
            self.clear_faults()
            self.client.unregister_handler(MessageType.SAFETY_EVENT, self._on_safety_event)
            self.poll_recorders(force=True)
            self.report.duration_s = time.monotonic() - t0
        return self.report

    def clear_faults(self) -> None:
        """Undo every injected fault the procedure left in force (best effort: the
        simulator is not left broken for the next run)."""
        if not self.faults_in_force:
            return
        try:
            self.client.inject_fault(0, FaultKind.ALL, clear=True)
            self.faults_in_force = False
        except MarmError as exc:
            self.report.details["faults_left"] = f"could not clear the faults: {exc}"

    def safe_stop(self) -> None:
        before = len(self.log.steps)
        stop_procedure(self.client, self.log, None, self.hold)
        for result in self.log.steps[before:]:
            self._emit(result, True)

    def run_step(self, step: Step) -> StepResult:
        handler = getattr(self, f"do_{step.kind}")
        result: StepResult | None = None
        if step.kind not in _REACTION_STEPS:
            self.injected_at = None
        try:
            with self.log.step(step.name, step.kind, line=step.line) as result:
                self._emit(result, False)
                self.check_stop()
                handler(step, result)
        except _Interrupted:
            assert result is not None
            result.status = StepStatus.ERROR
            result.message = "interrupted (Ctrl-C)"
        except _Refused as exc:
            assert result is not None
            result.status = StepStatus.ERROR
            result.message = str(exc)
        except MarmError:
            pass  # logged as ERROR by the step log
        assert result is not None
        self.poll_recorders(force=False)
        self._emit(result, True)
        return result

    # ------------------------------------------------------------------ steps
    def do_connect(self, step: ConnectStep, result: StepResult) -> None:
        period = (step.period_ms or self.procedure.period_ms) / 1000.0
        client = self.client
        if client.state == ClientState.IDLE:
            connect_realtime(client, period)
            info = client.server_info
            assert info is not None
            result.message = (f"session {info.session_id}, {info.server_version}, "
                              f"period {info.period_s * 1e3:g} ms")
        else:
            if not math.isclose(client.period_s, period, abs_tol=1e-9):
                client.set_period(period)
            result.message = f"already connected; period {period * 1e3:g} ms"
        self.report.robot.update(robot_identity(client, self.robot, self.dcf_paths))
        if self.confirm is not None and client.server_info is not None:
            self.confirm(client.server_info)
        self.refuse_faults_on_real_robot()

    def refuse_faults_on_real_robot(self) -> None:
        """A procedure with fault steps runs on the simulator only: refused at the
        connection, before anything moves."""
        lines = [s.line for s in self.procedure.steps if isinstance(s, InjectStep)]
        info = self.client.server_info
        if lines and info is not None and not info.simulator:
            raise _Refused(f"this procedure injects faults (line(s) "
                           f"{', '.join(map(str, lines))}) and the server "
                           f"({info.server_version}) reports a real bus: fault steps run "
                           "on the simulator only (marmctl server --sim)")

    def do_disconnect(self, step: Step, result: StepResult) -> None:
        self.client.stop_client()
        result.message = "disconnected"

    def do_discover(self, step: DiscoverStep, result: StepResult) -> None:
        desc = self.client.retrieve_slave_info()
        self.report.robot.update(robot_identity(self.client, self.robot, self.dcf_paths))
        found: dict[str, set[int]] = {}
        for s in desc.slaves:
            found.setdefault(s.device_class, set()).add(s.node_id)
        result.details["found"] = {k: sorted(v) for k, v in sorted(found.items())}
        result.message = f"{len(desc.slaves)} slaves: " + ", ".join(
            f"{len(v)} {k}" for k, v in sorted(found.items()))
        if step.expect is not None:
            problems = []
            expected_all: set[int] = set()
            for cls, ids in step.expect.items():
                expected_all |= set(ids)
                missing = sorted(set(ids) - found.get(cls, set()))
                if missing:
                    problems.append(f"missing {cls} {missing}")
            if step.exact:
                extra = sorted({s.node_id for s in desc.slaves} - expected_all)
                if extra:
                    problems.append(f"unexpected slaves {extra}")
            if problems:
                raise StepFailed("; ".join(problems), {"found": result.details["found"]})
        wait_for(self.client, lambda s: True, 2.0)

    def do_start_motors(self, step: StartMotorsStep, result: StepResult) -> None:
        spec: dict[int, Any] = {j: step.mode if step.gains is None else (step.mode, step.gains)
                                for j in step.joints}
        self.client.start_motors(spec)
        self.last_refs = {}
        self.hold = None
        gains = step.gains or self.client.started_motors[step.joints[0]].gains
        result.message = (f"{len(step.joints)} motor(s) in {step.mode.name.lower()}, "
                          f"gains {list(gains)}")

    def do_reset_faults(self, step: ResetFaultsStep, result: StepResult) -> None:
        self.client.reset_faults(step.joints)
        which = "every drive" if step.joints is None else \
            ", ".join(str(j) for j in step.joints)
        result.message = f"fault reset of {which}: no fault left (acknowledged)"

    def do_stop_motors(self, step: Step, result: StepResult) -> None:
        if self.client.state == ClientState.MOTORS_CONTROLLED and self.hold is not None:
            self.client.feed_motors(self.hold, RefFlag.LAST_REF)
        self.client.stop_motors()
        self.hold = None
        result.message = "STOP_MOTORS acknowledged"

    def do_engage_brakes(self, step: EngageBrakesStep, result: StepResult) -> None:
        self.client.engage_brakes(step.joints)
        result.message = "brake status ENGAGED (acknowledged)"

    def do_release_brakes(self, step: ReleaseBrakesStep, result: StepResult) -> None:
        joints = list(step.joints or self.client.started_motors)
        snap = self.snap()
        if step.confirm == "ack":
            # hold the measured pose with the gravity feed-forward while they open
            groups, _ = self.builders(joints)
            q = {j: snap.positions[j] for j in joints}
            self.hold = self.records(groups, q, None,
                                     self.feedforward(step.gravity_torque, snap, q))
            self.client.feed_motors(self.hold, RefFlag.LAST_REF)
            self.last_refs.update(q)
            if step.expect_refusal:
                self.release_refused(joints, result)
                return
            self.client.release_brakes(joints)
            result.message = "RELEASE_BRAKES acknowledged: brake status RELEASED"
            return
        groups, _ = self.builders(joints)
        if len(groups) != 1:
            raise StepFailed("confirm: telemetry needs one control mode and one set of "
                             "gains for the joints")
        builder = groups[0][0]
        model = self.model() if step.gravity_torque else None
        with ReferenceStream(self.client) as stream:
            out = release_brakes_unconfirmed(self.client, stream, builder, model,
                                             snap.positions, step.timeout_s)
            self.hold = out.last
            self.last_refs.update({j: snap.positions[j] for j in builder.joint_ids})
            if out.released:
                stream.send(out.last, RefFlag.LAST_REF)
        self.record_link(result, stream, None)
        result.details["waited_s"] = out.waited_s
        if not out.released:
            raise StepFailed(out.problem)
        result.message = (f"aux op BRAKE_RELEASE without waiting; brake status RELEASED "
                          f"after {out.waited_s * 1e3:.0f} ms ({out.references} references)")

    def release_refused(self, joints: list[int], result: StepResult) -> None:
        """A release that must be refused (a brake known not to open)."""
        sent = time.monotonic()
        try:
            self.client.release_brakes(joints)
        except (CommandRejected, SafetyStop) as exc:
            self.injected_at = sent  # the reaction is timed from the release demand
            result.details["refused_after_s"] = time.monotonic() - sent
            result.message = f"refused as expected: {exc}"
            return
        raise StepFailed("RELEASE_BRAKES was acknowledged although a brake should not "
                         "open")

    def do_move_to(self, step: MoveToStep, result: StepResult) -> None:
        joints = list(step.positions)
        snap = self.snap()
        q0 = np.array([snap.positions[j] for j in joints])
        target = np.array([step.positions[j] for j in joints])
        if step.relative:
            target = q0 + target
        # the shared check of the whole move before its first reference: a target past
        # a limit would otherwise be clamped at the limit after the joint got there
        check_move(self.client, dict(zip(joints, q0.tolist(), strict=True)),
                   dict(zip(joints, target.tolist(), strict=True)), step.duration_s,
                   "move_to")
        groups, _ = self.builders(joints)
        duration = step.duration_s

        def next_reference(t: float) -> Reference:
            nonlocal snap
            self.check_stop()
            t = min(t, duration)
            q, qd, _ = quintic(q0, target, duration, t)
            qm = dict(zip(joints, q.tolist(), strict=True))
            vm = dict(zip(joints, qd.tolist(), strict=True))
            snap = snapshot(self.client) or snap
            rec = self.records(groups, qm, vm,
                               self.feedforward(step.gravity_feedforward, snap, qm))
            self.throttle("move_to", step.name, t, duration, dict)
            return Reference(rec, last=t >= duration)

        self.stream_references(result, next_reference)
        self.last_refs.update(dict(zip(joints, target.tolist(), strict=True)))
        result.details["target_rad"] = dict(zip(joints, target.tolist(), strict=True))
        if step.tolerance_rad is None:
            result.message = f"moved in {duration:g} s"
            return
        tol = step.tolerance_rad

        def reached(s: MotorSnapshot) -> bool:
            return all(abs(s.positions[j] - target[k]) <= tol for k, j in enumerate(joints))

        end = wait_for(self.client, reached, step.settle_s)
        assert end is not None
        errors = {j: float(end.positions[j] - target[k]) for k, j in enumerate(joints)}
        result.details["error_rad"] = errors
        result.measurements.extend(
            Measurement.within(f"position_error_rad[{j}]", e, "rad", -tol, tol)
            for j, e in errors.items())
        worst = max(abs(e) for e in errors.values())
        if worst > tol:
            bad = {j: round(e, 4) for j, e in errors.items() if abs(e) > tol}
            raise StepFailed(f"not within {tol:g} rad after {step.settle_s:g} s: "
                             f"errors {bad} rad", {"error_rad": errors})
        result.message = f"within {tol:g} rad (max error {worst:.4f} rad)"

    def do_hold(self, step: HoldStep, result: StepResult) -> None:
        joints = list(step.joints or self.client.started_motors)
        snap = self.snap()
        q = {j: self.last_refs.get(j, snap.positions[j]) for j in joints}
        groups, _ = self.builders(joints)
        zero = dict.fromkeys(joints, 0.0)

        def next_reference(t: float) -> Reference:
            nonlocal snap
            self.check_stop()
            snap = snapshot(self.client) or snap
            rec = self.records(groups, q, zero,
                               self.feedforward(step.gravity_feedforward, snap, q))
            self.throttle("hold", step.name, t, step.duration_s, dict)
            return Reference(rec, last=t >= step.duration_s)

        self.stream_references(result, next_reference)
        self.last_refs.update(q)
        result.message = f"held {len(joints)} joint(s) for {step.duration_s:g} s"

    def do_torque_trajectory(self, step: TorqueTrajectoryStep, result: StepResult) -> None:
        started = self.started()
        joints = list(step.joints or [j for j, (m, _) in started.items()
                                      if m == ControlMode.IMPEDANCE])
        model = self.need_model()
        order = list(joints)
        mode = ControlMode.IMPEDANCE
        limits = {j: model.joint_limits(j) for j in order}
        builder = RefBuilder(order, mode, started[order[0]][1], limits)
        gains = np.array([started[j][1] for j in order], dtype=float)
        stream = ReferenceStream(self.client)
        with self.link_into(result, stream), stream:
            out = torque_trajectory(self.client, stream, builder, model, gains, step.ramp_s,
                                    step.duration_s, gravity=step.gravity,
                                    offsets=step.offsets, stop_event=self.stop_event,
                                    progress=self.progress, job=step.kind)
        self.hold = out.last
        self.last_refs.update({j: float(out.last["position_ref_rad"][k])
                               for k, j in enumerate(order)})
        result.details["drift_rad"] = out.drift_rad
        result.details["compensating_s"] = out.compensating_s
        result.measurements.extend(
            Measurement.within(f"drift_rad[{j}]", d, "rad", None, step.drift_limit_rad)
            if step.drift_limit_rad is not None else Measurement(f"drift_rad[{j}]", d, "rad")
            for j, d in out.drift_rad.items())
        result.message = (f"{out.compensating_s:.2f} s at zero stiffness and damping, max "
                          f"drift {out.max_drift_rad:.4f} rad")
        if out.interrupted:
            raise _Interrupted
        limit = step.drift_limit_rad
        if limit is not None and out.max_drift_rad > limit:
            bad = {j: round(d, 4) for j, d in out.drift_rad.items() if d > limit}
            raise StepFailed(f"drift beyond {limit:g} rad at zero gains: {bad} rad",
                             {"drift_rad": out.drift_rad})

    do_gravity_comp = do_torque_trajectory

    def do_sdo_read(self, step: SdoReadStep, result: StepResult) -> None:
        value = self.client.read_sdo(step.node, step.object)
        result.details["value"] = value
        result.message = f"{step.object} of node {step.node} = {value!r}"
        if step.expect is not None:
            problem = step.expect.check(value)
            e = step.expect
            result.measurements.append(Measurement(
                f"sdo[{step.node}].{step.object}", value, "", e.min, e.max,
                e.equals if e.equals is not None else (
                    list(e.one_of) if e.one_of is not None else None), problem is None))
            if problem is not None:
                raise StepFailed(f"{step.object} of node {step.node}: {problem} (expected "
                                 f"{step.expect.describe()})", {"value": value})
            result.message += f" (expected {step.expect.describe()})"

    def do_sdo_write(self, step: SdoWriteStep, result: StepResult) -> None:
        values: dict[SdoObject, Any] = {k: v for k, v in step.values.items()}
        self.client.write_sdo(step.node, values)
        result.message = f"wrote {', '.join(f'{k}={v!r}' for k, v in step.values.items())} " \
                         f"to node {step.node}"

    def do_wait(self, step: WaitStep, result: StepResult) -> None:
        end = time.monotonic() + step.seconds
        while (left := end - time.monotonic()) > 0:
            self.check_stop()
            time.sleep(min(left, 0.05))
        result.message = f"waited {step.seconds:g} s"

    def do_inject(self, step: InjectStep, result: StepResult) -> None:
        self.refuse_faults_on_real_robot()
        what = step.fault.name.lower() + ("" if step.fault is FaultKind.ALL
                                          else f" on node {step.node}")
        sent = time.monotonic()
        self.client.inject_fault(step.node, step.fault, clear=step.clear,
                                 delta_degC=step.delta_degC, code=step.code)
        acked = time.monotonic()
        if step.clear:
            if step.fault is FaultKind.ALL:
                self.faults_in_force = False
            result.message = f"cleared {what}"
            return
        self.faults_in_force = True
        # the reaction is timed from the moment the request left: an upper bound
        self.injected_at = self.events_since = sent
        result.details["ack_latency_s"] = acked - sent
        result.message = f"injected {what} (ACK after {(acked - sent) * 1e3:.1f} ms)"

    def do_expect(self, step: ExpectStep, result: StepResult) -> None:
        start = self.injected_at if self.injected_at is not None else time.monotonic()
        deadline = start + step.within_s
        while True:
            self.check_stop()
            now = time.monotonic()  # the checks see the telemetry of this moment
            outcome = self.evaluate(step.checks)
            if not outcome.problems or now >= deadline:
                break
            # a reaction bound of tens of ms needs a finer look than a human's 10 ms
            time.sleep(0.002 if self.injected_at is not None else 0.01)
        problems, passed = outcome.problems, outcome.passed
        result.measurements.extend(outcome.measurements)
        if self.injected_at is not None:
            reaction = now - self.injected_at
            result.details["reaction_s"] = reaction
            result.details["within_s"] = step.within_s
            result.measurements.append(Measurement.within(
                "reaction_s", reaction if not problems else None, "s", 0.0, step.within_s))
            if problems or reaction > step.within_s:
                raise StepFailed(f"no reaction within {step.within_s * 1e3:g} ms of the "
                                 f"injection (looked for {reaction * 1e3:.1f} ms)"
                                 + "".join(f"; {p}" for p in problems),
                                 {"passed": passed, "failed": problems})
            passed.append(f"reaction {reaction * 1e3:.1f} ms <= {step.within_s * 1e3:g} ms")
        if problems:
            raise StepFailed("; ".join(problems), {"passed": passed, "failed": problems})
        result.message = "; ".join(passed)

    def check_safety_event(self, check: SafetyEventCheck, out: _Outcome) -> None:
        seen = [e for t, e in list(self.safety_events) if t >= self.events_since]
        match = [e for e in seen if e.cause == check.cause
                 and (check.node is None or e.node_id == check.node)]
        what = check.cause.name + ("" if check.node is None else f" of node {check.node}")
        name = "safety_event" + ("" if check.node is None else f"[{check.node}]")
        got = match[0].cause.name if match else (seen[-1].cause.name if seen else None)
        out.add(Measurement.equals(name, got, check.cause.name),
                f"safety event {what} ({match[0].action.name.lower()})" if match else
                "no safety event " + what + " (got: " + (", ".join(
                    f"{e.cause.name} node {e.node_id}" for e in seen) or "none") + ")")

    def evaluate(self, checks: Sequence[Check]) -> _Outcome:
        """Every check on the latest telemetry: what passed, what failed, and one
        measurement per joint and figure."""
        out = _Outcome()
        snap = snapshot(self.client)
        for check in checks:
            if isinstance(check, StateCheck):
                state = self.client.state.name.lower()
                out.add(Measurement.equals("client_state", state, check.state),
                        f"client state {state}" + ("" if state == check.state
                                                   else f" (expected {check.state})"))
                continue
            if isinstance(check, FtCheck):
                self.check_ft(check, out)
                continue
            if isinstance(check, SafetyEventCheck):
                self.check_safety_event(check, out)
                continue
            if isinstance(check, TemperatureCheck):
                self.check_temperature(check, out)
                continue
            if snap is None:
                out.problems.append("no motor telemetry")
                continue
            if isinstance(check, PositionCheck):
                tol = check.tolerance_rad
                errors = {j: (snap.positions[j] - q if j in snap.positions else None)
                          for j, q in check.positions.items()}
                ms = [Measurement.within(f"position_error_rad[{j}]", e, "rad", -tol, tol)
                      for j, e in errors.items()]
                bad = {j: (None if e is None else round(e, 4))
                       for (j, e), m in zip(errors.items(), ms, strict=True) if not m.passed}
                out.extend(ms, f"position not within {tol:g} rad: errors {bad} rad" if bad
                           else f"{len(check.positions)} joint(s) within {tol:g} rad")
            elif isinstance(check, NoFaultsCheck):
                bits = {j: snap.faults.get(j, 0) & ~check.ignore for j in check.joints}
                ms = [Measurement.equals(f"fault_bits[{j}]", b, 0) for j, b in bits.items()]
                bad_f = {j: _bits(b) for j, b in bits.items() if b}
                out.extend(ms, f"fault bits set: {bad_f}" if bad_f
                           else f"no fault bits on {len(check.joints)} joint(s)")
            elif isinstance(check, BrakesCheck):
                status = {j: snap.brakes[j].name if j in snap.brakes else None
                          for j in check.joints}
                ms = [Measurement.equals(f"brake[{j}]", b, check.status.name)
                      for j, b in status.items()]
                bad_b = {j: b or "missing" for j, b in status.items()
                         if b != check.status.name}
                out.extend(ms, f"brakes not {check.status.name}: {bad_b}" if bad_b
                           else f"{len(check.joints)} brake(s) {check.status.name}")
        return out

    def check_temperature(self, check: TemperatureCheck, out: _Outcome) -> None:
        t = self.client.motor_status()
        if t is None:
            out.problems.append("no motor telemetry")
            return
        temps = {int(row["motor_id"]): max(float(row["motor_temperature_degC"]),
                                           float(row["board_temperature_degC"]))
                 for row in t.records if int(row["motor_id"]) in check.joints}
        ms = [Measurement(f"temperature_degC[{j}]", temps.get(j), "degC", None,
                          check.below_degC, None,
                          j in temps and temps[j] < check.below_degC) for j in check.joints]
        hot = {m.name: m.value for m in ms if not m.passed}
        worst = max(temps.values(), default=math.nan)
        out.extend(ms, f"temperature not below {check.below_degC:g} degC: {hot}" if hot
                   else f"temperatures below {check.below_degC:g} degC "
                        f"(max {worst:.1f} degC)")

    def check_ft(self, check: FtCheck, out: _Outcome) -> None:
        t = self.client.ft6()
        if t is None:
            out.problems.append("no FT6 telemetry")
            return
        rows = {int(r["node_id"]): r for r in t.records}
        ms: list[Measurement] = []
        for node in check.nodes:
            row = rows.get(node)
            for bounds, unit, names in (
                    (check.force_N, "N", ("force_x_N", "force_y_N", "force_z_N")),
                    (check.torque_Nm, "Nm", ("torque_x_Nm", "torque_y_Nm", "torque_z_Nm"))):
                if bounds is None:
                    continue
                for name in names:
                    value = None if row is None else float(row[name])
                    ms.append(Measurement.within(f"{name}[{node}]", value, unit, *bounds))
        bad = [f"{m.name} {'missing' if m.value is None else f'{m.value:.2f}'}"
               for m in ms if not m.passed]
        out.extend(ms, f"FT outside bounds: {', '.join(bad)}" if bad
                   else f"{len(check.nodes)} FT6 within bounds")

    def do_record(self, step: RecordStep, result: StepResult) -> None:
        from marmctl.recording import TelemetryRecorder

        path = step.path if step.path.is_absolute() else Path.cwd() / step.path
        path.parent.mkdir(parents=True, exist_ok=True)
        recorder = TelemetryRecorder(path, metadata={"procedure": self.procedure.name})
        recorder.attach(self.client)
        stop_at = None if step.duration_s is None else time.monotonic() + step.duration_s
        self.recorders.append((recorder, stop_at))
        result.details["path"] = str(path)
        result.message = f"recording to {path}" + (
            f" for {step.duration_s:g} s" if step.duration_s is not None
            else " until the end")

    def server_counters(self) -> ServerStatus | None:
        """The server's reference counters with every reference sent so far counted
        (None: not available). The server refreshes its figures with each SERVER_STATUS
        (0.1 s): the first refresh after a GET_SERVER_STATUS was answered counts every
        reference that arrived before that request."""
        try:
            asked = self.client.get_server_status()
        except MarmError:
            return None
        end = time.monotonic() + 3 * max(self.client.server_info.status_period_s
                                         if self.client.server_info else 0.1, 0.05)
        while time.monotonic() < end:
            status = self.client.server_status()
            if status is not None and status.cycle > asked.cycle:
                return status
            time.sleep(0.005)
        return None

    def stream_references(self, result: StepResult,
                          next_reference: Callable[[float], Reference | None]) -> None:
        """A motion step's references on the control layer's stream (its link figures go
        into ``result``; the last references sent are what the stop procedure holds)."""
        stream = ReferenceStream(self.client)
        with self.link_into(result, stream), stream:
            try:
                stream.control(next_reference)
            finally:
                if stream.last_refs is not None:
                    self.hold = stream.last_refs

    @contextlib.contextmanager
    def link_into(self, result: StepResult, stream: ReferenceStream) -> Iterator[None]:
        """The step's reference-stream figures and link quality into its details and
        measurements, also on an exception."""
        before = self.server_counters()
        try:
            yield
        finally:
            self.record_link(result, stream, before)

    def record_link(self, result: StepResult, stream: ReferenceStream,
                    before: ServerStatus | None) -> None:
        stats = stream.stats()
        result.details["stream"] = stats.to_dict()
        after = self.server_counters() if before is not None else None
        threshold = self.robot.safety.comm_break_threshold_ms / 1e3
        figures, measurements = link_quality(stats, stats.period_p99_s, before, after,
                                             threshold)
        result.details["link"] = figures
        result.measurements.extend(measurements)

    def poll_recorders(self, force: bool) -> None:
        keep = []
        for recorder, stop_at in self.recorders:
            if force or (stop_at is not None and time.monotonic() >= stop_at):
                with contextlib.suppress(Exception):
                    recorder.detach(self.client)
                with contextlib.suppress(Exception):
                    stats = recorder.close()
                    self.report.details.setdefault("recordings", []).append(
                        {"path": str(recorder.path), **stats.as_dict()})
            else:
                keep.append((recorder, stop_at))
        self.recorders = keep


class _Outcome:
    """What an evaluation found: passed / failed texts and the measurements."""

    def __init__(self) -> None:
        self.problems: list[str] = []
        self.passed: list[str] = []
        self.measurements: list[Measurement] = []

    def add(self, measurement: Measurement, text: str) -> None:
        self.extend([measurement], text)

    def extend(self, measurements: Sequence[Measurement], text: str) -> None:
        self.measurements.extend(measurements)
        (self.passed if all(m.passed for m in measurements) else self.problems).append(text)




def _bits(value: int) -> str:
    return "|".join(f.name or "" for f in FaultBits if value & f) or "0"

