"""NMT control: commands to one node or all (CAN id 0), states from the heartbeats.

The NMT master sends ``[command, node_id]`` on CAN id 0 (node id 0 = all nodes). There is
no reply: the state a node is in comes from its heartbeat, tracked by the
:class:`~marmctl.master.heartbeat.HeartbeatConsumer`; :meth:`NmtController.wait_for`
waits until the heartbeats of the given nodes report a state.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterable
from enum import IntEnum

from marmctl.errors import MasterError
from marmctl.master.heartbeat import BootUp, HeartbeatConsumer, HeartbeatEvent, NmtState
from marmctl.master.network import MasterNetwork

__all__ = ["NmtCommand", "NmtController"]


class NmtCommand(IntEnum):
    """CiA 301 NMT command specifiers."""

    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


#: The state a node reaches after a command (reset -> boot-up, then PRE-OPERATIONAL).
_TARGET = {
    NmtCommand.START: NmtState.OPERATIONAL,
    NmtCommand.STOP: NmtState.STOPPED,
    NmtCommand.ENTER_PRE_OPERATIONAL: NmtState.PRE_OPERATIONAL,
    NmtCommand.RESET_NODE: NmtState.PRE_OPERATIONAL,
    NmtCommand.RESET_COMMUNICATION: NmtState.PRE_OPERATIONAL,
}


class NmtController:
    """Send NMT commands and wait for the resulting states.

    :param network: the master's network.
    :param heartbeat: the consumer tracking the nodes' reported states.
    """

    def __init__(self, network: MasterNetwork, heartbeat: HeartbeatConsumer) -> None:
        self.network = network
        self.heartbeat = heartbeat

    def send(self, command: NmtCommand, node_id: int = 0) -> None:
        """Send one NMT command to ``node_id`` (0 = every node).

        :raises MasterError: the node id is outside 0..127 or the bus refused the frame.
        """
        if not 0 <= node_id <= 127:
            raise MasterError(f"NMT: node id {node_id} is outside 0..127")
        try:
            self.network.send_message(0, bytes((int(command), node_id)))
        except Exception as exc:
            raise MasterError(f"NMT {command.name} to node {node_id} not sent: {exc}"
                              ) from exc

    def start(self, node_id: int = 0) -> None:
        """NMT start (OPERATIONAL). :raises MasterError: not sent."""
        self.send(NmtCommand.START, node_id)

    def stop(self, node_id: int = 0) -> None:
        """NMT stop (STOPPED). :raises MasterError: not sent."""
        self.send(NmtCommand.STOP, node_id)

    def pre_operational(self, node_id: int = 0) -> None:
        """Enter PRE-OPERATIONAL. :raises MasterError: not sent."""
        self.send(NmtCommand.ENTER_PRE_OPERATIONAL, node_id)

    def reset_node(self, node_id: int = 0) -> None:
        """Reset application (defaults of the stored parameters come back).

        :raises MasterError: not sent.
        """
        self.send(NmtCommand.RESET_NODE, node_id)

    def reset_communication(self, node_id: int = 0) -> None:
        """Reset communication (the node sends a boot-up). :raises MasterError: not sent."""
        self.send(NmtCommand.RESET_COMMUNICATION, node_id)

    def state(self, node_id: int) -> NmtState | None:
        """The state reported by the last heartbeat of ``node_id`` (None if never heard)."""
        return self.heartbeat.state(node_id)

    def wait_for(
        self, node_ids: Iterable[int], state: NmtState, timeout_s: float = 1.0
    ) -> None:
        """Wait until every node's heartbeat reports ``state``.

        :raises MasterError: some nodes did not report it in time (named in the message).
        """
        ids = list(node_ids)
        deadline = time.monotonic() + timeout_s
        while True:
            pending = [n for n in ids if self.heartbeat.state(n) is not state]
            if not pending:
                return
            if time.monotonic() >= deadline:
                detail = ", ".join(
                    f"{n} ({s.name if (s := self.heartbeat.state(n)) else 'never heard'})"
                    for n in pending
                )
                raise MasterError(
                    f"NMT: nodes not {state.name} after {timeout_s:g} s: {detail}"
                )
            time.sleep(0.005)

    def command_and_wait(
        self,
        command: NmtCommand,
        node_ids: Iterable[int],
        timeout_s: float = 1.0,
        *,
        broadcast: bool = True,
    ) -> None:
        """Send ``command`` to all nodes (one broadcast when several) and wait until every
        node in ``node_ids`` reports the resulting state; after a reset, wait for the
        boot-ups first. ``broadcast=False``: one command per listed node, so that the
        other nodes keep their state (a node re-joining while the others run).

        :raises MasterError: not sent, or some nodes did not reach the state in time.
        """
        ids = list(node_ids)
        booted: set[int] = set()
        done = threading.Event()

        def on_event(event: HeartbeatEvent) -> None:
            if isinstance(event, BootUp) and event.node_id in ids:
                booted.add(event.node_id)
                if booted.issuperset(ids):
                    done.set()

        resetting = command in (NmtCommand.RESET_NODE, NmtCommand.RESET_COMMUNICATION)
        if resetting:
            self.heartbeat.subscribe(on_event)
        try:
            if len(ids) == 1 or not broadcast:
                for node_id in ids:
                    self.send(command, node_id)
            else:
                self.send(command, 0)
            started = time.monotonic()
            if resetting and not done.wait(timeout_s):
                missing = sorted(set(ids) - booted)
                raise MasterError(f"NMT {command.name}: no boot-up from nodes {missing} "
                                  f"within {timeout_s:g} s")
            remaining = max(0.05, timeout_s - (time.monotonic() - started))
            self.wait_for(ids, _TARGET[command], remaining)
        finally:
            if resetting:
                self.heartbeat.unsubscribe(on_event)
