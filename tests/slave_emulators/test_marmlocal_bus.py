"""The in-process ``marmlocal`` bus: python-can ``virtual`` semantics, cheaper frames."""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Iterator

import can
import pytest


@pytest.fixture
def channel() -> str:
    return f"test-local-{uuid.uuid4().hex[:8]}"


@pytest.fixture
def pair(channel: str) -> Iterator[tuple[can.BusABC, can.BusABC]]:
    a = can.Bus(interface="marmlocal", channel=channel, fd=True)
    b = can.Bus(interface="marmlocal", channel=channel, fd=True)
    yield a, b
    a.shutdown()
    b.shutdown()


def test_frames_reach_the_other_buses_not_the_sender(pair: tuple[can.BusABC, can.BusABC]
                                                     ) -> None:
    a, b = pair
    sent = can.Message(arbitration_id=0x181, data=bytes(range(12)) + bytes(4), is_fd=True,
                       bitrate_switch=True, is_extended_id=False)
    a.send(sent)
    got = b.recv(1.0)
    assert got is not None
    assert got.arbitration_id == 0x181 and bytes(got.data) == bytes(sent.data)
    assert got.is_fd and got.bitrate_switch and got.is_rx and not got.is_extended_id
    assert got.channel == a.channel_id
    assert a.recv(0.0) is None  # no echo without receive_own_messages


def test_receive_own_messages_and_a_third_participant(channel: str) -> None:
    a = can.Bus(interface="marmlocal", channel=channel, receive_own_messages=True)
    b = can.Bus(interface="marmlocal", channel=channel)
    c = can.Bus(interface="marmlocal", channel=f"{channel}-other")
    try:
        a.send(can.Message(arbitration_id=5, data=b"\x01", is_extended_id=False))
        own = a.recv(1.0)
        assert own is not None and own.arbitration_id == 5 and not own.is_rx
        assert b.recv(1.0) is not None
        assert c.recv(0.05) is None  # another channel hears nothing
    finally:
        for bus in (a, b, c):
            bus.shutdown()


def test_a_batch_arrives_in_order_and_is_copied(pair: tuple[can.BusABC, can.BusABC]) -> None:
    a, b = pair
    frames = [can.Message(arbitration_id=0x200 + i, data=bytearray([i] * 8),
                          is_extended_id=False) for i in range(23)]
    a.send_batch(frames)  # type: ignore[attr-defined]
    frames[0].data[0] = 0xFF  # the sender reusing its buffer changes nothing received
    got = [b.recv(1.0) for _ in frames]
    assert [m.arbitration_id for m in got if m is not None] == [0x200 + i for i in range(23)]
    assert got[0] is not None and got[0].data[0] == 0
    assert b.recv(0.0) is None


def test_recv_times_out_and_filters_apply(pair: tuple[can.BusABC, can.BusABC]) -> None:
    a, b = pair
    t0 = time.monotonic()
    assert b.recv(0.05) is None
    assert time.monotonic() - t0 >= 0.045
    b.set_filters([{"can_id": 0x80, "can_mask": 0x7FF, "extended": False}])
    a.send(can.Message(arbitration_id=0x81, is_extended_id=False))
    a.send(can.Message(arbitration_id=0x80, is_extended_id=False))
    got = b.recv(1.0)
    assert got is not None and got.arbitration_id == 0x80


def test_recv_wakes_up_when_a_frame_arrives(pair: tuple[can.BusABC, can.BusABC]) -> None:
    a, b = pair
    box: list[can.Message | None] = []
    reader = threading.Thread(target=lambda: box.append(b.recv(5.0)))
    reader.start()
    time.sleep(0.05)
    a.send(can.Message(arbitration_id=0x700 + 11, data=b"\x05", is_extended_id=False))
    reader.join(5.0)
    assert box and box[0] is not None and box[0].arbitration_id == 0x70B


def test_fd_frame_on_a_classic_bus_is_refused(channel: str) -> None:
    classic = can.Bus(interface="marmlocal", channel=channel, fd=False)
    other = can.Bus(interface="marmlocal", channel=channel)
    try:
        with pytest.raises(can.CanOperationError, match="CAN FD frame"):
            classic.send(can.Message(arbitration_id=1, data=bytes(12), is_fd=True))
        assert other.recv(0.0) is None
    finally:
        classic.shutdown()
        other.shutdown()


def test_a_bounded_queue_drops_the_oldest_and_counts(channel: str) -> None:
    tx = can.Bus(interface="marmlocal", channel=channel)
    rx = can.Bus(interface="marmlocal", channel=channel, rx_queue_size=4)
    try:
        for i in range(10):
            tx.send(can.Message(arbitration_id=i, is_extended_id=False))
        got = [rx.recv(0.0) for _ in range(5)]
        assert [m.arbitration_id for m in got if m is not None] == [6, 7, 8, 9]
        assert rx.dropped == 6  # type: ignore[attr-defined]
    finally:
        tx.shutdown()
        rx.shutdown()


def test_shutdown_leaves_the_channel_and_refuses_use(channel: str) -> None:
    a = can.Bus(interface="marmlocal", channel=channel)
    b = can.Bus(interface="marmlocal", channel=channel)
    b.shutdown()
    a.send(can.Message(arbitration_id=1, is_extended_id=False))  # nobody left: fine
    with pytest.raises(can.CanOperationError, match="shut down"):
        b.send(can.Message(arbitration_id=1, is_extended_id=False))
    with pytest.raises(can.CanOperationError, match="shut down"):
        b.recv(0.0)
    a.shutdown()


def test_an_attached_handler_gets_the_frames_in_the_senders_thread_uncopied(
        channel: str) -> None:
    """A receiver handling frames in the sender's thread reads them before send returns:
    it is handed the sender's frames (no copy), queued receivers still get copies."""
    a = can.Bus(interface="marmlocal", channel=channel, fd=True)
    b = can.Bus(interface="marmlocal", channel=channel, fd=True)
    c = can.Bus(interface="marmlocal", channel=channel, fd=True)
    try:
        handled: list[tuple[can.Message, str | None]] = []
        b.attach_receiver(  # type: ignore[attr-defined]
            lambda m: handled.append((m, threading.current_thread().name)))
        frames = [can.Message(arbitration_id=0x200 + i, data=bytearray([i] * 8),
                              is_extended_id=False) for i in range(3)]
        a.send_batch(frames)  # type: ignore[attr-defined]
        assert [m for m, _ in handled] == frames
        assert all(m is f for (m, _), f in zip(handled, frames, strict=True))
        assert {name for _, name in handled} == {threading.current_thread().name}
        queued = c.recv(1.0)
        assert queued is not None and queued is not frames[0]
        assert bytes(queued.data) == bytes(frames[0].data)
        assert b.recv(0.0) is None  # handled, not queued as well
    finally:
        for bus in (a, b, c):
            bus.shutdown()


def test_recv_batch_takes_every_queued_frame_in_order(channel: str) -> None:
    a = can.Bus(interface="marmlocal", channel=channel)
    b = can.Bus(interface="marmlocal", channel=channel,
                can_filters=[{"can_id": 0x180, "can_mask": 0x780}])
    try:
        assert b.recv_batch(0.0) == []  # type: ignore[attr-defined]
        t0 = time.monotonic()
        assert b.recv_batch(0.05) == []  # type: ignore[attr-defined]
        assert time.monotonic() - t0 >= 0.04  # it waited for a first frame
        a.send_batch([can.Message(arbitration_id=cob, data=bytes([i]), is_extended_id=False)
                      for i, cob in enumerate((0x181, 0x701, 0x182, 0x183))])
        got = b.recv_batch(1.0)  # type: ignore[attr-defined]
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
            (0x181, b"\x00"), (0x182, b"\x02"), (0x183, b"\x03")]  # filtered, in order
        assert b.recv_batch(0.0) == []  # type: ignore[attr-defined]
    finally:
        a.shutdown()
        b.shutdown()
