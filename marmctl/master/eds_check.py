"""Static validation of CiA 306 EDS files.

The four EDS files in ``eds/`` are the contract between the master and the slaves
(see ``docs/object-dictionary.md``). :func:`validate_eds` checks one file for the
mistakes that canopen's importer lets through silently (it drops an unparsable
``DefaultValue`` without a word, only logs an oversized PDO map, and never compares
``SubNumber`` or the object lists with the sections) and returns human-readable
problems; an empty list means the file is fine. The master runs it on the EDS it
is about to use, the test suite runs it on every file in ``eds/``.

The raw file is parsed with the same :class:`configparser.RawConfigParser` settings as
``canopen.objectdictionary.import_od`` (``;`` starts a comment, keys keep their case).

Stored parameters are marked with the manufacturer key ``ParameterStore=1`` (and
``StorageLocation=PERSIST_APP``, which canopen exposes as ``ODVariable.storage_location``);
:func:`stored_parameters` lists them.
"""

from __future__ import annotations

import configparser
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "DATA_TYPE_BITS",
    "MAX_PDO_BYTES",
    "Identity",
    "parse_eds",
    "read_identity",
    "resolve_value",
    "stored_parameters",
    "validate_eds",
]

#: Data type code -> size in bits, for the basic types a PDO can map.
DATA_TYPE_BITS: dict[int, int] = {
    0x0001: 1,  # BOOLEAN
    0x0002: 8,  # INTEGER8
    0x0003: 16,  # INTEGER16
    0x0004: 32,  # INTEGER32
    0x0005: 8,  # UNSIGNED8
    0x0006: 16,  # UNSIGNED16
    0x0007: 32,  # UNSIGNED32
    0x0008: 32,  # REAL32
    0x0011: 64,  # REAL64
    0x0015: 64,  # INTEGER64
    0x001B: 64,  # UNSIGNED64
}
_STRING_TYPES = {0x0009, 0x000A, 0x000B, 0x000F}  # VISIBLE/OCTET/UNICODE_STRING, DOMAIN
_SIGNED_TYPES = {0x0002, 0x0003, 0x0004, 0x0015}
_FLOAT_TYPES = {0x0008, 0x0011}
_ACCESS_TYPES = {"ro", "wo", "rw", "rwr", "rww", "const"}
_MANDATORY = (0x1000, 0x1001, 0x1018)

#: Largest PDO payload (a CAN FD frame).
MAX_PDO_BYTES = 64

_VAR, _ARRAY, _RECORD, _DOMAIN = 0x7, 0x8, 0x9, 0x2
_INDEX_RE = re.compile(r"^[0-9A-Fa-f]{4}$")
_SUB_RE = re.compile(r"^([0-9A-Fa-f]{4})[Ss]ub([0-9A-Fa-f]+)$")
_NODEID_RE = re.compile(r"\+?\$NODEID\+?")

# problem(section or None, text): the callback the checks report through
_Problem = Callable[[str | None, str], None]


@dataclass(frozen=True)
class Identity:
    """The identity of a device class: 0x1000 and 0x1018:1..3."""

    device_type: int
    vendor_id: int
    product_code: int
    revision: int


def parse_eds(path: Path | str) -> configparser.RawConfigParser:
    """Parse an EDS file exactly as canopen's importer does.

    :raises OSError: the file cannot be read.
    :raises configparser.Error: the file is not a valid INI file (e.g. a duplicate
        section or key).
    """
    eds = configparser.RawConfigParser(inline_comment_prefixes=(";",))
    eds.optionxform = str  # type: ignore[assignment,method-assign]
    with open(path, encoding="utf-8") as fp:
        eds.read_file(fp)
    return eds


def resolve_value(text: str, node_id: int | None = None) -> int:
    """Convert an integer EDS value (``0x80``, ``-1``, ``$NODEID+0x180``) to an int.

    :raises ValueError: the text is not an integer, or it uses ``$NODEID`` and no
        node id was given.
    """
    text = text.replace(" ", "").upper()
    if "$NODEID" in text:
        if node_id is None:
            raise ValueError(f"{text!r} needs a node id")
        return int(_NODEID_RE.sub("", text), 0) + node_id
    return int(text, 0)


def _section_name(index: int, sub: int | None) -> str:
    return f"{index:04X}" if sub is None else f"{index:04X}sub{sub:X}"


def _find_section(eds: configparser.RawConfigParser, index: int, sub: int) -> str | None:
    """The section that holds index:sub (a VAR object holds sub 0), or None."""
    obj = next((s for s in eds.sections() if _INDEX_RE.match(s) and int(s, 16) == index), None)
    if obj is None:
        return None
    if _object_type(eds, obj) in (_VAR, _DOMAIN):
        return obj if sub == 0 else None
    for section in eds.sections():
        m = _SUB_RE.match(section)
        if m and int(m.group(1), 16) == index and int(m.group(2), 16) == sub:
            return section
    return None


def _object_type(eds: configparser.RawConfigParser, section: str) -> int:
    return int(eds.get(section, "ObjectType", fallback="0x7"), 0)


def _numeric(data_type: int, text: str, node_id: int | None = 1) -> float | int:
    if data_type in _FLOAT_TYPES:
        return float(text)
    value = resolve_value(text, node_id)
    bits = DATA_TYPE_BITS.get(data_type)
    if data_type in _SIGNED_TYPES and bits and value >= 1 << (bits - 1) and "-" not in text:
        value -= 1 << bits  # two's complement written in hex, as canopen reads it
    return value


def _type_range(data_type: int) -> tuple[int, int] | None:
    bits = DATA_TYPE_BITS.get(data_type)
    if bits is None or data_type in _FLOAT_TYPES:
        return None
    if data_type in _SIGNED_TYPES:
        return -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    return 0, (1 << bits) - 1


def read_identity(path: Path | str) -> Identity:
    """Read the default device type, vendor id, product code and revision of an EDS.

    :raises KeyError: one of the identity objects is missing.
    :raises ValueError: one of them is not an integer.
    """
    eds = parse_eds(path)

    def value(section: str) -> int:
        if not eds.has_section(section):
            raise KeyError(f"{Path(path).name}: no section [{section}]")
        return resolve_value(eds.get(section, "DefaultValue"))

    return Identity(value("1000"), value("1018sub1"), value("1018sub2"), value("1018sub3"))


def stored_parameters(path: Path | str) -> list[tuple[int, int]]:
    """The (index, subindex) pairs marked ``ParameterStore=1``, in file order."""
    eds = parse_eds(path)
    found: list[tuple[int, int]] = []
    for section in eds.sections():
        if eds.get(section, "ParameterStore", fallback="0").strip() != "1":
            continue
        if _INDEX_RE.match(section):
            found.append((int(section, 16), 0))
        elif m := _SUB_RE.match(section):
            found.append((int(m.group(1), 16), int(m.group(2), 16)))
    return found


def validate_eds(path: Path | str, expected: Identity | None = None) -> list[str]:
    """Check one EDS file; return human-readable problems (empty when fine).

    Checks: canopen can import it and keeps every default; ``SubNumber`` equals the
    number of sub sections; every sub 0 is UNSIGNED8; data types, access types and
    ``PDOMapping`` are valid; defaults fit their data type and lie within
    ``LowLimit``/``HighLimit``; every default PDO mapping entry names an existing
    PDO-mappable object with the right bit length and the right direction, and each
    PDO fits a CAN FD frame (64 bytes); COB-IDs resolve with ``$NODEID`` to 11-bit
    identifiers; ``[DeviceInfo]`` agrees with 0x1018 and the PDO count; the
    ``[Mandatory/Optional/ManufacturerObjects]`` lists equal the object sections;
    ``ParameterStore`` marks only writable entries; and, when ``expected`` is given,
    the identity objects match it.
    """
    path = Path(path)
    name = path.name
    problems: list[str] = []

    def problem(section: str | None, text: str) -> None:
        problems.append(f"{name} [{section}]: {text}" if section else f"{name}: {text}")

    try:
        eds = parse_eds(path)
    except (OSError, configparser.Error, UnicodeDecodeError) as exc:
        return [f"{name}: cannot parse: {exc}"]

    try:
        import canopen  # local import: the checks below do not need it

        od = canopen.objectdictionary.import_od(str(path), node_id=11)
    except Exception as exc:  # canopen raises many kinds of errors on a bad file
        problem(None, f"canopen.objectdictionary.import_od fails: {exc!r}")
        od = None

    objects = sorted(int(s, 16) for s in eds.sections() if _INDEX_RE.match(s))
    subs: dict[int, list[int]] = {}
    for section in eds.sections():
        if m := _SUB_RE.match(section):
            index, sub = int(m.group(1), 16), int(m.group(2), 16)
            if index not in objects:
                problem(section, "sub-object without an object section")
            subs.setdefault(index, []).append(sub)

    # --- objects and sub-objects -------------------------------------------------
    for index in objects:
        section = _section_name(index, None)
        if not eds.has_option(section, "ParameterName"):
            problem(section, "no ParameterName")
        try:
            otype = _object_type(eds, section)
        except ValueError:
            problem(section, "ObjectType is not a number")
            continue
        if otype in (_VAR, _DOMAIN):
            if index in subs:
                problem(section, "a VAR object has sub sections")
            _check_var(eds, section, problem)
        elif otype in (_ARRAY, _RECORD):
            present = sorted(subs.get(index, []))
            try:
                sub_number = int(eds.get(section, "SubNumber"), 0)
            except (configparser.NoOptionError, ValueError):
                problem(section, "ARRAY/RECORD without a numeric SubNumber")
                sub_number = -1
            if sub_number >= 0 and sub_number != len(present):
                problem(section, f"SubNumber={sub_number} but {len(present)} sub sections")
            if 0 not in present:
                problem(section, "no sub 0")
            for sub in present:
                _check_var(eds, _section_name(index, sub), problem)
            sub0 = _section_name(index, 0)
            if 0 in present:
                if eds.get(sub0, "DataType", fallback="").strip().upper() not in (
                    "0X0005",
                    "0X05",
                    "0X5",
                ):
                    problem(sub0, "sub 0 is not UNSIGNED8 (0x0005)")
                if otype == _RECORD and present:
                    try:
                        highest = resolve_value(eds.get(sub0, "DefaultValue"))
                    except (configparser.NoOptionError, ValueError):
                        problem(sub0, "no numeric DefaultValue")
                    else:
                        if highest != max(present):
                            problem(sub0, f"highest sub-index {highest} but the last sub "
                                          f"section is {max(present)}")
        else:
            problem(section, f"unsupported ObjectType 0x{otype:X}")

    # --- canopen kept every default ------------------------------------------------
    if od is not None:
        for section in eds.sections():
            if not eds.has_option(section, "DefaultValue") or not (
                _INDEX_RE.match(section) or _SUB_RE.match(section)
            ):
                continue
            m = _SUB_RE.match(section)
            index = int(m.group(1), 16) if m else int(section, 16)
            sub = int(m.group(2), 16) if m else 0
            try:
                entry: Any = od[index]
                if m is not None:
                    entry = entry[sub]
            except (KeyError, TypeError):
                problem(section, "missing from canopen's object dictionary")
                continue
            if getattr(entry, "default", None) is None:
                problem(section, "canopen could not read the DefaultValue")

    # --- object lists -------------------------------------------------------------
    listed: dict[int, str] = {}
    for title in ("MandatoryObjects", "OptionalObjects", "ManufacturerObjects"):
        if not eds.has_section(title):
            problem(title, "section missing")
            continue
        try:
            count = int(eds.get(title, "SupportedObjects"), 0)
        except (configparser.NoOptionError, ValueError):
            problem(title, "no numeric SupportedObjects")
            continue
        keys = [k for k in eds.options(title) if k != "SupportedObjects"]
        if sorted(keys, key=lambda k: int(k) if k.isdigit() else -1) != [
            str(i) for i in range(1, count + 1)
        ]:
            problem(title, f"SupportedObjects={count} but entries are {keys}")
        for key in keys:
            try:
                index = int(eds.get(title, key), 0)
            except ValueError:
                problem(title, f"{key}={eds.get(title, key)} is not an index")
                continue
            if index in listed:
                problem(title, f"0x{index:04X} also listed in [{listed[index]}]")
            listed[index] = title
            if index in _MANDATORY:
                want = "MandatoryObjects"
            elif 0x2000 <= index <= 0x5FFF:
                want = "ManufacturerObjects"
            else:
                want = "OptionalObjects"
            if title != want:
                problem(title, f"0x{index:04X} belongs in [{want}]")
    for index in sorted(set(listed) - set(objects)):
        problem(listed[index], f"0x{index:04X} listed but has no section")
    for index in sorted(set(objects) - set(listed)):
        problem(_section_name(index, None), "object not listed in any object list")
    for index in _MANDATORY:
        if index not in objects:
            problem(None, f"mandatory object 0x{index:04X} missing")

    # --- PDOs -------------------------------------------------------------------------
    for base, kind in ((0x1600, "RPDO"), (0x1A00, "TPDO")):
        for index in (i for i in objects if base <= i < base + 0x200):
            _check_pdo_map(eds, index, kind, problem)
        comm = base - 0x200
        for index in (i for i in objects if comm <= i < comm + 0x200):
            if base + (index - comm) not in objects:
                problem(_section_name(index, None), f"{kind} without a mapping object")

    # --- COB-IDs ------------------------------------------------------------------------
    cob_ids: list[tuple[int, int, int | None]] = [(0x1005, 0, None), (0x1014, 0, 0x80)]
    for n in range(4):
        cob_ids += [(0x1400 + n, 1, 0x200 + 0x100 * n), (0x1800 + n, 1, 0x180 + 0x100 * n)]
    for index, sub, predefined in cob_ids:
        cob_section = _find_section(eds, index, sub)
        if cob_section is None:
            continue
        section = cob_section
        text = eds.get(section, "DefaultValue", fallback="")
        for node_id in (1, 127):
            try:
                cob_id = resolve_value(text, node_id) & 0x1FFFFFFF
            except ValueError:
                problem(section, f"COB-ID {text!r} does not resolve with $NODEID")
                break
            if cob_id > 0x7FF:
                problem(section, f"COB-ID {text!r} is not an 11-bit identifier")
                break
            if predefined is not None and cob_id != predefined + node_id:
                problem(section, f"COB-ID {text!r} is not $NODEID+0x{predefined:X}")
                break

    # --- DeviceInfo and identity ---------------------------------------------------------
    if not eds.has_section("DeviceInfo"):
        problem("DeviceInfo", "section missing")
    else:
        for key, want_sec in (
            ("VendorNumber", "1018sub1"),
            ("ProductNumber", "1018sub2"),
            ("RevisionNumber", "1018sub3"),
        ):
            try:
                have = resolve_value(eds.get("DeviceInfo", key))
                in_od = resolve_value(eds.get(want_sec, "DefaultValue"))
            except (configparser.Error, ValueError) as exc:
                problem("DeviceInfo", f"{key}: {exc}")
                continue
            if have != in_od:
                problem("DeviceInfo", f"{key}=0x{have:X} but [{want_sec}] is 0x{in_od:X}")
        for key, base in (("NrOfRXPDO", 0x1400), ("NrOfTXPDO", 0x1800)):
            count = sum(1 for i in objects if base <= i < base + 0x200)
            try:
                declared = int(eds.get("DeviceInfo", key), 0)
            except (configparser.NoOptionError, ValueError):
                problem("DeviceInfo", f"no numeric {key}")
                continue
            if declared != count:
                problem("DeviceInfo", f"{key}={declared} but {count} PDO objects")
    if expected is not None:
        try:
            have_identity = read_identity(path)
        except (KeyError, ValueError, configparser.Error) as exc:
            problem(None, f"identity: {exc}")
        else:
            if have_identity != expected:
                problem(None, f"identity {_fmt_identity(have_identity)} but expected "
                              f"{_fmt_identity(expected)}")
    return problems


def _fmt_identity(identity: Identity) -> str:
    return (f"(device type 0x{identity.device_type:08X}, vendor 0x{identity.vendor_id:08X}, "
            f"product 0x{identity.product_code:08X}, revision 0x{identity.revision:08X})")


def _check_var(eds: configparser.RawConfigParser, section: str, problem: _Problem) -> None:
    """Check one VAR section (a VAR object or a sub-object)."""
    for key in ("ParameterName", "DataType", "AccessType"):
        if not eds.has_option(section, key):
            problem(section, f"no {key}")
    try:
        data_type = int(eds.get(section, "DataType", fallback="0"), 0)
    except ValueError:
        problem(section, "DataType is not a number")
        return
    if data_type not in DATA_TYPE_BITS and data_type not in _STRING_TYPES:
        problem(section, f"unsupported DataType 0x{data_type:04X}")
        return
    access = eds.get(section, "AccessType", fallback="").strip().lower()
    if access and access not in _ACCESS_TYPES:
        problem(section, f"unknown AccessType {access!r}")
    pdo = eds.get(section, "PDOMapping", fallback="0").strip()
    if pdo not in ("0", "1"):
        problem(section, f"PDOMapping={pdo} is not 0 or 1")
    stored = eds.get(section, "ParameterStore", fallback=None)
    if stored is not None:
        if stored.strip() not in ("0", "1"):
            problem(section, f"ParameterStore={stored} is not 0 or 1")
        elif stored.strip() == "1" and access not in ("rw", "wo", "rww", "rwr"):
            problem(section, f"ParameterStore=1 on a non-writable ({access}) entry")
    if (stored or "0").strip() == "1" and (
        eds.get(section, "StorageLocation", fallback="") != "PERSIST_APP"
    ):
        problem(section, "ParameterStore=1 without StorageLocation=PERSIST_APP")
    if eds.get(section, "StorageLocation", fallback="") == "PERSIST_APP" and (
        (stored or "0").strip() != "1"
    ):
        problem(section, "StorageLocation=PERSIST_APP without ParameterStore=1")
    if data_type in _STRING_TYPES:
        if data_type == 0x000A:
            try:
                bytes.fromhex(eds.get(section, "DefaultValue", fallback=""))
            except ValueError:
                problem(section, "OCTET_STRING DefaultValue is not hex")
        return

    values: dict[str, float | int] = {}
    for key in ("DefaultValue", "LowLimit", "HighLimit"):
        if not eds.has_option(section, key):
            continue
        text = eds.get(section, key)
        try:
            values[key] = _numeric(data_type, text)
        except ValueError:
            problem(section, f"{key}={text!r} is not a valid 0x{data_type:04X} value")
    if "DefaultValue" not in values and not eds.has_option(section, "DefaultValue"):
        problem(section, "no DefaultValue")
    rng = _type_range(data_type)
    for key, value in values.items():
        if rng is not None and not rng[0] <= value <= rng[1]:
            problem(section, f"{key}={value} does not fit data type 0x{data_type:04X}")
    low, high, default = (values.get(k) for k in ("LowLimit", "HighLimit", "DefaultValue"))
    if low is not None and high is not None and low > high:
        problem(section, f"LowLimit {low} above HighLimit {high}")
    if default is not None:
        if low is not None and default < low:
            problem(section, f"DefaultValue {default} below LowLimit {low}")
        if high is not None and default > high:
            problem(section, f"DefaultValue {default} above HighLimit {high}")


def _check_pdo_map(
    eds: configparser.RawConfigParser, index: int, kind: str, problem: _Problem
) -> None:
    """Check the default entries of one PDO mapping object."""
    sub0 = _section_name(index, 0)
    if not eds.has_section(sub0):
        return  # reported as "no sub 0"
    try:
        count = resolve_value(eds.get(sub0, "DefaultValue"))
    except (configparser.NoOptionError, ValueError):
        problem(sub0, "no numeric DefaultValue")
        return
    if count > 64:
        problem(sub0, f"{count} mapping entries (CiA 301 allows 64)")
    total_bits = 0
    for sub in range(1, count + 1):
        section = _section_name(index, sub)
        if not eds.has_section(section):
            problem(section, f"mapping entry {sub} of {count} missing")
            continue
        try:
            value = resolve_value(eds.get(section, "DefaultValue"))
        except (configparser.NoOptionError, ValueError):
            problem(section, "no numeric DefaultValue")
            continue
        target_index, target_sub, bits = value >> 16, (value >> 8) & 0xFF, value & 0xFF
        total_bits += bits
        ref = f"0x{value:08X} -> 0x{target_index:04X}:{target_sub}"
        target = _find_section(eds, target_index, target_sub)
        if target is None:
            problem(section, f"{ref}: object does not exist")
            continue
        if eds.get(target, "PDOMapping", fallback="0").strip() != "1":
            problem(section, f"{ref}: [{target}] is not PDOMapping=1")
        try:
            data_type = int(eds.get(target, "DataType"), 0)
        except (configparser.NoOptionError, ValueError):
            continue  # reported by _check_var
        if DATA_TYPE_BITS.get(data_type) != bits:
            problem(section, f"{ref}: {bits} bits but [{target}] has data type "
                             f"0x{data_type:04X} ({DATA_TYPE_BITS.get(data_type)} bits)")
        access = eds.get(target, "AccessType", fallback="").strip().lower()
        if kind == "RPDO" and access not in ("rw", "wo", "rww"):
            problem(section, f"{ref}: an RPDO maps a non-writable ({access}) object")
        if kind == "TPDO" and access not in ("ro", "rw", "const", "rwr"):
            problem(section, f"{ref}: a TPDO maps a non-readable ({access}) object")
    if total_bits > MAX_PDO_BYTES * 8:
        problem(_section_name(index, None),
                f"{kind} maps {total_bits / 8:g} bytes, more than {MAX_PDO_BYTES}")
