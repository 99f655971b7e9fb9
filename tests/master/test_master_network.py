"""MasterNetwork's receiver park: the realtime loop and lockstep runs take over bus.recv
and give it back, back to back."""

from __future__ import annotations

import time
import uuid

import can

from marmctl.master.network import MasterNetwork


def test_pause_right_after_resume_parks_the_receiver_every_time() -> None:
    """A pause that follows a resume before the receiver thread has woken up must still
    find it parked (it used to wait the whole timeout and fail: the bus then had two
    readers)."""
    channel = f"park-{uuid.uuid4().hex[:8]}"
    bus = can.Bus(interface="virtual", channel=channel)
    peer = can.Bus(interface="virtual", channel=channel)
    network = MasterNetwork(bus, fd=False)
    network.start()
    try:
        assert network.pause_rx(2.0)
        failures, slowest = 0, 0.0
        for _ in range(200):
            network.resume_rx()
            t0 = time.monotonic()
            if not network.pause_rx(0.5):
                failures += 1
            slowest = max(slowest, time.monotonic() - t0)
        assert failures == 0, f"{failures} of 200 pauses missed the park"
        # parked: the frames wait for the caller's own recv
        peer.send(can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False))
        got = bus.recv(1.0)
        assert got is not None and got.arbitration_id == 0x181
        assert network.frames_received == 0
        network.resume_rx()  # and the receiver thread reads again
        peer.send(can.Message(arbitration_id=0x182, data=b"\x02", is_extended_id=False))
        deadline = time.monotonic() + 2.0
        while network.frames_received == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert network.frames_received == 1
    finally:
        network.disconnect()
        bus.shutdown()
        peer.shutdown()


def test_a_batch_goes_to_each_handler_in_order_and_once_to_a_batch_tap() -> None:
    channel = f"batch-{uuid.uuid4().hex[:8]}"
    bus = can.Bus(interface="virtual", channel=channel)
    network = MasterNetwork(bus, fd=False)
    handled: list[int] = []
    per_frame: list[int] = []
    batches: list[list[int]] = []
    sent_batches: list[list[int]] = []
    try:
        network.fast_handlers[0x181] = lambda msg: handled.append(msg.data[0])
        network.add_tap(lambda msg: per_frame.append(msg.arbitration_id))
        network.add_tap(lambda msgs: batches.append([m.arbitration_id for m in msgs]),
                        batch=True)

        def failing(msgs: object) -> None:
            raise RuntimeError("a broken tap")

        network.add_tap(failing, batch=True)
        network.add_tx_tap(lambda msgs: sent_batches.append([m.arbitration_id
                                                             for m in msgs]), batch=True)
        frames = [can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False),
                  can.Message(arbitration_id=0x181, is_error_frame=True),
                  can.Message(arbitration_id=0x701, data=b"\x05", is_extended_id=False),
                  can.Message(arbitration_id=0x181, data=b"\x02", is_extended_id=False)]
        network.dispatch_batch(frames)
        assert handled == [1, 2]
        assert per_frame == [0x181, 0x701, 0x181]  # not the error frame
        assert batches == [[0x181, 0x701, 0x181]]
        assert network.frames_received == 4
        assert network.handler_errors == 1  # the broken tap, counted, not raised
        network.dispatch(frames[2])  # one frame: a batch tap gets a batch of one
        assert batches[-1] == [0x701]
        assert network.handler_errors == 2
        network.send_batch(frames[2:])
        assert sent_batches == [[0x701, 0x181]]
        network.remove_tap(failing)
        network.dispatch(frames[0])
        assert network.handler_errors == 2  # removed: not called any more
        assert handled == [1, 2, 1]
    finally:
        bus.shutdown()
