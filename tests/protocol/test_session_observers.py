"""Observers next to the controller in the sans-IO server session."""

from __future__ import annotations

from collections import Counter
from typing import Any

from marmctl.protocol import messages as m
from marmctl.protocol.codec import Codec, RejectCategory
from marmctl.protocol.messages import ControlMode, MessageType, RefFlag, Role, Status
from marmctl.protocol.session import (
    ClientConnected,
    ClientDisconnected,
    ClientSession,
    CommandFailed,
    CommandRequest,
    CommandResult,
    Datagram,
    ObserverConnected,
    ObserverDisconnected,
    ReplyReceived,
    ServerSession,
    StatusReceived,
    TelemetryReceived,
)
from marmctl.protocol.states import ClientState, ServerState

IDS = (11, 12, 13, 14, 15, 16)
CTL = ("127.0.0.1", 40000)
OBS = ("127.0.0.1", 40001)
OBS2 = ("127.0.0.1", 40002)


class Handler:
    def __init__(self) -> None:
        self.calls: Counter[MessageType] = Counter()
        self.peers: set[Any] = set()
        self.refs: list[m.SetMotorRefs] = []

    def handle_command(self, request: CommandRequest) -> CommandResult | None:
        self.calls[request.cmd] += 1
        self.peers.add(request.peer)
        if request.cmd == MessageType.GET_SLAVES_DESCRIPTION:
            return CommandResult.ok(m.SlavesDescription(
                tuple(m.SlaveInfo(i, "drive", f"joint{i}", n, 0x4D41524D, 0x10402, 0x10000,
                                  0x4D000000 + i) for n, i in enumerate(IDS)),
                m.stream_layouts()))
        return CommandResult.ok()

    def handle_references(self, refs: m.SetMotorRefs, peer: Any, now: float) -> str | None:
        self.peers.add(peer)
        self.refs.append(refs)
        return None


class Net:
    """A server session and clients on a perfect link, with a fake clock."""

    def __init__(self, **server_kw: Any) -> None:
        self.now = 100.0
        self.handler = Handler()
        self.server = ServerSession(self.handler, session_ids=iter(range(1000, 2000)).__next__,
                                    **server_kw)
        self.clients: dict[Any, ClientSession] = {
            CTL: ClientSession(client_name="ctl"),
            OBS: ClientSession(client_name="obs", role=Role.OBSERVER),
            OBS2: ClientSession(client_name="obs2", role=Role.OBSERVER)}
        self.events: dict[Any, list[Any]] = {p: [] for p in self.clients}
        self.server_events: list[Any] = []
        self.codec = Codec()
        self.raw_seq = 5000

    def deliver(self, out: list[Any]) -> None:
        for item in out:
            if isinstance(item, Datagram):
                self.events[item.peer].extend(self.clients[item.peer].receive(item.data,
                                                                              self.now))
            else:
                self.server_events.append(item)

    def request(self, peer: Any, body: Any) -> ReplyReceived | CommandFailed:
        sent = self.clients[peer].request(body, self.now)
        self.now += 0.001
        self.deliver(self.server.receive(sent.data, peer, self.now))
        for ev in self.events[peer]:
            if isinstance(ev, (ReplyReceived, CommandFailed)) and ev.seq == sent.seq:
                return ev
        raise AssertionError(f"no reply to {body}")

    def ok(self, peer: Any, body: Any) -> ReplyReceived:
        res = self.request(peer, body)
        assert isinstance(res, ReplyReceived), res
        return res

    def raw(self, peer: Any, body: Any) -> list[m.Reply]:
        """Send ``body`` bypassing the client's own checks; the replies to it."""
        self.raw_seq += 1
        data = self.codec.encode(body, seq=self.raw_seq, session_id=self.clients[peer].session_id,
                                 timestamp_s=self.now)
        out = self.server.receive(data, peer, self.now)
        self.deliver([o for o in out if not isinstance(o, Datagram)])
        return [b for b in (self.codec.decode(d.data).body for d in out
                            if isinstance(d, Datagram)) if isinstance(b, m.Reply)]

    def refs(self, peer: Any) -> None:
        rec = m.make_records(m.MOTOR_REF_DTYPE, len(IDS), motor_id=IDS,
                             control_mode=ControlMode.POSITION, gains=(200, 0, 10, 0, 0))
        self.raw_seq += 1
        data = self.codec.encode(m.SetMotorRefs(RefFlag.MULTI_REF, rec), seq=self.raw_seq,
                                 session_id=self.clients[peer].session_id, timestamp_s=self.now)
        self.deliver(self.server.receive(data, peer, self.now))

    def to_controlled(self) -> None:
        self.ok(CTL, m.Connect(0.004, "ctl"))
        self.ok(CTL, m.GetSlavesDescription())
        self.ok(CTL, m.StartMotors(tuple(m.MotorStart(i, ControlMode.POSITION,
                                                      (200, 0, 10, 0, 0)) for i in IDS)))
        self.refs(CTL)
        assert self.server.state == ServerState.MOTORS_CONTROLLED


def received(net: Net, peer: Any, kind: type) -> list[Any]:
    return [e for e in net.events[peer] if isinstance(e, kind)]


def test_observer_watches_a_controlled_robot_and_cannot_touch_it() -> None:
    net = Net()
    net.to_controlled()
    calls_before = Counter(net.handler.calls)
    refs_before = len(net.handler.refs)

    res = net.ok(OBS, m.Connect(0.004, "obs", role=Role.OBSERVER))
    reply = res.reply.data
    assert isinstance(reply, m.ConnectReply) and reply.role == Role.OBSERVER
    assert reply.session_id != net.server.session_id
    assert net.server.observers == (OBS,) and net.server.controller == CTL
    assert net.server.state == ServerState.MOTORS_CONTROLLED
    assert any(isinstance(e, ObserverConnected) for e in net.server_events)
    assert not [e for e in net.server_events if isinstance(e, ClientConnected)
                and e.peer == OBS]

    # streams go to both, each with its own session id
    rec = m.make_records(m.MOTOR_STATUS_DTYPE, 1, motor_id=16)
    out = net.server.stream(m.MotorStatus(7, rec), net.now)
    assert {d.peer for d in out} == {CTL, OBS}
    net.deliver(out)
    net.deliver(net.server.send_status(net.now))
    for peer in (CTL, OBS):
        (tele,) = received(net, peer, TelemetryReceived)
        assert tele.body == m.MotorStatus(7, rec)
        assert received(net, peer, StatusReceived)[-1].status.state == \
            ServerState.MOTORS_CONTROLLED
    # the observer client does not mirror the controller's state
    assert net.clients[OBS].state == ClientState.CONNECTED

    # allowed: PING, GET_SERVER_STATUS (answered by the session)
    net.ok(OBS, m.Ping())
    status = net.ok(OBS, m.GetServerStatus()).reply.data
    assert isinstance(status, m.ServerStatus) and status.state == ServerState.MOTORS_CONTROLLED

    # refused: every command that moves or writes, never reaching the handler
    for body in (m.StopMotors(), m.EngageBrakes(), m.QuitServer(),
                 m.SdoWrite((m.SdoAssignment(16, "user_data.int8_value", 1),)),
                 m.SetLeds((16,), True), m.SetPeriod(0.003)):
        (nack,) = net.raw(OBS, body)
        assert nack.status == Status.NOT_CONTROLLER, body
        assert "commands that move or write need control" in nack.reason
    assert net.server.stats.counts[RejectCategory.NOT_CONTROLLER] >= 6
    # references from the observer: a counted rejection, never applied
    n = net.server.stats.counts[RejectCategory.NOT_CONTROLLER]
    net.refs(OBS)
    assert net.server.stats.counts[RejectCategory.NOT_CONTROLLER] == n + 1
    assert len(net.handler.refs) == refs_before
    assert net.handler.calls == calls_before and OBS not in net.handler.peers

    # allowed: the reads, through the handler (the server's command queue), in any state,
    # moving neither the server's state nor the observer client's
    desc = net.ok(OBS, m.GetSlavesDescription()).reply.data
    assert isinstance(desc, m.SlavesDescription) and len(desc.slaves) == len(IDS)
    net.ok(OBS, m.SdoRead((m.SdoKey(16, "0x6041"),)))
    net.ok(OBS, m.SdoInfo(16))
    assert net.handler.calls - calls_before == Counter({
        MessageType.GET_SLAVES_DESCRIPTION: 1, MessageType.SDO_READ: 1,
        MessageType.SDO_INFO: 1})
    assert OBS in net.handler.peers
    assert net.server.state == ServerState.MOTORS_CONTROLLED
    assert net.clients[OBS].state == ClientState.CONNECTED

    # the controller is unaffected
    assert net.server.state == ServerState.MOTORS_CONTROLLED and net.server.controller == CTL
    net.refs(CTL)
    assert len(net.handler.refs) == refs_before + 1
    net.ok(CTL, m.Ping())

    # observer disconnect: the controller stays, streams go to it alone
    net.ok(OBS, m.Disconnect())
    assert net.server.observers == () and net.clients[OBS].state == ClientState.IDLE
    assert any(isinstance(e, ObserverDisconnected) for e in net.server_events)
    assert not any(isinstance(e, ClientDisconnected) for e in net.server_events)
    assert net.server.state == ServerState.MOTORS_CONTROLLED
    assert {d.peer for d in net.server.send_status(net.now)} == {CTL}


def test_observers_get_status_without_a_controller_and_the_count_is_bounded() -> None:
    net = Net(max_observers=1)
    net.ok(OBS, m.Connect(0.004, "obs", role=Role.OBSERVER))
    assert net.server.state == ServerState.IDLE and net.server.controller is None
    out = net.server.send_status(net.now)
    assert [d.peer for d in out] == [OBS]
    rec = m.make_records(m.MOTOR_STATUS_DTYPE, 1, motor_id=16)
    # an idle robot's telemetry reaches the observer (nobody described the slaves)
    assert [d.peer for d in net.server.stream(m.MotorStatus(1, rec), net.now)] == [OBS]
    net.deliver(out)
    assert net.clients[OBS].state == ClientState.CONNECTED  # an IDLE status does not end it
    res = net.request(OBS2, m.Connect(0.004, "obs2", role=Role.OBSERVER))
    assert isinstance(res, CommandFailed) and res.reply is not None
    assert res.reply.status == Status.BUSY
    # a controller can still connect next to the observer
    net.ok(CTL, m.Connect(0.004, "ctl"))
    assert net.server.state == ServerState.CONNECTED and net.server.observers == (OBS,)
    # the controller gets telemetry once it described the slaves, the observer already
    assert [d.peer for d in net.server.stream(m.MotorStatus(2, rec), net.now)] == [OBS]


def test_silent_observer_expires_through_poll() -> None:
    net = Net(observer_timeout_s=5.0)
    net.ok(CTL, m.Connect(0.004, "ctl"))
    net.ok(OBS, m.Connect(0.004, "obs", role=Role.OBSERVER))
    deadline = net.server.next_deadline()
    assert deadline is not None and deadline <= net.now + 5.0
    net.now += 3.0
    net.ok(OBS, m.Ping())  # heard again: the timer restarts
    net.now += 4.0
    assert net.server.poll(net.now) == [] and net.server.observers == (OBS,)
    net.now += 1.1
    out = net.server.poll(net.now)
    assert [type(e) for e in out] == [ObserverDisconnected] and net.server.observers == ()
    assert net.server.controller == CTL and net.server.state == ServerState.CONNECTED
    assert net.server.next_deadline() is None
    # commands from the expired observer are refused
    (nack,) = net.raw(OBS, m.Ping())
    assert nack.status == Status.NOT_CONTROLLER


class _LaterHandler(Handler):
    """Answers SDO_READ later (the server's worker), everything else at once."""

    def __init__(self) -> None:
        super().__init__()
        self.later: list[CommandRequest] = []

    def handle_command(self, request: CommandRequest) -> CommandResult | None:
        if request.cmd == MessageType.SDO_READ:
            self.calls[request.cmd] += 1
            self.later.append(request)
            return None
        return super().handle_command(request)


def test_an_observer_read_answered_later_blocks_nothing_and_moves_nothing() -> None:
    net = Net()
    net.handler = handler = _LaterHandler()
    net.server.handler = handler
    net.ok(CTL, m.Connect(0.004, "ctl"))
    net.ok(CTL, m.GetSlavesDescription())
    net.ok(OBS, m.Connect(0.004, "obs", role=Role.OBSERVER))
    sent = net.clients[OBS].request(m.SdoRead((m.SdoKey(16, "0x6041"),)), net.now)
    net.deliver(net.server.receive(sent.data, OBS, net.now))
    (pending,) = handler.later
    assert pending.observer and pending.peer == OBS
    # the controller's state-changing command is not held up by the observer's read
    net.ok(CTL, m.StartMotors(tuple(m.MotorStart(i, ControlMode.POSITION,
                                                  (200, 0, 10, 0, 0)) for i in IDS)))
    assert net.server.state == ServerState.MOTORS_STARTED
    result = m.SdoReadReply((m.SdoResult(16, "0x6041", 0x6041, 0, 0x27, 0, ""),))
    net.deliver(net.server.complete(pending.token, CommandResult.ok(result), net.now))
    (reply,) = [e for e in net.events[OBS] if isinstance(e, ReplyReceived)
                and e.seq == sent.seq]
    assert reply.reply.data == result
    assert net.server.state == ServerState.MOTORS_STARTED
    assert net.clients[OBS].state == ClientState.CONNECTED
    # a read still pending when its observer leaves is forgotten
    sent = net.clients[OBS].request(m.SdoRead((m.SdoKey(16, "0x6041"),)), net.now)
    net.deliver(net.server.receive(sent.data, OBS, net.now))
    net.ok(OBS, m.Disconnect())
    assert net.server.complete(handler.later[-1].token, CommandResult.ok(result),
                               net.now) == []
