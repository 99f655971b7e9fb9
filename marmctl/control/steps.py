"""The step log of a job: each step's outcome, measurements and timing.

A job (:mod:`marmctl.control.jobs`), the stop procedure, the GMV test procedure and the
scripted procedures log what they do as steps: :meth:`StepLog.step` times a block and
turns :class:`StepFailed` (an expectation not met) and other errors into the step's
:class:`StepStatus`; :class:`Measurement` is a named value with its limits and unit.
:func:`render_steps` draws the steps as a table. The procedures' report (JUnit XML,
JSON, the robot it ran on) builds on these: :mod:`marmctl.procedures.report`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from rich.table import Table
from rich.text import Text

from marmctl.recording.writer import wall_clock_ns  # the recordings' clock

__all__ = [
    "Measurement",
    "StepFailed",
    "StepLog",
    "StepResult",
    "StepStatus",
    "describe_exception",
    "jsonable",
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
        return {"name": self.name, "value": jsonable(self.value), "unit": self.unit,
                "low": jsonable(self.low), "high": jsonable(self.high),
                "expected": jsonable(self.expected), "passed": self.passed,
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
            "stop_procedure": self.stop_procedure, "details": jsonable(self.details),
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


def jsonable(value: Any) -> Any:
    """Plain JSON types: numpy to lists/floats, enums by name, non-finite floats as None."""
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if hasattr(value, "tolist") and not isinstance(value, int | float):
        return jsonable(value.tolist())
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, int) and not hasattr(value, "name"):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if hasattr(value, "name") and hasattr(value, "value"):
        return value.name
    return str(value)
