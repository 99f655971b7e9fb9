"""Reports: JUnit XML that CI systems read (one suite, one case per step, failures naming
the step), JSON, and the rich rendering."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import pytest
from rich.console import Console

from marmctl.procedures.report import ProcedureReport, StepFailed, StepLog, StepStatus


def make_report() -> ProcedureReport:
    log = StepLog()
    with log.step("connect", "connect", line=3) as st:
        st.message = "session 1"
    with log.step("wrist at target", "expect", line=9):
        raise StepFailed("position not within 0.01 rad: errors {16: 0.2} rad",
                         {"error_rad": {16: 0.2}})
    with pytest.raises(RuntimeError), log.step("boom", "sdo_read", line=10):
        raise RuntimeError("refused")
    log.add("stop motors", "stop_motors", StepStatus.SKIPPED, "not run", line=11)
    log.add("engage brakes", "engage_brakes", StepStatus.PASSED, "ok", stop_procedure=True)
    report = ProcedureReport("smoke & co", "configs/procedures/x.yaml", log.steps,
                             stop_reason="step 2 failed")
    report.duration_s = 1.5
    return report


def test_step_log_outcomes() -> None:
    report = make_report()
    assert [s.status for s in report.steps] == [StepStatus.PASSED, StepStatus.FAILED,
                                                StepStatus.ERROR, StepStatus.SKIPPED,
                                                StepStatus.PASSED]
    assert report.steps[2].message == "RuntimeError: refused"
    assert report.first_failure is report.steps[1]
    assert report.steps[1].label == "step 2 'wrist at target' (expect)"
    assert not report.ok
    assert report.counts() == {"passed": 2, "failed": 1, "error": 1, "skipped": 1}


def test_junit_xml_names_the_failing_step() -> None:
    root = ET.fromstring(make_report().to_junit_xml())
    assert root.tag == "testsuite"
    assert root.get("name") == "smoke___co"
    assert (root.get("tests"), root.get("failures"), root.get("errors"),
            root.get("skipped")) == ("5", "1", "1", "1")
    cases = root.findall("testcase")
    assert [c.get("name") for c in cases] == ["01 connect", "02 wrist at target", "03 boom",
                                             "04 stop motors", "05 engage brakes"]
    assert cases[0].get("classname") == "marmctl.procedure.smoke___co"
    assert cases[4].get("classname") == "marmctl.procedure.smoke___co.stop"
    failure = cases[1].find("failure")
    assert failure is not None
    message = failure.get("message") or ""
    assert message.startswith("step 2 'wrist at target' (expect) failed: position not")
    assert "line 9" in (failure.text or "")
    assert cases[1].get("line") == "9"
    error = cases[2].find("error")
    assert error is not None and "step 3 'boom'" in (error.get("message") or "")
    assert cases[3].find("skipped") is not None
    assert cases[0].find("failure") is None and cases[0].find("error") is None


def test_json_round_trip_and_rendering() -> None:
    report = make_report()
    doc = json.loads(report.to_json())
    assert doc["ok"] is False
    assert doc["first_failure"] == "step 2 'wrist at target' (expect)"
    assert doc["steps"][1]["details"] == {"error_rad": {"16": 0.2}}
    assert doc["steps"][4]["stop_procedure"] is True
    console = Console(record=True, width=160)
    console.print(report.render())
    text = console.export_text()
    assert "FAILED" in text and "(stop) engage brakes" in text and "wrist at target" in text
