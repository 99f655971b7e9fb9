"""CiA 306 device configuration files (DCF): written from an EDS and live values, read back.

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

:func:`write_dcf` builds the file with :mod:`configparser` (same settings as canopen's
importer: keys keep their case) and writes it atomically (write-then-rename, see
:mod:`marmctl.calibration._fsio`). Why not ``canopen.objectdictionary.export_od(od, f,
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
resolved, with the file's SHA-256.
"""

from __future__ import annotations

import configparser
import datetime as dt
import hashlib
import io
import math
import re
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from marmctl.calibration._fsio import write_atomic
from marmctl.calibration.errors import DcfError
from marmctl.master.eds_check import parse_eds, resolve_value
from marmctl.master.od import DataType, EdsDictionary, ObjectEntry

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
    "write_dcf",
]

#: An object address: (index, sub-index); a VAR object is (index, 0).
Key = tuple[int, int]

#: The CiA 306 section name (the standard spells it with one ``m``).
COMMISSIONING = "DeviceComissioning"

_INDEX_RE = re.compile(r"^[0-9A-Fa-f]{4}$")
_SUB_RE = re.compile(r"^([0-9A-Fa-f]{4})[Ss]ub([0-9A-Fa-f]+)$")
_VAR_TYPES = (0x7, 0x2)  # VAR, DOMAIN
_BAD_STRING = re.compile(r"[;\r\n\x00-\x1f\x7f]")


# --- values ---------------------------------------------------------------------------


def _f32(value: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", value))[0])


def real32_text(value: float) -> str:
    """The shortest text that reads back as the same 32-bit float (``0.1``, not
    ``0.10000000149011612``); ``nan``/``inf`` as such."""
    if not math.isfinite(value):
        return repr(value)
    try:
        target = _f32(value)
    except OverflowError:  # beyond REAL32: not a device value
        return repr(value)
    text = repr(target)
    for precision in range(1, 10):
        candidate = f"{target:.{precision}g}"
        try:
            same = _f32(float(candidate)) == target
        except OverflowError:  # rounded up past the largest REAL32
            continue
        if same:
            text = candidate
            break
    if not any(c in text for c in ".eEn"):
        text += ".0"
    return text


def normalize(entry: ObjectEntry, value: Any) -> Any:
    """The value as the device holds it, for comparison: REAL32 rounded to 32 bits,
    BOOLEAN as ``bool``, integers as ``int``, OCTET_STRING as ``bytes``.

    :raises ValueError: the value does not fit the entry's data type at all (a string
        for an integer, ...).
    """
    dtype = entry.data_type
    if dtype is DataType.BOOLEAN:
        if isinstance(value, (bool, int)):
            return bool(value)
        raise ValueError(f"{entry.address}: {value!r} is not a boolean")
    if dtype.is_integer:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{entry.address}: {value!r} is not an integer")
        return int(value)
    if dtype.is_float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{entry.address}: {value!r} is not a number")
        real = float(value)
        if dtype is DataType.REAL32 and math.isfinite(real):
            try:
                return _f32(real)
            except OverflowError:
                return real
        return real
    if dtype in (DataType.OCTET_STRING, DataType.DOMAIN):
        if isinstance(value, (bytes, bytearray, memoryview)):
            return bytes(value)
        raise ValueError(f"{entry.address}: {value!r} is not bytes")
    if isinstance(value, str):
        return value
    raise ValueError(f"{entry.address}: {value!r} is not a string")


def values_equal(entry: ObjectEntry, a: Any, b: Any) -> bool:
    """True when ``a`` and ``b`` are the same value of the entry's data type (REAL32
    compared at 32 bits, NaN equal to NaN); values of the wrong type are unequal."""
    try:
        na, nb = normalize(entry, a), normalize(entry, b)
    except ValueError:
        return False
    if isinstance(na, float) and isinstance(nb, float) and math.isnan(na) and math.isnan(nb):
        return True
    return bool(type(na) is type(nb) and na == nb)


def format_value(entry: ObjectEntry, value: Any) -> str | None:
    """The ``ParameterValue`` text of a value, or ``None`` when INI cannot carry it
    exactly (a string with leading/trailing blanks, ``;`` or a control character).

    :raises ValueError: the value does not fit the entry's data type.
    """
    value = normalize(entry, value)
    dtype = entry.data_type
    if dtype is DataType.BOOLEAN:
        return "1" if value else "0"
    if dtype.is_integer:
        default = (entry.default_text or "").strip().upper()
        if not dtype.is_signed and (default.startswith("0X") or "$NODEID" in default):
            width = (dtype.bits or 8) // 4
            return f"0x{value:0{width}X}"
        return str(value)
    if dtype is DataType.REAL32:
        return real32_text(value)
    if dtype.is_float:
        return repr(value)
    if isinstance(value, bytes):
        return value.hex().upper()
    text = str(value)
    if text != text.strip() or _BAD_STRING.search(text):
        return None
    return text


def parse_value(entry: ObjectEntry, text: str, node_id: int | None) -> Any:
    """Convert a ``ParameterValue`` text to the Python value of the entry's data type
    (integers in decimal, ``0x`` hex, two's complement hex for signed types or with
    ``$NODEID`` arithmetic; booleans ``0/1/true/false``; floats; hex octets).

    :raises ValueError: the text is not a value of the data type (or uses ``$NODEID``
        without a node id).
    """
    dtype = entry.data_type
    raw = text.strip()
    if dtype in (DataType.VISIBLE_STRING, DataType.UNICODE_STRING):
        return text
    if dtype in (DataType.OCTET_STRING, DataType.DOMAIN):
        return bytes.fromhex(raw.removeprefix("0x").removeprefix("0X").replace(" ", ""))
    if dtype.is_float:
        return float(raw)
    if dtype is DataType.BOOLEAN:
        low = raw.lower()
        if low in ("true", "false"):
            return low == "true"
        number = resolve_value(raw, node_id)
        if number not in (0, 1):
            raise ValueError(f"{raw!r} is not a boolean (0 or 1)")
        return bool(number)
    number = resolve_value(raw, node_id)
    bits = dtype.bits or 0
    if (dtype.is_signed and bits and number >= 1 << (bits - 1)
            and raw.upper().startswith("0X")):
        number -= 1 << bits  # two's complement written in hex
    rng = dtype.int_range()
    if rng is not None and not rng[0] <= number <= rng[1]:
        raise ValueError(f"{raw!r} does not fit {dtype.name} ({rng[0]}..{rng[1]})")
    return number


# --- writing --------------------------------------------------------------------------


@dataclass(frozen=True)
class DcfWriteResult:
    """What :func:`write_dcf` wrote."""

    path: Path
    sha256: str  #: of the file's bytes
    values: int  #: entries with a ParameterValue
    omitted: tuple[tuple[Key, str], ...]  #: entries without one, and why


def _section_key(section: str) -> Key | None:
    if _INDEX_RE.match(section):
        return int(section, 16), 0
    m = _SUB_RE.match(section)
    if m:
        return int(m.group(1), 16), int(m.group(2), 16)
    return None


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
    raw = parse_eds(dictionary.path)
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

    for section in (s for s in raw.sections() if s != COMMISSIONING):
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
        if key is not None and _INDEX_RE.match(section):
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


def write_dcf(
    path: str | Path,
    dictionary: EdsDictionary,
    node_id: int,
    values: Mapping[Key, Any],
    *,
    node_name: str = "",
    baudrate_kbit: int | None = None,
    network_name: str = "",
    unread: Mapping[Key, str] | None = None,
    created_by: str = "marmctl",
    now: dt.datetime | None = None,
) -> DcfWriteResult:
    """Write the DCF of one node: the EDS of ``dictionary`` plus ``ParameterValue`` from
    ``values`` and ``[DeviceComissioning]``; atomically (write-then-rename).

    :param path: the ``.dcf`` file to (over)write.
    :param dictionary: the node's EDS (its file is copied section by section).
    :param node_id: ``NodeID`` (1..127).
    :param values: ``{(index, sub): value}`` read from the node; keys the EDS does not
        have are ignored.
    :param node_name: ``NodeName`` (the configuration's name, ``arm1_joint1``).
    :param baudrate_kbit: ``Baudrate``; default the highest ``BaudRate_N=1`` of the EDS.
    :param network_name: ``NetworkName`` (the robot's name).
    :param unread: ``{(index, sub): why}`` of entries that could not be read (listed in
        the header comment).
    :param created_by: ``ModifiedBy`` of ``[FileInfo]``.
    :param now: the modification time (default: now, local time).
    :raises DcfError: ``node_id`` outside 1..127, or a value does not fit its data type.
    :raises OSError: the file cannot be written (an old file is kept whole).
    """
    target = Path(path)
    text, written, omitted = render_dcf(
        dictionary, node_id, values, file_name=target.name, node_name=node_name,
        baudrate_kbit=baudrate_kbit, network_name=network_name, unread=unread,
        created_by=created_by, now=now)
    data = text.encode("utf-8")
    write_atomic(target, data)
    return DcfWriteResult(target, hashlib.sha256(data).hexdigest(), written, omitted)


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
    data = source.read_bytes()
    digest = hashlib.sha256(data).hexdigest()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = data.decode("latin-1")
    raw = configparser.RawConfigParser(inline_comment_prefixes=(";",), interpolation=None)
    raw.optionxform = str  # type: ignore[assignment,method-assign]
    try:
        raw.read_string(text, source=str(source))
    except configparser.Error as exc:
        raise DcfError(f"{source.name}: not a valid DCF: {exc}") from None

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
        except (ValueError, configparser.Error) as exc:
            raise DcfError(f"{source.name}: {exc}") from None

    values: dict[Key, Any] = {}
    texts: dict[Key, str] = {}
    where: dict[Key, str] = {}
    unknown: list[DcfUnknown] = []
    for section in raw.sections():
        if not raw.has_option(section, "ParameterValue"):
            continue
        key = _section_key(section)
        if key is None:
            continue
        value_text = raw.get(section, "ParameterValue")
        entry = dictionary.get(*key)
        if entry is None:
            unknown.append(DcfUnknown(key[0], key[1], section, value_text))
            continue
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
               values, texts, where, tuple(unknown))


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
