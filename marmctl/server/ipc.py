"""The channel between the server's link process and its realtime process.

Theory of operation
-------------------
Two kinds of traffic cross between the processes (docs/protocol.md, "The server's two
processes"):

* **every cycle**, through shared memory (:mod:`marmctl.server.shared_image`), never
  pickled: the accepted references and their arrival times (link → realtime), the
  link's session state and when the controller was last heard (link → realtime), each
  cycle's telemetry records and figures (realtime → link). After it has published a
  cycle's telemetry the realtime process writes one byte into a non-blocking datagram
  socket pair (:class:`Endpoints` ``tick``): the link waits on it instead of polling; a
  full socket drops the byte (the link then reads the newest cycle anyway), so a stuck
  link can never block the cyclic loop.
* **now and then**, through a :func:`multiprocessing.Pipe` (pickled tuples: commands,
  results and safety events are rare and small): the messages below. The first element
  names the message.

Link → realtime: ``("cmd", token, cmd, body, state, observer)`` a command for the
worker; ``("bound", port, pid)`` the link's UDP port and process
(the realtime process peeks at the port's kernel receive queue, ``/proc/net/udp``,
before a comm-break stage acts: a datagram that arrived while the link was starved is
the link's lateness, not the client's — unless the link is being killed);
``("left", controller_remains)`` the controller's session ended;
``("call", token, name, args, kwargs)`` a call on the embedded emulator's fault
injector (tests); ``("close",)`` safe stop, then exit.

Realtime → link: ``("ready", info)`` the fieldbus is up (:class:`ReadyInfo`);
``("failed", text)`` start-up failed; ``("result", token, CommandResult)``;
``("safety", SafetyEvent, recovery)`` a safety event (``recovery``: the session must
fire SAFETY_STOP); ``("lost", reason, session_id)`` the controller stayed silent: the
session must fire CLIENT_LOST; ``("rejected", detail)`` a reference the realtime
process refused; ``("called", token, value_or_exception)``; ``("closed", trace_stats)``
the realtime process stopped safely and exits.
"""

from __future__ import annotations

import dataclasses
import socket
from multiprocessing.connection import Connection
from typing import Any

__all__ = ["REF_SLOTS", "TELEMETRY_SLOTS", "Endpoints", "ReadyInfo", "tick_pair"]

#: reference ring slots (>= 1 s at 500 Hz: the realtime process reads it every cycle)
REF_SLOTS = 1024
#: telemetry ring slots (128 ms at 500 Hz: the link streams every cycle since its last
#: tick to a controller, the newest one to observers)
TELEMETRY_SLOTS = 64


@dataclasses.dataclass
class Endpoints:
    """What the realtime process needs to reach the link (picklable for ``spawn``)."""

    conn: Connection  #: the message pipe (the realtime end)
    tick: socket.socket  #: the realtime end of the tick socket pair
    refs: str  #: shared-memory name of the reference ring
    link: str  #: shared-memory name of the link record
    telemetry: str  #: shared-memory name of the telemetry ring


@dataclasses.dataclass(frozen=True)
class ReadyInfo:
    """The realtime process's report once the fieldbus runs."""

    present: tuple[int, ...]  #: the nodes that answered
    sim_channel: str | None  #: the embedded emulator's marmlocal channel (``sim``)
    pid: int  #: the realtime process's id
    emulator_nodes: tuple[int, ...] = ()  #: the embedded emulator's nodes (``sim``)
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)


def tick_pair() -> tuple[socket.socket, socket.socket]:
    """``(link_end, realtime_end)``: a datagram socket pair, the realtime end non-blocking
    (a full socket drops the tick instead of blocking the cyclic loop)."""
    link_end, realtime_end = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    realtime_end.setblocking(False)
    link_end.setblocking(False)
    return link_end, realtime_end
