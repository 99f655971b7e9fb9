"""Static validation of CiA 306 EDS and DCF files: findings with a severity and where.

:func:`check_eds` checks one file for the mistakes canopen's importer lets through
silently (it drops an unparsable ``DefaultValue`` without a word, only logs an oversized
PDO map, and never compares ``SubNumber`` or the object lists with the sections) and
returns :class:`Finding` records. Two profiles:

* ``cia306`` (the default for files that are not MARM's): what CiA 306 and CiA 301
  require is an error; what real files commonly do differently (an unknown data type,
  a COB-ID other than the predefined connection set, a PDO longer than a classical CAN
  frame, ``[DeviceInfo]`` out of step with 0x1018) is a warning;
* ``marm`` (the default for MARM files, vendor 0x4D41524D): the project's rules on top
  (every entry has a DefaultValue, ``ParameterStore=1`` with
  ``StorageLocation=PERSIST_APP`` on writable entries only, the predefined connection
  set, each PDO fits one CAN FD frame), all errors.

The file is read with :func:`marmctl.od.ini.read_ini` (BOM, Latin-1, duplicates and
``[xxxxSub0]`` spellings are read, the last two reported). The master runs the check on
every EDS it loads and logs what it finds; the test suite runs it on every file in
``eds/``.
"""

from __future__ import annotations

import configparser
import logging
import re
import threading
from collections.abc import Iterable
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

from marmctl.errors import EdsError
from marmctl.od.dictionary import Identity
from marmctl.od.ini import IniFile, object_key, read_ini
from marmctl.od.tables import MARM_VENDOR_ID, MAX_PDO_BYTES, DataType
from marmctl.od.values import parse_eds_value, resolve_value

__all__ = [
    "Finding",
    "Profile",
    "Severity",
    "check_eds",
    "default_profile",
    "errors_of",
    "log_eds_findings",
    "read_identity",
    "stored_parameters",
    "validate_eds",
]

_ACCESS_TYPES = {"ro", "wo", "rw", "rwr", "rww", "const"}
_MANDATORY = (0x1000, 0x1001, 0x1018)
_VAR, _ARRAY, _RECORD, _DOMAIN = 0x7, 0x8, 0x9, 0x2
_CLASSICAL_PDO_BYTES = 8


class Severity(Enum):
    """How bad a finding is: an error makes ``eds check`` exit 1."""

    ERROR = "error"
    WARNING = "warning"


class Profile(Enum):
    """The rule set of a check."""

    CIA306 = "cia306"
    MARM = "marm"


@dataclass(frozen=True)
class Finding:
    """One problem of a file: severity, the section (``None``: the file) and the text."""

    severity: Severity
    file: str
    section: str | None
    text: str

    def message(self) -> str:
        """``marm_drive.eds [2004]: SubNumber=8 but 9 sub sections``."""
        where = f" [{self.section}]" if self.section else ""
        return f"{self.file}{where}: {self.text}"

    def as_dict(self) -> dict[str, Any]:
        """JSON form: severity, file, section, text."""
        return {"severity": self.severity.value, "file": self.file,
                "section": self.section, "text": self.text}


# rule kinds: CORE an error in both profiles; LENIENT a warning in cia306, an error in
# marm; MARM only in marm (an error); NOTE a warning in both
_CORE, _LENIENT, _MARM, _NOTE = "core", "lenient", "marm", "note"


class _Checker:
    def __init__(self, ini: IniFile, profile: Profile) -> None:
        self.ini = ini
        self.eds = ini.parser
        self.profile = profile
        self.name = ini.path.name
        self.findings: list[Finding] = []

    def add(self, kind: str, section: str | None, text: str) -> None:
        marm = self.profile is Profile.MARM
        if kind == _MARM and not marm:
            return
        if kind == _CORE or (kind in (_LENIENT, _MARM) and marm):
            severity = Severity.ERROR
        else:
            severity = Severity.WARNING
        self.findings.append(Finding(severity, self.name, section, text))

    # --- helpers ---------------------------------------------------------------------

    def section(self, index: int, sub: int | None) -> str:
        """The section as the file spells it, else the canonical spelling."""
        found = self.ini.section_of(index, sub)
        if found is not None:
            return found
        return f"{index:04X}" if sub is None else f"{index:04X}sub{sub:X}"

    def has(self, index: int, sub: int | None) -> bool:
        return self.ini.section_of(index, sub) is not None

    def get(self, section: str, key: str, fallback: str | None = None) -> str | None:
        if not self.eds.has_option(section, key):
            return fallback
        return self.eds.get(section, key).strip()

    def object_type(self, section: str) -> int:
        return int(self.get(section, "ObjectType") or "0x7", 0)

    def find_var(self, index: int, sub: int) -> str | None:
        """The section that holds index:sub (a VAR object holds sub 0), or None."""
        obj = self.ini.section_of(index, None)
        if obj is None:
            return None
        try:
            otype = self.object_type(obj)
        except ValueError:
            return None
        if otype in (_VAR, _DOMAIN):
            return obj if sub == 0 else None
        if self.get(obj, "CompactSubObj") and sub >= 1:
            try:
                return obj if sub <= int(self.get(obj, "CompactSubObj") or "0", 0) else None
            except ValueError:
                return None
        return self.ini.section_of(index, sub)

    # --- checks ---------------------------------------------------------------------

    def run(self, expected: Identity | None) -> list[Finding]:
        for warning in self.ini.warnings:
            text = re.sub(r"^:(\d+):", r"line \1:", warning.removeprefix(self.name)).lstrip(": ")
            self.add(_LENIENT if "again" in warning or "same entry" in warning else _NOTE,
                     None, text)
        self.check_canopen()
        objects = sorted(k[0] for k in self.ini.sections if k[1] is None)
        subs: dict[int, list[int]] = {}
        for (index, sub), section in self.ini.sections.items():
            if sub is None:
                continue
            if index not in objects:
                self.add(_CORE, section, "sub-object without an object section")
            subs.setdefault(index, []).append(sub)
        for index in objects:
            self.check_object(index, sorted(subs.get(index, [])))
        self.check_object_lists(objects)
        self.check_pdos(objects)
        self.check_cob_ids()
        self.check_device_info(objects)
        if expected is not None:
            self.check_identity(expected)
        return self.findings

    def check_canopen(self) -> None:
        from marmctl.od.dictionary import EdsDictionary

        try:
            dictionary = EdsDictionary(self.ini.path)
        except (EdsError, OSError) as exc:
            self.add(_CORE, None, str(exc).removeprefix(f"{self.name}: "))
            return
        for (index, sub), section in self.ini.sections.items():
            if not self.eds.has_option(section, "DefaultValue"):
                continue
            entry = dictionary.get(index, sub or 0)
            if entry is None:
                if sub is None and self.object_type_or(section) not in (_VAR, _DOMAIN):
                    continue
                self.add(_CORE, section, "missing from canopen's object dictionary")
                continue
            text = entry.default_text or ""
            if not text.strip() and entry.data_type.bits is not None:
                self.add(_NOTE, section, "empty DefaultValue")
                continue
            if entry.default_for(11) is None and entry.data_type.bits is not None:
                self.add(_CORE, section, "canopen could not read the DefaultValue "
                                         f"{text!r}")

    def object_type_or(self, section: str) -> int:
        try:
            return self.object_type(section)
        except ValueError:
            return -1

    def check_object(self, index: int, present: list[int]) -> None:
        section = self.section(index, None)
        if not self.eds.has_option(section, "ParameterName"):
            self.add(_CORE, section, "no ParameterName")
        try:
            otype = self.object_type(section)
        except ValueError:
            self.add(_CORE, section, "ObjectType is not a number")
            return
        if otype in (_VAR, _DOMAIN):
            if present:
                self.add(_CORE, section, "a VAR object has sub sections")
            self.check_var(section)
            return
        if otype not in (_ARRAY, _RECORD):
            self.add(_CORE, section, f"unsupported ObjectType 0x{otype:X}")
            return
        compact = self.get(section, "CompactSubObj")
        if compact:
            if otype != _ARRAY:
                self.add(_CORE, section, "CompactSubObj on a RECORD (only an ARRAY may)")
            try:
                if not 1 <= int(compact, 0) <= 254:
                    self.add(_CORE, section, f"CompactSubObj={compact} outside 1..254")
            except ValueError:
                self.add(_CORE, section, f"CompactSubObj={compact!r} is not a number")
            self.check_var(section)
            return
        try:
            sub_number = int(self.get(section, "SubNumber") or "", 0)
        except ValueError:
            self.add(_CORE, section, "ARRAY/RECORD without a numeric SubNumber")
            sub_number = -1
        if sub_number >= 0 and sub_number != len(present):
            self.add(_CORE, section, f"SubNumber={sub_number} but {len(present)} sub sections")
        if 0 not in present:
            self.add(_CORE, section, "no sub 0")
        for sub in present:
            self.check_var(self.section(index, sub))
        if 0 not in present:
            return
        sub0 = self.section(index, 0)
        try:
            sub0_type = int(self.get(sub0, "DataType") or "", 0)
        except ValueError:
            sub0_type = -1
        if sub0_type != DataType.UNSIGNED8:
            self.add(_CORE, sub0, "sub 0 is not UNSIGNED8 (0x0005)")
        # sub 0 of a PDO mapping counts the mapped entries: no highest sub-index rule
        is_mapping = 0x1600 <= index <= 0x17FF or 0x1A00 <= index <= 0x1BFF
        if otype == _RECORD and present and not is_mapping:
            text = self.get(sub0, "DefaultValue")
            try:
                highest = resolve_value(text or "")
            except ValueError:
                self.add(_MARM, sub0, "no numeric DefaultValue")
            else:
                if highest != max(present):
                    self.add(_LENIENT, sub0, f"highest sub-index {highest} but the last "
                                             f"sub section is {max(present)}")

    def check_var(self, section: str) -> None:
        """Check one VAR section (a VAR object, a sub-object, a compact array)."""
        for key in ("ParameterName", "DataType", "AccessType"):
            if not self.eds.has_option(section, key):
                self.add(_CORE, section, f"no {key}")
        try:
            code = int(self.get(section, "DataType") or "0", 0)
        except ValueError:
            self.add(_CORE, section, "DataType is not a number")
            return
        try:
            data_type = DataType(code)
        except ValueError:
            self.add(_LENIENT, section, f"unsupported DataType 0x{code:04X} (read as DOMAIN)")
            return
        access = (self.get(section, "AccessType") or "").lower()
        if access and access not in _ACCESS_TYPES:
            self.add(_CORE, section, f"unknown AccessType {access!r}")
        pdo = self.get(section, "PDOMapping", "0") or "0"
        try:
            if int(pdo, 0) not in (0, 1):
                raise ValueError
        except ValueError:
            self.add(_CORE, section, f"PDOMapping={pdo} is not 0 or 1")
        self.check_store(section, access)
        if data_type.bits is None:
            if data_type is DataType.OCTET_STRING:
                try:
                    bytes.fromhex(self.get(section, "DefaultValue", "") or "")
                except ValueError:
                    self.add(_CORE, section, "OCTET_STRING DefaultValue is not hex")
            return
        values: dict[str, Any] = {}
        for key in ("DefaultValue", "LowLimit", "HighLimit"):
            text = self.get(section, key)
            if text is None or (not text and key != "DefaultValue"):
                continue
            if not text:
                continue  # an empty DefaultValue: reported by check_canopen
            try:
                values[key] = parse_eds_value(data_type, text, 1)
            except ValueError:
                self.add(_CORE, section, f"{key}={text!r} is not a valid 0x{code:04X} value")
        if not self.eds.has_option(section, "DefaultValue"):
            self.add(_MARM, section, "no DefaultValue")
        rng = data_type.int_range()
        for key, value in values.items():
            if rng is not None and not rng[0] <= value <= rng[1]:
                self.add(_CORE, section, f"{key}={value} does not fit data type 0x{code:04X}")
        low, high, default = (values.get(k) for k in ("LowLimit", "HighLimit", "DefaultValue"))
        if low is not None and high is not None and low > high:
            self.add(_CORE, section, f"LowLimit {low} above HighLimit {high}")
        if default is not None:
            if low is not None and default < low:
                self.add(_CORE, section, f"DefaultValue {default} below LowLimit {low}")
            if high is not None and default > high:
                self.add(_CORE, section, f"DefaultValue {default} above HighLimit {high}")

    def check_store(self, section: str, access: str) -> None:
        stored = self.get(section, "ParameterStore")
        location = self.get(section, "StorageLocation", "") or ""
        if stored is not None:
            if stored not in ("0", "1"):
                self.add(_MARM, section, f"ParameterStore={stored} is not 0 or 1")
            elif stored == "1" and access not in ("rw", "wo", "rww", "rwr"):
                self.add(_MARM, section, f"ParameterStore=1 on a non-writable ({access}) entry")
        if (stored or "0") == "1" and location != "PERSIST_APP":
            self.add(_MARM, section, "ParameterStore=1 without StorageLocation=PERSIST_APP")
        if location == "PERSIST_APP" and (stored or "0") != "1":
            self.add(_MARM, section, "StorageLocation=PERSIST_APP without ParameterStore=1")

    def check_object_lists(self, objects: list[int]) -> None:
        listed: dict[int, str] = {}
        for title in ("MandatoryObjects", "OptionalObjects", "ManufacturerObjects"):
            if not self.eds.has_section(title):
                self.add(_CORE if title == "MandatoryObjects" else _LENIENT, title,
                         "section missing")
                continue
            try:
                count = int(self.get(title, "SupportedObjects") or "", 0)
            except ValueError:
                self.add(_CORE, title, "no numeric SupportedObjects")
                continue
            keys = [k for k in self.eds.options(title) if k != "SupportedObjects"]
            if sorted(keys, key=lambda k: int(k) if k.isdigit() else -1) != [
                str(i) for i in range(1, count + 1)
            ]:
                self.add(_CORE, title, f"SupportedObjects={count} but entries are {keys}")
            for key in keys:
                text = self.get(title, key) or ""
                try:
                    index = int(text, 0)
                except ValueError:
                    self.add(_CORE, title, f"{key}={text} is not an index")
                    continue
                if index in listed:
                    self.add(_CORE, title, f"0x{index:04X} also listed in [{listed[index]}]")
                listed[index] = title
                if index in _MANDATORY:
                    want = "MandatoryObjects"
                elif 0x2000 <= index <= 0x5FFF:
                    want = "ManufacturerObjects"
                else:
                    want = "OptionalObjects"
                if title != want:
                    self.add(_LENIENT, title, f"0x{index:04X} belongs in [{want}]")
        for index in sorted(set(listed) - set(objects)):
            self.add(_CORE, listed[index], f"0x{index:04X} listed but has no section")
        for index in sorted(set(objects) - set(listed)):
            self.add(_LENIENT, self.section(index, None), "object not listed in any object list")
        for index in _MANDATORY:
            if index not in objects:
                self.add(_CORE, None, f"mandatory object 0x{index:04X} missing")

    def check_pdos(self, objects: list[int]) -> None:
        for base, kind in ((0x1600, "RPDO"), (0x1A00, "TPDO")):
            for index in (i for i in objects if base <= i < base + 0x200):
                self.check_pdo_map(index, kind)
            comm = base - 0x200
            for index in (i for i in objects if comm <= i < comm + 0x200):
                if base + (index - comm) not in objects:
                    self.add(_CORE, self.section(index, None), f"{kind} without a mapping object")

    def dummy_used(self, index: int) -> bool:
        if not self.eds.has_section("DummyUsage"):
            return False
        text = self.get("DummyUsage", f"Dummy{index:04d}", "0") or "0"
        try:
            return int(text, 0) == 1
        except ValueError:
            return False

    def check_pdo_map(self, index: int, kind: str) -> None:
        if not self.has(index, 0):
            return  # reported as "no sub 0"
        sub0 = self.section(index, 0)
        try:
            count = resolve_value(self.get(sub0, "DefaultValue") or "")
        except ValueError:
            self.add(_MARM, sub0, "no numeric DefaultValue")
            return
        if count > 64:
            self.add(_CORE, sub0, f"{count} mapping entries (CiA 301 allows 64)")
        total_bits = 0
        for sub in range(1, count + 1):
            section = self.section(index, sub)
            if not self.has(index, sub):
                self.add(_CORE, section, f"mapping entry {sub} of {count} missing")
                continue
            try:
                value = resolve_value(self.get(section, "DefaultValue") or "")
            except ValueError:
                self.add(_MARM, section, "no numeric DefaultValue")
                continue
            target_index, target_sub, bits = value >> 16, (value >> 8) & 0xFF, value & 0xFF
            total_bits += bits
            ref = f"0x{value:08X} -> 0x{target_index:04X}:{target_sub}"
            if 0x0001 <= target_index <= 0x0007:
                if not self.dummy_used(target_index) and not self.has(target_index, None):
                    self.add(_LENIENT, section, f"{ref}: a dummy entry without "
                                                f"[DummyUsage] Dummy{target_index:04d}=1")
                continue
            target = self.find_var(target_index, target_sub)
            if target is None:
                self.add(_CORE, section, f"{ref}: object does not exist")
                continue
            pdo = self.get(target, "PDOMapping", "0") or "0"
            try:
                mappable = int(pdo, 0) == 1
            except ValueError:
                mappable = False
            if not mappable:
                self.add(_LENIENT, section, f"{ref}: [{target}] is not PDOMapping=1")
            try:
                data_type = DataType(int(self.get(target, "DataType") or "", 0))
            except ValueError:
                continue  # reported by check_var
            want = 1 if data_type is DataType.BOOLEAN else data_type.bits
            if want != bits and not (data_type is DataType.BOOLEAN and bits == 8):
                self.add(_CORE, section, f"{ref}: {bits} bits but [{target}] has data type "
                                         f"0x{int(data_type):04X} ({want} bits)")
            access = (self.get(target, "AccessType") or "").lower()
            if kind == "RPDO" and access not in ("rw", "wo", "rww"):
                self.add(_LENIENT, section, f"{ref}: an RPDO maps a non-writable ({access}) "
                                            "object")
            if kind == "TPDO" and access not in ("ro", "rw", "const", "rwr"):
                self.add(_LENIENT, section, f"{ref}: a TPDO maps a non-readable ({access}) "
                                            "object")
        if total_bits > MAX_PDO_BYTES * 8:
            self.add(_CORE, self.section(index, None),
                     f"{kind} maps {total_bits / 8:g} bytes, more than {MAX_PDO_BYTES}")
        elif total_bits > _CLASSICAL_PDO_BYTES * 8 and self.profile is Profile.CIA306:
            self.add(_NOTE, self.section(index, None),
                     f"{kind} maps {total_bits / 8:g} bytes: needs CAN FD (a classical CAN "
                     f"frame carries {_CLASSICAL_PDO_BYTES})")

    def check_cob_ids(self) -> None:
        cob_ids: list[tuple[int, int, int | None]] = [(0x1005, 0, None), (0x1014, 0, 0x80)]
        for n in range(4):
            cob_ids += [(0x1400 + n, 1, 0x200 + 0x100 * n), (0x1800 + n, 1, 0x180 + 0x100 * n)]
        for index, sub, predefined in cob_ids:
            section = self.find_var(index, sub)
            if section is None:
                continue
            text = self.get(section, "DefaultValue", "") or ""
            if not text:
                continue
            for node_id in (1, 127):
                try:
                    cob_id = resolve_value(text, node_id)
                except ValueError:
                    self.add(_CORE, section, f"COB-ID {text!r} does not resolve with $NODEID")
                    break
                extended = bool(cob_id & (1 << 29))
                if not extended and cob_id & 0x1FFFFFFF > 0x7FF:
                    self.add(_CORE, section, f"COB-ID {text!r} is not an 11-bit identifier")
                    break
                if cob_id & (1 << 31) and self.profile is Profile.CIA306:
                    break  # a PDO not valid by default: its COB-ID is not checked
                if predefined is not None and cob_id & 0x7FF != predefined + node_id:
                    self.add(_LENIENT, section,
                             f"COB-ID {text!r} is not $NODEID+0x{predefined:X}")
                    break

    def check_device_info(self, objects: list[int]) -> None:
        if not self.eds.has_section("DeviceInfo"):
            self.add(_CORE, "DeviceInfo", "section missing")
            return
        for key, (index, sub) in (("VendorNumber", (0x1018, 1)),
                                  ("ProductNumber", (0x1018, 2)),
                                  ("RevisionNumber", (0x1018, 3))):
            text = self.get("DeviceInfo", key)
            if not text:
                self.add(_LENIENT, "DeviceInfo", f"{key}: empty or missing")
                continue
            target = self.find_var(index, sub)
            default = self.get(target, "DefaultValue") if target else None
            try:
                have = resolve_value(text)
                in_od = resolve_value(default) if default else None
            except ValueError as exc:
                self.add(_LENIENT, "DeviceInfo", f"{key}: {exc}")
                continue
            if in_od is not None and have != in_od:
                self.add(_LENIENT, "DeviceInfo",
                         f"{key}=0x{have:X} but [{target}] is 0x{in_od:X}")
        for key, base in (("NrOfRXPDO", 0x1400), ("NrOfTXPDO", 0x1800)):
            count = sum(1 for i in objects if base <= i < base + 0x200)
            try:
                declared = int(self.get("DeviceInfo", key) or "", 0)
            except ValueError:
                self.add(_LENIENT, "DeviceInfo", f"no numeric {key}")
                continue
            if declared != count:
                self.add(_LENIENT, "DeviceInfo", f"{key}={declared} but {count} PDO objects")

    def check_identity(self, expected: Identity) -> None:
        try:
            have = read_identity(self.ini.path)
        except (KeyError, ValueError, OSError) as exc:
            self.add(_CORE, None, f"identity: {exc}")
            return
        if have != expected:
            self.add(_CORE, None, f"identity {_fmt_identity(have)} but expected "
                                  f"{_fmt_identity(expected)}")


def _fmt_identity(identity: Identity) -> str:
    return (f"(device type 0x{identity.device_type:08X}, vendor 0x{identity.vendor_id:08X}, "
            f"product 0x{identity.product_code:08X}, revision 0x{identity.revision:08X})")


def default_profile(path: str | Path) -> Profile:
    """``marm`` for a MARM file ([DeviceInfo] VendorNumber 0x4D41524D), else ``cia306``."""
    try:
        return _profile_of(read_ini(path))
    except (OSError, EdsError):
        return Profile.CIA306


def _profile_of(ini: IniFile) -> Profile:
    try:
        text = ini.get("DeviceInfo", "VendorNumber") if ini.parser.has_section(
            "DeviceInfo") else None
        return Profile.MARM if text and resolve_value(text) == MARM_VENDOR_ID else Profile.CIA306
    except ValueError:
        return Profile.CIA306


def check_eds(path: str | Path, profile: Profile | None = None,
              expected: Identity | None = None) -> list[Finding]:
    """Check one EDS or DCF file (see the module docstring); never raises for a bad file.

    :param profile: the rule set; ``None`` picks :func:`default_profile`.
    :param expected: the identity the file must have (0x1000, 0x1018:1..3).
    """
    source = Path(path)
    try:
        ini = read_ini(source)  # read once: the profile and the checks use the same text
    except (OSError, EdsError) as exc:
        text = re.sub(r"^:(\d+):", r"line \1:", str(exc).removeprefix(source.name))
        return [Finding(Severity.ERROR, source.name, None,
                        f"cannot parse: {text.lstrip(': ')}")]
    chosen = profile if profile is not None else _profile_of(ini)
    return _Checker(ini, chosen).run(expected)


_logged: set[tuple[Path, int]] = set()
_logged_lock = threading.Lock()


def log_eds_findings(path: str | Path, logger: logging.Logger | None = None) -> list[Finding]:
    """Check an EDS the master loads (default profile) and log each finding, once per
    file and modification time; the findings are returned.

    An error is logged as an error and does not stop anything: the reader already read
    what it could, and refusing here would refuse files canopen reads.
    """
    log = logger or logging.getLogger("marmctl.od")
    source = Path(path).resolve()
    try:
        key = (source, source.stat().st_mtime_ns)
    except OSError:
        key = (source, -1)
    with _logged_lock:
        if key in _logged:
            return []
        _logged.add(key)
    findings = check_eds(source)
    for finding in findings:
        level = logging.ERROR if finding.severity is Severity.ERROR else logging.WARNING
        log.log(level, "EDS check: %s", finding.message())
    return findings


def errors_of(findings: Iterable[Finding]) -> list[Finding]:
    """The findings of severity ERROR."""
    return [f for f in findings if f.severity is Severity.ERROR]


def validate_eds(path: Path | str, expected: Identity | None = None) -> list[str]:
    """The messages of :func:`check_eds` with the ``marm`` profile (empty when fine)."""
    return [f.message() for f in check_eds(path, Profile.MARM, expected)]


def read_identity(path: Path | str) -> Identity:
    """Read the default device type, vendor id, product code and revision of an EDS.

    :raises KeyError: one of the identity objects is missing.
    :raises ValueError: one of them is not an integer (or the file is not an EDS).
    """
    ini = read_ini(path)

    def value(index: int, sub: int | None) -> int:
        section = ini.section_of(index, sub)
        text = ini.get(section, "DefaultValue") if section else None
        if text is None:
            where = f"{index:04X}" if sub is None else f"{index:04X}sub{sub}"
            raise KeyError(f"{Path(path).name}: no section [{where}] with a DefaultValue")
        return resolve_value(text)

    return Identity(value(0x1000, None), value(0x1018, 1), value(0x1018, 2), value(0x1018, 3))


def stored_parameters(path: Path | str) -> list[tuple[int, int]]:
    """The (index, subindex) pairs marked ``ParameterStore=1``, in file order."""
    ini = read_ini(path)
    found: list[tuple[int, int]] = []
    for section in ini.parser.sections():
        if (ini.get(section, "ParameterStore") or "0") != "1":
            continue
        key = object_key(section)
        if key is not None:
            found.append((key[0], key[1] if key[1] is not None else 0))
    return found


def parse_eds(path: Path | str) -> configparser.RawConfigParser:
    """The INI parser of a file as :func:`marmctl.od.ini.read_ini` reads it.

    :raises OSError: the file cannot be read.
    :raises EdsError: the file is not INI.
    """
    return read_ini(path).parser
