"""The trajectory generator as a job (paper section 4, figure 10) on the job template.

From the measured pose a quintic move to the homing pose, then ``repeat_trj`` times
homing -> trajectory -> homing, streamed at the configured period
(:class:`~marmctl.control.stream.ReferenceStream`, LAST_REF at the end), the plan checked
against the joint and velocity limits before anything moves.

Tracking error. Two figures per joint, both max and RMS:

* ``tracking`` -- the drive's: the position reference the drive applies
  (``position_ref_fb_rad``) minus the measured link position, both from the same
  telemetry record (same cycle). This is the controller's tracking error.
* ``end_to_end`` -- the reference the job sent last minus the latest measured position:
  it adds the loop latency (client -> server -> RPDO -> drive -> TPDO -> server -> client,
  3-6 cycles), about ``velocity x latency`` more.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from marmctl.apps.model import RobotModel
from marmctl.apps.trajectory import TrackingStats, TrajectoryPlan
from marmctl.control.jobs import FaultLog, Job, JobReport, mrad
from marmctl.control.motor_state import snapshot
from marmctl.control.progress import ProgressCallback
from marmctl.control.refs import Records, RefBuilder
from marmctl.control.stream import Reference, check_segments

if TYPE_CHECKING:
    from rich.console import RenderableType

    from marmctl.apps.usecase_config import TrajectoryConfig
    from marmctl.client import MarmClient

__all__ = ["TrajectoryReport", "check_plan", "run_trajectory"]

FloatArray = npt.NDArray[np.float64]


@dataclass
class TrajectoryReport(JobReport):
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
            **self.common_dict(),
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
            table.add_row(str(jid), mrad(t.get("max_abs_error_rad")),
                          mrad(t.get("rms_error_rad")), mrad(e.get("max_abs_error_rad")),
                          mrad(self.final_error_rad.get(jid)))
        return Group(table, *self.render_common())




def _str_keys(summary: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(summary)
    if "joints" in out:
        out["joints"] = {str(k): v for k, v in out["joints"].items()}
    return out


def check_plan(client: MarmClient, plan: TrajectoryPlan) -> None:
    """The shared check (:attr:`MarmClient.motion_limits`) of every segment of a plan:
    its end inside the joint limits, its peak speed under the velocity limits.

    :raises MotionRefused: every problem, segment by segment, before anything moves.
    """
    ids = plan.joint_ids
    check_segments(client, (
        (f"{seg.kind} segment {k}", dict(zip(ids, seg.q0.tolist(), strict=True)),
         dict(zip(ids, seg.q1.tolist(), strict=True)), seg.duration_s)
        for k, seg in enumerate(plan.segments)), "trajectory plan")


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
    :param progress: called with a :class:`~marmctl.control.progress.JobProgress`
        about 10 times a second.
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
    job = Job(client, ids, report=report, progress=progress)
    model = (RobotModel.from_urdf(cfg.model.urdf_path) if cfg.model.gravity_feedforward
             else None)
    builder = RefBuilder(ids, cfg.control_mode, cfg.gains, cfg.joint_limits)

    def body() -> None:
        snap = job.prepare(cfg.period_s)
        if snap is None:
            return
        plan = TrajectoryPlan.from_config(cfg, snap.positions)
        report.plan_duration_s = plan.duration_s
        report.samples_planned = plan.n_samples
        with job.step("check the plan against the URDF joint and velocity limits",
                      "plan") as st:
            check_plan(client, plan)
            st.message = (f"{len(plan.segments)} segments, {plan.duration_s:.2f} s, "
                          f"{plan.n_samples} references")
        if not job.log.ok:
            return
        job.start_motors({j: (cfg.control_mode, cfg.gains) for j in ids},
                         f"start motors ({report.control_mode}, gains {list(cfg.gains)})")
        if cfg.led_ids:
            with job.step(f"LEDs on {list(cfg.led_ids)}", "set_leds"):
                client.set_leds(cfg.led_ids, True)
                leds[0] = True
        start_q = snap.vector(snap.positions, ids)
        # hold the measured pose (with the gravity feed-forward) while they open
        job.release_brakes(builder.build(start_q, torques=_feedforward(
            model, snap.positions, ids, start_q)))
        with job.step(f"stream {plan.n_samples} references ({plan.duration_s:.1f} s, "
                      f"{cfg.repeat_trj} round trips)", "stream") as st:
            _stream_trajectory(job, plan, builder, model, report, stop_event)
            st.message = (f"max tracking error {report.tracking['max_abs_error_rad']:.4f}"
                          f" rad, RMS {report.tracking['rms_error_rad']:.4f} rad")
            if report.interrupted:
                st.message += " (interrupted)"
        with job.step("settle and measure the final error", "settle") as st:
            time.sleep(settle_s)
            end = snapshot(client)
            assert job.hold is not None
            target = plan.state(plan.duration_s)[0] if not report.interrupted else (
                np.asarray(job.hold["position_ref_rad"], dtype=float))
            if end is not None:
                report.final_error_rad = {
                    j: float(target[k] - end.positions[j]) for k, j in enumerate(ids)}
            worst = max((abs(v) for v in report.final_error_rad.values()), default=0.0)
            st.message = f"max final error {worst:.4f} rad"
        job.finish()
        if leds[0]:
            with job.step("LEDs off", "set_leds"):
                client.set_leds(cfg.led_ids, False)
                leds[0] = False

    leds = [False]  # the LEDs are on: switched off at the end whatever happens

    def leds_off() -> None:
        if leds[0]:
            client.set_leds(cfg.led_ids, False)

    job.at_exit(leds_off)
    job.run(body)
    return report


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


def _stream_trajectory(job: Job, plan: TrajectoryPlan, builder: RefBuilder,
                       model: RobotModel | None, report: TrajectoryReport,
                       stop_event: threading.Event | None) -> None:
    """The streaming of :func:`run_trajectory`: one sample of the plan a period."""
    client = job.client
    ids = plan.joint_ids
    drive = TrackingStats(ids)
    e2e = TrackingStats(ids)
    faults = FaultLog(ids)
    samples = list(plan)
    last_cycle = -1
    sent_q: FloatArray | None = None
    last: Records | None = None

    def figures() -> dict[str, float]:
        return {"max_error_rad": float(drive.max_abs_error_rad.max())
                if drive.samples else 0.0, "rate_hz": 1.0 / stream.period_s}

    def next_reference(t: float) -> Reference:
        nonlocal last_cycle, sent_q, last
        sample = samples[min(stream.ticks, len(samples) - 1)]
        snap = snapshot(client)
        if snap is not None and snap.cycle != last_cycle:
            last_cycle = snap.cycle
            q = snap.vector(snap.positions, ids)
            drive.add(snap.vector(snap.ref_feedback, ids), q)
            if sent_q is not None:
                e2e.add(sent_q, q)
            faults.add(snap)
        stopping = stop_event is not None and stop_event.is_set()
        if stopping and last is not None:
            # hold where the reference is now
            positions = np.asarray(last["position_ref_rad"], dtype=float)
            velocities = np.zeros(len(ids))
            report.interrupted = True
        else:
            positions, velocities = sample.positions, sample.velocities
        measured = snap.positions if snap is not None else {}
        last = builder.build(positions, velocities,
                             _feedforward(model, measured, ids, positions))
        sent_q = np.asarray(positions, dtype=float)
        job.progress("trajectory", _phase_name(plan, sample.t_s), sample.t_s,
                     plan.duration_s, figures)
        return Reference(last, last=sample.is_last or stopping)

    with job.streaming() as stream:
        try:
            stream.control(next_reference)
        finally:
            report.samples_sent = stream.sent
    report.tracking = drive.summary()
    report.end_to_end = e2e.summary()
    report.fault_bits = faults.bits
