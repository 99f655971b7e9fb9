"""MarmClient over real UDP on 127.0.0.1.

The server side is a real :class:`~marmctl.protocol.session.ServerSession` driven by a
small UDP loop in this file with a test command handler (the client is the thing under
test here; the e2e against the real server is ``test_client_e2e.py``). A lossy UDP proxy
drops chosen datagrams between the two.
"""

from __future__ import annotations

import logging
import selectors
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

from marmctl import (
    BrakeStatus,
    ClientState,
    CommandError,
    CommandRejected,
    CommandTimeout,
    ControlMode,
    IllegalTransition,
    MarmClient,
    MessageError,
    MotorRef,
    MotorStart,
    NotAliveError,
    Rate,
    RefFlag,
    SafetyStop,
    SdoAbortError,
    ServerState,
    Status,
)
from marmctl.protocol import messages as m
from marmctl.protocol.codec import Codec, Message
from marmctl.protocol.messages import MessageType
from marmctl.protocol.session import (
    Alive,
    CommandRequest,
    CommandResult,
    Datagram,
    NotAlive,
    ServerSession,
    StateChanged,
    StatusReceived,
    TelemetryReceived,
)
from marmctl.protocol.states import ServerEvent

pytestmark = pytest.mark.timeout(30)

IDS = (11, 12, 13, 14, 15, 16, 21, 22, 23, 24, 25, 26, 31, 32, 33, 34, 35, 36)


# --- the test server --------------------------------------------------------------------


class Handler:
    """Counts calls per (cmd, seq); answers OK with plausible data unless told otherwise."""

    def __init__(self) -> None:
        self.calls: Counter[tuple[MessageType, int]] = Counter()
        self.results: dict[MessageType, CommandResult] = {}
        self.hold: set[MessageType] = set()
        self.held: list[CommandRequest] = []
        self.requests: list[CommandRequest] = []
        self.refs: list[m.SetMotorRefs] = []

    def handle_command(self, request: CommandRequest) -> CommandResult | None:
        self.calls[(request.cmd, request.seq)] += 1
        self.requests.append(request)
        if request.cmd in self.hold:
            self.held.append(request)
            return None
        if request.cmd in self.results:
            return self.results[request.cmd]
        body = request.body
        if isinstance(body, m.GetSlavesDescription):
            return CommandResult.ok(m.SlavesDescription(
                tuple(m.SlaveInfo(i, "drive", f"joint{i}", n, 0x4D41524D, 0x10402, 0x10000,
                                  0x4D000000 + i) for n, i in enumerate(IDS)),
                m.stream_layouts()))
        if isinstance(body, m.SdoRead):
            return CommandResult.ok(m.SdoReadReply(tuple(
                m.SdoResult(k.node_id, k.obj, 0x6041, 0, 0x0237 + n, 0, "")
                for n, k in enumerate(body.items))))
        if isinstance(body, m.SdoWrite):
            return CommandResult.ok(m.SdoWriteReply(tuple(
                m.SdoResult(a.node_id, a.obj, 0x2011, 2, a.value, 0, "")
                for a in body.items)))
        if isinstance(body, m.SdoInfo):
            return CommandResult.ok(m.SdoInfoReply(body.node_id, (
                m.SdoObjectInfo(0x6041, 0, "statusword", "UNSIGNED16", "ro", None, None, 0,
                                True, False),)))
        return CommandResult.ok()

    def handle_references(self, refs: m.SetMotorRefs, peer: Any, now: float) -> str | None:
        self.refs.append(refs)
        return None

    def count(self, cmd: MessageType) -> int:
        return sum(n for (c, _), n in self.calls.items() if c == cmd)


class UdpServer:
    """A ServerSession behind a UDP socket, with a periodic SERVER_STATUS."""

    def __init__(self, *, status_period_s: float = 0.05, allow_quit: bool = False,
                 drop_all: bool = False) -> None:
        self.handler = Handler()
        self.session = ServerSession(self.handler, server_version="test 1.0",
                                     allow_quit=allow_quit, status_period_s=status_period_s)
        self.status_period_s = status_period_s
        self.status_on = True
        self.drop_all = drop_all
        self.received: list[Message] = []
        self.events: list[Any] = []
        self.lock = threading.Lock()
        self._codec = Codec()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.002)
        self.port: int = self.sock.getsockname()[1]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _out(self, items: list[Any]) -> None:
        # the events first: a client that has its answer may look at them right away
        self.events.extend(it for it in items if not isinstance(it, Datagram))
        for it in items:
            if isinstance(it, Datagram):
                self.sock.sendto(it.data, it.peer)  # type: ignore[call-overload]

    def _loop(self) -> None:
        next_status = time.monotonic()
        while not self._stop.is_set():
            try:
                data, peer = self.sock.recvfrom(65536)
            except TimeoutError:
                data = None
            except OSError:
                if self._stop.is_set():
                    return
                continue
            now = time.monotonic()
            with self.lock:
                if data is not None:
                    self.received.append(self._codec.decode(data))
                    if not self.drop_all:
                        self._out(self.session.receive(data, peer, now))
                self._out(self.session.poll(now))
                if self.status_on and now >= next_status:
                    next_status = now + self.status_period_s
                    self._out(self.session.send_status(now))

    def stream(self, body: Any) -> None:
        with self.lock:
            self._out(self.session.stream(body, time.monotonic()))

    def fire(self, event: ServerEvent) -> None:
        with self.lock:
            self._out(self.session.fire(event, time.monotonic()))

    def complete(self, token: int, result: CommandResult) -> None:
        with self.lock:
            self._out(self.session.complete(token, result, time.monotonic()))

    def seqs_of(self, cmd: MessageType) -> Counter[int]:
        with self.lock:
            return Counter(msg.seq for msg in self.received if msg.msg_type == cmd)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()


class LossyProxy:
    """Forwards UDP between one client and the server; ``drop(direction, msg)`` decides."""

    def __init__(self, server_port: int,
                 drop: Callable[[str, Message], bool]) -> None:
        self.drop = drop
        self._codec = Codec()
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", 0))
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.connect(("127.0.0.1", server_port))
        self.port: int = self.front.getsockname()[1]
        self.dropped: list[tuple[str, Message]] = []
        self._client: Any = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.front, selectors.EVENT_READ)
        sel.register(self.back, selectors.EVENT_READ)
        while not self._stop.is_set():
            for key, _ in sel.select(0.01):
                try:
                    if key.fileobj is self.front:
                        data, self._client = self.front.recvfrom(65536)
                        direction = "to_server"
                    else:
                        data = self.back.recv(65536)
                        direction = "to_client"
                except OSError:
                    continue
                msg = self._codec.decode(data)
                if self.drop(direction, msg):
                    self.dropped.append((direction, msg))
                elif direction == "to_server":
                    self.back.send(data)
                else:
                    self.front.sendto(data, self._client)
        sel.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.front.close()
        self.back.close()


def drop_first(n: int, direction: str, msg_type: MessageType
               ) -> Callable[[str, Message], bool]:
    """Drop the first ``n`` datagrams of ``msg_type`` going ``direction``."""
    left = [n]

    def rule(d: str, msg: Message) -> bool:
        if d != direction or left[0] <= 0:
            return False
        t = msg.body.cmd if msg.msg_type == MessageType.REPLY else msg.msg_type
        if t != msg_type:
            return False
        left[0] -= 1
        return True

    return rule


@pytest.fixture
def server() -> Iterator[UdpServer]:
    srv = UdpServer()
    yield srv
    srv.close()


@pytest.fixture
def client(server: UdpServer) -> Iterator[MarmClient]:
    c = MarmClient("127.0.0.1", server.port, client_name="pytest")
    yield c
    c.stop_client()


def wait_until(cond: Callable[[], bool], timeout_s: float = 5.0) -> None:
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            raise AssertionError("condition not met in time")
        time.sleep(0.002)


def motor_status(cycle: int, q: float = 0.0, brake: BrakeStatus = BrakeStatus.ENGAGED
                 ) -> m.MotorStatus:
    rec = m.make_records(m.MOTOR_STATUS_DTYPE, len(IDS), motor_id=IDS, cia402_state=4,
                         control_mode=ControlMode.POSITION, brake_status=brake,
                         link_position_rad=q)
    return m.MotorStatus(cycle, rec)


def started(client: MarmClient) -> None:
    client.connect()
    client.retrieve_slave_info()
    client.start_motors({i: ControlMode.POSITION for i in IDS})


# --- connect / commands ---------------------------------------------------------------


def test_connect_returns_the_ack_info_and_starts_the_receive_thread(
        server: UdpServer, client: MarmClient) -> None:
    assert client.state == ClientState.IDLE and not client.running
    info = client.connect()
    assert client.running
    assert info.session_id == client.session_id != 0
    assert info.server_version == "test 1.0"
    assert info.period_s == pytest.approx(0.004)
    assert (info.period_min_s, info.period_max_s) == (m.PERIOD_MIN_S, m.PERIOD_MAX_S)
    assert client.state == ClientState.CONNECTED and client.alive
    assert server.session.state == ServerState.CONNECTED
    wait_until(lambda: client.server_status() is not None)
    status = client.server_status()
    assert status is not None and status.state == ServerState.CONNECTED


def test_figure_6_sequence_of_commands(server: UdpServer, client: MarmClient) -> None:
    client.set_period(0.003)  # before connect: only remembered
    client.connect()
    assert server.session.period_s == pytest.approx(0.003)
    desc = client.retrieve_slave_info()
    assert [s.node_id for s in desc.slaves] == list(IDS) and client.slaves is desc
    assert client.state == ClientState.SLAVES_DESCRIBED
    client.start_motors({16: ControlMode.POSITION,
                         26: (ControlMode.IMPEDANCE, [500, 5, 1, 0.7, 0.007])})
    assert client.state == ClientState.MOTORS_STARTED
    start = next(r.body for r in server.handler.requests if r.cmd == MessageType.START_MOTORS)
    assert isinstance(start, m.StartMotors)
    assert start.motors == (MotorStart(16, ControlMode.POSITION, (200.0, 0.0, 10.0, 0.0, 0.0)),
                            MotorStart(26, ControlMode.IMPEDANCE, (500.0, 5.0, 1.0, 0.7,
                                                                   0.007)))
    client.release_brakes()
    for k in range(5):
        client.feed_motors({16: 0.01 * k, 26: -0.01 * k})
    assert client.state == ClientState.MOTORS_CONTROLLED
    client.feed_motors({16: 0.05, 26: -0.05}, RefFlag.LAST_REF)
    assert client.state == ClientState.MOTORS_STARTED
    wait_until(lambda: len(server.handler.refs) == 6)
    wait_until(lambda: server.session.state == ServerState.MOTORS_STARTED)
    last = server.handler.refs[-1]
    assert last.flags == RefFlag.LAST_REF
    r16, r26 = last.refs()
    assert (r16.motor_id, r16.control_mode, r16.gains) == (16, ControlMode.POSITION,
                                                           (200.0, 0.0, 10.0, 0.0, 0.0))
    assert r16.position_ref_rad == pytest.approx(0.05)
    assert r26.control_mode == ControlMode.IMPEDANCE
    assert r26.gains == pytest.approx((500.0, 5.0, 1.0, 0.7, 0.007))
    client.engage_brakes([16, 26])
    client.stop_motors()
    assert client.state == ClientState.MOTORS_STOPPED
    assert client.started_motors == {}
    client.stop_client()
    assert client.state == ClientState.IDLE
    wait_until(lambda: server.session.state == ServerState.IDLE)
    assert all(n == 1 for n in server.handler.calls.values())  # nothing executed twice


def test_ping_sdo_leds_gains_and_server_status(server: UdpServer, client: MarmClient) -> None:
    client.connect()
    assert 0 < client.ping() < 0.5
    assert client.read_sdo(11, "statusword") == 0x0237
    assert client.read_sdo(11, 0x6041, (0x2011, 2), "x") == (0x0237, 0x0238, 0x0239)
    keys = [r.body for r in server.handler.requests if r.cmd == MessageType.SDO_READ][-1]
    assert isinstance(keys, m.SdoRead)
    assert [k.obj for k in keys.items] == ["0x6041", "0x2011:2", "x"]
    res = client.write_sdo(11, {"calibration.torque_sensor_gain": 1.5})
    assert res[0].value == 1.5
    info = client.sdo_info(11)
    assert info.objects[0].name == "statusword"
    client.set_leds([16, 26, 35], True)
    client.set_leds(None, False)
    status = client.get_server_status()
    assert status.state == ServerState.CONNECTED
    client.set_period(0.002)
    assert client.period_s == 0.002 and server.session.period_s == 0.002
    client.retrieve_slave_info()
    client.start_motors([MotorStart(16, ControlMode.POSITION, (1, 2, 3, 4, 5))])
    client.set_gains({16: [10, 0, 1, 0, 0]})
    assert client.started_motors[16].gains == (10.0, 0.0, 1.0, 0.0, 0.0)
    client.feed_motors({16: 0.1})
    wait_until(lambda: len(server.handler.refs) == 1)
    assert server.handler.refs[0].refs()[0].gains == (10.0, 0.0, 1.0, 0.0, 0.0)


def test_nack_raises_command_rejected_with_status_reason_and_server_state(
        server: UdpServer, client: MarmClient) -> None:
    client.connect()
    with pytest.raises(CommandRejected) as err:
        client.set_period(0.010)  # 100 Hz: outside 225-500 Hz
    assert err.value.status == Status.OUT_OF_RANGE
    assert err.value.server_state == ServerState.CONNECTED
    assert "225" in err.value.reason
    client.retrieve_slave_info()
    server.handler.results[MessageType.START_MOTORS] = CommandResult.nack(
        Status.UNKNOWN_MOTOR, "motor 17 is not on the bus")
    with pytest.raises(CommandRejected) as err:
        client.start_motors({17: ControlMode.POSITION})
    assert err.value.status == Status.UNKNOWN_MOTOR
    assert err.value.reason == "motor 17 is not on the bus"
    assert err.value.server_state == ServerState.SLAVES_DESCRIBED
    assert err.value.command == MessageType.START_MOTORS
    assert client.state == ClientState.SLAVES_DESCRIBED  # a NACK changes nothing


def test_wrong_state_nack_names_the_allowed_states(server: UdpServer) -> None:
    server.status_on = False  # keep the client from synchronising before the command
    with MarmClient("127.0.0.1", server.port, not_alive_after_s=5) as client:
        started(client)
        server.fire(ServerEvent.SAFETY_STOP)  # the server moved, the client does not know
        with pytest.raises(CommandRejected) as err:
            client.release_brakes()
        assert err.value.status == Status.WRONG_STATE
        assert err.value.server_state == ServerState.MOTORS_STOPPED
        assert set(err.value.allowed_states) == {ServerState.MOTORS_STARTED,
                                                 ServerState.MOTORS_CONTROLLED}


def test_sdo_abort_raises_sdo_abort_error(server: UdpServer, client: MarmClient) -> None:
    client.connect()
    server.handler.results[MessageType.SDO_WRITE] = CommandResult(
        Status.SDO_ABORT, "node 11 aborted", m.SdoWriteReply((
            m.SdoResult(11, "0x6041", 0x6041, 0, None, 0x06010002,
                        "Attempt to write a read only object"),)))
    with pytest.raises(SdoAbortError) as err:
        client.write_sdo(11, {0x6041: 1})
    assert err.value.code == 0x06010002 and err.value.node_id == 11
    assert "read only" in err.value.text
    assert err.value.command == MessageType.SDO_WRITE


def test_quit_server(server: UdpServer) -> None:
    server.session.allow_quit = True
    with MarmClient("127.0.0.1", server.port) as client:
        client.connect()
        client.quit_server()
        assert client.state == ClientState.IDLE and client.session_id == 0


def test_quit_server_refused_without_the_flag(server: UdpServer, client: MarmClient) -> None:
    client.connect()
    with pytest.raises(CommandRejected) as err:
        client.quit_server()
    assert err.value.status == Status.NOT_ALLOWED


def test_commands_before_connect_are_illegal_transitions(client: MarmClient) -> None:
    with pytest.raises(IllegalTransition) as err:
        client.retrieve_slave_info()
    assert err.value.state == ClientState.IDLE
    with pytest.raises(IllegalTransition):
        client.feed_motors({16: 0.0})


def test_bad_input_is_refused_before_sending(server: UdpServer, client: MarmClient) -> None:
    client.connect()
    client.retrieve_slave_info()
    n = len(server.received)
    with pytest.raises(MessageError, match="unknown control mode"):
        client.start_motors({16: 0x42})
    with pytest.raises(MessageError, match="5 finite numbers"):
        client.start_motors({16: (ControlMode.POSITION, [1, 2, 3])})
    with pytest.raises(MessageError, match="repeated"):
        client.stop_motors([16, 16])
    with pytest.raises(MessageError, match="ids must be"):
        client.release_brakes([0])
    with pytest.raises(MessageError):
        client.read_sdo(11)  # type: ignore[call-overload]
    with pytest.raises(ValueError):
        client.set_period(-1)
    with pytest.raises(ValueError):
        client.register_handler(MessageType.START_MOTORS, print)
    time.sleep(0.05)
    assert [msg for msg in server.received[n:]
            if msg.msg_type != MessageType.PING] == []  # nothing was sent (but keep-alives)
    assert client.state == ClientState.SLAVES_DESCRIBED


# --- timeouts and retries -------------------------------------------------------------


def test_timeout_after_three_attempts_of_the_same_request() -> None:
    blackhole = UdpServer(drop_all=True)  # receives, never answers
    try:
        client = MarmClient("127.0.0.1", blackhole.port)  # defaults: 1 s, 3 attempts
        t0 = time.monotonic()
        with pytest.raises(CommandTimeout) as err:
            client.connect()
        took = time.monotonic() - t0
        assert err.value.attempts == 3 and err.value.command == MessageType.CONNECT
        # never before the third deadline; the upper bounds leave room for a loaded machine
        assert 2.95 <= took < 4.5 and 2.99 <= err.value.waited_s < 4.5
        seqs = blackhole.seqs_of(MessageType.CONNECT)
        assert list(seqs.values()) == [3]  # three datagrams, one sequence number
        client.stop_client()
    finally:
        blackhole.close()


def test_configurable_timeout_and_attempts() -> None:
    blackhole = UdpServer(drop_all=True)
    try:
        client = MarmClient("127.0.0.1", blackhole.port, timeout_s=0.1, attempts=5)
        t0 = time.monotonic()
        with pytest.raises(CommandTimeout) as err:
            client.connect()
        assert err.value.attempts == 5
        assert 0.49 <= time.monotonic() - t0 < 1.5
        assert list(blackhole.seqs_of(MessageType.CONNECT).values()) == [5]
        client.stop_client()
    finally:
        blackhole.close()


def test_start_waits_one_more_timeout_per_ten_motors(server: UdpServer) -> None:
    with MarmClient("127.0.0.1", server.port, timeout_s=0.1,
                    start_timeout_per_10_motors_s=0.1) as client:
        client.connect()
        client.retrieve_slave_info()
        server.drop_all = True
        server.status_on = True
        t0 = time.monotonic()
        with pytest.raises(CommandTimeout):
            client.start_motors({i: ControlMode.POSITION for i in IDS})  # 18 -> +0.2 s
        took = time.monotonic() - t0
        assert 0.89 <= took < 2.0  # 3 x (0.1 + 0.2)
        assert list(server.seqs_of(MessageType.START_MOTORS).values()) == [3]


def test_retry_succeeds_when_the_first_two_requests_are_lost(server: UdpServer) -> None:
    proxy = LossyProxy(server.port, drop_first(2, "to_server",
                                               MessageType.GET_SLAVES_DESCRIPTION))
    try:
        with MarmClient("127.0.0.1", proxy.port, timeout_s=0.2) as client:
            client.connect()
            t0 = time.monotonic()
            desc = client.retrieve_slave_info()
            assert 0.39 < time.monotonic() - t0 < 1.2  # third attempt
            assert len(desc.slaves) == 18
            assert len(proxy.dropped) == 2
            assert server.handler.count(MessageType.GET_SLAVES_DESCRIPTION) == 1
    finally:
        proxy.close()


def test_lost_replies_are_answered_from_the_cache_and_run_once(server: UdpServer) -> None:
    proxy = LossyProxy(server.port, drop_first(2, "to_client", MessageType.START_MOTORS))
    try:
        with MarmClient("127.0.0.1", proxy.port, timeout_s=0.2,
                        start_timeout_per_10_motors_s=0.0) as client:
            client.connect()
            client.retrieve_slave_info()
            client.start_motors({16: ControlMode.POSITION})
            assert client.state == ClientState.MOTORS_STARTED
            assert list(server.seqs_of(MessageType.START_MOTORS).values()) == [3]
            assert server.handler.count(MessageType.START_MOTORS) == 1  # executed once
    finally:
        proxy.close()


def test_slow_ack_brakes_are_awaited(server: UdpServer, client: MarmClient) -> None:
    started(client)
    server.handler.hold = {MessageType.RELEASE_BRAKES}

    def confirm_later() -> None:
        wait_until(lambda: bool(server.handler.held))
        time.sleep(0.3)
        server.complete(server.handler.held[0].token, CommandResult.ok())

    threading.Thread(target=confirm_later, daemon=True).start()
    t0 = time.monotonic()
    client.release_brakes()
    assert 0.25 < time.monotonic() - t0 < 2.0


def test_keepalive_pings_while_the_application_pauses(server: UdpServer) -> None:
    with MarmClient("127.0.0.1", server.port, keepalive_s=0.1) as client:
        client.connect()
        time.sleep(0.55)
        pings = server.seqs_of(MessageType.PING)
        assert 2 <= len(pings) <= 6 and all(n == 1 for n in pings.values())
        assert client.rtt_s is not None and client.rtt_s < 0.1
        client.retrieve_slave_info()
        client.start_motors({16: ControlMode.POSITION})
        n = len(server.seqs_of(MessageType.PING))
        for _ in range(20):  # references count as traffic: no keep-alive meanwhile
            client.feed_motors({16: 0.0})
            time.sleep(0.01)
        assert len(server.seqs_of(MessageType.PING)) == n
    with MarmClient("127.0.0.1", server.port, keepalive_s=None) as client:
        client.connect()
        n = len(server.seqs_of(MessageType.PING))
        time.sleep(0.3)
        assert len(server.seqs_of(MessageType.PING)) == n


# --- not alive ------------------------------------------------------------------------


def test_not_alive_after_1_5_s_without_status_and_recovery(server: UdpServer,
                                                           client: MarmClient) -> None:
    seen: list[Any] = []
    client.register_handler(NotAlive, seen.append)
    client.register_handler(Alive, seen.append)
    started(client)
    client.feed_motors({16: 0.0})
    assert client.state == ClientState.MOTORS_CONTROLLED
    wait_until(lambda: server.session.state == ServerState.MOTORS_CONTROLLED)
    server.status_on = False
    t0 = time.monotonic()
    wait_until(lambda: client.state == ClientState.NOT_ALIVE, 3.0)
    silent = time.monotonic() - t0
    assert 1.45 <= silent < 2.5
    assert not client.alive
    # the watchdog calls the handlers after it has changed the state: wait for the event
    wait_until(lambda: bool(seen), 1.0)
    assert isinstance(seen[0], NotAlive) and seen[0].silent_s >= 1.5
    with pytest.raises(NotAliveError):
        client.feed_motors({16: 0.0})
    with pytest.raises(NotAliveError):
        client.engage_brakes()
    assert client.ping() > 0  # a probe is still allowed
    server.status_on = True
    wait_until(lambda: client.state == ClientState.MOTORS_CONTROLLED, 2.0)
    assert client.alive
    # the receive thread calls the handlers after it has changed the state (without the
    # lock): the Alive event may reach `seen` a moment after the state shows
    wait_until(lambda: isinstance(seen[-1], Alive), 1.0)
    assert seen[-1].server_state == ServerState.MOTORS_CONTROLLED
    client.feed_motors({16: 0.0}, RefFlag.LAST_REF)


def test_stop_client_when_not_alive_is_quick(server: UdpServer) -> None:
    client = MarmClient("127.0.0.1", server.port, not_alive_after_s=0.3)
    client.connect()
    server.status_on = False
    server.drop_all = True
    wait_until(lambda: client.state == ClientState.NOT_ALIVE, 2.0)
    t0 = time.monotonic()
    client.stop_client()
    assert time.monotonic() - t0 < 2.0  # 3 x 0.2 s, not 3 x 1 s
    assert client.state == ClientState.IDLE and not client.running


# --- streams, handlers, accessors -----------------------------------------------------


def test_handlers_called_for_streams_and_accessors_hold_the_latest(
        server: UdpServer, client: MarmClient) -> None:
    got: dict[str, list[Any]] = {k: [] for k in ("motor", "ft6", "imu", "power", "status",
                                                  "safety", "state", "telemetry")}
    client.register_handler(MessageType.MOTOR_STATUS, got["motor"].append)
    client.register_handler(MessageType.FT6_STATUS, got["ft6"].append)
    client.register_handler(MessageType.IMU_STATUS, got["imu"].append)
    client.register_handler(MessageType.POWER_STATUS, got["power"].append)
    client.register_handler(MessageType.SERVER_STATUS, got["status"].append)
    client.register_handler(MessageType.SAFETY_EVENT, got["safety"].append)
    client.register_handler(StateChanged, got["state"].append)
    client.register_handler(TelemetryReceived, got["telemetry"].append)
    assert client.motor_status() is None and client.motor(16) is None
    client.connect()
    client.retrieve_slave_info()
    server.stream(motor_status(7, 0.25))
    server.stream(m.Ft6Status(7, m.make_records(m.FT6_DTYPE, 3, node_id=(41, 42, 43),
                                                force_z_N=9.81)))
    server.stream(m.ImuStatus(7, m.make_records(m.IMU_DTYPE, 1, node_id=44,
                                                orientation_wxyz=(1, 0, 0, 0))))
    server.stream(m.PowerStatus(7, m.make_records(m.POWER_DTYPE, 1, node_id=45,
                                                  battery_voltage_V=48.0)))
    server.stream(m.SafetyEvent(m.SafetyCause.EMCY, m.SafetyAction.NONE,
                                ServerState.SLAVES_DESCRIBED, 12, 0x2310, "overcurrent", {}))
    wait_until(lambda: all(got[k] for k in ("motor", "ft6", "imu", "power", "safety")))
    wait_until(lambda: bool(got["status"]))
    assert isinstance(got["motor"][0], TelemetryReceived)
    assert isinstance(got["status"][0], StatusReceived)
    assert len(got["telemetry"]) == 4
    assert [(e.old, e.new) for e in got["state"]] == [
        (ClientState.IDLE, ClientState.CONNECTED),
        (ClientState.CONNECTED, ClientState.SLAVES_DESCRIBED)]
    ms = client.motor_status()
    assert ms is not None and ms.cycle == 7 and len(ms.records) == 18
    assert not ms.records.flags.writeable
    assert ms.received_at_s <= time.monotonic()
    rec = client.motor(16)
    assert rec is not None and rec.motor_id == 16
    assert rec.link_position_rad == pytest.approx(0.25)
    assert rec.brake_status == BrakeStatus.ENGAGED
    assert client.motor(99) is None
    ft = client.ft6()
    assert ft is not None and list(ft.records["node_id"]) == [41, 42, 43]
    assert ft.records["force_z_N"][0] == pytest.approx(9.81)
    imu = client.imu()
    assert imu is not None and imu.records["orientation_wxyz"][0][0] == 1.0
    power = client.power()
    assert power is not None and power.records["battery_voltage_V"][0] == 48.0
    ev = client.last_safety_event
    assert ev is not None and ev.emcy_code == 0x2310 and ev.node_id == 12
    assert client.server_status() is not None


def test_a_handler_that_raises_is_logged_and_the_thread_goes_on(
        server: UdpServer, client: MarmClient, caplog: pytest.LogCaptureFixture) -> None:
    calls: list[int] = []

    def bad(ev: TelemetryReceived) -> None:
        calls.append(ev.body.cycle)
        raise ZeroDivisionError("handler bug")

    client.register_handler(MessageType.MOTOR_STATUS, bad)
    client.connect()
    client.retrieve_slave_info()
    with caplog.at_level(logging.ERROR, logger="marmctl.client"):
        server.stream(motor_status(1))
        server.stream(motor_status(2))
        wait_until(lambda: len(calls) == 2)
    assert client.handler_errors == 2
    assert "handler bug" in caplog.text
    assert client.running and client.ping() > 0
    assert client.unregister_handler(MessageType.MOTOR_STATUS, bad)
    assert not client.unregister_handler(MessageType.MOTOR_STATUS, bad)


def test_a_blocking_command_from_a_handler_raises(server: UdpServer,
                                                  client: MarmClient) -> None:
    errors: list[BaseException] = []

    def calls_ping(ev: Any) -> None:
        try:
            client.ping()
        except RuntimeError as exc:
            errors.append(exc)

    client.register_handler(MessageType.SERVER_STATUS, calls_ping)
    client.connect()
    wait_until(lambda: bool(errors))
    assert "handler" in str(errors[0])
    assert client.ping() > 0


def test_accessors_are_thread_safe_while_telemetry_streams(server: UdpServer,
                                                           client: MarmClient) -> None:
    client.connect()
    client.retrieve_slave_info()
    n_sent = 400
    problems: list[str] = []
    reads = Counter[int]()
    done = threading.Event()
    count = [0]
    client.register_handler(MessageType.MOTOR_STATUS, lambda ev: count.__setitem__(
        0, count[0] + 1))

    def reader(k: int) -> None:
        last = -1
        while not done.is_set():
            t = client.motor_status()
            r = client.motor(11 + k)
            if t is None:
                continue
            reads[k] += 1
            q = t.records["link_position_rad"]
            if not np.all(q == float(t.cycle)):
                problems.append(f"torn snapshot at cycle {t.cycle}")
            if t.cycle < last:
                problems.append(f"cycle went back {last} -> {t.cycle}")
            last = t.cycle
            if r is not None and r.motor_id != 11 + k:
                problems.append("wrong motor")

    threads = [threading.Thread(target=reader, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for cycle in range(1, n_sent + 1):
        server.stream(motor_status(cycle, float(cycle)))
        if cycle % 10 == 0:
            time.sleep(0.002)
    end = time.monotonic() + 5.0
    while (s := client.motor_status()) is None or s.cycle != n_sent:  # the last one may
        assert time.monotonic() < end, "the last telemetry never arrived"  # be lost
        server.stream(motor_status(n_sent, float(n_sent)))
        time.sleep(0.02)
    done.set()
    for t in threads:
        t.join()
    assert problems == []
    assert all(reads[k] > 0 for k in range(4))
    assert count[0] >= 0.5 * n_sent  # loopback drops some when the GIL-bound reader lags


# --- references -----------------------------------------------------------------------


def test_feed_motors_refused_in_the_wrong_state(server: UdpServer,
                                                client: MarmClient) -> None:
    client.connect()
    client.retrieve_slave_info()
    with pytest.raises(IllegalTransition) as err:
        client.feed_motors({16: 0.0})
    assert err.value.state == ClientState.SLAVES_DESCRIBED
    assert set(err.value.allowed) == {ClientState.MOTORS_STARTED,
                                      ClientState.MOTORS_CONTROLLED}
    client.start_motors({16: ControlMode.POSITION})
    with pytest.raises(MessageError, match="motor 17 was not started"):
        client.feed_motors({17: 0.0})
    with pytest.raises(MessageError, match="flag"):
        client.feed_motors({16: 0.0}, RefFlag(3))
    with pytest.raises(MessageError, match="NaN"):
        client.feed_motors({16: float("nan")})
    assert client.state == ClientState.MOTORS_STARTED  # nothing changed
    client.feed_motors({16: 0.0})
    client.feed_motors({16: 0.0}, RefFlag.LAST_REF)
    client.engage_brakes()
    client.stop_motors()
    with pytest.raises(IllegalTransition):
        client.feed_motors({16: 0.0})


def test_feed_motors_accepts_motor_refs_and_records(server: UdpServer,
                                                    client: MarmClient) -> None:
    started(client)
    client.feed_motors([MotorRef(16, ControlMode.POSITION, 0.1, gains=(1, 2, 3, 4, 5))])
    rec = m.make_records(m.MOTOR_REF_DTYPE, 18, motor_id=IDS,
                         control_mode=ControlMode.POSITION, position_ref_rad=0.2)
    client.feed_motors(rec)
    with pytest.raises(MessageError, match="MOTOR_REF_DTYPE"):
        client.feed_motors(np.zeros(3, dtype=[("x", "<f4")]))
    wait_until(lambda: len(server.handler.refs) == 2)
    assert server.handler.refs[0].refs()[0].gains == (1, 2, 3, 4, 5)
    assert np.all(server.handler.refs[1].records["position_ref_rad"] == np.float32(0.2))


def test_feed_motors_at_the_period_never_blocks(server: UdpServer,
                                                client: MarmClient) -> None:
    started(client)
    q = {i: 0.0 for i in IDS}
    rate = Rate(0.002)
    wall: list[float] = []
    cpu: list[float] = []
    for k in range(250):
        t0, c0 = time.perf_counter(), time.thread_time()
        client.feed_motors({i: v + 1e-4 * k for i, v in q.items()})
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
        rate.sleep()
    # the wall time includes being descheduled on a loaded machine; the CPU time of the
    # calling thread does not, and a call that waited for the network would show in the
    # median wall time
    assert float(np.median(wall)) < 0.002
    assert max(cpu) < 0.005
    wait_until(lambda: len(server.handler.refs) >= 240)
    assert server.session.state == ServerState.MOTORS_CONTROLLED


def test_safety_stop_makes_feed_motors_raise_until_restarted(server: UdpServer,
                                                             client: MarmClient) -> None:
    started(client)
    client.release_brakes()
    client.feed_motors({16: 0.0})
    wait_until(lambda: server.session.state == ServerState.MOTORS_CONTROLLED)
    server.fire(ServerEvent.SAFETY_STOP)
    server.stream(m.SafetyEvent(m.SafetyCause.COMM_BREAK, m.SafetyAction.RECOVERY,
                                ServerState.MOTORS_STOPPED, 0, 0,
                                "no reference for 14 ms", {"silence_s": 0.014}))
    wait_until(lambda: client.last_safety_event is not None)
    with pytest.raises(SafetyStop) as err:
        client.feed_motors({16: 0.0})
    assert err.value.cause == m.SafetyCause.COMM_BREAK
    assert "14 ms" in err.value.reason
    # the RECOVERY event names the server's state: no status needed to start again
    assert client.state == ClientState.MOTORS_STOPPED
    client.start_motors({16: ControlMode.POSITION})
    client.feed_motors({16: 0.0})
    assert client.state == ClientState.MOTORS_CONTROLLED


def test_an_arm_stop_leaves_the_arm_out_and_keeps_the_state(server: UdpServer,
                                                            client: MarmClient) -> None:
    started(client)
    client.feed_motors(dict.fromkeys(IDS, 0.0))
    wait_until(lambda: server.session.state == ServerState.MOTORS_CONTROLLED)
    arm2 = (21, 22, 23, 24, 25, 26)
    server.stream(m.SafetyEvent(m.SafetyCause.NODE_LOST, m.SafetyAction.ARM_STOPPED,
                                ServerState.MOTORS_CONTROLLED, 23, 0, "node 23 lost", {},
                                arm=2, motor_ids=arm2))
    wait_until(lambda: 2 in client.arm_stops)
    assert client.state == ClientState.MOTORS_CONTROLLED
    assert sorted(client.started_motors) == [i for i in IDS if i not in arm2]
    n = len(server.handler.refs)
    client.feed_motors(dict.fromkeys(IDS, 0.0))  # every form: arm 2 left out
    client.feed_motors([MotorRef(i, ControlMode.POSITION, 0.0) for i in (16, 21)])
    rec = m.make_records(m.MOTOR_REF_DTYPE, 2, motor_id=[22, 31],
                         control_mode=int(ControlMode.POSITION))
    client.feed_motors(rec)
    wait_until(lambda: len(server.handler.refs) >= n + 3)
    sent = [sorted(int(i) for i in r.records["motor_id"]) for r in server.handler.refs[n:]]
    assert sent == [[i for i in IDS if i not in arm2], [16], [31]]
    with pytest.raises(SafetyStop, match="arm 2 was stopped"):
        client.feed_motors({21: 0.0, 22: 0.0})
    assert len(server.handler.refs) == n + 3  # nothing sent
    client.feed_motors(dict.fromkeys(IDS, 0.0), RefFlag.LAST_REF)
    wait_until(lambda: server.session.state == ServerState.MOTORS_STARTED)
    client.stop_motors()
    client.start_motors({i: ControlMode.POSITION for i in IDS})
    assert client.arm_stops == {}
    client.feed_motors(dict.fromkeys(IDS, 0.0))
    wait_until(lambda: len(server.handler.refs) > n + 4)
    assert len(server.handler.refs[-1].records) == len(IDS)


# --- lifecycle ------------------------------------------------------------------------


def test_context_manager_disconnects_and_closes(server: UdpServer) -> None:
    with MarmClient("127.0.0.1", server.port) as client:
        started(client)
        assert client.running
    assert not client.running and client.state == ClientState.IDLE
    assert not client._link.is_open  # the socket is closed
    wait_until(lambda: server.session.state == ServerState.IDLE)
    assert server.seqs_of(MessageType.DISCONNECT)


def test_context_manager_on_an_exception(server: UdpServer) -> None:
    with pytest.raises(KeyError), MarmClient("127.0.0.1", server.port) as client:
        client.connect()
        raise KeyError("app bug")
    assert not client.running
    wait_until(lambda: server.session.state == ServerState.IDLE)


def test_stop_client_twice_and_reconnect(server: UdpServer) -> None:
    client = MarmClient("127.0.0.1", server.port)
    client.stop_client()  # never connected: nothing to do
    client.connect()
    client.stop_client()
    client.stop_client()
    assert not client.running and client.state == ClientState.IDLE
    assert len(server.seqs_of(MessageType.DISCONNECT)) == 1
    client.connect()  # a stopped client can connect again
    assert client.state == ClientState.CONNECTED
    client.stop_client()


def test_stop_client_fails_a_waiting_command(server: UdpServer) -> None:
    client = MarmClient("127.0.0.1", server.port)
    started(client)
    server.handler.hold = {MessageType.ENGAGE_BRAKES}
    errors: list[BaseException] = []

    def engage() -> None:
        try:
            client.engage_brakes()
        except CommandError as exc:
            errors.append(exc)

    t = threading.Thread(target=engage)
    t.start()
    wait_until(lambda: bool(server.handler.held))
    client.stop_client()  # DISCONNECT is never blocked by a running command
    t.join(5)
    assert errors and isinstance(errors[0], CommandError)


def test_run_blocking_in_the_callers_thread(server: UdpServer) -> None:
    client = MarmClient("127.0.0.1", server.port)
    t = threading.Thread(target=client.run, kwargs={"block": True})
    t.start()
    wait_until(lambda: client.running)
    client.connect()  # uses the loop running in t
    assert client.ping() > 0
    client.stop_client()
    t.join(2)
    assert not t.is_alive() and not client.running


def test_observer_role_is_sent_and_commands_are_refused_locally(server: UdpServer) -> None:
    with MarmClient("127.0.0.1", server.port, role="observer") as client:
        assert client.connect().role == m.Role.OBSERVER
        msg = server.received[-1]
        assert isinstance(msg.body, m.Connect) and msg.body.role == m.Role.OBSERVER
        with pytest.raises(CommandRejected, match="observer"):
            client.start_motors({16: ControlMode.POSITION})
    with pytest.raises(ValueError):
        MarmClient(role="spectator")
