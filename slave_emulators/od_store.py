"""Object store of one emulated node: the values of its object dictionary, read from its EDS.

The EDS is parsed once per file with :func:`canopen.objectdictionary.import_od` (canopen's
object dictionary and its data-type codecs), plus a plain ``configparser`` pass for what
canopen drops: REAL limits (canopen only parses integer ``LowLimit``/``HighLimit``) and
the manufacturer key ``ParameterStore=1`` that marks stored parameters. The parsed
:class:`EdsTemplate` is shared by every node using the same EDS; an :class:`ObjectStore`
instantiates it for one node id (``$NODEID`` defaults resolved).

The store knows nothing about SDO frames, NMT or devices: it checks existence, access,
length and value range, and raises :class:`SdoAbort` with the CiA 301 abort code; devices
add their own validators (enumerations, state-dependent writes). Values are plain Python
objects (``int``, ``float``, ``bool``, ``str``, ``bytes``) in a dict keyed by
``(index, subindex)`` (``subindex`` 0 for a plain VAR), which the PDO engine reads and
writes directly with precompiled structs.

Thread safety: every store carries a lock (``store.lock``, an ``RLock``, possibly shared
by all the nodes of an emulator). Public methods that read or write take it; the hot PDO path
takes it once per batch.
"""

from __future__ import annotations

import configparser
import enum
import functools
import io
import math
import re
import struct
import threading
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from canopen import objectdictionary as cod
from canopen.objectdictionary import datatypes as dt

Value = int | float | bool | str | bytes
Key = tuple[int, int]
Validator = Callable[[Value], None]

#: Largest string/octet/domain value accepted by a download (bytes).
MAX_VARIABLE_SIZE = 4096

#: Stored-parameter rule for EDS files without any ``ParameterStore`` key:
#: rw objects in 0x2000-0x5FFF except these indices.
_NOT_STORED_BY_RULE = frozenset({0x2000, 0x2002, 0x2003, 0x2006, 0x2008, 0x2103})


class AbortCode(enum.IntEnum):
    """CiA 301 SDO abort codes used by the emulated nodes."""

    TOGGLE_BIT_NOT_ALTERNATED = 0x05030000
    SDO_PROTOCOL_TIMED_OUT = 0x05040000
    INVALID_COMMAND_SPECIFIER = 0x05040001
    UNSUPPORTED_ACCESS = 0x06010000
    READ_OF_WRITE_ONLY = 0x06010001
    WRITE_TO_READ_ONLY = 0x06010002
    OBJECT_DOES_NOT_EXIST = 0x06020000
    CANNOT_BE_MAPPED = 0x06040041
    PDO_LENGTH_EXCEEDED = 0x06040042
    TYPE_LENGTH_MISMATCH = 0x06070010
    LENGTH_TOO_HIGH = 0x06070012
    LENGTH_TOO_LOW = 0x06070013
    SUBINDEX_DOES_NOT_EXIST = 0x06090011
    VALUE_RANGE_EXCEEDED = 0x06090030
    VALUE_TOO_HIGH = 0x06090031
    VALUE_TOO_LOW = 0x06090032
    GENERAL_ERROR = 0x08000000
    CANNOT_TRANSFER = 0x08000020
    CANNOT_TRANSFER_LOCAL_CONTROL = 0x08000021
    CANNOT_TRANSFER_DEVICE_STATE = 0x08000022


ABORT_TEXT: dict[int, str] = {
    AbortCode.TOGGLE_BIT_NOT_ALTERNATED: "Toggle bit not alternated",
    AbortCode.SDO_PROTOCOL_TIMED_OUT: "SDO protocol timed out",
    AbortCode.INVALID_COMMAND_SPECIFIER: "Client/server command specifier not valid or unknown",
    AbortCode.UNSUPPORTED_ACCESS: "Unsupported access to an object",
    AbortCode.READ_OF_WRITE_ONLY: "Attempt to read a write only object",
    AbortCode.WRITE_TO_READ_ONLY: "Attempt to write a read only object",
    AbortCode.OBJECT_DOES_NOT_EXIST: "Object does not exist in the object dictionary",
    AbortCode.CANNOT_BE_MAPPED: "Object cannot be mapped to the PDO",
    AbortCode.PDO_LENGTH_EXCEEDED: "The number and length of the objects to be mapped "
    "would exceed PDO length",
    AbortCode.TYPE_LENGTH_MISMATCH: "Data type does not match, length of service parameter "
    "does not match",
    AbortCode.LENGTH_TOO_HIGH: "Data type does not match, length of service parameter too high",
    AbortCode.LENGTH_TOO_LOW: "Data type does not match, length of service parameter too low",
    AbortCode.SUBINDEX_DOES_NOT_EXIST: "Sub-index does not exist",
    AbortCode.VALUE_RANGE_EXCEEDED: "Invalid value for parameter (download only)",
    AbortCode.VALUE_TOO_HIGH: "Value of parameter written too high (download only)",
    AbortCode.VALUE_TOO_LOW: "Value of parameter written too low (download only)",
    AbortCode.GENERAL_ERROR: "General error",
    AbortCode.CANNOT_TRANSFER: "Data cannot be transferred or stored to the application",
    AbortCode.CANNOT_TRANSFER_LOCAL_CONTROL: "Data cannot be transferred or stored to the "
    "application because of local control",
    AbortCode.CANNOT_TRANSFER_DEVICE_STATE: "Data cannot be transferred or stored to the "
    "application because of the present device state",
}


class SdoAbort(Exception):
    """A request the object dictionary refuses; carries the CiA 301 abort code."""

    def __init__(self, code: int, detail: str = "") -> None:
        self.code = int(code)
        text = ABORT_TEXT.get(self.code, "Unknown abort code")
        message = f"0x{self.code:08X} {text}"
        super().__init__(f"{message}: {detail}" if detail else message)


class WriteSource(enum.Enum):
    """Who writes an object: the rules differ (SDO checks access, PDO data was mapped)."""

    SDO = "sdo"
    PDO = "pdo"
    INTERNAL = "internal"


# Struct format characters of the fixed-size types the emulator supports in PDOs.
_FORMAT: dict[int, str] = {
    dt.BOOLEAN: "?",
    dt.INTEGER8: "b",
    dt.INTEGER16: "h",
    dt.INTEGER32: "i",
    dt.INTEGER64: "q",
    dt.UNSIGNED8: "B",
    dt.UNSIGNED16: "H",
    dt.UNSIGNED32: "I",
    dt.UNSIGNED64: "Q",
    dt.REAL32: "f",
    dt.REAL64: "d",
}
_VARIABLE_TYPES = frozenset({dt.VISIBLE_STRING, dt.OCTET_STRING, dt.UNICODE_STRING, dt.DOMAIN})


@dataclass(frozen=True)
class ObjectInfo:
    """Static description of one object dictionary entry (one VAR or one sub-object).

    ``low``/``high`` are the EDS limits (REAL limits included); ``stored`` marks the
    parameters that ``0x1010:1`` persists. ``size`` is the byte size of fixed-size types
    and ``None`` for strings, octet strings and domains.
    """

    index: int
    subindex: int
    name: str
    data_type: int
    access: str
    pdo_mappable: bool
    stored: bool
    low: float | None
    high: float | None
    default_raw: str | None
    od_var: cod.ODVariable = field(repr=False, compare=False)

    @property
    def key(self) -> Key:
        """``(index, subindex)``."""
        return (self.index, self.subindex)

    @property
    def readable(self) -> bool:
        """True unless write-only."""
        return self.access != "wo"

    @property
    def writable(self) -> bool:
        """True for rw/rww/rwr/wo objects (never for ro and const)."""
        return "w" in self.access

    @property
    def size(self) -> int | None:
        """Byte size of a fixed-size type, ``None`` for variable-size data."""
        fmt = _FORMAT.get(self.data_type)
        return struct.calcsize("<" + fmt) if fmt else None

    @property
    def struct_format(self) -> str | None:
        """The ``struct`` format character of the type (``None`` if variable-size)."""
        return _FORMAT.get(self.data_type)

    @property
    def bits(self) -> int:
        """Bit length as used in a PDO mapping entry (0 for variable-size data)."""
        size = self.size
        return size * 8 if size else 0

    @property
    def qualname(self) -> str:
        """``Parent.child`` name as canopen spells it."""
        return str(self.od_var.qualname)


@dataclass(frozen=True)
class ObjectEntry:
    """One index: a plain VAR (``members`` holds only sub 0, ``is_var``) or a record/array."""

    index: int
    name: str
    is_var: bool
    members: Mapping[int, ObjectInfo]


def _parse_number(text: str, data_type: int) -> float | None:
    text = text.strip()
    if not text:
        return None
    try:
        if data_type in dt.FLOAT_TYPES:
            return float(text)
        number = int(text, 0)
    except ValueError:
        return None
    if data_type in dt.SIGNED_TYPES and text.lower().startswith("0x"):
        bits = struct.calcsize("<" + _FORMAT.get(data_type, "q")) * 8
        if number >= 1 << (bits - 1):
            number -= 1 << bits
    return number


def _read_raw(path: Path) -> configparser.RawConfigParser:
    """The INI sections of an EDS as real files come: UTF-8 with or without BOM, else
    Latin-1; a key given twice keeps the later value."""
    data = path.read_bytes()
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = data.decode("latin-1")
    raw = configparser.RawConfigParser(inline_comment_prefixes=(";",), strict=False,
                                       interpolation=None)
    raw.optionxform = str  # type: ignore[assignment,method-assign]
    raw.read_string(text, source=str(path))
    return raw


def _canopen_text(raw: configparser.RawConfigParser, path: Path) -> io.StringIO:
    """The file as canopen's strict importer reads it: no duplicate, no [Comments] (it
    needs every LineN), no empty key other than the values."""
    out = configparser.RawConfigParser(interpolation=None)
    out.optionxform = str  # type: ignore[assignment,method-assign]
    for section in raw.sections():
        if section.lower() == "comments":
            continue
        out.add_section(section)
        for key, value in raw.items(section):
            if value.strip() or key in ("DefaultValue", "ParameterValue", "ParameterName"):
                out.set(section, key, value)
    text = io.StringIO()
    out.write(text, space_around_delimiters=False)
    text.seek(0)
    text.name = path.name  # import_od picks the reader by the suffix
    return text


def _compact_count(raw: configparser.RawConfigParser, sections: Mapping[str, str],
                   obj: object) -> int:
    """N of an ARRAY written ``CompactSubObj=N`` (0 for any other object)."""
    if not isinstance(obj, cod.ODArray):
        return 0
    section = sections.get(f"{obj.index:04x}")
    text = raw.get(section, "CompactSubObj", fallback="") if section else ""
    try:
        return max(0, min(254, int(text.strip(), 0))) if text.strip() else 0
    except ValueError:
        return 0


def _section_name(index: int, subindex: int, is_var: bool) -> str:
    return f"{index:04X}" if is_var else f"{index:04X}sub{subindex:X}"


class EdsTemplate:
    """The node-independent content of one EDS file (parsed once, shared by its nodes)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        raw = _read_raw(path)
        od = cod.import_od(_canopen_text(raw, path), node_id=None)
        # [1018Sub0] and [1018sub0] alike
        sections = {name.lower(): name for name in raw.sections()}
        has_store_key = any(raw.has_option(s, "ParameterStore") for s in raw.sections())
        self.device_name: str = str(raw.get("DeviceInfo", "ProductName", fallback=path.stem))
        entries: dict[int, ObjectEntry] = {}
        for obj in od.values():
            compact = _compact_count(raw, sections, obj)
            if isinstance(obj, cod.ODVariable):
                variables = [(obj, True)]
            elif compact:
                # canopen creates sub 1 only (the others on access): every member here
                variables = [(obj[sub], False) for sub in range(compact + 1)]
            else:
                variables = [(v, False) for v in obj.values()]
            members: dict[int, ObjectInfo] = {}
            for var, is_var in variables:
                sub = 0 if is_var else int(var.subindex)
                section = sections.get(_section_name(var.index, sub, is_var).lower(), "")
                if compact and sub > 0:
                    section = sections.get(f"{var.index:04x}", "")  # the array's keys
                data_type = int(var.data_type or 0)
                low = high = None
                if raw.has_section(section):
                    low = _parse_number(raw.get(section, "LowLimit", fallback=""), data_type)
                    high = _parse_number(raw.get(section, "HighLimit", fallback=""), data_type)
                access = str(var.access_type).lower()
                if has_store_key:
                    stored = bool(section) and raw.get(
                        section, "ParameterStore", fallback="0"
                    ).strip() in ("1", "0x1", "0x01")
                else:
                    stored = (
                        access == "rw"
                        and 0x2000 <= var.index <= 0x5FFF
                        and var.index not in _NOT_STORED_BY_RULE
                    )
                default_raw = (raw.get(section, "DefaultValue", fallback=None) if section
                               else None)
                if compact and sub == 0:
                    default_raw, access = str(compact), "ro"
                members[sub] = ObjectInfo(
                    index=int(var.index),
                    subindex=sub,
                    name=str(var.name),
                    data_type=data_type,
                    access=access,
                    pdo_mappable=bool(var.pdo_mappable),
                    stored=bool(stored),
                    low=low,
                    high=high,
                    default_raw=default_raw,
                    od_var=var,
                )
            is_var = isinstance(obj, cod.ODVariable)
            entries[int(obj.index)] = ObjectEntry(int(obj.index), str(obj.name), is_var, members)
        self.entries: Mapping[int, ObjectEntry] = dict(sorted(entries.items()))
        self.object_dictionary = od

    def default_value(self, info: ObjectInfo, node_id: int) -> Value:
        """The EDS ``DefaultValue`` of ``info`` for ``node_id`` (``$NODEID`` resolved)."""
        raw = info.default_raw
        data_type = info.data_type
        if data_type == dt.VISIBLE_STRING or data_type == dt.UNICODE_STRING:
            return raw or ""
        if data_type in (dt.OCTET_STRING, dt.DOMAIN) or data_type not in _FORMAT:
            # bytes, also for the types the emulator does not decode (TIME_OF_DAY, ...)
            text = (raw or "").replace(" ", "")
            try:
                return bytes.fromhex(text)
            except ValueError:
                return text.encode("latin-1")
        if raw is None or not raw.strip():
            return False if data_type == dt.BOOLEAN else (0.0 if data_type in dt.FLOAT_TYPES else 0)
        text = raw.strip()
        if data_type in dt.FLOAT_TYPES:
            return float(text)
        if "$NODEID" in text.upper():
            text = re.sub(r"\$NODEID", str(node_id), text, flags=re.IGNORECASE)
            number = sum(int(part, 0) for part in text.replace(" ", "").split("+") if part)
        else:
            parsed = _parse_number(text, data_type)
            number = int(parsed) if parsed is not None else 0
        if data_type == dt.BOOLEAN:
            return bool(number)
        return number


@functools.lru_cache(maxsize=32)
def load_template(path: Path) -> EdsTemplate:
    """Parse an EDS once and cache it (all nodes of one class share the template)."""
    return EdsTemplate(Path(path).resolve())


class ObjectStore:
    """The object dictionary values of one node, with access, length and range checks.

    :param template: the parsed EDS.
    :param node_id: resolves ``$NODEID`` defaults.
    :param lock: the lock guarding the values (shared by an emulator's nodes if given).
    """

    def __init__(
        self, template: EdsTemplate, node_id: int, lock: threading.RLock | None = None
    ) -> None:
        self.template = template
        self.node_id = node_id
        self.lock: threading.RLock = lock if lock is not None else threading.RLock()
        self.entries = template.entries
        self._info: dict[Key, ObjectInfo] = {
            info.key: info for entry in self.entries.values() for info in entry.members.values()
        }
        self._defaults: dict[Key, Value] = {
            key: self._normalise(info, template.default_value(info, node_id))
            for key, info in self._info.items()
        }
        #: The live values. The PDO engine reads and writes this dict directly.
        self.values: dict[Key, Value] = dict(self._defaults)
        #: Called before :meth:`get` and :meth:`read_bytes` read: a node that keeps some
        #: of its values elsewhere between cycles (the drives' arrays) writes them here.
        self.before_read: Callable[[], None] | None = None
        self._validators: dict[Key, list[Validator]] = {}

    @classmethod
    def from_eds(cls, path: Path, node_id: int, lock: threading.RLock | None = None) -> ObjectStore:
        """Build the store of ``node_id`` from the EDS at ``path`` (parsed once per file)."""
        return cls(load_template(Path(path).resolve()), node_id, lock)

    # -- description -------------------------------------------------------------------

    def __contains__(self, key: object) -> bool:
        return key in self._info

    def __iter__(self) -> Iterator[ObjectInfo]:
        return iter(self._info.values())

    def info(self, key: Key) -> ObjectInfo:
        """The description of ``key``; raises ``KeyError`` if absent."""
        return self._info[key]

    def resolve(self, index: int, subindex: int) -> ObjectInfo:
        """Find an object as an SDO request addresses it.

        :raises SdoAbort: 0x06020000 if the index does not exist, 0x06090011 if the
            subindex does not (a subindex other than 0 on a plain VAR included).
        """
        entry = self.entries.get(index)
        if entry is None:
            raise SdoAbort(AbortCode.OBJECT_DOES_NOT_EXIST, f"0x{index:04X}")
        info = entry.members.get(subindex)
        if info is None:
            raise SdoAbort(AbortCode.SUBINDEX_DOES_NOT_EXIST, f"0x{index:04X}:{subindex}")
        return info

    def stored_keys(self) -> list[Key]:
        """Keys of the stored parameters (what ``0x1010:1`` persists)."""
        return [key for key, info in self._info.items() if info.stored]

    # -- defaults --------------------------------------------------------------------

    def default(self, key: Key) -> Value:
        """The power-on default of ``key`` (EDS default or a factory value set later)."""
        return self._defaults[key]

    def set_factory_default(self, key: Key, value: Value) -> None:
        """Replace the default of ``key`` (a per-unit factory value) and apply it now."""
        info = self._info[key]
        with self.lock:
            self._defaults[key] = self._normalise(info, value)
            self.values[key] = self._defaults[key]

    def reset_to_defaults(self, keys: Iterable[Key] | None = None) -> None:
        """Set ``keys`` (all objects if ``None``) back to their defaults."""
        with self.lock:
            if keys is None:
                self.values.update(self._defaults)
            else:
                for key in keys:
                    self.values[key] = self._defaults[key]

    # -- validation ---------------------------------------------------------------------

    def add_validator(self, key: Key, validator: Validator) -> None:
        """Register a device check for writes of ``key`` (raise :class:`SdoAbort` to refuse)."""
        self.info(key)  # KeyError for an unknown object
        self._validators.setdefault(key, []).append(validator)

    def validators(self, key: Key) -> list[Validator]:
        """Device validators of ``key`` (may be empty)."""
        return self._validators.get(key, [])

    def check_range(self, info: ObjectInfo, value: Value, *, device_checks: bool = True) -> None:
        """Check ``value`` against the EDS limits and (``device_checks``) the validators.

        :raises SdoAbort: 0x06090031 above ``HighLimit``, 0x06090032 below ``LowLimit``,
            0x06090030 when the value is out of range in no particular direction
            (NaN with limits, a BOOLEAN other than 0/1) or a validator says so.
        """
        data_type = info.data_type
        if data_type in dt.NUMBER_TYPES and not isinstance(value, (str, bytes)):
            number = float(value)
            if math.isnan(number):
                if info.low is not None or info.high is not None:
                    raise SdoAbort(AbortCode.VALUE_RANGE_EXCEEDED, f"{info.qualname} NaN")
            else:
                if info.high is not None and number > info.high:
                    raise SdoAbort(AbortCode.VALUE_TOO_HIGH, f"{info.qualname}={value}")
                if info.low is not None and number < info.low:
                    raise SdoAbort(AbortCode.VALUE_TOO_LOW, f"{info.qualname}={value}")
        if device_checks:
            for validator in self._validators.get(info.key, ()):
                validator(value)

    def decode(self, info: ObjectInfo, data: bytes) -> Value:
        """Decode downloaded bytes for ``info``, checking the length.

        :raises SdoAbort: 0x06070012/0x06070013 when the length is too high/too low for
            the data type, 0x06090030 for a BOOLEAN byte other than 0/1.
        """
        size = info.size
        if size is not None:
            if len(data) > size:
                raise SdoAbort(AbortCode.LENGTH_TOO_HIGH, f"{len(data)} > {size} bytes")
            if len(data) < size:
                raise SdoAbort(AbortCode.LENGTH_TOO_LOW, f"{len(data)} < {size} bytes")
            if info.data_type == dt.BOOLEAN:
                if data[0] > 1:
                    raise SdoAbort(AbortCode.VALUE_RANGE_EXCEEDED, "BOOLEAN must be 0 or 1")
                return bool(data[0])
            value: Value = struct.unpack("<" + _FORMAT[info.data_type], data)[0]
            return value
        if len(data) > MAX_VARIABLE_SIZE:
            raise SdoAbort(AbortCode.LENGTH_TOO_HIGH, f"{len(data)} > {MAX_VARIABLE_SIZE} bytes")
        if info.data_type == dt.VISIBLE_STRING:
            return data.decode("latin-1")
        if info.data_type == dt.UNICODE_STRING:
            return data.decode("utf_16_le", errors="replace")
        return bytes(data)

    def encode(self, info: ObjectInfo, value: Value) -> bytes:
        """Encode a value of ``info`` as SDO upload bytes."""
        fmt = _FORMAT.get(info.data_type)
        if fmt is not None:
            if info.data_type in dt.INTEGER_TYPES:
                value = int(value)
            return struct.pack("<" + fmt, value)
        if isinstance(value, str):
            if info.data_type == dt.UNICODE_STRING:
                return value.encode("utf_16_le")
            return value.encode("latin-1", errors="replace")
        return bytes(value) if isinstance(value, (bytes, bytearray)) else str(value).encode()

    # -- access ---------------------------------------------------------------------

    def check_readable(self, info: ObjectInfo) -> None:
        """:raises SdoAbort: 0x06010001 for a write-only object."""
        if not info.readable:
            raise SdoAbort(AbortCode.READ_OF_WRITE_ONLY, info.qualname)

    def check_writable(self, info: ObjectInfo) -> None:
        """:raises SdoAbort: 0x06010002 for a ro/const object."""
        if not info.writable:
            raise SdoAbort(AbortCode.WRITE_TO_READ_ONLY, info.qualname)

    def read_bytes(self, index: int, subindex: int) -> bytes:
        """What an SDO upload of ``index:subindex`` returns.

        :raises SdoAbort: object/subindex missing or write-only.
        """
        info = self.resolve(index, subindex)
        self.check_readable(info)
        with self.lock:
            if self.before_read is not None:
                self.before_read()
            value = self.values[info.key]
        return self.encode(info, value)

    def prepare_write(self, index: int, subindex: int, data: bytes) -> tuple[ObjectInfo, Value]:
        """Decode and validate an SDO download without storing it.

        :raises SdoAbort: object/subindex missing, read-only, length or range.
        """
        info = self.resolve(index, subindex)
        self.check_writable(info)
        value = self.decode(info, data)
        self.check_range(info, value)
        return info, value

    # -- internal fast access ---------------------------------------------------------------

    def get(self, key: Key) -> Value:
        """The current value of ``key`` (no access check)."""
        if self.before_read is not None:
            self.before_read()
        return self.values[key]

    def set(self, key: Key, value: Value) -> None:
        """Set ``key`` without checks (device-internal updates of ro objects)."""
        self.values[key] = value

    def _normalise(self, info: ObjectInfo, value: Value) -> Value:
        if info.data_type == dt.REAL32 and isinstance(value, (int, float)):
            return float(struct.unpack("<f", struct.pack("<f", float(value)))[0])
        if info.data_type == dt.BOOLEAN:
            return bool(value)
        if info.data_type in dt.INTEGER_TYPES and isinstance(value, (int, float, bool)):
            return int(value)
        return value

    def normalise(self, key: Key, value: Value) -> Value:
        """``value`` as the store keeps it for ``key`` (REAL32 rounded, ints as int)."""
        return self._normalise(self._info[key], value)

    def snapshot(self, keys: Iterable[Key]) -> dict[Key, Value]:
        """A consistent copy of ``keys``."""
        with self.lock:
            return {key: self.values[key] for key in keys}
