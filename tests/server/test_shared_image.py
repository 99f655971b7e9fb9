"""The shared-memory seqlock ring between the link and the realtime process."""

from __future__ import annotations

import multiprocessing as mp

import numpy as np
import pytest

from marmctl.server.shared_image import (
    LINK_DTYPE,
    REF_DTYPE,
    TELEMETRY_DTYPE,
    Overrun,
    SeqlockRing,
)

#: a record whose every part says which record it is: a torn copy mixes two
_DTYPE = np.dtype([("index", "<u8"), ("fill", "<u8", (2000,)), ("tail", "<u8")])


def _writer(name: str, count: int, started: mp.synchronize.Event) -> None:
    ring = SeqlockRing(_DTYPE, 4, name=name)
    record = ring.slot()
    started.set()
    for i in range(count):
        record["index"] = i
        record["fill"][:] = i
        record["tail"] = i
        ring.commit()
    ring.close()


def _consistent(record: np.ndarray) -> bool:
    i = int(record["index"])
    return int(record["tail"]) == i and bool((record["fill"] == i).all())


def test_reader_never_returns_a_torn_record_from_a_writer_in_another_process() -> None:
    ring = SeqlockRing(_DTYPE, 4)
    try:
        ctx = mp.get_context("spawn")
        started = ctx.Event()
        count = 20000
        proc = ctx.Process(target=_writer, args=(ring.name, count, started))
        proc.start()
        assert started.wait(30.0)
        seen, latest = 0, 0
        last = -1
        buffer = np.zeros((), _DTYPE)
        while proc.is_alive() or ring.read_index < ring.head:
            for record in ring.read_new():
                assert _consistent(record)
                assert int(record["index"]) > last  # oldest first, never twice
                last = int(record["index"])
                seen += 1
            # a fresh copy, then into a buffer the reader keeps (its byte view cached)
            newest = ring.latest() if latest % 2 else ring.latest(buffer)
            if newest is not None:
                assert _consistent(newest)
                latest += 1
        proc.join(10.0)
        assert proc.exitcode == 0
        assert ring.head == count
        # a tiny ring and a fast writer: many records are lapped, each is counted
        assert seen + ring.lost == count or last == count - 1
        assert seen > 0 and latest > 0
    finally:
        ring.close()


def test_single_process_order_overrun_and_latest() -> None:
    ring = SeqlockRing(_DTYPE, 3)
    try:
        assert ring.latest() is None and ring.read_new() == []
        assert ring.read(0) is None
        for i in range(2):
            ring.slot()["index"] = i
            ring.commit()
        assert [int(r["index"]) for r in ring.read_new()] == [0, 1]
        for i in range(2, 7):
            ring.slot()["index"] = i
            ring.commit()
        assert [int(r["index"]) for r in ring.read_new()] == [4, 5, 6]
        assert ring.lost == 2
        with pytest.raises(Overrun):
            ring.read(1)
        newest = ring.latest()
        assert newest is not None and int(newest["index"]) == 6
    finally:
        ring.close()


def test_a_read_is_a_copy_of_its_own_and_a_buffer_must_fit() -> None:
    ring = SeqlockRing(_DTYPE, 4)
    try:
        ring.slot()["index"] = 1
        ring.commit()
        (first,) = ring.read_new()
        ring.slot()["index"] = 2
        ring.commit()
        buffer = np.zeros((), _DTYPE)
        assert ring.latest(buffer) is buffer and int(buffer["index"]) == 2
        assert int(first["index"]) == 1  # not a view of the slot
        first["tail"] = 7  # writable, and only its own
        assert int(ring.latest()["tail"]) == 0  # type: ignore[index]
        with pytest.raises(ValueError, match="0-d array"):
            ring.latest(np.zeros(1, _DTYPE))
    finally:
        ring.close()


def test_copy_records_copies_bytes_of_one_dtype_and_converts_others() -> None:
    from marmctl.protocol.messages import MOTOR_STATUS_DTYPE, copy_records

    src = np.zeros(3, MOTOR_STATUS_DTYPE)
    src["motor_id"] = (11, 12, 13)
    src["link_position_rad"] = (0.5, -1.25, 2.0)
    dst = np.zeros(5, MOTOR_STATUS_DTYPE)
    copy_records(dst[1:4], src)
    assert dst[1:4].tobytes() == src.tobytes()
    assert dst[0].tobytes() == bytes(MOTOR_STATUS_DTYPE.itemsize)
    wide = np.zeros(3, [(name, "<f8") for name in MOTOR_STATUS_DTYPE.names])
    copy_records(wide, src)  # another layout: field by field, converted
    assert list(wide["motor_id"]) == [11.0, 12.0, 13.0]
    assert list(wide["link_position_rad"]) == [0.5, -1.25, 2.0]


def test_second_handle_in_the_same_process_sees_the_writer() -> None:
    ring = SeqlockRing(REF_DTYPE, 8)
    reader = SeqlockRing(REF_DTYPE, 8, name=ring.name)
    try:
        record = ring.slot()
        record["arrival"] = 1.5
        record["count"] = 2
        record["records"]["motor_id"][:2] = (11, 12)
        ring.commit()
        (got,) = reader.read_new()
        assert float(got["arrival"]) == 1.5
        assert list(got["records"]["motor_id"][:int(got["count"])]) == [11, 12]
    finally:
        reader.close()
        ring.close()


def test_the_layouts_are_fixed_size_records() -> None:
    for dtype in (REF_DTYPE, LINK_DTYPE, TELEMETRY_DTYPE):
        assert dtype.itemsize > 0 and dtype.names
