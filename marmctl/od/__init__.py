"""The one object-dictionary layer of marmctl: EDS and DCF files, values, CiA tables.

Below the master, the calibration sessions, the CLI, the GUI and the pytest plugin; pure
(it reads files and never writes any, opens no socket, starts no thread):

* :mod:`marmctl.od.tables` — CiA 301/402 tables: data types, NMT states, CiA 402
  statusword masks, SDO abort and EMCY texts (no canopen import: the wire protocol uses
  it);
* :mod:`marmctl.od.ini` — reading the INI text of real files (BOM, Latin-1, duplicates);
* :mod:`marmctl.od.dictionary` — :class:`~marmctl.od.dictionary.EdsDictionary`, built
  on canopen's ``import_od`` plus a post-pass for what it drops;
* :mod:`marmctl.od.values` — value text, user input, SDO bytes;
* :mod:`marmctl.od.check` — CiA 306 validation (profiles ``cia306`` and ``marm``);
* :mod:`marmctl.od.dcf` — DCF text rendered from live values and read back.

This module imports only the tables; import the others by their module.
"""

from __future__ import annotations

from marmctl.od.tables import (
    ABORT_CODES,
    EMCY_CODES,
    SDO_PROTOCOL_TIMED_OUT,
    Cia402State,
    DataType,
    NmtState,
    abort_text,
    emcy_text,
)

__all__ = [
    "ABORT_CODES",
    "EMCY_CODES",
    "SDO_PROTOCOL_TIMED_OUT",
    "Cia402State",
    "DataType",
    "NmtState",
    "abort_text",
    "emcy_text",
]
