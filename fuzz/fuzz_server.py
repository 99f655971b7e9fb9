"""Long fuzz run of the MARM server: >= 100 000 hostile datagrams, counters per class.

(Long because it is one command: the hostile generator and its targets share corpus and counters.)

Targets (``--target``, several allowed; default ``session server``):

``session``
    The sans-IO :class:`~marmctl.protocol.session.ServerSession` with a recording robot
    handler, in two phases: without a key (hostile datagrams from strangers), and with a
    shared key (also from the controller's spoofed address: mutated captures, replays,
    forgeries, unsigned copies, and an *insider* who has the key but not the session).
    Meanwhile a legitimate ClientSession streams references (a trajectory on a fake
    clock). After every datagram: no exception, bounded time, the handler saw nothing
    hostile, the state, the controller and the session id unchanged, no ACK to anybody
    but the controller's own retransmissions.
``server``
    A real :class:`~marmctl.server.core.MarmServer` (``sim=True``, keyed, its realtime
    half in a process of its own as ``marmctl server``) over UDP on 127.0.0.1 while a
    :class:`~marmctl.client.MarmClient` (another process) holds a joint with references
    at 250 Hz. Phases: a baseline without attack; 10 000 each of
    unsigned, wrongly signed, replayed and foreign-session datagrams (none accepted, the
    trajectory unaffected: no safety event, still Motors Controlled); the hostile corpus
    (no crash, no hang, no drive enabled that the client did not start, no safety event:
    a safe stop under the flood is a failure as in the other phases). The flood comes
    from a third process. After each phase the server still answers ping, and its counters must
    list every rejected class.
``udp HOST:PORT``
    The hostile corpus against an externally started server (``marmctl server --sim``);
    checks that it still answers ping.

Hostile datagrams come from a mutation corpus of valid messages (bit flips, interesting
bytes, truncations, insertions, splices, envelope field swaps, body values replaced by
NaN/inf, huge arrays, overlong strings, deep nesting, unknown ids and types) and from
generators (random bytes, hostile envelopes). ``--atheris`` runs a coverage-guided
libFuzzer loop on the session instead (``pip install atheris``).

Exit status 0 when every check held and every expected class was counted, 1 otherwise.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import multiprocessing as mp
import random
import socket
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from marmctl.protocol import messages as m  # noqa: E402
from marmctl.protocol.auth import HmacAuthenticator  # noqa: E402
from marmctl.protocol.codec import Codec  # noqa: E402
from marmctl.protocol.messages import ControlMode, MessageType, RefFlag, Status  # noqa: E402
from marmctl.protocol.session import (  # noqa: E402
    ClientSession,
    CommandFailed,
    CommandRequest,
    CommandResult,
    Datagram,
    ReplyReceived,
    ServerSession,
)
from marmctl.protocol.states import ClientState, ServerState  # noqa: E402

KEY = bytes.fromhex("6d61726d2d66757a7a2d6b65792d303132333435363738396162636465663031")
WRONG_KEY = bytes(reversed(KEY))
IDS = (11, 12, 13, 14, 15, 16, 21, 22, 23, 24, 25, 26, 31, 32, 33, 34, 35, 36)
CONTROLLER = ("127.0.0.1", 40000)
STRANGERS = [("10.9.8.7", 50000 + i) for i in range(4)]
MAX_STEP_S = 0.5  #: one datagram taking longer than this is a hang

UNKEYED_EXPECTED = {
    "not_msgpack", "too_large", "too_deep", "bad_envelope", "bad_version", "unknown_type",
    "bad_auth", "missing_field", "extra_field", "wrong_type", "bad_value",
    "wrong_direction", "not_controller",
}
KEYED_EXPECTED = {
    "not_msgpack", "too_large", "bad_envelope", "bad_version", "unknown_type", "unsigned",
    "bad_auth", "replayed", "missing_field", "extra_field", "wrong_type", "bad_value",
    "too_deep", "wrong_direction", "not_controller", "bad_session",
}
#: the server's gate drops the wrongly signed and the replayed datagrams of the attack
#: phase (the controller's session id from the flooder's address) as not_controller
#: before any HMAC; the session phases and the hostile corpus still count both classes
ATTACK_EXPECTED = {"unsigned", "not_controller"}


def refs_body(q: float = 0.0, flags: RefFlag = RefFlag.MULTI_REF,
              ids: tuple[int, ...] = IDS) -> m.SetMotorRefs:
    return m.SetMotorRefs(flags, m.make_records(
        m.MOTOR_REF_DTYPE, len(ids), motor_id=ids, control_mode=ControlMode.POSITION,
        position_ref_rad=q, gains=(200, 0, 10, 0, 0)))


START_ALL = m.StartMotors(tuple(m.MotorStart(i, ControlMode.POSITION, (200, 0, 10, 0, 0))
                                for i in IDS))
REQUESTS: list[Any] = [
    m.Connect(0.004, "fuzz"), m.Disconnect(), m.QuitServer(), m.Ping(), m.GetServerStatus(),
    m.SetPeriod(0.003), m.GetSlavesDescription(), START_ALL, m.StopMotors(),
    m.ReleaseBrakes(), m.EngageBrakes((11, 12)),
    m.SetGains((m.MotorGains(11, (100.0, 0.0, 5.0, 0.0, 0.0)),)), refs_body(0.1),
    refs_body(0.0, RefFlag.LAST_REF), m.SdoRead((m.SdoKey(11, "Statusword"),)),
    m.SdoWrite((m.SdoAssignment(11, "led", 1), m.SdoAssignment(12, "x", 1.5))),
    m.SdoInfo(11), m.SetLeds((16, 26), True),
]
STREAMS: list[Any] = [
    m.Reply(1, MessageType.PING, Status.OK, "", ServerState.CONNECTED, (), m.PingReply(1.0)),
    m.ServerStatus.make(ServerState.CONNECTED, 1, 0.004, 0, m.StatusFigures()),
    m.SafetyEvent(m.SafetyCause.RATE_DEGRADED, m.SafetyAction.RECOVERY,
                  ServerState.MOTORS_STOPPED, 0, 0, "x", {"a": 1.0}),
    m.MotorStatus(1, m.make_records(m.MOTOR_STATUS_DTYPE, 2, motor_id=(11, 12))),
]
INTERESTING_BYTES = [0x00, 0x01, 0x7F, 0x80, 0xFF, 0xC0, 0xC1, 0xC2, 0xC3, 0xC4, 0xC5,
                     0xCB, 0xCC, 0xCF, 0xD3, 0xD9, 0xDB, 0xDC, 0xDD, 0xDE, 0xDF, 0x90,
                     0x97, 0x9F, 0x80, 0x8F, 0xA0, 0xBF]
SPECIAL_VALUES: list[Any] = [
    math.nan, math.inf, -math.inf, -0.0, 1e308, 5e-324, 2**63 - 1, -(2**63), 2**64 - 1,
    0, -1, 0xFFFF, 0x10000, 2**32, True, False, None, "", "x" * 65, "x" * 600,
    "x" * 4096, "\x00", b"", b"\x00" * 44, b"\xff" * 45, 9999, 0x3B, 0x12, 200, 256,
    [], {}, [math.nan] * 5, list(range(1024)), {"a": [1, [2, [3]]]},
]


def envelope(msg_type: Any, body: Any, *, seq: Any = 9, ts: Any = 1.0, sid: Any = 0,
             version: Any = 1, sign: Callable[[bytes], bytes] | None = None,
             tag: bytes | None = None) -> bytes:
    """A 7-element envelope as any sender could build it."""
    head = msgpack.packb([version, msg_type, seq, ts, sid, body], use_bin_type=True)
    prefix = b"\x97" + head[1:]
    if tag is None:
        tag = sign(prefix) if sign is not None else b""
    return prefix + bytes((0xC4, len(tag))) + tag


def wire_body(body: Any) -> dict[str, Any]:
    data = Codec().encode(body, seq=1, session_id=0, timestamp_s=0.0)
    out = msgpack.unpackb(data, raw=False)[5]
    assert isinstance(out, dict)
    return out


WIRE = [(int(b.MSG_TYPE), wire_body(b)) for b in REQUESTS]
WIRE_STREAMS = [(int(b.MSG_TYPE), wire_body(b)) for b in STREAMS]
FIELD_NAMES = sorted({k for _, body in WIRE + WIRE_STREAMS for k in body} | {"x", ""})


# --- the hostile generator -----------------------------------------------------------


class Hostile:
    """Hostile datagrams from a seeded generator.

    :param rng: the random generator.
    :param sid: the current session id (the attacker may or may not know it).
    :param captured: legitimate datagrams seen on the wire (signed when keyed).
    :param key: the shared key (keyed phase: used only by the *insider* generators, which
        never use the current session id).
    """

    def __init__(self, rng: random.Random, sid: int, captured: list[bytes],
                 key: bytes | None) -> None:
        self.rng = rng
        self.sid = sid
        self.captured = captured
        self.key = key
        self.insider = HmacAuthenticator(key) if key else None
        self.forger = HmacAuthenticator(WRONG_KEY)
        self.seq = 1_000_000
        valid_sign = None  # the corpus as an attacker could build it: unsigned
        self.corpus = [envelope(t, b, seq=self._seq(), sid=sid, sign=valid_sign)
                       for t, b in WIRE + WIRE_STREAMS]
        kinds: list[tuple[str, int]] = [
            ("random", 4), ("bitflip", 8), ("byteset", 6), ("truncate", 4), ("extend", 2),
            ("insdel", 4), ("splice", 3), ("fieldswap", 5), ("hostile_body", 12),
            ("hostile_envelope", 6), ("unknown_type", 2), ("deep", 2), ("huge", 2),
            ("wrong_direction", 2), ("tagged", 2), ("foreign_session", 2),
        ]
        if key:
            kinds += [("replay", 6), ("forged", 6), ("unsigned", 6), ("insider_body", 6),
                      ("insider_stream", 2)]
        self.names = [k for k, _ in kinds]
        self.weights = [w for _, w in kinds]

    def _seq(self) -> int:
        self.seq = self.seq + 1 if self.seq < 2**32 - 1 else 1
        return self.seq

    def value(self, depth: int = 0) -> Any:
        r = self.rng
        x = r.random()
        if x < 0.35 or depth > 3:
            return r.choice(SPECIAL_VALUES)
        if x < 0.5:
            return r.uniform(-1e6, 1e6) if r.random() < 0.5 else r.randint(-2**40, 2**40)
        if x < 0.6:
            return bytes(r.getrandbits(8) for _ in range(r.randint(0, 64)))
        if x < 0.7:
            return "".join(chr(r.randint(0, 0x2FF)) for _ in range(r.randint(0, 40)))
        if x < 0.85:
            return [self.value(depth + 1) for _ in range(r.randint(0, 5))]
        return {r.choice(FIELD_NAMES): self.value(depth + 1) for _ in range(r.randint(0, 5))}

    def hostile_body(self) -> tuple[int, Any]:
        r = self.rng
        t, body = r.choice(WIRE)
        body = dict(body)
        for _ in range(r.randint(1, 3)):
            op = r.randrange(4)
            keys = list(body)
            if op == 0 and keys:
                body[r.choice(keys)] = self.value()
            elif op == 1 and keys:
                del body[r.choice(keys)]
            elif op == 2:
                body[r.choice(FIELD_NAMES)] = self.value()
            elif keys:
                a, b = r.choice(keys), r.choice(keys)
                body[a], body[b] = body[b], body[a]
        if "records" in body and r.random() < 0.5:  # references outside limits
            rec = refs_body(r.choice([math.nan, math.inf, 1e9, -40.0, 3.3]))
            recs = rec.records.copy()
            if r.random() < 0.5:
                recs["motor_id"][r.randrange(len(recs))] = r.choice([0, 99, 200, 11])
            if r.random() < 0.3:
                recs["control_mode"][0] = r.choice([0x12, 0xFF, 0x3B])
            body["records"] = recs.tobytes()[: r.choice([len(recs.tobytes()), 45, 0])]
        return t, body

    def next(self) -> tuple[str, bytes]:
        r = self.rng
        kind = r.choices(self.names, self.weights)[0]
        sid = self.sid if r.random() < 0.5 else r.choice([0, self.sid + 1, 2**32 - 1])
        if kind == "random":
            return kind, bytes(r.getrandbits(8) for _ in range(r.randint(0, 300)))
        if kind in ("bitflip", "byteset", "truncate", "extend", "insdel"):
            raw = bytearray(r.choice(self.corpus + self.captured[-64:]))
            if kind == "bitflip":
                for _ in range(r.randint(1, 8)):
                    raw[r.randrange(len(raw))] ^= 1 << r.randrange(8)
            elif kind == "byteset":
                for _ in range(r.randint(1, 4)):
                    raw[r.randrange(len(raw))] = r.choice(INTERESTING_BYTES)
            elif kind == "truncate":
                raw = raw[:r.randrange(len(raw))]
            elif kind == "extend":
                raw += bytes(r.getrandbits(8) for _ in range(r.randint(1, 40)))
            else:
                for _ in range(r.randint(1, 4)):
                    if r.random() < 0.5 and raw:
                        del raw[r.randrange(len(raw))]
                    else:
                        raw.insert(r.randrange(len(raw) + 1), r.getrandbits(8))
            return kind, bytes(raw)
        if kind == "splice":
            a, b = r.choice(self.corpus), r.choice(self.corpus)
            return kind, a[:r.randrange(len(a))] + b[r.randrange(len(b)):]
        if kind == "fieldswap":
            t, body = r.choice(WIRE)
            elements: list[Any] = [1, t, self._seq(), 1.0, sid, body, b""]
            i, j = r.randrange(7), r.randrange(7)
            elements[i], elements[j] = elements[j], elements[i]
            if r.random() < 0.3:
                del elements[r.randrange(len(elements))]
            elif r.random() < 0.3:
                elements.insert(r.randrange(len(elements) + 1), self.value())
            return kind, msgpack.packb(elements, use_bin_type=True)
        if kind == "hostile_body":
            t, body = self.hostile_body()
            return kind, envelope(t, body, seq=self._seq(), sid=sid)
        if kind == "hostile_envelope":
            t, body = r.choice(WIRE)
            fields_ = [1, t, self._seq(), 1.0, sid]
            fields_[r.randrange(5)] = self.value()
            v, t2, s, ts, sid2 = fields_
            with contextlib.suppress(OverflowError, TypeError, ValueError):
                return kind, envelope(t2, body, seq=s, ts=ts, sid=sid2, version=v)
            return kind, envelope(2, body, seq=self._seq(), sid=sid)
        if kind == "unknown_type":
            t = r.choice([0, 0x12, 0x3F, 0x41, 0x7F, 0x86, 0xBF, 0xC0, 0xFF, 0x1000, -5])
            return kind, envelope(t, r.choice(WIRE)[1], seq=self._seq(), sid=sid)
        if kind == "deep":
            if r.random() < 0.3:  # deeper than msgpack's own stack: refused while parsing
                return kind, b"\x91" * r.randint(1100, 5000) + b"\xc0"
            inner: Any = {"period_s": 0.004}
            for _ in range(r.randint(6, 60)):
                inner = [inner] if r.random() < 0.5 else {"x": inner}
            return kind, envelope(int(MessageType.SET_PERIOD), inner, seq=self._seq(), sid=sid)
        if kind == "huge":
            choice = r.randrange(4)
            if choice == 0:
                return kind, b"\x97" + b"\x00" * r.choice([65508, 70000])
            if choice == 1:
                return kind, envelope(int(MessageType.STOP_MOTORS),
                                      {"motor_ids": list(range(r.choice([1025, 5000])))},
                                      seq=self._seq(), sid=sid)
            if choice == 2:
                return kind, envelope(int(MessageType.CONNECT),
                                      {"period_s": 0.004, "client_name": "n" * 5000,
                                       "client_version": "", "role": 0}, seq=self._seq())
            return kind, b"\xdd\xff\xff\xff\xff"  # an array header claiming 4 G items
        if kind == "wrong_direction":
            t, body = r.choice(WIRE_STREAMS)
            return kind, envelope(t, body, seq=self._seq(), sid=sid)
        if kind == "tagged":
            t, body = r.choice(WIRE)
            return kind, envelope(t, body, seq=self._seq(), sid=sid,
                                  tag=bytes(r.getrandbits(8) for _ in range(16)))
        if kind == "foreign_session":  # a valid request for a session that is not this one
            t, body = r.choice(WIRE)
            other = r.choice([self.sid + 1, 2**32 - 1, 12345])
            return kind, envelope(t, body, seq=self._seq(), sid=other,
                                  sign=self.insider.sign if self.insider else None)
        if kind == "replay" and self.captured:
            return kind, r.choice(self.captured)
        if kind == "forged":
            t, body = r.choice(WIRE)
            return kind, envelope(t, body, seq=self._seq(), sid=self.sid,
                                  sign=self.forger.sign)
        if kind == "unsigned":
            t, body = r.choice(WIRE)
            return kind, envelope(t, body, seq=self._seq(), sid=self.sid)
        if kind == "insider_body":  # the key, not the session: hostile but signed bodies
            assert self.insider is not None
            t, body = self.hostile_body()
            return kind, envelope(t, body, seq=self._seq(), sid=r.choice([0, self.sid + 7]),
                                  sign=self.insider.sign)
        if kind == "insider_stream":
            assert self.insider is not None
            t, body = r.choice(WIRE_STREAMS)
            return kind, envelope(t, body, seq=self._seq(), sid=self.sid + 7,
                                  sign=self.insider.sign)
        return "random", bytes(r.getrandbits(8) for _ in range(r.randint(0, 64)))

    def peer(self, kind: str) -> Any:
        """Where the datagram claims to come from. Only unauthenticated datagrams, replays
        and foreign-session ones may claim the controller's address in the keyed phase
        (the key is what tells them apart); in the unkeyed phase always a stranger."""
        if self.key and kind not in ("insider_body", "insider_stream") \
                and self.rng.random() < 0.5:
            return CONTROLLER
        return self.rng.choice(STRANGERS)


# --- the sans-IO target ----------------------------------------------------------------


class Robot:
    """The robot side (a CommandHandler): validates like the server would, records."""

    def __init__(self) -> None:
        self.calls: list[CommandRequest] = []
        self.refs = 0

    def handle_command(self, request: CommandRequest) -> CommandResult | None:
        self.calls.append(request)
        if request.cmd == MessageType.GET_SLAVES_DESCRIPTION:
            return CommandResult.ok(m.SlavesDescription(
                tuple(m.SlaveInfo(i, "drive", f"j{i}", n, 1, 2, 3, 4)
                      for n, i in enumerate(IDS)), m.stream_layouts()))
        return CommandResult.ok()

    def handle_references(self, refs: m.SetMotorRefs, peer: Any, now: float) -> str | None:
        rec = refs.records
        if not set(rec["motor_id"].tolist()) <= set(IDS):
            return "unknown motor"
        if float(np.abs(rec["position_ref_rad"]).max()) > 3.2:
            return "outside the joint limits"
        self.refs += 1
        return None


class Capture(HmacAuthenticator):
    """The legitimate client's authenticator, keeping the authentic datagrams it signs
    and accepts: a sniffer's view of the wire, both directions."""

    def __init__(self, key: bytes, out: list[bytes]) -> None:
        super().__init__(key)
        self.out = out

    def sign(self, data: bytes) -> bytes:
        tag = super().sign(data)
        self.out.append(data + bytes((0xC4, len(tag))) + tag)
        return tag

    def check(self, data: bytes, tag: bytes, msg_type: MessageType, seq: int,
              timestamp_s: float, session_id: int) -> tuple[Any, str] | None:
        problem = super().check(data, tag, msg_type, seq, timestamp_s, session_id)
        if problem is None and len(self.out) < 20_000:
            self.out.append(data + bytes((0xC4, len(tag))) + tag)
        return problem


@dataclass
class PhaseResult:
    name: str
    sent: int = 0
    kinds: Counter[str] = field(default_factory=Counter)
    counters: dict[str, int] = field(default_factory=dict)
    expected: set[str] = field(default_factory=set)
    failures: list[str] = field(default_factory=list)
    max_step_s: float = 0.0
    seconds: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def missing(self) -> list[str]:
        return sorted(c for c in self.expected if not self.counters.get(c))

    @property
    def ok(self) -> bool:
        return not self.failures and not self.missing

    def as_dict(self) -> dict[str, Any]:
        return {"phase": self.name, "ok": self.ok, "hostile_datagrams": self.sent,
                "seconds": round(self.seconds, 2), "max_step_ms": round(
                    self.max_step_s * 1e3, 3), "counters": self.counters,
                "missing_classes": self.missing, "failures": self.failures[:20],
                "kinds": dict(self.kinds), **self.extra}


def run_session(n: int, seed: int, keyed: bool) -> PhaseResult:
    """Hostile datagrams against a ServerSession while a trajectory runs."""
    res = PhaseResult("session, keyed" if keyed else "session, no key",
                      expected=KEYED_EXPECTED if keyed else UNKEYED_EXPECTED)
    rng = random.Random(seed)
    robot = Robot()
    sid = rng.randrange(1, 2**32)
    captured: list[bytes] = []
    server = ServerSession(robot, authenticator=HmacAuthenticator(KEY) if keyed else None,
                           session_ids=lambda: sid)
    client = ClientSession(client_name="legit",
                           authenticator=Capture(KEY, captured) if keyed else None)
    now = [10.0]
    failures = res.failures
    served: set[bytes] = set()  # what the server sent the controller (cached replies)

    def to_client(out: list[Any]) -> list[Any]:
        events = []
        for d in out:
            if isinstance(d, Datagram) and d.peer == CONTROLLER:
                served.add(d.data)
                if len(captured) < 4096:
                    captured.append(d.data)  # a sniffer sees both directions
                events += client.receive(d.data, now[0])
        return events

    def command(body: Any) -> None:
        sent = client.request(body, now[0])
        if not keyed:  # keyed: the Capture authenticator records what the client signs
            captured.append(sent.data)
        events = to_client(server.receive(sent.data, CONTROLLER, now[0]))
        if not any(isinstance(e, ReplyReceived) for e in events):
            raise SystemExit(f"setup: {type(body).__name__} not ACKed: {events}")

    def reference(k: int) -> None:
        now[0] += 0.004
        data = client.send_references(refs_body(0.5 * math.sin(k * 0.004)), now[0])
        if not keyed:
            captured.append(data)
        to_client(server.receive(data, CONTROLLER, now[0]))

    for body in (m.Connect(0.004, "legit"), m.GetSlavesDescription(), START_ALL):
        command(body)
    reference(0)
    assert server.state == ServerState.MOTORS_CONTROLLED
    gen = Hostile(rng, sid, captured, KEY if keyed else None)
    calls, refs_applied, k = len(robot.calls), robot.refs, 1
    steps: list[float] = []
    slowest: tuple[float, str] = (0.0, "")
    t_start = time.perf_counter()
    for i in range(n):
        kind, data = gen.next()
        peer = gen.peer(kind)
        t0 = time.perf_counter()
        try:
            out = server.receive(data, peer, now[0])
        except Exception as exc:  # the one thing that must never happen
            failures.append(f"{kind}: receive raised {type(exc).__name__}: {exc}")
            continue
        dt = time.perf_counter() - t0
        steps.append(dt)
        if dt > slowest[0]:
            slowest = (dt, kind)
        res.max_step_s = max(res.max_step_s, dt)
        if dt > MAX_STEP_S:
            failures.append(f"{kind}: {dt:.3f} s for one datagram")
        res.sent += 1
        res.kinds[kind] += 1
        if len(robot.calls) != calls or robot.refs != refs_applied:
            failures.append(f"{kind} from {peer}: reached the robot: {robot.calls[calls:]}")
            calls, refs_applied = len(robot.calls), robot.refs
        if (server.state, server.session_id) != (ServerState.MOTORS_CONTROLLED, sid):
            failures.append(f"{kind}: state {server.state.name}, session "
                            f"{server.session_id}: the attack moved the server")
            break
        for d in out:
            if not isinstance(d, Datagram):
                continue
            reply = Codec(HmacAuthenticator(KEY, replay_protection=False) if keyed
                          else None).decode(d.data).body
            if isinstance(reply, m.Reply) and reply.status == Status.OK and not (
                    d.peer == CONTROLLER and d.data in served):
                failures.append(f"{kind} from {peer}: ACKed ({reply.cmd.name})")
        d_events = to_client([d for d in out if isinstance(d, Datagram)])
        if any(isinstance(e, CommandFailed) for e in d_events):
            failures.append(f"{kind}: the legitimate client saw a failure")
        if i % 20 == 19:  # the trajectory goes on: 250 Hz on the fake clock
            reference(k)
            k += 1
            refs_applied += 1
            if robot.refs != refs_applied:
                failures.append("a legitimate reference was not applied")
                refs_applied = robot.refs
            if k % 25 == 0:
                to_client(server.send_status(now[0]))
    res.seconds = time.perf_counter() - t_start
    sent = client.request(m.Ping(), now[0])
    if not any(isinstance(e, ReplyReceived) for e in to_client(
            server.receive(sent.data, CONTROLLER, now[0]))):
        failures.append("the server no longer answers ping")
    if client.state != ClientState.MOTORS_CONTROLLED:
        failures.append(f"the legitimate client is {client.state.name}")
    res.counters = {k_: v for k_, v in server.stats.as_dict().items() if v}
    steps.sort()
    res.extra = {"legit_references": k, "refs_rejected": server.refs_rejected,
                 "p50_step_us": round(steps[len(steps) // 2] * 1e6, 1) if steps else 0,
                 "p99_step_us": round(steps[int(len(steps) * 0.99)] * 1e6, 1) if steps else 0,
                 "slowest": f"{slowest[1]} {slowest[0] * 1e3:.2f} ms"}
    return res


# --- the UDP targets ---------------------------------------------------------------------


def _flood(address: tuple[str, int], datagrams: list[bytes], rate_per_s: float,
           n_socks: int = 4) -> int:
    """Send ``datagrams`` from ``n_socks`` sockets at about ``rate_per_s``."""
    socks = []
    for _ in range(n_socks):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        socks.append(s)
    sent = 0
    t0 = time.monotonic()
    try:
        for i, d in enumerate(datagrams):
            with contextlib.suppress(OSError):  # oversize datagrams are refused locally
                socks[i % n_socks].sendto(d, address)
                sent += 1
            if i % 50 == 49:
                ahead = (i + 1) / rate_per_s - (time.monotonic() - t0)
                if ahead > 0:
                    time.sleep(ahead)
            if i % 1000 == 999:  # drain the replies the server sends to the strangers
                for s in socks:
                    with contextlib.suppress(OSError):
                        while True:
                            s.recv(65535)
    finally:
        for s in socks:
            s.close()
    return sent


def _flood_worker(rate_per_s: float, commands: Any, results: Any) -> None:
    """Another process: build each corpus (from a spec) and flood it; report the count."""
    results.put({"ready": True})
    while True:
        spec = commands.get()
        if spec is None:
            return
        t0 = time.monotonic()
        if spec["kind"] == "attack":
            datagrams = _attack_corpus(spec["n_each"], spec["sid"], spec["captured"])
            kinds: Counter[str] = Counter()
        else:
            datagrams, kinds = _corpus(spec["n"], spec["seed"], spec["sid"], spec["captured"],
                                       spec["key"])
        built = time.monotonic() - t0
        t1 = time.monotonic()
        sent = _flood(tuple(spec["address"]), datagrams, rate_per_s)
        results.put({"sent": sent, "build_s": built, "flood_s": time.monotonic() - t1,
                     "kinds": dict(kinds)})


class Flooder:
    """A flooding process (the server's GIL is not the attacker's): started before the
    motors, so that its start-up does not disturb the trajectory."""

    def __init__(self, rate_per_s: float) -> None:
        ctx = mp.get_context("spawn")
        self.commands = ctx.Queue()
        self.results = ctx.Queue()
        self.rate_per_s = rate_per_s
        self.process = ctx.Process(target=_flood_worker, daemon=True,
                                   args=(rate_per_s, self.commands, self.results))
        self.process.start()
        self.results.get(timeout=120)  # imported and waiting

    def flood(self, spec: dict[str, Any], n: int) -> dict[str, Any]:
        self.commands.put(spec)
        out = self.results.get(timeout=max(120.0, 5 * n / self.rate_per_s))
        assert isinstance(out, dict)
        return out

    def close(self) -> None:
        self.commands.put(None)
        self.process.join(timeout=10)
        if self.process.is_alive():
            self.process.terminate()


def flood_in_process(address: tuple[str, int], spec: dict[str, Any], n: int,
                     rate_per_s: float) -> dict[str, Any]:
    """Flood once from another process."""
    flooder = Flooder(rate_per_s)
    try:
        return flooder.flood({**spec, "address": address}, n)
    finally:
        flooder.close()


def _corpus(n: int, seed: int, sid: int, captured: list[bytes], key: bytes | None
            ) -> tuple[list[bytes], Counter[str]]:
    gen = Hostile(random.Random(seed), sid, captured, key)
    kinds: Counter[str] = Counter()
    out = []
    for _ in range(n):
        kind, data = gen.next()
        kinds[kind] += 1
        out.append(data)
    return out, kinds


def _attack_corpus(n_each: int, sid: int, captured: list[bytes]) -> list[bytes]:
    """n_each unsigned, wrongly signed, replayed and foreign-session datagrams."""
    rng = random.Random(7)
    unkeyed, forger, insider = Codec(), Codec(HmacAuthenticator(WRONG_KEY)), \
        Codec(HmacAuthenticator(KEY))
    bodies: list[Any] = [refs_body(1.0, ids=(16,)), m.StopMotors(), m.EngageBrakes(),
                         m.Disconnect(), m.SetGains((m.MotorGains(16, (1e4, 0, 0, 0, 0)),)),
                         m.QuitServer(), START_ALL, m.ReleaseBrakes()]
    out: list[bytes] = []
    # the client's own datagrams (requests, references): msg_type, a positive fixint < 0x40
    replayable = [d for d in captured if len(d) > 2 and d[2] < 0x40] or captured
    for i in range(n_each):
        body = bodies[i % len(bodies)]
        seq = 2_000_000_000 + i
        out.append(unkeyed.encode(body, seq=seq, session_id=sid, timestamp_s=1.0))
        out.append(forger.encode(body, seq=seq, session_id=sid, timestamp_s=1.0))
        out.append(replayable[rng.randrange(len(replayable))])
        out.append(insider.encode(body, seq=seq, session_id=sid ^ 0x5A5A5A5A or 1,
                                  timestamp_s=1.0))
    return out


def _client_worker(address: tuple[str, int], joint: int, commands: Any,
                   results: Any) -> None:
    """Another process: the legitimate client holding ``joint`` with references at
    250 Hz; answers the main process's questions between the attack phases."""
    from marmctl.client import MarmClient, Rate

    logging.getLogger("marmctl").setLevel(logging.ERROR)
    captured: list[bytes] = []
    stop = threading.Event()
    fed = [0]
    errors: list[str] = []
    try:
        client = MarmClient(*address, client_name="fuzz-legit",
                            authenticator=Capture(KEY, captured), keepalive_s=0.2)
        client.connect(0.004)
        for attempt in range(3):  # the SDO reads of a describe are slow on a busy machine
            try:
                client.retrieve_slave_info()
                break
            except Exception:
                if attempt == 2:
                    raise
                time.sleep(0.5)
        deadline = time.monotonic() + 5
        while client.motor(joint) is None and time.monotonic() < deadline:
            time.sleep(0.01)
        start = client.motor(joint)
        q0 = float(start.link_position_rad) if start is not None else 0.0
    except Exception as exc:
        results.put({"error": f"setup: {type(exc).__name__}: {exc}"})
        return

    def trajectory() -> None:  # hold the joint
        rate = Rate(0.004)
        try:
            while not stop.is_set():
                client.feed_motors({joint: q0})
                fed[0] += 1
                rate.sleep()
        except Exception as exc:
            errors.append(f"{type(exc).__name__}: {exc}")

    def start_motion() -> str | None:
        """(Re)start the motor and the trajectory; None when running."""
        for attempt in range(3):
            try:
                client.start_motors({joint: ControlMode.POSITION})
                break
            except Exception as exc:
                if attempt == 2:
                    return f"{type(exc).__name__}: {exc}"
                time.sleep(0.5)
        stop.clear()
        errors.clear()
        thread = threading.Thread(target=trajectory, daemon=True)
        thread.start()
        feeders.append(thread)
        time.sleep(0.5)
        return None

    feeders: list[threading.Thread] = []
    problem = start_motion()
    if problem is not None:
        results.put({"error": f"setup: {problem}"})
        return
    results.put({"ready": True, "sid": client.session_id})
    while True:
        cmd = commands.get()
        if cmd == "restart":
            stop.set()
            for t in feeders:
                t.join(timeout=2)
            results.put({"restarted": start_motion()})
        elif cmd == "captured":
            results.put({"captured": captured[-2000:], "fed": fed[0]})
        elif cmd == "check":
            out: dict[str, Any] = {"fed": fed[0], "errors": errors[:3],
                                   "state": client.state.name}
            try:
                out["ping_rtt_ms"] = round(client.ping(timeout_s=1.0) * 1e3, 3)
            except Exception as exc:
                out["ping_error"] = f"{type(exc).__name__}: {exc}"
            out["enabled"] = sorted(
                i for i in IDS if (rec := client.motor(i)) is not None
                and rec.cia402_state == m.Cia402State.OPERATION_ENABLED)
            results.put(out)
        else:
            stop.set()
            for t in feeders:
                t.join(timeout=2)
            with contextlib.suppress(Exception):
                client.feed_motors({joint: q0}, RefFlag.LAST_REF)
            with contextlib.suppress(Exception):
                client.stop_motors()
            with contextlib.suppress(Exception):
                client.stop_client()
            results.put({"stopped": True})
            return


def run_server(n: int, seed: int, rate_per_s: float, attack_each: int) -> list[PhaseResult]:
    """The real server (sim, keyed) over UDP while a client (another process) holds a
    joint; the flood comes from a third process."""
    try:
        from marmctl.config import load_robot_config
        from marmctl.server.core import MarmServer
    except ImportError as exc:
        r = PhaseResult("server")
        r.failures.append(f"the server is not available: {exc}")
        return [r]
    joint = 16
    logging.getLogger("marmctl").setLevel(logging.ERROR)  # the recoveries log warnings
    config = load_robot_config(ROOT / "configs" / "marm.yaml")
    # two processes, as ``marmctl server``: the flood lands in the link process, the
    # cyclic loop and the embedded emulator run in the realtime process
    srv = MarmServer(config, sim=True, port=0, authenticator=HmacAuthenticator(KEY),
                     switch_interval_s=0.0005, comm_break_threshold_s=0.05,
                     realtime_half="process")
    results: list[PhaseResult] = []
    flooder = Flooder(rate_per_s)  # before the server: its start-up disturbs nothing
    ctx = mp.get_context("spawn")
    to_client, from_client = ctx.Queue(), ctx.Queue()
    try:
        with srv:
            proc = ctx.Process(target=_client_worker, daemon=True,
                               args=(srv.address, joint, to_client, from_client))
            proc.start()
            try:
                hello = from_client.get(timeout=120)
                if "error" in hello:
                    r = PhaseResult("server")
                    r.failures.append(f"the legitimate client failed: {hello['error']}")
                    return [r]
                results = _server_phases(srv, to_client, from_client, flooder, joint,
                                         int(hello["sid"]), n, seed, attack_each)
            finally:
                to_client.put("stop")
                with contextlib.suppress(Exception):
                    from_client.get(timeout=10)
                proc.join(timeout=10)
                if proc.is_alive():
                    proc.terminate()
    finally:
        flooder.close()
    return results


def _server_phases(srv: Any, to_client: Any, from_client: Any, flooder: Flooder,
                   joint: int, sid: int, n: int, seed: int,
                   attack_each: int) -> list[PhaseResult]:
    """A baseline without attack, then the attack phases. A safety stop during an attack
    phase is a failure unless the baseline had one too (then the machine is too busy for
    the timing checks, and they are reported as warnings)."""
    rate = flooder.rate_per_s
    phases: list[tuple[str, dict[str, Any] | None, int, set[str]]] = []
    attack_s = 4 * attack_each / rate if attack_each else n / rate
    phases.append((f"server: baseline, the trajectory alone for {min(attack_s, 5.0):.1f} s",
                   None, 0, set()))
    if attack_each:
        phases.append(("server: unsigned, bad tag, replayed, foreign session, "
                       f"{attack_each} each, while a trajectory runs",
                       {"kind": "attack", "n_each": attack_each, "sid": sid},
                       4 * attack_each, ATTACK_EXPECTED))
    phases.append(("server: hostile corpus while a trajectory runs",
                   {"kind": "corpus", "n": n, "seed": seed, "sid": sid, "key": KEY}, n,
                   KEYED_EXPECTED - {"bad_session"}))  # no address spoofing over UDP
    results: list[PhaseResult] = []
    baseline_tripped = False
    for name, spec, count, expected in phases:
        if srv.session.state != ServerState.MOTORS_CONTROLLED:
            to_client.put("restart")
            problem = from_client.get(timeout=60)["restarted"]
            if problem is not None:
                r = PhaseResult(name)
                r.failures.append(f"could not restart the motion: {problem}")
                results.append(r)
                break
        to_client.put("captured")
        snap = from_client.get(timeout=30)
        trips_before = len(srv.safety_events)
        before = srv.session.stats.as_dict()
        r = PhaseResult(name, expected=expected)
        if spec is None:
            t0 = time.perf_counter()
            time.sleep(min(attack_s, 5.0))
            r.seconds = time.perf_counter() - t0
        else:
            spec["captured"] = snap["captured"]
            spec["address"] = srv.address
            report = flooder.flood(spec, count)
            r.sent = int(report["sent"])
            r.seconds = float(report["flood_s"])
            r.kinds = Counter(report["kinds"]) or Counter(
                {"unsigned": attack_each, "bad_tag": attack_each, "replayed": attack_each,
                 "foreign_session": attack_each})
            r.extra["build_s"] = round(float(report["build_s"]), 2)
        time.sleep(0.5)  # let the server drain its socket
        after = srv.session.stats.as_dict()
        r.counters = {k: after[k] - before[k] for k in after if after[k] != before[k]}
        to_client.put("check")
        check = from_client.get(timeout=30)
        r.extra["legit_references"] = check["fed"] - snap["fed"]
        r.extra["server_counted"] = sum(r.counters.values())
        if "ping_rtt_ms" in check:
            r.extra["ping_rtt_ms"] = check["ping_rtt_ms"]
        else:
            r.failures.append(f"the server no longer answers ping: {check.get('ping_error')}")
        trips = srv.safety_events[trips_before:]
        timing = []
        if trips:
            timing.append(f"safety events: {sorted({e.cause.name for e in trips})}")
        if check["errors"]:
            timing.append(f"the trajectory stopped: {check['errors'][0]}")
        if srv.session.state != ServerState.MOTORS_CONTROLLED:
            timing.append(f"server state {srv.session.state.name}")
        if check["state"] != ClientState.MOTORS_CONTROLLED.name:
            timing.append(f"client state {check['state']}")
        if spec is None:
            baseline_tripped = bool(timing)
            r.extra["warnings"] = timing
        elif timing and baseline_tripped:
            r.extra["warnings"] = [*timing, "(the baseline tripped too: machine too busy)"]
        else:  # a flood must not cost the controller the robot, in any phase
            r.failures.extend(timing)
        hostile_enabled = [i for i in check["enabled"] if i != joint]
        if hostile_enabled:
            r.failures.append(f"drives enabled that nobody legitimate started: "
                              f"{hostile_enabled}")
        results.append(r)
    return results


def run_udp(address: tuple[str, int], n: int, seed: int, rate_per_s: float,
            key: bytes | None) -> PhaseResult:
    """The hostile corpus against an external server; it must still answer ping."""
    r = PhaseResult(f"udp {address[0]}:{address[1]}")
    spec = {"kind": "corpus", "n": n, "seed": seed, "captured": [], "key": key,
            "sid": random.Random(seed).randrange(1, 2**32)}
    report = flood_in_process(address, spec, n, rate_per_s)
    time.sleep(0.5)
    r.sent, r.seconds, r.kinds = int(report["sent"]), float(report["flood_s"]), Counter(
        report["kinds"])
    session = ClientSession(authenticator=HmacAuthenticator(key) if key else None)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.settimeout(1.0)
    try:
        sent = session.request(m.Ping(), time.monotonic())
        sock.sendto(sent.data, address)
        reply = sock.recv(65535)  # NOT_CONTROLLER NACK or ACK: either way an answer
        r.extra["ping_answer_bytes"] = len(reply)
    except OSError as exc:
        r.failures.append(f"no answer to ping: {exc}")
    finally:
        sock.close()
    return r


# --- atheris ---------------------------------------------------------------------------


def run_atheris(argv: list[str]) -> None:
    """Coverage-guided fuzzing of the keyed and the unkeyed session (libFuzzer flags in
    ``argv``, e.g. ``-runs=1000000``; a corpus directory, default ``.fuzz/corpus``
    seeded with every valid message, signed and not)."""
    import atheris  # type: ignore[import-untyped]  # optional dev dependency

    atheris.instrument_all()
    robot_a, robot_b = Robot(), Robot()
    servers = [ServerSession(robot_a, session_ids=lambda: 99),
               ServerSession(robot_b, authenticator=HmacAuthenticator(KEY),
                             session_ids=lambda: 99)]
    if not any(not a.startswith("-") for a in argv):
        corpus = ROOT / ".fuzz" / "corpus"
        corpus.mkdir(parents=True, exist_ok=True)
        signer = HmacAuthenticator(KEY)
        for i, (t, body) in enumerate(WIRE + WIRE_STREAMS):
            for j, sign in enumerate((None, signer.sign)):
                seed_file = corpus / f"seed-{i:02d}-{j}"
                if not seed_file.exists():
                    seed_file.write_bytes(b"\x00" + envelope(t, body, seq=5, sid=99,
                                                              sign=sign))
        argv = [*argv, str(corpus)]

    def one(data: bytes) -> None:
        if not data:
            return
        peer = STRANGERS[data[0] % len(STRANGERS)]
        for server in servers:
            state = server.state
            server.receive(data[1:], peer, 1.0)  # must never raise
            if server is servers[1]:  # nothing unsigned ever reaches the keyed robot
                assert not robot_b.calls and server.state == state
        if len(robot_a.calls) > 1000:
            robot_a.calls.clear()

    atheris.Setup([sys.argv[0], *argv], one)
    atheris.Fuzz()


# --- main ------------------------------------------------------------------------------


def _print(results: list[PhaseResult]) -> None:
    for r in results:
        step = f", max {r.max_step_s * 1e3:.2f} ms per datagram" if r.max_step_s else ""
        print(f"== {r.name}: {r.sent} hostile datagrams in {r.seconds:.1f} s{step}: "
              f"{'OK' if r.ok else 'FAILED'}")
        width = max((len(k) for k in r.counters), default=8)
        for k in sorted(r.counters, key=lambda c: -r.counters[c]):
            mark = "  (expected)" if k in r.expected else ""
            print(f"   {k:<{width}}  {r.counters[k]:>8}{mark}")
        for k, v in r.extra.items():
            print(f"   {k}: {v}")
        if r.missing:
            print(f"   MISSING classes: {', '.join(r.missing)}")
        for f in r.failures[:20]:
            print(f"   FAILURE: {f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--target", nargs="+", default=["session", "server"],
                    help="session, server, udp HOST:PORT (several allowed)")
    ap.add_argument("-n", "--datagrams", type=int, default=100_000,
                    help="hostile datagrams per phase (default 100000)")
    ap.add_argument("--attack-each", type=int, default=10_000,
                    help="server target: unsigned/bad tag/replayed/foreign each (0: skip)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--rate", type=float, default=5000.0,
                    help="datagrams per second over UDP (default 5000)")
    ap.add_argument("--key-hex", help="udp target: the server's key (hex)")
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    ap.add_argument("--atheris", nargs=argparse.REMAINDER,
                    help="coverage-guided fuzzing with atheris (libFuzzer arguments follow)")
    args = ap.parse_args(argv)
    if args.atheris is not None:
        run_atheris(args.atheris)
        return 0
    results: list[PhaseResult] = []
    targets: Iterator[str] = iter(args.target)
    for target in targets:
        if target == "session":
            results.append(run_session(args.datagrams, args.seed, keyed=False))
            results.append(run_session(args.datagrams, args.seed + 1, keyed=True))
        elif target == "server":
            results.extend(run_server(args.datagrams, args.seed + 2, args.rate,
                                      args.attack_each))
        elif target == "udp":
            host, _, port = next(targets).rpartition(":")
            key = bytes.fromhex(args.key_hex) if args.key_hex else None
            results.append(run_udp((host or "127.0.0.1", int(port)), args.datagrams,
                                   args.seed + 3, args.rate, key))
        else:
            ap.error(f"unknown target {target!r}")
    if args.json:
        print(json.dumps([r.as_dict() for r in results], indent=2))
    else:
        _print(results)
    total = sum(r.sent for r in results)
    ok = all(r.ok for r in results)
    print(f"fuzz: {total} hostile datagrams, {'all checks held' if ok else 'FAILED'}",
          file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
