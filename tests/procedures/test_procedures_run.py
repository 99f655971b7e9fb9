"""Scripted procedures on the simulated MARM (the plugin's ``marm_server``: a lockstep
emulator with its server on a free port): the shipped examples pass; a deliberately
failing expectation fails its JUnit test case by name and leaves the robot stopped with
the brakes engaged; the CLI's exit code says so."""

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
from marmctl.cli import main
from marmctl.control.motor_state import snapshot, wait_for
from marmctl.procedures.report import StepStatus
from marmctl.procedures.runner import run_procedure
from marmctl.procedures.schema import load_procedure
from marmctl.protocol.messages import BrakeStatus, Cia402State, FaultBits
from marmctl.protocol.states import ClientState
from marmctl.testing import retry_on_stall

pytestmark = pytest.mark.timeout(60)

ROOT = Path(__file__).resolve().parents[2]
PROCEDURES = ROOT / "configs" / "procedures"

FAILING = """\
name: deliberately_failing
steps:
  - connect
  - discover: {expect: robot}
  - start_motors: {joints: [16, 26], mode: position}
  - release_brakes: {joints: [16, 26]}
  - move_to: {positions: {16: 0.05}, relative: true, duration_s: 0.5}
  - name: wrist 16 at 1.0 rad (deliberately wrong)
    expect: {position: {joints: {16: 1.0}, tolerance_rad: 0.01}}
  - name: never runs
    hold: {duration_s: 1.0}
  - engage_brakes
  - stop_motors
"""


def stopped_safely(client: MarmClient) -> tuple[bool, Any]:
    snap = wait_for(client, lambda s: all(b == BrakeStatus.ENGAGED for b in s.brakes.values())
                    and all(st != Cia402State.OPERATION_ENABLED for st in s.states.values()),
                    1.0)
    assert snap is not None
    ok = (all(b == BrakeStatus.ENGAGED for b in snap.brakes.values())
          and all(st != Cia402State.OPERATION_ENABLED for st in snap.states.values()))
    return ok, snap


def run(server: Any, proc: Any) -> tuple[Any, bool, Any, ClientState]:
    """run_procedure on a fresh client (again only on a scheduling stall of the machine:
    marmctl.testing.retry_on_stall); (report, stopped safely, snapshot, client state)."""
    end: list[Any] = []

    def job() -> Any:
        with MarmClient(*server.address) as client:
            report = run_procedure(client, proc)
            ok, snap = stopped_safely(client)
            end[:] = [ok, snap, client.state]
        return report

    report = retry_on_stall(job)
    return report, end[0], end[1], end[2]


@pytest.mark.parametrize("name", ["smoke", "calibration_check"])
def test_shipped_procedures_pass(marm_server: Any, name: str) -> None:
    proc = load_procedure(PROCEDURES / f"{name}.yaml")
    report, ok, _, _ = run(marm_server, proc)
    assert report.ok, report.to_json()
    assert [s.status for s in report.steps] == [StepStatus.PASSED] * len(proc.steps)
    assert ok


def test_the_gmv_procedure_fits_the_format(marm_server: Any) -> None:
    proc = load_procedure(PROCEDURES / "gmv.yaml")
    report, ok, _, _ = run(marm_server, proc)
    assert report.ok, report.to_json()
    release = next(s for s in report.steps if s.kind == "release_brakes")
    assert "without waiting" in release.message
    torque = next(s for s in report.steps if s.kind == "torque_trajectory")
    assert max(torque.details["drift_rad"].values()) < 0.02
    assert ok


def test_failing_expectation_stops_the_robot_and_fails_its_junit_case(
        marm_server: Any, tmp_path: Path) -> None:
    path = tmp_path / "failing.yaml"
    path.write_text(FAILING, encoding="utf-8")
    proc = load_procedure(path)
    report, ok, snap, state = run(marm_server, proc)
    # the robot: stopped, brakes engaged -- checked on the still-connected client
    assert ok, (snap.brakes, snap.states)
    assert state == ClientState.MOTORS_STOPPED
    assert not report.ok
    failure = report.first_failure
    assert failure is not None and failure.name == "wrist 16 at 1.0 rad (deliberately wrong)"
    assert failure.status is StepStatus.FAILED and failure.line == 8
    assert report.stop_reason is not None and failure.label in report.stop_reason
    statuses = {s.name: s.status for s in report.steps if not s.stop_procedure}
    assert statuses["never runs"] is StepStatus.SKIPPED
    stop = [s for s in report.steps if s.stop_procedure]
    assert [s.kind for s in stop] == ["engage_brakes", "stop_motors", "verify"]
    assert all(s.passed for s in stop)
    root = ET.fromstring(report.to_junit_xml())
    failed = [c for c in root.findall("testcase") if c.find("failure") is not None]
    assert [c.get("name") for c in failed] == ["06 wrist 16 at 1.0 rad (deliberately wrong)"]
    message = failed[0].find("failure").get("message")  # type: ignore[union-attr]
    assert message.startswith("step 6 'wrist 16 at 1.0 rad (deliberately wrong)' (expect) "
                              "failed: position not within 0.01 rad")


def test_cli_exit_code_and_junit_file(marm_server: Any, tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "failing.yaml"
    path.write_text(FAILING, encoding="utf-8")
    junit = tmp_path / "report.xml"
    host, port = marm_server.address
    env = {**os.environ, "NO_COLOR": "1"}
    cmd = [sys.executable, "-c", "import sys; from marmctl.cli import main; sys.exit(main())",
           "--host", host, "--port", str(port), "procedure", "run", str(path),
           "--junit", str(junit), "--json"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=50, env=env)
    assert done.returncode == 1, done.stderr
    assert "FAILED" in done.stderr and "deliberately wrong" in done.stderr
    doc = json.loads(done.stdout)
    assert doc["ok"] is False
    assert doc["first_failure"] == "step 6 'wrist 16 at 1.0 rad (deliberately wrong)' (expect)"
    root = ET.parse(junit).getroot()
    assert root.get("failures") == "1" and root.get("errors") == "0"
    # check without a robot (in this process): the same file is valid, a wrong one not
    assert main(["procedure", "check", str(path)]) == 0
    assert "OK" in capsys.readouterr().out
    bad = tmp_path / "bad.yaml"
    bad.write_text("steps:\n  - connect\n  - move_to: {positions: {16: 0.1}}\n")
    assert main(["procedure", "check", str(bad)]) == 1
    assert f"{bad}:3: steps[1] move_to: no motor is started" in capsys.readouterr().err


def _joint16(client: MarmClient) -> float:
    snap = wait_for(client, lambda s: 16 in s.positions, 1.0)
    assert snap is not None
    return float(snap.positions[16])


@pytest.mark.parametrize("move", [
    # the YAML, as a program would build it (load_procedure refuses it offline)
    {"positions": {16: 9.0}, "duration_s": 1.0},
    # a relative move slow enough offline, whose end is past +3.0 rad from where 16 is
    {"positions": {16: 5.0}, "relative": True, "duration_s": 4.0},
])
def test_a_move_past_the_joint_limit_is_refused_before_the_joint_moves(
        marm_server: Any, move: dict[str, Any]) -> None:
    """Issue 14.1: `procedure run` drove 16 from -0.75 to +2.999 (the limit is 3.0) and
    reported only "errors {16: -6.001} rad"; the shared check refuses the whole move
    before its first reference."""
    from marmctl.procedures.schema import (
        ConnectStep,
        DiscoverStep,
        EngageBrakesStep,
        MoveToStep,
        Procedure,
        ReleaseBrakesStep,
        StartMotorsStep,
        StopMotorsStep,
    )
    from marmctl.protocol.messages import ControlMode

    steps = (ConnectStep("connect", 2), DiscoverStep("discover", 3),
             StartMotorsStep("start", 4, (16,), ControlMode.POSITION),
             ReleaseBrakesStep("release", 5, (16,)),
             MoveToStep("past the limit", 6, **move),
             EngageBrakesStep("engage", 7), StopMotorsStep("stop", 8))
    proc = Procedure("past_the_limit", "", 4.0, steps)
    with MarmClient(*marm_server.address) as client:
        client.connect(0.004)
        client.retrieve_slave_info()
        before = _joint16(client)
        report = run_procedure(client, proc)
        after = _joint16(client)
        ok, _ = stopped_safely(client)
    failure = report.first_failure
    assert failure is not None and failure.name == "past the limit"
    assert failure.status is StepStatus.ERROR
    assert "of joint 16 is outside its limits -3.0000..+3.0000 rad" in failure.message
    assert "nothing was moved" in failure.message
    assert "stream" not in failure.details  # not one reference of the move was sent
    assert after == pytest.approx(before, abs=0.005)
    assert ok


RESET = """\
name: fault reset
steps:
  - connect
  - discover
  - reset_faults: {joints: [16]}
  - expect: {no_faults: [16]}
  - start_motors: {joints: [16], mode: position}
  - stop_motors
"""


def test_a_reset_faults_step_clears_a_latched_encoder_fault(marm_server: Any,
                                                            marm_emulator: Any,
                                                            tmp_path: Path) -> None:
    """Issue 14.3: a procedure can clear a latched drive fault (it used to fail on it
    until the server restarted)."""
    path = tmp_path / "reset.yaml"
    path.write_text(RESET, encoding="utf-8")
    proc = load_procedure(path)
    with MarmClient(*marm_server.address) as client:
        client.connect(0.004)
        client.retrieve_slave_info()
        marm_emulator.faults.encoder_fault(16)
        try:
            snap = wait_for(client, lambda s: s.states.get(16) == Cia402State.FAULT, 2.0)
        finally:
            marm_emulator.faults.encoder_fault(16, False)  # repaired, the fault stays latched
        assert snap is not None and snap.states[16] == Cia402State.FAULT
        latched = snapshot(client)
        assert latched is not None and latched.faults[16] & FaultBits.LINK_ENCODER
        report = run_procedure(client, proc)
    assert report.ok, report.to_json()
    reset = next(s for s in report.steps if s.kind == "reset_faults")
    assert reset.message == "fault reset of 16: no fault left (acknowledged)"
