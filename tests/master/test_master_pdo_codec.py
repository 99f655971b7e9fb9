"""Unit tests of the compiled PDO codecs."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest

from marmctl.errors import PdoError
from marmctl.master.od import load_eds
from marmctl.master.pdo import (
    PdoDirection,
    compile_default_pdo,
    compile_pdo,
    configure_pdo,
    fd_length,
)

EDS = Path(__file__).resolve().parents[2] / "eds"


@pytest.fixture(scope="module")
def drive():
    return load_eds(EDS / "marm_drive.eds")


def test_fd_lengths():
    assert [fd_length(n) for n in (0, 5, 8, 9, 13, 27, 37, 44, 52, 64)] == [
        0, 5, 8, 12, 16, 32, 48, 48, 64, 64]
    with pytest.raises(PdoError):
        fd_length(65)


def test_drive_default_mapping(drive):
    tpdo = compile_default_pdo(drive, 11, PdoDirection.TPDO)
    rpdo = compile_default_pdo(drive, 11, PdoDirection.RPDO)
    assert tpdo is not None and rpdo is not None
    assert (tpdo.cob_id, tpdo.size, tpdo.frame_length) == (0x18B, 52, 64)
    assert (rpdo.cob_id, rpdo.size, rpdo.frame_length) == (0x20B, 37, 48)
    assert tpdo.names[0] == "Statusword"
    assert tpdo.names[-1] == "Error register"
    assert rpdo.names[:3] == ("Controlword", "control_mode", "brake_command")
    assert rpdo.field("controlword") == 0
    assert rpdo.field("0x2002:1") == 6
    assert rpdo.field((0x2008, 0)) == 11
    with pytest.raises(PdoError, match="not mapped"):
        rpdo.field("Statusword")


def test_pack_unpack_round_trip(drive):
    tpdo = compile_default_pdo(drive, 12, PdoDirection.TPDO)
    assert tpdo is not None
    values = [0x0627, 8, 0x3B, *[float(i) for i in range(8)], 0x0400, 1, 0.5, 0.25, 0.125, 0]
    frame = tpdo.pack(*values)
    assert len(frame) == 64 and frame[52:] == bytes(12)
    assert tpdo.unpack(frame) == tuple(values)
    assert tpdo.decode_dict(frame)["measurements.torque_Nm"] == 4.0
    # little endian, mapping order
    assert frame[:2] == struct.pack("<H", 0x0627)
    with pytest.raises(struct.error):
        tpdo.unpack(frame[:40])


def test_rpdo_defaults(drive):
    rpdo = compile_default_pdo(drive, 11, PdoDirection.RPDO)
    assert rpdo is not None
    assert rpdo.defaults() == [0, 0, 0, 0.0, 0.0, 0.0, 200.0, 0.0, 10.0, 0.0, 0.0, 0]
    assert len(rpdo.pack(*rpdo.defaults())) == 48


def test_sensor_classes_have_no_rpdo():
    for name, size, length in (("marm_ft6", 27, 32), ("marm_imu", 44, 48),
                               ("marm_power_board", 26, 32)):
        od = load_eds(EDS / f"{name}.eds")
        tpdo = compile_default_pdo(od, 17, PdoDirection.TPDO)
        assert tpdo is not None and (tpdo.size, tpdo.frame_length) == (size, length)
        assert compile_default_pdo(od, 17, PdoDirection.RPDO) is None


def test_custom_mapping(drive):
    codec = compile_default_pdo(drive, 11, PdoDirection.RPDO,
                                objects=["Controlword", "Target position", "0x2003:1"])
    assert codec is not None and codec.size == 10 and codec.frame_length == 12
    assert codec.map_values() == [0x60400010, 0x607A0020, 0x20030120]
    with pytest.raises(PdoError, match="read-only"):
        compile_default_pdo(drive, 11, PdoDirection.RPDO, objects=["Statusword"])
    with pytest.raises(PdoError, match="not PDO-mappable"):
        compile_default_pdo(drive, 11, PdoDirection.TPDO, objects=["Device type"])
    with pytest.raises(PdoError, match="no object"):
        compile_default_pdo(drive, 11, PdoDirection.TPDO, objects=["nope"])


def test_classic_can_limit(drive):
    mapping = drive.default_pdo_mapping(0x1A00)
    assert mapping is not None
    with pytest.raises(PdoError, match="8-byte classic CAN"):
        compile_pdo(11, PdoDirection.TPDO, 0x18B, mapping, fd=False)
    small = compile_pdo(11, PdoDirection.TPDO, 0x18B, mapping[:2], fd=False)
    assert small.frame_length == 3


def test_configure_pdo_sequence(drive):
    codec = compile_default_pdo(drive, 11, PdoDirection.RPDO,
                                objects=["Controlword", "control_mode"])
    assert codec is not None
    writes: list[tuple[int, int, int, int]] = []
    configure_pdo(lambda i, s, v, n: writes.append((i, s, v, n)), codec)
    assert writes == [
        (0x1400, 1, 0x8000020B, 4),
        (0x1600, 0, 0, 1),
        (0x1600, 1, 0x60400010, 4),
        (0x1600, 2, 0x20000008, 4),
        (0x1600, 0, 2, 1),
        (0x1400, 2, 1, 1),
        (0x1400, 1, 0x20B, 4),
    ]

    def failing(i: int, s: int, v: int, n: int) -> None:
        raise RuntimeError("abort")

    with pytest.raises(PdoError, match="cannot disable the PDO"):
        configure_pdo(failing, codec)
