"""The master's view of an EDS: objects addressed by name or index, typed and checked.

Theory of operation
-------------------
:class:`EdsDictionary` reads one CiA 306 EDS file (with the same INI settings as
canopen's importer, via :func:`marmctl.master.eds_check.parse_eds`) into frozen
:class:`ObjectEntry` records: index, sub-index, dotted name, :class:`DataType`, access,
``LowLimit``/``HighLimit`` (for every numeric type — canopen drops the limits of REAL32
objects), default, PDO-mappable, stored. It is per device class, not per node: the
``$NODEID`` arithmetic of defaults is resolved on demand (:meth:`ObjectEntry.default_for`).

Addressing (:meth:`EdsDictionary.resolve`), case-insensitive:

* a plain object by name: ``Statusword``, ``control_mode``;
* a sub-object as ``parent.sub``: ``Identity object.Vendor-ID``,
  ``calibration.torque_sensor_gain``;
* by index: ``0x6041`` (sub 0), ``0x2011:2`` or ``0x1A00:0x11``; or an ``int`` index /
  an ``(index, sub)`` tuple.

Values (:func:`to_python` / :func:`encode` / :func:`decode`): strings are parsed by data
type (integers in decimal or ``0x`` hex, floats, booleans ``true/false/1/0/on/off``,
VISIBLE_STRING as is, OCTET_STRING as hex); :meth:`EdsDictionary.check_write` and
:meth:`EdsDictionary.check_read` refuse — before anything is sent — a read of a
write-only object, a write of a ``ro``/``const`` object, a value that does not fit its
data type and a value outside the EDS limits, with a message quoting the EDS.
"""

from __future__ import annotations

import configparser
import difflib
import math
import re
import struct
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from typing import Any

from marmctl.errors import SdoValidationError
from marmctl.master.eds_check import Identity, parse_eds, resolve_value

__all__ = [
    "DataType",
    "EdsDictionary",
    "ObjectAddress",
    "ObjectEntry",
    "PdoMapEntry",
    "decode",
    "encode",
    "load_eds",
    "parse_address",
    "to_python",
]


class DataType(IntEnum):
    """CiA 301 basic data types (the ``DataType`` code of an EDS entry)."""

    BOOLEAN = 0x0001
    INTEGER8 = 0x0002
    INTEGER16 = 0x0003
    INTEGER32 = 0x0004
    UNSIGNED8 = 0x0005
    UNSIGNED16 = 0x0006
    UNSIGNED32 = 0x0007
    REAL32 = 0x0008
    VISIBLE_STRING = 0x0009
    OCTET_STRING = 0x000A
    UNICODE_STRING = 0x000B
    DOMAIN = 0x000F
    INTEGER24 = 0x0010
    REAL64 = 0x0011
    INTEGER40 = 0x0012
    INTEGER48 = 0x0013
    INTEGER56 = 0x0014
    INTEGER64 = 0x0015
    UNSIGNED24 = 0x0016
    UNSIGNED40 = 0x0018
    UNSIGNED48 = 0x0019
    UNSIGNED56 = 0x001A
    UNSIGNED64 = 0x001B

    @property
    def bits(self) -> int | None:
        """Size in bits; ``None`` for the variable-length string/domain types."""
        return _BITS.get(self)

    @property
    def is_signed(self) -> bool:
        """True for the INTEGERn types."""
        return self in _SIGNED

    @property
    def is_integer(self) -> bool:
        """True for INTEGERn and UNSIGNEDn (not BOOLEAN)."""
        return self in _SIGNED or self in _UNSIGNED

    @property
    def is_float(self) -> bool:
        """True for REAL32 and REAL64."""
        return self in (DataType.REAL32, DataType.REAL64)

    @property
    def is_string(self) -> bool:
        """True for the variable-length types (strings, DOMAIN)."""
        return self.bits is None

    @property
    def struct_format(self) -> str | None:
        """The little-endian :mod:`struct` code of a fixed-size type, or ``None`` for the
        odd-sized integers (24/40/48/56 bits) and the variable-length types."""
        return _FORMATS.get(self)

    def int_range(self) -> tuple[int, int] | None:
        """The (min, max) of an integer or BOOLEAN type, else ``None``."""
        if self is DataType.BOOLEAN:
            return 0, 1
        bits = self.bits
        if bits is None or not self.is_integer:
            return None
        if self.is_signed:
            return -(1 << (bits - 1)), (1 << (bits - 1)) - 1
        return 0, (1 << bits) - 1


_SIGNED = frozenset(
    {DataType.INTEGER8, DataType.INTEGER16, DataType.INTEGER24, DataType.INTEGER32,
     DataType.INTEGER40, DataType.INTEGER48, DataType.INTEGER56, DataType.INTEGER64}
)
_UNSIGNED = frozenset(
    {DataType.UNSIGNED8, DataType.UNSIGNED16, DataType.UNSIGNED24, DataType.UNSIGNED32,
     DataType.UNSIGNED40, DataType.UNSIGNED48, DataType.UNSIGNED56, DataType.UNSIGNED64}
)
_BITS: dict[DataType, int] = {
    DataType.BOOLEAN: 8,  # 1 bit in a PDO; one byte over SDO
    DataType.INTEGER8: 8, DataType.INTEGER16: 16, DataType.INTEGER24: 24,
    DataType.INTEGER32: 32, DataType.INTEGER40: 40, DataType.INTEGER48: 48,
    DataType.INTEGER56: 56, DataType.INTEGER64: 64,
    DataType.UNSIGNED8: 8, DataType.UNSIGNED16: 16, DataType.UNSIGNED24: 24,
    DataType.UNSIGNED32: 32, DataType.UNSIGNED40: 40, DataType.UNSIGNED48: 48,
    DataType.UNSIGNED56: 56, DataType.UNSIGNED64: 64,
    DataType.REAL32: 32, DataType.REAL64: 64,
}
_FORMATS: dict[DataType, str] = {
    DataType.BOOLEAN: "?",
    DataType.INTEGER8: "b", DataType.INTEGER16: "h", DataType.INTEGER32: "i",
    DataType.INTEGER64: "q",
    DataType.UNSIGNED8: "B", DataType.UNSIGNED16: "H", DataType.UNSIGNED32: "I",
    DataType.UNSIGNED64: "Q",
    DataType.REAL32: "f", DataType.REAL64: "d",
}
_FLT_MAX = 3.4028234663852886e38
_READABLE = frozenset({"ro", "rw", "rwr", "rww", "const"})
_WRITABLE = frozenset({"rw", "wo", "rwr", "rww"})
_TRUE = frozenset({"true", "1", "on", "yes"})
_FALSE = frozenset({"false", "0", "off", "no"})

_INDEX_RE = re.compile(r"^[0-9A-Fa-f]{4}$")
_SUB_RE = re.compile(r"^([0-9A-Fa-f]{4})[Ss]ub([0-9A-Fa-f]+)$")
_ADDRESS_RE = re.compile(r"^0x([0-9a-f]{1,4})(?:\s*[:.]\s*(0x[0-9a-f]{1,2}|[0-9]{1,3}))?$",
                         re.IGNORECASE)
_VAR, _DOMAIN_OBJ, _ARRAY, _RECORD = 0x7, 0x2, 0x8, 0x9

#: An object address as the public API takes it: a name or ``0xINDEX[:SUB]`` string, an
#: index, or an (index, sub) tuple.
ObjectAddress = str | int | tuple[int, int]


@dataclass(frozen=True)
class ObjectEntry:
    """One readable/writable entry of an EDS (a VAR object or a sub-object)."""

    index: int
    sub: int
    name: str  #: addressing name: ``Statusword`` or ``calibration.torque_sensor_gain``
    data_type: DataType
    access: str  #: ro, wo, rw, rwr, rww or const
    low: int | float | None  #: EDS LowLimit
    high: int | float | None  #: EDS HighLimit
    default_text: str | None  #: the raw DefaultValue (may contain ``$NODEID``)
    pdo_mappable: bool
    stored: bool  #: ParameterStore=1 (persisted by 0x1010:1)
    in_container: bool  #: part of an ARRAY/RECORD: the address shows the sub-index
    eds: str  #: the EDS file name, for messages

    @property
    def address(self) -> str:
        """``0x2011:2`` for a sub-object, ``0x6041`` for a plain object."""
        return f"0x{self.index:04X}:{self.sub}" if self.in_container else f"0x{self.index:04X}"

    @property
    def readable(self) -> bool:
        """True unless the object is write-only."""
        return self.access in _READABLE

    @property
    def writable(self) -> bool:
        """False for ``ro`` and ``const`` objects."""
        return self.access in _WRITABLE

    def describe(self) -> str:
        """``calibration.torque_sensor_gain (0x2011:2, REAL32, rw)``."""
        return f"{self.name} ({self.address}, {self.data_type.name}, {self.access})"

    def limits_text(self) -> str:
        """``0.5..2.0``, ``>= 1``, ``<= 3`` or ``""`` without EDS limits."""
        if self.low is not None and self.high is not None:
            return f"{self.low}..{self.high}"
        if self.low is not None:
            return f">= {self.low}"
        if self.high is not None:
            return f"<= {self.high}"
        return ""

    def default_for(self, node_id: int) -> Any:
        """The EDS default converted to its Python value for one node (``$NODEID``
        resolved); ``None`` when the EDS has none or it does not parse."""
        if self.default_text is None:
            return None
        try:
            return _parse_eds_value(self.data_type, self.default_text, node_id)
        except ValueError:
            return None


@dataclass(frozen=True)
class PdoMapEntry:
    """One entry of a PDO mapping: an object (``None`` for a dummy/padding entry)."""

    entry: ObjectEntry | None
    bits: int


def _parse_eds_value(data_type: DataType, text: str, node_id: int | None) -> Any:
    """Convert an EDS DefaultValue/LowLimit/HighLimit text to its Python value."""
    text = text.strip()
    if data_type is DataType.VISIBLE_STRING:
        return text
    if data_type is DataType.UNICODE_STRING:
        return text
    if data_type in (DataType.OCTET_STRING, DataType.DOMAIN):
        return bytes.fromhex(text)
    if data_type.is_float:
        return float(text)
    value = resolve_value(text, node_id)
    bits = data_type.bits or 0
    if data_type.is_signed and value >= 1 << (bits - 1) and "-" not in text:
        value -= 1 << bits  # two's complement written in hex
    if data_type is DataType.BOOLEAN:
        return bool(value)
    return value


class EdsDictionary:
    """The objects of one EDS file, addressable by name or index.

    Use :func:`load_eds` to share one instance per file.

    :raises OSError: the file cannot be read.
    :raises configparser.Error: the file is not a valid INI file.
    :raises ValueError: an object has an unknown data type or unparsable limits.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.file_name = self.path.name
        raw = parse_eds(self.path)
        self._entries: dict[tuple[int, int], ObjectEntry] = {}
        self._by_name: dict[str, ObjectEntry] = {}
        self._containers: dict[str, tuple[int, list[ObjectEntry]]] = {}
        self._object_names: dict[int, str] = {}
        self._raw = raw
        for section in raw.sections():
            if _INDEX_RE.match(section):
                index = int(section, 16)
                otype = int(raw.get(section, "ObjectType", fallback="0x7"), 0)
                name = raw.get(section, "ParameterName", fallback=f"0x{index:04X}").strip()
                self._object_names[index] = name
                if otype in (_VAR, _DOMAIN_OBJ):
                    self._add(raw, section, index, 0, name, in_container=False)
        for section in raw.sections():
            m = _SUB_RE.match(section)
            if not m:
                continue
            index, sub = int(m.group(1), 16), int(m.group(2), 16)
            parent = self._object_names.get(index, f"0x{index:04X}")
            leaf = raw.get(section, "ParameterName", fallback=f"sub{sub}").strip()
            entry = self._add(raw, section, index, sub, f"{parent}.{leaf}", in_container=True)
            self._containers.setdefault(parent.lower(), (index, []))[1].append(entry)
        self.identity = self._identity()

    def _add(
        self,
        raw: configparser.RawConfigParser,
        section: str,
        index: int,
        sub: int,
        name: str,
        in_container: bool,
    ) -> ObjectEntry:
        code = int(raw.get(section, "DataType", fallback="0x0007"), 0)
        try:
            data_type = DataType(code)
        except ValueError:
            raise ValueError(
                f"{self.file_name} [{section}]: unsupported DataType 0x{code:04X}"
            ) from None
        limits: list[int | float | None] = []
        for key in ("LowLimit", "HighLimit"):
            text = raw.get(section, key, fallback="").strip()
            limits.append(_parse_eds_value(data_type, text, None) if text else None)
        entry = ObjectEntry(
            index=index,
            sub=sub,
            name=name,
            data_type=data_type,
            access=raw.get(section, "AccessType", fallback="rw").strip().lower(),
            low=limits[0],
            high=limits[1],
            default_text=raw.get(section, "DefaultValue", fallback=None),
            pdo_mappable=raw.get(section, "PDOMapping", fallback="0").strip() == "1",
            stored=raw.get(section, "ParameterStore", fallback="0").strip() == "1",
            in_container=in_container,
            eds=self.file_name,
        )
        self._entries[(index, sub)] = entry
        self._by_name[name.lower()] = entry
        return entry

    def _identity(self) -> Identity | None:
        try:
            values = [
                int(self._entries[key].default_for(0))
                for key in ((0x1000, 0), (0x1018, 1), (0x1018, 2), (0x1018, 3))
            ]
        except (KeyError, TypeError, ValueError):
            return None
        return Identity(*values)

    # --- lookup -------------------------------------------------------------------

    def __iter__(self) -> Iterator[ObjectEntry]:
        return iter(sorted(self._entries.values(), key=lambda e: (e.index, e.sub)))

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, index: int, sub: int = 0) -> ObjectEntry | None:
        """The entry at index:sub, or ``None``."""
        return self._entries.get((index, sub))

    def resolve(self, obj: ObjectAddress) -> ObjectEntry:
        """Find an entry by name (case-insensitive) or index (see the module docstring).

        :raises SdoValidationError: no such object in this EDS (the message suggests
            close names), or a name of a whole ARRAY/RECORD was given.
        """
        if isinstance(obj, tuple):
            index, sub = obj
            return self._by_index(index, sub, f"0x{index:04X}:{sub}")
        if isinstance(obj, int):
            return self._by_index(obj, 0, f"0x{obj:04X}")
        text = obj.strip()
        m = _ADDRESS_RE.match(text)
        if m:
            index = int(m.group(1), 16)
            sub = int(m.group(2), 0) if m.group(2) else 0
            return self._by_index(index, sub, text)
        entry = self._by_name.get(text.lower())
        if entry is not None:
            return entry
        container = self._containers.get(text.lower())
        if container is not None:
            names = ", ".join(e.name for e in container[1] if e.sub != 0)
            raise SdoValidationError(
                f"{text!r} is the ARRAY/RECORD 0x{container[0]:04X} in {self.file_name}; "
                f"name one of its entries: {names}"
            )
        close = difflib.get_close_matches(text.lower(), list(self._by_name), n=3, cutoff=0.6)
        hint = (
            "; did you mean " + " or ".join(repr(self._by_name[c].name) for c in close) + "?"
            if close
            else ""
        )
        raise SdoValidationError(f"no object {text!r} in {self.file_name}{hint}")

    def _by_index(self, index: int, sub: int, text: str) -> ObjectEntry:
        entry = self._entries.get((index, sub))
        if entry is None:
            what = "sub-index" if index in self._object_names else "object"
            raise SdoValidationError(f"no {what} {text} in {self.file_name}")
        return entry

    # --- PDOs ---------------------------------------------------------------------

    def default_pdo_mapping(self, map_index: int) -> list[PdoMapEntry] | None:
        """The default entries of a PDO mapping object (``0x1600`` RPDO1, ``0x1A00``
        TPDO1, ...), in order; ``None`` when the EDS has no such PDO.

        Dummy entries (index 0x0001..0x0007, the data-type "objects") become padding.

        :raises ValueError: an entry names an object the EDS does not have.
        """
        count_entry = self._entries.get((map_index, 0))
        if count_entry is None:
            return None
        count = int(count_entry.default_for(0) or 0)
        mapping: list[PdoMapEntry] = []
        for sub in range(1, count + 1):
            raw_entry = self._entries.get((map_index, sub))
            if raw_entry is None:
                raise ValueError(f"{self.file_name}: 0x{map_index:04X}:{sub} missing")
            mapping.append(self.decode_map_entry(int(raw_entry.default_for(0) or 0)))
        return mapping

    def decode_map_entry(self, value: int) -> PdoMapEntry:
        """Turn one mapping value ``index << 16 | sub << 8 | bits`` into a
        :class:`PdoMapEntry`.

        :raises ValueError: the object does not exist, or the bit length does not match
            its data type.
        """
        index, sub, bits = value >> 16, (value >> 8) & 0xFF, value & 0xFF
        if 0x0001 <= index <= 0x0007:
            return PdoMapEntry(None, bits)
        entry = self._entries.get((index, sub))
        if entry is None:
            raise ValueError(
                f"{self.file_name}: PDO mapping 0x{value:08X} names 0x{index:04X}:{sub}, "
                "which does not exist"
            )
        if entry.data_type.bits != bits and entry.data_type is not DataType.BOOLEAN:
            raise ValueError(
                f"{self.file_name}: PDO mapping 0x{value:08X} maps {bits} bits of "
                f"{entry.describe()} ({entry.data_type.bits} bits)"
            )
        return PdoMapEntry(entry, bits)

    def default_int(self, index: int, sub: int, node_id: int) -> int | None:
        """The integer default of index:sub for a node (``$NODEID`` resolved), or
        ``None``."""
        entry = self._entries.get((index, sub))
        if entry is None:
            return None
        value = entry.default_for(node_id)
        return int(value) if value is not None else None

    # --- checks -------------------------------------------------------------------

    def check_read(self, entry: ObjectEntry) -> None:
        """Refuse to read a write-only object.

        :raises SdoValidationError: the EDS says the object cannot be read.
        """
        if not entry.readable:
            raise SdoValidationError(
                f"{entry.describe()} is write-only per {self.file_name}; read refused"
            )

    def check_write(self, entry: ObjectEntry, value: Any) -> tuple[Any, bytes]:
        """Convert ``value`` (Python value or string) and check it against the EDS.

        :return: the converted Python value and its encoded bytes.
        :raises SdoValidationError: the object is ``ro``/``const``, the value cannot be
            converted to the data type, does not fit it, or lies outside the EDS limits.
        """
        if not entry.writable:
            raise SdoValidationError(
                f"{entry.describe()} is read-only per {self.file_name}; write refused"
            )
        converted = to_python(entry, value)
        return converted, encode(entry, converted)


_cache: dict[Path, EdsDictionary] = {}
_cache_lock = threading.Lock()


def load_eds(path: str | Path) -> EdsDictionary:
    """The :class:`EdsDictionary` of a file, parsed once per process.

    :raises OSError: the file cannot be read.
    :raises configparser.Error: the file is not a valid INI file.
    :raises ValueError: an object has an unsupported data type or unparsable limits.
    """
    key = Path(path).resolve()
    with _cache_lock:
        found = _cache.get(key)
        if found is None:
            found = _cache[key] = EdsDictionary(key)
        return found


def parse_address(text: str) -> tuple[int, int] | None:
    """``0x2011:2`` -> (0x2011, 2); ``0x6041`` -> (0x6041, 0); ``None`` for a name."""
    m = _ADDRESS_RE.match(text.strip())
    if not m:
        return None
    return int(m.group(1), 16), int(m.group(2), 0) if m.group(2) else 0


# --- values -----------------------------------------------------------------------


def _refuse(entry: ObjectEntry, why: str, value: Any) -> SdoValidationError:
    return SdoValidationError(f"{entry.describe()} {why} per {entry.eds}; got {value!r}")


def to_python(entry: ObjectEntry, value: Any) -> Any:
    """Convert a user value (Python value or string) to the Python value of the entry's
    data type and check it fits the type and the EDS limits.

    :raises SdoValidationError: the value cannot be converted, does not fit the data
        type, or lies outside the EDS limits (the message quotes the EDS).
    """
    dt = entry.data_type
    if dt is DataType.BOOLEAN:
        if isinstance(value, str):
            low = value.strip().lower()
            if low in _TRUE:
                return True
            if low in _FALSE:
                return False
            raise _refuse(entry, "expects a boolean (true/false/1/0/on/off)", value)
        if isinstance(value, bool) or (isinstance(value, int) and value in (0, 1)):
            return bool(value)
        raise _refuse(entry, "expects a boolean (true/false/1/0/on/off)", value)
    if dt.is_integer:
        number = _to_int(entry, value)
        rng = dt.int_range()
        if rng is not None and not rng[0] <= number <= rng[1]:
            raise _refuse(entry, f"must fit {dt.name} ({rng[0]}..{rng[1]})", value)
        _check_limits(entry, number, value)
        return number
    if dt.is_float:
        real = _to_float(entry, value)
        if dt is DataType.REAL32 and math.isfinite(real) and abs(real) > _FLT_MAX:
            raise _refuse(entry, f"must fit REAL32 (|x| <= {_FLT_MAX:.7g})", value)
        if (entry.low is not None or entry.high is not None) and not math.isfinite(real):
            raise _refuse(entry, f"must be within {entry.limits_text()}", value)
        _check_limits(entry, real, value)
        if dt is DataType.REAL32 and math.isfinite(real):
            real = struct.unpack("<f", struct.pack("<f", real))[0]  # what the device stores
        return real
    if dt in (DataType.VISIBLE_STRING, DataType.UNICODE_STRING):
        if isinstance(value, (bytes, bytearray)):
            value = bytes(value).decode("ascii", errors="strict")
        if not isinstance(value, str):
            raise _refuse(entry, "expects a string", value)
        if dt is DataType.VISIBLE_STRING and not all(32 <= ord(c) < 127 for c in value):
            raise _refuse(entry, "expects printable ASCII (VISIBLE_STRING)", value)
        return value
    # OCTET_STRING, DOMAIN
    if isinstance(value, (bytes, bytearray, memoryview)):
        return bytes(value)
    if isinstance(value, str):
        hex_text = value.strip().removeprefix("0x").removeprefix("0X")
        hex_text = hex_text.replace(" ", "").replace(":", "")
        try:
            return bytes.fromhex(hex_text)
        except ValueError:
            raise _refuse(entry, "expects hex bytes (e.g. '01 02 ff')", value) from None
    raise _refuse(entry, "expects bytes", value)


def _to_int(entry: ObjectEntry, value: Any) -> int:
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, int):
        return value
    if isinstance(value, float):
        if value.is_integer():
            return int(value)
        raise _refuse(entry, "expects an integer", value)
    if isinstance(value, str):
        text = value.strip().replace("_", "")
        try:
            return int(text, 0)
        except ValueError:
            pass
        try:
            return int(text, 10)  # "010"
        except ValueError:
            raise _refuse(entry, "expects an integer (decimal or 0x hex)", value) from None
    raise _refuse(entry, "expects an integer", value)


def _to_float(entry: ObjectEntry, value: Any) -> float:
    if isinstance(value, bool):
        raise _refuse(entry, "expects a number", value)
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, str):
        text = value.strip()
        try:
            return float(text)
        except ValueError:
            pass
        try:
            return float(int(text, 0))
        except ValueError:
            raise _refuse(entry, "expects a number", value) from None
    raise _refuse(entry, "expects a number", value)


def _check_limits(entry: ObjectEntry, number: float, original: Any) -> None:
    low, high = entry.low, entry.high
    if (low is not None and number < low) or (high is not None and number > high):
        raise _refuse(entry, f"must be within {entry.limits_text()}", original)


def encode(entry: ObjectEntry, value: Any) -> bytes:
    """Encode a converted value (see :func:`to_python`) to its little-endian bytes.

    :raises SdoValidationError: the value does not fit the data type.
    """
    dt = entry.data_type
    fmt = dt.struct_format
    try:
        if fmt is not None:
            return struct.pack("<" + fmt, value)
        bits = dt.bits
        if bits is not None:
            return int(value).to_bytes(bits // 8, "little", signed=dt.is_signed)
    except (struct.error, OverflowError, TypeError) as exc:
        raise _refuse(entry, f"does not fit {dt.name} ({exc})", value) from None
    if dt is DataType.VISIBLE_STRING:
        return str(value).encode("ascii")
    if dt is DataType.UNICODE_STRING:
        return str(value).encode("utf-16-le")
    return bytes(value)


def decode(entry: ObjectEntry, data: bytes) -> Any:
    """Decode the bytes an SDO upload returned to the entry's Python value.

    A fixed-size value is truncated to its size when the device sent more (some devices
    send 4 bytes for any expedited upload); VISIBLE_STRING stops at the first NUL.

    :raises SdoValidationError: fewer bytes than the data type needs.
    """
    dt = entry.data_type
    bits = dt.bits
    if bits is not None:
        size = bits // 8
        if len(data) < size:
            raise SdoValidationError(
                f"{entry.describe()}: the device sent {len(data)} byte(s), "
                f"{dt.name} needs {size} per {entry.eds}"
            )
        data = data[:size]
        fmt = dt.struct_format
        if fmt is not None:
            return struct.unpack("<" + fmt, data)[0]
        return int.from_bytes(data, "little", signed=dt.is_signed)
    if dt is DataType.VISIBLE_STRING:
        return data.split(b"\x00", 1)[0].decode("ascii", errors="replace")
    if dt is DataType.UNICODE_STRING:
        return data.decode("utf-16-le", errors="replace")
    return bytes(data)
