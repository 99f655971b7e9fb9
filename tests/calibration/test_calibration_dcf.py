"""DCF writing and reading: the CiA 306 content, and canopen reads what we write."""

from __future__ import annotations

import configparser
import datetime as dt
import math
from pathlib import Path
from typing import Any

import canopen
import pytest

from marmctl.calibration.dcf import write_dcf
from marmctl.errors import DcfError
from marmctl.od.check import validate_eds
from marmctl.od.dcf import (
    COMMISSIONING,
    check_identity,
    format_value,
    parse_value,
    read_dcf,
    sha256_file,
    values_equal,
)
from marmctl.od.dictionary import EdsDictionary, load_eds

ROOT = Path(__file__).resolve().parents[2]
DRIVE = load_eds(ROOT / "eds" / "marm_drive.eds")
FT6 = load_eds(ROOT / "eds" / "marm_ft6.eds")
NODE = 11


def live_values(dictionary: EdsDictionary, node: int) -> dict[tuple[int, int], Any]:
    """What a node fresh from the factory reads: the defaults, $NODEID resolved."""
    values = {}
    for entry in dictionary:
        value = entry.default_for(node)
        if value is not None and entry.readable:
            values[(entry.index, entry.sub)] = value
    values[(0x1018, 4)] = 0x4D000000 + node
    return values


EDITED: dict[tuple[int, int], Any] = {
    (0x2011, 1): -0.0123,  # encoder_offset_rad
    (0x2011, 2): 1.25,  # torque_sensor_gain
    (0x2011, 4): -250,  # INTEGER16, negative
    (0x2011, 5): 1 << 20,  # UNSIGNED32
    (0x6060, 0): -1,  # INTEGER8 (canopen's exporter writes 0x-1 here)
    (0x2030, 1): True,
    (0x2030, 2): -128,
    (0x2030, 5): -(1 << 63),
    (0x2030, 9): (1 << 64) - 1,
    (0x2030, 10): 0.1,
    (0x2030, 11): math.pi,
    (0x2030, 12): "calibrated by pytest",
    (0x2030, 13): b"\x00\x01\xfe\xff",
}


@pytest.fixture
def dcf_path(tmp_path: Path) -> Path:
    values = live_values(DRIVE, NODE) | EDITED
    path = tmp_path / "node_11.dcf"
    write_dcf(path, DRIVE, NODE, values, node_name="arm1_joint1", network_name="MARM",
              now=dt.datetime(2025, 1, 14, 10, 30))
    return path


def test_dcf_has_the_cia306_content(dcf_path: Path) -> None:
    raw = configparser.RawConfigParser(inline_comment_prefixes=(";",))
    raw.optionxform = str  # type: ignore[assignment,method-assign]
    raw.read(dcf_path)
    assert raw.has_section("DeviceComissioning")  # the real CiA 306 spelling
    assert not raw.has_section("DeviceCommissioning")
    assert dict(raw.items(COMMISSIONING)) == {
        "NodeID": "11", "NodeName": "arm1_joint1", "Baudrate": "1000", "NetNumber": "1",
        "NetworkName": "MARM", "CANopenManager": "0", "LSS_SerialNumber": "0x4D00000B"}
    assert raw.get("FileInfo", "FileName") == "node_11.dcf"
    assert raw.get("FileInfo", "LastEDS") == "marm_drive.eds"
    assert raw.get("FileInfo", "ModificationTime") == "10:30AM"
    assert raw.get("FileInfo", "ModificationDate") == "01-14-2025"
    # the live value in ParameterValue, the EDS default kept in DefaultValue
    assert raw.get("2011sub2", "DefaultValue") == "1.0"
    assert raw.get("2011sub2", "ParameterValue") == "1.25"
    assert raw.get("2011sub2", "LowLimit") == "0.5"  # canopen's exporter drops these
    assert raw.get("2011sub2", "ParameterStore") == "1"
    assert raw.get("1014", "DefaultValue") == "$NODEID+0x80"
    assert raw.get("1014", "ParameterValue") == "0x0000008B"
    assert raw.get("6060", "ParameterValue") == "-1"  # signed: always decimal
    assert raw.get("2030subA", "ParameterValue") == "0.1"  # shortest REAL32 text
    assert raw.get("2030subD", "ParameterValue") == "0001FEFF"
    assert not raw.has_option("2011", "ParameterValue")  # a RECORD header has no value


def test_dcf_is_still_a_valid_eds(dcf_path: Path) -> None:
    assert validate_eds(dcf_path) == []


def test_read_dcf_returns_the_values_written(dcf_path: Path) -> None:
    dcf = read_dcf(dcf_path, DRIVE)
    assert dcf.node_id == NODE and dcf.node_name == "arm1_joint1"
    assert dcf.baudrate_kbit == 1000
    assert dcf.sha256 == sha256_file(dcf_path)
    assert dcf.last_eds == "marm_drive.eds"
    assert (dcf.vendor_id, dcf.product_code) == (0x4D41524D, 0x00010402)
    written = live_values(DRIVE, NODE) | EDITED
    assert set(dcf.values) == set(written)
    for key, value in written.items():
        entry = DRIVE.get(*key)
        assert entry is not None
        assert values_equal(entry, dcf.values[key], value), (key, dcf.values[key], value)
    assert dcf.values[(0x2030, 12)] == "calibrated by pytest"
    assert dcf.values[(0x2030, 13)] == b"\x00\x01\xfe\xff"
    assert dcf.values[(0x2030, 5)] == -(1 << 63)
    assert dcf.unknown == ()


def test_read_dcf_without_an_eds_uses_the_dcf_types(dcf_path: Path) -> None:
    assert read_dcf(dcf_path).values == read_dcf(dcf_path, DRIVE).values


def test_canopen_import_od_reads_the_live_values(dcf_path: Path) -> None:
    od = canopen.objectdictionary.import_od(str(dcf_path))  # node id from the DCF
    assert od.node_id == NODE
    assert od.bitrate == 1_000_000
    assert od[0x2011][2].value == pytest.approx(1.25)
    assert od[0x2011][2].default == pytest.approx(1.0)
    assert od[0x2011][1].value == pytest.approx(-0.0123)
    assert od[0x2011][4].value == -250
    assert od[0x6060].value == -1
    assert od[0x2030][12].value == "calibrated by pytest"
    assert od[0x2030][13].value == b"\x00\x01\xfe\xff"
    assert od[0x1014].value == 0x8B
    assert od[0x1014].default == 0x8B  # $NODEID resolved with the DCF's NodeID
    assert od[0x2011][2].storage_location == "PERSIST_APP"


def test_canopen_exporter_is_not_good_enough() -> None:
    """Why dcf.py writes the file itself (canopen 2.4.1): a negative value comes back
    as nothing. If this starts failing, canopen was fixed: reconsider export_od."""
    import io

    od = canopen.objectdictionary.import_od(str(DRIVE.path), node_id=NODE)
    od[0x6060].value = -1
    buffer = io.StringIO()
    canopen.objectdictionary.export_od(od, buffer, doc_type="dcf")
    assert "ParameterValue=0x-1" in buffer.getvalue()
    assert "NodeID" not in buffer.getvalue()  # od.node_id is not set by import_od


def test_dollar_nodeid_and_twos_complement_in_parameter_value(tmp_path: Path) -> None:
    path = tmp_path / "x.dcf"
    write_dcf(path, DRIVE, NODE, live_values(DRIVE, NODE))
    text = path.read_text()
    text = text.replace("ParameterValue=0x0000008B", "ParameterValue=$NODEID+0x80")
    path.write_text(text)
    assert read_dcf(path, DRIVE).values[(0x1014, 0)] == 0x8B
    assert read_dcf(path, DRIVE, node_id=12).values[(0x1014, 0)] == 0x8C
    entry = DRIVE.get(0x2011, 4)
    assert entry is not None
    assert parse_value(entry, "0xFF06", None) == -250  # INTEGER16 written in hex
    assert parse_value(entry, "-250", None) == -250
    with pytest.raises(ValueError, match="does not fit"):
        parse_value(entry, "40000", None)


def test_unrepresentable_string_gets_no_parameter_value(tmp_path: Path) -> None:
    path = tmp_path / "x.dcf"
    values = live_values(DRIVE, NODE) | {(0x2030, 12): "a ; comment"}
    result = write_dcf(path, DRIVE, NODE, values)
    assert ((0x2030, 12), "the string cannot be written exactly in INI") in result.omitted
    assert (0x2030, 12) not in read_dcf(path, DRIVE).values
    assert "; no ParameterValue for 0x2030:12" in path.read_text()
    entry = DRIVE.get(0x2030, 12)
    assert entry is not None
    assert format_value(entry, " padded") is None
    assert format_value(entry, "two\nlines") is None


def test_unread_entries_are_listed_on_one_comment_line_each(tmp_path: Path) -> None:
    path = tmp_path / "x.dcf"
    values = live_values(DRIVE, NODE)
    del values[(0x1003, 1)]
    write_dcf(path, DRIVE, NODE, values, unread={(0x1003, 1): "SDO abort\n0x08000024"})
    text = path.read_text()
    assert "; no ParameterValue for 0x1003:1: not read: SDO abort 0x08000024\n" in text
    assert (0x1003, 1) not in read_dcf(path, DRIVE).values


def test_real32_text_round_trips_every_float32() -> None:
    entry = DRIVE.get(0x2011, 2)
    assert entry is not None
    for value in (0.1, 1.1, -3.1, 6.2831853, 1e-30, 3.4028234e38, 123456.789, 0.0, -0.0):
        text = format_value(entry, value)
        assert text is not None
        assert values_equal(entry, float(text), value), (value, text)
        assert len(text) <= 16
    assert format_value(entry, float("nan")) == "nan"
    assert values_equal(entry, float("nan"), float("nan"))
    assert not values_equal(entry, 1.0, "1.0")


def test_write_is_atomic_and_replaces_an_old_file(tmp_path: Path) -> None:
    path = tmp_path / "node_11.dcf"
    path.write_text("old")
    result = write_dcf(path, DRIVE, NODE, live_values(DRIVE, NODE))
    assert result.sha256 == sha256_file(path)
    assert [p.name for p in tmp_path.iterdir()] == ["node_11.dcf"]  # no temporary left


def test_bad_parameter_value_names_the_section(tmp_path: Path, dcf_path: Path) -> None:
    text = dcf_path.read_text().replace("ParameterValue=1.25", "ParameterValue=fast")
    bad = tmp_path / "bad.dcf"
    bad.write_text(text)
    with pytest.raises(DcfError, match=r"\[2011sub2\] ParameterValue='fast'"):
        read_dcf(bad, DRIVE)


def test_bad_node_id_and_not_ini(tmp_path: Path, dcf_path: Path) -> None:
    bad = tmp_path / "bad.dcf"
    bad.write_text(dcf_path.read_text().replace("NodeID=11", "NodeID=eleven"))
    with pytest.raises(DcfError, match="NodeID='eleven'"):
        read_dcf(bad, DRIVE)
    bad.write_text("this is not an ini file\n")
    with pytest.raises(DcfError, match="not an EDS/DCF file"):
        read_dcf(bad, DRIVE)


def test_entries_the_eds_lacks_are_reported(tmp_path: Path, dcf_path: Path) -> None:
    extra = tmp_path / "extra.dcf"
    extra.write_text(dcf_path.read_text() + "\n[2FFF]\nParameterName=mystery\n"
                     "ObjectType=0x7\nDataType=0x0007\nAccessType=rw\nDefaultValue=0\n"
                     "ParameterValue=7\nPDOMapping=0\n")
    dcf = read_dcf(extra, DRIVE)
    assert [(u.index, u.sub, u.text) for u in dcf.unknown] == [(0x2FFF, 0, "7")]


def test_a_drive_dcf_is_refused_for_an_ft6(dcf_path: Path) -> None:
    check_identity(read_dcf(dcf_path, DRIVE), DRIVE, NODE)
    with pytest.raises(DcfError, match="product code 0x00010402 but node 17"):
        check_identity(read_dcf(dcf_path, FT6), FT6, 17)


def test_node_id_outside_range_is_refused(tmp_path: Path) -> None:
    with pytest.raises(DcfError, match=r"outside 1\.\.127"):
        write_dcf(tmp_path / "x.dcf", DRIVE, 0, {})
