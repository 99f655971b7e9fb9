"""Both transition tables walked in full (every event in every state, legal and illegal),
the paper's figures 4 and 5 as paths, and the generated documentation kept current."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import pytest

from marmctl.errors import IllegalTransition, ProtocolError
from marmctl.protocol.messages import MessageType
from marmctl.protocol.states import (
    CLIENT_TABLE,
    SERVER_TABLE,
    ClientEvent,
    ClientState,
    ServerEvent,
    ServerState,
    allowed_states,
    client_state_for,
    is_allowed,
    mermaid,
    render_markdown,
    sync_event_for,
    transition,
)

ROOT = Path(__file__).resolve().parents[2]
S, C = ServerState, ClientState
SE, CE = ServerEvent, ClientEvent


def _walk(table: Any, state: Any, event: Any) -> None:
    before = state
    expected = table.get((state, event))
    if expected is None:
        with pytest.raises(IllegalTransition) as info:
            transition(table, state, event)
        assert isinstance(info.value, ProtocolError)
        assert info.value.state == before and info.value.event == event
        assert info.value.allowed == allowed_states(table, event)
        assert before.name in str(info.value) and event.name in str(info.value)
        assert not is_allowed(table, state, event)
    else:
        assert transition(table, state, event) == expected
        assert is_allowed(table, state, event)
    assert state == before  # pure: nothing mutated


@pytest.mark.parametrize("event", list(ServerEvent), ids=lambda e: e.name)
@pytest.mark.parametrize("state", list(ServerState), ids=lambda s: s.name)
def test_server_table_every_pair(state: ServerState, event: ServerEvent) -> None:
    _walk(SERVER_TABLE, state, event)


@pytest.mark.parametrize("event", list(ClientEvent), ids=lambda e: e.name)
@pytest.mark.parametrize("state", list(ClientState), ids=lambda s: s.name)
def test_client_table_every_pair(state: ClientState, event: ClientEvent) -> None:
    _walk(CLIENT_TABLE, state, event)


def _path(table: Any, start: Any, steps: list[tuple[Any, Any]]) -> None:
    state = start
    for event, expected in steps:
        state = transition(table, state, event)
        assert state == expected, (event, state)


def test_figure_4_server_path() -> None:
    _path(SERVER_TABLE, S.IDLE, [
        (SE.CONNECT, S.CONNECTED), (SE.GET_SLAVES_DESCRIPTION, S.SLAVES_DESCRIBED),
        (SE.START_MOTORS, S.MOTORS_STARTED), (SE.RELEASE_BRAKES, S.MOTORS_STARTED),
        (SE.REFS_MULTI, S.MOTORS_CONTROLLED), (SE.REFS_MULTI, S.MOTORS_CONTROLLED),
        (SE.REFS_LAST, S.MOTORS_STARTED), (SE.ENGAGE_BRAKES, S.MOTORS_STARTED),
        (SE.STOP_MOTORS, S.MOTORS_STOPPED), (SE.SDO_WRITE, S.MOTORS_STOPPED),
        (SE.START_MOTORS, S.MOTORS_STARTED), (SE.STOP_MOTORS, S.MOTORS_STOPPED),
        (SE.DISCONNECT, S.IDLE),
    ])


def test_figure_5_client_path() -> None:
    _path(CLIENT_TABLE, C.IDLE, [
        (CE.CONNECT, C.CONNECTED), (CE.GET_SLAVES_DESCRIPTION, C.SLAVES_DESCRIBED),
        (CE.START_MOTORS, C.MOTORS_STARTED), (CE.REFS_MULTI, C.MOTORS_CONTROLLED),
        (CE.REFS_LAST, C.MOTORS_STARTED), (CE.REFS_MULTI, C.MOTORS_CONTROLLED),
        (CE.STATUS_TIMEOUT, C.NOT_ALIVE), (CE.SYNC_MOTORS_CONTROLLED, C.MOTORS_CONTROLLED),
        (CE.STOP_MOTORS, C.MOTORS_STOPPED), (CE.DISCONNECT, C.IDLE),
    ])


def test_rules_of_the_issue() -> None:
    connected = [s for s in ServerState if s != S.IDLE]
    # SDO write only before the operative states or in Motors Stopped; SDO read always
    assert allowed_states(SERVER_TABLE, SE.SDO_WRITE) == (S.CONNECTED, S.SLAVES_DESCRIBED,
                                                          S.MOTORS_STOPPED)
    assert list(allowed_states(SERVER_TABLE, SE.SDO_READ)) == connected
    # disconnect -> Idle from every connected state
    assert all(SERVER_TABLE[(s, SE.DISCONNECT)] == S.IDLE for s in connected)
    # references only with motors started
    for ev in (SE.REFS_MULTI, SE.REFS_LAST):
        assert allowed_states(SERVER_TABLE, ev) == (S.MOTORS_STARTED, S.MOTORS_CONTROLLED)
    # not alive from every connected client state; recovery goes where the server is
    assert allowed_states(CLIENT_TABLE, CE.STATUS_TIMEOUT) == (
        C.CONNECTED, C.SLAVES_DESCRIBED, C.MOTORS_STARTED, C.MOTORS_CONTROLLED,
        C.MOTORS_STOPPED)
    for server_state in ServerState:
        target = client_state_for(server_state)
        assert CLIENT_TABLE[(C.NOT_ALIVE, sync_event_for(server_state))] == target
        assert target.name.replace("SLAVES_DESCRIBED", "SLAVES_DESCRIBED") == server_state.name
    # a NOT_ALIVE client may only probe, reconnect or leave
    assert {e for (s, e) in CLIENT_TABLE if s == C.NOT_ALIVE and not e.name.startswith(
        "SYNC_")} == {CE.CONNECT, CE.DISCONNECT, CE.PING, CE.GET_SERVER_STATUS, CE.RESET}


def test_client_table_mirrors_the_server_table_for_commands() -> None:
    """The client allows a command exactly where the server does, and expects the same
    next state (client SLAVES_DESCRIBED <-> server SLAVES_DESCRIBED)."""
    mirror = {s: client_state_for(s) for s in ServerState}
    for event in ServerEvent:
        if event in (SE.SAFETY_STOP, SE.CLIENT_LOST):
            continue
        cev = ClientEvent(event.value)
        for s in ServerState:
            server_next = SERVER_TABLE.get((s, event))
            client_next = CLIENT_TABLE.get((mirror[s], cev))
            expected = None if server_next is None else mirror[server_next]
            assert client_next == expected, (event.name, s.name)


def test_command_events_have_the_message_type_values() -> None:
    for event in ServerEvent:
        if event.value < 0x40:
            assert MessageType(event.value).name == event.name or (
                event == SE.REFS_MULTI and MessageType(event.value) == MessageType.SET_MOTOR_REFS)
    assert {e.value for e in ServerEvent if e.value < 0x40} == {
        t.value for t in MessageType if t.is_request}


def test_mermaid_has_every_state_change() -> None:
    text = mermaid(SERVER_TABLE, initial=S.IDLE)
    assert text.startswith("stateDiagram-v2\n    [*] --> IDLE")
    for (src, ev), dst in SERVER_TABLE.items():
        if src != dst:
            line = next(ln for ln in text.splitlines() if ln.strip().startswith(
                f"{src.name} --> {dst.name}:"))
            assert ev.name in line
    doc = render_markdown()
    assert "```mermaid" in doc and "| CONNECT | → CONNECTED |" in doc


def test_protocol_doc_is_current() -> None:
    spec = importlib.util.spec_from_file_location("gen_state_diagrams",
                                                  ROOT / "docs" / "gen_state_diagrams.py")
    assert spec and spec.loader
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    text = (ROOT / "docs" / "protocol.md").read_text(encoding="utf-8")
    assert gen.render(text) == text, "docs/protocol.md is stale: run " \
                                     "python docs/gen_state_diagrams.py"
