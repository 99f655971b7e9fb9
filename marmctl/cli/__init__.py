"""The marmctl command line: ``main`` is the console-script entry point."""

from __future__ import annotations

import sys

from marmctl.cli.app import cli
from marmctl.cli.errors import run_with_exit_codes

__all__ = ["cli", "main"]


def main(argv: list[str] | None = None) -> int:
    """Run marmctl; expected failures become one line on stderr and an exit code."""
    return run_with_exit_codes(cli, sys.argv[1:] if argv is None else argv)
