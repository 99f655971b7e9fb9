"""EMCY consumer: decode emergency frames (CAN id 0x80 + node id) for subscribers.

A CiA 301 EMCY frame is 8 bytes: error code (UNSIGNED16, little-endian), error register
(0x1001, UNSIGNED8) and 5 manufacturer-specific bytes. Error code 0x0000 means "error
reset / no error" (the device left its error state). :func:`decode_emcy` is pure; the
:class:`EmcyConsumer` keeps a bounded history per node and calls the subscribers from
the receiver thread.
"""

from __future__ import annotations

import collections
import struct
import threading
from collections.abc import Callable
from dataclasses import dataclass

from marmctl.od.tables import emcy_text, error_register_text

__all__ = ["EmcyConsumer", "EmcyEvent", "decode_emcy", "error_register_text"]

_EMCY = struct.Struct("<HB")


@dataclass(frozen=True)
class EmcyEvent:
    """One decoded emergency message."""

    node_id: int
    code: int  #: CiA 301/402 error code
    register: int  #: error register 0x1001
    manufacturer: bytes  #: 5 manufacturer-specific bytes
    text: str  #: the error code's text ("Excess temperature drive")
    timestamp: float

    @property
    def is_reset(self) -> bool:
        """True for the "error reset / no error" message (code 0x0000)."""
        return self.code == 0

    def __str__(self) -> str:
        return (f"node {self.node_id}: EMCY 0x{self.code:04X} {self.text} (error register "
                f"0x{self.register:02X}: {error_register_text(self.register)}; "
                f"manufacturer {self.manufacturer.hex()})")


def decode_emcy(node_id: int, data: bytes | bytearray, timestamp: float) -> EmcyEvent:
    """Decode an EMCY payload (shorter payloads are zero-extended).

    :raises ValueError: an empty payload.
    """
    if not data:
        raise ValueError(f"node {node_id}: empty EMCY frame")
    raw = bytes(data[:8]).ljust(8, b"\x00")
    code, register = _EMCY.unpack_from(raw)
    return EmcyEvent(node_id, code, register, raw[3:8], emcy_text(code), timestamp)


class EmcyConsumer:
    """Collects EMCY events per node and forwards them to subscribers.

    :param history: events kept per node.
    """

    def __init__(self, history: int = 32) -> None:
        self._history: dict[int, collections.deque[EmcyEvent]] = {}
        self._size = history
        self._lock = threading.Lock()
        self._subscribers: list[Callable[[EmcyEvent], None]] = []

    def subscribe(self, callback: Callable[[EmcyEvent], None]) -> None:
        """Call ``callback(event)`` for every EMCY (in the receiver thread: be quick)."""
        self._subscribers = [*self._subscribers, callback]

    def unsubscribe(self, callback: Callable[[EmcyEvent], None]) -> None:
        """Stop calling ``callback``."""
        self._subscribers = [c for c in self._subscribers if c is not callback]

    def on_frame(self, node_id: int, data: bytes | bytearray, timestamp: float) -> EmcyEvent:
        """Feed one EMCY frame; returns the decoded event.

        :raises ValueError: an empty payload.
        """
        event = decode_emcy(node_id, data, timestamp)
        with self._lock:
            self._history.setdefault(node_id, collections.deque(maxlen=self._size)).append(
                event
            )
        for callback in self._subscribers:
            callback(event)
        return event

    def history(self, node_id: int | None = None) -> list[EmcyEvent]:
        """The kept events of one node (or of all nodes, by time)."""
        with self._lock:
            if node_id is not None:
                return list(self._history.get(node_id, ()))
            events = [e for q in self._history.values() for e in q]
        return sorted(events, key=lambda e: e.timestamp)

    def active(self, node_id: int) -> EmcyEvent | None:
        """The latest event of a node unless it was an error reset."""
        with self._lock:
            queue = self._history.get(node_id)
            if not queue or queue[-1].is_reset:
                return None
            return queue[-1]
