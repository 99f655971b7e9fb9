"""Where marmctl writes: data to stdout, progress and errors to stderr.

Colours are off when the stream is not a terminal or when ``NO_COLOR`` is set (rich
honours both). ``--json`` output is plain JSON on stdout, one document per command.
"""

from __future__ import annotations

import json
import sys
from typing import Any

from rich.console import Console


def make_consoles() -> tuple[Console, Console]:
    """Return (stdout console, stderr console)."""
    return Console(file=sys.stdout, soft_wrap=True), Console(file=sys.stderr, soft_wrap=True)


def _default(value: Any) -> Any:
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return value.tolist()
    if isinstance(value, bytes):
        return value.hex()
    if hasattr(value, "value") and hasattr(value, "name"):  # enums
        return value.name
    if hasattr(value, "__fspath__"):
        return str(value)
    raise TypeError(f"cannot encode {type(value).__name__} as JSON")


def dump_json(document: Any) -> str:
    """Encode a command's result as JSON (enums by name, numpy as lists)."""
    return json.dumps(document, default=_default, indent=2, sort_keys=False)
