"""Gravity compensation as a job (paper section 4) on the job template.

Motors started in impedance mode with the configured gains; the measured pose held
(impedance + the gravity torque as feed-forward) while the brakes are released;
stiffness and damping ramped smoothly to zero while the gravity torques of the URDF
model at the measured joint positions are sent every period (pure torque mode:
impedance with zero gains); then the gains ramp back, LAST_REF, brakes, motors.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from marmctl.apps.gravity import GravityCompensation, Phase
from marmctl.apps.model import RobotModel
from marmctl.apps.torque import gravity_vector
from marmctl.control.jobs import FaultLog, Job, JobReport, mrad
from marmctl.control.motor_state import MotorSnapshot, snapshot
from marmctl.control.progress import ProgressCallback
from marmctl.control.refs import RefBuilder
from marmctl.control.stream import Reference
from marmctl.protocol.messages import ControlMode

if TYPE_CHECKING:
    from rich.console import RenderableType

    from marmctl.apps.usecase_config import GravityConfig
    from marmctl.client import MarmClient

__all__ = ["GravityReport", "run_gravity_comp"]

FloatArray = npt.NDArray[np.float64]


@dataclass
class GravityReport(JobReport):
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
            **self.common_dict(),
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
            table.add_row(str(jid), mrad(self.drift_rad.get(jid)),
                          f"{self.max_torque_Nm.get(jid, 0.0):.2f}")
        return Group(table, *self.render_common())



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

    :param client: a client, connected or not (see
        :func:`~marmctl.apps.trajectory_job.run_trajectory`).
    :param cfg: the loaded configuration (:func:`~marmctl.apps.load_gravity_config`).
    :param duration_s: time at zero gains; None = ``cfg.duration_s`` (which may be
        None too: until ``stop_event``).
    :param stop_event: set it to end the compensation (the gains ramp back).
    :param gravity: False sends zero torque instead of the gravity torque (everything
        else the same): the arm falls -- the proof that the compensation is real.
    :param model: the controller model (default: from ``cfg.model.urdf_path``); e.g. a
        ``mass_scale`` model to test a wrong one.
    :param progress: called with a :class:`~marmctl.control.progress.JobProgress`
        about 10 times a second.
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
    duration = cfg.duration_s if duration_s is None else duration_s
    if duration is None and stop_event is None:
        raise ValueError("gravity compensation without a duration needs a stop_event")
    ids = cfg.joints
    report = GravityReport(config_path=str(cfg.source_path), joint_ids=ids,
                           gains=tuple(cfg.gains), period_s=cfg.period_s,
                           ramp_time_s=cfg.ramp_time_s, duration_s=duration, gravity=gravity)
    job = Job(client, ids, report=report, progress=progress)
    model = model or RobotModel.from_urdf(cfg.model.urdf_path)
    limits = {j: model.joint_limits(j) for j in ids}
    builder = RefBuilder(ids, ControlMode.IMPEDANCE, cfg.gains, limits)

    def body() -> None:
        snap = job.prepare(cfg.period_s, model.joint_ids)
        if snap is None:
            return
        job.start_motors({j: (ControlMode.IMPEDANCE, cfg.gains) for j in ids},
                         f"start motors (impedance, gains {list(cfg.gains)})")
        q = snap.vector(snap.positions, ids)
        tau = gravity_vector(model, snap.positions, ids) if gravity else None
        job.release_brakes(builder.build(q, np.zeros(len(ids)), tau))
        comp = GravityCompensation(model, cfg.gains, cfg.ramp_time_s, duration, ids)
        what = "gravity torques" if gravity else "ZERO torques (gravity switched off)"
        with job.step(f"ramp gains to zero, send {what}, ramp back", "compensate") as st:
            _stream_gravity(job, comp, builder, gravity, report, stop_event, extra_torque)
            st.message = (f"max drift {report.max_drift_rad:.4f} rad over "
                          f"{report.compensating_s:.2f} s at zero gains")
            if report.interrupted:
                st.message += " (stopped early)"
        job.finish()

    job.run(body)
    return report


def _stream_gravity(job: Job, comp: GravityCompensation, builder: RefBuilder,
                    gravity: bool, report: GravityReport,
                    stop_event: threading.Event | None,
                    extra_torque: Callable[[float], Mapping[int, float]] | None) -> None:
    """The streaming of :func:`run_gravity_comp`: the compensation's references."""
    client = job.client
    ids = comp.joints
    n = len(ids)
    drift = np.zeros(n)
    q0: FloatArray | None = None
    q_last = np.zeros(n)
    tmax = np.zeros(n)
    comp_start = comp_end = None
    faults = FaultLog(ids)
    phase = None
    stopped = False
    total = (None if comp.duration_s is None
             else 2 * comp.ramp.ramp_time_s + comp.duration_s)
    first = snapshot(client)
    assert first is not None
    snap: MotorSnapshot = first
    comp.start(0.0, snap.positions)

    def next_reference(now: float) -> Reference:
        nonlocal snap, q0, q_last, comp_start, comp_end, phase, stopped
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
        faults.add(snap)
        positions = np.array([refs.positions[j] for j in ids])
        g = np.array([refs.torques[j] for j in ids])
        np.maximum(tmax, np.abs(g), out=tmax)
        torques = g if gravity else np.zeros(n)
        if extra_torque is not None:
            extra = extra_torque(now)
            torques = torques + np.array([extra.get(j, 0.0) for j in ids])
        rec = builder.build(positions, np.zeros(n), torques, refs.gains)
        figures = {"drift_rad": float(drift.max()), "stiffness": float(refs.gains[0])}
        job.progress("gravity-comp", refs.phase.value, now, total,
                     functools.partial(dict, figures))
        return Reference(rec, last=refs.is_last)

    with job.streaming() as stream:
        stream.control(next_reference)
    if q0 is not None and comp_start is not None and comp_end is not None:
        report.compensating_s = comp_end - comp_start
        report.drift_rad = {j: float(drift[i]) for i, j in enumerate(ids)}
        report.final_offset_rad = {j: float(q_last[i] - q0[i]) for i, j in enumerate(ids)}
    report.max_torque_Nm = {j: float(tmax[i]) for i, j in enumerate(ids)}
    report.fault_bits = faults.bits
