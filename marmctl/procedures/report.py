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
import math
import time
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from enum import StrEnum
from typing import Any

from rich.console import Console, Group, RenderableType
from rich.table import Table
from rich.text import Text

from marmctl.recording.writer import wall_clock_ns  # the recordings' clock

__all__ = [
    "Measurement",
    "ProcedureReport",
    "StepFailed",
    "StepLog",
    "StepResult",
    "StepStatus",
    "render_steps",
]


class StepStatus(StrEnum):
    """The outcome of one step."""

    PASSED = "passed"
    FAILED = "failed"  #: an expectation was not met
    ERROR = "error"  #: the step could not be carried out (refused, timeout, safety stop)
    SKIPPED = "skipped"  #: not run (an earlier step did not pass)


_STYLE = {StepStatus.PASSED: "green", StepStatus.FAILED: "red", StepStatus.ERROR: "red",
          StepStatus.SKIPPED: "yellow"}
_MARK = {StepStatus.PASSED: "PASS", StepStatus.FAILED: "FAIL", StepStatus.ERROR: "ERROR",
         StepStatus.SKIPPED: "SKIP"}


class StepFailed(Exception):
    """Raised inside a :meth:`StepLog.step` block: the expectation of the step failed.

    (An outcome, not a marmctl error: it never leaves the runner.)

    :param message: what was expected and what was found.
    :param details: figures behind it (JSON-ready).
    """

    def __init__(self, message: str, details: Mapping[str, Any] | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.details: dict[str, Any] = dict(details or {})


@dataclass(frozen=True)
class Measurement:
    """One named figure a step measured, with its limits and verdict (OpenHTF's
    measurements): ``position_error_rad[16] = -0.0021 rad in -0.01..0.01 -> pass``.

    :ivar name: what was measured; ``[id]`` names the node (``temperature_degC[12]``).
    :ivar value: a number, or a text (a brake status, a state name), None: not seen.
    :ivar unit: SI unit (``rad``, ``s``, ``degC``; ``""`` for counts and names).
    :ivar low: the lowest value that passes (None: no lower limit).
    :ivar high: the highest value that passes (None: no upper limit).
    :ivar expected: for a text or an exact value: what it had to be.
    :ivar passed: the verdict (None: recorded only, no limit).
    """

    name: str
    value: Any
    unit: str = ""
    low: float | None = None
    high: float | None = None
    expected: Any = None
    passed: bool | None = None

    @classmethod
    def within(cls, name: str, value: float | None, unit: str, low: float | None = None,
               high: float | None = None) -> Measurement:
        """A number checked against ``low..high`` (None value: not seen, fails)."""
        ok = value is not None and math.isfinite(value) \
            and (low is None or value >= low) and (high is None or value <= high)
        return cls(name, value, unit, low, high, None, ok)

    @classmethod
    def equals(cls, name: str, value: Any, expected: Any, unit: str = "") -> Measurement:
        """A value that must equal ``expected``."""
        return cls(name, value, unit, None, None, expected, value == expected)

    @property
    def limits(self) -> str:
        """``-0.01..0.01``, ``== ENGAGED``, ``..0.05``, or ``""``."""
        if self.expected is not None:
            return f"== {self.expected}"
        if self.low is None and self.high is None:
            return ""
        lo = "" if self.low is None else f"{self.low:g}"
        hi = "" if self.high is None else f"{self.high:g}"
        return f"{lo}..{hi}"

    @property
    def outcome(self) -> str:
        """``pass``, ``fail`` or ``info`` (no verdict)."""
        return "info" if self.passed is None else ("pass" if self.passed else "fail")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {"name": self.name, "value": _jsonable(self.value), "unit": self.unit,
                "low": _jsonable(self.low), "high": _jsonable(self.high),
                "expected": _jsonable(self.expected), "passed": self.passed,
                "outcome": self.outcome}


@dataclass
class StepResult:
    """One step of a report.

    :ivar index: 1-based position in the report (the stop procedure continues it).
    :ivar name: what the step does, for humans (the YAML ``name``, or a generated one).
    :ivar kind: the step type (``start_motors``, ``expect``, ``sdo_read`` ...).
    :ivar line: the line of the step in its YAML file (None: not from a file).
    :ivar stop_procedure: the step belongs to the stop procedure (brakes, motors).
    :ivar measurements: the named figures of its checks (and of its link, for motion).
    :ivar start_ns: when it started, ns since the epoch on the recordings' clock
        (:func:`marmctl.recording.writer.wall_clock_ns`; MCAP log times); 0: not run.
    :ivar end_ns: when it ended (same clock).
    """

    index: int
    name: str
    kind: str
    status: StepStatus = StepStatus.PASSED
    duration_s: float = 0.0
    message: str = ""
    details: dict[str, Any] = field(default_factory=dict)
    line: int | None = None
    stop_procedure: bool = False
    measurements: list[Measurement] = field(default_factory=list)
    start_ns: int = 0
    end_ns: int = 0

    @property
    def passed(self) -> bool:
        """The step passed."""
        return self.status is StepStatus.PASSED

    @property
    def label(self) -> str:
        """``step 4 'wrist at target' (expect)``: how failure messages name the step."""
        return f"step {self.index} {self.name!r} ({self.kind})"

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict of the step."""
        return {
            "index": self.index, "name": self.name, "kind": self.kind,
            "status": self.status.value, "duration_s": round(self.duration_s, 6),
            "message": self.message, "line": self.line,
            "stop_procedure": self.stop_procedure, "details": _jsonable(self.details),
            "measurements": [m.to_dict() for m in self.measurements],
            "start_ns": self.start_ns, "end_ns": self.end_ns,
        }


class StepLog:
    """Collects :class:`StepResult` objects as steps run.

    ``with log.step("release brakes", "release_brakes") as step: ...`` times the block;
    :class:`StepFailed` raised inside marks the step FAILED (and is swallowed), any other
    exception marks it ERROR and propagates. ``step.message`` / ``step.details`` may be
    set inside the block.
    """

    def __init__(self) -> None:
        self.steps: list[StepResult] = []

    @contextmanager
    def step(self, name: str, kind: str, *, line: int | None = None,
             stop_procedure: bool = False) -> Iterator[StepResult]:
        """Run one step (see the class docstring).

        :raises BaseException: whatever the block raised, except :class:`StepFailed`.
        """
        result = StepResult(len(self.steps) + 1, name, kind, line=line,
                            stop_procedure=stop_procedure)
        self.steps.append(result)
        result.start_ns = wall_clock_ns()
        t0 = time.monotonic()
        try:
            yield result
        except StepFailed as exc:
            result.status = StepStatus.FAILED
            result.message = exc.message
            result.details.update(exc.details)
        except BaseException as exc:
            result.status = StepStatus.ERROR
            result.message = describe_exception(exc)
            raise
        finally:
            result.duration_s = time.monotonic() - t0
            result.end_ns = wall_clock_ns()

    def add(self, name: str, kind: str, status: StepStatus, message: str = "", *,
            line: int | None = None, stop_procedure: bool = False,
            details: Mapping[str, Any] | None = None, duration_s: float = 0.0) -> StepResult:
        """Append a step that has already been decided (skipped steps, decisions)."""
        result = StepResult(len(self.steps) + 1, name, kind, status, duration_s, message,
                            dict(details or {}), line, stop_procedure)
        self.steps.append(result)
        return result

    @property
    def ok(self) -> bool:
        """Every step so far passed."""
        return all(s.passed for s in self.steps)


def describe_exception(exc: BaseException) -> str:
    """``CommandRejected: RELEASE_BRAKES refused (TIMEOUT): ...`` -- one line."""
    if isinstance(exc, KeyboardInterrupt):
        return "interrupted (Ctrl-C)"
    text = str(exc) or repr(exc)
    return f"{type(exc).__name__}: {text}"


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
            "robot": _jsonable(self.robot),
            "name": self.name, "source": self.source, "ok": self.ok,
            "started_at": self.started_at, "duration_s": round(self.duration_s, 6),
            "stop_reason": self.stop_reason, "branch": self.branch,
            "first_failure": failure.label if failure is not None else None,
            "counts": self.counts(), "steps": [s.to_dict() for s in self.steps],
            "details": _jsonable(self.details),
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


def render_steps(steps: list[StepResult], title: str = "") -> Table:
    """The steps as a rich table (``#``, step, kind, result, time, message)."""
    table = Table(title=title or None, title_justify="left", expand=False)
    table.add_column("#", justify="right")
    table.add_column("step")
    table.add_column("kind")
    table.add_column("result")
    table.add_column("time", justify="right")
    table.add_column("message", overflow="fold")
    for step in steps:
        name = ("(stop) " if step.stop_procedure else "") + step.name
        table.add_row(Text(str(step.index)), Text(name), Text(step.kind),
                      Text(_MARK[step.status], style=_STYLE[step.status]),
                      Text(f"{step.duration_s:.2f} s"), Text(step.message))
    return table


def _measurement_properties(props: ET.Element, measurements: list[Measurement]) -> None:
    """``<property name="reaction_s" value="0.049"/>`` plus ``.unit``, ``.limits`` and
    ``.outcome`` (JUnit properties are name/value pairs)."""
    for m in measurements:
        value = _jsonable(m.value)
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
        lines.append(f"{key}: {json.dumps(_jsonable(value))}")
    return "\n".join(lines)


def _jsonable(value: Any) -> Any:
    """Plain JSON types: numpy to lists/floats, enums by name, non-finite floats as None."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if hasattr(value, "tolist") and not isinstance(value, int | float):
        return _jsonable(value.tolist())
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, int) and not hasattr(value, "name"):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if hasattr(value, "name") and hasattr(value, "value"):
        return value.name
    return str(value)
