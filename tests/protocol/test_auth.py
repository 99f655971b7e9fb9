"""Shared-key authentication: truncated HMAC-SHA256 tags through the codec, UNSIGNED /
BAD_AUTH / REPLAYED rejections, the replay window, the sessions under attack, keys."""

from __future__ import annotations

import hashlib
import hmac
import os
import stat
from pathlib import Path
from typing import Any
from unittest.mock import ANY

import pytest

from marmctl.errors import ConfigError, RemoteProtocolError
from marmctl.protocol import messages as m
from marmctl.protocol.auth import (
    MIN_KEY_BYTES,
    HmacAuthenticator,
    ReplayWindow,
    TagCache,
    generate_key,
    load_key,
)
from marmctl.protocol.codec import DECODE_CATEGORIES, Codec, RejectCategory
from marmctl.protocol.messages import ControlMode, MessageType, RefFlag, Status
from marmctl.protocol.session import (
    ClientSession,
    CommandRequest,
    CommandResult,
    Datagram,
    Rejected,
    ReplyReceived,
    ServerSession,
    StatusReceived,
)
from marmctl.protocol.states import ClientState, ServerState

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
IDS = (11, 12, 13, 14, 15, 16, 21, 22, 23, 24, 25, 26, 31, 32, 33, 34, 35, 36)
CLIENT = ("127.0.0.1", 40000)
ATTACKER = ("10.0.0.66", 50000)
SID = 4242


def refs(q: float = 0.0, flags: RefFlag = RefFlag.MULTI_REF) -> m.SetMotorRefs:
    return m.SetMotorRefs(flags, m.make_records(
        m.MOTOR_REF_DTYPE, 18, motor_id=IDS, control_mode=ControlMode.POSITION,
        position_ref_rad=q, gains=(200, 0, 10, 0, 0)))


def category(codec: Codec, data: bytes) -> RejectCategory | None:
    try:
        codec.decode(data)
    except RemoteProtocolError as exc:
        return RejectCategory(exc.category)
    return None


# --- tags through the codec -----------------------------------------------------------


def test_sign_verify_round_trip_through_the_codec() -> None:
    tx, rx = Codec(HmacAuthenticator(KEY)), Codec(HmacAuthenticator(KEY))
    data = tx.encode(m.Ping(), seq=3, session_id=SID, timestamp_s=1.5)
    assert data[-18:-16] == b"\xc4\x10"  # bin 8 of 16 bytes, last element
    # documented for other languages: HMAC-SHA256(key, bytes before the tag)[:16]
    assert data[-16:] == hmac.new(KEY, data[:-18], hashlib.sha256).digest()[:16]
    msg = rx.decode(data)
    assert (msg.msg_type, msg.seq, msg.session_id, msg.tag) == (MessageType.PING, 3, SID,
                                                                data[-16:])
    assert rx.stats.accepted == 1 and rx.stats.rejected == 0


@pytest.mark.parametrize("tag_len", [12, 20, 32])
def test_tag_length_is_configurable(tag_len: int) -> None:
    a = HmacAuthenticator(KEY, tag_len)
    data = Codec(a).encode(m.Ping(), seq=3, session_id=SID, timestamp_s=1.5)
    assert data[-tag_len - 2:-tag_len] == bytes((0xC4, tag_len))
    Codec(HmacAuthenticator(KEY, tag_len)).decode(data)
    assert category(Codec(HmacAuthenticator(KEY, 16)), data) == RejectCategory.BAD_AUTH


def test_every_tampered_byte_is_refused() -> None:
    data = Codec(HmacAuthenticator(KEY)).encode(refs(0.25), seq=77, session_id=SID,
                                                timestamp_s=3.0)
    bad_tags = 0
    for i in range(len(data)):
        for bit in (0x01, 0x80):
            tampered = bytearray(data)
            tampered[i] ^= bit
            rx = Codec(HmacAuthenticator(KEY))
            cat = category(rx, bytes(tampered))
            assert cat is not None, f"byte {i} bit {bit:#x} accepted"
            assert rx.stats.counts[cat] == 1
            bad_tags += cat == RejectCategory.BAD_AUTH
    assert bad_tags > len(data)  # almost every flip is caught by the tag itself


def test_body_and_header_tampering_is_bad_tag() -> None:
    tx = Codec(HmacAuthenticator(KEY))
    data = bytearray(tx.encode(m.SetPeriod(0.004), seq=5, session_id=SID, timestamp_s=1.0))
    data[-20] ^= 0x01  # inside the float of period_s
    rx = Codec(HmacAuthenticator(KEY))
    with pytest.raises(RemoteProtocolError) as info:
        rx.decode(bytes(data))
    assert info.value.category == RejectCategory.BAD_TAG == RejectCategory.BAD_AUTH
    assert info.value.seq is None and info.value.msg_type is None  # nothing to answer


def test_unsigned_when_a_key_is_required() -> None:
    data = Codec().encode(m.Ping(), seq=3, session_id=SID, timestamp_s=1.0)
    rx = Codec(HmacAuthenticator(KEY))
    assert category(rx, data) == RejectCategory.UNSIGNED
    assert rx.stats.as_dict()["unsigned"] == 1 and rx.stats.decode_errors == 1


def test_wrong_key_is_bad_tag_and_a_tag_without_key_is_refused() -> None:
    data = Codec(HmacAuthenticator(OTHER_KEY)).encode(m.Ping(), seq=3, session_id=SID,
                                                      timestamp_s=1.0)
    assert category(Codec(HmacAuthenticator(KEY)), data) == RejectCategory.BAD_AUTH
    assert category(Codec(), data) == RejectCategory.BAD_AUTH  # unkeyed receiver


def test_new_categories_are_decoder_categories() -> None:
    assert {RejectCategory.UNSIGNED, RejectCategory.REPLAYED,
            RejectCategory.BAD_AUTH} <= DECODE_CATEGORIES
    assert RejectCategory.BAD_TAG is RejectCategory.BAD_AUTH


def test_other_version_is_answered_only_when_signed() -> None:
    import msgpack

    def v2(tag_of: Any) -> bytes:
        head = msgpack.packb([2, int(MessageType.CONNECT), 9, 1.0, 0,
                              {"period_s": 0.004}], use_bin_type=True)
        prefix = b"\x97" + head[1:]
        tag = tag_of(prefix)
        return prefix + bytes((0xC4, len(tag))) + tag

    auth = HmacAuthenticator(KEY)
    server = ServerSession(Recorder(), authenticator=auth)
    unsigned = server.receive(v2(lambda p: b""), ATTACKER, 1.0)
    forged = server.receive(v2(lambda p: b"\x00" * 16), ATTACKER, 1.0)
    assert not [d for d in unsigned + forged if isinstance(d, Datagram)]
    signed = server.receive(v2(auth.sign), CLIENT, 1.0)
    nacks = [d for d in signed if isinstance(d, Datagram)]
    assert len(nacks) == 1
    reply = Codec(HmacAuthenticator(KEY)).decode(nacks[0].data).body
    assert reply.status == Status.UNSUPPORTED_VERSION
    assert server.stats.counts[RejectCategory.BAD_VERSION] == 3


# --- the replay window -----------------------------------------------------------------


def test_replay_of_an_accepted_datagram_is_refused() -> None:
    tx, rx = Codec(HmacAuthenticator(KEY)), Codec(HmacAuthenticator(KEY))
    data = tx.encode(refs(), seq=10, session_id=SID, timestamp_s=1.0)
    rx.decode(data)
    for _ in range(3):
        assert category(rx, data) == RejectCategory.REPLAYED
    assert rx.stats.counts[RejectCategory.REPLAYED] == 3 and rx.stats.accepted == 1


def test_retransmitted_requests_pass_a_bounded_number_of_times() -> None:
    a = HmacAuthenticator(KEY, max_duplicates=2)
    tx, rx = Codec(HmacAuthenticator(KEY)), Codec(a)
    data = tx.encode(m.GetSlavesDescription(), seq=10, session_id=SID, timestamp_s=1.0)
    for _ in range(3):  # the first copy and two retransmissions (the reply cache answers)
        rx.decode(data)
    assert category(rx, data) == RejectCategory.REPLAYED
    # a reply is retransmitted by the server from its cache: the client lets it through
    reply = tx.encode(m.Reply(10, MessageType.PING, Status.OK, "", ServerState.CONNECTED,
                              (), m.PingReply(1.0)), seq=10, session_id=SID, timestamp_s=1.0)
    rx.decode(reply)  # other direction: another sequence space, same numbers are fine
    rx.decode(reply)
    # streams are never retransmitted
    status = tx.encode(m.ServerStatus.make(ServerState.CONNECTED, 1, 0.004, 0,
                                           m.StatusFigures()),
                       seq=11, session_id=SID, timestamp_s=1.0)
    rx.decode(status)
    assert category(rx, status) == RejectCategory.REPLAYED


def test_window_slides_accepts_reordering_and_refuses_below_it() -> None:
    w = ReplayWindow(size=64)
    assert w.check(100, 1.0) is None
    assert w.check(98, 1.0) is None and w.check(99, 1.0) is None  # reordered, unseen
    assert w.check(99, 1.0) is not None  # seen
    assert w.check(101, 1.0) is None and w.top == 101
    assert w.check(101 - 63, 1.0) is None  # the oldest number still inside
    assert "behind the window" in (w.check(101 - 64, 1.0) or "")
    assert w.check(300, 1.0) is None  # a jump clears the bitmap
    assert w.check(101, 1.0) is not None and w.check(299, 1.0) is None
    assert w.check(300, 1.0) is not None


def test_window_survives_the_wrap_of_the_sequence_number() -> None:
    w = ReplayWindow(size=64)
    top = 0xFFFF_FFFF
    for s in (top - 2, top - 1, top):
        assert w.check(s, 1.0) is None
    assert w.check(1, 1.0) is None and w.check(2, 1.0) is None  # after the wrap
    assert w.top == 2
    assert w.check(top, 1.0) is not None and w.check(top - 3, 1.0) is None
    assert w.check(top - 3, 1.0) is not None


def test_old_timestamp_is_refused() -> None:
    w = ReplayWindow(size=4096, max_age_s=5.0)
    assert w.check(10, 100.0) is None
    assert w.check(9, 96.0) is None  # unseen, 4 s older: fresh enough
    assert "older than the newest" in (w.check(8, 94.0) or "")
    a = HmacAuthenticator(KEY, max_age_s=5.0)
    tx, rx = Codec(HmacAuthenticator(KEY)), Codec(a)
    rx.decode(tx.encode(refs(), seq=20, session_id=SID, timestamp_s=100.0))
    late = tx.encode(refs(), seq=19, session_id=SID, timestamp_s=90.0)
    assert category(rx, late) == RejectCategory.REPLAYED


def test_tag_cache_refuses_exact_replays_only() -> None:
    c = TagCache(capacity=2, max_duplicates=1)
    assert c.check(b"a") is None and c.check(b"b") is None
    assert c.check(b"a") is not None
    assert c.check(b"b", retransmittable=True) is None
    assert c.check(b"b", retransmittable=True) is not None
    assert c.check(b"c") is None and c.check(b"a") is None  # "a" was evicted
    with pytest.raises(ValueError):
        TagCache(capacity=0)
    with pytest.raises(ValueError):
        ReplayWindow(size=0)


def test_connect_replay_without_session_is_caught_by_the_tag_cache() -> None:
    tx, rx = Codec(HmacAuthenticator(KEY)), Codec(HmacAuthenticator(KEY, max_duplicates=1))
    c1 = tx.encode(m.Connect(0.004, "a"), seq=1, session_id=0, timestamp_s=1.0)
    c2 = tx.encode(m.Connect(0.004, "b"), seq=1, session_id=0, timestamp_s=50.0)
    rx.decode(c1)
    rx.decode(c2)  # another client process reusing seq 1: different bytes, accepted
    rx.decode(c1)  # one retransmission allowed
    assert category(rx, c1) == RejectCategory.REPLAYED


def test_spaces_are_bounded_and_forget_resets() -> None:
    a = HmacAuthenticator(KEY, sessions_kept=2)
    tx, rx = Codec(HmacAuthenticator(KEY)), Codec(a)
    first = tx.encode(refs(), seq=1, session_id=1, timestamp_s=1.0)
    rx.decode(first)
    for sid in (2, 3):
        rx.decode(tx.encode(refs(), seq=1, session_id=sid, timestamp_s=1.0))
    rx.decode(first)  # session 1 was forgotten (the session then refuses its id)
    assert category(rx, first) == RejectCategory.REPLAYED
    a.forget()
    rx.decode(first)


def test_authenticator_parameters_are_validated() -> None:
    with pytest.raises(ConfigError, match="at least 16"):
        HmacAuthenticator(b"short")
    with pytest.raises(ValueError):
        HmacAuthenticator(KEY, tag_len=4)
    with pytest.raises(ValueError):
        HmacAuthenticator(KEY, window=0)
    assert "bytes>" in repr(HmacAuthenticator(KEY)) and KEY.hex() not in repr(
        HmacAuthenticator(KEY))


def test_replay_protection_can_be_disabled() -> None:
    tx, rx = Codec(HmacAuthenticator(KEY)), Codec(HmacAuthenticator(KEY,
                                                                    replay_protection=False))
    data = tx.encode(refs(), seq=10, session_id=SID, timestamp_s=1.0)
    rx.decode(data)
    rx.decode(data)


# --- sessions under attack -------------------------------------------------------------


class Recorder:
    """A CommandHandler that records what reached the robot."""

    def __init__(self) -> None:
        self.commands: list[CommandRequest] = []
        self.refs: list[m.SetMotorRefs] = []

    def handle_command(self, request: CommandRequest) -> CommandResult | None:
        self.commands.append(request)
        if request.cmd == MessageType.GET_SLAVES_DESCRIPTION:
            return CommandResult.ok(m.SlavesDescription(
                tuple(m.SlaveInfo(i, "drive", f"joint{i}", n, 0x4D41524D, 0x10402, 0x10000,
                                  0x4D000000 + i) for n, i in enumerate(IDS)),
                m.stream_layouts()))
        return CommandResult.ok()

    def handle_references(self, refs: m.SetMotorRefs, peer: Any, now: float) -> str | None:
        self.refs.append(refs)
        return None


class Pair:
    """A keyed client and server, joined by a perfect link, driven by hand."""

    def __init__(self, client_key: bytes = KEY) -> None:
        self.now = 10.0
        self.handler = Recorder()
        self.server = ServerSession(self.handler, authenticator=HmacAuthenticator(KEY),
                                    session_ids=lambda: SID)
        self.client = ClientSession(authenticator=HmacAuthenticator(client_key))
        self.captured: list[bytes] = []  # what a sniffer saw, both directions

    def deliver(self, out: list[Any]) -> list[Any]:
        events = []
        for item in out:
            if isinstance(item, Datagram):
                self.captured.append(item.data)
                events += self.client.receive(item.data, self.now)
            else:
                events.append(item)
        return events

    def command(self, body: Any) -> list[Any]:
        self.now += 0.001
        sent = self.client.request(body, self.now)
        self.captured.append(sent.data)
        return self.deliver(self.server.receive(sent.data, CLIENT, self.now))

    def reference(self, q: float) -> bytes:
        self.now += 0.004
        data = self.client.send_references(refs(q), self.now)
        self.captured.append(data)
        out = self.server.receive(data, CLIENT, self.now)
        assert not [d for d in out if isinstance(d, Datagram)]
        return data

    def controlled(self) -> None:
        for body in (m.Connect(0.004, "pytest"), m.GetSlavesDescription(),
                     m.StartMotors(tuple(m.MotorStart(i, ControlMode.POSITION,
                                                      (200, 0, 10, 0, 0)) for i in IDS))):
            assert any(isinstance(e, ReplyReceived) for e in self.command(body))
        self.reference(0.0)
        assert self.server.state == ServerState.MOTORS_CONTROLLED
        assert self.client.state == ClientState.MOTORS_CONTROLLED


def test_signed_session_runs_and_shared_authenticator_works() -> None:
    p = Pair()
    p.controlled()
    shared = HmacAuthenticator(KEY)  # one instance for both ends in one process
    server = ServerSession(Recorder(), authenticator=shared, session_ids=lambda: 7)
    client = ClientSession(authenticator=shared)
    sent = client.connect(0.004, 1.0)
    out = server.receive(sent.data, CLIENT, 1.0)
    events = client.receive(next(d for d in out if isinstance(d, Datagram)).data, 1.0)
    assert any(isinstance(e, ReplyReceived) for e in events)
    assert client.state == ClientState.CONNECTED


def test_client_with_the_wrong_key_gets_no_answer() -> None:
    p = Pair(client_key=OTHER_KEY)
    sent = p.client.connect(0.004, p.now)
    assert p.server.receive(sent.data, CLIENT, p.now) == [
        Rejected(RejectCategory.BAD_AUTH, "authentication tag rejected", CLIENT)]
    assert p.server.state == ServerState.IDLE


def test_attack_during_a_trajectory_changes_nothing() -> None:
    """10 000 each of unsigned, wrongly signed, replayed and foreign-session datagrams
    while references stream: none accepted, nothing new answered, the trajectory
    unaffected, every class counted."""
    p = Pair()
    p.controlled()
    sniffed = list(p.captured)  # CONNECT ... START, their replies, the first reference
    answered_before = set(sniffed)
    unkeyed, forger = Codec(), Codec(HmacAuthenticator(OTHER_KEY))
    insider = Codec(HmacAuthenticator(KEY))  # has the key, not the session
    reader = Codec(HmacAuthenticator(KEY, replay_protection=False))
    bodies: list[Any] = [refs(1.0), m.StopMotors(), m.EngageBrakes(), m.Disconnect(),
                         m.SetGains((m.MotorGains(11, (1e4, 0, 0, 0, 0)),)), m.QuitServer()]
    n = 10_000
    before = p.server.stats.as_dict()
    applied, commands = len(p.handler.refs), len(p.handler.commands)
    for i in range(n):
        body = bodies[i % len(bodies)]
        seq = 1_000_000 + i
        peer = CLIENT if i % 2 else ATTACKER  # spoofed source address, or the attacker's
        attacks = (
            unkeyed.encode(body, seq=seq, session_id=SID, timestamp_s=p.now),
            forger.encode(body, seq=seq, session_id=SID, timestamp_s=p.now),
            sniffed[i % len(sniffed)],
            insider.encode(body, seq=seq, session_id=SID + 1 + i % 3, timestamp_s=p.now),
        )
        for data in attacks:
            for d in p.server.receive(data, peer, p.now):
                if not isinstance(d, Datagram):
                    continue
                # a retransmitted request gets its cached reply; anything else a NACK
                assert d.data in answered_before or reader.decode(d.data).body.status \
                    != Status.OK, "an attack was ACKed"
            assert len(p.handler.commands) == commands, "an attack reached the robot"
        if i % 50 == 0:
            p.reference(0.001 * i)  # the trajectory goes on
    after = p.server.stats.as_dict()
    grew = {k: after[k] - before[k] for k in after}
    allowance = 9 * len(sniffed)  # first copy + 8 retransmissions per sniffed datagram
    assert grew["unsigned"] == n and grew["bad_auth"] == n
    assert n - allowance <= grew["replayed"] <= n
    assert grew["bad_session"] + grew["not_controller"] >= n
    assert grew["accepted"] <= n // 50 + 1 + n + allowance  # foreign ones decode, then refused
    # nothing reached the robot but our own references, and the state is ours
    assert len(p.handler.refs) == applied + n // 50
    assert all(r.records["position_ref_rad"][0] < 10.0 for r in p.handler.refs)
    assert p.server.state == ServerState.MOTORS_CONTROLLED
    assert p.server.controller == CLIENT and p.server.session_id == SID
    # and the client still commands the server
    assert any(isinstance(e, ReplyReceived) for e in p.command(m.Ping()))


def test_foreign_session_is_refused_by_the_server_session() -> None:
    p = Pair()
    p.controlled()
    insider = Codec(HmacAuthenticator(KEY))
    applied = len(p.handler.refs)
    out = p.server.receive(insider.encode(refs(2.0), seq=900, session_id=SID + 1,
                                          timestamp_s=p.now), CLIENT, p.now)
    assert out == [Rejected(RejectCategory.BAD_SESSION, f"references for session {SID + 1}",
                            CLIENT)]
    out = p.server.receive(insider.encode(m.StopMotors(), seq=901, session_id=SID + 1,
                                          timestamp_s=p.now), CLIENT, p.now)
    nack = Codec(HmacAuthenticator(KEY)).decode(
        next(d for d in out if isinstance(d, Datagram)).data).body
    assert nack.status == Status.BAD_SESSION
    assert len(p.handler.refs) == applied and p.server.state == ServerState.MOTORS_CONTROLLED
    assert p.server.stats.counts[RejectCategory.BAD_SESSION] == 2


def test_client_refuses_replayed_and_forged_server_datagrams() -> None:
    p = Pair()
    p.controlled()
    status = p.server.send_status(p.now)[0].data
    events = p.client.receive(status, p.now)
    assert any(isinstance(e, StatusReceived) for e in events)
    assert p.client.receive(status, p.now) == [Rejected(RejectCategory.REPLAYED, ANY)]
    forged = Codec().encode(m.ServerStatus.make(ServerState.MOTORS_STOPPED, 0, 0.004, 0,
                                                    m.StatusFigures()),
                            seq=10_000, session_id=SID, timestamp_s=p.now)
    assert p.client.receive(forged, p.now) == [Rejected(RejectCategory.UNSIGNED, ANY)]
    assert p.client.state == ClientState.MOTORS_CONTROLLED
    assert p.client.stats.counts[RejectCategory.REPLAYED] == 1


def test_lost_reply_is_recovered_by_retransmission_with_auth() -> None:
    p = Pair()
    p.controlled()
    sent = p.client.request(m.SetGains((m.MotorGains(11, (100.0, 0, 5, 0, 0)),)), p.now)
    lost = p.server.receive(sent.data, CLIENT, p.now)  # the ACK is lost
    assert [d for d in lost if isinstance(d, Datagram)]
    p.now += 1.01
    retry = [d for d in p.client.poll(p.now) if isinstance(d, bytes)]
    assert retry == [sent.data]
    events = p.deliver(p.server.receive(retry[0], CLIENT, p.now))
    assert any(isinstance(e, ReplyReceived) and e.attempts == 2 for e in events)
    assert sum(c.cmd == MessageType.SET_GAINS for c in p.handler.commands) == 1
    assert p.server.stats.counts[RejectCategory.DUPLICATE] == 1


def test_auth_overhead_is_small() -> None:
    import time

    tx, rx = Codec(HmacAuthenticator(KEY)), Codec(HmacAuthenticator(KEY))
    data = [tx.encode(refs(), seq=i, session_id=SID, timestamp_s=i * 0.002)
            for i in range(1, 2001)]
    t0 = time.perf_counter()
    for d in data:
        rx.decode(d)
    per_s = (time.perf_counter() - t0) / len(data)
    assert per_s < 200e-6  # generous; ~20 µs here (HMAC ~2 µs)


# --- keys ------------------------------------------------------------------------------


def _key_file(tmp_path: Path, content: bytes, mode: int = 0o600) -> Path:
    path = tmp_path / "marm.key"
    path.write_bytes(content)
    path.chmod(mode)
    return path


def test_key_from_a_hex_file(tmp_path: Path) -> None:
    key = generate_key()
    assert load_key(_key_file(tmp_path, key.hex().encode() + b"\n"), env={}) == key
    assert load_key(_key_file(tmp_path, b"0x" + key.hex().upper().encode()), env={}) == key
    spaced = b" ".join(key.hex()[i:i + 8].encode() for i in range(0, 64, 8))
    assert load_key(_key_file(tmp_path, spaced + b"\r\n"), env={}) == key


def test_key_from_a_raw_file(tmp_path: Path) -> None:
    key = b"\xff" + bytes(range(40))
    assert load_key(_key_file(tmp_path, key), env={}) == key


@pytest.mark.skipif(os.name != "posix", reason="POSIX permissions")
@pytest.mark.parametrize("mode", [0o640, 0o604, 0o660, 0o644, 0o700 | 0o007])
def test_group_or_world_accessible_key_file_is_refused(tmp_path: Path, mode: int) -> None:
    path = _key_file(tmp_path, generate_key().hex().encode(), mode)
    with pytest.raises(ConfigError, match="chmod 600") as info:
        load_key(path, env={})
    assert f"{stat.S_IMODE(path.stat().st_mode):04o}" in str(info.value)


def test_key_file_problems_are_clear(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="at least 16"):
        load_key(_key_file(tmp_path, b"00112233"), env={})
    with pytest.raises(ConfigError, match="odd number"):
        load_key(_key_file(tmp_path, b"0" * 33), env={})
    with pytest.raises(ConfigError, match="empty"):
        load_key(_key_file(tmp_path, b"\n"), env={})
    with pytest.raises(ConfigError, match="cannot open"):
        load_key(tmp_path / "nope.key", env={})
    with pytest.raises(ConfigError, match="not a regular file"):
        load_key(tmp_path, env={})
    with pytest.raises(ConfigError, match="at most"):
        load_key(_key_file(tmp_path, b"\xff" * 5000), env={})


def test_key_from_the_environment() -> None:
    key = generate_key(24)
    assert load_key(env={"MARM_KEY": key.hex()}) == key
    assert load_key(env={}) is None
    assert load_key(env={"MARM_KEY": "  "}) is None
    with pytest.raises(ConfigError, match="MARM_KEY: the key is 8 bytes; at least 16"):
        load_key(env={"MARM_KEY": "0011223344556677"})
    secret = "zz" + key.hex()[2:]
    with pytest.raises(ConfigError, match="not valid hex") as info:
        load_key(env={"MARM_KEY": secret})
    assert secret not in str(info.value)  # never echo key material


def test_key_file_wins_and_marm_key_file_is_read(tmp_path: Path) -> None:
    key, other = generate_key(), generate_key()
    path = _key_file(tmp_path, key.hex().encode())
    assert load_key(path, env={"MARM_KEY": other.hex()}) == key
    assert load_key(env={"MARM_KEY_FILE": str(path), "MARM_KEY": other.hex()}) == key
    assert len(generate_key()) == 32 and MIN_KEY_BYTES == 16
    with pytest.raises(ValueError):
        generate_key(8)
