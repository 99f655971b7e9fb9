"""Drift report: for every readable object of a node, the EDS default, the DCF value
(the last dump or a given file) and the live value, with what differs and why it matters.

The reference a live value is compared with is the DCF when there is one (drift since
the dump), else the EDS default. What a difference means depends on the object:

* ``stored`` (``ParameterStore=1``): 0x1010 keeps it over a reset; a drift is a changed
  calibration or configuration;
* ``rw`` not stored: lost at the next reset (the device comes back with its default);
* ``PDO-mapped``: process data that changes every cycle: shown, never counted;
* ``ro``/``const``: the device's own (identity, firmware facts); a difference to the
  EDS says the EDS does not describe this unit; the serial number (0x1018:4) is per unit
  and the error history (0x1003) a log: shown, not counted.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from marmctl.calibration.session import SdoCalls, dictionary_of, read_entries
from marmctl.client import MarmClient
from marmctl.od.dcf import Dcf, check_identity, read_dcf
from marmctl.od.dictionary import EdsDictionary, ObjectEntry
from marmctl.od.values import values_equal

__all__ = ["DriftRow", "default_dcf", "drift"]

#: objects whose value is per unit or a log, not a configuration
_PER_UNIT = frozenset({(0x1018, 4)})
_LOG_INDICES = frozenset({0x1003})


@dataclass(frozen=True)
class DriftRow:
    """One object of the report."""

    node: int
    index: int
    sub: int
    name: str
    data_type: str
    access: str
    default: Any  #: the EDS default for this node (``None``: none)
    dcf: Any  #: the DCF's ParameterValue (``None``: no DCF, or no value there)
    live: Any  #: ``None`` when it could not be read (``error``)
    differs: tuple[str, ...]  #: ``live≠dcf``, ``live≠eds``, ``dcf≠eds``
    why: str  #: what a difference means for this object
    counted: bool  #: a difference here makes the report exit 1
    error: str = ""

    @property
    def address(self) -> str:
        """``0x2011:2``."""
        return f"0x{self.index:04X}:{self.sub}"


def default_dcf(node: int, folder: Path = Path(".")) -> Path | None:
    """The last dump of a node: ``node_<N>.dcf`` (what ``sdo dump -o DIR`` writes) in
    ``folder``, when it exists."""
    path = folder / f"node_{node}.dcf"
    return path if path.is_file() else None


def _why(entry: ObjectEntry) -> tuple[str, bool]:
    if entry.pdo_mappable:
        return "PDO-mapped: process data, changes every cycle", False
    if (entry.index, entry.sub) in _PER_UNIT:
        return "per unit (serial number)", False
    if entry.index in _LOG_INDICES:
        return "a log the device keeps", False
    if entry.stored:
        return "stored by 0x1010: survives a reset", True
    if entry.writable:
        return f"{entry.access}, not stored: lost at the next reset", True
    return f"{entry.access}: the device's own; the EDS does not describe this unit", True


def drift(client: MarmClient, node: int, dictionaries: Mapping[int, EdsDictionary],
          dcf_path: Path | None = None, *, reply_timeout_s: float = 1.0
          ) -> tuple[list[DriftRow], Dcf | None]:
    """The drift report of one node (every readable object, in index order).

    :raises CalibrationError: the node is not configured.
    :raises DcfError: the DCF cannot be read or is for another device class.
    :raises CommandTimeout: the server does not answer.
    """
    dictionary = dictionary_of(dictionaries, node)
    dcf = None
    if dcf_path is not None:
        dcf = read_dcf(dcf_path, dictionary, node_id=node)
        check_identity(dcf, dictionary, node)
    entries = [e for e in dictionary if e.readable]
    live, errors = read_entries(SdoCalls(client, reply_timeout_s), node, entries)
    rows: list[DriftRow] = []
    for entry in entries:
        key = (entry.index, entry.sub)
        default = entry.default_for(node)
        file_value = dcf.values.get(key) if dcf is not None else None
        value = live.get(key)
        differs: list[str] = []
        if key not in errors:
            if file_value is not None and not values_equal(entry, value, file_value):
                differs.append("live≠dcf")
            if default is not None and not values_equal(entry, value, default):
                differs.append("live≠eds")
        if file_value is not None and default is not None and not values_equal(
                entry, file_value, default):
            differs.append("dcf≠eds")
        why, matters = _why(entry)
        reference = "live≠dcf" if file_value is not None else "live≠eds"
        rows.append(DriftRow(node, entry.index, entry.sub, entry.name,
                             entry.data_type.name, entry.access, default, file_value,
                             value, tuple(differs), why, matters and reference in differs,
                             errors.get(key, "")))
    return rows, dcf
