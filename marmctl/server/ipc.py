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

:func:`open_channel` (the link) creates all of it, :meth:`Rings.attach` (the realtime
process) attaches to the shared memory its :class:`Endpoints` name.
"""

from __future__ import annotations

import contextlib
import dataclasses
import socket
from multiprocessing.connection import Connection
from multiprocessing.context import BaseContext
from typing import Any

from marmctl.server.shared_image import LINK_DTYPE, REF_DTYPE, TELEMETRY_DTYPE, SeqlockRing

__all__ = ["REF_SLOTS", "TELEMETRY_SLOTS", "Channel", "Endpoints", "ReadyInfo", "Rings",
           "open_channel", "tick_pair"]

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

    def close(self) -> None:
        """Close the pipe end and the tick socket (the shared memory is the
        :class:`Rings`'). Idempotent."""
        with contextlib.suppress(OSError):
            self.conn.close()
        with contextlib.suppress(OSError):
            self.tick.close()


@dataclasses.dataclass
class Rings:
    """The three seqlock rings of the channel, as one side holds them."""

    refs: SeqlockRing  #: the reference ring (link → realtime)
    link: SeqlockRing  #: the link record (link → realtime)
    telemetry: SeqlockRing  #: the telemetry ring (realtime → link)

    @classmethod
    def create(cls) -> Rings:
        """New blocks (the link's: they are unlinked when it closes them)."""
        return cls(SeqlockRing(REF_DTYPE, REF_SLOTS), SeqlockRing(LINK_DTYPE, 1),
                   SeqlockRing(TELEMETRY_DTYPE, TELEMETRY_SLOTS))

    @classmethod
    def attach(cls, endpoints: Endpoints) -> Rings:
        """The blocks ``endpoints`` name (the realtime process's side)."""
        return cls(SeqlockRing(REF_DTYPE, REF_SLOTS, name=endpoints.refs),
                   SeqlockRing(LINK_DTYPE, 1, name=endpoints.link),
                   SeqlockRing(TELEMETRY_DTYPE, TELEMETRY_SLOTS, name=endpoints.telemetry))

    def close(self) -> None:
        """Detach from every ring (and unlink the blocks this side created)."""
        for ring in (self.refs, self.link, self.telemetry):
            ring.close()


@dataclasses.dataclass
class Channel:
    """The link's side of the channel, and the realtime side's ends to hand over."""

    conn: Connection  #: the message pipe (the link end)
    tick: socket.socket  #: the link end of the tick socket pair
    rings: Rings  #: the shared memory (created by the link)
    endpoints: Endpoints  #: the realtime process's ends

    def close(self) -> None:
        """Close both ends of the pipe and the tick sockets, and release the shared
        memory. Idempotent."""
        with contextlib.suppress(OSError):
            self.conn.close()
        with contextlib.suppress(OSError):
            self.tick.close()
        self.endpoints.close()
        self.rings.close()


def open_channel(ctx: BaseContext) -> Channel:
    """The link's set-up: new shared-memory rings, a duplex pipe of ``ctx`` and the
    tick socket pair."""
    rings = Rings.create()
    try:
        conn, rt_conn = ctx.Pipe(duplex=True)
        tick, rt_tick = tick_pair()
    except BaseException:
        rings.close()
        raise
    return Channel(conn, tick, rings, Endpoints(rt_conn, rt_tick, rings.refs.name,
                                                rings.link.name, rings.telemetry.name))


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
