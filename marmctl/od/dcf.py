"""CiA 306 device configuration files (DCF): rendered from an EDS and live values, read back.

Theory of operation
-------------------
A DCF is the EDS of a device class plus what one configured node holds (CiA 306):

* every object section of the EDS, unchanged (names, types, access, limits, defaults,
  the MARM ``ParameterStore`` key), plus ``ParameterValue=`` on each entry (a VAR object
  or a sub-object) that was read: **the live value**; ``DefaultValue`` keeps the EDS
  default (with its ``$NODEID`` arithmetic);
* ``[DeviceComissioning]`` (the real CiA 306 spelling, one ``m``): ``NodeID``,
  ``NodeName``, ``Baudrate`` (kbit/s), ``NetNumber``, ``NetworkName``,
  ``CANopenManager`` and ``LSS_SerialNumber`` (from 0x1018:4);
* ``[FileInfo]`` names the DCF itself (``FileName``) and the EDS it came from
  (``LastEDS``), with the modification date and time.

:func:`render_dcf` builds the text with :mod:`configparser` (same settings as canopen's
importer: keys keep their case); :func:`marmctl.calibration.dcf.write_dcf` writes it
atomically (this package only reads files). Why not ``canopen.objectdictionary.export_od(od, f,
doc_type="dcf")`` (canopen 2.4.1)? It writes a negative integer as ``ParameterValue=0x-1``,
which its own ``import_od`` then drops; it writes no ``NodeID`` unless the caller sets
``od.node_id`` and never a ``NodeName``; it loses the limits of REAL32 objects and the
``ParameterStore`` key; it keeps ``FileName=marm_drive.eds``; and its modification time
puts the month where the minutes go (``%I:%m%p``). canopen's ``import_od`` reads our files
correctly (the tests check it: ``od[0x2011][2].value`` is the live value and ``od.node_id``
comes from ``[DeviceComissioning]``).

Value text: integers in the style of the EDS default (hex with the type's width when the
default is hex, decimal otherwise), **signed integers always in decimal** (canopen reads a
hex ``ParameterValue`` as unsigned); REAL32 as the shortest text that gives back the same
32-bit float; REAL64 as ``repr``; booleans ``0``/``1``; OCTET_STRING as hex; strings as is.
A string INI cannot carry exactly (leading or trailing blanks, ``;``, a line break) gets
no ``ParameterValue`` (it is listed in the header comment), so that no tool reads back a
truncated value.

:func:`read_dcf` returns the ``ParameterValue`` of every entry as ``{(index, sub): value}``
converted with the data types of the node's EDS (or of the DCF itself), ``$NODEID``
resolved, with the file's SHA-256. As CiA 306 allows, a DCF may have no ``NodeID`` (the
caller then names the node) and entries with an empty ``ParameterValue`` (skipped, with a
warning in :attr:`Dcf.warnings`).
"""

from __future__ import annotations

import configparser
import datetime as dt
import hashlib
import io
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from marmctl.errors import DcfError, EdsError
from marmctl.od.dictionary import EdsDictionary
from marmctl.od.ini import object_key, read_ini
from marmctl.od.tables import DataType
from marmctl.od.values import (
    format_value,
    has_node_id,
    normalize,
    parse_value,
    real32_text,
    resolve_value,
    values_equal,
)

__all__ = [
    "COMMISSIONING",
    "Dcf",
    "DcfUnknown",
    "DcfWriteResult",
    "Key",
    "check_identity",
    "format_value",
    "normalize",
    "parse_value",
    "read_dcf",
    "real32_text",
    "render_dcf",
    "sha256_file",
    "values_equal",
]

#: An object address: (index, sub-index); a VAR object is (index, 0).
Key = tuple[int, int]

#: The CiA 306 section name (the standard spells it with one ``m``).
COMMISSIONING = "DeviceComissioning"

_VAR_TYPES = (0x7, 0x2)  # VAR, DOMAIN
_VALUE_SECTION = re.compile(r"^([0-9A-Fa-f]{4})Value$")


# --- writing --------------------------------------------------------------------------


@dataclass(frozen=True)
class DcfWriteResult:
    """What :func:`write_dcf` wrote."""

    path: Path
    sha256: str  #: of the file's bytes
    values: int  #: entries with a ParameterValue
    omitted: tuple[tuple[Key, str], ...]  #: entries without one, and why


def _section_key(section: str) -> Key | None:
    key = object_key(section)
    if key is None:
        return None
    return key[0], key[1] if key[1] is not None else 0


def _compact_arrays(raw: configparser.RawConfigParser) -> dict[int, int]:
    """index -> N of each ARRAY written ``CompactSubObj=N`` (its members have no
    sections: a DCF carries their values in ``[xxxxValue]``, CiA 306)."""
    found: dict[int, int] = {}
    for section in raw.sections():
        key = object_key(section)
        text = raw.get(section, "CompactSubObj", fallback="").strip()
        if key is None or key[1] is not None or not text:
            continue
        try:
            found[key[0]] = int(text, 0)
        except ValueError:
            continue
    return found


def _add_compact_values(out: configparser.RawConfigParser, dictionary: EdsDictionary,
                        index: int, count: int, values: Mapping[Key, Any],
                        omitted: list[tuple[Key, str]], file_name: str) -> int:
    """``[xxxxValue]`` of a CompactSubObj array: ``NrOfEntries`` and ``sub=value``."""
    lines: list[tuple[str, str]] = []
    for sub in range(1, count + 1):
        entry = dictionary.get(index, sub)
        if entry is None or (index, sub) not in values:
            continue
        try:
            text = format_value(entry, values[(index, sub)])
        except ValueError as exc:
            raise DcfError(f"{file_name}: [{index:04X}Value] {sub}: {exc}") from None
        if text is None:
            omitted.append(((index, sub), "the string cannot be written exactly in INI"))
            continue
        lines.append((str(sub), text))
    if not lines:
        return 0
    section = f"{index:04X}Value"
    out.add_section(section)
    out.set(section, "NrOfEntries", str(len(lines)))
    for sub_text, text in lines:
        out.set(section, sub_text, text)
    return len(lines)


def _highest_baudrate(raw: configparser.RawConfigParser) -> int | None:
    rates = []
    if raw.has_section("DeviceInfo"):
        for key, value in raw.items("DeviceInfo"):
            m = re.fullmatch(r"BaudRate_(\d+)", key)
            if m and value.strip() not in ("", "0"):
                rates.append(int(m.group(1)))
    return max(rates) if rates else None


def render_dcf(
    dictionary: EdsDictionary,
    node_id: int,
    values: Mapping[Key, Any],
    *,
    file_name: str,
    node_name: str = "",
    baudrate_kbit: int | None = None,
    network_name: str = "",
    unread: Mapping[Key, str] | None = None,
    created_by: str = "marmctl",
    now: dt.datetime | None = None,
) -> tuple[str, int, tuple[tuple[Key, str], ...]]:
    """The text of a node's DCF (see :func:`write_dcf` for the parameters).

    :return: (text, entries with a ParameterValue, entries omitted and why).
    :raises DcfError: ``node_id`` outside 1..127, or a value does not fit its data type.
    :raises OSError: the EDS cannot be read.
    """
    if not 1 <= node_id <= 127:
        raise DcfError(f"{file_name}: node id {node_id} outside 1..127")
    raw = dictionary.ini.parser
    stamp = now or dt.datetime.now()
    baud = baudrate_kbit if baudrate_kbit is not None else _highest_baudrate(raw)
    out = configparser.RawConfigParser(interpolation=None)
    out.optionxform = str  # type: ignore[assignment,method-assign]
    omitted: list[tuple[Key, str]] = [(k, f"not read: {why}") for k, why in
                                      sorted((unread or {}).items())]
    written = 0

    def add_commissioning() -> None:
        out.add_section(COMMISSIONING)
        out.set(COMMISSIONING, "NodeID", str(node_id))
        out.set(COMMISSIONING, "NodeName", node_name)
        if baud is not None:
            out.set(COMMISSIONING, "Baudrate", str(baud))
        out.set(COMMISSIONING, "NetNumber", "1")
        out.set(COMMISSIONING, "NetworkName", network_name)
        out.set(COMMISSIONING, "CANopenManager", "0")
        serial = values.get((0x1018, 4))
        if isinstance(serial, int) and not isinstance(serial, bool):
            out.set(COMMISSIONING, "LSS_SerialNumber", f"0x{serial:08X}")

    compact = _compact_arrays(raw)
    for section in (s for s in raw.sections() if s != COMMISSIONING):
        if section.lower() in {f"{i:04x}value" for i in compact}:
            continue  # written below, from the values read
        out.add_section(section)
        if section == "FileInfo":
            info = dict(raw.items("FileInfo"))
            info["FileName"] = file_name
            info["LastEDS"] = dictionary.file_name
            info["ModificationTime"] = stamp.strftime("%I:%M%p")
            info["ModificationDate"] = stamp.strftime("%m-%d-%Y")
            info["ModifiedBy"] = created_by
            for option, option_value in info.items():
                out.set(section, option, option_value)
            continue
        key = _section_key(section)
        entry = dictionary.get(*key) if key is not None else None
        if key is not None and object_key(section) == (key[0], None):
            otype = int(raw.get(section, "ObjectType", fallback="0x7"), 0)
            if otype not in _VAR_TYPES:
                entry = None  # an ARRAY/RECORD header: its sub 0 has its own section
        text: str | None = None
        if entry is not None and key is not None and key in values:
            try:
                text = format_value(entry, values[key])
            except ValueError as exc:
                raise DcfError(f"{file_name}: [{section}] {exc}") from None
            if text is None:
                omitted.append((key, "the string cannot be written exactly in INI"))
        for option, option_value in raw.items(section):
            if option == "ParameterValue":
                continue
            out.set(section, option, option_value)
            if option == "DefaultValue" and text is not None:
                out.set(section, "ParameterValue", text)
                written += 1
                text = None
        if text is not None:  # an entry without DefaultValue
            out.set(section, "ParameterValue", text)
            written += 1
        if section == "DeviceInfo":
            add_commissioning()
        if key is not None and object_key(section) == (key[0], None) and key[0] in compact:
            written += _add_compact_values(out, dictionary, key[0], compact[key[0]], values,
                                           omitted, file_name)
    if not out.has_section(COMMISSIONING):
        add_commissioning()

    buffer = io.StringIO()
    name = f' "{node_name}"' if node_name else ""
    buffer.write(f"; CiA 306 DCF of node {node_id}{name}, written by {created_by} at "
                 f"{stamp.isoformat(timespec='seconds')} from {dictionary.file_name}\n")
    buffer.write("; ParameterValue = the value read from the node; DefaultValue = the EDS "
                 "default\n")
    for (index, sub), why in omitted:
        why_line = " ".join(why.split())  # a comment must stay on one line
        if len(why_line) > 200:
            why_line = why_line[:197] + "..."
        buffer.write(f"; no ParameterValue for 0x{index:04X}:{sub}: {why_line}\n")
    buffer.write("\n")
    out.write(buffer, space_around_delimiters=False)
    return buffer.getvalue(), written, tuple(omitted)


# --- reading --------------------------------------------------------------------------


@dataclass(frozen=True)
class DcfUnknown:
    """A ``ParameterValue`` of an entry the node's EDS does not have."""

    index: int
    sub: int
    section: str
    text: str


@dataclass(frozen=True)
class Dcf:
    """The configuration one DCF holds."""

    path: Path
    sha256: str  #: of the file's bytes
    node_id: int | None  #: [DeviceComissioning] NodeID
    node_name: str  #: [DeviceComissioning] NodeName
    baudrate_kbit: int | None  #: [DeviceComissioning] Baudrate
    vendor_id: int | None  #: [DeviceInfo] VendorNumber (or 0x1018:1)
    product_code: int | None  #: [DeviceInfo] ProductNumber (or 0x1018:2)
    last_eds: str  #: [FileInfo] LastEDS
    values: dict[Key, Any] = field(default_factory=dict)  #: converted ParameterValues
    texts: dict[Key, str] = field(default_factory=dict)  #: the raw ParameterValue texts
    sections: dict[Key, str] = field(default_factory=dict)  #: where each value is
    unknown: tuple[DcfUnknown, ...] = ()  #: values of entries the EDS does not have
    warnings: tuple[str, ...] = ()  #: what was read leniently (encoding, empty values)


def _parameter_values(raw: configparser.RawConfigParser
                      ) -> list[tuple[str, Key, str]]:
    """(where, key, text) of every ``ParameterValue``, those of ``[xxxxValue]`` (the
    members of a CompactSubObj array) included."""
    found: list[tuple[str, Key, str]] = []
    for section in raw.sections():
        m = _VALUE_SECTION.match(section)
        if m:
            index = int(m.group(1), 16)
            for option, text in raw.items(section):
                if option.isdigit():
                    found.append((f"{section}] [{option}", (index, int(option)), text))
            continue
        key = _section_key(section)
        if key is not None and raw.has_option(section, "ParameterValue"):
            found.append((section, key, raw.get(section, "ParameterValue")))
    return found


def sha256_file(path: str | Path) -> str:
    """The SHA-256 of a file's bytes (hex).

    :raises OSError: the file cannot be read.
    """
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _parse_int(text: str | None) -> int | None:
    if text is None or not text.strip():
        return None
    try:
        return resolve_value(text)
    except ValueError:
        return None


def read_dcf(
    path: str | Path,
    dictionary: EdsDictionary | None = None,
    node_id: int | None = None,
) -> Dcf:
    """Read a DCF's ``ParameterValue`` entries and ``[DeviceComissioning]``.

    :param dictionary: the EDS whose data types convert the values (the node's EDS);
        ``None`` uses the data types written in the DCF itself.
    :param node_id: resolves ``$NODEID`` in values (default: the DCF's NodeID).
    :raises DcfError: the file is not a valid INI/DCF file, its NodeID is not a number,
        or a ParameterValue does not parse (the message names the section).
    :raises OSError: the file cannot be read.
    """
    source = Path(path)
    digest = sha256_file(source)
    try:
        ini = read_ini(source)
    except EdsError as exc:
        raise DcfError(str(exc)) from None
    raw = ini.parser
    warnings = list(ini.warnings)

    dcf_node: int | None = None
    node_name = ""
    baud: int | None = None
    if raw.has_section(COMMISSIONING):
        node_text = raw.get(COMMISSIONING, "NodeID", fallback="").strip()
        if node_text:
            try:
                dcf_node = int(node_text, 0)
            except ValueError:
                raise DcfError(f"{source.name}: [{COMMISSIONING}] NodeID={node_text!r} is "
                               "not a number") from None
            if not 1 <= dcf_node <= 127:
                raise DcfError(f"{source.name}: [{COMMISSIONING}] NodeID={dcf_node} outside "
                               "1..127")
        node_name = raw.get(COMMISSIONING, "NodeName", fallback="").strip()
        baud = _parse_int(raw.get(COMMISSIONING, "Baudrate", fallback=None))
    resolve_node = node_id if node_id is not None else dcf_node

    if dictionary is None:
        try:
            dictionary = EdsDictionary(source)
        except EdsError as exc:
            raise DcfError(str(exc)) from None

    values: dict[Key, Any] = {}
    texts: dict[Key, str] = {}
    where: dict[Key, str] = {}
    unknown: list[DcfUnknown] = []
    for section, key, value_text in _parameter_values(raw):
        entry = dictionary.get(*key)
        if entry is None:
            unknown.append(DcfUnknown(key[0], key[1], section, value_text))
            continue
        if not value_text.strip() and entry.data_type not in (DataType.VISIBLE_STRING,
                                                               DataType.UNICODE_STRING):
            # CiA 306 allows an entry without a configured value; canopen skips it too
            warnings.append(f"{source.name}: [{section}] ParameterValue is empty: skipped")
            continue
        if resolve_node is None and has_node_id(value_text):
            raise DcfError(f"{source.name}: [{section}] ParameterValue={value_text!r} uses "
                           f"$NODEID and [{COMMISSIONING}] has no NodeID: give the node "
                           "(--node N)")
        try:
            values[key] = parse_value(entry, value_text, resolve_node)
        except ValueError as exc:
            raise DcfError(f"{source.name}: [{section}] ParameterValue={value_text!r}: "
                           f"{exc} ({entry.describe()})") from None
        texts[key] = value_text
        where[key] = section

    vendor = _parse_int(raw.get("DeviceInfo", "VendorNumber", fallback=None)
                        if raw.has_section("DeviceInfo") else None)
    product = _parse_int(raw.get("DeviceInfo", "ProductNumber", fallback=None)
                         if raw.has_section("DeviceInfo") else None)
    if vendor is None and isinstance(values.get((0x1018, 1)), int):
        vendor = int(values[(0x1018, 1)])
    if product is None and isinstance(values.get((0x1018, 2)), int):
        product = int(values[(0x1018, 2)])
    last_eds = (raw.get("FileInfo", "LastEDS", fallback="").strip()
                if raw.has_section("FileInfo") else "")
    return Dcf(source, digest, dcf_node, node_name, baud, vendor, product, last_eds,
               values, texts, where, tuple(unknown), tuple(warnings))


def check_identity(dcf: Dcf, dictionary: EdsDictionary, node_id: int) -> None:
    """Refuse a DCF written for another device class than the node's EDS (vendor id and
    product code of ``[DeviceInfo]``).

    :raises DcfError: the vendor id or product code differs.
    """
    identity = dictionary.identity
    if identity is None:
        return
    for what, have, want in (("vendor id", dcf.vendor_id, identity.vendor_id),
                             ("product code", dcf.product_code, identity.product_code)):
        if have is not None and have != want:
            raise DcfError(
                f"{dcf.path.name} is for {what} 0x{have:08X} but node {node_id} "
                f"({dictionary.file_name}) has 0x{want:08X}: wrong file or wrong --node?")
