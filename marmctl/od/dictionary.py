"""The objects of an EDS or DCF file, addressed by name or index, typed and checked.

Theory of operation
-------------------
:class:`EdsDictionary` reads one CiA 306 file with canopen's ``import_od`` (on the text
:func:`marmctl.od.ini.read_ini` decoded: BOM, Latin-1 and duplicate keys do not stop it)
and then adds, in a post-pass over the INI sections, what canopen drops or gets wrong:

* ``LowLimit``/``HighLimit`` of every numeric type (canopen drops REAL limits, limits in
  hex for REAL32 and limits with ``$NODEID``): kept as text and resolved per node
  (:meth:`ObjectEntry.limits_for`);
* the sub-objects of a ``CompactSubObj`` array (canopen creates sub 0 and sub 1 only):
  sub 1..N named from ``[xxxxName]`` (else ``name_n`` as canopen names them on demand),
  defaults from ``[xxxxValue]``, sub 0 ``ro`` with default N;
* a data type canopen keeps but CiA 301 does not define (``0x0040``): DOMAIN, with a
  warning, as canopen does for codes above 0x1B;
* the manufacturer key ``ParameterStore=1`` (stored by 0x1010:1) and the DCF
  ``ParameterValue`` text.

The dictionary is per file, not per node: ``$NODEID`` arithmetic (in either order:
``$NODEID+0x180``, ``0x180+$NODEID``) of defaults and limits is resolved on demand.

Addressing (:meth:`EdsDictionary.resolve`), case-insensitive:

* a plain object by name: ``Statusword``, ``control_mode``;
* a sub-object as ``parent.sub``: ``Identity object.Vendor-ID``;
* by index: ``0x6041`` (sub 0), ``0x2011:2`` or ``0x1A00:0x11``; or an ``int`` index /
  an ``(index, sub)`` tuple.

A name that several entries carry (CANopenNode names every RPDO parameter alike) is
refused with the candidates listed, never resolved to one of them silently.
"""

from __future__ import annotations

import dataclasses
import difflib
import io
import logging
import re
import threading
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from marmctl.errors import EdsError, SdoValidationError
from marmctl.od.ini import IniFile, read_ini
from marmctl.od.tables import RAW_TYPES, DataType
from marmctl.od.values import has_node_id, limits_text, parse_eds_value

__all__ = [
    "EdsDictionary",
    "Identity",
    "ObjectAddress",
    "ObjectEntry",
    "PdoMapEntry",
    "load_eds",
    "parse_address",
]

LOG = logging.getLogger("marmctl.od")

_READABLE = frozenset({"ro", "rw", "rwr", "rww", "const"})
_WRITABLE = frozenset({"rw", "wo", "rwr", "rww"})
_ADDRESS_RE = re.compile(r"^0x([0-9a-f]{1,4})(?:\s*[:.]\s*(0x[0-9a-f]{1,2}|[0-9]{1,3}))?$",
                         re.IGNORECASE)

#: An object address as the public API takes it: a name or ``0xINDEX[:SUB]`` string, an
#: index, or an (index, sub) tuple.
ObjectAddress = str | int | tuple[int, int]


@dataclass(frozen=True)
class Identity:
    """The identity of a device class: 0x1000 and 0x1018:1..3."""

    device_type: int
    vendor_id: int
    product_code: int
    revision: int


@dataclass(frozen=True)
class ObjectEntry:
    """One readable/writable entry of an EDS (a VAR object or a sub-object)."""

    index: int
    sub: int
    name: str  #: addressing name: ``Statusword`` or ``calibration.torque_sensor_gain``
    data_type: DataType
    access: str  #: ro, wo, rw, rwr, rww or const
    low: int | float | None  #: EDS LowLimit (``None`` also when it needs a node id)
    high: int | float | None  #: EDS HighLimit (as ``low``)
    default_text: str | None  #: the raw DefaultValue (may contain ``$NODEID``)
    pdo_mappable: bool
    stored: bool  #: ParameterStore=1 (persisted by 0x1010:1)
    in_container: bool  #: part of an ARRAY/RECORD: the address shows the sub-index
    eds: str  #: the EDS file name, for messages
    low_text: str | None = None  #: the raw LowLimit
    high_text: str | None = None  #: the raw HighLimit
    value_text: str | None = None  #: the raw ParameterValue (a DCF's configured value)
    in_eds: bool = True  #: False for an object addressed with a type the EDS lacks

    @property
    def name_or_address(self) -> str:
        """The name, or the address of an object outside the EDS."""
        return self.name if self.in_eds else self.address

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

    def limits_for(self, node_id: int | None) -> tuple[Any, Any]:
        """(low, high) for a node (``$NODEID`` limits resolved; ``None`` where absent or
        where the limit needs a node id and none is given)."""
        out: list[Any] = []
        for resolved, text in ((self.low, self.low_text), (self.high, self.high_text)):
            if resolved is None and text and node_id is not None:
                try:
                    resolved = parse_eds_value(self.data_type, text, node_id)
                except ValueError:
                    resolved = None
            out.append(resolved)
        return out[0], out[1]

    def limits_text(self, node_id: int | None = None) -> str:
        """``0.5..2.0``, ``>= 1``, ``<= 3`` or ``""`` without EDS limits."""
        low, high = self.limits_for(node_id)
        if low is None and high is None and node_id is None:
            low = self.low_text if has_node_id(self.low_text) else None
            high = self.high_text if has_node_id(self.high_text) else None
        return limits_text(low, high)

    def default_for(self, node_id: int) -> Any:
        """The EDS default converted to its Python value for one node (``$NODEID``
        resolved); ``None`` when the EDS has none or it does not parse."""
        return self.parse_text(self.default_text, node_id)

    def value_for(self, node_id: int | None) -> Any:
        """The DCF ``ParameterValue`` for one node; ``None`` without one (or when it does
        not parse, or needs a node id and none is given)."""
        return self.parse_text(self.value_text, node_id)

    def parse_text(self, text: str | None, node_id: int | None) -> Any:
        """An EDS value text of this entry as its Python value; ``None`` when there is
        none, it does not parse, or it needs a node id and none is given."""
        if text is None:
            return None
        if not text.strip() and self.data_type.bits is not None:
            return None  # an empty number: no value (an empty string/domain is a value)
        try:
            return parse_eds_value(self.data_type, text, node_id)
        except ValueError:
            return None


@dataclass(frozen=True)
class PdoMapEntry:
    """One entry of a PDO mapping: an object (``None`` for a dummy/padding entry)."""

    entry: ObjectEntry | None
    bits: int


@dataclass
class _Raw:
    """The section keys of one entry, as the post-pass needs them."""

    section: str | None
    keys: dict[str, str] = field(default_factory=dict)

    def get(self, key: str) -> str | None:
        value = self.keys.get(key)
        return value.strip() if value is not None else None


def _flag(text: str | None) -> bool:
    """``1``, ``0x1``, ``0x01`` -> True (CiA 306 writes PDOMapping both ways)."""
    if text is None or not text.strip():
        return False
    try:
        return int(text.strip(), 0) != 0
    except ValueError:
        return text.strip().lower() in ("true", "yes")


class EdsDictionary:
    """The objects of one EDS or DCF file, addressable by name or index.

    Use :func:`load_eds` to share one instance per file. :attr:`warnings` lists what was
    read in a way the file did not say exactly (encoding, duplicates, unknown types).

    :raises OSError: the file cannot be read.
    :raises EdsError: the file is not INI, or canopen's reader cannot make sense of an
        object (the message names the file and, where known, the section).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.file_name = self.path.name
        ini = read_ini(self.path)
        self.ini = ini
        self.warnings: list[str] = list(ini.warnings)
        self._entries: dict[tuple[int, int], ObjectEntry] = {}
        self._by_name: dict[str, list[ObjectEntry]] = {}
        self._containers: dict[str, list[tuple[int, list[ObjectEntry]]]] = {}
        self._object_names: dict[int, str] = {}
        self._read(ini)
        self.identity = self._identity()

    # --- reading ------------------------------------------------------------------

    def _import(self, ini: IniFile) -> Any:
        from canopen import objectdictionary as cod

        text = io.StringIO(ini.canonical_text())
        text.name = "canonical.dcf" if self.path.suffix.lower() == ".dcf" else "canonical.eds"
        # canopen logs a warning for each unknown data type: the post-pass reports them
        od_logger = logging.getLogger("canopen.objectdictionary.eds")
        level = od_logger.level
        od_logger.setLevel(logging.ERROR)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)  # canopen's logger.warn
                return cod.import_od(text, node_id=None)
        except Exception as exc:  # canopen raises many kinds of errors on a bad file
            raise EdsError(f"{self.file_name}: cannot be read as CiA 306: "
                           f"{type(exc).__name__}: {exc}") from None
        finally:
            od_logger.setLevel(level)

    def _raw(self, ini: IniFile, index: int, sub: int | None) -> _Raw:
        section = ini.section_of(index, sub)
        if section is None:
            return _Raw(None)
        return _Raw(section, dict(ini.parser.items(section)))

    def _read(self, ini: IniFile) -> None:
        from canopen import objectdictionary as cod

        od = self._import(ini)
        has_store_key = any(ini.parser.has_option(s, "ParameterStore")
                            for s in ini.parser.sections())
        for obj in od.values():
            index = int(obj.index)
            if index < 0x1000 and ini.section_of(index, None) is None:
                continue  # a DummyUsage data-type "object", not in the file
            name = str(obj.name)
            self._object_names[index] = name
            if isinstance(obj, cod.ODVariable):
                self._add(obj, index, 0, name, self._raw(ini, index, None), False,
                          has_store_key)
                continue
            members: list[ObjectEntry] = []
            compact = self._raw(ini, index, None).get("CompactSubObj")
            if compact and isinstance(obj, cod.ODArray):
                members = self._compact(ini, obj, index, name, compact, has_store_key)
            else:
                for var in obj.values():
                    sub = int(var.subindex)
                    members.append(self._add(var, index, sub, f"{name}.{var.name}",
                                             self._raw(ini, index, sub), True,
                                             has_store_key))
            self._containers.setdefault(name.lower(), []).append((index, members))

    def _compact(self, ini: IniFile, obj: Any, index: int, name: str, compact: str,
                 has_store_key: bool) -> list[ObjectEntry]:
        try:
            count = int(compact, 0)
        except ValueError:
            self.warnings.append(f"{self.file_name}: [{ini.section_of(index, None)}] "
                                 f"CompactSubObj={compact!r} is not a number: sub 1 only")
            count = 1
        section = self._raw(ini, index, None)
        names = self._raw_section(ini, f"{index:04X}Name")
        values = self._raw_section(ini, f"{index:04X}Value")
        members: list[ObjectEntry] = []
        sub0 = obj.subindices.get(0)
        members.append(self._add(sub0, index, 0, f"{name}.{sub0.name}", _Raw(None), True,
                                 has_store_key, access="ro", default_text=str(count)))
        for sub in range(1, count + 1):
            var = obj[sub]
            leaf = names.get(str(sub)) or str(var.name)
            raw = _Raw(section.section, dict(section.keys))
            value = values.get(str(sub))
            if value is not None:  # [xxxxValue]: a DCF's configured values (CiA 306)
                raw.keys["ParameterValue"] = value
            members.append(self._add(var, index, sub, f"{name}.{leaf.strip()}", raw, True,
                                     has_store_key))
        return members

    @staticmethod
    def _raw_section(ini: IniFile, wanted: str) -> dict[str, str]:
        for section in ini.parser.sections():
            if section.lower() == wanted.lower():
                return {k: v.strip() for k, v in ini.parser.items(section)}
        return {}

    def _add(self, var: Any, index: int, sub: int, name: str, raw: _Raw,
             in_container: bool, has_store_key: bool, access: str | None = None,
             default_text: str | None = None) -> ObjectEntry:
        code = int(var.data_type or 0)
        where = f"[{raw.section}]" if raw.section else f"0x{index:04X}:{sub}"
        try:
            data_type = DataType(code)
        except ValueError:
            self.warnings.append(f"{self.file_name} {where}: unknown DataType 0x{code:04X}: "
                                 "read as DOMAIN (bytes)")
            data_type = DataType.DOMAIN
        if data_type is DataType.DOMAIN and raw.get("DataType"):
            declared = raw.get("DataType") or ""
            try:
                if int(declared, 0) not in (int(DataType.DOMAIN), code):
                    self.warnings.append(f"{self.file_name} {where}: unknown DataType "
                                         f"{declared}: read as DOMAIN (bytes)")
            except ValueError:
                pass
        limits: list[Any] = []
        texts: list[str | None] = []
        for key in ("LowLimit", "HighLimit"):
            text = raw.get(key) or None
            texts.append(text)
            value = None
            if text and not has_node_id(text):
                try:
                    value = parse_eds_value(data_type, text, None)
                except ValueError:
                    self.warnings.append(f"{self.file_name} {where}: {key}={text!r} is not "
                                         f"a {data_type.name} value: ignored")
                    texts[-1] = None
            limits.append(value)
        if default_text is None:
            default_text = raw.keys.get("DefaultValue")
            if default_text is None and getattr(var, "default_raw", None) is not None:
                default_text = str(var.default_raw)
        stored_text = raw.get("ParameterStore")
        entry = ObjectEntry(
            index=index,
            sub=sub,
            name=name,
            data_type=data_type,
            access=access or (raw.get("AccessType") or str(var.access_type or "rw")).lower(),
            low=limits[0],
            high=limits[1],
            default_text=default_text,
            pdo_mappable=_flag(raw.get("PDOMapping")) if raw.section else bool(
                var.pdo_mappable),
            stored=_flag(stored_text) if has_store_key else False,
            in_container=in_container,
            eds=self.file_name,
            low_text=texts[0],
            high_text=texts[1],
            value_text=raw.keys.get("ParameterValue"),
        )
        self._entries[(index, sub)] = entry
        self._by_name.setdefault(name.lower(), []).append(entry)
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

    def object_name(self, index: int) -> str | None:
        """The ParameterName of an object (a VAR, ARRAY or RECORD), or ``None``."""
        return self._object_names.get(index)

    def resolve(self, obj: ObjectAddress) -> ObjectEntry:
        """Find an entry by name (case-insensitive) or index (see the module docstring).

        :raises SdoValidationError: no such object in this EDS (the message suggests
            close names), a name several entries carry (the message lists them), or a
            name of a whole ARRAY/RECORD was given.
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
        found = self._by_name.get(text.lower())
        if found is not None and len(found) == 1:
            return found[0]
        if found:
            raise SdoValidationError(
                f"{text!r} names {len(found)} entries in {self.file_name}: did you mean "
                + " or ".join(e.address for e in found) + "?")
        containers = self._containers.get(text.lower())
        if containers:
            index, members = containers[0]
            names = ", ".join(e.name for e in members if e.sub != 0)
            raise SdoValidationError(
                f"{text!r} is the ARRAY/RECORD 0x{index:04X} in {self.file_name}; "
                f"name one of its entries: {names}"
            )
        close = difflib.get_close_matches(text.lower(), list(self._by_name), n=3, cutoff=0.6)
        hint = (
            "; did you mean " + " or ".join(repr(self._by_name[c][0].name) for c in close) + "?"
            if close
            else ""
        )
        raise SdoValidationError(f"no object {text!r} in {self.file_name}{hint}")

    def resolve_typed(self, obj: ObjectAddress, type_name: str | None) -> ObjectEntry:
        """:meth:`resolve`, or with ``type_name`` (a key of :data:`RAW_TYPES`) an object
        by index that the EDS may lack: raw SDO access to what the EDS forgot. An entry
        outside the EDS is ``rw`` without limits (the device decides); for an entry the
        EDS has, the type must agree with it (``hex`` reads any entry as its bytes).

        :raises SdoValidationError: an unknown type name, a name (not an index) that the
            EDS lacks, or a type that contradicts the EDS.
        """
        if not type_name:
            return self.resolve(obj)
        data_type = RAW_TYPES.get(type_name)
        if data_type is None:
            raise SdoValidationError(f"unknown SDO type {type_name!r} (one of: "
                                     f"{', '.join(RAW_TYPES)})")
        if isinstance(obj, tuple):
            key: tuple[int, int] | None = obj
        elif isinstance(obj, int):
            key = (obj, 0)
        else:
            key = parse_address(obj)
        if key is None:
            named = self.resolve(obj)
            key = (named.index, named.sub)
        entry = self._entries.get(key)
        if entry is None:
            index, sub = key
            return ObjectEntry(index, sub, f"0x{index:04X}:{sub}", data_type, "rw", None, None,
                               None, False, False, True, self.file_name, in_eds=False)
        if data_type is DataType.OCTET_STRING and entry.data_type is not data_type:
            return dataclasses.replace(entry, data_type=data_type, low=None, high=None,
                                       low_text=None, high_text=None)
        if entry.data_type is not data_type:
            raise SdoValidationError(
                f"{entry.describe()} per {self.file_name}: --type {type_name} "
                f"({data_type.name}) contradicts it; drop --type or give the EDS type")
        return entry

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

    def check_write(self, entry: ObjectEntry, value: Any, node_id: int | None = None
                    ) -> tuple[Any, bytes]:
        """Convert ``value`` (Python value or string) and check it against the EDS.

        :return: the converted Python value and its encoded bytes.
        :raises SdoValidationError: the object is ``ro``/``const``, the value cannot be
            converted to the data type, does not fit it, or lies outside the EDS limits.
        """
        from marmctl.od.values import encode, to_python

        if not entry.writable:
            raise SdoValidationError(
                f"{entry.describe()} is read-only per {self.file_name}; write refused"
            )
        converted = to_python(entry, value, node_id)
        return converted, encode(entry, converted)


_cache: dict[Path, EdsDictionary] = {}
_cache_lock = threading.Lock()


def load_eds(path: str | Path) -> EdsDictionary:
    """The :class:`EdsDictionary` of a file, parsed once per process.

    :raises OSError: the file cannot be read.
    :raises EdsError: the file cannot be read as CiA 306 (see :class:`EdsDictionary`).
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
