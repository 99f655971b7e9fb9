"""Where marmctl writes: data to stdout, progress and errors to stderr.

Colours are off when the stream is not a terminal or when ``NO_COLOR`` is set (rich
honours both). ``--json`` output is plain JSON on stdout, one document per command
(:func:`emit`); tables off a terminal keep one row per line (:func:`print_table`);
progress bars and spinners only on a terminal and without ``-q``.
"""

from __future__ import annotations

import contextlib
import json
import sys
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any

import click
from rich.console import Console

if TYPE_CHECKING:
    from rich.console import RenderableType
    from rich.progress import Progress

    from marmctl.cli.context import CliContext

__all__ = ["dump_json", "emit", "make_consoles", "make_progress", "print_table", "spinner"]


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


def emit(obj: CliContext, document: Any, render: Callable[[], None]) -> None:
    """Write a command's result to stdout: JSON with ``--json``, else ``render()``."""
    if obj.json:
        click.echo(dump_json(document))
    else:
        render()


def print_table(obj: CliContext, renderable: RenderableType) -> None:
    """Print a rich table on stdout; off a terminal, at its natural width (no wrapping
    at 80 columns, so that pipes and logs keep one row per line)."""
    console = obj.out
    if console.is_terminal:
        console.print(renderable)
        return
    from rich.measure import Measurement  # lazy: `marmctl --help` starts faster

    width = Measurement.get(console, console.options.update(width=4000), renderable).maximum
    Console(file=console.file, width=max(40, min(width, 4000)), soft_wrap=True,
            no_color=console.no_color).print(renderable)


def _progress_enabled(obj: CliContext) -> bool:
    return obj.verbosity >= 0 and obj.err.is_terminal


def make_progress(obj: CliContext) -> Progress:
    """A transient rich progress bar on stderr (off with ``-q`` or off a terminal)."""
    from rich.progress import (  # lazy: `marmctl --help` starts faster
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeRemainingColumn,
    )

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeRemainingColumn(), console=obj.err, transient=True,
                    disable=not _progress_enabled(obj))


@contextlib.contextmanager
def spinner(obj: CliContext, message: str) -> Iterator[None]:
    """A spinner with ``message`` on stderr while the block runs (on a terminal, no -q)."""
    if not _progress_enabled(obj):
        yield
        return
    with obj.err.status(message):
        yield
