"""The GMV test procedure (paper figure 11) on the emulated MARM (``marm_server``):
it passes on a healthy robot; with the fault "brake fails to release" injected on one
drive, the stop branch runs, the brakes end engaged, the motors stopped, and
``marmctl procedure run gmv`` exits non-zero."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import pytest

from marmctl import MarmClient
from marmctl.apps.gmv import BRANCH_STOP, BRANCH_TORQUE, GmvConfig, run_gmv
from marmctl.control.motor_state import MotorSnapshot, wait_for
from marmctl.procedures.report import ProcedureReport, StepStatus
from marmctl.protocol.messages import BrakeStatus, Cia402State
from marmctl.testing import retry_on_stall

pytestmark = pytest.mark.timeout(60)

FLOW = ["prepare", "start_motors", "release_brakes", "gravity_torque", "decision"]


def safely_stopped(snap: MotorSnapshot) -> bool:
    return (all(b == BrakeStatus.ENGAGED for b in snap.brakes.values())
            and all(s != Cia402State.OPERATION_ENABLED for s in snap.states.values()))


def run(server: Any) -> tuple[ProcedureReport, MotorSnapshot]:
    after: list[Any] = []

    def job() -> ProcedureReport:
        with MarmClient(*server.address) as client:
            report = run_gmv(client, GmvConfig(torque_duration_s=2.0, ramp_time_s=1.0))
            after[:] = [wait_for(client, safely_stopped, 1.0)]
        return report

    report = retry_on_stall(job)
    assert after[0] is not None
    return report, after[0]


def test_gmv_passes_on_the_emulator(marm_server: Any) -> None:
    report, end = run(marm_server)
    assert report.ok, report.to_json()
    assert report.branch == BRANCH_TORQUE and report.stop_reason is None
    assert [s.kind for s in report.steps] == [*FLOW, "torque_trajectory", "engage_brakes",
                                             "stop_motors"]
    decision = report.steps[4]
    assert decision.message.startswith("yes: every brake RELEASED")
    assert report.details["brake_wait_s"] < 0.5
    assert report.details["max_drift_rad"] < 0.02
    assert report.details["safety_events"] == []
    assert safely_stopped(end)


def test_a_brake_that_fails_to_release_takes_the_stop_branch(marm_server: Any) -> None:
    marm_server.emulator.faults.brake_fails(12)
    report, end = run(marm_server)
    assert not report.ok
    assert report.branch == BRANCH_STOP
    kinds = [s.kind for s in report.steps]
    assert kinds[:5] == FLOW and "torque_trajectory" not in kinds
    decision = report.steps[4]
    assert decision.status is StepStatus.FAILED
    assert decision.message.startswith("no -> stop procedure")
    assert "12" in decision.message  # the drive whose brake stayed engaged (or its EMCY)
    stop = [s for s in report.steps if s.stop_procedure]
    assert {"engage_brakes", "stop_motors", "verify"} <= {s.kind for s in stop}
    assert all(s.passed for s in stop), [s.to_dict() for s in stop]
    assert report.stop_reason is not None and "decision" in report.stop_reason
    # the robot: every brake engaged (12 never opened), no drive enabled
    assert safely_stopped(end), (end.brakes, end.states)
    assert end.brakes[12] == BrakeStatus.ENGAGED


def test_cli_exits_non_zero_on_the_stop_branch(marm_server: Any, tmp_path: Path) -> None:
    marm_server.emulator.faults.brake_fails(26)
    host, port = marm_server.address
    junit = tmp_path / "gmv.xml"
    done = subprocess.run(
        [sys.executable, "-c", "import sys; from marmctl.cli import main; sys.exit(main())",
         "--host", host, "--port", str(port), "procedure", "run", "gmv", "--junit",
         str(junit), "--json"],
        capture_output=True, text=True, timeout=50, env={**os.environ, "NO_COLOR": "1"})
    assert done.returncode == 1, done.stderr
    doc = json.loads(done.stdout)
    assert doc["ok"] is False and doc["branch"] == BRANCH_STOP
    assert doc["first_failure"] == "step 5 'brake status RELEASED?' (decision)"
    root = ET.parse(junit).getroot()
    failed = [c.get("name") for c in root.findall("testcase") if c.find("failure") is not None]
    assert failed == ["05 brake status RELEASED?"]
