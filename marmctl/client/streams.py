"""The client's streams: the latest message of each, and the handlers called for them.

The receive thread hands every session event to :meth:`StreamStore.dispatch`, without
the session lock: a telemetry message replaces the latest one of its kind, a server
status and a safety event are kept, and the handlers registered for the stream or for
the event's class are called in registration order. Readers take the latest messages
from any thread.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any, NamedTuple, TypeAlias

import numpy as np
import numpy.typing as npt

from marmctl.protocol.messages import MessageType, SafetyEvent, ServerStatus
from marmctl.protocol.session import (
    ControlLost,
    Event,
    Rejected,
    SafetyEventReceived,
    StateChanged,
    StatusReceived,
    TelemetryReceived,
)

__all__ = ["STREAMS", "Handler", "HandlerKey", "StreamStore", "Telemetry"]

log = logging.getLogger("marmctl.client")

Records: TypeAlias = npt.NDArray[np.void]
#: A handler gets the session event: :class:`~marmctl.protocol.session.TelemetryReceived`
#: (MOTOR/FT6/IMU/POWER_STATUS), :class:`~marmctl.protocol.session.StatusReceived`
#: (SERVER_STATUS), :class:`~marmctl.protocol.session.SafetyEventReceived` (SAFETY_EVENT),
#: or the event of the class it was registered for (``StateChanged``, ``NotAlive``, ...).
Handler: TypeAlias = Callable[[Any], object]
#: What a handler is registered for: a stream :class:`MessageType` or an event class.
HandlerKey: TypeAlias = MessageType | type[Event]

#: the message types a handler can be registered for
STREAMS = frozenset({MessageType.SERVER_STATUS, MessageType.MOTOR_STATUS,
                     MessageType.FT6_STATUS, MessageType.IMU_STATUS,
                     MessageType.POWER_STATUS, MessageType.SAFETY_EVENT})


class Telemetry(NamedTuple):
    """The latest message of one telemetry stream, as the client received it.

    ``records`` is read-only and shared by every reader (never copied again).
    """

    records: Records  #: MOTOR_STATUS_DTYPE / FT6_DTYPE / IMU_DTYPE / POWER_DTYPE rows
    cycle: int  #: the server's cycle counter
    seq: int  #: the server's sequence number of the message
    server_time_s: float  #: the envelope timestamp (server's monotonic clock)
    received_at_s: float  #: ``time.monotonic()`` when the client received it


class StreamStore:
    """The latest telemetry, server status and safety event, and the handlers."""

    def __init__(self) -> None:
        self._handlers: dict[HandlerKey, tuple[Handler, ...]] = {}
        self._handlers_lock = threading.Lock()
        self._data_lock = threading.Lock()
        self._telemetry: dict[MessageType, Telemetry] = {}
        self._server_status: ServerStatus | None = None
        self._safety_event: SafetyEvent | None = None
        self.handler_errors = 0  #: handler calls that raised (logged)

    def latest(self, msg_type: MessageType) -> Telemetry | None:
        """The latest message of a telemetry stream, or None."""
        with self._data_lock:
            return self._telemetry.get(msg_type)

    @property
    def server_status(self) -> ServerStatus | None:
        """The latest periodic SERVER_STATUS, or None."""
        with self._data_lock:
            return self._server_status

    @property
    def safety_event(self) -> SafetyEvent | None:
        """The last SAFETY_EVENT received, or None."""
        with self._data_lock:
            return self._safety_event

    def register(self, key: HandlerKey, callback: Handler) -> None:
        """Add a handler (see :meth:`MarmClient.register_handler`).

        :raises ValueError: ``key`` is not a stream type or an event class, or
            ``callback`` is not callable.
        """
        if isinstance(key, MessageType):
            if key not in STREAMS:
                raise ValueError(f"{key.name} is not a stream; handlers are for "
                                 f"{', '.join(sorted(t.name for t in STREAMS))} or an "
                                 "event class")
        elif not (isinstance(key, type) and issubclass(key, Event)):
            raise ValueError(f"not a stream type or an event class: {key!r}")
        if not callable(callback):
            raise ValueError(f"callback is not callable: {callback!r}")
        with self._handlers_lock:
            self._handlers[key] = (*self._handlers.get(key, ()), callback)

    def unregister(self, key: HandlerKey, callback: Handler) -> bool:
        """Remove a handler; False if it was not registered for ``key``."""
        with self._handlers_lock:
            cbs = self._handlers.get(key, ())
            if callback not in cbs:
                return False
            i = cbs.index(callback)
            rest = cbs[:i] + cbs[i + 1:]
            if rest:
                self._handlers[key] = rest
            else:
                del self._handlers[key]
            return True

    def dispatch(self, events: list[Event], now: float) -> None:
        """Update the stores and call the handlers (never under the session lock)."""
        self.store(events, now)
        self.notify(events)

    def store(self, events: list[Event], now: float) -> None:
        """Update the latest telemetry, status and safety event from ``events``.

        The receive loop stores each datagram's events before it completes a command
        with them: a caller woken by an ACK then reads telemetry at least as new as the
        telemetry the server sent before that ACK."""
        for ev in events:
            if isinstance(ev, TelemetryReceived):
                body = ev.body
                rec = body.records
                if rec.flags.writeable:
                    rec = rec.copy()
                    rec.flags.writeable = False
                snap = Telemetry(rec, body.cycle, ev.seq, ev.timestamp_s, now)
                with self._data_lock:
                    self._telemetry[body.MSG_TYPE] = snap
            elif isinstance(ev, StatusReceived):
                with self._data_lock:
                    self._server_status = ev.status
            elif isinstance(ev, SafetyEventReceived):
                with self._data_lock:
                    self._safety_event = ev.event

    def notify(self, events: list[Event]) -> None:
        """Log what needs it and call the handlers of ``events`` (already stored; never
        under the session lock: a handler may call the client)."""
        if not events:
            return
        handlers = self._handlers
        for ev in events:
            key: MessageType | None = None
            if isinstance(ev, TelemetryReceived):
                key = ev.body.MSG_TYPE
            elif isinstance(ev, StatusReceived):
                key = MessageType.SERVER_STATUS
            elif isinstance(ev, SafetyEventReceived):
                key = MessageType.SAFETY_EVENT
                log.warning("safety event %s (%s): %s", ev.event.cause.name,
                            ev.event.action.name, ev.event.detail)
            elif isinstance(ev, Rejected):
                log.debug("datagram from the server rejected: %s: %s", ev.category,
                          ev.detail)
            elif isinstance(ev, StateChanged):
                log.info("client state %s -> %s (%s)", ev.old.name, ev.new.name,
                         ev.event.name)
            elif isinstance(ev, ControlLost):
                log.warning("control lost: %s", ev.detail)
            if key is not None:
                for cb in handlers.get(key, ()):
                    self._call(cb, ev)
            for cb in handlers.get(type(ev), ()):
                self._call(cb, ev)

    def _call(self, cb: Handler, ev: Event) -> None:
        try:
            cb(ev)
        except Exception:
            self.handler_errors += 1
            log.exception("handler %r failed on %s", cb, type(ev).__name__)
