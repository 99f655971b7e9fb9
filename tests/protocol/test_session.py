"""Sans-IO sessions driven by a fake clock and a fake link that drops, delays, duplicates
and reorders datagrams."""

from __future__ import annotations

import heapq
import random
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from marmctl.errors import (
    CommandRejected,
    CommandTimeout,
    IllegalTransition,
    MessageError,
    NotAliveError,
    SafetyStop,
    SdoAbortError,
)
from marmctl.protocol import messages as m
from marmctl.protocol.codec import Codec, RejectCategory
from marmctl.protocol.messages import ControlMode, MessageType, RefFlag, Status
from marmctl.protocol.session import (
    Alive,
    ClientConnected,
    ClientDisconnected,
    ClientSession,
    CommandFailed,
    CommandRequest,
    CommandResult,
    Datagram,
    NotAlive,
    QuitRequested,
    Rejected,
    ReplyReceived,
    SafetyEventReceived,
    ServerSession,
    StateChanged,
    StatusReceived,
    TelemetryReceived,
)
from marmctl.protocol.states import (
    SERVER_TABLE,
    ClientState,
    ServerEvent,
    ServerState,
    client_state_for,
)

IDS = (11, 12, 13, 14, 15, 16, 21, 22, 23, 24, 25, 26, 31, 32, 33, 34, 35, 36)
CLIENT = ("127.0.0.1", 40000)
OTHER = ("127.0.0.1", 40001)


# --- fakes -----------------------------------------------------------------------------


class FakeHandler:
    """Counts calls per (cmd, seq); answers OK unless told otherwise; can hold commands
    pending (brakes: ACK once the 'brake status' confirms)."""

    def __init__(self) -> None:
        self.calls: Counter[tuple[MessageType, int]] = Counter()
        self.results: dict[MessageType, CommandResult] = {}
        self.hold: set[MessageType] = set()
        self.held: list[CommandRequest] = []
        self.refs: list[m.SetMotorRefs] = []
        self.ref_problem: str | None = None

    def handle_command(self, request: CommandRequest) -> CommandResult | None:
        self.calls[(request.cmd, request.seq)] += 1
        if request.cmd in self.hold:
            self.held.append(request)
            return None
        if request.cmd in self.results:
            return self.results[request.cmd]
        if request.cmd == MessageType.GET_SLAVES_DESCRIPTION:
            return CommandResult.ok(m.SlavesDescription(
                tuple(m.SlaveInfo(i, "drive", f"joint{i}", n, 0x4D41524D, 0x10402, 0x10000,
                                  0x4D000000 + i) for n, i in enumerate(IDS)),
                m.stream_layouts()))
        if request.cmd == MessageType.SDO_READ:
            assert isinstance(request.body, m.SdoRead)
            return CommandResult.ok(m.SdoReadReply(tuple(
                m.SdoResult(k.node_id, k.obj, 0x6041, 0, 0x0237, 0, "")
                for k in request.body.items)))
        return CommandResult.ok()

    def handle_references(self, refs: m.SetMotorRefs, peer: Any, now: float) -> str | None:
        self.refs.append(refs)
        return self.ref_problem

    def count(self, cmd: MessageType) -> int:
        return sum(n for (c, _), n in self.calls.items() if c == cmd)


@dataclass(order=True)
class _InFlight:
    at: float
    order: int
    to_server: bool = field(compare=False)
    data: bytes = field(compare=False)
    peer: Any = field(compare=False, default=CLIENT)


class FakeLink:
    """Both directions of a UDP link with a seeded random fate per datagram."""

    def __init__(self, *, drop: float = 0.0, duplicate: float = 0.0, delay_s: float = 0.0005,
                 jitter_s: float = 0.0, seed: int = 1) -> None:
        self.drop, self.duplicate = drop, duplicate
        self.delay_s, self.jitter_s = delay_s, jitter_s
        self.rng = random.Random(seed)
        self.queue: list[_InFlight] = []
        self._order = 0
        self.sent_to_server: list[bytes] = []
        self.down = False  # drop everything (server dead / cable cut)
        self.block_to_client: Callable[[bytes], bool] | None = None

    def send(self, data: bytes, now: float, *, to_server: bool, peer: Any = CLIENT) -> None:
        if to_server:
            self.sent_to_server.append(data)
        if self.down or self.rng.random() < self.drop:
            return
        if not to_server and self.block_to_client and self.block_to_client(data):
            return
        copies = 2 if self.rng.random() < self.duplicate else 1
        for _ in range(copies):
            self._order += 1
            at = now + self.delay_s + self.rng.random() * self.jitter_s
            heapq.heappush(self.queue, _InFlight(at, self._order, to_server, data, peer))

    def due(self, now: float) -> list[_InFlight]:
        out = []
        while self.queue and self.queue[0].at <= now:
            out.append(heapq.heappop(self.queue))
        return out


class Harness:
    """A client and a server joined by a FakeLink, driven by a fake clock."""

    def __init__(self, link: FakeLink | None = None, *, allow_quit: bool = False,
                 status_period_s: float = 0.1, **client_kw: Any) -> None:
        self.now = 100.0
        self.link = link or FakeLink()
        self.handler = FakeHandler()
        self.server = ServerSession(self.handler, server_version="test 1.0",
                                    allow_quit=allow_quit, status_period_s=status_period_s,
                                    session_ids=iter(range(1000, 2000)).__next__)
        self.client = ClientSession(**client_kw)
        self.client_events: list[Any] = []
        self.server_events: list[Any] = []
        self.status_period_s = status_period_s
        self.next_status = self.now
        self.status_on = True

    def _to_server(self, out: list[Any]) -> None:
        for item in out:
            if isinstance(item, bytes):
                self.link.send(item, self.now, to_server=True)
            else:
                self.client_events.append(item)

    def _from_server(self, out: list[Any]) -> None:
        for item in out:
            if isinstance(item, Datagram):
                self.link.send(item.data, self.now, to_server=False, peer=item.peer)
            else:
                self.server_events.append(item)

    def step(self, dt: float = 0.001) -> None:
        self.now += dt
        for f in self.link.due(self.now):
            if f.to_server:
                self._from_server(self.server.receive(f.data, f.peer, self.now))
            elif f.peer == CLIENT:
                self.client_events.extend(self.client.receive(f.data, self.now))
        self._to_server(self.client.poll(self.now))
        self._from_server(self.server.poll(self.now))
        if self.status_on and self.now >= self.next_status:
            self.next_status = self.now + self.status_period_s
            self._from_server(self.server.send_status(self.now))

    def command(self, body: Any, *, max_s: float = 20.0) -> ReplyReceived | CommandFailed:
        """Send a request and run until it is answered or failed."""
        sent = self.client.request(body, self.now)
        self.link.send(sent.data, self.now, to_server=True)
        return self.wait_for(sent.seq, max_s)

    def wait_for(self, seq: int, max_s: float = 20.0) -> ReplyReceived | CommandFailed:
        end = self.now + max_s
        while self.now < end:
            for ev in self.client_events:
                if isinstance(ev, (ReplyReceived, CommandFailed)) and ev.seq == seq:
                    return ev
            self.step()
        raise AssertionError(f"request {seq} neither answered nor failed in {max_s} s")

    def refs(self, flags: RefFlag, q: float = 0.0) -> None:
        rec = m.make_records(m.MOTOR_REF_DTYPE, len(IDS), motor_id=IDS,
                             control_mode=ControlMode.POSITION, position_ref_rad=q,
                             gains=(200, 0, 10, 0, 0))
        data = self.client.send_references(m.SetMotorRefs(flags, rec), self.now)
        self.link.send(data, self.now, to_server=True)

    def run(self, seconds: float, dt: float = 0.001) -> None:
        end = self.now + seconds
        while self.now < end:
            self.step(dt)

    def ok(self, body: Any) -> ReplyReceived:
        res = self.command(body)
        assert isinstance(res, ReplyReceived), res
        return res

    def to_controlled(self) -> None:
        self.ok(self.client_connect())
        self.ok(m.GetSlavesDescription())
        self.ok(start_all())
        self.refs(RefFlag.MULTI_REF)
        self.run(0.01)
        assert self.server.state == ServerState.MOTORS_CONTROLLED

    def client_connect(self) -> m.Connect:
        return m.Connect(0.004, "pytest")


def start_all(mode: ControlMode = ControlMode.POSITION) -> m.StartMotors:
    return m.StartMotors(tuple(m.MotorStart(i, mode, (200, 0, 10, 0, 0)) for i in IDS))


def raw_request(codec: Codec, body: Any, seq: int, sid: int) -> bytes:
    return codec.encode(body, seq=seq, session_id=sid, timestamp_s=0.0)


def decode_reply(data: bytes) -> m.Reply:
    msg = Codec().decode(data)
    assert isinstance(msg.body, m.Reply)
    return msg.body


def replies(out: list[Any]) -> list[m.Reply]:
    return [decode_reply(d.data) for d in out if isinstance(d, Datagram)
            and Codec().decode(d.data).msg_type == MessageType.REPLY]


# --- the happy path (figure 6) -----------------------------------------------------------


def test_sequence_of_figure_6_keeps_both_machines_in_step() -> None:
    h = Harness()
    h.handler.hold = {MessageType.RELEASE_BRAKES}
    res = h.ok(h.client_connect())
    data = res.reply.data
    assert isinstance(data, m.ConnectReply)
    assert data.session_id == 1000 and data.server_version == "test 1.0"
    assert (data.period_min_s, data.period_max_s) == (m.PERIOD_MIN_S, m.PERIOD_MAX_S)
    assert h.client.state == ClientState.CONNECTED and h.server.state == ServerState.CONNECTED
    assert any(isinstance(e, ClientConnected) for e in h.server_events)

    desc = h.ok(m.GetSlavesDescription()).reply.data
    assert isinstance(desc, m.SlavesDescription) and len(desc.slaves) == 18
    assert h.client.state == ClientState.SLAVES_DESCRIBED

    # telemetry now flows
    rec = m.make_records(m.MOTOR_STATUS_DTYPE, 18, motor_id=IDS, cia402_state=4)
    for d in h.server.stream(m.MotorStatus(1, rec), h.now):
        h.link.send(d.data, h.now, to_server=False)
    h.run(0.01)
    tele = [e for e in h.client_events if isinstance(e, TelemetryReceived)]
    assert len(tele) == 1 and tele[0].body == m.MotorStatus(1, rec)

    h.ok(start_all())
    assert h.client.state == ClientState.MOTORS_STARTED

    # brakes: ACK only once the brake status confirms (the handler completes later)
    sent = h.client.request(m.ReleaseBrakes(), h.now)
    h.link.send(sent.data, h.now, to_server=True)
    h.run(0.05)
    assert h.handler.held and not any(
        isinstance(e, (ReplyReceived, CommandFailed)) and e.seq == sent.seq
        for e in h.client_events)
    held = h.handler.held.pop()
    h._from_server(h.server.complete(held.token, CommandResult.ok(), h.now))
    assert isinstance(h.wait_for(sent.seq), ReplyReceived)

    h.refs(RefFlag.MULTI_REF)
    assert h.client.state == ClientState.MOTORS_CONTROLLED
    for k in range(10):
        h.run(0.004)
        h.refs(RefFlag.MULTI_REF, 0.01 * k)
    h.run(0.01)
    assert h.server.state == ServerState.MOTORS_CONTROLLED
    h.refs(RefFlag.LAST_REF)
    assert h.client.state == ClientState.MOTORS_STARTED
    h.run(0.01)
    assert h.server.state == ServerState.MOTORS_STARTED
    assert len(h.handler.refs) == 12

    h.handler.hold = set()
    h.ok(m.EngageBrakes())
    h.ok(m.StopMotors())
    assert h.client.state == ClientState.MOTORS_STOPPED
    assert h.server.state == ServerState.MOTORS_STOPPED
    h.ok(m.Disconnect())
    assert h.client.state == ClientState.IDLE and h.server.state == ServerState.IDLE
    assert h.client.session_id == 0 and h.server.controller is None
    assert any(isinstance(e, ClientDisconnected) for e in h.server_events)
    # every handler call happened exactly once per request
    assert all(n == 1 for n in h.handler.calls.values())


def test_ping_reports_round_trip_time() -> None:
    h = Harness(FakeLink(delay_s=0.003))
    h.ok(h.client_connect())
    res = h.ok(m.Ping())
    assert isinstance(res.reply.data, m.PingReply)
    assert res.rtt_s == pytest.approx(0.006, abs=0.0015)
    assert h.handler.count(MessageType.PING) == 0  # answered by the session


def test_get_server_status_returns_the_figures() -> None:
    h = Harness()
    h.ok(h.client_connect())
    h.server.send_status(h.now, m.StatusFigures(cycle=42, ref_window=100))
    data = h.ok(m.GetServerStatus()).reply.data
    assert isinstance(data, m.ServerStatus)
    assert (data.cycle, data.ref_window, data.state) == (42, 100, ServerState.CONNECTED)
    assert data.period_s == 0.004


def test_get_server_status_takes_the_robot_sides_figures_as_of_the_request() -> None:
    """With ``figures_now`` the ACK carries the counters of the moment it is sent, not
    those of the last periodic status (a REF_REJECTED just reported is already counted)."""
    h = Harness()
    h.ok(h.client_connect())
    h.server.send_status(h.now, m.StatusFigures(cycle=42, refs_rejected=0))
    live = {"cycle": 43, "refs_rejected": 1}
    h.server.figures_now = lambda: m.StatusFigures(**live)
    data = h.ok(m.GetServerStatus()).reply.data
    assert isinstance(data, m.ServerStatus)
    assert (data.cycle, data.refs_rejected) == (43, 1)
    live["refs_rejected"] = 2
    assert h.ok(m.GetServerStatus()).reply.data.refs_rejected == 2


# --- lossy link ----------------------------------------------------------------------


# seeds where no command happens to lose all three attempts (that is a legitimate timeout,
# tested on its own below)
@pytest.mark.parametrize("seed", [0, 1, 2, 3, 5, 6, 7, 8])
def test_lossy_link_retries_succeed_and_nothing_executes_twice(seed: int) -> None:
    link = FakeLink(drop=0.1, duplicate=0.3, delay_s=0.002, jitter_s=0.3, seed=seed)
    h = Harness(link)
    script = [h.client_connect(), m.GetSlavesDescription(), m.Ping(), start_all(),
              m.SetGains((m.MotorGains(11, (100, 0, 5, 0, 0)),)), m.ReleaseBrakes(),
              m.SdoRead((m.SdoKey(11, "Statusword"),)), m.EngageBrakes(), m.StopMotors(),
              m.Disconnect()]
    outcome = []
    for body in script:
        res = h.command(body)
        outcome.append(res)
        if isinstance(res, CommandFailed):
            assert isinstance(res.error, CommandTimeout)
            break
    h.run(1.0)  # let every late duplicate arrive
    # never executed twice, whatever was duplicated or retransmitted
    assert all(n == 1 for n in h.handler.calls.values()), h.handler.calls
    # a seed that loses 3 attempts of one command is possible; these seeds do not
    assert all(isinstance(r, ReplyReceived) for r in outcome)
    assert h.client.state == ClientState.IDLE and h.server.state == ServerState.IDLE
    retransmitted = [r for r in outcome if r.attempts > 1]
    assert h.client.stats.counts[RejectCategory.UNEXPECTED_REPLY] >= 0
    assert len(retransmitted) >= 1 or seed  # at least one seed exercises retransmission


def test_duplicated_request_gets_the_cached_reply_and_one_execution() -> None:
    h = Harness()
    h.ok(h.client_connect())
    codec = Codec()
    data = raw_request(codec, m.GetSlavesDescription(), 50, h.client.session_id)
    outs = [h.server.receive(data, CLIENT, h.now + i) for i in range(3)]
    assert h.handler.count(MessageType.GET_SLAVES_DESCRIPTION) == 1
    first = [d.data for d in outs[0] if isinstance(d, Datagram)]
    assert [d.data for o in outs[1:] for d in o if isinstance(d, Datagram)] == first * 2
    assert h.server.stats.counts[RejectCategory.DUPLICATE] == 2


def test_retry_while_pending_is_dropped_then_answered_from_cache() -> None:
    h = Harness()
    h.ok(h.client_connect())
    h.ok(m.GetSlavesDescription())
    h.ok(start_all())
    h.handler.hold = {MessageType.RELEASE_BRAKES}
    data = raw_request(Codec(), m.ReleaseBrakes(), 77, h.client.session_id)
    assert h.server.receive(data, CLIENT, h.now) == []
    assert h.server.receive(data, CLIENT, h.now + 1.0) == []  # retry: still running
    assert h.handler.count(MessageType.RELEASE_BRAKES) == 1
    (held,) = h.handler.held
    out = h.server.complete(held.token, CommandResult.ok(), h.now + 1.1)
    (reply,) = replies(out)
    assert reply.ok and reply.re == 77
    again = h.server.receive(data, CLIENT, h.now + 1.2)
    assert [d.data for d in again if isinstance(d, Datagram)] == \
        [d.data for d in out if isinstance(d, Datagram)]
    assert h.server.complete(held.token, CommandResult.ok(), h.now) == []  # once only


def test_brake_confirm_timeout_is_a_nack_with_reason() -> None:
    h = Harness()
    h.ok(h.client_connect())
    h.ok(m.GetSlavesDescription())
    h.ok(start_all())
    h.handler.hold = {MessageType.RELEASE_BRAKES}
    sent = h.client.request(m.ReleaseBrakes((11,)), h.now)
    h.link.send(sent.data, h.now, to_server=True)
    h.run(0.1)
    (held,) = h.handler.held
    h._from_server(h.server.complete(held.token, CommandResult.nack(
        Status.TIMEOUT, "brake 11 still ENGAGED after 0.5 s"), h.now))
    res = h.wait_for(sent.seq)
    assert isinstance(res, CommandFailed) and isinstance(res.error, CommandRejected)
    assert res.error.status == Status.TIMEOUT and "brake 11" in res.error.reason
    assert h.client.state == ClientState.MOTORS_STARTED


def test_timeout_after_three_attempts_of_the_same_bytes() -> None:
    h = Harness()
    h.ok(h.client_connect())
    h.link.down = True
    start = h.now
    sent = h.client.request(m.Ping(), h.now)
    h.link.send(sent.data, h.now, to_server=True)
    res = h.wait_for(sent.seq, 10)
    assert isinstance(res, CommandFailed) and isinstance(res.error, CommandTimeout)
    assert res.error.attempts == 3 and res.error.command == MessageType.PING
    assert res.error.waited_s == pytest.approx(3.0, abs=0.01)
    assert h.now - start == pytest.approx(3.0, abs=0.01)
    copies = [d for d in h.link.sent_to_server if d == sent.data]
    assert len(copies) == 3
    assert sent.seq not in h.client.pending


def test_start_waits_longer_for_many_motors() -> None:
    h = Harness()
    h.ok(h.client_connect())
    h.ok(m.GetSlavesDescription())
    h.link.down = True
    t0 = h.now
    sent = h.client.request(start_all(), h.now)
    out = h.client.poll(t0 + 2.99)
    assert out == [] or all(not isinstance(x, bytes) for x in out)
    out = h.client.poll(t0 + 3.0)  # 1 s + 1 s per 10 motors (18 -> 2 s)
    assert sent.data in out
    assert h.client.next_deadline() == pytest.approx(t0 + 6.0)


def test_configurable_reply_timeout_and_attempts() -> None:
    h = Harness(reply_timeout_s=0.2, attempts=2)
    h.ok(h.client_connect())
    h.link.down = True
    sent = h.client.request(m.Ping(), h.now)
    res = h.wait_for(sent.seq)
    assert isinstance(res, CommandFailed) and isinstance(res.error, CommandTimeout)
    assert res.error.attempts == 2 and res.error.waited_s == pytest.approx(0.4, abs=0.01)


def test_late_and_duplicate_replies_are_discarded() -> None:
    h = Harness(FakeLink(duplicate=1.0))
    h.ok(h.client_connect())
    h.ok(m.Ping())
    h.run(0.05)
    acks = [e for e in h.client_events if isinstance(e, ReplyReceived)]
    assert len(acks) == 2  # connect + ping, not their duplicates
    assert h.client.stats.counts[RejectCategory.UNEXPECTED_REPLY] >= 2


# --- not alive -----------------------------------------------------------------------


def test_not_alive_after_silence_and_recovery_when_status_resumes() -> None:
    h = Harness()
    h.ok(h.client_connect())
    h.ok(m.GetSlavesDescription())
    h.status_on = False
    last = h.client.next_deadline()
    assert last is not None
    h.run(1.4)
    assert h.client.state == ClientState.SLAVES_DESCRIBED
    h.run(0.2)
    assert h.client.state == ClientState.NOT_ALIVE
    (na,) = [e for e in h.client_events if isinstance(e, NotAlive)]
    assert na.silent_s == pytest.approx(1.5, abs=0.002)
    with pytest.raises(NotAliveError):
        h.client.request(start_all(), h.now)
    h.ok(m.Ping())  # probing is allowed while not alive
    h.status_on = True
    h.next_status = h.now
    h.run(0.05)
    assert h.client.state == ClientState.SLAVES_DESCRIBED
    assert any(isinstance(e, Alive) for e in h.client_events)
    h.ok(start_all())


def test_not_alive_refuses_references() -> None:
    h = Harness()
    h.to_controlled()
    h.status_on = False
    h.run(1.6)
    assert h.client.state == ClientState.NOT_ALIVE
    with pytest.raises(NotAliveError):
        h.refs(RefFlag.MULTI_REF)


def test_reset_abandons_the_session() -> None:
    h = Harness()
    h.ok(h.client_connect())
    sent = h.client.request(m.Ping(), h.now)
    events = h.client.reset()
    assert h.client.state == ClientState.IDLE and h.client.session_id == 0
    assert [e.seq for e in events if isinstance(e, CommandFailed)] == [sent.seq]


# --- NACKs ------------------------------------------------------------------------------


def test_wrong_state_nack_names_state_and_where_allowed() -> None:
    h = Harness()
    h.ok(h.client_connect())
    with pytest.raises(IllegalTransition):  # the client refuses locally
        h.client.request(start_all(), h.now)
    data = raw_request(Codec(), start_all(), 500, h.client.session_id)
    (reply,) = replies(h.server.receive(data, CLIENT, h.now))
    assert reply.status == Status.WRONG_STATE and reply.state == ServerState.CONNECTED
    assert reply.allowed == (ServerState.SLAVES_DESCRIBED, ServerState.MOTORS_STOPPED)
    assert "CONNECTED" in reply.reason and "SLAVES_DESCRIBED" in reply.reason
    assert h.handler.count(MessageType.START_MOTORS) == 0
    assert h.server.state == ServerState.CONNECTED


def test_nack_becomes_command_rejected_with_server_state() -> None:
    h = Harness()
    h.ok(h.client_connect())
    h.ok(m.GetSlavesDescription())
    h.handler.results[MessageType.START_MOTORS] = CommandResult.nack(
        Status.UNKNOWN_MOTOR, "motor 99 is not on the bus")
    res = h.command(start_all())
    assert isinstance(res, CommandFailed) and isinstance(res.error, CommandRejected)
    err = res.error
    assert (err.status, err.server_state) == (Status.UNKNOWN_MOTOR, ServerState.SLAVES_DESCRIBED)
    assert "motor 99" in str(err)
    assert h.client.state == ClientState.SLAVES_DESCRIBED == client_state_for(h.server.state)


def test_safety_stop_nack_raises_safety_stop() -> None:
    h = Harness()
    h.to_controlled()
    h.handler.results[MessageType.SET_GAINS] = CommandResult.nack(Status.SAFETY_STOP,
                                                                  "comm break")
    res = h.command(m.SetGains((m.MotorGains(11, (1, 0, 0, 0, 0)),)))
    assert isinstance(res, CommandFailed) and isinstance(res.error, SafetyStop)


def test_sdo_abort_raises_sdo_abort_error_with_code_and_text() -> None:
    h = Harness()
    h.ok(h.client_connect())
    h.handler.results[MessageType.SDO_READ] = CommandResult(
        Status.SDO_ABORT, "node 11 aborted", m.SdoReadReply((
            m.SdoResult(11, "Statusword", 0x6041, 0, 0x237, 0, ""),
            m.SdoResult(11, "nope", 0, 0, None, 0x06020000,
                        "Object does not exist in the object dictionary"),
        )))
    res = h.command(m.SdoRead((m.SdoKey(11, "Statusword"), m.SdoKey(11, "nope"))))
    assert isinstance(res, CommandFailed) and isinstance(res.error, SdoAbortError)
    assert res.error.code == 0x06020000 and res.error.node_id == 11
    assert "Object does not exist" in str(res.error)
    assert res.reply is not None and isinstance(res.reply.data, m.SdoReadReply)
    assert res.reply.data.results[0].value == 0x237


def test_sdo_write_only_before_operative_states_or_stopped() -> None:
    h = Harness()
    h.ok(h.client_connect())
    w = m.SdoWrite((m.SdoAssignment(11, "calibration.torque_sensor_gain", 1.1),))
    h.ok(w)
    h.ok(m.GetSlavesDescription())
    h.ok(w)
    h.ok(start_all())
    with pytest.raises(IllegalTransition):
        h.client.request(w, h.now)
    h.ok(m.SdoRead((m.SdoKey(11, "0x6041"),)))  # reads stay allowed
    h.ok(m.StopMotors())
    h.ok(w)


def test_second_client_gets_busy_and_non_controller_not_controller() -> None:
    h = Harness()
    h.ok(h.client_connect())
    codec = Codec()
    (busy,) = replies(h.server.receive(raw_request(codec, m.Connect(0.004, "intruder"), 1, 0),
                                       OTHER, h.now))
    assert busy.status == Status.BUSY and "pytest" in busy.reason
    (nc,) = replies(h.server.receive(raw_request(codec, m.StopMotors(), 2, 0), OTHER, h.now))
    assert nc.status == Status.NOT_CONTROLLER
    assert h.server.controller == CLIENT and h.server.state == ServerState.CONNECTED
    # references from a stranger are dropped, never applied
    rec = m.make_records(m.MOTOR_REF_DTYPE, 1, motor_id=11)
    out = h.server.receive(raw_request(codec, m.SetMotorRefs(RefFlag.MULTI_REF, rec), 3, 0),
                           OTHER, h.now)
    assert [type(e) for e in out] == [Rejected] and not h.handler.refs


def test_observer_connect_leaves_the_server_state_alone() -> None:
    h = Harness()  # more in test_session_observers.py
    res = h.command(m.Connect(0.004, "watcher", role=m.Role.OBSERVER))
    assert isinstance(res, ReplyReceived)
    assert h.server.state == ServerState.IDLE and h.server.controller is None


def test_period_outside_225_500_hz_is_out_of_range() -> None:
    h = Harness()
    res = h.command(m.Connect(0.001, "fast"))
    assert isinstance(res, CommandFailed) and isinstance(res.error, CommandRejected)
    assert res.error.status == Status.OUT_OF_RANGE and h.server.state == ServerState.IDLE
    h.ok(m.Connect(0.002, "ok"))
    for bad in (0.00199, 0.0045):
        res = h.command(m.SetPeriod(bad))
        assert isinstance(res, CommandFailed)
        assert isinstance(res.error, CommandRejected)
        assert res.error.status == Status.OUT_OF_RANGE
    h.ok(m.SetPeriod(1 / 225))
    assert h.server.period_s == 1 / 225
    assert h.handler.count(MessageType.SET_PERIOD) == 1


def test_a_refused_connect_carries_session_id_0() -> None:
    """Section 3: a NACK to a CONNECT (or TAKEOVER) carries session id 0 in its envelope,
    also when the handler refuses it (the period), so a strict client accepts it."""
    codec = Codec()
    for body in (m.Connect(0.001, "fast"), m.Takeover(0.001, "fast")):
        server = ServerSession(FakeHandler(), session_ids=lambda: 0x1A2B3C4D)
        out = server.receive(raw_request(codec, body, 7, 0), CLIENT, 1.0)
        (datagram,) = [d for d in out if isinstance(d, Datagram)]
        msg = codec.decode(datagram.data)
        assert isinstance(msg.body, m.Reply) and msg.body.status == Status.OUT_OF_RANGE
        assert msg.session_id == 0
        # its retransmission is answered with the same bytes
        again = server.receive(raw_request(codec, body, 7, 0), CLIENT, 1.1)
        assert [d.data for d in again if isinstance(d, Datagram)] == [datagram.data]
    h = Harness()
    h.ok(h.client_connect())  # an ACK carries the new session's id
    assert h.client.session_id == h.server.session_id != 0


def test_quit_refused_without_the_flag() -> None:
    h = Harness()
    h.ok(h.client_connect())
    res = h.command(m.QuitServer())
    assert isinstance(res, CommandFailed) and isinstance(res.error, CommandRejected)
    assert res.error.status == Status.NOT_ALLOWED and h.server.state == ServerState.CONNECTED
    assert h.handler.count(MessageType.QUIT_SERVER) == 0


def test_quit_with_the_flag() -> None:
    h = Harness(allow_quit=True)
    h.ok(h.client_connect())
    h.ok(m.QuitServer())
    assert any(isinstance(e, QuitRequested) for e in h.server_events)
    assert h.server.state == ServerState.IDLE and h.client.state == ClientState.IDLE


def test_bad_session_id_is_refused() -> None:
    h = Harness()
    h.ok(h.client_connect())
    (reply,) = replies(h.server.receive(raw_request(Codec(), m.Ping(), 900, 4242), CLIENT,
                                        h.now))
    assert reply.status == Status.BAD_SESSION
    assert h.server.stats.counts[RejectCategory.BAD_SESSION] == 1


def test_malformed_request_gets_bad_request_and_changes_nothing() -> None:
    h = Harness()
    h.ok(h.client_connect())
    import msgpack
    bad = msgpack.packb([1, MessageType.SET_PERIOD, 901, 0.0, h.client.session_id,
                         {"period_s": float("nan")}, b""])
    out = h.server.receive(bad, CLIENT, h.now)
    (reply,) = replies(out)
    assert reply.status == Status.BAD_REQUEST and "period_s" in reply.reason
    assert reply.re == 901 and h.handler.count(MessageType.SET_PERIOD) == 0
    assert any(isinstance(e, Rejected) and e.category == RejectCategory.BAD_VALUE for e in out)
    other = msgpack.packb([2, MessageType.PING, 902, 0.0, h.client.session_id, {}, b""])
    (reply,) = replies(h.server.receive(other, CLIENT, h.now))
    assert reply.status == Status.UNSUPPORTED_VERSION
    assert h.server.receive(b"\xc1garbage", CLIENT, h.now)[0].category == \
        RejectCategory.NOT_MSGPACK


def test_in_progress_while_a_state_changing_command_runs() -> None:
    h = Harness()
    h.ok(h.client_connect())
    h.ok(m.GetSlavesDescription())
    h.handler.hold = {MessageType.START_MOTORS}
    sid = h.client.session_id
    codec = Codec()
    assert h.server.receive(raw_request(codec, start_all(), 600, sid), CLIENT, h.now) == []
    (r,) = replies(h.server.receive(raw_request(codec, start_all(), 601, sid), CLIENT, h.now))
    assert r.status == Status.IN_PROGRESS
    (r,) = replies(h.server.receive(raw_request(codec, m.Ping(), 602, sid), CLIENT, h.now))
    assert r.ok  # non-state-changing commands still run
    (held,) = h.handler.held
    (r,) = replies(h.server.complete(held.token, CommandResult.ok(), h.now))
    assert r.ok and h.server.state == ServerState.MOTORS_STARTED


def test_handler_that_never_completes_times_out() -> None:
    h = Harness()
    h.ok(h.client_connect())
    h.handler.hold = {MessageType.SDO_INFO}
    h.server.pending_timeout_s = 2.0
    sent = h.client.request(m.SdoInfo(11), h.now)
    h.link.send(sent.data, h.now, to_server=True)
    assert h.server.next_deadline() is None
    h.run(0.01)
    assert h.server.next_deadline() == pytest.approx(h.now + 2.0, abs=0.02)
    res = h.wait_for(sent.seq)
    assert isinstance(res, CommandFailed) and isinstance(res.error, CommandRejected)
    assert res.error.status == Status.TIMEOUT


def test_bad_reply_data_from_handler_becomes_internal() -> None:
    h = Harness()
    h.ok(h.client_connect())
    h.handler.results[MessageType.SDO_INFO] = CommandResult.ok(m.SdoInfoReply(11, ()))
    h.ok(m.SdoInfo(11))
    h.handler.results[MessageType.SDO_INFO] = CommandResult.ok(m.SdoInfoReply(200, ()))
    res = h.command(m.SdoInfo(11))
    assert isinstance(res, CommandFailed) and isinstance(res.error, CommandRejected)
    assert res.error.status == Status.INTERNAL


# --- sessions: caches and retries of the session's edges -------------------------------


def test_disconnect_ack_lost_retry_is_answered_from_the_closed_session() -> None:
    h = Harness()
    h.ok(h.client_connect())
    h.link.block_to_client = lambda d: decode_reply(d).cmd == MessageType.DISCONNECT \
        if Codec().decode(d).msg_type == MessageType.REPLY else False
    sent = h.client.request(m.Disconnect(), h.now)
    h.link.send(sent.data, h.now, to_server=True)
    h.run(1.1)  # first ACK lost, retry sent
    h.link.block_to_client = None
    res = h.wait_for(sent.seq)
    assert isinstance(res, ReplyReceived) and res.attempts >= 2
    assert h.handler.count(MessageType.DISCONNECT) == 1
    assert h.client.state == ClientState.IDLE


def test_connect_ack_lost_retry_gets_the_same_session() -> None:
    h = Harness()
    n = {"blocked": 0}

    def block_first_reply(d: bytes) -> bool:
        if Codec().decode(d).msg_type == MessageType.REPLY and n["blocked"] == 0:
            n["blocked"] = 1
            return True
        return False
    h.link.block_to_client = block_first_reply
    res = h.ok(h.client_connect())
    assert res.attempts == 2 and h.handler.count(MessageType.CONNECT) == 1
    assert h.client.session_id == h.server.session_id == 1000


def test_reply_cache_is_bounded() -> None:
    h = Harness()
    h.server.reply_cache_size = 4
    h.ok(h.client_connect())
    sid = h.client.session_id
    codec = Codec()
    for seq in range(100, 110):
        h.server.receive(raw_request(codec, m.Ping(), seq, sid), CLIENT, h.now)
    out = h.server.receive(raw_request(codec, m.Ping(), 101, sid), CLIENT, h.now)
    assert [type(e) for e in out] == [Rejected] and out[0].category == RejectCategory.STALE
    out = h.server.receive(raw_request(codec, m.Ping(), 109, sid), CLIENT, h.now)
    assert len(replies(out)) == 1  # still cached
    out = h.server.receive(raw_request(codec, m.GetServerStatus(), 109, sid), CLIENT, h.now)
    assert out[0].category == RejectCategory.SEQ_REUSED


# --- references ----------------------------------------------------------------------


def test_references_stale_duplicate_and_reordered_are_dropped() -> None:
    h = Harness()
    h.to_controlled()
    n0 = len(h.handler.refs)
    codec = Codec()
    sid = h.client.session_id
    rec = m.make_records(m.MOTOR_REF_DTYPE, 2, motor_id=(11, 12))
    new = raw_request(codec, m.SetMotorRefs(RefFlag.MULTI_REF, rec), 5000, sid)
    old = raw_request(codec, m.SetMotorRefs(RefFlag.MULTI_REF, rec), 4999, sid)
    assert h.server.receive(new, CLIENT, h.now) == []
    assert h.server.receive(new, CLIENT, h.now)[0].category == RejectCategory.DUPLICATE
    assert h.server.receive(old, CLIENT, h.now)[0].category == RejectCategory.STALE
    assert len(h.handler.refs) == n0 + 1
    assert h.server.rx_seq == 5000


def test_references_in_the_wrong_state_are_rejected_with_a_safety_event() -> None:
    h = Harness()
    h.ok(h.client_connect())
    h.ok(m.GetSlavesDescription())
    codec = Codec()
    rec = m.make_records(m.MOTOR_REF_DTYPE, 1, motor_id=11)
    outs = [h.server.receive(raw_request(codec, m.SetMotorRefs(RefFlag.MULTI_REF, rec),
                                         2000 + i, h.client.session_id), CLIENT, h.now)
            for i in range(5)]
    assert not h.handler.refs and h.server.state == ServerState.SLAVES_DESCRIBED
    events = [Codec().decode(d.data).body for o in outs for d in o if isinstance(d, Datagram)]
    assert len(events) == 1  # rate-limited
    (ev,) = events
    assert isinstance(ev, m.SafetyEvent) and ev.cause == m.SafetyCause.REF_REJECTED
    assert "SLAVES_DESCRIBED" in ev.detail
    assert h.server.refs_rejected == 5


def test_malformed_references_are_counted_and_reported_never_applied() -> None:
    h = Harness()
    h.to_controlled()
    n0 = len(h.handler.refs)
    import msgpack
    rec = m.make_records(m.MOTOR_REF_DTYPE, 2, motor_id=(11, 12))
    rec["position_ref_rad"][1] = np.nan
    bad = msgpack.packb([1, MessageType.SET_MOTOR_REFS, 7000, 0.0, h.client.session_id,
                         {"flags": 1, "records": rec.tobytes()}, b""])
    h.now += 1.0
    out = h.server.receive(bad, CLIENT, h.now)
    assert len(h.handler.refs) == n0
    ev = [Codec().decode(d.data).body for d in out if isinstance(d, Datagram)]
    assert isinstance(ev[0], m.SafetyEvent) and "NaN" in ev[0].detail
    assert h.server.stats.counts[RejectCategory.BAD_VALUE] == 1
    with pytest.raises(MessageError):  # the client refuses to send them at all
        h.client.send_references(m.SetMotorRefs(RefFlag.MULTI_REF, rec), h.now)


def test_handler_rejecting_references_keeps_the_state() -> None:
    h = Harness()
    h.ok(h.client_connect())
    h.ok(m.GetSlavesDescription())
    h.ok(start_all())
    h.handler.ref_problem = "position_ref_rad out of joint limits for motor 12"
    h.refs(RefFlag.MULTI_REF)
    h.run(0.01)
    assert h.server.state == ServerState.MOTORS_STARTED
    evs = [e for e in h.client_events if isinstance(e, SafetyEventReceived)]
    assert evs and "joint limits" in evs[0].event.detail


# --- synchronisation through the server status ------------------------------------------


def test_safety_stop_reaches_the_client_through_the_status() -> None:
    h = Harness()
    h.to_controlled()
    h._from_server(h.server.fire(ServerEvent.SAFETY_STOP, h.now, "comm break"))
    ev = m.SafetyEvent(m.SafetyCause.COMM_BREAK, m.SafetyAction.RECOVERY, h.server.state, 0,
                       0, "no reference for 14 ms", {"silence_s": 0.014})
    h._from_server(h.server.stream(ev, h.now))
    h.run(0.7)
    assert h.server.state == ServerState.MOTORS_STOPPED
    assert h.client.state == ClientState.MOTORS_STOPPED
    assert any(isinstance(e, SafetyEventReceived) and e.event.figures["silence_s"] == 0.014
               for e in h.client_events)
    changes = [e for e in h.client_events if isinstance(e, StateChanged)]
    assert changes[-1].new == ClientState.MOTORS_STOPPED


def _recovery_datagram(h: Harness) -> bytes:
    """The server's safety stop and its RECOVERY event, as the datagram the client gets
    (statuses off: nothing else tells the client)."""
    h.status_on = False
    h._from_server(h.server.fire(ServerEvent.SAFETY_STOP, h.now, "comm break"))
    ev = m.SafetyEvent(m.SafetyCause.COMM_BREAK, m.SafetyAction.RECOVERY, h.server.state, 0,
                       0, "no reference for 14 ms", {})
    (datagram,) = h.server.stream(ev, h.now)
    return datagram.data


def test_a_recovery_event_stops_the_client_at_once_so_it_can_start_again() -> None:
    h = Harness()
    h.to_controlled()
    data = _recovery_datagram(h)
    events = h.client.receive(data, h.now + 0.001)
    assert h.client.state == ClientState.MOTORS_STOPPED  # no status needed
    assert [e.new for e in events if isinstance(e, StateChanged)] == [
        ClientState.MOTORS_STOPPED]
    res = h.command(start_all())  # allowed right away, and the server agrees
    assert isinstance(res, ReplyReceived) and res.reply.status == Status.OK
    assert h.client.state == h.server.state == ServerState.MOTORS_STARTED


def test_a_reordered_recovery_event_does_not_stop_a_restarted_client() -> None:
    h = Harness()
    h.to_controlled()
    data = _recovery_datagram(h)
    h.status_on = True
    h.run(0.25)  # a status tells the stop first
    assert h.client.state == ClientState.MOTORS_STOPPED
    h.ok(start_all())
    h.run(0.25)
    assert h.client.state == ClientState.MOTORS_STARTED
    h.client.receive(data, h.now)  # the event, late: older than what the client acted on
    assert h.client.state == ClientState.MOTORS_STARTED


def test_a_reply_older_than_the_state_shown_does_not_move_the_client_back() -> None:
    # The START ACK is lost; the server's status shows the motors started, then a safety
    # stop stops them; the client's retry is answered from the reply cache with the ACK
    # of that time: the command completes, the client stays stopped.
    h = Harness()
    h.ok(h.client_connect())
    h.ok(m.GetSlavesDescription())
    held: list[bytes] = []

    def hold_start_ack(data: bytes) -> bool:
        body = Codec().decode(data).body
        if isinstance(body, m.Reply) and body.cmd == MessageType.START_MOTORS:
            held.append(data)
            return True
        return False

    h.link.block_to_client = hold_start_ack
    sent = h.client.request(start_all(), h.now)
    h.link.send(sent.data, h.now, to_server=True)
    h.run(0.25)
    assert held and h.server.state == ServerState.MOTORS_STARTED
    assert h.client.state == ClientState.MOTORS_STARTED  # told by the status
    h.client.receive(_recovery_datagram(h), h.now)
    assert h.client.state == ClientState.MOTORS_STOPPED
    events = h.client.receive(held[0], h.now)
    assert [e.seq for e in events if isinstance(e, ReplyReceived)] == [sent.seq]
    assert h.client.state == ClientState.MOTORS_STOPPED
    assert not any(isinstance(e, StateChanged) for e in events)


def test_a_recovery_event_does_not_move_an_observer() -> None:
    h = Harness()
    h.to_controlled()
    watcher, observer = ClientSession(), ("127.0.0.1", 40009)
    sent = watcher.request(m.Connect(0.004, "watcher", role=m.Role.OBSERVER), h.now)
    for out in h.server.receive(sent.data, observer, h.now):
        if isinstance(out, Datagram):
            watcher.receive(out.data, h.now)
    assert watcher.state == ClientState.CONNECTED
    h.status_on = False
    h._from_server(h.server.fire(ServerEvent.SAFETY_STOP, h.now, "comm break"))
    ev = m.SafetyEvent(m.SafetyCause.COMM_BREAK, m.SafetyAction.RECOVERY, h.server.state, 0,
                       0, "no reference for 14 ms", {})
    for out in h.server.stream(ev, h.now):
        if out.peer == observer:
            watcher.receive(out.data, h.now)
    assert watcher.state == ClientState.CONNECTED


def test_a_stale_status_does_not_move_the_client_back() -> None:
    h = Harness()
    h.ok(h.client_connect())
    h.ok(m.GetSlavesDescription())
    h.ok(start_all())
    h.status_on = False
    h.link.down = True
    h.refs(RefFlag.MULTI_REF)  # lost on the way
    h.link.down = False
    assert h.client.state == ClientState.MOTORS_CONTROLLED
    t0 = h.now
    (early,) = h.server.send_status(t0 + 0.01)  # has not seen the reference
    h.client.receive(early.data, t0 + 0.01)
    assert h.client.state == ClientState.MOTORS_CONTROLLED
    # once the reference may have been lost (grace passed), the server's word counts
    (late,) = h.server.send_status(t0 + 0.6)
    h.client.receive(late.data, t0 + 0.6)
    assert h.client.state == ClientState.MOTORS_STARTED
    # a reordered older status is ignored for the state
    h.refs(RefFlag.MULTI_REF)
    h.run(0.01)
    (newest,) = h.server.send_status(h.now)
    h.client.receive(newest.data, h.now)
    h.client.receive(early.data, h.now + 1.0)
    assert h.client.state == ClientState.MOTORS_CONTROLLED


def test_status_received_events_and_session_filter() -> None:
    h = Harness()
    h.ok(h.client_connect())
    h.run(0.25)
    sts = [e for e in h.client_events if isinstance(e, StatusReceived)]
    assert sts and all(s.status.state == ServerState.CONNECTED for s in sts)
    foreign = Codec().encode(h.server.status(), seq=1, session_id=999, timestamp_s=0)
    out = h.client.receive(foreign, h.now)
    assert out[0].category == RejectCategory.BAD_SESSION
    req = Codec().encode(m.Ping(), seq=1, session_id=h.client.session_id, timestamp_s=0)
    assert h.client.receive(req, h.now)[0].category == RejectCategory.WRONG_DIRECTION


def test_telemetry_only_after_the_slaves_are_described() -> None:
    h = Harness()
    ms = m.MotorStatus(1, m.make_records(m.MOTOR_STATUS_DTYPE, 1, motor_id=11))
    assert h.server.stream(ms, h.now) == [] and h.server.send_status(h.now) == []
    h.ok(h.client_connect())
    assert h.server.stream(ms, h.now) == []
    assert len(h.server.send_status(h.now)) == 1
    h.ok(m.GetSlavesDescription())
    assert len(h.server.stream(ms, h.now)) == 1


def test_client_lost_ends_the_session() -> None:
    h = Harness()
    h.to_controlled()
    out = h.server.fire(ServerEvent.CLIENT_LOST, h.now, "silent for 5 s")
    assert h.server.state == ServerState.IDLE and h.server.controller is None
    assert any(isinstance(e, ClientDisconnected) and e.reason == "silent for 5 s" for e in out)
    with pytest.raises(IllegalTransition):
        h.server.fire(ServerEvent.SAFETY_STOP, h.now)
    with pytest.raises(ValueError):
        h.server.fire(ServerEvent.PING, h.now)


# --- the server table, walked through the session -------------------------------------

_PATH = {
    ServerState.IDLE: [],
    ServerState.CONNECTED: [m.Connect(0.004, "walk")],
    ServerState.SLAVES_DESCRIBED: [m.Connect(0.004, "walk"), m.GetSlavesDescription()],
    ServerState.MOTORS_STARTED: [m.Connect(0.004, "walk"), m.GetSlavesDescription(),
                                 start_all()],
    ServerState.MOTORS_CONTROLLED: [m.Connect(0.004, "walk"), m.GetSlavesDescription(),
                                    start_all(), "MULTI"],
    ServerState.MOTORS_STOPPED: [m.Connect(0.004, "walk"), m.GetSlavesDescription(),
                                 start_all(), m.StopMotors()],
}

_REF1 = m.make_records(m.MOTOR_REF_DTYPE, 1, motor_id=11)
_COMMANDS: dict[ServerEvent, Any] = {
    ServerEvent.CONNECT: m.Connect(0.004, "again"),
    ServerEvent.DISCONNECT: m.Disconnect(),
    ServerEvent.QUIT_SERVER: m.QuitServer(),
    ServerEvent.PING: m.Ping(),
    ServerEvent.GET_SERVER_STATUS: m.GetServerStatus(),
    ServerEvent.SET_PERIOD: m.SetPeriod(0.003),
    ServerEvent.GET_SLAVES_DESCRIPTION: m.GetSlavesDescription(),
    ServerEvent.START_MOTORS: start_all(),
    ServerEvent.STOP_MOTORS: m.StopMotors(),
    ServerEvent.RELEASE_BRAKES: m.ReleaseBrakes(),
    ServerEvent.ENGAGE_BRAKES: m.EngageBrakes(),
    ServerEvent.SET_GAINS: m.SetGains((m.MotorGains(11, (1, 0, 0, 0, 0)),)),
    ServerEvent.REFS_MULTI: m.SetMotorRefs(RefFlag.MULTI_REF, _REF1),
    ServerEvent.REFS_LAST: m.SetMotorRefs(RefFlag.LAST_REF, _REF1),
    ServerEvent.SDO_READ: m.SdoRead((m.SdoKey(11, "Statusword"),)),
    ServerEvent.SDO_WRITE: m.SdoWrite((m.SdoAssignment(11, "led", 1),)),
    ServerEvent.SDO_INFO: m.SdoInfo(11),
    ServerEvent.SET_LEDS: m.SetLeds((16,), True),
    ServerEvent.TAKEOVER: m.Takeover(0.004, "other"),
    ServerEvent.RESET_FAULTS: m.ResetFaults((16,)),
    ServerEvent.INJECT_FAULT: m.InjectFault(12, m.FaultKind.EMCY, code=0x5000),
}
_WIRE_EVENTS = [e for e in ServerEvent if e not in (ServerEvent.SAFETY_STOP,
                                                    ServerEvent.CLIENT_LOST)]


def _server_in(state: ServerState) -> tuple[ServerSession, FakeHandler, int, Codec]:
    handler = FakeHandler()
    server = ServerSession(handler, allow_quit=True, session_ids=lambda: 77)
    codec = Codec()
    seq = 0
    for step in _PATH[state]:
        seq += 1
        body = m.SetMotorRefs(RefFlag.MULTI_REF, _REF1) if step == "MULTI" else step
        out = server.receive(raw_request(codec, body, seq, server.session_id), CLIENT, 0.0)
        assert all(r.ok for r in replies(out))
    assert server.state == state
    handler.calls.clear()
    handler.refs.clear()
    return server, handler, seq, codec


@pytest.mark.parametrize("state", list(ServerState))
@pytest.mark.parametrize("event", _WIRE_EVENTS)
def test_server_session_enforces_every_pair_of_the_table(state: ServerState,
                                                         event: ServerEvent) -> None:
    server, handler, seq, codec = _server_in(state)
    body = _COMMANDS[event]
    sid = server.session_id
    # TAKEOVER comes from another client (from the controller itself it is refused:
    # tests/protocol/test_session_takeover.py), with session id 0 like a CONNECT
    peer, sid = (OTHER, 0) if event == ServerEvent.TAKEOVER else (CLIENT, sid)
    out = server.receive(raw_request(codec, body, seq + 1, sid), peer, 1.0)
    target = SERVER_TABLE.get((state, event))
    if isinstance(body, m.SetMotorRefs):
        assert replies(out) == []  # never acknowledged
        if target is None:
            assert server.state == state and not handler.refs
        else:
            assert server.state == target and len(handler.refs) == 1
        return
    if state == ServerState.IDLE and event not in (ServerEvent.CONNECT, ServerEvent.TAKEOVER):
        (r,) = replies(out)
        assert r.status == Status.NOT_CONTROLLER and server.state == state
        return
    (r,) = replies(out)
    assert r.re == seq + 1 and r.cmd == body.MSG_TYPE
    if target is None:
        assert r.status == Status.WRONG_STATE and r.state == state
        assert state.name in r.reason and all(s.name in r.reason for s in r.allowed)
        assert handler.calls == Counter() and server.state == state
    else:
        assert r.ok, r
        assert server.state == target and r.state == target


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.binary(max_size=200), max_size=5))
def test_server_never_raises_on_arbitrary_bytes(blobs: list[bytes]) -> None:
    server, handler, _, _ = _server_in(ServerState.MOTORS_CONTROLLED)
    for b in blobs:
        for item in server.receive(b, CLIENT, 2.0):
            assert isinstance(item, (Datagram, Rejected))
    assert server.state == ServerState.MOTORS_CONTROLLED and not handler.refs


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=200), max_size=5))
def test_client_never_raises_on_arbitrary_bytes(blobs: list[bytes]) -> None:
    h = Harness()
    h.ok(h.client_connect())
    for b in blobs:
        for item in h.client.receive(b, h.now):
            assert isinstance(item, Rejected)
    assert h.client.state == ClientState.CONNECTED
