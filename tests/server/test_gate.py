"""The link's gate: junk is dropped from its raw bytes (no decode, no HMAC) under the
codec's own category, and the known peers' datagrams are handled first."""

from __future__ import annotations

from typing import Any

import pytest

from marmctl.errors import RemoteProtocolError
from marmctl.protocol import messages as m
from marmctl.protocol.auth import HmacAuthenticator
from marmctl.protocol.codec import Codec, DecodeStats, RejectCategory
from marmctl.server.gate import DatagramGate, RxBatch, peek_header

KEY = b"k" * 32
CTL = ("127.0.0.1", 40000)
STRANGER = ("127.0.0.1", 40001)


class CountingHmac(HmacAuthenticator):
    """Counts the HMACs computed (the cost the gate must spare)."""

    def __init__(self, key: bytes) -> None:
        super().__init__(key)
        self.computed = 0

    def _tag(self, data: bytes) -> bytes:
        self.computed += 1
        return super()._tag(data)


@pytest.mark.parametrize("seq,sid", [(1, 0), (200, 7), (70000, 2**32 - 1), (2**32 - 1, 300)])
def test_peek_header_reads_what_the_codec_wrote(seq: int, sid: int) -> None:
    data = Codec(HmacAuthenticator(KEY)).encode(m.Ping(), seq=seq, session_id=sid,
                                                timestamp_s=12.5)
    assert peek_header(data) == (int(m.MessageType.PING), sid)


@pytest.mark.parametrize("data", [b"", b"\x97", b"\x96" + bytes(20), b"\x97\x01\x02\xd0",
                                  b"\x97\x01\x02\x05\xcb\x00"])
def test_peek_header_leaves_anything_else_to_the_codec(data: bytes) -> None:
    assert peek_header(data) is None


def gate_and_stats() -> tuple[DatagramGate, DecodeStats]:
    stats = DecodeStats()
    return DatagramGate(16, stats), stats


def test_a_capture_of_the_controllers_session_from_another_address_is_dropped() -> None:
    sid = 0x1234
    data = Codec(HmacAuthenticator(KEY)).encode(m.StopMotors(), seq=9, session_id=sid,
                                                timestamp_s=1.0)
    gate, stats = gate_and_stats()
    assert gate.admit(data, CTL, CTL, sid)  # the controller's own: on to the session
    assert not gate.admit(data, STRANGER, CTL, sid)
    assert stats.counts[RejectCategory.NOT_CONTROLLER] == 1 and gate.dropped == 1
    # another session id from a stranger, or a CONNECT: the session answers it
    other = Codec(HmacAuthenticator(KEY)).encode(m.StopMotors(), seq=9, session_id=sid + 1,
                                                 timestamp_s=1.0)
    assert gate.admit(other, STRANGER, CTL, sid)
    connect = Codec(HmacAuthenticator(KEY)).encode(m.Connect(0.004, "x"), seq=1,
                                                   session_id=sid, timestamp_s=1.0)
    assert gate.admit(connect, STRANGER, CTL, sid)


def test_unsigned_and_wrong_length_tags_are_dropped_before_any_hmac() -> None:
    auth = CountingHmac(KEY)
    unsigned = Codec().encode(m.StopMotors(), seq=9, session_id=5, timestamp_s=1.0)
    short = Codec(HmacAuthenticator(KEY, tag_len=12)).encode(m.StopMotors(), seq=9,
                                                             session_id=5, timestamp_s=1.0)
    gate, stats = gate_and_stats()
    assert not gate.admit(unsigned, STRANGER, CTL, 5)
    assert not gate.admit(short, STRANGER, None, 0)
    assert stats.counts[RejectCategory.UNSIGNED] == 1
    assert stats.counts[RejectCategory.BAD_AUTH] == 1
    assert auth.computed == 0
    # the codec gives the same categories when it sees them (the gate changes no verdict)
    codec_stats = DecodeStats()
    codec = Codec(auth, stats=codec_stats)
    for data in (unsigned, short):
        with pytest.raises(RemoteProtocolError):
            codec.decode(data)
    assert codec_stats.counts[RejectCategory.UNSIGNED] == 1
    assert codec_stats.counts[RejectCategory.BAD_AUTH] == 1


def test_without_a_key_the_tag_is_the_codecs_business() -> None:
    gate = DatagramGate(None, DecodeStats())
    data = Codec().encode(m.Ping(), seq=3, session_id=0, timestamp_s=1.0)
    assert gate.admit(data, STRANGER, CTL, 9)
    assert gate.admit(b"\x97garbage", STRANGER, CTL, 9)


def test_known_peers_go_first_and_a_full_backlog_sheds_the_oldest_strangers() -> None:
    batch = RxBatch(backlog_max=3)
    known: set[Any] = {CTL}
    for i in range(5):
        batch.add(b"junk%d" % i, STRANGER, float(i), known)
    batch.add(b"ref", CTL, 9.0, known)
    assert [d for d, _, _ in batch.known] == [b"ref"]
    assert [d for d, _, _ in batch.strangers] == [b"junk2", b"junk3", b"junk4"]
    assert batch.shed == 2
