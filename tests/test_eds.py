"""Validation of the EDS files in eds/ against CiA 306 and docs/object-dictionary.md."""

from __future__ import annotations

import configparser
import re
from pathlib import Path
from typing import Any

import canopen
import pytest

from marmctl.od.check import (
    Identity,
    parse_eds,
    read_identity,
    stored_parameters,
    validate_eds,
)
from marmctl.od.tables import DataType

ROOT = Path(__file__).resolve().parent.parent
EDS_DIR = ROOT / "eds"
DOC = ROOT / "docs" / "object-dictionary.md"
EDS_FILES = sorted(EDS_DIR.glob("*.eds"))

DEVICE_NAMES = {
    "marm_drive.eds": "MARM joint drive",
    "marm_ft6.eds": "MARM FT6 force-torque sensor",
    "marm_imu.eds": "MARM IMU",
    "marm_power_board.eds": "MARM power board",
}
# Section heading of the doc -> EDS file it describes.
DOC_SECTIONS = {
    "## Drive": "marm_drive.eds",
    "## FT6": "marm_ft6.eds",
    "## IMU": "marm_imu.eds",
    "## Power board": "marm_power_board.eds",
}
TYPE_CODES = {
    "BOOLEAN": 0x1, "INTEGER8": 0x2, "INTEGER16": 0x3, "INTEGER32": 0x4, "UNSIGNED8": 0x5,
    "UNSIGNED16": 0x6, "UNSIGNED32": 0x7, "REAL32": 0x8, "VISIBLE_STRING": 0x9,
    "OCTET_STRING": 0xA, "REAL64": 0x11, "INTEGER64": 0x15, "UNSIGNED64": 0x1B,
}
STORED = {
    "marm_drive.eds": {0x2010, 0x2011, 0x2030},
    "marm_ft6.eds": {0x2102, 0x2105},
    "marm_imu.eds": {0x2204},
    "marm_power_board.eds": {0x2302},
}
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)

ids = [p.name for p in EDS_FILES]


def doc_identities() -> dict[str, Identity]:
    """The identity table at the top of docs/object-dictionary.md."""
    table: dict[str, Identity] = {}
    for line in DOC.read_text(encoding="utf-8").splitlines():
        m = re.match(r"\|\s*`\w+`.*?\|\s*`eds/(\S+\.eds)`\s*\|\s*(0x[0-9A-Fa-f]+).*?\|"
                     r"\s*(0x[0-9A-Fa-f]+)\s*\|\s*(0x[0-9A-Fa-f]+)\s*\|\s*(0x[0-9A-Fa-f]+)\s*\|",
                     line)
        if m:
            table[m.group(1)] = Identity(*(int(m.group(i), 16) for i in range(2, 6)))
    return table


def doc_rows() -> list[tuple[str | None, str, str, str, str, str]]:
    """(eds file or None for all, index:sub, name, type, access, default) of each doc row."""
    rows = []
    current: str | None = None
    for line in DOC.read_text(encoding="utf-8").splitlines():
        if line.startswith("## "):
            current = next((f for h, f in DOC_SECTIONS.items() if line.startswith(h)), None)
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) < 5:
            continue
        ref, name, dtype, access, default = cells[:5]
        if re.match(r"^0x[0-9A-F]{4}(:\d+)?$", ref):
            rows.append((current, ref, name, dtype, access, default))
        elif m := re.match(r"^(0x[0-9A-F]{4}):(\d+)\.\.(\d+)$", ref):
            # a range row: "x.a, b, c" or "x.a / b / c" names, one default or one each
            subs = range(int(m.group(2)), int(m.group(3)) + 1)
            names = re.split(r"\s*(?:,|/)\s*", name.split(".", 1)[-1])
            defaults = [d.strip() for d in default.split(",")]
            if len(defaults) == 1:
                defaults *= len(subs)
            for i, sub in enumerate(subs):
                leaf = names[i] if len(names) == len(subs) and "…" not in name else "N"
                rows.append((current, f"{m.group(1)}:{sub}", leaf, dtype, access,
                             defaults[i] if len(defaults) == len(subs) else ""))
    return rows


def doc_pdo_maps() -> dict[tuple[str, int], tuple[list[tuple[int, int]], int, int]]:
    """(eds, mapping index) -> ([(index, sub)], payload bytes, frame bytes) from the doc."""
    maps: dict[tuple[str, int], tuple[list[tuple[int, int]], int, int]] = {}
    current: str | None = None
    for line in DOC.read_text(encoding="utf-8").splitlines():
        if line.startswith("## "):
            current = next((f for h, f in DOC_SECTIONS.items() if line.startswith(h)), None)
        m = re.search(r"([TR])PDO1 \(.*?\)\s*(?:\|\s*0x\w+ \+ node\s*\|)?\s*:?(.*?)"
                      r"(\d+) → (\d+)", line)
        if current is None or m is None or not line.lstrip("| ").startswith(("TPDO1", "RPDO1")):
            continue
        entries: list[tuple[int, int]] = []
        for em in re.finditer(r"0x([0-9A-F]{4})(?::(\d+)(?:\.\.(\d+))?)?", m.group(2)):
            index = int(em.group(1), 16)
            if em.group(2) is None:
                entries.append((index, 0))
            else:
                last = int(em.group(3) or em.group(2))
                entries += [(index, s) for s in range(int(em.group(2)), last + 1)]
        entries = [e for e in entries if e[0] not in (0x180, 0x200)]
        maps[(current, 0x1A00 if m.group(1) == "T" else 0x1600)] = (
            entries, int(m.group(3)), int(m.group(4)))
    return maps


def test_all_four_device_classes_have_an_eds() -> None:
    assert set(ids) == set(DEVICE_NAMES)
    assert set(doc_identities()) == set(DEVICE_NAMES)


@pytest.mark.parametrize("path", EDS_FILES, ids=ids)
def test_validate_eds_finds_no_problem(path: Path) -> None:
    assert validate_eds(path, expected=doc_identities()[path.name]) == []


@pytest.mark.parametrize("path", EDS_FILES, ids=ids)
def test_imports_with_canopen(path: Path) -> None:
    od: Any = canopen.objectdictionary.import_od(str(path), node_id=11)
    assert od[0x1008].default == DEVICE_NAMES[path.name]
    assert od[0x1014].default == 0x80 + 11
    assert od[0x1800][1].default == 0x180 + 11
    assert od.device_information.allowed_baudrates == {1_000_000}
    ident = doc_identities()[path.name]
    assert read_identity(path) == ident
    assert od[0x1000].default == ident.device_type
    assert od[0x1018][1].default == ident.vendor_id
    assert od[0x1018][2].default == ident.product_code
    assert od[0x1018][3].default == ident.revision


@pytest.mark.parametrize("path", EDS_FILES, ids=ids)
def test_structure_rules(path: Path) -> None:
    """The CiA 306 rules spelled out (validate_eds checks them too)."""
    eds = parse_eds(path)
    objects = [s for s in eds.sections() if re.fullmatch(r"[0-9A-F]{4}", s)]
    for obj in objects:
        subs = [s for s in eds.sections() if re.fullmatch(obj + r"sub[0-9A-F]+", s)]
        otype = int(eds.get(obj, "ObjectType"), 0)
        if otype in (0x8, 0x9):
            assert int(eds.get(obj, "SubNumber")) == len(subs), obj
            assert int(eds.get(f"{obj}sub0", "DataType"), 0) == 0x5, obj
        else:
            assert otype == 0x7 and not subs, obj
    listed = []
    for title in ("MandatoryObjects", "OptionalObjects", "ManufacturerObjects"):
        n = int(eds.get(title, "SupportedObjects"))
        listed += [int(eds.get(title, str(i)), 0) for i in range(1, n + 1)]
    assert sorted(listed) == sorted(int(o, 16) for o in objects)
    info = eds["DeviceInfo"]
    assert info["BaudRate_1000"] == "1"
    assert info["LSS_Supported"] == "0"
    assert info["SimpleBootUpSlave"] == "1"
    # PDO 1 for CAN FD, PDOs 2.. for the classical-CAN layout (docs/object-dictionary.md)
    assert int(info["NrOfTXPDO"]) == (6 if path.name == "marm_imu.eds" else 4)
    assert int(info["NrOfRXPDO"]) == (4 if path.name == "marm_drive.eds" else 0)


@pytest.mark.parametrize("path", EDS_FILES, ids=ids)
def test_default_pdo_mapping_matches_the_doc(path: Path) -> None:
    eds = parse_eds(path)
    maps = {k[1]: v for k, v in doc_pdo_maps().items() if k[0] == path.name}
    want_maps = {0x1A00, 0x1600} if path.name == "marm_drive.eds" else {0x1A00}
    assert set(maps) == want_maps
    for index, (entries, payload, frame) in maps.items():
        count = int(eds.get(f"{index:04X}sub0", "DefaultValue"), 0)
        got = [int(eds.get(f"{index:04X}sub{s:X}", "DefaultValue"), 0)
               for s in range(1, count + 1)]
        assert [(e >> 16, (e >> 8) & 0xFF) for e in got] == entries
        nbytes = sum(e & 0xFF for e in got) // 8
        assert nbytes == payload <= 64
        assert frame == min(n for n in FD_LENGTHS if n >= nbytes)
        # spare entries, all zero, up to at least 16
        total = int(eds.get(f"{index:04X}", "SubNumber")) - 1
        assert total >= max(16, count)
        for s in range(count + 1, total + 1):
            assert int(eds.get(f"{index:04X}sub{s:X}", "DefaultValue"), 0) == 0
        for e in got:
            section = f"{e >> 16:04X}" if (e >> 8) & 0xFF == 0 and eds.has_section(
                f"{e >> 16:04X}") and eds.get(f"{e >> 16:04X}", "ObjectType") == "0x7" \
                else f"{e >> 16:04X}sub{(e >> 8) & 0xFF:X}"
            assert eds.get(section, "PDOMapping") == "1"
            assert DataType(int(eds.get(section, "DataType"), 0)).bits == e & 0xFF


def _entry(eds: configparser.RawConfigParser, index: int, sub: int) -> str | None:
    obj = f"{index:04X}"
    if not eds.has_section(obj):
        return None
    if eds.get(obj, "ObjectType") == "0x7":
        return obj if sub == 0 else None
    section = f"{obj}sub{sub:X}"
    return section if eds.has_section(section) else None


@pytest.mark.parametrize("path", EDS_FILES, ids=ids)
def test_every_doc_row_is_in_the_eds(path: Path) -> None:
    """Name, data type, access, mappability and default of each row of the doc's tables."""
    eds = parse_eds(path)
    checked = 0
    for eds_file, ref, name, dtype, access, default in doc_rows():
        if eds_file not in (None, path.name):
            continue
        index_text, _, sub_text = ref.partition(":")
        index, sub = int(index_text, 16), int(sub_text or "0")
        if eds_file is None and index in (0x1400, 0x1600) and path.name != "marm_drive.eds":
            assert _entry(eds, index, sub) is None, f"{ref}: drives only"
            continue
        section = _entry(eds, index, sub)
        assert section is not None, f"{path.name}: {ref} {name} missing"
        leaf = name.split(".")[-1]
        if not leaf.endswith("N"):
            assert eds.get(section, "ParameterName") == leaf, ref
        if dtype in TYPE_CODES:
            assert int(eds.get(section, "DataType"), 0) == TYPE_CODES[dtype], ref
        first = access.split(",")[0].strip()
        assert eds.get(section, "AccessType") == first, ref
        if "mappable" in access:
            assert eds.get(section, "PDOMapping") == "1", ref
        if "stored" in access:
            assert eds.get(section, "ParameterStore") == "1", ref
        if re.fullmatch(r"-?(0x[0-9A-F]+|\d+(\.\d+)?)", default):
            text = eds.get(section, "DefaultValue")
            if int(eds.get(section, "DataType"), 0) in (0x8, 0x11):
                assert float(text) == float(default), ref
            else:
                assert int(text, 0) == int(default, 0), ref
        elif default.startswith("$NODEID"):
            assert eds.get(section, "DefaultValue") == default, ref
        checked += 1
    assert checked >= 20


@pytest.mark.parametrize("path", EDS_FILES, ids=ids)
def test_stored_parameters_are_the_documented_ones(path: Path) -> None:
    stored = stored_parameters(path)
    assert {index for index, _ in stored} == STORED[path.name]
    assert all(sub != 0 or index == 0x2105 for index, sub in stored)
    od: Any = canopen.objectdictionary.import_od(str(path), node_id=11)
    for index, sub in stored:
        var = od[index] if sub == 0 else od[index][sub]
        assert var.storage_location == "PERSIST_APP"
        assert var.writable


def test_drive_limits_and_generic_defaults() -> None:
    od: Any = canopen.objectdictionary.import_od(str(EDS_DIR / "marm_drive.eds"), node_id=11)
    assert (od[0x6060].min, od[0x6060].max, od[0x6060].default) == (-1, 10, -1)
    assert (od[0x6007].min, od[0x6007].max, od[0x6007].default) == (0, 3, 3)
    assert (od[0x2000].min, od[0x2000].max) == (0, 0xDD)
    assert (od[0x1017].min, od[0x1017].max, od[0x1017].default) == (0, 0xFFFF, 100)
    limits = od["joint_limits"]
    assert [limits[i].default for i in range(1, 8)] == pytest.approx(
        [-3.1, 3.1, 3.0, 120.0, 20.0, 70.0, 85.0])
    assert [od["gains"][i].default for i in range(1, 6)] == [200.0, 0.0, 10.0, 0.0, 0.0]
    assert {od["user_data"][i].data_type for i in range(1, 14)} == set(TYPE_CODES.values())


# --- the validator itself finds broken files ------------------------------------------


def _broken(tmp_path: Path, old: str, new: str, name: str = "marm_drive.eds") -> Path:
    text = (EDS_DIR / name).read_text(encoding="utf-8")
    assert old in text, old
    path = tmp_path / name
    path.write_text(text.replace(old, new, 1), encoding="utf-8")
    return path


@pytest.mark.parametrize(
    ("old", "new", "expect"),
    [
        ("[2004]\nParameterName=measurements\nObjectType=0x9\nSubNumber=9",
         "[2004]\nParameterName=measurements\nObjectType=0x9\nSubNumber=8",
         "SubNumber=8 but 9 sub sections"),
        ("[2004sub0]\nParameterName=Highest sub-index supported\nObjectType=0x7\n"
         "DataType=0x0005", "[2004sub0]\nParameterName=Highest sub-index supported\n"
         "ObjectType=0x7\nDataType=0x0006", "sub 0 is not UNSIGNED8"),
        ("DefaultValue=1.0\nLowLimit=0.5", "DefaultValue=2.5\nLowLimit=0.5",
         "above HighLimit"),
        ("DefaultValue=0x60410010", "DefaultValue=0x60420010", "object does not exist"),
        ("DefaultValue=0x60410010", "DefaultValue=0x60410020", "32 bits but"),
        ("DefaultValue=0x60610008", "DefaultValue=0x60760020", "is not PDOMapping=1"),
        ("DefaultValue=0x60610008", "DefaultValue=0x10000020", "is not PDOMapping=1"),
        ("DefaultValue=0x20000008", "DefaultValue=0x20010008", "non-writable"),
        ("DefaultValue=$NODEID+0x180", "DefaultValue=$NODEID+0x980", "11-bit"),
        ("DefaultValue=$NODEID+0x180", "DefaultValue=$NODEID+0x280", "not $NODEID+0x180"),
        ("DefaultValue=$NODEID+0x180", "DefaultValue=NODEID+0x180", "does not resolve"),
        ("ProductNumber=0x00010402", "ProductNumber=0x00010403", "ProductNumber"),
        ("14=0x2030\n", "14=0x2031\n", "0x2031 listed but has no section"),
        ("SupportedObjects=14", "SupportedObjects=13", "SupportedObjects=13"),
        ("3=0x1018\n", "3=0x1017\n", "0x1017 also listed"),
        ("NrOfRXPDO=4", "NrOfRXPDO=2", "NrOfRXPDO=2"),
        ("DataType=0x0008\nAccessType=rw\nDefaultValue=-3.1",
         "DataType=0x0008\nAccessType=ro\nDefaultValue=-3.1", "non-writable"),
        ("ParameterName=control_mode\nObjectType=0x7\nDataType=0x0005\nAccessType=rw\n"
         "DefaultValue=0x00", "ParameterName=control_mode\nObjectType=0x7\n"
         "DataType=0x0005\nAccessType=rw\nDefaultValue=zero", "could not read"),
        ("DefaultValue=-1\nLowLimit=-1", "DefaultValue=-129\nLowLimit=-1",
         "does not fit data type"),
        ("AccessType=const", "AccessType=readonly", "unknown AccessType"),
        ("[6502]", "[6502]\n[6502]", "section [6502] again"),
    ],
)
def test_validator_detects(tmp_path: Path, old: str, new: str, expect: str) -> None:
    problems = validate_eds(_broken(tmp_path, old, new))
    assert any(expect in p for p in problems), problems


def test_validator_detects_an_oversized_pdo(tmp_path: Path) -> None:
    text = (EDS_DIR / "marm_drive.eds").read_text(encoding="utf-8")
    text = text.replace("[1A00sub0]\nParameterName=Number of entries\nObjectType=0x7\n"
                        "DataType=0x0005\nAccessType=rw\nDefaultValue=0x11",
                        "[1A00sub0]\nParameterName=Number of entries\nObjectType=0x7\n"
                        "DataType=0x0005\nAccessType=rw\nDefaultValue=0x14")
    for sub in (0x12, 0x13, 0x14):  # three more REAL32: 52 + 12 = 64 bytes, still fine
        text = text.replace(f"[1A00sub{sub:X}]\nParameterName=Application object {sub}\n"
                            "ObjectType=0x7\nDataType=0x0007\nAccessType=rw\nDefaultValue=0x00000000",
                            f"[1A00sub{sub:X}]\nParameterName=Application object {sub}\n"
                            "ObjectType=0x7\nDataType=0x0007\nAccessType=rw\n"
                            "DefaultValue=0x20040120")
    path = tmp_path / "marm_drive.eds"
    path.write_text(text, encoding="utf-8")
    assert validate_eds(path) == []
    path.write_text(text.replace("DefaultValue=0x14", "DefaultValue=0x15", 1).replace(
        "[1A00sub15]\nParameterName=Application object 21\nObjectType=0x7\nDataType=0x0007"
        "\nAccessType=rw\nDefaultValue=0x00000000", "[1A00sub15]\nParameterName=Application "
        "object 21\nObjectType=0x7\nDataType=0x0007\nAccessType=rw\nDefaultValue=0x20070008"),
        encoding="utf-8")
    assert any("maps 65 bytes, more than 64" in p for p in validate_eds(path))


def test_validator_detects_wrong_identity(tmp_path: Path) -> None:
    path = _broken(tmp_path, "DefaultValue=0x00020192", "DefaultValue=0x00020193")
    problems = validate_eds(path, expected=doc_identities()["marm_drive.eds"])
    assert any("identity" in p and "0x00020193" in p for p in problems), problems


def test_validator_reports_missing_file(tmp_path: Path) -> None:
    assert validate_eds(tmp_path / "nope.eds") == [
        f"nope.eds: cannot parse: [Errno 2] No such file or directory: "
        f"'{tmp_path / 'nope.eds'}'"
    ]
