"""The object-dictionary reader on the project's corpus of real-world constructs, entry by
entry against canopen's ``import_od`` (tests/od/corpus: files written from the CiA 306
rules, not vendors' files)."""

from __future__ import annotations

import io
import logging
from pathlib import Path
from typing import Any

import canopen
import pytest

from marmctl.errors import DcfError, SdoValidationError
from marmctl.od.dcf import read_dcf
from marmctl.od.dictionary import EdsDictionary, ObjectEntry
from marmctl.od.tables import DataType
from marmctl.od.values import resolve_value, to_python

CORPUS = Path(__file__).resolve().parent / "corpus"
PROFILE = CORPUS / "profile_ds301.eds"
SERVO = CORPUS / "vendor_servo.eds"
SENSOR = CORPUS / "sensor_latin1.eds"
DCF = CORPUS / "servo_node.dcf"
NODE = 5


def canopen_od(text: str, suffix: str = ".eds", node_id: int | None = NODE) -> Any:
    """canopen's reading of ``text`` (a file-like object, so that the encoding is ours)."""
    source = io.StringIO(text)
    source.name = f"corpus{suffix}"
    logging.getLogger("canopen.objectdictionary.eds").setLevel(logging.ERROR)
    return canopen.objectdictionary.import_od(source, node_id=node_id)


def canopen_vars(od: Any) -> dict[tuple[int, int], Any]:
    """Every variable canopen holds, CompactSubObj members included (canopen creates them
    on access), by (index, sub); the DummyUsage type "objects" left out."""
    found: dict[tuple[int, int], Any] = {}
    for obj in od.values():
        if obj.index < 0x1000:
            continue
        if isinstance(obj, canopen.objectdictionary.ODVariable):
            found[(obj.index, 0)] = obj
            continue
        for var in obj.values():
            found[(obj.index, var.subindex)] = var
    return found


def assert_same_as_canopen(ours: EdsDictionary, od: Any) -> None:
    theirs = canopen_vars(od)
    for key, var in theirs.items():
        entry = ours.get(*key)
        assert entry is not None, f"0x{key[0]:04X}:{key[1]} lost"
        parent = var.parent
        expect = var.name if isinstance(parent, canopen.ObjectDictionary) else \
            f"{parent.name}.{var.name}"
        assert entry.name == expect
        assert int(entry.data_type) == var.data_type or (
            entry.data_type is DataType.DOMAIN and var.data_type not in iter(DataType)), key
        if key[1] != 0 or not isinstance(parent, canopen.objectdictionary.ODArray):
            assert entry.access == var.access_type, key
        assert entry.pdo_mappable == var.pdo_mappable, key
        if var.default is not None:
            ours_default = entry.default_for(NODE)
            if entry.data_type.is_signed and entry.data_type.bits:
                # canopen reads a signed default in hex as unsigned: ours is signed
                mask = (1 << entry.data_type.bits) - 1
                assert ours_default & mask == var.default & mask, key
            else:
                assert ours_default == var.default, key
        # canopen reads a REAL32 limit in hex as the integer bit pattern: ours is the float
        if var.min is not None and not entry.data_type.is_float:
            assert entry.limits_for(NODE)[0] == var.min, key
        if var.max is not None and not entry.data_type.is_float:
            assert entry.limits_for(NODE)[1] == var.max, key


# --- entry by entry -------------------------------------------------------------------


def test_profile_reads_every_entry_canopen_reads() -> None:
    ours = EdsDictionary(PROFILE)
    od = canopen_od(PROFILE.read_text(encoding="utf-8"))
    assert_same_as_canopen(ours, od)
    assert ours.warnings == []


def test_compact_sub_obj_arrays_are_there_in_full() -> None:
    ours = EdsDictionary(PROFILE)
    od = canopen_od(PROFILE.read_text(encoding="utf-8"))
    for index, count in ((0x1003, 8), (0x1016, 4), (0x2110, 16)):
        zero = ours.get(index, 0)
        assert zero is not None and zero.access == "ro" and zero.default_for(NODE) == count
        for sub in range(1, count + 1):
            entry = ours.get(index, sub)
            assert entry is not None, f"0x{index:04X}:{sub}"
            var = od[index][sub]  # canopen creates the member on access
            assert entry.name == f"{od[index].name}.{var.name}"
            assert int(entry.data_type) == var.data_type
            assert entry.access == var.access_type
        assert ours.get(index, count + 1) is None
    # the names of [1003Name], then canopen's naming of the rest
    assert ours.resolve("Pre-defined error field.Second error").address == "0x1003:2"
    assert ours.resolve("0x1016:4").name == "Consumer heartbeat time.Consumer heartbeat time_4"
    # the limits of the array hold for every member
    entry = ours.resolve("0x2110:16")
    assert entry.limits_for(None) == (-1000, 1000)
    with pytest.raises(SdoValidationError, match=r"within -1000\.\.1000"):
        to_python(entry, 1001)


def test_nodeid_arithmetic_in_both_orders() -> None:
    ours = EdsDictionary(PROFILE)
    for address, base in (("0x1400:1", 0x200), ("0x1401:1", 0x300),
                          ("0x1402:1", 0x80000400), ("0x1403:1", 0x80000500),
                          ("0x1014", 0x80), ("0x1800:1", 0x180)):
        assert ours.resolve(address).default_for(NODE) == base + NODE, address
    assert resolve_value("0x180 + $NODEID", 3) == 0x183
    assert resolve_value("$nodeid+0x180", 3) == 0x183
    with pytest.raises(ValueError, match="needs a node id"):
        resolve_value("$NODEID+0x180")
    # a float where an integer belongs (a DCF of another device): the file's terms, not
    # int()'s "invalid literal for int() with base 0"
    for text in ("75.5", "$NODEID+0x1.8"):
        with pytest.raises(ValueError, match=r"is not an integer \(decimal, 0x hex"):
            resolve_value(text, 3)


def test_pdo_mapping_written_0x1_is_mappable() -> None:
    ours = EdsDictionary(PROFILE)
    assert ours.resolve("0x6000:1").pdo_mappable  # PDOMapping=0x1
    assert ours.resolve("0x1001").pdo_mappable  # PDOMapping=0x1
    assert not ours.resolve("0x1017").pdo_mappable  # PDOMapping=0
    mapping = ours.default_pdo_mapping(0x1600)
    assert mapping is not None
    first = mapping[0].entry
    assert first is not None and first.address == "0x6200:1"
    assert mapping[1].entry is None and mapping[1].bits == 8  # Dummy0005


def test_sub0_spelled_with_a_capital_s() -> None:
    ours = EdsDictionary(PROFILE)
    assert ours.resolve("Identity.max sub-index").address == "0x1018:0"
    assert ours.identity is not None and ours.identity.vendor_id == 0xC0D


def test_an_ambiguous_name_is_refused_with_the_candidates() -> None:
    ours = EdsDictionary(PROFILE)
    with pytest.raises(SdoValidationError) as caught:
        ours.resolve("RPDO communication parameter.COB-ID used by RPDO")
    text = str(caught.value)
    assert "did you mean 0x1400:1 or 0x1401:1 or 0x1402:1 or 0x1403:1?" in text
    # canopen resolves the name silently to the last one
    od = canopen_od(PROFILE.read_text(encoding="utf-8"))
    assert od["RPDO communication parameter"].index == 0x1403


def test_utf8_bom_unknown_types_and_hex_limits() -> None:
    data = SERVO.read_bytes()
    assert data.startswith(b"\xef\xbb\xbf")
    with pytest.raises(Exception):  # noqa: B017 - canopen trips over the BOM
        canopen.objectdictionary.import_od(str(SERVO), node_id=NODE)
    ours = EdsDictionary(SERVO)
    assert_same_as_canopen(ours, canopen_od(data[3:].decode("utf-8")))
    assert ours.ini.encoding == "utf-8-sig"
    unknown = ours.resolve("Tuning record")
    assert unknown.data_type is DataType.DOMAIN
    assert any("0x0040" in w and "DOMAIN" in w for w in ours.warnings)
    assert ours.resolve("Last service").data_type is DataType.TIME_OF_DAY
    # REAL32 limits in hex (canopen drops them): 0x42C80000 is 100.0
    temperature = ours.resolve("Motor temperature limit")
    assert (temperature.low, temperature.high) == (0.0, 100.0)
    with pytest.raises(SdoValidationError, match=r"within 0.0..100.0"):
        to_python(temperature, 100.5)
    # two's complement hex for a signed type
    gain = ours.resolve("Gain scale")
    assert gain.default_for(NODE) == -1 and (gain.low, gain.high) == (-32768, 32767)


def test_limits_with_nodeid() -> None:
    ours = EdsDictionary(SERVO)
    emcy = ours.resolve("COB-ID EMCY")
    assert (emcy.low, emcy.high) == (None, None)  # per node: canopen drops them
    assert emcy.limits_for(NODE) == (0x80 + NODE, 0x800000FF + NODE)
    with pytest.raises(SdoValidationError, match="within"):
        to_python(emcy, 0x80, node_id=NODE)
    assert to_python(emcy, 0x80 + NODE, node_id=NODE) == 0x85


def test_latin1_duplicate_key_and_empty_vendor_number() -> None:
    data = SENSOR.read_bytes()
    with pytest.raises(UnicodeDecodeError):
        data.decode("utf-8")
    ours = EdsDictionary(SENSOR)
    assert ours.ini.encoding == "latin-1"
    text = data.decode("latin-1")
    # canopen refuses the duplicate key and the empty VendorNumber: compare with the file
    # as it would read without them (the later DefaultValue is the one kept)
    cleaned = text.replace("DefaultValue=60.0\n", "").replace("VendorNumber=\n", "")
    assert_same_as_canopen(ours, canopen_od(cleaned))
    assert ours.resolve("Seuil d'alarme").default_for(NODE) == 70.0
    assert ours.resolve("Température mesurée").limits_for(None) == (-40.0, 125.5)
    assert any("DefaultValue again" in w and ":130:" in w for w in ours.warnings)
    assert any("Latin-1" in w for w in ours.warnings)


def test_the_marm_files_read_as_canopen_reads_them() -> None:
    for path in sorted((CORPUS.parent.parent.parent / "eds").glob("*.eds")):
        ours = EdsDictionary(path)
        assert_same_as_canopen(ours, canopen_od(path.read_text(encoding="utf-8")))


def test_not_ini_is_an_error_not_a_traceback(tmp_path: Path) -> None:
    bad = tmp_path / "bad.eds"
    bad.write_text("hello\n[1000]\n")
    with pytest.raises(ValueError, match=r"bad.eds:1: not an EDS/DCF file"):
        EdsDictionary(bad)
    bad.write_text("[1000]\nParameterName=x\nObjectType=0x7\n")  # no DataType
    with pytest.raises(ValueError, match="cannot be read as CiA 306"):
        EdsDictionary(bad)


# --- DCF ------------------------------------------------------------------------------


def test_dcf_without_nodeid_needs_the_node() -> None:
    with pytest.raises(DcfError, match=r"\[1014\].*no NodeID: give the node \(--node N\)"):
        read_dcf(DCF)
    dcf = read_dcf(DCF, EdsDictionary(SERVO), node_id=7)
    assert dcf.node_id is None and dcf.node_name == "servo_left"
    assert dcf.values[(0x1014, 0)] == 0x87
    assert dcf.values[(0x1800, 1)] == 0x187
    assert dcf.values[(0x2000, 0)] == 75.5
    assert dcf.values[(0x2003, 0)] == -2  # canopen reads 0xFFFE as 65534
    assert (0x6085, 0) not in dcf.values
    assert dcf.warnings == ("servo_node.dcf: [6085] ParameterValue is empty: skipped",)
    od = canopen_od(DCF.read_text(encoding="utf-8"), ".dcf", node_id=7)
    for key, value in dcf.values.items():
        var = od[key[0]] if key[1] == 0 else od[key[0]][key[1]]
        if var.data_type not in (DataType.INTEGER16,):
            assert var.value == value, key
    assert od[0x6085].value is None  # canopen skips the empty value too


def test_dcf_values_are_in_the_dictionary_of_the_dcf() -> None:
    dictionary = EdsDictionary(DCF)
    entry: ObjectEntry = dictionary.resolve("Producer heartbeat time")
    assert entry.value_text == "250" and entry.value_for(None) == 250
    assert dictionary.resolve("COB-ID EMCY").value_for(9) == 0x89


def test_compact_array_values_round_trip_through_a_dcf(tmp_path: Path) -> None:
    from marmctl.od.dcf import render_dcf

    eds = EdsDictionary(PROFILE)
    values = {(0x2110, 5): -7, (0x2110, 16): 999, (0x1016, 2): 0x00050064,
              (0x1017, 0): 150}
    text, written, omitted = render_dcf(eds, NODE, values, file_name="node_5.dcf")
    assert (written, omitted) == (4, ())
    assert "[2110Value]\nNrOfEntries=2\n5=-7\n16=999\n" in text
    path = tmp_path / "node_5.dcf"
    path.write_text(text)
    dcf = read_dcf(path, eds)
    assert dcf.node_id == NODE and dcf.values == values
    assert EdsDictionary(path).get(0x2110, 5).value_for(NODE) == -7  # type: ignore[union-attr]
    path.write_text(text.replace("16=999", "16=1001"))
    dcf = read_dcf(path, eds)  # read as written; the limits are the load's business
    assert dcf.values[(0x2110, 16)] == 1001
    path.write_text(text.replace("16=999", "16=x"))
    with pytest.raises(DcfError, match=r"\[2110Value\] \[16\] ParameterValue='x'"):
        read_dcf(path, eds)
