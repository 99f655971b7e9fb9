"""TAKEOVER in the sans-IO sessions: granted while the motors are not started, refused
(and logged as an event) otherwise; the previous controller is told and its session ends."""

from __future__ import annotations

from collections import Counter
from typing import Any

import pytest

from marmctl.errors import CommandRejected
from marmctl.protocol import messages as m
from marmctl.protocol.codec import Codec
from marmctl.protocol.messages import ControlMode, MessageType, RefFlag, Role, SafetyCause, Status
from marmctl.protocol.session import (
    ClientConnected,
    ClientDisconnected,
    ClientSession,
    CommandFailed,
    CommandRequest,
    CommandResult,
    ControlLost,
    ControlTakenOver,
    Datagram,
    ObserverDisconnected,
    ReplyReceived,
    SafetyEventReceived,
    ServerSession,
    StateChanged,
    TakeoverRefused,
)
from marmctl.protocol.states import ClientState, ServerState

IDS = (11, 12, 13)
CTL = ("127.0.0.1", 40000)
NEW = ("10.0.0.7", 41000)
OBS = ("127.0.0.1", 40002)
START = m.StartMotors(tuple(m.MotorStart(i, ControlMode.POSITION, (200, 0, 10, 0, 0))
                            for i in IDS))
ALLOWED = (ServerState.IDLE, ServerState.CONNECTED, ServerState.SLAVES_DESCRIBED,
           ServerState.MOTORS_STOPPED)


class Handler:
    def __init__(self) -> None:
        self.calls: Counter[MessageType] = Counter()
        self.hold: set[MessageType] = set()
        self.held: list[CommandRequest] = []
        self.refs = 0

    def handle_command(self, request: CommandRequest) -> CommandResult | None:
        self.calls[request.cmd] += 1
        if request.cmd in self.hold:
            self.held.append(request)
            return None
        if request.cmd == MessageType.GET_SLAVES_DESCRIPTION:
            return CommandResult.ok(m.SlavesDescription((), m.stream_layouts()))
        return CommandResult.ok()

    def handle_references(self, refs: m.SetMotorRefs, peer: Any, now: float) -> str | None:
        self.refs += 1
        return None


class Net:
    """A server session and three clients on a perfect link, with a fake clock."""

    def __init__(self, **server_kw: Any) -> None:
        self.now = 100.0
        self.handler = Handler()
        self.server = ServerSession(self.handler, session_ids=iter(range(1000, 2000)).__next__,
                                    **server_kw)
        self.clients = {CTL: ClientSession(client_name="alpha"),
                        NEW: ClientSession(client_name="beta"),
                        OBS: ClientSession(client_name="watcher", role=Role.OBSERVER)}
        self.events: dict[Any, list[Any]] = {p: [] for p in self.clients}
        self.server_events: list[Any] = []
        self.codec = Codec()

    def deliver(self, out: list[Any]) -> None:
        for item in out:
            if isinstance(item, Datagram):
                self.events[item.peer].extend(self.clients[item.peer].receive(item.data,
                                                                              self.now))
            else:
                self.server_events.append(item)

    def send(self, peer: Any, data: bytes) -> None:
        self.now += 0.001
        self.deliver(self.server.receive(data, peer, self.now))

    def request(self, peer: Any, body: Any) -> tuple[bytes, ReplyReceived | CommandFailed]:
        client = self.clients[peer]
        sent = client.takeover(body.period_s, self.now) if isinstance(body, m.Takeover) \
            else client.request(body, self.now)
        self.send(peer, sent.data)
        for ev in self.events[peer]:
            if isinstance(ev, (ReplyReceived, CommandFailed)) and ev.seq == sent.seq:
                return sent.data, ev
        raise AssertionError(f"no reply to {body}")

    def ok(self, peer: Any, body: Any) -> ReplyReceived:
        _, res = self.request(peer, body)
        assert isinstance(res, ReplyReceived), res
        return res

    def refused(self, peer: Any, body: Any) -> tuple[bytes, CommandRejected]:
        data, res = self.request(peer, body)
        assert isinstance(res, CommandFailed), res
        assert isinstance(res.error, CommandRejected)
        return data, res.error

    def refs(self, peer: Any) -> None:
        rec = m.make_records(m.MOTOR_REF_DTYPE, len(IDS), motor_id=IDS,
                             control_mode=ControlMode.POSITION, gains=(200, 0, 10, 0, 0))
        data = self.clients[peer].send_references(m.SetMotorRefs(RefFlag.MULTI_REF, rec),
                                                  self.now)
        self.send(peer, data)

    def status(self) -> None:
        self.now += 0.001
        self.deliver(self.server.send_status(self.now))

    def kinds(self, kind: type) -> list[Any]:
        return [e for e in self.server_events if isinstance(e, kind)]


def test_takeover_is_granted_when_the_motors_are_not_started() -> None:
    net = Net()
    net.ok(CTL, m.Connect(0.004, "alpha"))
    net.ok(CTL, m.GetSlavesDescription())
    old_sid = net.server.session_id
    net.server_events.clear()

    res = net.ok(NEW, m.Takeover(0.002, "beta"))
    reply = res.reply.data
    assert isinstance(reply, m.ConnectReply) and reply.role == Role.CONTROLLER
    assert reply.session_id != old_sid and reply.period_s == 0.002
    assert res.reply.state == ServerState.SLAVES_DESCRIBED  # the state is kept
    assert net.server.controller == NEW and net.server.session_id == reply.session_id
    assert net.server.period_s == 0.002 and net.server.takeovers == 1
    assert net.handler.calls[MessageType.TAKEOVER] == 1  # the period goes to the robot

    # the server's events, in order: the old session ends, the takeover, the new session
    kinds = [type(e) for e in net.server_events
             if isinstance(e, (ClientDisconnected, ControlTakenOver, ClientConnected))]
    assert kinds == [ClientDisconnected, ControlTakenOver, ClientConnected]
    (taken,) = net.kinds(ControlTakenOver)
    assert (taken.previous_peer, taken.previous_session_id, taken.previous_name) == (
        CTL, old_sid, "alpha")
    assert (taken.peer, taken.client_name, taken.state) == (NEW, "beta",
                                                            ServerState.SLAVES_DESCRIBED)
    (gone,) = net.kinds(ClientDisconnected)
    assert gone.peer == CTL and "taken over by 'beta'" in gone.reason

    # the previous controller was told, and its client ended the session
    (notice,) = [e for e in net.events[CTL] if isinstance(e, SafetyEventReceived)]
    assert notice.event.cause == SafetyCause.CONTROL_TAKEN_OVER
    assert notice.event.action == m.SafetyAction.NONE
    assert "'beta' from 10.0.0.7:41000" in notice.event.detail
    (lost,) = [e for e in net.events[CTL] if isinstance(e, ControlLost)]
    assert lost.event == notice.event
    old_client = net.clients[CTL]
    assert old_client.state == ClientState.IDLE and old_client.session_id == 0
    # anything it still sends is refused: it is not the controller any more
    (nack,) = [net.codec.decode(d.data).body for d in net.server.receive(
        net.codec.encode(m.Ping(), seq=77, session_id=old_sid, timestamp_s=0.0), CTL,
        net.now) if isinstance(d, Datagram)]
    assert nack.status == Status.NOT_CONTROLLER

    # the new controller follows the server's state from the next status
    new_client = net.clients[NEW]
    assert new_client.state == ClientState.CONNECTED
    net.status()
    assert new_client.state == ClientState.SLAVES_DESCRIBED
    net.ok(NEW, START)
    assert net.server.state == ServerState.MOTORS_STARTED


@pytest.mark.parametrize("motors", ["started", "controlled"])
def test_takeover_is_refused_while_motors_run_and_never_granted_later(motors: str) -> None:
    net = Net()
    net.ok(CTL, m.Connect(0.004, "alpha"))
    net.ok(CTL, m.GetSlavesDescription())
    net.ok(CTL, START)
    if motors == "controlled":
        net.refs(CTL)
    state = net.server.state
    data, err = net.refused(NEW, m.Takeover(0.004, "beta"))
    assert err.status == Status.WRONG_STATE and err.server_state == state
    assert err.allowed_states == ALLOWED
    assert state.name in err.reason and "'alpha' (127.0.0.1:40000)" in err.reason
    assert "stop them first" in err.reason
    (refusal,) = net.kinds(TakeoverRefused)
    assert refusal.peer == NEW and refusal.status == Status.WRONG_STATE
    # the controller is untouched
    assert net.server.controller == CTL and net.server.state == state
    assert not [e for e in net.events[CTL] if isinstance(e, SafetyEventReceived)]
    refs = net.handler.refs
    net.refs(CTL)
    assert net.handler.refs == refs + 1
    assert net.handler.calls[MessageType.TAKEOVER] == 0
    # a retransmission (or a late duplicate) of the refused request, once the motors are
    # stopped, gets the same NACK: its client was told "refused" and has given up
    net.ok(CTL, m.StopMotors())
    out = net.server.receive(data, NEW, net.now)
    (again,) = [net.codec.decode(d.data).body for d in out if isinstance(d, Datagram)]
    assert again.status == Status.WRONG_STATE and again.reason == err.reason
    assert net.server.controller == CTL and net.server.state == ServerState.MOTORS_STOPPED
    assert len(net.kinds(TakeoverRefused)) == 1
    # a new request is decided anew: granted now
    net.ok(NEW, m.Takeover(0.004, "beta"))
    assert net.server.controller == NEW and net.server.state == ServerState.MOTORS_STOPPED


def test_takeover_waits_for_a_running_command() -> None:
    net = Net()
    net.handler.hold = {MessageType.SDO_WRITE}
    net.ok(CTL, m.Connect(0.004, "alpha"))
    sent = net.clients[CTL].request(m.SdoWrite((m.SdoAssignment(11, "led", 1),)), net.now)
    net.send(CTL, sent.data)
    _, err = net.refused(NEW, m.Takeover(0.004, "beta"))
    assert err.status == Status.IN_PROGRESS and "SDO_WRITE of 'alpha'" in err.reason
    assert net.server.controller == CTL
    (held,) = net.handler.held
    net.deliver(net.server.complete(held.token, CommandResult.ok(), net.now))
    net.ok(NEW, m.Takeover(0.004, "beta"))
    assert net.server.controller == NEW


def test_takeover_can_be_switched_off() -> None:
    net = Net(allow_takeover=False)
    net.ok(CTL, m.Connect(0.004, "alpha"))
    _, err = net.refused(NEW, m.Takeover(0.004, "beta"))
    assert err.status == Status.NOT_ALLOWED and "does not grant TAKEOVER" in err.reason
    assert net.server.controller == CTL and net.server.takeovers == 0


def test_takeover_without_a_controller_is_a_connect() -> None:
    net = Net()
    res = net.ok(NEW, m.Takeover(0.003, "beta"))
    assert res.reply.state == ServerState.CONNECTED and net.server.controller == NEW
    assert not net.kinds(ControlTakenOver) and net.server.takeovers == 0
    assert len(net.kinds(ClientConnected)) == 1
    assert net.clients[NEW].state == ClientState.CONNECTED


def test_a_bad_period_changes_nothing() -> None:
    net = Net()
    net.ok(CTL, m.Connect(0.004, "alpha"))
    _, err = net.refused(NEW, m.Takeover(0.010, "beta"))
    assert err.status == Status.OUT_OF_RANGE
    assert net.server.controller == CTL and net.server.period_s == 0.004


def test_a_takeover_from_the_controller_itself_is_refused_uncached() -> None:
    net = Net()
    net.ok(CTL, m.Connect(0.004, "alpha"))
    rx = net.server.rx_seq
    data = net.codec.encode(m.Takeover(0.004, "spoof"), seq=5_000_000, session_id=0,
                            timestamp_s=0.0)
    out = net.server.receive(data, CTL, net.now)
    (nack,) = [net.codec.decode(d.data).body for d in out if isinstance(d, Datagram)]
    assert nack.status == Status.NOT_ALLOWED and "controller itself" in nack.reason
    assert net.server.rx_seq == rx and net.server.controller == CTL
    assert net.handler.calls[MessageType.TAKEOVER] == 0


def test_an_observer_takes_control() -> None:
    net = Net()
    net.ok(CTL, m.Connect(0.004, "alpha"))
    net.ok(OBS, m.Connect(0.004, "watcher", role=Role.OBSERVER))
    watcher = net.clients[OBS]
    assert watcher.role == Role.OBSERVER and net.server.observers == (OBS,)
    res = net.ok(OBS, m.Takeover(0.004, "watcher"))
    assert isinstance(res.reply.data, m.ConnectReply)
    assert res.reply.data.role == Role.CONTROLLER
    assert net.server.controller == OBS and net.server.observers == ()
    assert watcher.role == Role.CONTROLLER and watcher.session_id == res.reply.data.session_id
    assert any(isinstance(e, ObserverDisconnected) for e in net.server_events)
    assert net.clients[CTL].state == ClientState.IDLE
    net.ok(OBS, m.GetSlavesDescription())  # now it may command
    assert net.server.state == ServerState.SLAVES_DESCRIBED


def test_a_refused_observer_keeps_watching() -> None:
    net = Net()
    net.ok(CTL, m.Connect(0.004, "alpha"))
    net.ok(CTL, m.GetSlavesDescription())
    net.ok(CTL, START)
    net.ok(OBS, m.Connect(0.004, "watcher", role=Role.OBSERVER))
    _, err = net.refused(OBS, m.Takeover(0.004, "watcher"))
    assert err.status == Status.WRONG_STATE
    assert net.server.observers == (OBS,) and net.clients[OBS].role == Role.OBSERVER
    assert net.clients[OBS].state == ClientState.CONNECTED


def test_a_retried_takeover_is_answered_from_the_cache() -> None:
    net = Net()
    net.ok(CTL, m.Connect(0.004, "alpha"))
    data, res = net.request(NEW, m.Takeover(0.004, "beta"))
    assert isinstance(res, ReplyReceived)
    out = net.server.receive(data, NEW, net.now + 0.5)  # the ACK was lost: a retry
    (again,) = [net.codec.decode(d.data).body for d in out if isinstance(d, Datagram)]
    assert again.ok and again.data.session_id == res.reply.data.session_id
    assert net.handler.calls[MessageType.TAKEOVER] == 1 and net.server.takeovers == 1


def test_pending_commands_of_the_previous_controller_fail_as_not_controller() -> None:
    """The previous controller's client had a request on the way when it lost control:
    it fails at once (NOT_CONTROLLER), the client is IDLE."""
    net = Net()
    net.ok(CTL, m.Connect(0.004, "alpha"))
    old = net.clients[CTL]
    sent = old.request(m.Ping(), net.now)  # not delivered yet
    net.ok(NEW, m.Takeover(0.004, "beta"))
    (failed,) = [e for e in net.events[CTL] if isinstance(e, CommandFailed)
                 and e.seq == sent.seq]
    assert isinstance(failed.error, CommandRejected)
    assert failed.error.status == Status.NOT_CONTROLLER
    assert "control taken over by 'beta'" in failed.error.reason
    assert old.pending == () and old.state == ClientState.IDLE
    assert any(isinstance(e, StateChanged) and e.new == ClientState.IDLE
               for e in net.events[CTL])


def test_observers_are_told_too_and_stay() -> None:
    net = Net()
    net.ok(CTL, m.Connect(0.004, "alpha"))
    net.ok(OBS, m.Connect(0.004, "watcher", role=Role.OBSERVER))
    net.ok(NEW, m.Takeover(0.004, "beta"))
    (notice,) = [e for e in net.events[OBS] if isinstance(e, SafetyEventReceived)]
    assert notice.event.cause == SafetyCause.CONTROL_TAKEN_OVER
    assert not [e for e in net.events[OBS] if isinstance(e, ControlLost)]
    assert net.server.observers == (OBS,) and net.clients[OBS].state == ClientState.CONNECTED
