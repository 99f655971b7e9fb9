"""A safety stop whose SAFETY_EVENT never arrives (UDP: a receive buffer full of
telemetry on a loaded machine drops it) is still a safety stop for the client: the
next feed_motors raises SafetyStop (exit 6 in the CLI), not IllegalTransition (which
`marmctl move` reported as "move: not allowed in state MOTORS_STOPPED ... use
`marmctl move`", exit 4). The client learns the stop from the server's status.

Between the client and a real in-process server sits a relay that drops every
SAFETY_EVENT of the server and passes everything else."""

from __future__ import annotations

import contextlib
import select
import socket
import threading
from collections.abc import Iterator
from typing import Any

import pytest

from marmctl import MarmClient
from marmctl.config import load_robot_config
from marmctl.errors import SafetyStop
from marmctl.protocol.codec import Codec
from marmctl.protocol.messages import ControlMode, MessageType
from marmctl.protocol.states import ClientState, ServerState
from marmctl.testing import wait_until

pytestmark = pytest.mark.timeout(60)
JOINT = 16

core = pytest.importorskip("marmctl.server.core")


class SafetyEventDropper:
    """A UDP relay for one client that drops the server's SAFETY_EVENT datagrams."""

    def __init__(self, upstream: tuple[str, int]) -> None:
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", 0))
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.connect(upstream)
        self.address = self.front.getsockname()
        self.dropped = 0
        self._client: Any = None
        self._codec = Codec()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.front, self.back], [], [], 0.05)
            for sock in ready:
                with contextlib.suppress(OSError):
                    data, peer = sock.recvfrom(65536)
                    if sock is self.front:
                        self._client = peer
                        self.back.send(data)
                    elif self._client is not None:
                        if self._codec.decode(data).msg_type == MessageType.SAFETY_EVENT:
                            self.dropped += 1
                        else:
                            self.front.sendto(data, self._client)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.front.close()
        self.back.close()


@pytest.fixture
def relay() -> Iterator[tuple[Any, SafetyEventDropper]]:
    srv = core.MarmServer(load_robot_config(), sim=True, port=0, switch_interval_s=0.0005)
    with srv:
        dropper = SafetyEventDropper(srv.address)
        try:
            yield srv, dropper
        finally:
            dropper.close()


def test_a_stop_whose_safety_event_was_lost_is_a_safety_stop(
        relay: tuple[Any, SafetyEventDropper]) -> None:
    srv, dropper = relay
    with MarmClient(*dropper.address, timeout_s=2.0) as client:
        client.connect()
        client.retrieve_slave_info()
        wait_until(lambda: client.motor(JOINT) is not None, 5.0, "telemetry")
        client.start_motors({JOINT: ControlMode.POSITION})
        status = client.motor(JOINT)
        assert status is not None
        q0 = status.link_position_rad
        client.feed_motors({JOINT: q0})  # MULTI_REF: the server expects more
        # the references stop: a comm break, the server stops the motors
        wait_until(lambda: srv.session.state == ServerState.MOTORS_STOPPED, 5.0,
                   "the server's safety stop")
        wait_until(lambda: client.state == ClientState.MOTORS_STOPPED, 5.0,
                   "the client synchronised from the status")
        assert dropper.dropped >= 1 and client.last_safety_event is None  # never heard
        with pytest.raises(SafetyStop, match="the server stopped the motors"):
            client.feed_motors({JOINT: q0})
