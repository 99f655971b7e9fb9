"""MarmClient and TAKEOVER over real UDP against a ServerSession: connect(takeover=True),
take_control() from an observer, the previous controller told (handler, exception)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from test_client import IDS, LossyProxy, UdpServer, drop_first, wait_until

from marmctl import ClientState, ControlMode, MarmClient, MessageType, ServerState
from marmctl.errors import CommandRejected
from marmctl.protocol.messages import Role, SafetyCause, Status
from marmctl.protocol.session import ControlLost, ControlTakenOver, TakeoverRefused


@pytest.fixture
def server() -> Iterator[UdpServer]:
    srv = UdpServer()
    yield srv
    srv.close()


@pytest.fixture
def clients(server: UdpServer) -> Iterator[dict[str, MarmClient]]:
    made = {name: MarmClient("127.0.0.1", server.port, client_name=name,
                             **({"role": "observer"} if name == "watcher" else {}))
            for name in ("alpha", "beta", "watcher")}
    yield made
    for c in made.values():
        c.stop_client()


def test_connect_with_takeover_replaces_the_controller(server: UdpServer,
                                                       clients: dict[str, MarmClient]) -> None:
    alpha, beta = clients["alpha"], clients["beta"]
    lost: list[ControlLost] = []
    notices: list[Any] = []
    alpha.register_handler(ControlLost, lost.append)
    alpha.register_handler(MessageType.SAFETY_EVENT, notices.append)
    alpha.connect()
    alpha.retrieve_slave_info()
    with pytest.raises(CommandRejected) as busy:
        beta.connect()
    assert busy.value.status == Status.BUSY and "alpha" in busy.value.reason

    info = beta.connect(takeover=True)
    assert info.role == Role.CONTROLLER and beta.session_id == info.session_id
    assert server.session.controller is not None
    assert server.session.state == ServerState.SLAVES_DESCRIBED
    wait_until(lambda: bool(lost))
    assert "control taken over by 'beta'" in lost[0].detail
    assert notices and notices[0].event.cause == SafetyCause.CONTROL_TAKEN_OVER
    assert alpha.control_lost is not None and alpha.state == ClientState.IDLE
    # the previous controller's commands fail clearly, before anything is sent
    for call in (alpha.ping, alpha.retrieve_slave_info,
                 lambda: alpha.feed_motors({11: 0.0})):
        with pytest.raises(CommandRejected) as refused:
            call()
        assert refused.value.status == Status.NOT_CONTROLLER
        assert "take control back" in refused.value.reason
    # the new controller follows the server's state and commands the robot
    wait_until(lambda: beta.state == ClientState.SLAVES_DESCRIBED)
    beta.start_motors({i: ControlMode.POSITION for i in IDS})
    assert beta.state == ClientState.MOTORS_STARTED
    kinds = [type(e) for e in server.events if isinstance(e, ControlTakenOver)]
    assert kinds == [ControlTakenOver]


def test_takeover_is_refused_while_the_motors_run(server: UdpServer,
                                                  clients: dict[str, MarmClient]) -> None:
    alpha, beta = clients["alpha"], clients["beta"]
    alpha.connect()
    alpha.retrieve_slave_info()
    alpha.start_motors({i: ControlMode.POSITION for i in IDS})
    with pytest.raises(CommandRejected) as refused:
        beta.connect(takeover=True)
    err = refused.value
    assert err.status == Status.WRONG_STATE and err.server_state == ServerState.MOTORS_STARTED
    assert "'alpha'" in err.reason and "stop them first" in err.reason
    assert any(isinstance(e, TakeoverRefused) for e in server.events)
    assert alpha.control_lost is None and alpha.state == ClientState.MOTORS_STARTED
    assert alpha.ping() >= 0.0
    # once the motors are stopped, control can be taken (and taken back)
    alpha.stop_motors()
    beta.stop_client()
    beta.connect(takeover=True)
    wait_until(lambda: alpha.control_lost is not None)
    alpha.connect(takeover=True)
    assert alpha.control_lost is None and alpha.state in (ClientState.CONNECTED,
                                                          ClientState.MOTORS_STOPPED)
    wait_until(lambda: beta.control_lost is not None)


def test_an_observer_takes_control(server: UdpServer, clients: dict[str, MarmClient]) -> None:
    alpha, watcher = clients["alpha"], clients["watcher"]
    alpha.connect()
    watcher.connect()
    assert watcher.role == Role.OBSERVER
    watcher.retrieve_slave_info()  # an observer may read: it stays CONNECTED
    assert watcher.state == ClientState.CONNECTED
    with pytest.raises(CommandRejected):
        watcher.start_motors({16: 0x3B})  # but not command
    info = watcher.take_control()
    assert info.role == Role.CONTROLLER and watcher.role == Role.CONTROLLER
    assert watcher.state == ClientState.CONNECTED
    watcher.retrieve_slave_info()
    assert watcher.state == ClientState.SLAVES_DESCRIBED
    wait_until(lambda: alpha.control_lost is not None)
    with pytest.raises(CommandRejected) as again:
        watcher.take_control()
    assert again.value.status == Status.NOT_ALLOWED


def test_an_idle_observer_client_can_take_control_directly(
        server: UdpServer, clients: dict[str, MarmClient]) -> None:
    alpha, watcher = clients["alpha"], clients["watcher"]
    alpha.connect()
    watcher.take_control()
    assert watcher.role == Role.CONTROLLER and watcher.state == ClientState.CONNECTED
    wait_until(lambda: alpha.control_lost is not None)
    with pytest.raises(CommandRejected):
        clients["beta"].connect()  # BUSY: watcher is the controller now


def test_a_lost_takeover_ack_is_answered_from_the_cache(server: UdpServer) -> None:
    alpha = MarmClient("127.0.0.1", server.port, client_name="alpha")
    proxy = LossyProxy(server.port, drop_first(1, "to_client", MessageType.TAKEOVER))
    beta = MarmClient("127.0.0.1", proxy.port, client_name="beta", timeout_s=0.2)
    try:
        alpha.connect()
        beta.connect(takeover=True)
        assert len(proxy.dropped) == 1  # the first ACK was lost: the retry got the cache
        assert server.seqs_of(MessageType.TAKEOVER).most_common(1)[0][1] == 2
        assert server.handler.count(MessageType.TAKEOVER) == 1  # executed once
        wait_until(lambda: alpha.control_lost is not None)
    finally:
        beta.stop_client()
        proxy.close()
        alpha.stop_client()
