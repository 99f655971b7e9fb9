"""Calibration sessions: SDO dump/diff/load to and from CiA 306 DCF files, a crash-safe
journal of every change, and rollback (see ``docs/calibration.md``).

* :mod:`~marmctl.calibration.dcf` — write a DCF atomically (the format: :mod:`marmctl.od.dcf`);
* :mod:`~marmctl.calibration.journal` — the append-only, fsynced JSON-lines journal;
* :mod:`~marmctl.calibration.session` — :func:`dump`, :func:`diff`, :func:`load`,
  :func:`rollback` over a :class:`~marmctl.client.MarmClient`.
"""

from __future__ import annotations

from marmctl.calibration.dcf import write_dcf
from marmctl.calibration.errors import CalibrationError, DcfError, JournalError, VerifyError
from marmctl.calibration.journal import Intent, Journal, JournalWriter, read_journal
from marmctl.calibration.session import (
    DEFAULT_JOURNAL_DIR,
    Change,
    Difference,
    LoadReport,
    NodeDump,
    Restore,
    RollbackReport,
    dictionaries_for,
    diff,
    dump,
    load,
    load_action,
    rollback,
)
from marmctl.od.dcf import Dcf, DcfWriteResult, read_dcf, sha256_file

__all__ = [
    "DEFAULT_JOURNAL_DIR",
    "CalibrationError",
    "Change",
    "Dcf",
    "DcfError",
    "DcfWriteResult",
    "Difference",
    "Intent",
    "Journal",
    "JournalError",
    "JournalWriter",
    "LoadReport",
    "NodeDump",
    "Restore",
    "RollbackReport",
    "VerifyError",
    "dictionaries_for",
    "diff",
    "dump",
    "load",
    "load_action",
    "read_dcf",
    "read_journal",
    "rollback",
    "sha256_file",
    "write_dcf",
]
