"""The server's log lines, in the format of the paper's figure 8.

``10:30:43.467 [server] [info] ...`` on stderr; the realtime process's lines say
``[realtime]``. Both ``marmctl server`` (the link process) and the realtime process set
their logging up here.
"""

from __future__ import annotations

import logging
import sys

__all__ = ["LOG_DATEFMT", "LOG_FORMAT", "configure_server_logging"]

#: The log format of the paper's figure 8: ``10:30:43.467 [server] [info] ...``.
LOG_FORMAT = "%(asctime)s.%(msecs)03d [server] [%(levelname)s] %(message)s"
LOG_DATEFMT = "%H:%M:%S"


class _LowerLevel(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        record.levelname = record.levelname.lower()
        return super().format(record)


def configure_server_logging(level: int, process: str = "") -> None:
    """The server's log lines on stderr at ``level`` (``process``: a name the lines
    carry, the realtime process's)."""
    handler = logging.StreamHandler(sys.stderr)
    fmt = LOG_FORMAT if not process else LOG_FORMAT.replace("[server]", f"[{process}]")
    handler.setFormatter(_LowerLevel(fmt, LOG_DATEFMT))
    logger = logging.getLogger("marmctl.server")
    logger.handlers[:] = [handler]
    logger.setLevel(level)
    logger.propagate = False
    fieldbus = logging.getLogger("marmctl.master")
    fieldbus.handlers[:] = [handler]
    fieldbus.setLevel(max(level, logging.WARNING))
    fieldbus.propagate = False
