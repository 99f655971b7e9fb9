"""Unit tests of the sans-I/O parts: heartbeat consumer, EMCY decoding, CiA 402, codes."""

from __future__ import annotations

import pytest

from marmctl.errors import SdoAbortError
from marmctl.master.cia402 import Controlword, DriveState, controlword_towards, drive_state
from marmctl.master.emcy import EmcyConsumer, decode_emcy, error_register_text
from marmctl.master.heartbeat import (
    BootUp,
    HeartbeatConsumer,
    Liveness,
    NmtState,
    NodeLost,
    NodeRecovered,
    NodeStateChanged,
)
from marmctl.od.tables import abort_text, emcy_text


def test_heartbeat_lost_within_three_periods():
    hb = HeartbeatConsumer(lost_after=2.5)
    events: list[object] = []
    hb.subscribe(events.append)
    hb.watch(11, 0.1)
    hb.on_heartbeat(11, 0x05, now=10.0)
    assert hb.liveness(11) is Liveness.ALIVE
    assert hb.poll(10.2) == []
    # polled every period/10: reported at the first poll beyond 2.5 periods
    lost_at = None
    t = 10.0
    while lost_at is None:
        t += 0.01
        if hb.poll(t):
            lost_at = t
    assert 0.25 < lost_at - 10.0 <= 0.27
    assert isinstance(events[-1], NodeLost) and events[-1].node_id == 11
    assert hb.lost_ids() == [11]
    assert hb.poll(t + 1) == []  # reported once
    back = hb.on_heartbeat(11, 0x05, now=t + 1.1)
    assert any(isinstance(e, NodeRecovered) for e in back)
    assert hb.liveness(11) is Liveness.ALIVE


def test_heartbeat_watch_with_now_reports_silent_node():
    hb = HeartbeatConsumer()
    hb.watch(12, 0.1, now=0.0)
    assert [type(e) for e in hb.poll(0.3)] == [NodeLost]


def test_heartbeat_unknown_until_heard_and_states():
    hb = HeartbeatConsumer()
    hb.watch(13, 0.1)
    assert hb.poll(100.0) == []  # never heard, no start time: unknown, not lost
    assert hb.liveness(13) is Liveness.UNKNOWN
    events = hb.on_heartbeat(13, 0x00, now=1.0)
    assert [type(e) for e in events] == [BootUp]
    events = hb.on_heartbeat(13, 0x7F, now=1.1)
    assert events == [NodeStateChanged(13, NmtState.INITIALISING, NmtState.PRE_OPERATIONAL, 1.1)]
    assert hb.state(13) is NmtState.PRE_OPERATIONAL
    hb.on_heartbeat(99, 0x05, now=1.2)  # not watched, still tracked
    assert hb.seen_ids() == [13, 99]
    assert NmtState.from_byte(0x85) is NmtState.OPERATIONAL
    assert NmtState.from_byte(0x33) is None
    with pytest.raises(ValueError):
        HeartbeatConsumer(lost_after=1.0)


def test_emcy_decoding():
    event = decode_emcy(11, bytes([0x10, 0x43, 0x09, 1, 2, 3, 4, 5]), 1.0)
    assert (event.code, event.register) == (0x4310, 0x09)
    assert event.manufacturer == b"\x01\x02\x03\x04\x05"
    assert event.text == "Excess temperature drive"
    assert "generic, temperature" in str(event)
    assert decode_emcy(11, b"\x00\x00\x00", 0.0).is_reset
    with pytest.raises(ValueError):
        decode_emcy(11, b"", 0.0)
    assert error_register_text(0) == "none"


def test_emcy_consumer_history_and_subscribers():
    consumer = EmcyConsumer(history=2)
    got = []
    consumer.subscribe(got.append)
    consumer.on_frame(11, bytes([0x00, 0x73, 0x01, 0, 0, 0, 0, 0]), 1.0)
    assert got[0].text == "Sensor"
    assert consumer.active(11) is got[0]
    consumer.on_frame(11, bytes(8), 2.0)
    assert consumer.active(11) is None
    consumer.on_frame(11, bytes([0x00, 0x10, 0x01, 0, 0, 0, 0, 0]), 3.0)
    assert len(consumer.history(11)) == 2


def test_code_texts():
    assert abort_text(0x06090030) == "Value range of parameter exceeded (only for write access)"
    assert abort_text(0x06020000) == "Object does not exist in the object dictionary"
    assert abort_text(0x12345678) == "unknown abort code"
    assert emcy_text(0x4310) == "Excess temperature drive"
    assert emcy_text(0x4399) == "Drive temperature"  # group fallback
    assert emcy_text(0xFF42) == "Device specific"
    error = SdoAbortError(0x06090030, abort_text(0x06090030), 11, "control_mode (0x2000)")
    assert error.code == 0x06090030
    assert "0x06090030 Value range of parameter exceeded" in str(error)


@pytest.mark.parametrize(
    ("statusword", "state"),
    [(0x0040, DriveState.SWITCH_ON_DISABLED), (0x0021, DriveState.READY_TO_SWITCH_ON),
     (0x0023, DriveState.SWITCHED_ON), (0x0027, DriveState.OPERATION_ENABLED),
     (0x0637, DriveState.OPERATION_ENABLED), (0x0007, DriveState.QUICK_STOP_ACTIVE),
     (0x000F, DriveState.FAULT_REACTION_ACTIVE), (0x0008, DriveState.FAULT),
     (0x0000, DriveState.NOT_READY_TO_SWITCH_ON)],
)
def test_drive_state(statusword, state):
    assert drive_state(statusword) is state


def test_controlword_towards():
    up = DriveState.OPERATION_ENABLED
    assert controlword_towards(DriveState.SWITCH_ON_DISABLED, up) == Controlword.SHUTDOWN
    assert controlword_towards(DriveState.READY_TO_SWITCH_ON, up) == Controlword.SWITCH_ON
    assert controlword_towards(DriveState.SWITCHED_ON, up) == Controlword.ENABLE_OPERATION
    assert controlword_towards(up, up) == Controlword.ENABLE_OPERATION
    down = DriveState.SWITCH_ON_DISABLED
    assert controlword_towards(up, down) == Controlword.SWITCH_ON
    assert controlword_towards(DriveState.SWITCHED_ON, down) == Controlword.SHUTDOWN
    assert controlword_towards(DriveState.READY_TO_SWITCH_ON, down) == 0
    assert controlword_towards(DriveState.FAULT, down, 0) == Controlword.FAULT_RESET
    assert controlword_towards(DriveState.FAULT, down, 0x80) == 0
    with pytest.raises(ValueError):
        controlword_towards(up, DriveState.FAULT)
