"""Scripted test procedures: YAML steps and expectations -> a step-by-step report.

* :mod:`marmctl.procedures.schema` -- the file format (``docs/procedures.md``):
  :func:`load_procedure` validates a file (file:line errors, the step order against the
  client's state machine) into a :class:`Procedure` of typed steps;
* :mod:`marmctl.procedures.runner` -- :func:`run_procedure` executes it over a
  :class:`~marmctl.client.MarmClient`; any failing step runs the stop procedure
  (brakes engaged, motors stopped) before the report;
* :mod:`marmctl.procedures.report` -- :class:`ProcedureReport`: rich rendering, JUnit
  XML for CI, JSON (also the report of the GMV test procedure, :mod:`marmctl.apps.gmv`),
  named measurements per step;
* :mod:`marmctl.procedures.measure` -- the robot under test and the link quality of
  motion steps.

Names are resolved on first use, so importing this package stays cheap.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from marmctl.procedures.report import ProcedureReport, StepResult, StepStatus
    from marmctl.procedures.runner import run_procedure
    from marmctl.procedures.schema import Procedure, load_procedure

__all__ = ["Procedure", "ProcedureReport", "StepResult", "StepStatus", "load_procedure",
           "run_procedure"]

_EXPORTS = {
    "Procedure": "marmctl.procedures.schema",
    "load_procedure": "marmctl.procedures.schema",
    "run_procedure": "marmctl.procedures.runner",
    "ProcedureReport": "marmctl.procedures.report",
    "StepResult": "marmctl.procedures.report",
    "StepStatus": "marmctl.procedures.report",
}


def __getattr__(name: str) -> Any:
    """Import the public names lazily (PEP 562).

    :raises AttributeError: an unknown name.
    """
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'marmctl.procedures' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
