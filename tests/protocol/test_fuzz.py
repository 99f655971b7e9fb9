"""Property-based fuzzing of the codec and the server session (hypothesis).

The codec over arbitrary bytes and over structurally valid envelopes with hostile bodies
(wrong types, NaN/inf, huge arrays, unknown ids and message types, overlong strings, deep
nesting): only RemoteProtocolError escapes and every datagram is counted exactly once.
``MARM_FUZZ_EXAMPLES`` sets the number of examples per property (default 150).
The server session over sequences of hostile, out-of-state and limit-violating messages:
it never raises, the handler sees only legal commands from the controller, and the state
never moves on a NACK. The long run is ``make fuzz`` (fuzz/fuzz_server.py).
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Iterator
from dataclasses import fields
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from marmctl.errors import RemoteProtocolError
from marmctl.protocol import messages as m
from marmctl.protocol.auth import HmacAuthenticator
from marmctl.protocol.codec import Codec, RejectCategory
from marmctl.protocol.messages import BODY_TYPES, ControlMode, MessageType, RefFlag, Status
from marmctl.protocol.session import (
    CommandRequest,
    CommandResult,
    Datagram,
    ServerSession,
)
from marmctl.protocol.states import SERVER_TABLE, ServerEvent, ServerState

KEY = b"fuzz-key-0123456789abcdef"
IDS = (11, 12, 13, 14, 15, 16, 21, 22, 23, 24, 25, 26, 31, 32, 33, 34, 35, 36)
CONTROLLER = ("127.0.0.1", 40000)
STRANGER = ("10.1.2.3", 40001)
SID = 777
pytestmark = pytest.mark.filterwarnings("ignore::hypothesis.errors.HypothesisWarning")
#: modest by default (the whole file runs in a few seconds); ``make fuzz`` raises it
EXAMPLES = int(os.environ.get("MARM_FUZZ_EXAMPLES", "150"))
FAST = settings(max_examples=EXAMPLES, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _refs(q: float = 0.0, flags: RefFlag = RefFlag.MULTI_REF) -> m.SetMotorRefs:
    return m.SetMotorRefs(flags, m.make_records(
        m.MOTOR_REF_DTYPE, 18, motor_id=IDS, control_mode=ControlMode.POSITION,
        position_ref_rad=q, gains=(200, 0, 10, 0, 0)))


#: one valid body per request type (what a client may send)
REQUESTS: list[Any] = [
    m.Connect(0.004, "fuzz"), m.Disconnect(), m.QuitServer(), m.Ping(), m.GetServerStatus(),
    m.SetPeriod(0.003), m.GetSlavesDescription(),
    m.StartMotors(tuple(m.MotorStart(i, ControlMode.POSITION, (200, 0, 10, 0, 0))
                        for i in IDS)),
    m.StopMotors(), m.ReleaseBrakes(), m.EngageBrakes(),
    m.SetGains((m.MotorGains(11, (100.0, 0.0, 5.0, 0.0, 0.0)),)), _refs(),
    _refs(flags=RefFlag.LAST_REF), m.SdoRead((m.SdoKey(11, "Statusword"),)),
    m.SdoWrite((m.SdoAssignment(11, "led", 1),)), m.SdoInfo(11), m.SetLeds((16,), True),
    m.ResetFaults(),
]
#: and some the server sends (a client never should)
STREAMS: list[Any] = [
    m.Reply(1, MessageType.PING, Status.OK, "", ServerState.CONNECTED, (), m.PingReply(1.0)),
    m.ServerStatus.make(ServerState.CONNECTED, 1, 0.004, 0, m.StatusFigures()),
    m.SafetyEvent(m.SafetyCause.RATE_DEGRADED, m.SafetyAction.RECOVERY,
                  ServerState.MOTORS_STOPPED, 0, 0, "x", {"a": 1.0}),
]


def wire_body(body: Any) -> dict[str, Any]:
    """The body map as it travels (from a real encoding)."""
    data = Codec().encode(body, seq=1, session_id=0, timestamp_s=0.0)
    envelope = msgpack.unpackb(data, raw=False)
    assert isinstance(envelope[5], dict)
    return envelope[5]


WIRE = [(int(b.MSG_TYPE), wire_body(b)) for b in REQUESTS + STREAMS]
FIELD_NAMES = sorted({f.name for cls in BODY_TYPES.values() for f in fields(cls)}
                     | {"records", "x", ""})


def envelope(msg_type: Any, body: Any, *, seq: Any = 9, ts: Any = 1.0, sid: Any = SID,
             version: Any = 1, key: bytes | None = None, tag: bytes | None = None) -> bytes:
    """A 7-element envelope as any sender could build it; signed with ``key``."""
    head = msgpack.packb([version, msg_type, seq, ts, sid, body], use_bin_type=True)
    prefix = b"\x97" + head[1:]
    if tag is None:
        tag = HmacAuthenticator(key).sign(prefix) if key else b""
    return prefix + bytes((0xC4, len(tag))) + tag


# --- hostile values ------------------------------------------------------------------

_SPECIAL = st.sampled_from([
    math.nan, math.inf, -math.inf, -0.0, 1e308, -1e308, 5e-324, 2**63 - 1, -(2**63),
    2**64 - 1, 0, -1, 1, 0xFFFF, 0x10000, 2**32, True, False, None, "", "x" * 65,
    "x" * 513, "x" * 4096, "\u0000", "\ud7ff" * 3, b"", b"\x00" * 44, b"\xff" * 45,
    b"\x00" * 16384, 9999, 0x3B, 0xD4, 0x12, 200, 255, 256,
])
_LEAF = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1)
         | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=80)
         | st.binary(max_size=120) | _SPECIAL)


def _deep(depth: int, inner: Any) -> Any:
    for _ in range(depth):
        inner = [inner]
    return inner


_HUGE = st.sampled_from([list(range(1024)), [math.nan] * 100, [{"a": 1}] * 300,
                         list(range(1025)), {f"k{i}": i for i in range(65)},
                         "y" * 4097, b"z" * 16385])
HOSTILE = st.recursive(
    _LEAF | _HUGE | st.builds(_deep, st.integers(5, 40), _LEAF),
    lambda c: st.lists(c, max_size=6) | st.dictionaries(
        st.sampled_from(FIELD_NAMES) | st.text(max_size=10), c, max_size=6),
    max_leaves=12)
MSG_TYPES = st.sampled_from([int(t) for t in MessageType]) | st.sampled_from(
    [0, 0x12, 0x3E, 0x41, 0x7F, 0x86, 0xBF, 0xC0, 0xFF, 0x100, -1, 2**32]) | st.integers(
    -(2**63), 2**64 - 1)


@st.composite
def hostile_body(draw: st.DrawFn) -> tuple[int, Any]:
    """A message type and a body: a valid body with fields replaced, removed, added or
    swapped, or a body of hostile structure."""
    kind = draw(st.integers(0, 5))
    if kind == 0:
        return draw(MSG_TYPES), draw(HOSTILE)
    msg_type, body = draw(st.sampled_from(WIRE))
    body = dict(body)
    if kind == 5:
        msg_type = draw(MSG_TYPES)  # a valid body under another (or no) type
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.integers(0, 3))
        keys = list(body)
        if op == 0 and keys:
            body[draw(st.sampled_from(keys))] = draw(HOSTILE)
        elif op == 1 and keys:
            del body[draw(st.sampled_from(keys))]
        elif op == 2:
            body[draw(st.sampled_from(FIELD_NAMES))] = draw(HOSTILE)
        elif keys:
            a, b = draw(st.sampled_from(keys)), draw(st.sampled_from(keys))
            body[a], body[b] = body[b], body[a]
    return msg_type, body


# --- the codec -----------------------------------------------------------------------


def decode_counted(codec: Codec, data: bytes) -> Any:
    """Decode; assert the only escape is RemoteProtocolError and the datagram is counted
    exactly once, under its category."""
    before = codec.stats.as_dict()
    try:
        msg = codec.decode(data)
    except RemoteProtocolError as exc:
        after = codec.stats.as_dict()
        diff = {k: after[k] - before[k] for k in after if after[k] != before[k]}
        assert diff == {RejectCategory(exc.category).value: 1}, (diff, exc)
        return None
    after = codec.stats.as_dict()
    assert after["accepted"] == before["accepted"] + 1
    assert sum(after.values()) == sum(before.values()) + 1
    return msg


@FAST
@given(st.binary(max_size=400))
def test_codec_over_arbitrary_bytes(data: bytes) -> None:
    for codec in (Codec(), Codec(HmacAuthenticator(KEY))):
        decode_counted(codec, data)


@FAST
@given(hostile_body(), st.booleans())
def test_codec_over_hostile_bodies(typed_body: tuple[int, Any], keyed: bool) -> None:
    msg_type, body = typed_body
    codec = Codec(HmacAuthenticator(KEY)) if keyed else Codec()
    msg = decode_counted(codec, envelope(msg_type, body, key=KEY if keyed else None))
    if msg is not None:  # whatever passes is a well-formed message that re-encodes
        Codec().encode(msg.body, seq=msg.seq, session_id=msg.session_id,
                       timestamp_s=msg.timestamp_s, validate=True)


@FAST
@given(st.sampled_from(range(len(WIRE))), HOSTILE, HOSTILE, HOSTILE, HOSTILE, st.data())
def test_codec_over_hostile_envelopes(i: int, seq: Any, ts: Any, sid: Any, version: Any,
                                      data: st.DataObject) -> None:
    msg_type, body = WIRE[i]
    use = data.draw(st.lists(st.booleans(), min_size=4, max_size=4))
    raw = envelope(msg_type, body, seq=seq if use[0] else 9, ts=ts if use[1] else 1.0,
                   sid=sid if use[2] else SID, version=version if use[3] else 1)
    decode_counted(Codec(), raw)
    tagged = envelope(msg_type, body, tag=data.draw(st.binary(max_size=40)))
    decode_counted(Codec(HmacAuthenticator(KEY)), tagged)


@FAST
@given(st.sampled_from(range(len(WIRE))), st.data())
def test_codec_over_mutated_signed_datagrams(i: int, data: st.DataObject) -> None:
    msg_type, body = WIRE[i]
    raw = bytearray(envelope(msg_type, body, key=KEY))
    for _ in range(data.draw(st.integers(1, 6))):
        op = data.draw(st.integers(0, 2))
        pos = data.draw(st.integers(0, len(raw) - 1))
        if op == 0:
            raw[pos] ^= 1 << data.draw(st.integers(0, 7))
        elif op == 1:
            raw.insert(pos, data.draw(st.integers(0, 255)))
        elif len(raw) > 1:
            del raw[pos]
    codec = Codec(HmacAuthenticator(KEY))
    msg = decode_counted(codec, bytes(raw))
    assert msg is None or bytes(raw) == envelope(msg_type, body, key=KEY)


# --- the server session ----------------------------------------------------------------


class Recorder:
    """A CommandHandler that validates like the robot side would and records calls."""

    def __init__(self) -> None:
        self.calls: list[tuple[CommandRequest, CommandResult]] = []
        self.refs: list[m.SetMotorRefs] = []

    def handle_command(self, request: CommandRequest) -> CommandResult | None:
        body = request.body
        ids: tuple[int, ...] = ()
        if isinstance(body, (m.StartMotors, m.SetGains)):
            ids = tuple(x.motor_id for x in body.motors)
        elif isinstance(body, (m.StopMotors, m.ReleaseBrakes, m.EngageBrakes,
                               m.ResetFaults)):
            ids = body.motor_ids
        unknown = sorted(set(ids) - set(IDS))
        if unknown:
            result = CommandResult.nack(Status.UNKNOWN_MOTOR, f"no motor {unknown}")
        elif request.cmd == MessageType.GET_SLAVES_DESCRIPTION:
            result = CommandResult.ok(m.SlavesDescription(
                tuple(m.SlaveInfo(i, "drive", f"j{i}", n, 1, 2, 3, 4)
                      for n, i in enumerate(IDS)), m.stream_layouts()))
        else:
            result = CommandResult.ok()
        self.calls.append((request, result))
        return result

    def handle_references(self, refs: m.SetMotorRefs, peer: Any, now: float) -> str | None:
        rec = refs.records
        if not set(rec["motor_id"].tolist()) <= set(IDS):
            return "unknown motor"
        if np.abs(rec["position_ref_rad"]).max() > 3.2:  # outside the joint limits
            return "position reference outside the joint limits"
        self.refs.append(refs)
        return None


_STATES = [ServerState.IDLE, ServerState.CONNECTED, ServerState.SLAVES_DESCRIBED,
           ServerState.MOTORS_STARTED, ServerState.MOTORS_CONTROLLED]


def server_in(state: ServerState, key: bytes | None) -> tuple[ServerSession, Recorder, int]:
    """A server session with a legitimate controller, driven to ``state``; returns the
    next free client sequence number."""
    handler = Recorder()
    auth = HmacAuthenticator(KEY) if key else None
    server = ServerSession(handler, authenticator=auth, session_ids=lambda: SID)
    steps: list[Any] = [m.Connect(0.004, "legit"), m.GetSlavesDescription(), REQUESTS[7]]
    seq = 1
    target = _STATES.index(state)
    codec = Codec(HmacAuthenticator(KEY) if key else None)
    for body in steps[:target]:
        sid = 0 if isinstance(body, m.Connect) else SID
        server.receive(codec.encode(body, seq=seq, session_id=sid, timestamp_s=1.0),
                       CONTROLLER, 1.0)
        seq += 1
    if state == ServerState.MOTORS_CONTROLLED:
        server.receive(codec.encode(_refs(), seq=seq, session_id=SID, timestamp_s=1.0),
                       CONTROLLER, 1.0)
        seq += 1
    assert server.state == state
    handler.calls.clear()
    handler.refs.clear()
    return server, handler, seq


@st.composite
def hostile_datagram(draw: st.DrawFn, seqs: Iterator[int]) -> tuple[bytes, Any]:
    """From the controller's address (spoofed or real) or a stranger's: out-of-state and
    limit-violating requests, references outside limits, hostile bodies, bytes."""
    peer = draw(st.sampled_from([CONTROLLER, STRANGER]))
    kind = draw(st.integers(0, 4))
    sid = draw(st.sampled_from([SID, SID, 0, SID + 1, 2**32 - 1]))
    s = next(seqs) if draw(st.booleans()) else draw(
        st.sampled_from([1, 2, 2**32 - 1]) | st.integers(1, 2**32 - 1))
    if kind == 0:  # a valid request with a fresh seq and the session, whatever the state
        req = draw(st.sampled_from(REQUESTS))
        return envelope(int(req.MSG_TYPE), wire_body(req), seq=next(seqs),
                        sid=0 if isinstance(req, m.Connect) else SID), peer
    if kind == 1:
        req = draw(st.sampled_from(REQUESTS))
        return envelope(int(req.MSG_TYPE), wire_body(req), seq=s, sid=sid), peer
    if kind == 2:  # limits: periods out of range, ids unknown, references out of range
        choice = draw(st.integers(0, 3))
        body: Any
        if choice == 0:
            period = draw(st.floats(0.0, 1.0))
            t = draw(st.sampled_from([MessageType.SET_PERIOD, MessageType.CONNECT]))
            body = (m.SetPeriod(period) if t == MessageType.SET_PERIOD
                    else m.Connect(period, "fuzz"))
        elif choice == 1:
            ids = tuple(draw(st.lists(st.integers(1, 127), min_size=1, max_size=5,
                                      unique=True)))
            body = draw(st.sampled_from([m.StopMotors(ids), m.ReleaseBrakes(ids),
                                         m.StartMotors(tuple(m.MotorStart(
                                             i, ControlMode.POSITION) for i in ids))]))
        else:
            q = draw(st.floats(-100.0, 100.0))
            body = _refs(q, draw(st.sampled_from([RefFlag.MULTI_REF, RefFlag.LAST_REF])))
        return envelope(int(body.MSG_TYPE), wire_body(body), seq=s, sid=sid), peer
    if kind == 3:
        msg_type, hostile = draw(hostile_body())
        return envelope(msg_type, hostile, seq=s, sid=sid), peer
    return draw(st.binary(max_size=200)), peer


def _reply_of(data: bytes) -> m.Reply | None:
    msg = Codec().decode(data)  # the unkeyed server's own output always decodes
    return msg.body if isinstance(msg.body, m.Reply) else None


def check_one(server: ServerSession, handler: Recorder, data: bytes, peer: Any) -> None:
    """Feed one datagram and check the invariants."""
    state, ctl, sid = server.state, server.controller, server.session_id
    n_calls, n_refs = len(handler.calls), len(handler.refs)
    out = server.receive(data, peer, 2.0)  # never raises
    new_calls = handler.calls[n_calls:]
    assert len(new_calls) <= 1
    for request, _ in new_calls:
        event = ServerEvent(request.cmd.value)
        assert (state, event) in SERVER_TABLE, f"{request.cmd.name} reached the handler " \
                                               f"in {state.name}"
        assert isinstance(request.body, BODY_TYPES[request.cmd])
        if request.cmd != MessageType.CONNECT:
            assert peer == ctl, "a command from a non-controller reached the handler"
        assert request.cmd not in (MessageType.PING, MessageType.GET_SERVER_STATUS)
    if len(handler.refs) > n_refs:
        assert peer == ctl and state in (ServerState.MOTORS_STARTED,
                                         ServerState.MOTORS_CONTROLLED)
    replies = [r for d in out if isinstance(d, Datagram)
               and (r := _reply_of(d.data)) is not None]
    moved = server.state != state
    if moved:
        acked = any(r.status == Status.OK for r in replies)
        assert acked or len(handler.refs) > n_refs, \
            f"state moved {state.name} -> {server.state.name} without an ACK"
    if replies and all(r.status != Status.OK for r in replies):
        assert not moved, "the state moved on a NACK"
        assert all(res.status != Status.OK for _, res in new_calls)
    if not moved:
        assert server.controller == ctl or state == ServerState.IDLE
        assert server.session_id == sid or state == ServerState.IDLE


@FAST
@given(st.sampled_from(_STATES), st.data())
def test_server_session_over_hostile_sequences(state: ServerState,
                                               data: st.DataObject) -> None:
    server, handler, seq = server_in(state, key=None)
    seqs = itertools.count(seq)
    for _ in range(data.draw(st.integers(1, 12))):
        raw, peer = data.draw(hostile_datagram(seqs))
        check_one(server, handler, raw, peer)
    # the legitimate client is still served (if it still has its session)
    ping = Codec().encode(m.Ping(), seq=3_000_000_000, session_id=server.session_id,
                          timestamp_s=3.0)
    out = server.receive(ping, server.controller or CONTROLLER, 3.0)
    assert [d for d in out if isinstance(d, Datagram)], "no answer to a ping"


@FAST
@given(st.sampled_from(_STATES), st.data())
def test_keyed_server_ignores_everything_unsigned_or_forged(state: ServerState,
                                                            data: st.DataObject) -> None:
    server, handler, seq = server_in(state, key=KEY)
    seqs = itertools.count(seq)
    before = server.stats.as_dict()
    n = data.draw(st.integers(1, 12))
    for _ in range(n):
        raw, peer = data.draw(hostile_datagram(seqs))
        if data.draw(st.booleans()) and raw[:1] == b"\x97" and raw[-2:] == b"\xc4\x00":
            raw = raw[:-2] + b"\xc4\x10" + data.draw(st.binary(min_size=16, max_size=16))
        out = server.receive(raw, peer, 2.0)
        assert not [d for d in out if isinstance(d, Datagram)], "answered an attacker"
    assert handler.calls == [] and handler.refs == [] and server.state == state
    after = server.stats.as_dict()
    assert after["accepted"] == before["accepted"]
    assert sum(after.values()) - sum(before.values()) == n


def test_every_request_type_in_every_state_from_the_controller() -> None:
    """The whole (state, request) table, exhaustively: the handler is called exactly for
    the legal pairs and the state moves exactly as the table says."""
    for state in _STATES:
        for req in REQUESTS:
            server, handler, seq = server_in(state, key=None)
            sid = 0 if isinstance(req, m.Connect) else SID
            data = Codec().encode(req, seq=seq, session_id=sid, timestamp_s=2.0)
            check_one(server, handler, data, CONTROLLER)
            event = ServerEvent(req.MSG_TYPE.value)
            legal = (state, event) in SERVER_TABLE
            if req.MSG_TYPE in (MessageType.PING, MessageType.GET_SERVER_STATUS,
                                MessageType.SET_MOTOR_REFS, MessageType.QUIT_SERVER):
                continue
            assert bool(handler.calls) == legal, (state, req.MSG_TYPE)
            if legal and state != ServerState.IDLE:
                assert server.state in (SERVER_TABLE[(state, event)], ServerState.IDLE)
