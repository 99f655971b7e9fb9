"""The marmctl command line: ``main`` is the console-script entry point."""

from __future__ import annotations

import sys

from marmctl.cli.app import cli
from marmctl.cli.errors import run_with_exit_codes
from marmctl.cli.signals import restore_sigint, terminate_like_ctrl_c

__all__ = ["cli", "main"]


def main(argv: list[str] | None = None) -> int:
    """Run marmctl; expected failures become one line on stderr and an exit code.
    SIGTERM and SIGHUP stop a command as Ctrl-C does (exit 128 + the signal)."""
    restore_sigint()
    with terminate_like_ctrl_c() as received:
        code = run_with_exit_codes(cli, sys.argv[1:] if argv is None else argv)
    return 128 + received[0] if received else code
