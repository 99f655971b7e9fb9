"""The GMV test procedure (paper figure 11) on a :class:`~marmctl.client.MarmClient`.

Theory of operation
===================

The MIRROR partner GMV drives the robot in torque: their application computes the
gravity torque of every joint (a centralised controller). Figure 11, step by step:

1. start the motors in IMPEDANCE mode;
2. send the brake release *without waiting for the brake status* -- here the aux
   operation BRAKE_RELEASE carried by the references themselves (the protocol's aux
   command, paper: "aux op/index/value"), not the RELEASE_BRAKES command that waits for
   the confirmation;
3. immediately send torque references that compensate gravity (the impedance holds the
   pose meanwhile, its gains at their start values), every period;
4. decision -- does every brake status read RELEASED (within ``brake_timeout_s``)?

   * yes: send the torque trajectory with stiffness and damping reduced to zero
     (smooth ramp; pure torque control: the gravity torque at the measured pose plus the
     optional ``torque_offsets``), for ``torque_duration_s``; then the gains ramp back,
     LAST_REF, brakes engaged, motors stopped;
   * no (a brake stayed ENGAGED, or the server's safety checks stopped the robot -- a
     brake that does not open raises a drive fault and an EMCY, and the server's
     recovery engages every brake): the **stop procedure** -- brakes engaged, motors
     stopped, both checked in the telemetry.

The report (:class:`~marmctl.procedures.report.ProcedureReport`) has one step per box of
the flow chart; the decision is a step of its own that FAILS when the stop branch is
taken, so ``report.ok`` is False and ``marmctl procedure run gmv`` exits non-zero.
``report.branch`` is ``"torque trajectory"`` or ``"stop procedure"``.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

from marmctl.apps.model import RobotModel
from marmctl.apps.runner import (
    ProgressCallback,
    Records,
    RefBuilder,
    ReferenceStream,
    _SafetyLog,
    prepare_client,
    release_brakes_unconfirmed,
    torque_trajectory,
)
from marmctl.apps.usecase_config import DEFAULT_GRAVITY_CONFIG_PATH, GravityConfig
from marmctl.client import MarmClient
from marmctl.control.stop_procedure import stop_procedure
from marmctl.errors import MarmError
from marmctl.procedures.report import ProcedureReport, StepFailed, StepLog, StepStatus
from marmctl.protocol.messages import ControlMode

__all__ = ["BRANCH_STOP", "BRANCH_TORQUE", "GmvConfig", "run_gmv"]

#: ``report.branch`` when the brakes were released.
BRANCH_TORQUE = "torque trajectory"
#: ``report.branch`` when they were not.
BRANCH_STOP = "stop procedure"

_DRIVES = tuple(10 * a + j for a in (1, 2, 3) for j in range(1, 7))
_URDF = DEFAULT_GRAVITY_CONFIG_PATH.parent / "urdf" / "marm.urdf"


@dataclass(frozen=True)
class GmvConfig:
    """Parameters of the GMV test procedure.

    :ivar joints: the joints under test (default: every drive).
    :ivar gains: the impedance gains the motors start with (stiffness, damping, tau_p,
        tau_f, tau_d); stiffness and damping are ramped to zero for the torque
        trajectory.
    :ivar brake_timeout_s: how long the brake status may take to read RELEASED.
    :ivar ramp_time_s: each gain ramp (down before, up after the torque trajectory).
    :ivar torque_duration_s: the torque trajectory at zero gains.
    :ivar torque_offsets: per joint ``(amplitude_Nm, frequency_Hz)``: a sine added to
        the gravity torque during the torque trajectory (default none: gravity only).
    :ivar drift_limit_rad: the torque trajectory passes when no joint moved more than
        this at zero gains (None: not checked).
    """

    period_s: float = 0.004
    joints: tuple[int, ...] = _DRIVES
    gains: tuple[float, float, float, float, float] = (1000.0, 10.0, 1.0, 0.7, 0.007)
    urdf_path: Path = _URDF
    brake_timeout_s: float = 0.5
    ramp_time_s: float = 1.0
    torque_duration_s: float = 2.0
    torque_offsets: Mapping[int, tuple[float, float]] = field(
        default_factory=lambda: MappingProxyType({}))
    drift_limit_rad: float | None = 0.05

    def __post_init__(self) -> None:
        """Check the parameters.

        :raises ValueError: a period outside 2.0-4.44 ms, no joints, not 5 gains, a
            non-positive time, an offset joint that is not under test.
        """
        if not 0.002 - 1e-9 <= self.period_s <= 1.0 / 225.0 + 1e-9:
            raise ValueError(f"period_s {self.period_s!r} outside 2.0-4.44 ms")
        if not self.joints:
            raise ValueError("no joints")
        if len(self.gains) != 5:
            raise ValueError(f"expected 5 gains, got {self.gains!r}")
        for name in ("brake_timeout_s", "ramp_time_s", "torque_duration_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        extra = [j for j in self.torque_offsets if j not in self.joints]
        if extra:
            raise ValueError(f"torque_offsets for joint(s) {extra} that are not under test")

    @classmethod
    def from_gravity_config(cls, cfg: GravityConfig, **overrides: object) -> GmvConfig:
        """From a gravity-compensation configuration (period, joints, gains, URDF, ramp).

        :raises ValueError: a bad override (see the class).
        :raises TypeError: an unknown override.
        """
        values: dict[str, object] = {
            "period_s": cfg.period_s, "joints": tuple(cfg.joints),
            "gains": tuple(cfg.gains), "urdf_path": cfg.model.urdf_path,
            "ramp_time_s": cfg.ramp_time_s,
        }
        values.update(overrides)
        return cls(**values)  # type: ignore[arg-type]


def run_gmv(client: MarmClient, cfg: GmvConfig | None = None, *,
            progress: ProgressCallback | None = None,
            stop_event: threading.Event | None = None,
            model: RobotModel | None = None) -> ProcedureReport:
    """Run the GMV test procedure (figure 11); see the module docstring.

    :param client: a client, connected or not (it is connected at ``cfg.period_s`` and
        the slaves are retrieved when needed). It stays connected.
    :param cfg: the parameters (default :class:`GmvConfig`).
    :param progress: called with a :class:`~marmctl.apps.runner.JobProgress` about 10
        times a second while streaming.
    :param stop_event: set it (Ctrl-C) to end the torque trajectory early (the gains
        ramp back first).
    :param model: the controller model (default: from ``cfg.urdf_path``).
    :returns: the step-by-step report; ``report.ok`` is False when the stop branch was
        taken or any step failed.
    :raises KeyboardInterrupt: after the stop procedure.
    """
    cfg = cfg or GmvConfig()
    t_start = time.monotonic()
    report = ProcedureReport(name="gmv", source="marmctl.apps.gmv (paper figure 11)")
    log = StepLog()
    report.steps = log.steps
    model = model or RobotModel.from_urdf(cfg.urdf_path)
    ids = cfg.joints
    limits = {j: model.joint_limits(j) for j in ids}
    builder = RefBuilder(ids, ControlMode.IMPEDANCE, cfg.gains, limits)
    last: Records | None = None
    stream: ReferenceStream | None = None
    with _SafetyLog(client) as safety:
        try:
            with log.step(f"connect and retrieve the slave info "
                          f"({cfg.period_s * 1e3:g} ms)", "prepare"):
                snap = prepare_client(client, cfg.period_s, model.joint_ids)
            with log.step("start motors in impedance mode", "start_motors") as st:
                client.start_motors({j: (ControlMode.IMPEDANCE, cfg.gains) for j in ids})
                st.message = f"{len(ids)} motors, gains {list(cfg.gains)}"
            stream = ReferenceStream(client)
            with stream:
                with log.step("send brake release (no wait for the brake status)",
                              "release_brakes") as st:
                    st.message = "aux op BRAKE_RELEASE carried by the references"
                with log.step("send torque references that compensate gravity",
                              "gravity_torque") as st:
                    out = release_brakes_unconfirmed(client, stream, builder, model,
                                                     snap.positions, cfg.brake_timeout_s)
                    last = out.last
                    report.details["brake_wait_s"] = out.waited_s
                    st.message = (f"{out.references} references with the gravity torque in "
                                  f"{out.waited_s:.3f} s")
                with log.step("brake status RELEASED?", "decision") as st:
                    if not out.released:
                        raise StepFailed(f"no -> stop procedure: {out.problem}")
                    st.message = (f"yes: every brake RELEASED after "
                                  f"{out.waited_s * 1e3:.0f} ms -> torque trajectory")
                if out.released:
                    report.branch = BRANCH_TORQUE
                    with log.step("torque trajectory: stiffness and damping to zero",
                                  "torque_trajectory") as st:
                        torque = torque_trajectory(
                            client, stream, builder, model, cfg.gains, cfg.ramp_time_s,
                            cfg.torque_duration_s, offsets=cfg.torque_offsets,
                            stop_event=stop_event, progress=progress, job="gmv")
                        last = torque.last
                        drift = torque.max_drift_rad
                        report.details["max_drift_rad"] = drift
                        report.details["drift_rad"] = {str(j): v for j, v in
                                                       torque.drift_rad.items()}
                        st.message = (f"{torque.compensating_s:.2f} s at zero gains, max "
                                      f"drift {drift:.4f} rad")
                        limit = cfg.drift_limit_rad
                        if limit is not None and drift > limit:
                            raise StepFailed(f"a joint drifted {drift:.4f} rad > "
                                             f"{limit:g} rad at zero gains",
                                             {"drift_rad": torque.drift_rad})
            if report.branch == BRANCH_TORQUE and log.ok:
                with log.step("engage brakes", "engage_brakes"):
                    client.engage_brakes(ids)
                with log.step("stop motors", "stop_motors"):
                    client.stop_motors()
            else:
                report.branch = report.branch or BRANCH_STOP
                report.stop_reason = _reason(log)
                stop_procedure(client, log, ids, last)
        except MarmError:
            report.branch = BRANCH_STOP if report.branch is None else report.branch
            report.stop_reason = _reason(log)
            stop_procedure(client, log, ids, last)
        except KeyboardInterrupt:
            report.stop_reason = "interrupted (Ctrl-C)"
            stop_procedure(client, log, ids, last)
            raise
        finally:
            if stream is not None:
                report.details["stream"] = stream.stats().to_dict()
            report.details["safety_events"] = safety.lines()
            report.duration_s = time.monotonic() - t_start
    return report


def _reason(log: StepLog) -> str:
    for step in log.steps:
        if step.status in (StepStatus.FAILED, StepStatus.ERROR):
            return f"{step.label}: {step.message}"
    return "the procedure did not complete"
