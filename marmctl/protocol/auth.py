"""Shared-key authentication of every datagram: truncated HMAC-SHA256 and a replay window.

Theory of operation
-------------------
With a key configured, the ``auth_tag`` of the envelope (docs/protocol.md, section 3) is
the first ``tag_len`` bytes (16 by default) of HMAC-SHA256(key, everything before the
tag): the array header and elements 0-5, i.e. the version, message type, sequence
number, timestamp, **session id** and body exactly as sent. The tag therefore binds the
body to its session and to the sender's monotonic sequence number and timestamp; a
changed byte anywhere fails the tag. Tags are compared in constant time.

:class:`HmacAuthenticator` plugs into :class:`~marmctl.protocol.codec.Codec` (and so into
``ClientSession``/``ServerSession`` through their ``authenticator`` parameter). Besides
``sign``/``verify`` it has ``check``, which the codec calls for every received datagram
whose envelope parsed, in this order:

1. no tag → ``UNSIGNED``;
2. the tag does not verify → ``BAD_AUTH`` (alias ``BAD_TAG``);
3. the datagram is a replay → ``REPLAYED``.

Those rejections carry no sequence number or message type, so the sessions never answer
them (nothing that would help an attacker). Only a datagram whose tag verified updates
the replay state, so forged datagrams cannot poison it.

Why the replay window lives here (the codec hook) and not in the sessions: it must run
after the tag check and before anything else looks at the message, on both sides, and the
hook sees every datagram the codec accepts; the sessions keep their own duplicate logic
(reply cache, stale references) for an unauthenticated link.

Replay state is kept per *sequence space*: the direction (client → server for requests
and references, server → client for replies and streams — the message type is covered by
the tag) and the session id. Each space of a session (id != 0) has a
:class:`ReplayWindow`, a sliding bitmap over the sequence numbers as in IPsec (RFC 4303
§3.4.3) and DTLS (RFC 6347 §4.1.2.6), 4096 wide by default (8 s of traffic at 500 Hz,
more than the retry horizon of a request), with RFC 1982 serial arithmetic across the wrap
from 2^32-1 to 1, plus a freshness bound: a datagram whose timestamp is more than
``max_age_s`` older than the newest one accepted in its space is refused.

A retransmitted request is, by protocol rule, the same bytes as the first copy (and the
server answers it from its reply cache with the same reply bytes). So a datagram whose
sequence number was already seen is let through — to the session's reply cache — when its
type is retransmitted by design (a request other than SET_MOTOR_REFS; a REPLY), its tag
is the one first seen with that number, and it has come back at most ``max_duplicates``
times; everything else seen before (references, streams, a 9th copy, the same number
with another tag) is ``REPLAYED``.

Session id 0 is the space of CONNECT (client → server) and of the NACKs to clients
without a session (server → client). Several client processes share it, each with its
own counter and clock, so no window can order it: a bounded cache of the tags seen there
refuses exact replays instead (with the same duplicate allowance). Limitation: a CONNECT
captured before the server restarted can be replayed to it once; it can only take the
controller slot (every later message needs the key), never command the robot.

Keys come from a file (raw bytes or hex; the file must not be readable by group or
others) or from ``MARM_KEY`` (hex), never from the command line: :func:`load_key`.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
import string
import threading
from collections import OrderedDict
from collections.abc import Mapping
from pathlib import Path

from marmctl.errors import ConfigError
from marmctl.protocol.codec import RejectCategory
from marmctl.protocol.messages import MessageType

__all__ = [
    "MIN_KEY_BYTES",
    "HmacAuthenticator",
    "ReplayWindow",
    "TagCache",
    "generate_key",
    "load_key",
]

#: The shortest key accepted (128 bits).
MIN_KEY_BYTES = 16
#: Key files larger than this are refused (a key is 16-64 bytes; hex doubles it).
_MAX_KEY_FILE_BYTES = 4096
_MASK = 0xFFFF_FFFF
_HALF = 0x8000_0000
_HEX = frozenset((string.hexdigits + string.whitespace).encode())
_C2S, _S2C = 0, 1


class ReplayWindow:
    """Replay detection for one sequence space (sans-IO): a sliding bitmap over the
    last ``size`` sequence numbers plus a timestamp freshness bound.

    :param size: how many sequence numbers behind the highest one are remembered; older
        ones are refused.
    :param max_age_s: refuse a datagram whose timestamp is more than this older than the
        newest timestamp accepted.
    :param max_duplicates: how often an already seen, retransmittable datagram (same
        sequence number, same tag) may come back.
    :param remembered: how many tags of retransmittable datagrams are kept for that.
    :raises ValueError: a parameter out of range.
    """

    __slots__ = (
        "_bits",
        "_full",
        "_tags",
        "max_age_s",
        "max_duplicates",
        "newest_ts",
        "remembered",
        "size",
        "top",
    )

    def __init__(self, size: int = 4096, max_age_s: float = 30.0, max_duplicates: int = 8,
                 remembered: int = 512) -> None:
        if not 1 <= size < _HALF or max_age_s <= 0 or max_duplicates < 0 or remembered < 0:
            raise ValueError("size 1..2^31-1, max_age_s > 0, max_duplicates >= 0, "
                             "remembered >= 0")
        self.size = size
        self.max_age_s = max_age_s
        self.max_duplicates = max_duplicates
        self.remembered = remembered
        self.top: int | None = None  #: the highest sequence number accepted
        self.newest_ts = float("-inf")  #: the newest timestamp accepted
        self._bits = 0  #: bit i set: sequence number top - i was accepted
        self._full = (1 << size) - 1
        self._tags: OrderedDict[int, list[object]] = OrderedDict()  # seq -> [tag, copies]

    def check(self, seq: int, timestamp_s: float, tag: bytes = b"",
              retransmittable: bool = False) -> str | None:
        """Accept (and remember) a datagram, or say why it is a replay.

        :param seq: its sequence number (1..2^32-1).
        :param timestamp_s: its envelope timestamp.
        :param tag: its authentication tag (matches retransmissions).
        :param retransmittable: its type is retransmitted byte for byte by design.
        :return: ``None`` when accepted, otherwise the reason.
        """
        if self.top is None:
            self.top, self._bits, self.newest_ts = seq, 1, timestamp_s
            self._remember(seq, tag, retransmittable)
            return None
        if timestamp_s < self.newest_ts - self.max_age_s:
            return (f"timestamp {self.newest_ts - timestamp_s:.3f} s older than the newest "
                    f"(limit {self.max_age_s:g} s)")
        ahead = (seq - self.top) & _MASK
        if 0 < ahead < _HALF:
            self._bits = 1 if ahead >= self.size else ((self._bits << ahead) | 1) & self._full
            self.top = seq
        else:
            behind = (self.top - seq) & _MASK
            if behind >= self.size:
                return f"sequence number {seq} is {behind} behind the window ({self.size})"
            if (self._bits >> behind) & 1:
                entry = self._tags.get(seq) if retransmittable else None
                if entry is not None and entry[0] == tag:
                    copies = entry[1]
                    assert isinstance(copies, int)
                    if copies < self.max_duplicates:
                        entry[1] = copies + 1
                        return None
                    return f"sequence number {seq} retransmitted more than " \
                           f"{self.max_duplicates} times"
                return f"sequence number {seq} already seen"
            self._bits |= 1 << behind
        if timestamp_s > self.newest_ts:
            self.newest_ts = timestamp_s
        self._remember(seq, tag, retransmittable)
        return None

    def _remember(self, seq: int, tag: bytes, retransmittable: bool) -> None:
        if not retransmittable or not self.remembered:
            return
        self._tags[seq] = [tag, 0]
        while len(self._tags) > self.remembered:
            self._tags.popitem(last=False)


class TagCache:
    """Exact-replay detection where no sequence order exists (session id 0): the tags
    seen recently, each with how often it came back.

    :param capacity: how many tags are kept (least recently seen evicted first).
    :param max_duplicates: how often a retransmittable datagram may come back.
    :raises ValueError: a parameter out of range.
    """

    __slots__ = ("_seen", "capacity", "max_duplicates")

    def __init__(self, capacity: int = 4096, max_duplicates: int = 8) -> None:
        if capacity < 1 or max_duplicates < 0:
            raise ValueError("capacity >= 1, max_duplicates >= 0")
        self.capacity = capacity
        self.max_duplicates = max_duplicates
        self._seen: OrderedDict[bytes, int] = OrderedDict()

    def check(self, tag: bytes, retransmittable: bool = False) -> str | None:
        """Accept (and remember) a tag, or say why it is a replay.

        :return: ``None`` when accepted, otherwise the reason.
        """
        copies = self._seen.get(tag)
        if copies is None:
            self._seen[tag] = 0
            if len(self._seen) > self.capacity:
                self._seen.popitem(last=False)
            return None
        self._seen.move_to_end(tag)
        if retransmittable and copies < self.max_duplicates:
            self._seen[tag] = copies + 1
            return None
        return "datagram already seen"


class HmacAuthenticator:
    """Truncated HMAC-SHA256 tags and replay detection, for ``Codec(authenticator=...)``.

    One instance may serve a client and a server in the same process: replay state is
    kept per direction and session id. Thread-safe.

    :param key: the shared key, at least 16 bytes (see :func:`load_key`).
    :param tag_len: bytes of the HMAC kept in the tag (12..32).
    :param window: width of the sequence-number replay window per session.
    :param max_age_s: freshness bound on envelope timestamps per session.
    :param max_duplicates: how often a retransmitted request/reply may come back.
    :param sessions_kept: how many sequence spaces (direction, session id) are tracked;
        the least recently used is forgotten first.
    :param replay_protection: ``False`` checks the tag only (for tests and benchmarks).
    :raises ConfigError: the key is shorter than 16 bytes.
    :raises ValueError: ``tag_len`` or a window parameter out of range.
    """

    def __init__(self, key: bytes, tag_len: int = 16, *, window: int = 4096,
                 max_age_s: float = 30.0, max_duplicates: int = 8, sessions_kept: int = 64,
                 replay_protection: bool = True) -> None:
        if not isinstance(key, (bytes, bytearray)) or len(key) < MIN_KEY_BYTES:
            n = len(key) if isinstance(key, (bytes, bytearray)) else 0
            raise ConfigError(f"the shared key is {n} bytes; at least {MIN_KEY_BYTES} "
                              "are required")
        if not 12 <= tag_len <= 32:
            raise ValueError("tag_len must be 12..32 bytes")
        if sessions_kept < 1:
            raise ValueError("sessions_kept must be >= 1")
        ReplayWindow(window, max_age_s, max_duplicates)  # validates the parameters
        self._key = bytes(key)
        self.tag_len = tag_len
        self.window = window
        self.max_age_s = max_age_s
        self.max_duplicates = max_duplicates
        self.sessions_kept = sessions_kept
        self.replay_protection = replay_protection
        self._spaces: OrderedDict[tuple[int, int], ReplayWindow] = OrderedDict()
        self._unsessioned = (TagCache(max_duplicates=max_duplicates),
                             TagCache(max_duplicates=max_duplicates))
        self._lock = threading.Lock()

    def __repr__(self) -> str:
        return f"HmacAuthenticator(tag_len={self.tag_len}, key=<{len(self._key)} bytes>)"

    # -- the Authenticator hook ---------------------------------------------------

    def _tag(self, data: bytes) -> bytes:
        return hmac.digest(self._key, data, hashlib.sha256)[:self.tag_len]

    def sign(self, data: bytes) -> bytes:
        """The tag of ``data``: the first ``tag_len`` bytes of HMAC-SHA256(key, data)."""
        return self._tag(data)

    def verify(self, data: bytes, tag: bytes) -> bool:
        """True when ``tag`` is the tag of ``data`` (constant-time compare; no replay
        check)."""
        return hmac.compare_digest(self._tag(data), tag)

    def check(self, data: bytes, tag: bytes, msg_type: MessageType, seq: int,
              timestamp_s: float, session_id: int) -> tuple[RejectCategory, str] | None:
        """Classify a received datagram: ``None`` accepts it (and records it for replay
        detection); otherwise ``(UNSIGNED | BAD_AUTH | REPLAYED, detail)``."""
        if not tag:
            return RejectCategory.UNSIGNED, "unsigned datagram: a key is required"
        if not hmac.compare_digest(self._tag(data), tag):
            return RejectCategory.BAD_AUTH, "authentication tag rejected"
        if not self.replay_protection:
            return None
        direction = _C2S if msg_type.value < 0x40 else _S2C
        retransmittable = msg_type == MessageType.REPLY or (
            direction == _C2S and msg_type != MessageType.SET_MOTOR_REFS)
        with self._lock:
            if session_id == 0:
                why = self._unsessioned[direction].check(tag, retransmittable)
            else:
                space = self._spaces.get((direction, session_id))
                if space is None:
                    space = ReplayWindow(self.window, self.max_age_s, self.max_duplicates)
                    self._spaces[(direction, session_id)] = space
                    if len(self._spaces) > self.sessions_kept:
                        self._spaces.popitem(last=False)
                else:
                    self._spaces.move_to_end((direction, session_id))
                why = space.check(seq, timestamp_s, tag, retransmittable)
        if why is None:
            return None
        return RejectCategory.REPLAYED, f"replayed {msg_type.name}: {why}"

    def forget(self) -> None:
        """Drop all replay state (e.g. after the peer restarted with a new key epoch)."""
        with self._lock:
            self._spaces.clear()
            self._unsessioned = (TagCache(max_duplicates=self.max_duplicates),
                                 TagCache(max_duplicates=self.max_duplicates))


# --- keys ----------------------------------------------------------------------------


def generate_key(n_bytes: int = 32) -> bytes:
    """A new random key (write it with ``hex()`` into a file of mode 600).

    :raises ValueError: fewer than 16 bytes asked for.
    """
    if n_bytes < MIN_KEY_BYTES:
        raise ValueError(f"a key needs at least {MIN_KEY_BYTES} bytes")
    return secrets.token_bytes(n_bytes)


def _checked(key: bytes, where: str) -> bytes:
    if len(key) < MIN_KEY_BYTES:
        raise ConfigError(f"{where}: the key is {len(key)} bytes; at least {MIN_KEY_BYTES} "
                          "are required (e.g. python -c 'import secrets; "
                          "print(secrets.token_hex(32))')")
    return key


def _from_hex(text: bytes, where: str) -> bytes:
    digits = b"".join(text.split())
    if digits[:2].lower() == b"0x":
        digits = digits[2:]
    if len(digits) % 2:
        raise ConfigError(f"{where}: the key has an odd number of hex digits")
    try:
        return bytes.fromhex(digits.decode("ascii"))
    except ValueError:  # never echo key material
        raise ConfigError(f"{where}: the key is not valid hex") from None


def _read_key_file(path: Path) -> bytes:
    where = str(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))  # a FIFO: no hang
    except OSError as exc:
        raise ConfigError(f"{where}: cannot open the key file: {exc.strerror or exc}") \
            from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"{where}: the key file is not a regular file")
        mode = stat.S_IMODE(st.st_mode)
        if os.name == "posix" and mode & 0o077:
            raise ConfigError(f"{where}: the key file is accessible by group or others "
                              f"(mode {mode:04o}); run: chmod 600 {where}")
        if st.st_size > _MAX_KEY_FILE_BYTES:
            raise ConfigError(f"{where}: the key file is {st.st_size} bytes; a key file "
                              f"holds at most {_MAX_KEY_FILE_BYTES}")
        raw = os.read(fd, _MAX_KEY_FILE_BYTES + 1)
    finally:
        os.close(fd)
    if not raw.strip():
        raise ConfigError(f"{where}: the key file is empty")
    text = raw.strip()
    if text[:2].lower() == b"0x":
        text = text[2:]
    if all(b in _HEX for b in text):  # hex (a raw key of only hex digits reads as hex)
        return _checked(_from_hex(text, where), where)
    return _checked(raw, where)


def load_key(path: Path | None = None,
             env: Mapping[str, str] = os.environ) -> bytes | None:
    """The shared key: from ``path``, else the file named by ``MARM_KEY_FILE``, else
    ``MARM_KEY`` (hex); ``None`` when none is configured. Never from the command line.

    A key file holds the key as hex (whitespace and a ``0x`` prefix allowed) or as raw
    bytes (anything that is not hex), and must not be accessible by group or others.

    :raises ConfigError: the file cannot be read, is group/world-accessible (the message
        says ``chmod 600``), is empty or too large; the hex is invalid; the key is shorter
        than 16 bytes. Messages never contain key material.
    """
    if path is None and env.get("MARM_KEY_FILE"):
        path = Path(env["MARM_KEY_FILE"])
    if path is not None:
        return _read_key_file(Path(path))
    text = env.get("MARM_KEY")
    if text is None or not text.strip():
        return None
    return _checked(_from_hex(text.encode("utf-8", "replace"), "MARM_KEY"), "MARM_KEY")
