"""Step-by-step reports of procedures and jobs: rich rendering, JUnit XML, JSON.

A :class:`ProcedureReport` is a list of :class:`StepResult` -- the procedure's own steps
in order, then the steps of the stop procedure when it ran (marked ``stop_procedure``).
The GMV test procedure (:func:`marmctl.apps.gmv.run_gmv`), the scripted procedures
(:func:`marmctl.procedures.runner.run_procedure`) and the jobs of
:mod:`marmctl.apps.trajectory_job` and :mod:`marmctl.apps.gravity_job` all log their
steps this way.

Outcomes (:class:`StepStatus`): ``passed``; ``failed`` (an expectation was not met: the
robot answered, but not as required); ``error`` (the step could not be carried out: a
command was refused or timed out, the server stopped the robot); ``skipped`` (not run
because an earlier step did not pass). A report is :attr:`~ProcedureReport.ok` when
every step passed.

JUnit XML (:meth:`ProcedureReport.to_junit_xml`) follows the schema CI systems read
(Jenkins, GitLab, GitHub actions): one ``<testsuite>`` named after the procedure, one
``<testcase>`` per step (``classname`` = ``marmctl.procedure.<name>``, the stop
procedure's steps in ``marmctl.procedure.<name>.stop``), ``<failure>`` / ``<error>``
whose ``message`` names the step (``step 4 'wrist at target' (expect) failed: ...``),
``<skipped>`` for the steps that did not run.
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

from rich.console import Console, Group, RenderableType
from rich.text import Text

from marmctl.control.steps import (
    Measurement,
    StepFailed,
    StepLog,
    StepResult,
    StepStatus,
    jsonable,
    render_steps,
)

__all__ = [
    "Measurement",
    "ProcedureReport",
    "StepFailed",
    "StepLog",
    "StepResult",
    "StepStatus",
    "render_steps",
]


@dataclass
class ProcedureReport:
    """The report of one procedure run.

    :ivar name: the procedure's name (the JUnit test suite).
    :ivar source: the YAML file it came from, or what ran it (``marmctl.apps.gmv``).
    :ivar steps: every step in order, the stop procedure's last.
    :ivar stop_reason: why the stop procedure ran (None: it did not run because of a
        failure; a normal end may still stop the motors as a final step).
    :ivar branch: for procedures with a decision (GMV): the branch taken.
    :ivar started_at: wall-clock start (ISO 8601, UTC).
    :ivar robot: the robot under test (server version, simulator or real, the nodes'
        0x1018 identities, SHA-256 of the EDS and DCF files, marmctl's version).
    """

    name: str
    source: str = ""
    steps: list[StepResult] = field(default_factory=list)
    stop_reason: str | None = None
    branch: str | None = None
    started_at: str = field(default_factory=lambda: datetime.now(UTC).isoformat(
        timespec="seconds"))
    duration_s: float = 0.0
    details: dict[str, Any] = field(default_factory=dict)
    robot: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """Every step passed (a taken stop branch always comes with a failed step)."""
        return bool(self.steps) and all(s.passed for s in self.steps)

    @property
    def failed_steps(self) -> list[StepResult]:
        """The steps that failed or could not be carried out."""
        return [s for s in self.steps if s.status in (StepStatus.FAILED, StepStatus.ERROR)]

    @property
    def first_failure(self) -> StepResult | None:
        """The first failed (or errored) step."""
        failed = self.failed_steps
        return failed[0] if failed else None

    def counts(self) -> dict[str, int]:
        """``{"passed": n, "failed": n, "error": n, "skipped": n}``."""
        out = {s.value: 0 for s in StepStatus}
        for step in self.steps:
            out[step.status.value] += 1
        return out

    # ------------------------------------------------------------------ JSON
    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict of the whole report."""
        failure = self.first_failure
        return {
            "robot": jsonable(self.robot),
            "name": self.name, "source": self.source, "ok": self.ok,
            "started_at": self.started_at, "duration_s": round(self.duration_s, 6),
            "stop_reason": self.stop_reason, "branch": self.branch,
            "first_failure": failure.label if failure is not None else None,
            "counts": self.counts(), "steps": [s.to_dict() for s in self.steps],
            "details": jsonable(self.details),
        }

    def to_json(self) -> str:
        """:meth:`to_dict` as indented JSON text."""
        return json.dumps(self.to_dict(), indent=2)

    # ------------------------------------------------------------------ JUnit
    def to_junit_xml(self) -> str:
        """The report as a JUnit XML document (one test suite, one test case per step).

        A failed step becomes ``<failure>``, a step that could not be carried out
        ``<error>``, both with a ``message`` naming the step; skipped steps
        ``<skipped>``.
        """
        counts = self.counts()
        suite_name = _junit_name(self.name)
        suite = ET.Element("testsuite", {
            "name": suite_name,
            "tests": str(len(self.steps)),
            "failures": str(counts["failed"]),
            "errors": str(counts["error"]),
            "skipped": str(counts["skipped"]),
            "time": f"{self.duration_s:.3f}",
            "timestamp": self.started_at,
        })
        props = ET.SubElement(suite, "properties")
        for key, value in (("source", self.source), ("stop_reason", self.stop_reason or ""),
                           ("branch", self.branch or ""), *_robot_properties(self.robot)):
            ET.SubElement(props, "property", {"name": key, "value": value})
        for step in self.steps:
            classname = f"marmctl.procedure.{suite_name}" + (".stop" if step.stop_procedure
                                                             else "")
            case = ET.SubElement(suite, "testcase", {
                "classname": classname,
                "name": f"{step.index:02d} {step.name}",
                "time": f"{step.duration_s:.3f}",
            })
            if step.line is not None:
                case.set("file", self.source)
                case.set("line", str(step.line))
            if step.measurements:
                _measurement_properties(ET.SubElement(case, "properties"),
                                        step.measurements)
            body = _details_text(step)
            if step.status is StepStatus.FAILED:
                el = ET.SubElement(case, "failure", {
                    "message": f"{step.label} failed: {step.message}", "type": "failure"})
                el.text = body
            elif step.status is StepStatus.ERROR:
                el = ET.SubElement(case, "error", {
                    "message": f"{step.label} could not be carried out: {step.message}",
                    "type": "error"})
                el.text = body
            elif step.status is StepStatus.SKIPPED:
                ET.SubElement(case, "skipped", {"message": step.message or "not run"})
            elif step.message:
                out = ET.SubElement(case, "system-out")
                out.text = step.message
        ET.indent(suite)
        return ('<?xml version="1.0" encoding="UTF-8"?>\n'
                + ET.tostring(suite, encoding="unicode") + "\n")

    # ------------------------------------------------------------------ rich
    def render(self) -> RenderableType:
        """A rich renderable: the step table and a one-line verdict."""
        table = render_steps(self.steps, title=f"procedure {self.name}"
                             + (f"  ({self.source})" if self.source else "")
                             + (f"\n{describe_robot(self.robot)}" if self.robot else ""))
        counts = self.counts()
        verdict = Text()
        if self.ok:
            verdict.append("PASSED", style="bold green")
        else:
            verdict.append("FAILED", style="bold red")
        verdict.append(f"  {counts['passed']} passed, {counts['failed']} failed, "
                       f"{counts['error']} error, {counts['skipped']} skipped "
                       f"in {self.duration_s:.1f} s")
        if self.branch:
            verdict.append(f"; branch: {self.branch}")
        if self.stop_reason:
            verdict.append(f"\nstop procedure ran: {self.stop_reason}", style="yellow")
        return Group(table, verdict)

    def print(self, console: Console) -> None:
        """Print :meth:`render` on ``console``."""
        console.print(self.render())


def describe_robot(robot: Mapping[str, Any]) -> str:
    """``robot: marmctl-server 0.1.0 (simulator), 23 nodes, 4 EDS, marmctl 0.1.0``."""
    parts = [str(robot.get("server_version", "?"))
             + (" (simulator)" if robot.get("simulator") else " (real bus)")]
    if "nodes" in robot:
        parts.append(f"{len(robot['nodes'])} nodes")
    if robot.get("eds_sha256"):
        parts.append(f"{len(robot['eds_sha256'])} EDS")
    if robot.get("dcf_sha256"):
        parts.append(f"{len(robot['dcf_sha256'])} DCF")
    parts.append(f"marmctl {robot.get('marmctl_version', '?')}")
    return "robot: " + ", ".join(parts)


def _measurement_properties(props: ET.Element, measurements: list[Measurement]) -> None:
    """``<property name="reaction_s" value="0.049"/>`` plus ``.unit``, ``.limits`` and
    ``.outcome`` (JUnit properties are name/value pairs)."""
    for m in measurements:
        value = jsonable(m.value)
        for key, text in ((m.name, "" if value is None else str(value)),
                          (f"{m.name}.unit", m.unit), (f"{m.name}.limits", m.limits),
                          (f"{m.name}.outcome", m.outcome)):
            if text or key == m.name:
                ET.SubElement(props, "property", {"name": key, "value": text})


def _robot_properties(robot: Mapping[str, Any]) -> list[tuple[str, str]]:
    """The robot under test as suite properties (``robot.server_version`` ...)."""
    out = []
    for key in ("server_version", "marmctl_version", "simulator"):
        if key in robot:
            out.append((f"robot.{key}", str(robot[key]).lower() if isinstance(
                robot[key], bool) else str(robot[key])))
    for node in robot.get("nodes", ()):
        out.append((f"robot.node[{node['node_id']}]",
                    f"vendor 0x{node['vendor_id']:08X} product 0x{node['product_code']:08X} "
                    f"revision 0x{node['revision']:08X} serial 0x{node['serial_number']:08X}"))
    for group in ("eds_sha256", "dcf_sha256"):
        for path, digest in robot.get(group, {}).items():
            out.append((f"robot.{group}[{path}]", str(digest)))
    return out


def _junit_name(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name) or "procedure"


def _details_text(step: StepResult) -> str:
    lines = [step.message]
    if step.line is not None:
        lines.append(f"line {step.line}")
    for key, value in step.details.items():
        lines.append(f"{key}: {json.dumps(jsonable(value))}")
    return "\n".join(lines)
