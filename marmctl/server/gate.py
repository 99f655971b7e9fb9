"""The link's gate: what a datagram costs before the codec sees it.

Theory of operation
-------------------
Under a flood the server's receive path must not spend on junk what the controller's
references need. :class:`DatagramGate` looks at a datagram's raw bytes only (no msgpack
decode, no HMAC) and drops, counted in the session's :class:`DecodeStats` under the
category the codec would have given, what can never be the controller's and would never
be answered anyway:

* with a key, a datagram whose trailer is not a tag of the key's length: ``c4 00`` is
  ``unsigned``, another length ``bad_auth`` (a tag of the wrong length cannot verify,
  and the codec answers nothing that does not verify);
* a datagram carrying the controller's session id from any other address (a replayed
  capture: a UDP peer cannot move to another address and keep its session), counted
  ``not_controller``.

Everything else goes on to the session: the receive thread handles the controller's and
the observers' datagrams as it reads them, everybody else's after them and within a time
budget per receive round (:class:`RxBatch`), so the controller's datagrams never wait
behind a backlog of junk. The envelope header is read by :func:`peek_header`
(``[version, msg_type, seq, timestamp, session_id, ...]`` as the codec writes it: a
fixarray of 7, positive fixints, ``uint`` and ``float 64``); any other encoding is left
to the codec.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from marmctl.protocol.codec import DecodeStats, RejectCategory
from marmctl.protocol.messages import MessageType

__all__ = ["DatagramGate", "RxBatch", "peek_header"]

_FIXARRAY_7 = 0x97
_UINT_SIZES = {0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8}
_FLOAT_SIZES = {0xCA: 4, 0xCB: 8}
_OPENERS = frozenset({int(MessageType.CONNECT), int(MessageType.TAKEOVER)})


def _uint(data: bytes, pos: int) -> tuple[int, int] | None:
    """A msgpack unsigned int at ``pos``: (value, next position), or None."""
    if pos >= len(data):
        return None
    head = data[pos]
    if head < 0x80:
        return head, pos + 1
    size = _UINT_SIZES.get(head)
    if size is None or pos + 1 + size > len(data):
        return None
    return int.from_bytes(data[pos + 1:pos + 1 + size], "big"), pos + 1 + size


def peek_header(data: bytes) -> tuple[int, int] | None:
    """``(msg_type, session_id)`` of an envelope as the codec encodes it, or None (another
    encoding, or not an envelope: the codec decides)."""
    if len(data) < 8 or data[0] != _FIXARRAY_7 or data[1] >= 0x80 or data[2] >= 0x80:
        return None
    seq = _uint(data, 3)
    if seq is None:
        return None
    pos = seq[1]
    if pos >= len(data):
        return None
    size = _FLOAT_SIZES.get(data[pos])
    if size is not None:
        pos += 1 + size
    else:
        ts = _uint(data, pos)
        if ts is None:
            return None
        pos = ts[1]
    sid = _uint(data, pos)
    if sid is None:
        return None
    return data[2], sid[0]


class DatagramGate:
    """Cheap checks on raw datagrams before the codec.

    :param tag_len: the key's tag length (None: no key, no tag check).
    :param stats: where the drops are counted (the session's).
    """

    def __init__(self, tag_len: int | None, stats: DecodeStats) -> None:
        self.tag_len = tag_len
        self.stats = stats
        self._trailer = None if tag_len is None else bytes((0xC4, tag_len))
        self.dropped = 0  #: datagrams the gate dropped (also in ``stats``)

    def admit(self, data: bytes, peer: Any, controller: Any, controller_sid: int) -> bool:
        """False: dropped (and counted); True: the session must see it."""
        trailer = self._trailer
        if trailer is not None and self.tag_len is not None and data[:1] == b"\x97":
            mark = data[-self.tag_len - 2:-self.tag_len] if len(data) > self.tag_len + 2 \
                else b""
            if mark != trailer:
                category = RejectCategory.UNSIGNED if data.endswith(b"\xc4\x00") else \
                    RejectCategory.BAD_AUTH
                return self._drop(category)
        if controller_sid and peer != controller:
            header = peek_header(data)
            if header is not None and header[1] == controller_sid and \
                    header[0] not in _OPENERS:
                return self._drop(RejectCategory.NOT_CONTROLLER)
        return True

    def _drop(self, category: RejectCategory) -> bool:
        self.stats.record(category)
        self.dropped += 1
        return False


@dataclass
class RxBatch:
    """One receive round's datagrams, the known peers' first.

    :param stranger_budget_s: how long one round may spend on datagrams from unknown
        addresses before it goes back to the socket (the rest wait, oldest first).
    :param backlog_max: unknown peers' datagrams kept waiting at most; beyond, the
        oldest are shed (counted in :attr:`shed`).
    """

    stranger_budget_s: float = 0.001
    backlog_max: int = 4096

    def __post_init__(self) -> None:
        self.known: list[tuple[bytes, Any, float]] = []
        self.strangers: deque[tuple[bytes, Any, float]] = deque()
        self.shed = 0  #: strangers' datagrams dropped because the backlog was full

    def add(self, data: bytes, peer: Any, arrival: float, known: Iterable[Any]) -> None:
        """Sort one received datagram in."""
        if peer in known:
            self.known.append((data, peer, arrival))
            return
        strangers = self.strangers
        if len(strangers) >= self.backlog_max:
            strangers.popleft()
            self.shed += 1
        strangers.append((data, peer, arrival))

