"""MarmClient sends a LAST_REF several times (the same datagram): the server applies it
once, a lost copy does not leave the server waiting for references."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from test_client import IDS, UdpServer, started, wait_until

from marmctl import ClientState, MarmClient, MessageType, RefFlag
from marmctl.protocol.codec import RejectCategory
from marmctl.protocol.states import ServerState


@pytest.fixture
def server() -> Iterator[UdpServer]:
    srv = UdpServer()
    yield srv
    srv.close()


@pytest.mark.parametrize("copies", [1, 3])
def test_last_ref_copies_are_applied_once(server: UdpServer, copies: int) -> None:
    with MarmClient("127.0.0.1", server.port, last_ref_copies=copies) as client:
        started(client)
        q = dict.fromkeys(IDS, 0.1)
        client.feed_motors(q)
        client.feed_motors(q, RefFlag.LAST_REF)
        assert client.state == ClientState.MOTORS_STARTED
        wait_until(lambda: server.seqs_of(MessageType.SET_MOTOR_REFS).total() == 1 + copies)
        seqs = server.seqs_of(MessageType.SET_MOTOR_REFS)
        assert sorted(seqs.values()) == [1, copies]  # one MULTI_REF, the LAST_REF copies
        wait_until(lambda: len(server.handler.refs) == 2)
        assert [r.flags for r in server.handler.refs] == [RefFlag.MULTI_REF, RefFlag.LAST_REF]
        assert server.session.stats.counts[RejectCategory.DUPLICATE] == copies - 1
        assert server.session.state == ServerState.MOTORS_STARTED


def test_last_ref_copies_are_validated() -> None:
    with pytest.raises(ValueError, match="last_ref_copies"):
        MarmClient("127.0.0.1", 1, last_ref_copies=0)
