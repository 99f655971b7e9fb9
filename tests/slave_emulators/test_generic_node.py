"""The emulator's reader on third-party-style EDS files (tests/od/corpus): what a
generic node is built from, without marmctl."""

from __future__ import annotations

from pathlib import Path

import pytest

from slave_emulators.od_store import EdsTemplate, ObjectStore, SdoAbort

CORPUS = Path(__file__).resolve().parents[1] / "od" / "corpus"


def test_compact_arrays_in_full() -> None:
    store = ObjectStore(EdsTemplate(CORPUS / "profile_ds301.eds"), node_id=5)
    assert store.get((0x2110, 0)) == 16 and store.info((0x2110, 0)).access == "ro"
    assert store.get((0x2110, 16)) == 0
    assert store.info((0x2110, 16)).low == -1000  # the array's limits hold for each
    assert store.get((0x1003, 0)) == 8
    with pytest.raises(SdoAbort, match="0x06090011"):
        store.resolve(0x2110, 17)
    assert store.get((0x1401, 1)) == 0x300 + 5  # 0x300+$NODEID
    assert store.get((0x1018, 1)) == 0xC0D  # [1018Sub1]


def test_bom_latin1_and_duplicate_keys() -> None:
    servo = ObjectStore(EdsTemplate(CORPUS / "vendor_servo.eds"), node_id=50)
    assert servo.get((0x1008, 0)) == "Corpus Servo S1"
    assert servo.get((0x1017, 0)) == 200
    assert isinstance(servo.get((0x2002, 0)), bytes)  # TIME_OF_DAY kept as bytes
    sensor = ObjectStore(EdsTemplate(CORPUS / "sensor_latin1.eds"), node_id=7)
    assert sensor.get((0x2101, 0)) == 70.0  # the later DefaultValue
    assert sensor.get((0x1018, 2)) == 2
