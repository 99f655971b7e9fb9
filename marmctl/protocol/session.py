"""Sans-IO sessions of the MARM protocol: no sockets, threads or clocks.

(Long because it is both ends of one state machine: they share its events and sequence rules.)

Theory of operation
-------------------
Both sessions take bytes and the caller's ``now`` (seconds, monotonic) and return what
happened (event objects) and what to send (``bytes`` for the client, :class:`Datagram`
for the server, which talks to several peers). ``next_deadline()`` says when ``poll(now)``
must be called next; tests drive them with a fake clock and a lossy fake link.

Client (:class:`ClientSession`). ``request(body, now)`` checks the client table
(:data:`~marmctl.protocol.states.CLIENT_TABLE`), gives the request the next sequence
number and remembers it with a deadline (1 s by default; START_MOTORS +1 s per 10
motors). ``poll`` retransmits the SAME bytes when the deadline passes, up to 3
attempts, then emits :class:`CommandFailed` with a :class:`~marmctl.errors.CommandTimeout`.
A reply is matched by the sequence number it names (``re``); a reply to nothing pending
(late, duplicate) is counted and dropped. An ACK fires the command's event in the client
table; a NACK becomes :class:`CommandFailed` with the typed error (CommandRejected with
status, reason and server state; SdoAbortError; SafetyStop). References are streamed
with ``send_references`` (no reply) and move the state at once (MULTI_REF -> MOTORS_
CONTROLLED, LAST_REF -> MOTORS_STARTED). Every SERVER_STATUS re-arms the not-alive timer:
after 1.5 s without one the client goes NOT_ALIVE (:class:`NotAlive`) and leaves it when
a status arrives again (:class:`Alive`). A status also synchronises the client with the
server (a safety stop, a lost ACK) once it is *current*: it has seen the client's last
state-changing message (``status.rx_seq >= that seq``) or that message is older than
``sync_grace_s`` (it may have been lost).

Server (:class:`ServerSession`). One controlling client at a time; anyone else gets a
NACK (BUSY for a CONNECT, NOT_CONTROLLER otherwise) unless it asks for a TAKEOVER: that is
granted while the motors are not started and no command of the controller is running
(refused otherwise with WRONG_STATE / IN_PROGRESS, or NOT_ALLOWED when
``allow_takeover`` is off); the previous controller is sent a SAFETY_EVENT
CONTROL_TAKEN_OVER and its session ends (:class:`ControlTakenOver`; a refusal is
:class:`TakeoverRefused`), the server state is kept. A CONNECT or TAKEOVER from the
controller's own address while its session exists is NACKed without being cached and
without moving ``rx_seq`` (spoofed copies must not evict the reply cache). On the client,
that SAFETY_EVENT ends the session (:class:`ControlLost`; commands still waiting fail
with NOT_CONTROLLER). Next to the controller, up to ``max_observers``
observers (CONNECT with role OBSERVER) receive the same streams (SERVER_STATUS in every
state, telemetry where it flows to the controller, SAFETY_EVENT); their CONNECT does not
touch the server state or period. An observer may send PING, GET_SERVER_STATUS and
DISCONNECT, answered by the session itself; the read-only GET_SLAVES_DESCRIPTION, SDO_READ
and SDO_INFO, handed to the handler (the server queues them with the controller's
commands, off the cyclic loop) in any state, never moving it; and TAKEOVER (to become
the controller, the rules above). Anything else is NACK NOT_CONTROLLER and its
references are counted rejections. An observer silent for ``observer_timeout_s`` is
dropped by :meth:`ServerSession.poll`.

Per peer, a bounded reply cache maps the request's sequence number to the reply bytes: a
retried request (same seq, same bytes) is answered from the cache and the handler is NOT
called again; while the first copy is still being handled, retries are dropped. Before
dispatching, the session checks the server table
(:data:`~marmctl.protocol.states.SERVER_TABLE`): a command in the wrong state gets NACK
WRONG_STATE naming the current state and the states where it is allowed, and changes
nothing. What a command does to the robot is the injected :class:`CommandHandler`'s
business; it may answer at once or later through :meth:`ServerSession.complete` (brakes:
ACK once the brake status confirms). The state moves only on ACK. References are applied
only from the controller, in the right state, and only when newer than the last applied
one (a reordered older reference is stale).
"""

from __future__ import annotations

import math
import secrets
from collections import OrderedDict, deque
from collections.abc import Callable, Hashable, Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

from marmctl.errors import (
    CommandError,
    CommandRejected,
    CommandTimeout,
    MessageError,
    NotAliveError,
    RemoteProtocolError,
    SafetyStop,
    SdoAbortError,
)
from marmctl.protocol.codec import Authenticator, Codec, DecodeStats, Limits, RejectCategory
from marmctl.protocol.messages import (
    PERIOD_MAX_S,
    PERIOD_MIN_S,
    PROTOCOL_VERSION,
    SAFETY_HISTORY,
    Connect,
    ConnectReply,
    Ft6Status,
    ImuStatus,
    MessageType,
    MotorStatus,
    PingReply,
    PowerStatus,
    RefFlag,
    Reply,
    RequestBody,
    Role,
    SafetyAction,
    SafetyCause,
    SafetyEvent,
    SafetyRecord,
    SdoReadReply,
    SdoWriteReply,
    ServerStatus,
    SetMotorRefs,
    SetPeriod,
    StartMotors,
    Status,
    StatusFigures,
    StreamBody,
    Takeover,
)
from marmctl.protocol.states import (
    CLIENT_TABLE,
    SERVER_TABLE,
    ClientEvent,
    ClientState,
    ServerEvent,
    ServerState,
    allowed_states,
    client_state_for,
    sync_event_for,
    transition,
)

__all__ = [
    "Alive",
    "ClientConnected",
    "ClientDisconnected",
    "ClientSession",
    "CommandFailed",
    "CommandHandler",
    "CommandRequest",
    "CommandResult",
    "ControlLost",
    "ControlTakenOver",
    "Datagram",
    "Event",
    "NotAlive",
    "ObserverConnected",
    "ObserverDisconnected",
    "QuitRequested",
    "Rejected",
    "ReplyReceived",
    "SafetyEventReceived",
    "Sent",
    "ServerSession",
    "StateChanged",
    "StatusReceived",
    "TakeoverRefused",
    "TelemetryReceived",
    "seq_after",
]

Peer = Hashable
_MAX_SEQ = 0xFFFF_FFFF


#: the state-machine event of each request (an enum call per datagram costs ~1 us)
_SERVER_EVENT: Mapping[MessageType, ServerEvent] = {
    t: ServerEvent(t.value) for t in MessageType if t.is_request}
_CLIENT_EVENT: Mapping[MessageType, ClientEvent] = {
    t: ClientEvent(t.value) for t in MessageType if t.is_request}


def seq_after(a: int, b: int | None) -> bool:
    """``a`` is later than ``b`` in 32-bit serial-number arithmetic (RFC 1982), so
    comparisons survive the wrap from 2^32-1 to 1; anything is later than ``None``."""
    return b is None or 0 < ((a - b) & _MAX_SEQ) < 0x8000_0000


# --- events ------------------------------------------------------------------------


class Event:
    """Base class of everything the sessions report."""


@dataclass(frozen=True)
class StateChanged(Event):
    """The session's state machine moved."""

    old: ClientState | ServerState
    new: ClientState | ServerState
    event: ClientEvent | ServerEvent


@dataclass(frozen=True)
class Rejected(Event):
    """Bytes or a message were rejected (already counted in the session's stats)."""

    category: RejectCategory
    detail: str
    peer: Peer | None = None


@dataclass(frozen=True)
class ReplyReceived(Event):
    """A command was ACKed. ``rtt_s`` is measured from the last transmission."""

    seq: int
    cmd: MessageType
    reply: Reply
    rtt_s: float
    attempts: int


@dataclass(frozen=True)
class CommandFailed(Event):
    """A command failed: NACK, timeout after every attempt, ... (``error`` is typed)."""

    seq: int
    cmd: MessageType
    error: CommandError
    reply: Reply | None = None  #: the NACK, when there was one (SDO results are in it)


@dataclass(frozen=True)
class StatusReceived(Event):
    """A SERVER_STATUS arrived."""

    status: ServerStatus
    seq: int
    timestamp_s: float


@dataclass(frozen=True)
class TelemetryReceived(Event):
    """A MOTOR/FT6/IMU/POWER status arrived."""

    body: MotorStatus | Ft6Status | ImuStatus | PowerStatus
    seq: int
    timestamp_s: float


@dataclass(frozen=True)
class SafetyEventReceived(Event):
    """A SAFETY_EVENT arrived."""

    event: SafetyEvent
    seq: int
    timestamp_s: float


@dataclass(frozen=True)
class NotAlive(Event):
    """No server status for ``silent_s``: the client is NOT_ALIVE."""

    silent_s: float


@dataclass(frozen=True)
class Alive(Event):
    """Server status resumed; the client follows the server's state."""

    server_state: ServerState


@dataclass(frozen=True)
class ClientConnected(Event):
    """(server) A controlling client connected."""

    peer: Peer
    session_id: int
    client_name: str


@dataclass(frozen=True)
class ClientDisconnected(Event):
    """(server) The controlling client's session ended."""

    peer: Peer
    session_id: int
    reason: str


@dataclass(frozen=True)
class ObserverConnected(Event):
    """(server) An observer connected (the server state is unchanged)."""

    peer: Peer
    session_id: int
    client_name: str


@dataclass(frozen=True)
class ObserverDisconnected(Event):
    """(server) An observer's session ended (DISCONNECT, silence, replaced)."""

    peer: Peer
    session_id: int
    reason: str


@dataclass(frozen=True)
class ControlTakenOver(Event):
    """(server) A TAKEOVER was granted: the previous controller's session has ended (its
    ClientDisconnected comes with this event) and the new one is being connected."""

    previous_peer: Peer
    previous_session_id: int
    previous_name: str
    peer: Peer
    client_name: str
    state: ServerState  #: the server state, kept


@dataclass(frozen=True)
class TakeoverRefused(Event):
    """(server) A TAKEOVER was refused (the NACK is sent)."""

    peer: Peer
    client_name: str
    status: Status
    reason: str


@dataclass(frozen=True)
class ControlLost(Event):
    """(client) Another client took control (SAFETY_EVENT CONTROL_TAKEN_OVER): this
    session has ended; the client is IDLE."""

    detail: str
    event: SafetyEvent


@dataclass(frozen=True)
class QuitRequested(Event):
    """(server) The client asked the server to exit, and it is allowed to."""

    peer: Peer


# --- client ------------------------------------------------------------------------


class Sent(NamedTuple):
    """A request the caller must transmit."""

    seq: int
    data: bytes


@dataclass
class _Pending:
    seq: int
    cmd: MessageType
    data: bytes
    timeout_s: float
    first_sent: float
    last_sent: float
    deadline: float
    attempts: int = 1


class ClientSession:
    """The client side of one connection to a MARM server (sans-IO).

    :param client_name: sent in CONNECT.
    :param client_version: sent in CONNECT.
    :param role: sent in CONNECT.
    :param reply_timeout_s: how long to wait for a reply per attempt.
    :param attempts: how many times a request is sent before CommandTimeout.
    :param start_timeout_per_10_motors_s: extra wait per attempt of START_MOTORS for
        every (started) 10 motors.
    :param not_alive_after_s: NOT_ALIVE after this long without a server status.
    :param sync_grace_s: after this long, a status is trusted even if it has not seen
        the client's last state-changing message (that message may have been lost).
    :param authenticator: signs/verifies the envelope tag.
    :param limits: decoding limits.
    :param first_seq: the first sequence number (1..2^32-1).
    """

    def __init__(self, *, client_name: str = "marmctl", client_version: str = "",
                 role: Role = Role.CONTROLLER, reply_timeout_s: float = 1.0,
                 attempts: int = 3, start_timeout_per_10_motors_s: float = 1.0,
                 not_alive_after_s: float = 1.5, sync_grace_s: float = 0.5,
                 authenticator: Authenticator | None = None, limits: Limits | None = None,
                 first_seq: int = 1) -> None:
        if attempts < 1 or reply_timeout_s <= 0 or not_alive_after_s <= 0:
            raise ValueError("attempts >= 1, reply_timeout_s > 0, not_alive_after_s > 0")
        if not 1 <= first_seq <= _MAX_SEQ:
            raise ValueError("first_seq must be 1..2^32-1")
        self.client_name = client_name
        self.client_version = client_version
        self.role = role
        self.reply_timeout_s = reply_timeout_s
        self.attempts = attempts
        self.start_timeout_per_10_motors_s = start_timeout_per_10_motors_s
        self.not_alive_after_s = not_alive_after_s
        self.sync_grace_s = sync_grace_s
        self.stats = DecodeStats()
        self._codec = Codec(authenticator, limits, self.stats)
        self._next_seq = first_seq
        self._state = ClientState.IDLE
        self._sid = 0
        self._server: ConnectReply | None = None
        self._pending: dict[int, _Pending] = {}
        self._last_status_at: float | None = None
        self._last_status: ServerStatus | None = None
        self._last_change_seq: int | None = None  #: our last state-changing message
        self._last_change_at = -math.inf
        self._state_seq: int | None = None  #: server seq of the newest state evidence

    # -- properties ----------------------------------------------------------------

    @property
    def state(self) -> ClientState:
        """The client state (figure 5)."""
        return self._state

    @property
    def session_id(self) -> int:
        """The session id the server gave (0 when not connected)."""
        return self._sid

    @property
    def server(self) -> ConnectReply | None:
        """What the server said in its CONNECT ACK (None when not connected)."""
        return self._server

    @property
    def last_status(self) -> ServerStatus | None:
        """The last SERVER_STATUS received."""
        return self._last_status

    @property
    def pending(self) -> tuple[int, ...]:
        """Sequence numbers of requests still waiting for a reply."""
        return tuple(self._pending)

    # -- sending -------------------------------------------------------------------

    def _take_seq(self) -> int:
        seq = self._next_seq
        self._next_seq = 1 if seq >= _MAX_SEQ else seq + 1
        return seq

    def _check_allowed(self, event: ClientEvent) -> None:
        if (self._state, event) in CLIENT_TABLE:
            return
        if self._state == ClientState.NOT_ALIVE:
            raise NotAliveError(
                f"{event.name}: the server is not alive (no status for "
                f"{self.not_alive_after_s:.1f} s)", command=int(event))
        transition(CLIENT_TABLE, self._state, event)  # raises IllegalTransition

    def connect(self, period_s: float, now: float) -> Sent:
        """The CONNECT request (see :meth:`request`)."""
        return self.request(Connect(period_s, self.client_name, self.client_version,
                                    self.role), now)

    def takeover(self, period_s: float, now: float) -> Sent:
        """The TAKEOVER request: CONNECT in place of the current controller (see
        :meth:`request`; a controller's request only)."""
        return self.request(Takeover(period_s, self.client_name, self.client_version), now)

    def request(self, body: RequestBody, now: float, *, timeout_s: float | None = None) -> Sent:
        """Build an acknowledged request; the caller sends ``Sent.data``.

        :param timeout_s: wait per attempt (default ``reply_timeout_s``; START_MOTORS adds
            ``start_timeout_per_10_motors_s`` per 10 motors).
        :raises NotAliveError: the client is NOT_ALIVE and the command needs a live server.
        :raises IllegalTransition: the command is not allowed in the client's state.
        :raises MessageError: the body does not fit its schema, or it is SET_MOTOR_REFS
            (use :meth:`send_references`).
        """
        cmd = body.MSG_TYPE
        if cmd == MessageType.SET_MOTOR_REFS or not cmd.is_request:
            raise MessageError(f"{cmd.name} is not an acknowledged request")
        self._check_allowed(_CLIENT_EVENT[cmd])
        if timeout_s is None:
            timeout_s = self.reply_timeout_s
            if isinstance(body, StartMotors):
                timeout_s += self.start_timeout_per_10_motors_s * math.ceil(
                    len(body.motors) / 10)
        seq = self._take_seq()
        sid = 0 if cmd in _SESSION_OPENERS else self._sid
        data = self._codec.encode(body, seq=seq, session_id=sid, timestamp_s=now,
                                  validate=True)
        self._pending[seq] = _Pending(seq, cmd, data, timeout_s, now, now, now + timeout_s)
        return Sent(seq, data)

    def send_references(self, refs: SetMotorRefs, now: float) -> bytes:
        """Encode a streamed reference message (no reply) and move the state
        (MULTI_REF: MOTORS_CONTROLLED, LAST_REF: MOTORS_STARTED).

        :raises NotAliveError: the client is NOT_ALIVE.
        :raises IllegalTransition: references are not allowed in the client's state.
        :raises MessageError: bad flags or records (ids, modes, NaN/inf).
        """
        event = ClientEvent.REFS_MULTI if refs.flags == RefFlag.MULTI_REF else \
            ClientEvent.REFS_LAST
        self._check_allowed(event)
        seq = self._take_seq()
        data = self._codec.encode(refs, seq=seq, session_id=self._sid, timestamp_s=now,
                                  validate=True)
        new = CLIENT_TABLE[(self._state, event)]
        if new != self._state:
            self._state = new
            self._last_change_seq, self._last_change_at = seq, now
        return data

    def reset(self) -> list[Event]:
        """Abandon the session locally (the server is gone): IDLE, nothing pending."""
        events: list[Event] = []
        for p in self._pending.values():
            events.append(CommandFailed(p.seq, p.cmd, CommandError(
                f"{p.cmd.name}: abandoned by a reset", command=p.cmd, seq=p.seq)))
        self._pending.clear()
        self._change(ClientEvent.RESET, events)
        self._end_session()
        return events

    # -- receiving -----------------------------------------------------------------

    def _reject(self, category: RejectCategory, detail: str) -> list[Event]:
        self.stats.record(category)
        return [Rejected(category, detail)]

    def receive(self, data: bytes, now: float) -> list[Event]:
        """Process one datagram from the server.

        Never raises for bad bytes: they come back as :class:`Rejected` (counted).
        """
        try:
            msg = self._codec.decode(data)
        except RemoteProtocolError as exc:
            return [Rejected(RejectCategory(exc.category), exc.detail)]
        t = msg.msg_type
        if t.is_request:
            return self._reject(RejectCategory.WRONG_DIRECTION, f"{t.name} from the server")
        if t == MessageType.REPLY:
            return self._on_reply(msg.body, msg.session_id, msg.seq, now)
        if self._sid == 0 or msg.session_id != self._sid:
            return self._reject(RejectCategory.BAD_SESSION,
                                f"{t.name} for session {msg.session_id}, ours is {self._sid}")
        body = msg.body
        if t == MessageType.SERVER_STATUS:
            return self._on_status(body, msg.seq, msg.timestamp_s, now)
        if t == MessageType.SAFETY_EVENT:
            events: list[Event] = [SafetyEventReceived(body, msg.seq, msg.timestamp_s)]
            if body.cause == SafetyCause.CONTROL_TAKEN_OVER and self.role == Role.CONTROLLER:
                events.extend(self._control_lost(body))
            elif body.action == SafetyAction.RECOVERY and self.role == Role.CONTROLLER:
                self._on_recovery(body, msg.seq, events)
            return events
        return [TelemetryReceived(body, msg.seq, msg.timestamp_s)]

    def _on_recovery(self, event: SafetyEvent, seq: int, events: list[Event]) -> None:
        """The server stopped the motors and names its state after the stop: follow it
        now rather than at the next status, so that the application can start the motors
        again at once. Like a status, only when it is newer than the state shown."""
        if self._state not in (ClientState.MOTORS_STARTED, ClientState.MOTORS_CONTROLLED):
            return
        if not seq_after(seq, self._state_seq):
            return  # reordered: a newer status already told the state
        if client_state_for(event.state) == self._state:
            return
        self._state_seq = seq
        self._change(sync_event_for(event.state), events)

    def _control_lost(self, notice: SafetyEvent) -> list[Event]:
        """Another client took control: fail what is pending, end the session."""
        events: list[Event] = []
        state = self._last_status.state if self._last_status is not None else None
        for p in self._pending.values():
            events.append(CommandFailed(p.seq, p.cmd, CommandRejected(
                p.cmd, Status.NOT_CONTROLLER, notice.detail, state, seq=p.seq)))
        self._pending.clear()
        self._change(ClientEvent.RESET, events)
        self._end_session()
        events.append(ControlLost(notice.detail, notice))
        return events

    def _on_reply(self, reply: Reply, sid: int, reply_seq: int, now: float) -> list[Event]:
        p = self._pending.get(reply.re)
        if p is None:
            self.stats.record(RejectCategory.UNEXPECTED_REPLY)
            return []  # late or duplicate: normal with retransmissions
        if p.cmd != reply.cmd:
            return self._reject(RejectCategory.UNEXPECTED_REPLY,
                                f"reply to {reply.re} names {reply.cmd.name}, "
                                f"the request was {p.cmd.name}")
        is_connect = p.cmd in _SESSION_OPENERS
        # a NACK from a server that does not know our session comes with session id 0
        if not is_connect and sid != self._sid and (sid != 0 or reply.ok):
            return self._reject(RejectCategory.BAD_SESSION,
                                f"reply for session {sid}, ours is {self._sid}")
        if is_connect and reply.ok:
            data = reply.data
            if not isinstance(data, ConnectReply) or data.session_id != sid:
                return self._reject(RejectCategory.BAD_SESSION,
                                    "CONNECT ACK without a matching session id")
        del self._pending[reply.re]
        events: list[Event] = []
        if not reply.ok:
            events.append(CommandFailed(p.seq, p.cmd, _error_for(p, reply), reply))
            return events
        events.append(ReplyReceived(p.seq, p.cmd, reply, now - p.last_sent, p.attempts))
        event = _CLIENT_EVENT[p.cmd]
        # not in the table: a status already synchronised the client past this command;
        # older than the state shown (a retry answered from the reply cache after a status
        # or a safety event told a later state): the state of its time is history
        newer = is_connect or seq_after(reply_seq, self._state_seq)
        # an observer's reads move nothing: it watches any state and stays CONNECTED
        moves = self.role != Role.OBSERVER or is_connect or p.cmd in (
            MessageType.DISCONNECT, MessageType.QUIT_SERVER)
        if moves and newer and (self._state, event) in CLIENT_TABLE and \
                self._change(event, events):
            self._last_change_seq, self._last_change_at = p.seq, now
            self._state_seq = reply_seq
        if is_connect:
            assert isinstance(reply.data, ConnectReply)
            self._sid, self._server = sid, reply.data
            self.role = reply.data.role  # an observer's TAKEOVER makes it the controller
            self._last_status_at = now
            self._state_seq = reply_seq
        elif p.cmd in (MessageType.DISCONNECT, MessageType.QUIT_SERVER):
            self._end_session()
        return events

    def _on_status(self, status: ServerStatus, seq: int, ts: float, now: float) -> list[Event]:
        self._last_status_at = now  # any status, even a reordered one, proves life
        events: list[Event] = [StatusReceived(status, seq, ts)]
        if not seq_after(seq, self._state_seq):
            return events  # reordered: older than what the state already reflects
        self._state_seq = seq
        self._last_status = status
        if self.role == Role.OBSERVER:  # watches any state, stays CONNECTED
            if self._state == ClientState.NOT_ALIVE:
                self._change(sync_event_for(ServerState.CONNECTED), events)
                events.append(Alive(status.state))
            return events
        mirror = client_state_for(status.state)
        if self._state == ClientState.NOT_ALIVE:
            self._change(sync_event_for(status.state), events)
            events.append(Alive(status.state))
        elif mirror != self._state and (
                self._last_change_seq is None
                or status.rx_seq == self._last_change_seq
                or seq_after(status.rx_seq, self._last_change_seq)
                or now - self._last_change_at >= self.sync_grace_s):
            self._change(sync_event_for(status.state), events)
        if self._state == ClientState.IDLE:
            self._end_session()
        return events

    def _change(self, event: ClientEvent, events: list[Event]) -> bool:
        old = self._state
        new = transition(CLIENT_TABLE, old, event)
        if new == old:
            return False
        self._state = new
        events.append(StateChanged(old, new, event))
        return True

    def _end_session(self) -> None:
        self._sid = 0
        self._server = None
        self._last_status_at = None
        self._state_seq = self._last_change_seq = None

    # -- timers --------------------------------------------------------------------

    def next_deadline(self) -> float | None:
        """When :meth:`poll` must run next (None: nothing timed)."""
        times = [p.deadline for p in self._pending.values()]
        if self._last_status_at is not None and self._state not in (
                ClientState.IDLE, ClientState.NOT_ALIVE):
            times.append(self._last_status_at + self.not_alive_after_s)
        return min(times) if times else None

    def poll(self, now: float) -> list[Event | bytes]:
        """Run the timers: retransmissions (``bytes`` to send), timeouts, NOT_ALIVE."""
        out: list[Event | bytes] = []
        for p in list(self._pending.values()):
            if now < p.deadline:
                continue
            if p.attempts < self.attempts:
                p.attempts += 1
                p.last_sent = now
                p.deadline = now + p.timeout_s
                out.append(p.data)
            else:
                del self._pending[p.seq]
                out.append(CommandFailed(p.seq, p.cmd, CommandTimeout(
                    p.cmd, p.attempts, now - p.first_sent, seq=p.seq)))
        if (self._last_status_at is not None
                and self._state not in (ClientState.IDLE, ClientState.NOT_ALIVE)
                and now - self._last_status_at >= self.not_alive_after_s):
            events: list[Event] = []
            self._change(ClientEvent.STATUS_TIMEOUT, events)
            events.append(NotAlive(now - self._last_status_at))
            out.extend(events)
        return out


def _error_for(p: _Pending, reply: Reply) -> CommandError:
    """The typed exception for a NACK."""
    if reply.status == Status.SDO_ABORT and isinstance(reply.data, (SdoReadReply,
                                                                    SdoWriteReply)):
        for r in reply.data.results:
            if r.abort_code:
                exc = SdoAbortError(r.abort_code, r.error, r.node_id, r.obj)
                exc.command, exc.seq = p.cmd, p.seq
                return exc
    if reply.status == Status.SDO_ABORT:
        exc = SdoAbortError(0, reply.reason, None, p.cmd.name)
        exc.command, exc.seq = p.cmd, p.seq
        return exc
    if reply.status == Status.SAFETY_STOP:
        return SafetyStop(reply.reason, None, command=p.cmd, seq=p.seq)
    return CommandRejected(p.cmd, reply.status, reply.reason, reply.state, reply.allowed,
                           seq=p.seq)


# --- server ------------------------------------------------------------------------


@dataclass(frozen=True)
class Datagram:
    """Bytes for the server to send to one peer."""

    peer: Peer
    data: bytes


@dataclass(frozen=True)
class CommandRequest:
    """A command the session has validated and hands to the handler.

    ``token`` identifies it for :meth:`ServerSession.complete` when the handler answers
    later.
    """

    peer: Peer
    seq: int
    cmd: MessageType
    body: RequestBody
    state: ServerState
    now: float
    token: int
    observer: bool = False  #: a read-only command of an observer (not the controller)


@dataclass(frozen=True)
class CommandResult:
    """What the handler answers: status OK (ACK, with ``data`` for commands that return
    some) or a NACK status and its reason."""

    status: Status = Status.OK
    reason: str = ""
    data: Any = None

    @classmethod
    def ok(cls, data: Any = None) -> CommandResult:
        """An ACK."""
        return cls(Status.OK, "", data)

    @classmethod
    def nack(cls, status: Status, reason: str) -> CommandResult:
        """A NACK."""
        return cls(status, reason, None)


class CommandHandler(Protocol):
    """What the server plugs in: the robot side of every command.

    The session calls it for commands of the controller that are legal in the current
    state, and for the read-only commands of observers (``request.observer``: in any
    state), never twice for the same request.
    """

    def handle_command(self, request: CommandRequest) -> CommandResult | None:
        """Do the command. Return the result, or ``None`` to answer later with
        :meth:`ServerSession.complete` (``request.token``). CONNECT: a NACK refuses the
        client (an ACK's data is filled by the session). PING and GET_SERVER_STATUS are
        answered by the session and never reach the handler."""
        ...

    def handle_references(self, refs: SetMotorRefs, peer: Peer, now: float) -> str | None:
        """Apply streamed references; return ``None`` when applied, or why they were
        rejected (the session reports a REF_REJECTED safety event)."""
        ...


@dataclass
class _Entry:
    """One request in a reply cache."""

    seq: int
    cmd: MessageType
    event: ServerEvent
    body: Any
    digest: int
    reply: bytes | None = None  #: None while the handler is still working
    token: int = 0
    deadline: float = math.inf
    changes_state: bool = False


@dataclass
class _PeerSession:
    peer: Peer
    session_id: int
    client_name: str
    cache: OrderedDict[int, _Entry] = field(default_factory=OrderedDict)
    floor: int | None = None  #: requests not after this seq and not cached are stale
    rx_seq: int = 0  #: 0 = nothing yet
    last_ref_seq: int | None = None
    connected: bool = False  #: the CONNECT was ACKed
    last_rx: float = 0.0  #: (observers) when the peer was last heard
    observer: bool = False  #: an observer's session (its commands never move the state)


_SCHEMA_CATEGORIES = frozenset({
    RejectCategory.MISSING_FIELD, RejectCategory.EXTRA_FIELD, RejectCategory.WRONG_TYPE,
    RejectCategory.BAD_VALUE, RejectCategory.TOO_DEEP,
})
_TELEMETRY = (MotorStatus, Ft6Status, ImuStatus, PowerStatus)
_TELEMETRY_STATES = frozenset({ServerState.SLAVES_DESCRIBED, ServerState.MOTORS_STARTED,
                               ServerState.MOTORS_CONTROLLED, ServerState.MOTORS_STOPPED})
_NEVER_BLOCKED = frozenset({ServerEvent.DISCONNECT, ServerEvent.QUIT_SERVER})
#: requests that open a session (sent with session id 0)
_SESSION_OPENERS = frozenset({MessageType.CONNECT, MessageType.TAKEOVER})
#: what an observer may send that the session answers itself
_OBSERVER_COMMANDS = frozenset({MessageType.PING, MessageType.GET_SERVER_STATUS,
                                MessageType.DISCONNECT})
#: the read-only commands an observer may send: handed to the handler (the server's
#: command queue, like the controller's), in any state, never moving the state
_OBSERVER_READS = frozenset({MessageType.GET_SLAVES_DESCRIPTION, MessageType.SDO_READ,
                             MessageType.SDO_INFO})


class ServerSession:
    """The server side of the protocol (sans-IO): the controller's session, the reply
    cache, the server state table and dispatch to the handler.

    :param handler: the robot side (:class:`CommandHandler`).
    :param server_version: reported in the CONNECT ACK.
    :param allow_quit: accept QUIT_SERVER (otherwise NACK NOT_ALLOWED).
    :param status_period_s: how often the core sends SERVER_STATUS (reported in CONNECT).
    :param period_range_s: the allowed client period (default 2.0-4.44 ms).
    :param authenticator: signs/verifies the envelope tag.
    :param limits: decoding limits.
    :param reply_cache_size: replies kept per session for retried requests.
    :param closed_sessions_kept: ended sessions whose caches still answer retries
        (a DISCONNECT whose ACK was lost).
    :param pending_timeout_s: a command the handler has not completed after this long
        gets NACK TIMEOUT.
    :param ref_reject_report_interval_s: at most one REF_REJECTED safety event per
        interval (all rejections are counted).
    :param session_ids: source of new session ids (default: random 32-bit).
    :param max_observers: observers accepted at once (more: NACK BUSY).
    :param observer_timeout_s: an observer heard from for this long is dropped.
    :param allow_takeover: grant TAKEOVER requests (otherwise NACK NOT_ALLOWED).
    """

    def __init__(self, handler: CommandHandler, *, server_version: str = "marmctl",
                 allow_quit: bool = False, status_period_s: float = 0.1,
                 period_range_s: tuple[float, float] = (PERIOD_MIN_S, PERIOD_MAX_S),
                 authenticator: Authenticator | None = None, limits: Limits | None = None,
                 reply_cache_size: int = 64, closed_sessions_kept: int = 4,
                 pending_timeout_s: float = 30.0, ref_reject_report_interval_s: float = 0.1,
                 session_ids: Callable[[], int] | None = None, max_observers: int = 8,
                 observer_timeout_s: float = 5.0, allow_takeover: bool = True) -> None:
        self.handler = handler
        self.allow_takeover = allow_takeover
        self.takeovers = 0  #: TAKEOVER requests granted
        #: (peer, seq) -> (digest, NACK bytes) of refused TAKEOVERs, for their retries
        self._refused_takeovers: OrderedDict[tuple[Peer, int], tuple[int, bytes]] = \
            OrderedDict()
        self.max_observers = max(0, max_observers)
        self.observer_timeout_s = observer_timeout_s
        self._observers: dict[Peer, _PeerSession] = {}
        self.server_version = server_version
        #: told to every client in the CONNECT ACK: the bus is the simulator
        self.simulator = False
        self.allow_quit = allow_quit
        self.status_period_s = status_period_s
        self.period_range_s = period_range_s
        self.reply_cache_size = max(1, reply_cache_size)
        self.closed_sessions_kept = closed_sessions_kept
        self.pending_timeout_s = pending_timeout_s
        self.ref_reject_report_interval_s = ref_reject_report_interval_s
        self.stats = DecodeStats()
        self.refs_rejected = 0
        self._codec = Codec(authenticator, limits, self.stats)
        self._session_ids = session_ids or (lambda: secrets.randbits(32) or 1)
        self._state = ServerState.IDLE
        self._ctl: _PeerSession | None = None
        self._closed: OrderedDict[Peer, _PeerSession] = OrderedDict()
        self._pending: dict[int, tuple[_PeerSession, _Entry]] = {}
        self._next_token = 1
        self._next_seq = 1
        self._busy: int | None = None  #: token of the running state-changing command
        self._period_s = 0.004
        self._figures = StatusFigures()
        #: the robot side's figures as of now, for GET_SERVER_STATUS (None: the figures of
        #: the last periodic status, up to ``status_period_s`` old)
        self.figures_now: Callable[[], StatusFigures] | None = None
        self._last_ref_report = -math.inf
        #: (when, event) of the last safety events streamed, oldest first
        self._safety_history: deque[tuple[float, SafetyEvent]] = deque(
            maxlen=SAFETY_HISTORY)

    # -- properties ----------------------------------------------------------------

    @property
    def state(self) -> ServerState:
        """The server state (figure 4)."""
        return self._state

    @property
    def controller(self) -> Peer | None:
        """The controlling client's address, or None."""
        return None if self._ctl is None else self._ctl.peer

    @property
    def observers(self) -> tuple[Peer, ...]:
        """The connected observers' addresses."""
        return tuple(self._observers)

    @property
    def session_id(self) -> int:
        """The current session id (0 when idle)."""
        return 0 if self._ctl is None else self._ctl.session_id

    @property
    def period_s(self) -> float:
        """The client period in force (CONNECT / SET_PERIOD)."""
        return self._period_s

    @property
    def rx_seq(self) -> int:
        """The highest sequence number processed from the controller."""
        return 0 if self._ctl is None else self._ctl.rx_seq

    # -- outgoing ------------------------------------------------------------------

    def _encode(self, body: Any, sid: int, now: float, *, validate: bool = False) -> bytes:
        seq = self._next_seq
        self._next_seq = 1 if seq >= _MAX_SEQ else seq + 1
        return self._codec.encode(body, seq=seq, session_id=sid, timestamp_s=now,
                                  validate=validate)

    def _reply_bytes(self, seq: int, cmd: MessageType, status: Status, reason: str, sid: int,
                     now: float, data: Any = None,
                     allowed: tuple[ServerState, ...] = ()) -> bytes:
        reply = Reply(seq, cmd, status, reason[:512], self._state, allowed, data)
        try:
            # the schema check is for what a handler returned; the rest of a reply, and
            # the PING answer (this session's own clock), are correct by construction
            return self._encode(reply, sid, now,
                                validate=data is not None and type(data) is not PingReply)
        except MessageError as exc:  # the handler returned data that does not fit
            reply = Reply(seq, cmd, Status.INTERNAL, f"bad reply data: {exc}"[:512],
                          self._state)
            return self._encode(reply, sid, now)

    def stream(self, body: StreamBody, now: float) -> list[Datagram]:
        """Encode a stream message for the controller and every observer. Telemetry
        reaches the controller once it has described the slaves (SLAVES_DESCRIBED and
        after); observers get it whatever the controller did (an idle robot is watched
        too). Without a controller, only observers get status (and safety events).
        """
        if isinstance(body, SafetyEvent):
            self._remember_safety(body, now)
        out: list[Datagram] = []
        ctl = self._ctl
        if ctl is not None and self._state != ServerState.IDLE and not (
                isinstance(body, _TELEMETRY) and self._state not in _TELEMETRY_STATES):
            out.append(Datagram(ctl.peer, self._encode(body, ctl.session_id, now)))
        for obs in self._observers.values():
            out.append(Datagram(obs.peer, self._encode(body, obs.session_id, now)))
        return out

    def _remember_safety(self, event: SafetyEvent, now: float) -> None:
        """Keep the event for GET_SERVER_STATUS; a run of REF_REJECTED keeps only its
        newest (rejections are counted in ``refs_rejected``: they must not push a trip
        out of the history)."""
        history = self._safety_history
        if history and event.cause == SafetyCause.REF_REJECTED and \
                history[-1][1].cause == SafetyCause.REF_REJECTED:
            history.pop()
        history.append((now, event))

    @property
    def safety_history(self) -> tuple[SafetyEvent, ...]:
        """The last safety events streamed (at most ``SAFETY_HISTORY``), oldest first."""
        return tuple(event for _, event in self._safety_history)

    def status(self, now: float | None = None) -> ServerStatus:
        """The SERVER_STATUS body as of now (the last figures given to send_status);
        with ``now``, the last safety events too (the ACK of GET_SERVER_STATUS)."""
        recent: tuple[SafetyRecord, ...] = () if now is None else tuple(
            SafetyRecord(max(0.0, now - at), event) for at, event in self._safety_history)
        return ServerStatus.make(self._state, self.rx_seq, self._period_s,
                                 self.stats.decode_errors, self._figures, recent)

    def send_status(self, now: float, figures: StatusFigures | None = None) -> list[Datagram]:
        """The periodic SERVER_STATUS (the heartbeat); ``figures`` from the core's safety
        monitors are kept for GET_SERVER_STATUS too."""
        if figures is not None:
            self._figures = figures
        return self.stream(self.status(), now)

    # -- incoming ------------------------------------------------------------------

    def receive(self, data: bytes, peer: Peer, now: float) -> list[Datagram | Event]:
        """Process one datagram from ``peer``.

        Never raises for bad bytes: they come back as :class:`Rejected` (counted), with a
        NACK when the request could be identified (BAD_REQUEST with the schema error,
        UNSUPPORTED_VERSION).
        """
        try:
            msg = self._codec.decode(data)
        except RemoteProtocolError as exc:
            return self._on_bad(exc, peer, now)
        t = msg.msg_type
        if not t.is_request:
            self.stats.record(RejectCategory.WRONG_DIRECTION)
            return [Rejected(RejectCategory.WRONG_DIRECTION, f"{t.name} from a client", peer)]
        obs = self._observers.get(peer)
        if obs is not None and msg.session_id == obs.session_id:
            obs.last_rx = now
        if t == MessageType.SET_MOTOR_REFS:
            return self._on_refs(msg.body, msg.seq, msg.session_id, peer, now)
        if obs is not None and (self._ctl is None or self._ctl.peer != peer):
            return self._on_observer_request(obs, t, msg.body, msg.seq, msg.session_id,
                                             hash(data), now)
        return self._on_request(t, msg.body, msg.seq, msg.session_id, hash(data), peer, now)

    def _on_bad(self, exc: RemoteProtocolError, peer: Peer,
                now: float) -> list[Datagram | Event]:
        out: list[Datagram | Event] = [Rejected(RejectCategory(exc.category), exc.detail, peer)]
        if exc.seq is None or exc.msg_type is None:
            return out
        try:
            cmd = MessageType(exc.msg_type)
        except ValueError:
            return out
        ctl = self._ctl
        from_ctl = ctl is not None and ctl.peer == peer
        if cmd == MessageType.SET_MOTOR_REFS:
            if from_ctl:
                out.extend(self._ref_rejected(f"malformed references: {exc.detail}", now))
            return out
        if not cmd.is_request or not (from_ctl or cmd == MessageType.CONNECT):
            return out
        if exc.category == RejectCategory.BAD_VERSION:
            status, reason = Status.UNSUPPORTED_VERSION, (
                f"{exc.detail}; this server speaks version {PROTOCOL_VERSION}")
        elif exc.category in _SCHEMA_CATEGORIES:
            status, reason = Status.BAD_REQUEST, exc.detail
        else:
            return out
        sid = ctl.session_id if (from_ctl and ctl is not None) else 0
        out.append(Datagram(peer, self._reply_bytes(exc.seq, cmd, status, reason, sid, now)))
        return out

    def _nack_now(self, peer: Peer, seq: int, cmd: MessageType, status: Status, reason: str,
                  sid: int, now: float) -> list[Datagram | Event]:
        return [Datagram(peer, self._reply_bytes(seq, cmd, status, reason, sid, now))]

    def _on_request(self, cmd: MessageType, body: Any, seq: int, sid: int, digest: int,
                    peer: Peer, now: float) -> list[Datagram | Event]:
        ctl = self._ctl
        if ctl is None or ctl.peer != peer:
            closed = self._closed.get(peer)
            if closed is not None and seq in closed.cache:
                return self._from_cache(closed, closed.cache[seq], digest, peer)
            if cmd == MessageType.CONNECT:
                return self._on_connect(body, seq, digest, peer, now)
            if cmd == MessageType.TAKEOVER:
                return self._on_takeover(body, seq, digest, peer, now)
            self.stats.record(RejectCategory.NOT_CONTROLLER)
            why = ("another client is the controller" if ctl is not None
                   else "not connected: send CONNECT first")
            return self._nack_now(peer, seq, cmd, Status.NOT_CONTROLLER, why, 0, now)
        entry = ctl.cache.get(seq)
        if entry is not None:
            return self._from_cache(ctl, entry, digest, peer)
        if not seq_after(seq, ctl.floor):
            self.stats.record(RejectCategory.STALE)
            return [Rejected(RejectCategory.STALE, f"request {seq} is older than the "
                                                   "reply cache", peer)]
        if cmd in _SESSION_OPENERS:
            return self._refuse_own_connect(ctl, cmd, seq, now)
        if sid != ctl.session_id:
            self.stats.record(RejectCategory.BAD_SESSION)
            return self._nack_now(peer, seq, cmd, Status.BAD_SESSION,
                                  f"session {sid} is not the current one", 0, now)
        return self._dispatch(ctl, cmd, body, seq, digest, now)

    def _refuse_own_connect(self, ctl: _PeerSession, cmd: MessageType, seq: int,
                            now: float) -> list[Datagram | Event]:
        """A new CONNECT from the controller's own address while its session exists.

        It is answered but NOT cached and does not move the receive sequence: without a
        key anyone can send datagrams that look as if they came from the controller, and
        a stream of such CONNECTs with fresh sequence numbers would otherwise evict the
        controller's reply cache (its retransmissions would go unanswered, then be
        dropped as stale) and push ``rx_seq`` forward. The controller's own retransmission
        of the CONNECT that opened the session is answered from the cache before this.
        """
        allowed: tuple[ServerState, ...] = ()
        if cmd == MessageType.TAKEOVER:
            status, reason = Status.NOT_ALLOWED, (
                "TAKEOVER from the controller itself: this address already holds the "
                "controlling session")
        elif ctl.connected:
            state = self._state
            allowed = allowed_states(SERVER_TABLE, _SERVER_EVENT[cmd])
            where = ", ".join(st.name for st in allowed)
            status, reason = Status.WRONG_STATE, (
                f"{cmd.name} is not allowed in state {state.name} (allowed in: {where}): "
                "this address already holds the controlling session; DISCONNECT first")
        else:
            status, reason = Status.IN_PROGRESS, (
                f"{cmd.name} from this address is already being handled")
        return [Datagram(ctl.peer, self._reply_bytes(seq, cmd, status, reason, 0, now, None,
                                                     allowed))]

    def _on_observer_request(self, obs: _PeerSession, cmd: MessageType, body: Any, seq: int,
                             sid: int, digest: int, now: float) -> list[Datagram | Event]:
        """A request from an observer: answered here, never by the handler."""
        peer = obs.peer
        entry = obs.cache.get(seq)
        if entry is not None:
            return self._from_cache(obs, entry, digest, peer)
        if cmd == MessageType.CONNECT:  # a new session replaces the old one
            out: list[Datagram | Event] = []
            self._drop_observer(obs, "reconnected", out)
            self._closed.pop(peer, None)
            out.extend(self._on_connect(body, seq, digest, peer, now))
            return out
        if cmd == MessageType.TAKEOVER:  # the observer asks to become the controller
            return self._on_takeover(body, seq, digest, peer, now, observer=obs)
        if sid != obs.session_id:
            self.stats.record(RejectCategory.BAD_SESSION)
            return self._nack_now(peer, seq, cmd, Status.BAD_SESSION,
                                  f"session {sid} is not the current one", 0, now)
        if cmd in _OBSERVER_READS:
            return self._observer_read(obs, cmd, body, seq, digest, now)
        if cmd not in _OBSERVER_COMMANDS:
            self.stats.record(RejectCategory.NOT_CONTROLLER)
            return [Rejected(RejectCategory.NOT_CONTROLLER, f"{cmd.name} from an observer",
                             peer),
                    *self._nack_now(peer, seq, cmd, Status.NOT_CONTROLLER,
                                    f"an observer may not send {cmd.name} (only PING, "
                                    "GET_SERVER_STATUS, GET_SLAVES_DESCRIPTION, SDO_READ, "
                                    "SDO_INFO, DISCONNECT, TAKEOVER); commands that move "
                                    "or write need control", obs.session_id, now)]
        entry = _Entry(seq, cmd, _SERVER_EVENT[cmd], body, digest)
        self._cache(obs, entry)
        if cmd == MessageType.PING:
            data: Any = PingReply(now)
        elif cmd == MessageType.GET_SERVER_STATUS:
            data = self.status(now)
        else:
            data = None
        entry.reply = self._reply_bytes(seq, cmd, Status.OK, "", obs.session_id, now, data)
        out = [Datagram(peer, entry.reply)]
        if cmd == MessageType.DISCONNECT:
            self._drop_observer(obs, "DISCONNECT", out)
        return out

    def _observer_read(self, obs: _PeerSession, cmd: MessageType, body: Any, seq: int,
                       digest: int, now: float) -> list[Datagram | Event]:
        """A read-only command of an observer: to the handler like the controller's, but
        in any state and without a state change (:meth:`_finish` knows observers)."""
        if not obs.rx_seq or seq_after(seq, obs.rx_seq):
            obs.rx_seq = seq
        entry = _Entry(seq, cmd, _SERVER_EVENT[cmd], body, digest)
        self._cache(obs, entry)
        token = self._next_token
        self._next_token += 1
        entry.token = token
        result = self.handler.handle_command(CommandRequest(
            obs.peer, seq, cmd, body, self._state, now, token, observer=True))
        if result is None:
            entry.deadline = now + self.pending_timeout_s
            self._pending[token] = (obs, entry)
            return []
        return self._finish(obs, entry, result, now)

    def _drop_observer(self, obs: _PeerSession, reason: str,
                       out: list[Datagram | Event]) -> None:
        """End an observer's session; its cache keeps answering retries."""
        if self._observers.get(obs.peer) is not obs:
            return
        for token in [t for t, (p, _) in self._pending.items() if p is obs]:
            del self._pending[token]
        del self._observers[obs.peer]
        self._closed[obs.peer] = obs
        self._closed.move_to_end(obs.peer)
        while len(self._closed) > self.closed_sessions_kept:
            self._closed.popitem(last=False)
        out.append(ObserverDisconnected(obs.peer, obs.session_id, reason))

    def _connect_observer(self, body: Connect, seq: int, digest: int, peer: Peer,
                          now: float) -> list[Datagram | Event]:
        cmd = MessageType.CONNECT
        if len(self._observers) >= self.max_observers:
            return self._nack_now(peer, seq, cmd, Status.BUSY,
                                  f"{len(self._observers)} observers already connected "
                                  f"(at most {self.max_observers})", 0, now)
        sid = self._session_ids() & _MAX_SEQ or 1
        obs = _PeerSession(peer, sid, body.client_name, connected=True, last_rx=now,
                           rx_seq=seq, observer=True)
        self._closed.pop(peer, None)
        self._observers[peer] = obs
        entry = _Entry(seq, cmd, ServerEvent.CONNECT, body, digest)
        self._cache(obs, entry)
        data = ConnectReply(sid, self.server_version[:64], PROTOCOL_VERSION, Role.OBSERVER,
                            self._period_s, self.period_range_s[0], self.period_range_s[1],
                            self.status_period_s, self.simulator)
        entry.reply = self._reply_bytes(seq, cmd, Status.OK, "", sid, now, data)
        return [Datagram(peer, entry.reply), ObserverConnected(peer, sid, body.client_name)]

    def _from_cache(self, ps: _PeerSession, entry: _Entry, digest: int,
                    peer: Peer) -> list[Datagram | Event]:
        if entry.digest != digest:
            self.stats.record(RejectCategory.SEQ_REUSED)
            return [Rejected(RejectCategory.SEQ_REUSED,
                             f"sequence number {entry.seq} reused for different bytes", peer)]
        self.stats.record(RejectCategory.DUPLICATE)
        if entry.reply is None:
            return []  # still being handled: the reply will come
        return [Datagram(peer, entry.reply)]

    def _on_connect(self, body: Connect, seq: int, digest: int, peer: Peer,
                    now: float) -> list[Datagram | Event]:
        cmd = MessageType.CONNECT
        if body.role == Role.OBSERVER:
            return self._connect_observer(body, seq, digest, peer, now)
        if self._ctl is not None:
            name = self._ctl.client_name
            return self._nack_now(peer, seq, cmd, Status.BUSY,
                                  f"the robot is controlled by another client ({name!r})",
                                  0, now)
        if body.role != Role.CONTROLLER:
            return self._nack_now(peer, seq, cmd, Status.NOT_ALLOWED,
                                  f"role {body.role.name} cannot connect here", 0, now)
        return self._new_controller(cmd, body, seq, digest, peer, now)

    def _new_controller(self, cmd: MessageType, body: Connect | Takeover, seq: int,
                        digest: int, peer: Peer, now: float) -> list[Datagram | Event]:
        sid = self._session_ids() & _MAX_SEQ or 1
        self._ctl = _PeerSession(peer, sid, body.client_name)
        self._closed.pop(peer, None)
        return self._dispatch(self._ctl, cmd, body, seq, digest, now)

    def _refuse_takeover(self, body: Takeover, seq: int, digest: int, peer: Peer,
                         status: Status, reason: str, now: float,
                         allowed: tuple[ServerState, ...] = ()) -> list[Datagram | Event]:
        data = self._reply_bytes(seq, MessageType.TAKEOVER, status, reason, 0, now, None,
                                 allowed)
        # a retransmission (or a late duplicate) of this request gets this NACK again: it
        # must never be granted later, once the client has been told it was refused
        refused = self._refused_takeovers
        refused[(peer, seq)] = (digest, data)
        while len(refused) > self.reply_cache_size:
            refused.popitem(last=False)
        return [Datagram(peer, data), TakeoverRefused(peer, body.client_name, status,
                                                      reason)]

    def _on_takeover(self, body: Takeover, seq: int, digest: int, peer: Peer, now: float,
                     observer: _PeerSession | None = None) -> list[Datagram | Event]:
        """TAKEOVER from a client that is not the controller. A refusal is remembered
        per (peer, seq): its retransmissions get the same NACK and are never granted
        later; a grant is cached in the new controller's reply cache like a CONNECT."""
        cmd = MessageType.TAKEOVER
        earlier = self._refused_takeovers.get((peer, seq))
        if earlier is not None:  # decided already: refused
            if earlier[0] != digest:
                self.stats.record(RejectCategory.SEQ_REUSED)
                return [Rejected(RejectCategory.SEQ_REUSED,
                                 f"sequence number {seq} reused for different bytes", peer)]
            self.stats.record(RejectCategory.DUPLICATE)
            return [Datagram(peer, earlier[1])]
        if not self.allow_takeover:
            return self._refuse_takeover(body, seq, digest, peer, Status.NOT_ALLOWED,
                                         "this server does not grant TAKEOVER (it was "
                                         "started with takeovers refused)", now)
        lo, hi = self.period_range_s
        if not lo <= body.period_s <= hi:
            return self._refuse_takeover(
                body, seq, digest, peer, Status.OUT_OF_RANGE,
                f"period {body.period_s * 1e3:.3f} ms outside {lo * 1e3:.2f}–"
                f"{hi * 1e3:.2f} ms ({1 / hi:.0f}–{1 / lo:.0f} Hz)", now)
        ctl = self._ctl
        state = self._state
        if ctl is not None:
            who = f"{ctl.client_name!r} ({_peer_text(ctl.peer)})"
            if (state, ServerEvent.TAKEOVER) not in SERVER_TABLE:
                allowed = allowed_states(SERVER_TABLE, ServerEvent.TAKEOVER)
                return self._refuse_takeover(
                    body, seq, digest, peer, Status.WRONG_STATE,
                    f"TAKEOVER is not allowed in state {state.name} (allowed in: "
                    f"{', '.join(s.name for s in allowed)}): the motors of {who} are "
                    "running; it must stop them first", now, allowed)
            running = [e.cmd.name for ps, e in self._pending.values() if ps is ctl]
            if running or not ctl.connected:
                what = running[0] if running else "CONNECT"
                return self._refuse_takeover(
                    body, seq, digest, peer, Status.IN_PROGRESS,
                    f"TAKEOVER refused: the {what} of {who} is still running", now)
        out: list[Datagram | Event] = []
        if observer is not None:
            self._drop_observer(observer, "became the controller (TAKEOVER)", out)
        if ctl is not None:
            detail = (f"control taken over by {body.client_name!r} from {_peer_text(peer)}"
                      f" in state {state.name}: this session has ended")
            out.extend(self.stream(SafetyEvent(
                SafetyCause.CONTROL_TAKEN_OVER, SafetyAction.NONE, state, 0, 0,
                detail[:512], {}), now))
            self._close(ctl, f"taken over by {body.client_name!r} ({_peer_text(peer)})", out)
            self.takeovers += 1
            out.append(ControlTakenOver(ctl.peer, ctl.session_id, ctl.client_name, peer,
                                        body.client_name, state))
        out.extend(self._new_controller(cmd, body, seq, digest, peer, now))
        return out

    def _dispatch(self, ps: _PeerSession, cmd: MessageType, body: Any, seq: int, digest: int,
                  now: float) -> list[Datagram | Event]:
        if not ps.rx_seq or seq_after(seq, ps.rx_seq):
            ps.rx_seq = seq
        event = _SERVER_EVENT[cmd]
        entry = _Entry(seq, cmd, event, body, digest)
        self._cache(ps, entry)
        state = self._state
        target = SERVER_TABLE.get((state, event))
        if target is None:
            allowed = allowed_states(SERVER_TABLE, event)
            where = ", ".join(s.name for s in allowed)
            return self._finish(ps, entry, CommandResult.nack(
                Status.WRONG_STATE, f"{cmd.name} is not allowed in state {state.name} "
                                    f"(allowed in: {where})"), now, allowed)
        entry.changes_state = target != state
        if entry.changes_state and self._busy is not None and event not in _NEVER_BLOCKED:
            return self._finish(ps, entry, CommandResult.nack(
                Status.IN_PROGRESS, "another state-changing command is still running"), now)
        result = self._protocol_level(entry, now)
        if result is None:
            token = self._next_token
            self._next_token += 1
            entry.token = token
            result = self.handler.handle_command(CommandRequest(
                ps.peer, seq, cmd, body, state, now, token))
            if result is None:
                entry.deadline = now + self.pending_timeout_s
                self._pending[token] = (ps, entry)
                if entry.changes_state:
                    self._busy = token
                return []
        return self._finish(ps, entry, result, now)

    def _protocol_level(self, entry: _Entry, now: float) -> CommandResult | None:
        """Commands (or refusals) the session answers without the handler."""
        cmd, body = entry.cmd, entry.body
        if cmd == MessageType.PING:
            return CommandResult.ok(PingReply(now))
        if cmd == MessageType.GET_SERVER_STATUS:
            if self.figures_now is not None:  # counters as of the request, not the beat
                self._figures = self.figures_now()
            return CommandResult.ok(self.status(now))
        if cmd == MessageType.QUIT_SERVER and not self.allow_quit:
            return CommandResult.nack(Status.NOT_ALLOWED,
                                      "the server was not started with quit allowed")
        if isinstance(body, (Connect, SetPeriod, Takeover)):
            lo, hi = self.period_range_s
            if not lo <= body.period_s <= hi:
                return CommandResult.nack(
                    Status.OUT_OF_RANGE,
                    f"period {body.period_s * 1e3:.3f} ms outside {lo * 1e3:.2f}–"
                    f"{hi * 1e3:.2f} ms ({1 / hi:.0f}–{1 / lo:.0f} Hz)")
        return None

    def _cache(self, ps: _PeerSession, entry: _Entry) -> None:
        ps.cache[entry.seq] = entry
        while len(ps.cache) > self.reply_cache_size:
            seq, old = ps.cache.popitem(last=False)
            if old.reply is None:  # still running: keep it, evict the next one
                ps.cache[seq] = old
                if all(e.reply is None for e in ps.cache.values()):
                    break
                continue
            if seq_after(seq, ps.floor):
                ps.floor = seq

    def _finish(self, ps: _PeerSession, entry: _Entry, result: CommandResult, now: float,
                allowed: tuple[ServerState, ...] = ()) -> list[Datagram | Event]:
        """Apply an ACK's transition, build and cache the reply bytes."""
        out: list[Datagram | Event] = []
        status, reason, data = result.status, result.reason, result.data
        cmd, event = entry.cmd, entry.event
        if ps.observer:  # a read: no transition, no session change
            entry.reply = self._reply_bytes(entry.seq, cmd, status, reason, ps.session_id,
                                            now, data)
            return [Datagram(ps.peer, entry.reply)]
        if self._busy == entry.token and entry.token:
            self._busy = None
        if status == Status.OK:
            target = SERVER_TABLE.get((self._state, event))
            if target is None:  # the state moved while the handler worked
                status, reason, data = Status.WRONG_STATE, (
                    f"the state changed to {self._state.name} while {cmd.name} ran"), None
                allowed = allowed_states(SERVER_TABLE, event)
            else:
                if cmd in _SESSION_OPENERS:
                    self._period_s = entry.body.period_s
                    data = ConnectReply(ps.session_id, self.server_version[:64],
                                        PROTOCOL_VERSION, Role.CONTROLLER, self._period_s,
                                        self.period_range_s[0], self.period_range_s[1],
                                        self.status_period_s, self.simulator)
                    ps.connected = True
                    out.append(ClientConnected(ps.peer, ps.session_id, ps.client_name))
                elif cmd == MessageType.SET_PERIOD:
                    self._period_s = entry.body.period_s
                self._move(event, out)
        elif status == Status.SAFETY_STOP and data is not None:
            data = None
        # a refused CONNECT/TAKEOVER opened no session: its NACK carries session id 0
        # (docs/protocol.md section 3), never the id the session would have had
        opened = status == Status.OK or cmd not in _SESSION_OPENERS
        entry.reply = self._reply_bytes(entry.seq, cmd, status, reason,
                                        ps.session_id if opened else 0, now, data, allowed)
        out.insert(0, Datagram(ps.peer, entry.reply))
        if ps is self._ctl and (
                (self._state == ServerState.IDLE
                 and (cmd not in _SESSION_OPENERS or status != Status.OK))
                or (cmd == MessageType.TAKEOVER and status != Status.OK)):
            self._close(ps, f"{cmd.name} ({status.name})", out)
            if status == Status.OK and cmd == MessageType.QUIT_SERVER:
                out.append(QuitRequested(ps.peer))
        return out

    def _move(self, event: ServerEvent, out: list[Datagram | Event]) -> None:
        old = self._state
        new = transition(SERVER_TABLE, old, event)
        if new != old:
            self._state = new
            out.append(StateChanged(old, new, event))

    def _close(self, ps: _PeerSession, reason: str, out: list[Datagram | Event]) -> None:
        """End the controller's session; its cache keeps answering retries."""
        if self._ctl is ps:
            self._ctl = None
        for token in [t for t, (p, _) in self._pending.items() if p is ps]:
            del self._pending[token]
        self._busy = None
        self._closed[ps.peer] = ps
        self._closed.move_to_end(ps.peer)
        while len(self._closed) > self.closed_sessions_kept:
            self._closed.popitem(last=False)
        if ps.connected:  # not a refused CONNECT
            out.append(ClientDisconnected(ps.peer, ps.session_id, reason))

    def complete(self, token: int, result: CommandResult, now: float) -> list[Datagram | Event]:
        """Answer a command the handler left pending. Unknown tokens (the session ended,
        already timed out) are ignored."""
        found = self._pending.pop(token, None)
        if found is None:
            return []
        ps, entry = found
        return self._finish(ps, entry, result, now)

    def reference_refused(self, detail: str, now: float) -> list[Datagram | Event]:
        """A reference the session accepted and the robot side refused later (the
        server's realtime process validates them): counted and reported like the
        session's own refusals (a REF_REJECTED safety event, rate-limited)."""
        return self._ref_rejected(detail, now)

    def _ref_rejected(self, detail: str, now: float) -> list[Datagram | Event]:
        self.refs_rejected += 1
        if now - self._last_ref_report < self.ref_reject_report_interval_s:
            return []
        self._last_ref_report = now
        ev = SafetyEvent(SafetyCause.REF_REJECTED, SafetyAction.REFERENCE_DROPPED,
                         self._state, 0, 0, detail[:512],
                         {"refs_rejected": float(self.refs_rejected)})
        return list(self.stream(ev, now))

    def _on_refs(self, refs: SetMotorRefs, seq: int, sid: int, peer: Peer,
                 now: float) -> list[Datagram | Event]:
        ps = self._ctl
        if ps is None or ps.peer != peer:
            self.stats.record(RejectCategory.NOT_CONTROLLER)
            return [Rejected(RejectCategory.NOT_CONTROLLER, "references from a non-controller",
                             peer)]
        if sid != ps.session_id:
            self.stats.record(RejectCategory.BAD_SESSION)
            return [Rejected(RejectCategory.BAD_SESSION, f"references for session {sid}", peer)]
        if not seq_after(seq, ps.last_ref_seq):
            cat = RejectCategory.DUPLICATE if seq == ps.last_ref_seq else RejectCategory.STALE
            self.stats.record(cat)
            return [Rejected(cat, f"reference {seq} is not after the last applied "
                                  f"{ps.last_ref_seq}", peer)]
        ps.last_ref_seq = seq
        if not ps.rx_seq or seq_after(seq, ps.rx_seq):
            ps.rx_seq = seq
        event = ServerEvent.REFS_MULTI if refs.flags == RefFlag.MULTI_REF else \
            ServerEvent.REFS_LAST
        state = self._state
        target = SERVER_TABLE.get((state, event))
        if target is None:
            return self._ref_rejected(f"references are not accepted in state {state.name} "
                                      "(allowed in: MOTORS_STARTED, MOTORS_CONTROLLED)", now)
        problem = self.handler.handle_references(refs, peer, now)
        if problem is not None:
            return self._ref_rejected(problem, now)
        if target == state:
            return []
        out: list[Datagram | Event] = []
        self._move(event, out)
        return out

    # -- internal events and timers --------------------------------------------------

    def fire(self, event: ServerEvent, now: float, reason: str = "") -> list[Datagram | Event]:
        """Apply an internal event (SAFETY_STOP after the recovery, CLIENT_LOST).

        :raises IllegalTransition: the event is not allowed in the current state.
        """
        if event not in (ServerEvent.SAFETY_STOP, ServerEvent.CLIENT_LOST):
            raise ValueError(f"{event.name} is not an internal event")
        out: list[Datagram | Event] = []
        self._move(event, out)
        if event == ServerEvent.CLIENT_LOST and self._ctl is not None:
            self._close(self._ctl, reason or "client lost", out)
        return out

    def next_deadline(self) -> float | None:
        """When :meth:`poll` must run next (None: nothing timed)."""
        times = [e.deadline for _, e in self._pending.values()]
        times.extend(o.last_rx + self.observer_timeout_s for o in self._observers.values())
        return min(times, default=None)

    def poll(self, now: float) -> list[Datagram | Event]:
        """NACK TIMEOUT for commands the handler did not complete in time; drop observers
        silent for ``observer_timeout_s``."""
        out: list[Datagram | Event] = []
        for obs in list(self._observers.values()):
            silent = now - obs.last_rx
            if silent >= self.observer_timeout_s:
                self._drop_observer(obs, f"observer silent for {silent:.1f} s", out)
        for token, (_ps, entry) in list(self._pending.items()):
            if now >= entry.deadline:
                out.extend(self.complete(token, CommandResult.nack(
                    Status.TIMEOUT, f"{entry.cmd.name} did not complete within "
                                    f"{self.pending_timeout_s:.1f} s"), now))
        return out


def _peer_text(peer: Peer) -> str:
    """``host:port`` of a peer address (or its repr)."""
    try:
        return f"{peer[0]}:{peer[1]}"  # type: ignore[index]
    except (TypeError, IndexError, KeyError):
        return str(peer)
