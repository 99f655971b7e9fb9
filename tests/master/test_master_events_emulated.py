"""Heartbeat loss/recovery and EMCY against the emulated robot; NMT control."""

from __future__ import annotations

import threading
import time

from master_helpers import Rig

from marmctl.master import EmcyEvent, NmtCommand, NmtState, NodeLost, NodeRecovered


def test_dropped_node_is_lost_within_three_heartbeat_periods(rig: Rig) -> None:
    master = rig.master
    period = master.heartbeat_period_s(13)
    assert period == 0.1
    report = master.discover()
    assert report.ok
    time.sleep(0.25)  # heartbeats flowing
    events: list[object] = []
    lost = threading.Event()
    recovered = threading.Event()

    def on_event(event: object) -> None:
        events.append(event)
        if isinstance(event, NodeLost):
            lost.set()
        if isinstance(event, NodeRecovered):
            recovered.set()

    master.subscribe_heartbeat(on_event)
    dropped_at = time.monotonic()
    rig.emulator.faults.drop_node(13)
    assert lost.wait(1.0)
    event = next(e for e in events if isinstance(e, NodeLost))
    assert event.node_id == 13
    assert event.period == period
    assert event.detected_at - dropped_at <= 3 * period
    assert master.heartbeat.lost_ids() == [13]
    assert not any(isinstance(e, NodeLost) and e.node_id != 13 for e in events)
    rig.emulator.faults.restore_node(13)
    assert recovered.wait(1.0)
    assert master.heartbeat.lost_ids() == []


def test_emcy_reaches_subscribers_decoded(rig: Rig) -> None:
    master = rig.master
    got: list[EmcyEvent] = []
    arrived = threading.Event()

    def on_emcy(event: EmcyEvent) -> None:
        got.append(event)
        arrived.set()

    master.subscribe_emcy(on_emcy)
    master.start_operational()
    cyclic = master.setup_cyclic()
    # enable the drive over the cyclic path, then break its encoder
    from marmctl.master import DriveState, controlword_towards, drive_state

    sw_pos = cyclic.tpdo_codecs[14].field("Statusword")
    cw_pos = cyclic.outputs.field(14, "Controlword")
    image = cyclic.step()
    for _ in range(10):
        state = drive_state(image.row(14)[sw_pos])
        if state is DriveState.OPERATION_ENABLED:
            break
        cyclic.outputs.row(14)[cw_pos] = controlword_towards(state,
                                                             DriveState.OPERATION_ENABLED)
        image = cyclic.step()
    rig.emulator.faults.encoder_fault(14)
    for _ in range(5):
        cyclic.step()
        if arrived.wait(0.05):
            break
    assert arrived.wait(1.0)
    event = got[0]
    assert event.node_id == 14
    assert event.code == 0x7305
    assert event.text == "Incremental sensor 1 fault"
    assert event.register & 0x01
    assert len(event.manufacturer) == 5
    assert master.emcy.active(14) is event
    image = cyclic.step()
    assert drive_state(image.get(14, "Statusword")) is DriveState.FAULT
    assert image.get(14, "fault_bits") & (1 << 8)
    assert master.sdo_read(14, "Error code") == 0x7305


def test_nmt_states_follow_commands(rig: Rig) -> None:
    master = rig.master
    ids = [n.node_id for n in master.config.nodes]
    master.nmt_all(NmtCommand.START)
    assert all(master.nmt_state(n) is NmtState.OPERATIONAL for n in ids)
    master.nmt_all(NmtCommand.ENTER_PRE_OPERATIONAL, node_ids=[11])
    assert master.nmt_state(11) is NmtState.PRE_OPERATIONAL
    assert master.nmt_state(12) is NmtState.OPERATIONAL
    master.nmt_all(NmtCommand.RESET_COMMUNICATION)
    assert all(master.nmt_state(n) is NmtState.PRE_OPERATIONAL for n in ids)
    master.nmt_all(NmtCommand.STOP, node_ids=[12])
    assert master.nmt_state(12) is NmtState.STOPPED
