"""Spoofed CONNECTs from the controller's own address (no key: UDP has no source
authentication) must not evict the reply cache nor move the receive sequence."""

from __future__ import annotations

from collections import Counter
from typing import Any

from marmctl.protocol import messages as m
from marmctl.protocol.codec import Codec, RejectCategory
from marmctl.protocol.messages import MessageType, Status
from marmctl.protocol.session import (
    CommandRequest,
    CommandResult,
    Datagram,
    ServerSession,
)
from marmctl.protocol.states import ServerState

CTL = ("127.0.0.1", 40000)


class Handler:
    def __init__(self) -> None:
        self.calls: Counter[MessageType] = Counter()
        self.hold: set[MessageType] = set()

    def handle_command(self, request: CommandRequest) -> CommandResult | None:
        self.calls[request.cmd] += 1
        if request.cmd in self.hold:
            return None
        return CommandResult.ok()

    def handle_references(self, refs: m.SetMotorRefs, peer: Any, now: float) -> str | None:
        return None


def _send(server: ServerSession, codec: Codec, body: Any, seq: int, sid: int,
          peer: Any = CTL) -> tuple[bytes, list[m.Reply]]:
    data = codec.encode(body, seq=seq, session_id=sid, timestamp_s=0.0)
    out = server.receive(data, peer, 1.0)
    return data, [codec.decode(d.data).body for d in out if isinstance(d, Datagram)]


def test_spoofed_connects_do_not_evict_the_reply_cache_or_move_rx_seq() -> None:
    handler = Handler()
    server = ServerSession(handler, session_ids=lambda: 4242, reply_cache_size=8)
    codec = Codec()
    _, (ack,) = _send(server, codec, m.Connect(0.004, "ctl"), 1, 0)
    assert ack.ok and server.session_id == 4242
    # the controller's LED command at seq 2: ACKed and cached
    leds, (led_ack,) = _send(server, codec, m.SetLeds((16,), True), 2, 4242)
    assert led_ack.ok and server.rx_seq == 2
    calls = Counter(handler.calls)

    # an attacker spoofing the controller's address: many CONNECTs, fresh seqs far ahead
    for k in range(50):
        _, (nack,) = _send(server, codec, m.Connect(0.004, "evil"), 1_000_000 + k, 0)
        assert nack.status == Status.WRONG_STATE and nack.cmd == MessageType.CONNECT
        assert nack.allowed == (ServerState.IDLE,)
        assert "already holds the controlling session" in nack.reason
    assert server.rx_seq == 2  # the receive sequence did not move
    assert handler.calls == calls  # nothing reached the handler
    assert server.state == ServerState.CONNECTED and server.session_id == 4242

    # the retransmission of seq 2 is still answered from the cache, not executed again
    out = server.receive(leds, CTL, 2.0)
    (again,) = [codec.decode(d.data).body for d in out if isinstance(d, Datagram)]
    assert again == led_ack
    assert handler.calls[MessageType.SET_LEDS] == 1
    assert server.stats.counts[RejectCategory.DUPLICATE] == 1
    # and the controller's next request (seq 3, far below the spoofed ones) is not stale
    _, (ping,) = _send(server, codec, m.Ping(), 3, 4242)
    assert ping.ok and server.rx_seq == 3


def test_a_second_connect_while_the_first_is_pending_is_not_cached() -> None:
    handler = Handler()
    handler.hold = {MessageType.CONNECT}
    server = ServerSession(handler, session_ids=lambda: 7)
    codec = Codec()
    first, replies = _send(server, codec, m.Connect(0.004, "ctl"), 1, 0)
    assert replies == []  # being handled
    _, (nack,) = _send(server, codec, m.Connect(0.004, "spoof"), 99, 0)
    assert nack.status == Status.IN_PROGRESS
    assert server.rx_seq == 1 and handler.calls[MessageType.CONNECT] == 1
    # the first CONNECT's retransmission is dropped while it runs (the reply will come)
    assert server.receive(first, CTL, 1.5) == []


def test_the_controllers_own_connect_retransmission_is_still_answered() -> None:
    handler = Handler()
    server = ServerSession(handler, session_ids=lambda: 9)
    codec = Codec()
    data, (ack,) = _send(server, codec, m.Connect(0.004, "ctl"), 1, 0)
    out = server.receive(data, CTL, 1.2)
    (again,) = [codec.decode(d.data).body for d in out if isinstance(d, Datagram)]
    assert again == ack and again.ok
    assert handler.calls[MessageType.CONNECT] == 1
