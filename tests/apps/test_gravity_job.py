"""Gravity compensation on the emulated MARM (``marm_server``).

With stiffness and damping ramped to zero and the gravity torques of the URDF model sent
every period, each of the 18 joints drifts less than 0.02 rad over 5 s (measured: ~1e-7
rad: the controller's model is the simulator's URDF). The same run with the gravity
torque switched off lets the arm fall -- the shoulders move more than 0.1 rad in 1 s at
zero gains -- which proves that the compensation is real. Both runs end with the gains
ramped back, the brakes engaged and the motors stopped.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import pytest

from marmctl import MarmClient
from marmctl.apps import load_gravity_config
from marmctl.apps.gravity_job import GravityReport, run_gravity_comp
from marmctl.control.motor_state import snapshot
from marmctl.protocol.messages import BrakeStatus, Cia402State
from marmctl.testing import SimServerProcess, retry_on_stall, wait_until_described

pytestmark = pytest.mark.timeout(60)

DRIFT_LIMIT_RAD = 0.02


def config(ramp_s: float) -> Any:
    # 4 ms instead of the file's 2 ms: at 500 Hz the band has no room on its fast side
    # for the stream to catch up after a hold-up of the (shared) test machine
    return dataclasses.replace(load_gravity_config(), ramp_time_s=ramp_s, period_ms=4.0)


def run(server: Any | None, duration_s: float, gravity: bool, ramp_s: float) -> tuple[
        GravityReport, Any]:
    """The job on ``server``; ``None``: on a new simulated MARM for every attempt (a run
    that lets the arms fall leaves them fallen: a retry must start from the same pose)."""
    after: list[Any] = []

    def on(address: tuple[str, int]) -> GravityReport:
        with MarmClient(*address) as client:
            report = run_gravity_comp(client, config(ramp_s), duration_s, gravity=gravity)
            after[:] = [snapshot(client)]
        return report

    def job() -> GravityReport:
        if server is not None:
            return on(server.address)
        with SimServerProcess() as fresh:
            wait_until_described(fresh.address, 23)
            return on(fresh.address)

    return retry_on_stall(job), after[0]


def assert_stopped_safely(report: GravityReport, end: Any) -> None:
    assert end is not None
    assert all(end.brakes[j] == BrakeStatus.ENGAGED for j in report.joint_ids)
    assert all(end.states[j] != Cia402State.OPERATION_ENABLED for j in report.joint_ids)
    assert [s.kind for s in report.steps][-2:] == ["engage_brakes", "stop_motors"]


def test_zero_gains_and_gravity_torques_hold_every_joint(marm_server: Any) -> None:
    report, end = run(marm_server, 5.0, gravity=True, ramp_s=1.0)
    assert report.ok, report.to_dict()
    assert report.compensating_s >= 4.95
    assert set(report.drift_rad) == set(report.joint_ids) and len(report.joint_ids) == 18
    for jid, drift in report.drift_rad.items():
        assert drift < DRIFT_LIMIT_RAD, (jid, drift)
    assert [p for p, _ in report.phases] == ["ramp_down", "compensating", "ramp_up", "done"]
    # the shoulders carry real torque: the compensation is not trivially zero
    assert max(report.max_torque_Nm[j] for j in (12, 22, 32)) > 5.0
    assert report.server["rate_violations"] == 0 and report.server["comm_breaks"] == 0
    assert_stopped_safely(report, end)


def test_without_the_gravity_torque_the_arm_falls() -> None:
    report, end = run(None, 1.0, gravity=False, ramp_s=0.5)
    assert report.error is None, report.error
    assert report.compensating_s >= 0.95
    falls = {j: report.drift_rad[j] for j in (12, 22, 32)}
    assert all(d > 0.1 for d in falls.values()), falls
    assert report.max_drift_rad > 5 * DRIFT_LIMIT_RAD
    assert_stopped_safely(report, end)


def test_cli_run_gravity_comp_reports_json(marm_server: Any, tmp_path: Path) -> None:
    import json
    import os
    import subprocess
    import sys

    from marmctl.apps.usecase_config import DEFAULT_GRAVITY_CONFIG_PATH

    text = DEFAULT_GRAVITY_CONFIG_PATH.read_text(encoding="utf-8")
    text = (text.replace("UDP_period_ms: 2 ", "UDP_period_ms: 4 ")
            .replace("ramp_time_sec: 2.0", "ramp_time_sec: 0.3")
            .replace("${PWD}/urdf/marm.urdf", str(DEFAULT_GRAVITY_CONFIG_PATH.parent
                                                  / "urdf" / "marm.urdf")))
    cfg = tmp_path / "gravity.yaml"
    cfg.write_text(text, encoding="utf-8")
    host, port = marm_server.address
    for attempt in range(3):
        done = subprocess.run(
            [sys.executable, "-c", "import sys; from marmctl.cli import main; "
             "sys.exit(main())", "--host", host, "--port", str(port), "--json", "run",
             "gravity-comp", "--config", str(cfg), "--duration", "0.5"],
            capture_output=True, text=True, timeout=50, env={**os.environ, "NO_COLOR": "1"})
        doc = json.loads(done.stdout) if done.stdout.strip().startswith("{") else {}
        stalled = doc.get("stream") and (doc["stream"]["max_gap_s"] > 0.045
                                         or not doc["stream"]["within_band"])
        if done.returncode == 0 or not stalled or attempt == 2:
            break
    assert done.returncode == 0, done.stderr
    assert doc["ok"] is True and doc["period_s"] == 0.004 and doc["ramp_time_s"] == 0.3
    assert doc["max_drift_rad"] < DRIFT_LIMIT_RAD
    assert doc["steps"][-1]["kind"] == "stop_motors"
    assert "gravity compensation: 18 joints" in done.stderr
