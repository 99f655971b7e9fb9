"""Measurements in procedure reports: every check is a named measurement (value, unit,
limits, verdict) in the JSON and as JUnit properties; motion steps carry their link
quality; the report opens with the robot under test."""

from __future__ import annotations

import hashlib
import json
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import pytest

from marmctl import MarmClient, __version__
from marmctl.config import load_robot_config
from marmctl.procedures.report import Measurement, ProcedureReport, StepLog, StepStatus
from marmctl.procedures.runner import run_procedure
from marmctl.procedures.schema import load_procedure
from marmctl.testing import retry_on_stall

pytestmark = pytest.mark.timeout(90)

ROOT = Path(__file__).resolve().parents[2]
SMOKE = ROOT / "configs" / "procedures" / "smoke.yaml"


def test_measurement_limits_and_verdicts() -> None:
    inside = Measurement.within("position_error_rad[16]", -0.002, "rad", -0.01, 0.01)
    assert inside.passed and inside.limits == "-0.01..0.01" and inside.outcome == "pass"
    assert not Measurement.within("reaction_s", 0.06, "s", 0.0, 0.05).passed
    assert not Measurement.within("reaction_s", None, "s", 0.0, 0.05).passed  # not seen
    assert not Measurement.within("x", float("nan"), "", None, None).passed
    brake = Measurement.equals("brake[12]", "RELEASED", "ENGAGED")
    assert not brake.passed and brake.limits == "== ENGAGED" and brake.outcome == "fail"
    assert Measurement("link.refs_sent", 250).outcome == "info"


def test_measurements_go_to_json_and_junit_properties() -> None:
    log = StepLog()
    with log.step("reaction", "expect", line=7) as step:
        step.measurements.append(Measurement.within("reaction_s", 0.049, "s", 0.0, 0.1))
        step.measurements.append(Measurement.equals("brake[12]", "ENGAGED", "ENGAGED"))
    report = ProcedureReport("t", "t.yaml", log.steps,
                             robot={"server_version": "marmctl-server 0.1.0",
                                    "simulator": True, "marmctl_version": "0.1.0",
                                    "nodes": [{"node_id": 12, "vendor_id": 0x4D41524D,
                                               "product_code": 0x10402, "revision": 1,
                                               "serial_number": 0x4D00000C}],
                                    "eds_sha256": {"eds/marm_drive.eds": "ab" * 32}})
    data = json.loads(report.to_json())
    assert next(iter(data)) == "robot" and data["robot"]["simulator"] is True
    (m0, m1) = data["steps"][0]["measurements"]
    assert m0 == {"name": "reaction_s", "value": 0.049, "unit": "s", "low": 0.0,
                  "high": 0.1, "expected": None, "passed": True, "outcome": "pass"}
    assert m1["expected"] == "ENGAGED" and m1["passed"] is True
    suite = ET.fromstring(report.to_junit_xml())
    suite_props = {p.get("name"): p.get("value") for p in suite.find("properties") or []}
    assert suite_props["robot.simulator"] == "true"
    assert suite_props["robot.node[12]"].startswith("vendor 0x4D41524D product 0x00010402")
    assert suite_props["robot.eds_sha256[eds/marm_drive.eds]"] == "ab" * 32
    case = suite.find("testcase")
    assert case is not None
    props = {p.get("name"): p.get("value") for p in case.find("properties") or []}
    assert props["reaction_s"] == "0.049" and props["reaction_s.unit"] == "s"
    assert props["reaction_s.limits"] == "0..0.1" and props["reaction_s.outcome"] == "pass"
    assert props["brake[12]"] == "ENGAGED" and props["brake[12].limits"] == "== ENGAGED"


def test_smoke_report_measures_checks_link_and_robot(marm_server: Any) -> None:
    def job() -> Any:
        with MarmClient(*marm_server.address) as client:
            return run_procedure(client, load_procedure(SMOKE), dcf_paths=[SMOKE])
    report = retry_on_stall(job)
    assert report.ok, report.to_json()
    robot = report.robot
    assert robot["simulator"] is True and robot["marmctl_version"] == __version__
    assert robot["server_version"].startswith("marmctl-server")
    config = load_robot_config()
    assert sorted(n["node_id"] for n in robot["nodes"]) == sorted(
        n.node_id for n in config.nodes)
    assert all(n["vendor_id"] and n["serial_number"] for n in robot["nodes"])
    eds = {n.eds_path for n in config.nodes}
    assert sorted(robot["eds_sha256"].values()) == sorted(
        hashlib.sha256(p.read_bytes()).hexdigest() for p in eds)
    assert list(robot["dcf_sha256"].values()) == [
        hashlib.sha256(SMOKE.read_bytes()).hexdigest()]

    steps = [s for s in report.steps if not s.stop_procedure]
    expects = [s for s in steps if s.kind == "expect"]
    for step in expects:  # every check yields measurements, all passed here
        assert step.measurements and all(m.passed for m in step.measurements), step.name
    first = {m.name: m for m in expects[0].measurements}
    assert first["brake[16]"].value == "ENGAGED"
    assert first["temperature_degC[11]"].unit == "degC"
    assert first["temperature_degC[11]"].high == 60
    assert "force_z_N[17]" in first and first["fault_bits[26]"].value == 0
    move = next(s for s in steps if s.kind == "move_to")
    names = {m.name: m for m in move.measurements}
    assert names["position_error_rad[16]"].passed
    link = move.details["link"]
    assert link["refs_sent"] > 100 and link["refs_lost"] == 0  # loopback loses nothing
    assert link["refs_received"] == link["refs_sent"]
    assert 0.002 <= link["rolling_mean_period_min_s"] <= link["rolling_mean_period_max_s"]
    assert link["period_p99_s"] >= link["rolling_mean_period_min_s"] * 0.5
    assert link["comm_break_margin_s"] > 0
    assert names["link.comm_break_margin_s"].passed
    assert names["link.rolling_mean_period_max_s"].high == pytest.approx(1 / 225)
    junit = ET.fromstring(report.to_junit_xml())
    cases = junit.findall("testcase")
    assert any(p.get("name") == "link.refs_lost" for c in cases
               for p in c.iter("property"))
    assert all(s.status is StepStatus.PASSED for s in steps)
