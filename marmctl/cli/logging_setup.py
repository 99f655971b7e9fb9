"""The client's log lines on a command's stderr: errors only by default, ``-v`` info,
``-vv`` debug."""

from __future__ import annotations

import logging
import sys

from marmctl.cli.context import CliContext

__all__ = ["configure_logging"]


class _StderrHandler(logging.Handler):
    """Log records to the *current* ``sys.stderr`` (click's test runner swaps it)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            sys.stderr.write(self.format(record) + "\n")
        except Exception:  # never let logging break a command
            self.handleError(record)


_log_handler: _StderrHandler | None = None


def configure_logging(obj: CliContext) -> None:
    """Client log lines on stderr: errors only by default, -v info, -vv debug."""
    global _log_handler
    logger = logging.getLogger("marmctl.client")
    if _log_handler is None:
        _log_handler = _StderrHandler()
        _log_handler.setFormatter(logging.Formatter("marmctl: [%(levelname)s] %(message)s"))
        logger.addHandler(_log_handler)
    level = (logging.ERROR if obj.verbosity <= 0 else logging.INFO if obj.verbosity == 1
             else logging.DEBUG)
    _log_handler.setLevel(level)
    if obj.verbosity >= 1:
        logger.setLevel(level)
