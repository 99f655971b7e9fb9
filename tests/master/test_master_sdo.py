"""SDO by name and by index against the emulated robot: round trips of every data type,
refusal before sending, device aborts, timeouts."""

from __future__ import annotations

import math
import struct
import time

import pytest
from master_helpers import Rig, Sniffer

from marmctl.errors import SdoAbortError, SdoTimeoutError, SdoValidationError, UnknownNodeError

USER_DATA = [
    ("bool_value", 1, [True, False, "on", "0"]),
    ("int8_value", 2, [-128, 127, "-5", "0x10"]),
    ("int16_value", 3, [-32768, 32767, "1234"]),
    ("int32_value", 4, [-(2**31), 2**31 - 1, "0x7fffffff"]),
    ("int64_value", 5, [-(2**63), 2**63 - 1, "-9000000000"]),
    ("uint8_value", 6, [0, 255, "0xff"]),
    ("uint16_value", 7, [65535, "0x1234"]),
    ("uint32_value", 8, [2**32 - 1, "0xDEADBEEF"]),
    ("uint64_value", 9, [2**64 - 1, "0x0123456789abcdef"]),
    ("real32_value", 10, [1.5, -3.25e-3, "2.5"]),
    ("real64_value", 11, [math.pi, -1e300, "1e-9"]),
    ("string_value", 12, ["x", "MARM joint drive 11, arm 1", ""]),
    ("octets_value", 13, [b"\x00\x01\xfe\xff", bytes(range(20)), "de ad be ef"]),
]


@pytest.mark.parametrize(("name", "sub", "values"), USER_DATA, ids=[u[0] for u in USER_DATA])
def test_every_data_type_round_trips(rig: Rig, name: str, sub: int, values: list) -> None:
    master = rig.master
    by_name = f"user_data.{name}"
    by_index = f"0x2030:{sub}"
    for i, value in enumerate(values):
        target = by_name if i % 2 == 0 else by_index
        written = master.sdo_write(21, target, value)
        assert master.sdo_read(21, by_name) == written
        assert master.sdo_read(21, by_index) == written
        if name == "real32_value":
            assert written == struct.unpack("<f", struct.pack("<f", float(written)))[0]


def test_standard_objects_by_name_and_index(rig: Rig) -> None:
    master = rig.master
    assert master.sdo_read(11, "Identity object.Vendor-ID") == 0x4D41524D
    assert master.sdo_read(11, "0x1018:2") == 0x00010402
    assert master.sdo_read(17, "identity object.product code") == 0x00020006
    assert master.sdo_read(11, "Manufacturer device name") == "MARM joint drive"  # segmented
    assert master.sdo_read(11, "statusword") == master.sdo_read(11, 0x6041)
    assert master.sdo_read(11, "Modes of operation") == -1
    master.sdo_write(11, "calibration.torque_sensor_gain", "1.25")
    assert master.sdo_read(11, "0x2011:2") == 1.25
    master.sdo_write(11, "0x2011:2", 1.0)
    infos = master.sdo_info(11)
    gain = next(i for i in infos if i.name == "calibration.torque_sensor_gain")
    assert (gain.address, gain.data_type, gain.access, gain.low, gain.high, gain.default,
            gain.stored, gain.pdo_mappable) == ("0x2011:2", "REAL32", "rw", 0.5, 2.0, 1.0,
                                                True, False)
    assert next(i for i in infos if i.name == "Statusword").pdo_mappable
    cob = next(i for i in master.sdo_info(31) if i.address == "0x1800:1")
    assert cob.default == 0x180 + 31
    assert gain.as_dict()["address"] == "0x2011:2"


def _sdo_requests(sniffer: Sniffer) -> list:
    return [m for m in sniffer.frames() if 0x600 < m.arbitration_id < 0x680]


@pytest.mark.parametrize(
    ("obj", "value", "message"),
    [
        ("calibration.torque_sensor_gain", 3.0,
         "node 11: calibration.torque_sensor_gain (0x2011:2, REAL32, rw) must be within "
         "0.5..2.0 per marm_drive.eds; got 3.0"),
        ("0x2011:2", "0.1", "must be within 0.5..2.0 per marm_drive.eds; got '0.1'"),
        ("Statusword", 6,
         "node 11: Statusword (0x6041, UNSIGNED16, ro) is read-only per marm_drive.eds; "
         "write refused"),
        ("Identity object.Vendor-ID", 1, "(0x1018:1, UNSIGNED32, ro) is read-only"),
        ("Manufacturer device name", "x", "(0x1008, VISIBLE_STRING, const) is read-only"),
        ("user_data.uint8_value", 256, "must fit UNSIGNED8 (0..255) per marm_drive.eds"),
        ("user_data.int16_value", "abc", "expects an integer"),
        ("Modes of operation", 11, "must be within -1..10 per marm_drive.eds; got 11"),
        ("control_mode", 0xDE, "must be within 0..221"),
        ("no_such_object", 1, "no object 'no_such_object' in marm_drive.eds"),
        ("0x2011:7", 1, "no sub-index 0x2011:7 in marm_drive.eds"),
    ],
)
def test_refused_before_anything_is_sent(rig: Rig, sniffer: Sniffer, obj: str,
                                         value: object, message: str) -> None:
    rig.master.sdo_read(11, "Statusword")  # the bus works
    time.sleep(0.01)
    assert _sdo_requests(sniffer)  # the sniffer sees SDO requests
    with pytest.raises(SdoValidationError) as info:
        rig.master.sdo_write(11, obj, value)
    assert message in str(info.value)
    time.sleep(0.02)
    assert _sdo_requests(sniffer) == []  # nothing was sent


def test_unknown_node_refused(rig: Rig, sniffer: Sniffer) -> None:
    with pytest.raises(UnknownNodeError, match="node 99 is not configured"):
        rig.master.sdo_read(99, "Statusword")
    assert _sdo_requests(sniffer) == []


def test_device_abort_carries_code_and_text(rig: Rig) -> None:
    with pytest.raises(SdoAbortError) as info:
        rig.master.sdo_write(11, "control_mode", 0x50)  # within the EDS range, not a mode
    error = info.value
    assert error.code == 0x06090030
    assert error.text == "Value range of parameter exceeded (only for write access)"
    assert error.node_id == 11
    assert "node 11: control_mode (0x2000, UNSIGNED8, rw): SDO abort 0x06090030 Value " \
           "range of parameter exceeded" in str(error)
    with pytest.raises(SdoAbortError) as info:
        rig.master.sdo_write(11, "Modes of operation", 5)  # PV: not supported
    assert info.value.code == 0x06090030
    with pytest.raises(SdoAbortError) as info:
        rig.master.sdo.read_raw(11, 0x2999, 0)  # raw access skips the EDS
    assert info.value.code == 0x06020000
    assert info.value.text == "Object does not exist in the object dictionary"


def test_timeout_is_a_typed_error(rig: Rig) -> None:
    rig.emulator.faults.sdo_timeout(12, 0x2011, 2)
    started = time.monotonic()
    with pytest.raises(SdoTimeoutError, match=r"node 12: calibration.torque_sensor_gain "
                                              r"\(0x2011:2, REAL32, rw\): no valid SDO "
                                              r"response within 0.3 s"):
        rig.master.sdo_read(12, "calibration.torque_sensor_gain")
    assert time.monotonic() - started < 1.0
    assert rig.master.sdo_read(12, "calibration.torque_sensor_offset_Nm") == 0.0
