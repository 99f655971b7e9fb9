"""Unit tests of the EDS model: addressing, value conversion, checks before sending."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import pytest

from marmctl.errors import SdoValidationError
from marmctl.od.dictionary import load_eds, parse_address
from marmctl.od.tables import DataType
from marmctl.od.values import decode, encode, to_python

EDS = Path(__file__).resolve().parents[2] / "eds"


@pytest.fixture(scope="module")
def drive():
    return load_eds(EDS / "marm_drive.eds")


@pytest.mark.parametrize(
    ("address", "index", "sub"),
    [
        ("Statusword", 0x6041, 0),
        ("statusword", 0x6041, 0),
        ("  STATUSWORD ", 0x6041, 0),
        ("Identity object.Vendor-ID", 0x1018, 1),
        ("identity object.vendor-id", 0x1018, 1),
        ("calibration.torque_sensor_gain", 0x2011, 2),
        ("0x6041", 0x6041, 0),
        ("0x2011:2", 0x2011, 2),
        ("0X2011:2", 0x2011, 2),
        ("0x1a00:0x11", 0x1A00, 0x11),
        ("0x1A00:17", 0x1A00, 17),
        ("0x1018", 0x1018, 0),
        (0x6041, 0x6041, 0),
        ((0x2030, 13), 0x2030, 13),
    ],
)
def test_resolve(drive, address, index, sub):
    entry = drive.resolve(address)
    assert (entry.index, entry.sub) == (index, sub)


def test_describe_and_address(drive):
    assert drive.resolve("0x2011:2").describe() == (
        "calibration.torque_sensor_gain (0x2011:2, REAL32, rw)"
    )
    assert drive.resolve("Statusword").describe() == "Statusword (0x6041, UNSIGNED16, ro)"


def test_unknown_names_suggest(drive):
    with pytest.raises(SdoValidationError, match="did you mean 'Statusword'"):
        drive.resolve("statuswrd")
    with pytest.raises(SdoValidationError, match=r"ARRAY/RECORD 0x2002.*gains\.gain_1"):
        drive.resolve("gains")
    with pytest.raises(SdoValidationError, match=r"no sub-index 0x2011:9 in marm_drive\.eds"):
        drive.resolve("0x2011:9")
    with pytest.raises(SdoValidationError, match="no object 0x2999"):
        drive.resolve("0x2999")


def test_parse_address():
    assert parse_address("0x2011:2") == (0x2011, 2)
    assert parse_address("0x6041") == (0x6041, 0)
    assert parse_address("Statusword") is None


def test_limits_include_real32(drive):
    gain = drive.resolve("calibration.torque_sensor_gain")
    assert (gain.low, gain.high) == (0.5, 2.0)  # canopen drops these
    with pytest.raises(SdoValidationError) as info:
        drive.check_write(gain, 3.0)
    assert str(info.value) == (
        "calibration.torque_sensor_gain (0x2011:2, REAL32, rw) must be within 0.5..2.0 "
        "per marm_drive.eds; got 3.0"
    )
    assert drive.check_write(gain, "1.5") == (1.5, struct.pack("<f", 1.5))


def test_read_only_refused(drive):
    with pytest.raises(SdoValidationError, match=r"Statusword \(0x6041, UNSIGNED16, ro\) "
                                                 r"is read-only per marm_drive.eds"):
        drive.check_write(drive.resolve("Statusword"), 1)
    with pytest.raises(SdoValidationError, match=r"const.*read-only"):
        drive.check_write(drive.resolve("Manufacturer device name"), "x")


def test_type_ranges(drive):
    u8 = drive.resolve("user_data.uint8_value")
    with pytest.raises(SdoValidationError, match=r"must fit UNSIGNED8 \(0..255\)"):
        to_python(u8, 256)
    with pytest.raises(SdoValidationError, match="must fit UNSIGNED8"):
        to_python(u8, -1)
    i8 = drive.resolve("user_data.int8_value")
    assert to_python(i8, "-128") == -128
    with pytest.raises(SdoValidationError, match="INTEGER8"):
        to_python(i8, 128)
    u64 = drive.resolve("user_data.uint64_value")
    assert to_python(u64, "0xFFFFFFFFFFFFFFFF") == 2**64 - 1
    with pytest.raises(SdoValidationError):
        to_python(u64, 2**64)
    r32 = drive.resolve("user_data.real32_value")
    with pytest.raises(SdoValidationError, match="REAL32"):
        to_python(r32, 1e39)
    mode = drive.resolve("Modes of operation")  # INTEGER8 with EDS limits -1..10
    with pytest.raises(SdoValidationError, match=r"within -1..10"):
        to_python(mode, 11)


@pytest.mark.parametrize(
    ("text", "value"),
    [("true", True), ("False", False), ("1", True), ("0", False), ("on", True),
     ("OFF", False), (True, True), (0, False)],
)
def test_boolean_parsing(drive, text, value):
    assert to_python(drive.resolve("user_data.bool_value"), text) is value


def test_integer_and_float_parsing(drive):
    u32 = drive.resolve("user_data.uint32_value")
    assert to_python(u32, "0x10") == 16
    assert to_python(u32, "010") == 10
    assert to_python(u32, 7.0) == 7
    with pytest.raises(SdoValidationError, match="expects an integer"):
        to_python(u32, 7.5)
    with pytest.raises(SdoValidationError, match="expects an integer"):
        to_python(u32, "seven")
    r64 = drive.resolve("user_data.real64_value")
    assert to_python(r64, "-2.5e3") == -2500.0
    assert to_python(r64, "0x10") == 16.0
    assert math.isinf(to_python(r64, "inf"))  # no limits: allowed


def test_strings(drive):
    s = drive.resolve("user_data.string_value")
    assert to_python(s, "hello") == "hello"
    with pytest.raises(SdoValidationError, match="printable ASCII"):
        to_python(s, "héllo")
    o = drive.resolve("user_data.octets_value")
    assert to_python(o, "01 02 ff") == b"\x01\x02\xff"
    assert to_python(o, b"\x00") == b"\x00"
    with pytest.raises(SdoValidationError, match="hex"):
        to_python(o, "zz")


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("bool_value", True), ("int8_value", -5), ("int16_value", -30000),
        ("int32_value", -(2**31)), ("int64_value", -(2**63)), ("uint8_value", 255),
        ("uint16_value", 65535), ("uint32_value", 2**32 - 1), ("uint64_value", 2**64 - 1),
        ("real32_value", 1.5), ("real64_value", math.pi), ("string_value", "MARM drive 11"),
        ("octets_value", bytes(range(10))),
    ],
)
def test_encode_decode_round_trip(drive, name, value):
    entry = drive.resolve(f"user_data.{name}")
    assert decode(entry, encode(entry, to_python(entry, value))) == value


def test_decode_truncates_and_refuses_short(drive):
    u8 = drive.resolve("user_data.uint8_value")
    assert decode(u8, b"\x07\x00\x00\x00") == 7
    with pytest.raises(SdoValidationError, match="needs 2"):
        decode(drive.resolve("user_data.uint16_value"), b"\x01")


def test_identity_and_nodeid_defaults(drive):
    assert drive.identity is not None
    assert drive.identity.vendor_id == 0x4D41524D
    assert drive.identity.product_code == 0x00010402
    assert drive.default_int(0x1800, 1, 11) == 0x18B
    assert drive.default_int(0x1014, 0, 31) == 0x80 + 31


def test_data_type_properties():
    assert DataType.REAL32.struct_format == "f"
    assert DataType.UNSIGNED24.struct_format is None
    assert DataType.INTEGER16.int_range() == (-32768, 32767)
    assert DataType.VISIBLE_STRING.is_string


def test_every_eds_loads():
    for path in sorted(EDS.glob("*.eds")):
        od = load_eds(path)
        assert od.identity is not None, path
        assert len(od) > 20
