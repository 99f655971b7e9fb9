"""The trajectory generator on the emulated MARM (``marm_server``: lockstep emulator and
its server on a free port, in a process of its own).

Stated bound (position mode, the default gains Kp 200 / Ki 0 / Kd 10, the shipped
configs/trajectory.yaml: 3 s quintic moves, 4 ms, gravity feed-forward): the drive's
tracking error (reference applied minus measured position) stays below 0.01 rad max and
0.003 rad RMS on every joint, and below 0.001 rad after the settle. Measured on the
emulator: max 0.8-0.9 mrad (shoulders, elbows), 0.7-1.3 mrad (wrists), RMS <= 0.74 mrad,
final < 1e-5 rad: the drive's motor-side position loop holds the link with N * Kp =
20 000 Nm/rad (docs/object-dictionary.md, "Gains"), as the real MIRROR arm tracks its
trajectories with these gains.
The reference stream stays between 225 and 500 Hz (rolling mean over
the server's window of 100) and the server never trips.

Robot jobs run through :func:`marmctl.testing.retry_on_stall`: a run is repeated (with a
warning) only when the test process's *own* stream figures show that the machine held it
up (a gap > 45 ms, or its sender-side rate out of band); a server that trips on an
in-band stream fails the test.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any

import numpy as np
import pytest

from marmctl import MarmClient
from marmctl.apps import load_trajectory_config
from marmctl.apps.model import JointLimits
from marmctl.apps.trajectory_job import run_trajectory
from marmctl.control.motor_state import snapshot
from marmctl.control.progress import JobProgress
from marmctl.control.refs import RefBuilder
from marmctl.control.stream import RATE_MAX_HZ, RATE_MIN_HZ
from marmctl.protocol.messages import (
    AuxOp,
    BrakeStatus,
    Cia402State,
    ControlMode,
)
from marmctl.testing import retry_on_stall

pytestmark = pytest.mark.timeout(60)

#: (max, RMS) bound of the drive's tracking error, by joint index within the arm
BOUND_RAD = dict.fromkeys(range(1, 7), (0.01, 0.003))
#: A reference this much later than its period leaves the drive on a stale reference
#: while the arm moves on at up to ~0.9 rad/s (the plan's fastest joint): alone worth
#: 7 mrad of the 10 mrad bound. A run that missed the bound with such a hold-up of the
#: test process's own stream is the machine's doing, and is run again.
STALE_REFERENCE_S = 0.008


def tracks_within_bounds(report: Any) -> bool:
    return all(report.max_error_rad[j] < BOUND_RAD[j % 10][0]
               and report.rms_error_rad[j] < BOUND_RAD[j % 10][1]
               for j in report.max_error_rad)


def retry_on_stale_references(job: Any, period_s: float, attempts: int = 3) -> Any:
    """:func:`retry_on_stall`, and again while the bound was missed on a stream gap
    longer than the period + STALE_REFERENCE_S (a warning names each retry)."""
    for attempt in range(1, attempts + 1):
        report = retry_on_stall(job)
        gap = report.stream.max_gap_s if report.stream is not None else 0.0
        if (tracks_within_bounds(report) or gap <= period_s + STALE_REFERENCE_S
                or attempt == attempts):
            return report
        warnings.warn(f"trajectory attempt {attempt} missed the bound with a "
                      f"{gap * 1e3:.0f} ms gap in its own stream; running it again",
                      RuntimeWarning, stacklevel=2)
    raise AssertionError("unreachable")  # pragma: no cover


def test_trajectory_tracks_within_the_bound_and_the_rate_stays_in_band(
        marm_server: Any) -> None:
    cfg = dataclasses.replace(load_trajectory_config(), repeat_trj=1)  # 9 s of motion
    seen: list[JobProgress] = []
    after: list[Any] = []

    def job() -> Any:
        seen.clear()
        with MarmClient(*marm_server.address) as client:
            report = run_trajectory(client, cfg, progress=seen.append)
            after[:] = [snapshot(client)]
        return report

    report = retry_on_stale_references(job, cfg.period_ms / 1000.0)
    assert report.error is None, report.error
    assert report.ok, report.to_dict()
    # every joint under its stated bound
    for jid in cfg.joint_ids:
        max_bound, rms_bound = BOUND_RAD[jid % 10]
        assert report.max_error_rad[jid] < max_bound, (jid, report.max_error_rad[jid])
        assert report.rms_error_rad[jid] < rms_bound, (jid, report.rms_error_rad[jid])
        assert abs(report.final_error_rad[jid]) < 0.001, (jid, report.final_error_rad[jid])
    # the whole plan was streamed, at 225-500 Hz throughout, and the server never tripped
    assert report.samples_sent == report.samples_planned == 2250
    stream = report.stream
    assert stream is not None
    assert stream.rolling_min_hz >= RATE_MIN_HZ and stream.rolling_max_hz <= RATE_MAX_HZ
    assert stream.rolling_window == 100
    assert report.server["rate_violations"] == 0 and report.server["comm_breaks"] == 0
    assert report.server["refs_rejected"] == 0
    assert report.safety_events == []
    # brakes engaged, motors stopped
    end = after[0]
    assert end is not None
    assert all(end.brakes[j] == BrakeStatus.ENGAGED for j in cfg.joint_ids)
    assert all(end.states[j] != Cia402State.OPERATION_ENABLED for j in cfg.joint_ids)
    assert [s.kind for s in report.steps] == ["prepare", "plan", "start_motors", "set_leds",
                                             "release_brakes", "stream", "settle",
                                             "engage_brakes", "stop_motors", "set_leds"]
    # live progress: every phase of the plan reported
    phases = [p.phase for p in seen]
    assert phases[0] == "homing"
    assert {"to trajectory 1/1", "back to homing 1/1"} <= set(phases)


def test_ref_builder_clamps_to_the_limits() -> None:
    limits = {16: JointLimits(16, "arm1_joint6", -1.0, 1.0, 2.0, 5.0)}
    builder = RefBuilder([16, 26], ControlMode.POSITION, (200, 0, 10, 0, 0), limits)
    rec = builder.build([3.0, 3.0], [9.0, 9.0], [-9.0, -9.0], aux_op=AuxOp.BRAKE_RELEASE)
    assert rec["position_ref_rad"][0] == pytest.approx(1.0 - 1e-3)
    assert rec["position_ref_rad"][1] == pytest.approx(3.0)  # no limits known
    assert rec["velocity_ref_rad_s"][0] == pytest.approx(2.0)
    assert rec["torque_ref_Nm"][0] == pytest.approx(-5.0)
    assert list(rec["aux_op"]) == [AuxOp.BRAKE_RELEASE] * 2
    assert list(rec["control_mode"]) == [ControlMode.POSITION] * 2
    gains = builder.build([0, 0], gains=np.array([[1, 2, 3, 4, 5], [6, 7, 8, 9, 10]]))
    assert gains["gains"][1].tolist() == [6, 7, 8, 9, 10]
