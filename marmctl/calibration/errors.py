"""Errors of the calibration sessions (all :class:`~marmctl.errors.MarmError`: exit code 1,
but 2 for values refused before anything was written, as every refused value).

::

    MarmError
    ├── EdsError
    │   └── DcfError            a DCF cannot be read, or does not fit the node
    │                           (marmctl.errors, raised by marmctl.od.dcf)
    └── CalibrationError        a calibration session cannot go on (bad input, state)
        ├── JournalError        a journal cannot be written, or is not a journal
        ├── ValuesRefused       DCF values a load refuses (type, EDS limits, NaN): nothing
        │                       was written (also an SdoValidationError)
        └── VerifyError         a value read back after a write is not the value written
"""

from __future__ import annotations

from marmctl.errors import DcfError, MarmError, SdoValidationError

__all__ = ["CalibrationError", "DcfError", "JournalError", "ValuesRefused", "VerifyError"]


class CalibrationError(MarmError):
    """A calibration session (dump, diff, load, rollback) cannot go on."""


class JournalError(CalibrationError):
    """A calibration journal cannot be created or appended to, or a file is not a
    journal (or is damaged somewhere other than its last line)."""


class ValuesRefused(CalibrationError, SdoValidationError):
    """Values of a DCF that a load refuses before writing anything (data type, EDS
    limits, NaN/inf); the message lists each with its section."""


class VerifyError(CalibrationError):
    """The value read back after a write differs from the value written.

    :ivar node_id: the node.
    :ivar address: the object (``0x2011:2``).
    :ivar written: the value written.
    :ivar read_back: the value the device returned.
    """

    def __init__(self, node_id: int, address: str, written: object, read_back: object) -> None:
        super().__init__(f"node {node_id}: {address} reads back {read_back!r} after writing "
                         f"{written!r}")
        self.node_id = node_id
        self.address = address
        self.written = written
        self.read_back = read_back
