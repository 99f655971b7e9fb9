"""``marmctl --takeover`` (and MARM_TAKEOVER): a CLI command takes control from the
client that holds it, against a ServerSession behind a UDP socket."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
from cli_fixtures import run_cli

from marmctl import ClientState, MarmClient
from marmctl.protocol.session import (
    CommandRequest,
    CommandResult,
    ControlTakenOver,
    Datagram,
    ServerSession,
)


class Handler:
    def handle_command(self, request: CommandRequest) -> CommandResult | None:
        return CommandResult.ok()

    def handle_references(self, refs: Any, peer: Any, now: float) -> str | None:
        return None


class UdpServer:
    def __init__(self) -> None:
        self.session = ServerSession(Handler(), status_period_s=0.05)
        self.events: list[Any] = []
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.005)
        self.port = int(self.sock.getsockname()[1])
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        next_status = 0.0
        while not self._stop.is_set():
            try:
                data, peer = self.sock.recvfrom(65536)
            except TimeoutError:
                data = None
            except OSError:
                return
            now = time.monotonic()
            out = self.session.receive(data, peer, now) if data is not None else []
            if now >= next_status:
                next_status = now + 0.05
                out.extend(self.session.send_status(now))
            for item in out:
                if isinstance(item, Datagram):
                    self.sock.sendto(item.data, item.peer)  # type: ignore[call-overload]
                else:
                    self.events.append(item)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()


@pytest.fixture
def server() -> Iterator[UdpServer]:
    srv = UdpServer()
    yield srv
    srv.close()


def wait_until(cond: Any, timeout_s: float = 3.0) -> None:
    end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < end, "condition not met in time"
        time.sleep(0.01)


@pytest.mark.parametrize("how", ["option", "env"])
def test_a_cli_command_takes_control(server: UdpServer, how: str) -> None:
    with MarmClient("127.0.0.1", server.port, client_name="gui") as holder:
        holder.connect()
        busy = run_cli(server.port, "leds", "on", "16")
        assert busy.code == 4, busy.err  # NACK BUSY, with the way out in the message
        assert "controlled by another client ('gui')" in busy.err
        assert "--takeover" in busy.err
        if how == "option":
            r = run_cli(server.port, "--takeover", "leds", "on", "16")
        else:
            r = run_cli(server.port, "leds", "on", "16", env={"MARM_TAKEOVER": "1"})
        assert r.code == 0, r.err
        assert "leds on: 16" in r.out
        wait_until(lambda: holder.control_lost is not None)
        assert holder.state == ClientState.IDLE
        assert "control taken over by 'marmctl" in holder.control_lost.detail
    (taken,) = [e for e in server.events if isinstance(e, ControlTakenOver)]
    assert taken.previous_name == "gui"


def test_the_option_is_in_the_help() -> None:
    r = run_cli(None, "--help")
    assert r.code == 0 and "--takeover" in r.out and "MARM_TAKEOVER" in r.out


def test_status_shows_the_new_safety_counters(server: UdpServer) -> None:
    r = run_cli(server.port, "--json", "status")
    assert r.code == 0, r.err
    safety = r.json()["safety"]
    assert safety["comm_gaps_absorbed"] == 0 and safety["refs_jump_refused"] == 0
    r = run_cli(server.port, "status")
    assert "comm gaps absorbed (hold)" in r.out and "first references refused" in r.out
