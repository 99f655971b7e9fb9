"""Fault steps end to end on the simulated MARM: the shipped fault-reaction procedure
passes with its measured reaction times; a bound tighter than the reaction fails and
names its step; against a server that reports a real bus the fault steps are refused
before anything moves, and so is INJECT_FAULT itself."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import pytest

from marmctl import MarmClient
from marmctl.errors import CommandRejected
from marmctl.procedures.report import StepStatus
from marmctl.procedures.runner import run_procedure
from marmctl.procedures.schema import load_procedure
from marmctl.protocol.messages import FaultKind, Status
from marmctl.testing import SimServerProcess, retry_on_stall

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[2]
FAULT_REACTIONS = ROOT / "configs" / "procedures" / "fault_reactions.yaml"

TOO_TIGHT = """\
name: emcy_too_tight
steps:
  - connect
  - discover
  - start_motors: {joints: [11, 12], mode: position}
  - release_brakes
  - inject: {node: 12, fault: emcy, code: 0x5000}
  - name: brakes within 5 ms
    expect: {brakes: {joints: [11, 12], status: engaged}, state: motors_stopped,
             within_s: 0.005}
  - name: never runs
    wait: 0.1
"""


def _run(server: Any, path: Path) -> Any:
    def job() -> Any:
        with MarmClient(*server.address) as client:
            return run_procedure(client, load_procedure(path))
    return retry_on_stall(job)


def test_fault_reactions_procedure_passes_with_reaction_times(marm_server: Any) -> None:
    report = _run(marm_server, FAULT_REACTIONS)
    assert report.ok, report.to_json()
    reactions = {s.name: s.details["reaction_s"] for s in report.steps
                 if "reaction_s" in s.details}
    assert set(reactions) == {"recovery after node 23 lost", "recovery after the EMCY",
                              "recovery after the over-temperature",
                              "recovery after the stuck brake"}
    for step in report.steps:
        if "reaction_s" in step.details:
            # a real reaction: after the injection, within the step's own bound
            assert 0 < step.details["reaction_s"] <= step.details["within_s"]
    # the node is lost only after the heartbeat consumer time (100 ms heartbeat)
    assert reactions["recovery after node 23 lost"] > 0.1
    events = [s for s in report.steps if s.kind == "inject" and "injected" in s.message]
    assert len(events) == 4
    # the reaction times are named measurements in the JSON and JUnit properties
    data = json.loads(report.to_json())
    timed = [m for s in data["steps"] for m in s["measurements"] if m["name"] == "reaction_s"]
    assert len(timed) == 4 and all(m["passed"] and m["unit"] == "s" for m in timed)
    props = [p for p in ET.fromstring(report.to_junit_xml()).iter("property")
             if p.get("name") == "reaction_s"]
    assert sorted(float(p.get("value", "nan")) for p in props) == sorted(reactions.values())


def test_a_tighter_bound_fails_and_names_the_step(marm_server: Any,
                                                 tmp_path: Path) -> None:
    path = tmp_path / "tight.yaml"
    path.write_text(TOO_TIGHT)
    with MarmClient(*marm_server.address) as client:
        report = run_procedure(client, load_procedure(path))
    assert not report.ok
    failure = report.first_failure
    assert failure is not None and failure.name == "brakes within 5 ms"
    assert failure.status is StepStatus.FAILED
    assert "no reaction within 5 ms of the injection" in failure.message
    assert failure.details["reaction_s"] > 0.005
    measured = {m.name: m for m in failure.measurements}
    assert measured["reaction_s"].passed is False and measured["reaction_s"].high == 0.005
    assert "brakes within 5 ms" in report.to_junit_xml()
    assert [s.status for s in report.steps if s.name == "never runs"] == \
        [StepStatus.SKIPPED]


def test_fault_steps_are_refused_against_a_real_bus(tmp_path: Path) -> None:
    with SimServerProcess(report_real_bus=True) as server, \
            MarmClient(*server.address) as client:
        report = run_procedure(client, load_procedure(FAULT_REACTIONS))
        assert client.server_info is not None and not client.server_info.simulator
        with pytest.raises(CommandRejected) as refused:
            client.inject_fault(23, FaultKind.NODE_LOST)
        assert refused.value.status == Status.NOT_ALLOWED
        assert "embedded simulator" in str(refused.value)
        assert client.last_safety_event is None  # nothing was injected
    connect = report.steps[0]
    assert connect.kind == "connect" and connect.status is StepStatus.ERROR
    assert "reports a real bus" in connect.message and "line(s)" in connect.message
    assert all(s.status is StepStatus.SKIPPED for s in report.steps[1:]
               if not s.stop_procedure)


def test_the_simulator_says_so_and_injects(marm_server: Any) -> None:
    with MarmClient(*marm_server.address) as client:
        client.connect()
        assert client.server_info is not None and client.server_info.simulator
        with pytest.raises(CommandRejected) as unknown:
            client.inject_fault(99, "node_lost")
        assert unknown.value.status == Status.UNKNOWN_MOTOR
        with pytest.raises(CommandRejected) as not_a_drive:
            client.inject_fault(40, "brake_stuck")  # the IMU
        assert not_a_drive.value.status == Status.OUT_OF_RANGE
        with pytest.raises(ValueError, match="unknown fault"):
            client.inject_fault(12, "gremlins")
        client.inject_fault(12, "emcy", code=0x5000)
        client.inject_fault(0, "all", clear=True)
