"""Client and server state machines of the MARM protocol: the ONLY place transitions live.

Theory of operation
-------------------
Each machine is an ``IntEnum`` of states, an ``IntEnum`` of events and ONE transition
table ``{(state, event): next_state}``. A pair missing from the table is illegal:
:func:`transition` raises :class:`~marmctl.errors.IllegalTransition` and the caller keeps
its state (the function is pure; it never mutates anything). An entry whose next state
equals the current one means "allowed here, changes nothing" (PING, SDO read, ...), so the
same table answers both "may I?" and "where to?".

Server (paper figure 4). ``IDLE`` waits for a CONNECT; ``CONNECTED`` is "server ready";
GET_SLAVES_DESCRIPTION leads to ``SLAVES_DESCRIBED`` and starts the telemetry streams;
START_MOTORS leads to the operative states ``MOTORS_STARTED``; the first reference with
MULTI_REF to ``MOTORS_CONTROLLED``; LAST_REF back to ``MOTORS_STARTED``; STOP_MOTORS to
``MOTORS_STOPPED``, from where motors can be started again; DISCONNECT returns to
``IDLE`` from every connected state. SDO write is allowed only before the operative
states or in ``MOTORS_STOPPED``; SDO read in every connected state. TAKEOVER (another
client replaces the controller) is allowed wherever the motors are not started and keeps
the state (from ``IDLE`` it is a CONNECT). Two internal events come from the server
itself, not from a message: ``SAFETY_STOP`` (comm break, rate
degradation: brakes engaged, actuators idle, ``MOTORS_STOPPED``) and ``CLIENT_LOST``
(the server drops the controlling client: ``IDLE``).

Client (paper figure 5). Command events fire when the server ACKs the command (the
client only *checks* the table before sending); reference events fire when the client
sends a reference. ``STATUS_TIMEOUT`` (no server status for 1.5 s) leads to
``NOT_ALIVE``; ``SYNC_*`` events follow the state the server reports in its status once
that status has seen everything the client sent (see :mod:`marmctl.protocol.session`),
so a client that missed an ACK or a safety stop catches up, and a NOT_ALIVE client
recovers when the status resumes. ``RESET`` abandons the session locally.

The Mermaid diagrams and the full matrices in ``docs/protocol.md`` are generated from the
tables below (:func:`render_markdown`); a test fails when the document is stale.
"""

from __future__ import annotations

from collections.abc import Mapping
from enum import IntEnum
from typing import TypeVar

from marmctl.errors import IllegalTransition

__all__ = [
    "CLIENT_TABLE",
    "SERVER_TABLE",
    "ClientEvent",
    "ClientState",
    "ServerEvent",
    "ServerState",
    "allowed_states",
    "client_state_for",
    "is_allowed",
    "mermaid",
    "render_markdown",
    "sync_event_for",
    "transition",
]


class ServerState(IntEnum):
    """Server state (figure 4); the value is what SERVER_STATUS and REPLY carry."""

    IDLE = 0
    CONNECTED = 1  #: "server ready": a controlling client is connected
    SLAVES_DESCRIBED = 2  #: slaves described, telemetry streaming
    MOTORS_STARTED = 3
    MOTORS_CONTROLLED = 4  #: references with MULTI_REF are being applied
    MOTORS_STOPPED = 5


class ClientState(IntEnum):
    """Client state (figure 5). Each state has the name of the server state it mirrors
    (figure 5's "Slaves Mapped" is ``SLAVES_DESCRIBED``), so that prompts, errors and
    documents use one name per state."""

    IDLE = 0
    CONNECTED = 1  #: "client ready"
    SLAVES_DESCRIBED = 2  #: figure 5's "Slaves Mapped"
    MOTORS_STARTED = 3
    MOTORS_CONTROLLED = 4
    MOTORS_STOPPED = 5
    NOT_ALIVE = 6  #: no server status for ``not_alive_after_s`` (1.5 s)


class ServerEvent(IntEnum):
    """What moves the server: one event per command (the value is the command's
    :class:`~marmctl.protocol.messages.MessageType` value), the two reference flavours and
    the server's internal events (values >= 0x100: never on the wire)."""

    CONNECT = 0x01
    DISCONNECT = 0x02
    QUIT_SERVER = 0x03
    PING = 0x04
    GET_SERVER_STATUS = 0x05
    SET_PERIOD = 0x06
    GET_SLAVES_DESCRIPTION = 0x07
    START_MOTORS = 0x08
    STOP_MOTORS = 0x09
    RELEASE_BRAKES = 0x0A
    ENGAGE_BRAKES = 0x0B
    SET_GAINS = 0x0C
    SDO_READ = 0x0E
    SDO_WRITE = 0x0F
    SDO_INFO = 0x10
    SET_LEDS = 0x11
    TAKEOVER = 0x12
    RESET_FAULTS = 0x13
    INJECT_FAULT = 0x3F  #: simulator only
    REFS_MULTI = 0x0D  #: SET_MOTOR_REFS with MULTI_REF
    REFS_LAST = 0x10D  #: SET_MOTOR_REFS with LAST_REF
    SAFETY_STOP = 0x200  #: internal: a safety check ran the recovery
    CLIENT_LOST = 0x201  #: internal: the server dropped the controlling client


class ClientEvent(IntEnum):
    """What moves the client: command ACKs (same values as the server's command events),
    references sent, the status watchdog, status synchronisation and a local reset."""

    CONNECT = 0x01
    DISCONNECT = 0x02
    QUIT_SERVER = 0x03
    PING = 0x04
    GET_SERVER_STATUS = 0x05
    SET_PERIOD = 0x06
    GET_SLAVES_DESCRIPTION = 0x07
    START_MOTORS = 0x08
    STOP_MOTORS = 0x09
    RELEASE_BRAKES = 0x0A
    ENGAGE_BRAKES = 0x0B
    SET_GAINS = 0x0C
    SDO_READ = 0x0E
    SDO_WRITE = 0x0F
    SDO_INFO = 0x10
    SET_LEDS = 0x11
    TAKEOVER = 0x12
    RESET_FAULTS = 0x13
    INJECT_FAULT = 0x3F
    REFS_MULTI = 0x0D
    REFS_LAST = 0x10D
    STATUS_TIMEOUT = 0x300  #: no server status for not_alive_after_s
    SYNC_IDLE = 0x310  #: the server reports IDLE
    SYNC_CONNECTED = 0x311
    SYNC_SLAVES_DESCRIBED = 0x312
    SYNC_MOTORS_STARTED = 0x313
    SYNC_MOTORS_CONTROLLED = 0x314
    SYNC_MOTORS_STOPPED = 0x315
    RESET = 0x3FF  #: abandon the session locally (server gone)


S = ServerState
SE = ServerEvent
_S_CONNECTED = (S.CONNECTED, S.SLAVES_DESCRIBED, S.MOTORS_STARTED, S.MOTORS_CONTROLLED,
                S.MOTORS_STOPPED)
_S_NOT_OPERATIVE = (S.CONNECTED, S.SLAVES_DESCRIBED, S.MOTORS_STOPPED)
_S_MOTORS_ON = (S.MOTORS_STARTED, S.MOTORS_CONTROLLED)


def _stay(states: tuple[ServerState, ...], event: ServerEvent) -> dict[
        tuple[ServerState, ServerEvent], ServerState]:
    return {(s, event): s for s in states}


#: The server table of figure 4: ``(state, event) -> next state``.
SERVER_TABLE: Mapping[tuple[ServerState, ServerEvent], ServerState] = {
    (S.IDLE, SE.CONNECT): S.CONNECTED,
    # another client replaces the controller, never while the motors are started
    (S.IDLE, SE.TAKEOVER): S.CONNECTED,
    **_stay(_S_NOT_OPERATIVE, SE.TAKEOVER),
    **{(s, SE.DISCONNECT): S.IDLE for s in _S_CONNECTED},
    # Quitting the server remotely is refused while motors are on (and unless the server
    # was started with the flag that allows it at all).
    **{(s, SE.QUIT_SERVER): S.IDLE for s in _S_NOT_OPERATIVE},
    **_stay(_S_CONNECTED, SE.PING),
    **_stay(_S_CONNECTED, SE.GET_SERVER_STATUS),
    **_stay((S.CONNECTED, S.SLAVES_DESCRIBED, S.MOTORS_STARTED, S.MOTORS_STOPPED),
            SE.SET_PERIOD),
    (S.CONNECTED, SE.GET_SLAVES_DESCRIPTION): S.SLAVES_DESCRIBED,
    **_stay(_S_CONNECTED[1:], SE.GET_SLAVES_DESCRIPTION),
    (S.SLAVES_DESCRIBED, SE.START_MOTORS): S.MOTORS_STARTED,
    (S.MOTORS_STOPPED, SE.START_MOTORS): S.MOTORS_STARTED,
    (S.MOTORS_STARTED, SE.STOP_MOTORS): S.MOTORS_STOPPED,
    (S.MOTORS_CONTROLLED, SE.STOP_MOTORS): S.MOTORS_STOPPED,
    **_stay(_S_MOTORS_ON, SE.RELEASE_BRAKES),
    **_stay((*_S_MOTORS_ON, S.MOTORS_STOPPED), SE.ENGAGE_BRAKES),
    **_stay(_S_MOTORS_ON, SE.SET_GAINS),
    (S.MOTORS_STARTED, SE.REFS_MULTI): S.MOTORS_CONTROLLED,
    (S.MOTORS_CONTROLLED, SE.REFS_MULTI): S.MOTORS_CONTROLLED,
    (S.MOTORS_STARTED, SE.REFS_LAST): S.MOTORS_STARTED,
    (S.MOTORS_CONTROLLED, SE.REFS_LAST): S.MOTORS_STARTED,
    **_stay(_S_CONNECTED, SE.SDO_READ),
    **_stay(_S_NOT_OPERATIVE, SE.SDO_WRITE),
    **_stay(_S_CONNECTED, SE.SDO_INFO),
    **_stay(_S_CONNECTED, SE.SET_LEDS),
    # a fault reset needs the drives described and never runs under a running controller
    **_stay((S.SLAVES_DESCRIBED, S.MOTORS_STOPPED), SE.RESET_FAULTS),
    # the safety reaction to the fault (SAFETY_STOP) is a transition of its own
    **_stay(_S_CONNECTED, SE.INJECT_FAULT),
    (S.MOTORS_STARTED, SE.SAFETY_STOP): S.MOTORS_STOPPED,
    (S.MOTORS_CONTROLLED, SE.SAFETY_STOP): S.MOTORS_STOPPED,
    **{(s, SE.CLIENT_LOST): S.IDLE for s in _S_CONNECTED},
}

C = ClientState
CE = ClientEvent
_C_CONNECTED = (C.CONNECTED, C.SLAVES_DESCRIBED, C.MOTORS_STARTED, C.MOTORS_CONTROLLED,
                C.MOTORS_STOPPED)
_C_NOT_OPERATIVE = (C.CONNECTED, C.SLAVES_DESCRIBED, C.MOTORS_STOPPED)
_C_MOTORS_ON = (C.MOTORS_STARTED, C.MOTORS_CONTROLLED)

#: server state -> the client state that mirrors it
_MIRROR: Mapping[ServerState, ClientState] = {
    S.IDLE: C.IDLE,
    S.CONNECTED: C.CONNECTED,
    S.SLAVES_DESCRIBED: C.SLAVES_DESCRIBED,
    S.MOTORS_STARTED: C.MOTORS_STARTED,
    S.MOTORS_CONTROLLED: C.MOTORS_CONTROLLED,
    S.MOTORS_STOPPED: C.MOTORS_STOPPED,
}
_SYNC: Mapping[ServerState, ClientEvent] = {
    S.IDLE: CE.SYNC_IDLE,
    S.CONNECTED: CE.SYNC_CONNECTED,
    S.SLAVES_DESCRIBED: CE.SYNC_SLAVES_DESCRIBED,
    S.MOTORS_STARTED: CE.SYNC_MOTORS_STARTED,
    S.MOTORS_CONTROLLED: CE.SYNC_MOTORS_CONTROLLED,
    S.MOTORS_STOPPED: CE.SYNC_MOTORS_STOPPED,
}


def _cstay(states: tuple[ClientState, ...], event: ClientEvent) -> dict[
        tuple[ClientState, ClientEvent], ClientState]:
    return {(s, event): s for s in states}


#: The client table of figure 5: ``(state, event) -> next state``.
CLIENT_TABLE: Mapping[tuple[ClientState, ClientEvent], ClientState] = {
    (C.IDLE, CE.CONNECT): C.CONNECTED,
    # reconnect after the server restarted (it no longer knows our session)
    (C.NOT_ALIVE, CE.CONNECT): C.CONNECTED,
    # a new client takes control (IDLE), or an observer client becomes the controller
    # (CONNECTED: observers stay there); a controller's own TAKEOVER is refused by the
    # server, the states are listed so that the table mirrors the server's
    (C.IDLE, CE.TAKEOVER): C.CONNECTED,
    **_cstay(_C_NOT_OPERATIVE, CE.TAKEOVER),
    **{(s, CE.DISCONNECT): C.IDLE for s in (*_C_CONNECTED, C.NOT_ALIVE)},
    **{(s, CE.QUIT_SERVER): C.IDLE for s in _C_NOT_OPERATIVE},
    **_cstay((*_C_CONNECTED, C.NOT_ALIVE), CE.PING),
    **_cstay((*_C_CONNECTED, C.NOT_ALIVE), CE.GET_SERVER_STATUS),
    **_cstay((C.CONNECTED, C.SLAVES_DESCRIBED, C.MOTORS_STARTED, C.MOTORS_STOPPED),
             CE.SET_PERIOD),
    (C.CONNECTED, CE.GET_SLAVES_DESCRIPTION): C.SLAVES_DESCRIBED,
    **_cstay(_C_CONNECTED[1:], CE.GET_SLAVES_DESCRIPTION),
    (C.SLAVES_DESCRIBED, CE.START_MOTORS): C.MOTORS_STARTED,
    (C.MOTORS_STOPPED, CE.START_MOTORS): C.MOTORS_STARTED,
    (C.MOTORS_STARTED, CE.STOP_MOTORS): C.MOTORS_STOPPED,
    (C.MOTORS_CONTROLLED, CE.STOP_MOTORS): C.MOTORS_STOPPED,
    **_cstay(_C_MOTORS_ON, CE.RELEASE_BRAKES),
    **_cstay((*_C_MOTORS_ON, C.MOTORS_STOPPED), CE.ENGAGE_BRAKES),
    **_cstay(_C_MOTORS_ON, CE.SET_GAINS),
    (C.MOTORS_STARTED, CE.REFS_MULTI): C.MOTORS_CONTROLLED,
    (C.MOTORS_CONTROLLED, CE.REFS_MULTI): C.MOTORS_CONTROLLED,
    (C.MOTORS_STARTED, CE.REFS_LAST): C.MOTORS_STARTED,
    (C.MOTORS_CONTROLLED, CE.REFS_LAST): C.MOTORS_STARTED,
    **_cstay(_C_CONNECTED, CE.SDO_READ),
    **_cstay(_C_NOT_OPERATIVE, CE.SDO_WRITE),
    **_cstay(_C_CONNECTED, CE.SDO_INFO),
    **_cstay(_C_CONNECTED, CE.SET_LEDS),
    **_cstay((C.SLAVES_DESCRIBED, C.MOTORS_STOPPED), CE.RESET_FAULTS),
    **_cstay(_C_CONNECTED, CE.INJECT_FAULT),
    **{(s, CE.STATUS_TIMEOUT): C.NOT_ALIVE for s in _C_CONNECTED},
    **{
        (s, _SYNC[server]): client
        for s in (*_C_CONNECTED, C.NOT_ALIVE)
        for server, client in _MIRROR.items()
    },
    **{(s, CE.RESET): C.IDLE for s in ClientState},
}

del S, SE, C, CE

St = TypeVar("St", bound=IntEnum)
Ev = TypeVar("Ev", bound=IntEnum)


def transition(
    table: Mapping[tuple[St, Ev], St], state: St, event: Ev
) -> St:
    """The state ``event`` leads to from ``state`` according to ``table``.

    Pure: nothing changes; the caller assigns the result.

    :raises IllegalTransition: the pair is not in the table (it names the states where
        the event is allowed).
    """
    try:
        return table[(state, event)]
    except KeyError:
        raise IllegalTransition(state, event, allowed_states(table, event)) from None


def is_allowed(
    table: Mapping[tuple[St, Ev], St], state: St, event: Ev
) -> bool:
    """True when ``event`` is legal in ``state``."""
    return (state, event) in table


def allowed_states(
    table: Mapping[tuple[St, Ev], St], event: Ev
) -> tuple[St, ...]:
    """The states where ``event`` is legal, in enum order."""
    return tuple(sorted({s for (s, e) in table if e == event}))


def client_state_for(server_state: ServerState) -> ClientState:
    """The client state that mirrors a server state."""
    return _MIRROR[server_state]


def sync_event_for(server_state: ServerState) -> ClientEvent:
    """The SYNC event that brings the client to the mirror of ``server_state``."""
    return _SYNC[server_state]


# --- documentation -------------------------------------------------------------------


def mermaid(
    table: Mapping[tuple[St, Ev], St], *, initial: St, skip: frozenset[Ev] = frozenset()
) -> str:
    """The state-changing part of ``table`` as a Mermaid ``stateDiagram-v2``.

    Self-loops (allowed, state unchanged) are left out: the matrix of
    :func:`render_markdown` lists them. Events in ``skip`` are left out too.
    """
    edges: dict[tuple[St, St], list[str]] = {}
    for (src, ev), dst in table.items():
        if src == dst or ev in skip:
            continue
        edges.setdefault((src, dst), []).append(ev.name)
    state_order = list(type(initial))
    lines = ["stateDiagram-v2", f"    [*] --> {initial.name}"]
    for (src, dst) in sorted(edges, key=lambda p: (state_order.index(p[0]),
                                                    state_order.index(p[1]))):
        label = ", ".join(edges[(src, dst)])
        lines.append(f"    {src.name} --> {dst.name}: {label}")
    return "\n".join(lines)


def _matrix(
    table: Mapping[tuple[St, Ev], St], states: list[St], events: list[Ev]
) -> str:
    head = "| event | " + " | ".join(s.name for s in states) + " |"
    rule = "|---|" + "---|" * len(states)
    rows = [head, rule]
    for ev in events:
        cells = []
        for s in states:
            nxt = table.get((s, ev))
            cells.append("—" if nxt is None else ("=" if nxt == s else f"→ {nxt.name}"))
        rows.append(f"| {ev.name} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def render_markdown() -> str:
    """Both machines as Markdown: a Mermaid diagram and the full matrix each.

    In a matrix, ``=`` means allowed and the state stays, ``→ X`` leads to X, ``—`` is
    illegal (the server answers NACK WRONG_STATE; the client refuses to send).
    """
    client_sync = frozenset(ev for ev in ClientEvent if ev.name.startswith("SYNC_"))
    client_sync_skip = client_sync | {ClientEvent.RESET}
    parts = [
        "### Server state machine (figure 4)",
        "",
        "```mermaid",
        mermaid(SERVER_TABLE, initial=ServerState.IDLE),
        "```",
        "",
        _matrix(SERVER_TABLE, list(ServerState), list(ServerEvent)),
        "",
        "### Client state machine (figure 5)",
        "",
        "SYNC_* events (every connected state and NOT_ALIVE → the mirror of the server's"
        " reported state) and RESET (every state → IDLE) are left out of the diagram;"
        " the matrix has them.",
        "",
        "```mermaid",
        mermaid(CLIENT_TABLE, initial=ClientState.IDLE, skip=client_sync_skip),
        "```",
        "",
        _matrix(CLIENT_TABLE, list(ClientState), list(ClientEvent)),
    ]
    return "\n".join(parts) + "\n"
