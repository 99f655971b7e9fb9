"""Torque control on an open reference stream: the building blocks of the GMV procedure
(paper figure 11) and of the procedures' ``torque_trajectory`` / ``gravity_comp`` steps.

* :func:`release_brakes_unconfirmed` -- the brake release carried by the references
  (aux operation BRAKE_RELEASE), without waiting for the brake status, while the
  references hold the pose with the gravity torque;
* :func:`torque_trajectory` -- stiffness and damping ramped to zero, pure torque (the
  gravity torque at the measured pose, plus optional sines) for a time, ramped back,
  LAST_REF.
"""

from __future__ import annotations

import functools
import math
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from marmctl.apps.gravity import GravityCompensation, Phase
from marmctl.apps.model import RobotModel
from marmctl.client import MarmClient
from marmctl.control.jobs import fault_names
from marmctl.control.motor_state import MotorSnapshot, snapshot
from marmctl.control.progress import ProgressCallback, ProgressThrottle
from marmctl.control.refs import Records, RefBuilder
from marmctl.control.steps import StepFailed
from marmctl.control.stream import Reference, ReferenceStream
from marmctl.errors import SafetyStop
from marmctl.protocol.messages import AuxOp, BrakeStatus

__all__ = ["ReleaseOutcome", "TorqueOutcome", "gravity_vector",
           "release_brakes_unconfirmed", "torque_trajectory"]

FloatArray = npt.NDArray[np.float64]


def gravity_vector(model: RobotModel, measured: Mapping[int, float],
                   ids: Sequence[int]) -> FloatArray:
    """The model's gravity torques at the measured pose, as a vector in ``ids`` order."""
    g = model.gravity_torques(measured)
    return np.array([g[model.index(j)] for j in ids], dtype=float)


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
        return gravity_vector(model, pos, ids) if model is not None else None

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
                       + (f" (fault bits {fault_names(bits)})" if bits else ""))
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
    throttle = ProgressThrottle(progress)
    first = snapshot(client)
    if first is None:
        raise StepFailed("no telemetry")
    snap: MotorSnapshot = first
    comp.start(0.0, snap.positions)
    drift = np.zeros(n)
    q0: FloatArray | None = None
    t_first = t_last = 0.0
    total = 2 * ramp_time_s + duration_s
    stopped = interrupted = False
    scale_mask = np.array([1.0, 1.0, 0.0, 0.0, 0.0])

    def next_reference(now: float) -> Reference:
        nonlocal snap, q0, t_first, t_last, stopped, interrupted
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
        throttle(job, refs.phase.value, now, total,
                 functools.partial(dict, drift_rad=float(drift.max()), stiffness_scale=s))
        return Reference(rec, last=refs.is_last)

    last = stream.control(next_reference)
    assert last is not None
    return TorqueOutcome(last.refs, {j: float(drift[i]) for i, j in enumerate(ids)},
                         t_last - t_first, interrupted)
