"""Benchmarks that print figures (``make bench``; see ``bench/__main__.py``)."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any

#: where every benchmark's figures are kept, one JSON object (git-ignored)
RESULTS_PATH = Path(__file__).resolve().parent.parent / ".bench" / "results.json"


def load_results() -> dict[str, Any]:
    """The figures written so far ({} when none, or unreadable)."""
    with contextlib.suppress(OSError, ValueError):
        return dict(json.loads(RESULTS_PATH.read_text()))
    return {}


def write_results(results: dict[str, Any]) -> None:
    """Write ``results`` over the figures kept so far (write-then-rename), so that a
    partial run updates in place."""
    merged = {**load_results(), **results}
    RESULTS_PATH.parent.mkdir(parents=True, exist_ok=True)
    tmp = RESULTS_PATH.with_suffix(".tmp")
    tmp.write_text(json.dumps(merged, indent=2, sort_keys=True) + "\n")
    tmp.replace(RESULTS_PATH)
