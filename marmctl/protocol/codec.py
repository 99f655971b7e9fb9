"""The msgpack envelope of the MARM protocol: encode bodies, decode untrusted bytes.

A datagram is ONE msgpack array of 7 elements::

    [version, msg_type, seq, timestamp_s, session_id, body, auth_tag]

``auth_tag`` is a ``bin 8`` that covers every byte of the datagram before it (the
array header and the first six elements). Without authentication it is empty
(``c4 00``); :class:`marmctl.protocol.auth.HmacAuthenticator` fills it with a truncated
HMAC-SHA256 through the :class:`Authenticator` hook. An authenticator that also has a
``check`` method (:class:`CheckingAuthenticator`) decides the finer categories itself
(UNSIGNED, BAD_AUTH, REPLAYED); such rejections carry no seq/msg_type, so the sessions
never answer them.

Decoding never lets an exception other than :class:`~marmctl.errors.RemoteProtocolError`
escape, and counts every rejection by :class:`RejectCategory` in :class:`DecodeStats`:
the datagram size is checked before parsing, msgpack itself enforces the length limits
of :class:`Limits` (str, bin, array, map, ext) and its own nesting limit, the decoder then
checks the nesting depth, the envelope, the tag, and the body against the schema that
:mod:`marmctl.protocol.messages` attaches to every field (exact key set, types, ranges,
finiteness, enum members, record layouts).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields, is_dataclass
from enum import IntEnum, IntFlag, StrEnum
from typing import Annotated, Any, Protocol, get_args, get_origin, get_type_hints

import msgpack
import numpy as np

from marmctl.errors import MessageError, RemoteProtocolError
from marmctl.protocol import messages as m
from marmctl.protocol.messages import (
    BODY_TYPES,
    PROTOCOL_VERSION,
    REPLY_DATA,
    Body,
    MessageType,
    Status,
)

__all__ = [
    "DECODE_CATEGORIES",
    "Authenticator",
    "CheckingAuthenticator",
    "Codec",
    "DecodeStats",
    "Limits",
    "Message",
    "NullAuthenticator",
    "RejectCategory",
]


class RejectCategory(StrEnum):
    """Why bytes (or a message) were rejected; the keys of :class:`DecodeStats`."""

    NOT_MSGPACK = "not_msgpack"  #: unparseable, truncated, trailing bytes, bad UTF-8
    TOO_LARGE = "too_large"  #: datagram or a str/bin/array/map over its limit
    TOO_DEEP = "too_deep"  #: nesting deeper than Limits.max_depth
    BAD_ENVELOPE = "bad_envelope"  #: not the 7-element envelope, bad seq/sid/tag
    BAD_VERSION = "bad_version"  #: another protocol version
    UNKNOWN_TYPE = "unknown_type"  #: no such message type
    #: the authentication tag does not verify (wrongly signed); dropped, never answered
    BAD_AUTH = "bad_auth"
    BAD_TAG = "bad_auth"  #: alias of BAD_AUTH
    UNSIGNED = "unsigned"  #: no tag where a key is required; dropped, never answered
    #: correctly signed, but seen before or too old (the replay window of docs/security.md);
    #: dropped, never answered
    REPLAYED = "replayed"
    MISSING_FIELD = "missing_field"  #: a body key the message must have is missing
    EXTRA_FIELD = "extra_field"  #: a body key the message does not have
    WRONG_TYPE = "wrong_type"  #: a value of the wrong msgpack type
    BAD_VALUE = "bad_value"  #: out of range, NaN/inf, unknown enum value, bad records
    MALFORMED = "malformed"  #: anything else the decoder could not digest
    # counted by the sessions (the bytes decoded, the message does not fit):
    WRONG_DIRECTION = "wrong_direction"  #: e.g. a request arriving at the client
    BAD_SESSION = "bad_session"  #: not the current session id
    NOT_CONTROLLER = "not_controller"  #: from a peer that is not the controller
    DUPLICATE = "duplicate"  #: a retransmission (answered from the reply cache)
    STALE = "stale"  #: older than what was already applied (references) or evicted
    SEQ_REUSED = "seq_reused"  #: a known sequence number with different bytes
    UNEXPECTED_REPLY = "unexpected_reply"  #: a reply to nothing pending (late/duplicate)
    # counted by the server's link (the kernel's count, read from each datagram):
    #: dropped by the kernel, the socket's receive buffer full (Linux `SO_RXQ_OVFL`),
    #: whoever sent them
    SOCKET_OVERFLOW = "socket_overflow"


#: The categories the decoder itself assigns (the rest are counted by the sessions).
DECODE_CATEGORIES = frozenset(list(RejectCategory)[:list(RejectCategory).index(
    RejectCategory.MALFORMED) + 1])


class DecodeStats:
    """Counters of accepted messages and of rejections by category."""

    def __init__(self) -> None:
        self.accepted = 0
        self.counts: dict[RejectCategory, int] = dict.fromkeys(RejectCategory, 0)

    @property
    def decode_errors(self) -> int:
        """Rejections by the decoder (not the sessions' duplicates and the like)."""
        return sum(self.counts[c] for c in DECODE_CATEGORIES)

    def record(self, category: RejectCategory) -> None:
        """Count one rejection."""
        self.counts[category] += 1

    @property
    def rejected(self) -> int:
        """All rejections."""
        return sum(self.counts.values())

    def as_dict(self) -> dict[str, int]:
        """``{"accepted": n, "not_msgpack": n, ...}`` (JSON-friendly)."""
        return {"accepted": self.accepted, **{c.value: n for c, n in self.counts.items()}}


@dataclass(frozen=True)
class Limits:
    """Size limits applied to untrusted bytes (msgpack's own limits plus ours)."""

    max_datagram_bytes: int = 65507  #: the largest UDP/IPv4 payload (= max_buffer_size)
    max_str_len: int = 4096
    max_bin_len: int = 16384
    max_array_len: int = 1024
    max_map_len: int = 64
    max_ext_len: int = 16  #: ext values are never valid; small ones fail the schema
    max_depth: int = 8  #: envelope = 1, body = 2, ...


class Authenticator(Protocol):
    """Signs outgoing datagrams and verifies incoming ones.

    ``sign`` gets the datagram bytes before the tag and returns the tag (<= 255 bytes);
    ``verify`` gets the same bytes of a received datagram and its tag.
    """

    def sign(self, data: bytes) -> bytes:
        """The tag for ``data``."""
        ...

    def verify(self, data: bytes, tag: bytes) -> bool:
        """True when ``tag`` authenticates ``data``."""
        ...


class CheckingAuthenticator(Authenticator, Protocol):
    """An authenticator that also classifies failures and tracks replays.

    ``check`` gets the bytes before the tag, the tag and the envelope header (already
    validated) and returns ``None`` to accept the datagram (remembering it for replay
    detection) or ``(category, detail)`` to reject it. The codec calls it instead of
    ``verify`` when it exists.
    """

    def check(self, data: bytes, tag: bytes, msg_type: MessageType, seq: int,
              timestamp_s: float, session_id: int) -> tuple[RejectCategory, str] | None:
        """``None`` to accept, or why the datagram is rejected."""
        ...


class NullAuthenticator:
    """No authentication: an empty tag, and only an empty tag verifies."""

    def sign(self, data: bytes) -> bytes:
        """Always ``b""``."""
        return b""

    def verify(self, data: bytes, tag: bytes) -> bool:
        """True for an empty tag."""
        return tag == b""


@dataclass(frozen=True, slots=True)
class Message:
    """A decoded datagram."""

    msg_type: MessageType
    seq: int
    timestamp_s: float
    session_id: int
    body: Any  #: the body dataclass of ``msg_type`` (see messages.BODY_TYPES)
    tag: bytes = b""
    version: int = PROTOCOL_VERSION


# --- compiled schema -------------------------------------------------------------------


class _Bad(Exception):
    """Internal: a schema violation; ``path`` is built while unwinding."""

    def __init__(self, category: RejectCategory, detail: str) -> None:
        super().__init__(detail)
        self.category = category
        self.detail = detail
        self.path: list[str] = []


Decoder = Callable[[Any], Any]
Encoder = Callable[[Any], Any]
_MAX_ID = 0xFFFF_FFFF


def _plain(v: Any) -> Any:
    """numpy scalars -> Python scalars (msgpack packs only the latter)."""
    return v.item() if isinstance(v, np.generic) else v


def _tname(v: object) -> str:
    return {dict: "map", tuple: "array", list: "array", bytes: "bin", str: "str",
            type(None): "nil", bool: "bool", int: "int", float: "float"}.get(type(v),
                                                                             type(v).__name__)


def _wrong(expected: str, v: object) -> _Bad:
    return _Bad(RejectCategory.WRONG_TYPE, f"expected {expected}, got {_tname(v)}")


def _spec_of(hint: Any) -> m.Spec | type:
    if get_origin(hint) is Annotated:
        for meta in get_args(hint)[1:]:
            if isinstance(meta, m.Spec):
                return meta
        hint = get_args(hint)[0]
    if hint is bool:
        return m.BoolS()
    if isinstance(hint, type) and (issubclass(hint, (IntEnum, IntFlag)) or is_dataclass(hint)):
        return hint
    raise TypeError(f"no wire spec for {hint!r}")  # a programming error in messages.py


def _field_names(cls: type) -> list[str]:
    return [f_.name for f_ in fields(cls)]


class _Compiler:
    """Builds (decoder, encoder) pairs from the specs; encoder ``None`` = identity.

    Encoders normalise what Python code may hand in (IntEnum and numpy integers to
    int, StrEnum to str, ints to float for float fields) so msgpack packs plain types.
    """

    def __init__(self) -> None:
        self._structs: dict[type, tuple[Decoder, Encoder]] = {}

    def depth(self, spec: m.Spec | type) -> int:
        """How deep containers nest in a valid value of ``spec`` (a map or array = 1,
        a scalar or a bin = 0): the decoder never descends further than this."""
        if isinstance(spec, type):
            if issubclass(spec, (IntEnum, IntFlag)):
                return 0
            hints = get_type_hints(spec, include_extras=True)
            inner = [self.depth(_spec_of(hints[name])) for name in _field_names(spec)]
            return 1 + max(inner, default=0)
        if isinstance(spec, m.SeqS):
            return 1 + self.depth(spec.item)
        if isinstance(spec, m.OptS):
            return self.depth(spec.item)
        if isinstance(spec, m.FloatMapS):
            return 1
        if isinstance(spec, m.ReplyDataS):
            return max(self.depth(t) for t in REPLY_DATA.values() if t is not None)
        return 0

    def compile(self, spec: m.Spec | type) -> tuple[Decoder, Encoder | None]:
        if isinstance(spec, type):
            if issubclass(spec, (IntEnum, IntFlag)):
                return self.compile(m.EnumS(spec))
            return self.struct(spec)
        if isinstance(spec, m.IntS):
            return self._int(spec.lo, spec.hi), int
        if isinstance(spec, m.FloatS):
            return self._float(spec), float
        if isinstance(spec, m.BoolS):
            def dec_bool(v: Any) -> bool:
                if type(v) is not bool:
                    raise _wrong("bool", v)
                return v
            return dec_bool, bool
        if isinstance(spec, m.StrS):
            return self._str(spec.min_len, spec.max_len), str
        if isinstance(spec, m.EnumS):
            return self._enum(spec), int
        if isinstance(spec, m.SeqS):
            return self._seq(spec)
        if isinstance(spec, m.OptS):
            idec, ienc = self.compile(spec.item)

            def dec_opt(v: Any) -> Any:
                return None if v is None else idec(v)
            enc_opt = None if ienc is None else (lambda v: None if v is None else ienc(v))
            return dec_opt, enc_opt
        if isinstance(spec, m.ScalarS):
            return self._scalar(spec), _plain
        if isinstance(spec, m.FloatMapS):
            return self._float_map(spec.max_entries), (
                lambda v: {k: float(x) for k, x in v.items()})
        if isinstance(spec, m.RecordsS):
            return self._records(spec)
        raise TypeError(f"cannot compile {spec!r}")

    @staticmethod
    def _int(lo: int, hi: int) -> Decoder:
        def dec_int(v: Any) -> int:
            if type(v) is not int:
                raise _wrong("int", v)
            if v < lo or v > hi:
                raise _Bad(RejectCategory.BAD_VALUE, f"{v} not in {lo}..{hi}")
            return v
        return dec_int

    @staticmethod
    def _float(spec: m.FloatS) -> Decoder:
        finite, lo, hi = spec.finite, spec.lo, spec.hi

        def dec_float(v: Any) -> float:
            t = type(v)
            if t is not float:
                if t is not int:
                    raise _wrong("float", v)
                try:
                    v = float(v)
                except OverflowError:
                    raise _Bad(RejectCategory.BAD_VALUE, "integer too large") from None
            if finite and not math.isfinite(v):
                raise _Bad(RejectCategory.BAD_VALUE, f"must be finite, got {v}")
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                raise _Bad(RejectCategory.BAD_VALUE, f"{v} not in {lo}..{hi}")
            return v
        return dec_float

    @staticmethod
    def _str(min_len: int, max_len: int) -> Decoder:
        def dec_str(v: Any) -> str:
            if type(v) is not str:
                raise _wrong("str", v)
            if not min_len <= len(v) <= max_len:
                raise _Bad(RejectCategory.BAD_VALUE,
                           f"length {len(v)} not in {min_len}..{max_len}")
            return v
        return dec_str

    @staticmethod
    def _enum(spec: m.EnumS) -> Decoder:
        members: dict[int, Any] = {int(x): x for x in spec.enum}
        if spec.only is not None:
            members = {k: spec.enum(k) for k in spec.only}
        name = spec.enum.__name__

        def dec_enum(v: Any) -> Any:
            if type(v) is not int:
                raise _wrong(f"int ({name})", v)
            try:
                return members[v]
            except KeyError:
                raise _Bad(RejectCategory.BAD_VALUE, f"{v} is not a valid {name}") from None
        return dec_enum

    def _seq(self, spec: m.SeqS) -> tuple[Decoder, Encoder | None]:
        idec, ienc = self.compile(spec.item)
        lo, hi, unique = spec.min_len, spec.max_len, spec.unique

        def dec_seq(v: Any) -> tuple[Any, ...]:
            t = type(v)
            if t is not tuple and t is not list:
                raise _wrong("array", v)
            if not lo <= len(v) <= hi:
                raise _Bad(RejectCategory.BAD_VALUE, f"{len(v)} items, allowed {lo}..{hi}")
            out = []
            for i, x in enumerate(v):
                try:
                    out.append(idec(x))
                except _Bad as e:
                    e.path.insert(0, f"[{i}]")
                    raise
            if unique and len(set(out)) != len(out):
                raise _Bad(RejectCategory.BAD_VALUE, "items repeated")
            return tuple(out)
        if ienc is None:
            return dec_seq, None
        enc = ienc
        return dec_seq, lambda v: [enc(x) for x in v]

    @staticmethod
    def _scalar(spec: m.ScalarS) -> Decoder:
        finite, max_len = spec.finite, spec.max_len

        def dec_scalar(v: Any) -> Any:
            t = type(v)
            if t is int or t is bool:
                return v
            if t is float:
                if finite and not math.isfinite(v):
                    raise _Bad(RejectCategory.BAD_VALUE, f"must be finite, got {v}")
                return v
            if t is str or t is bytes:
                if len(v) > max_len:
                    raise _Bad(RejectCategory.BAD_VALUE, f"longer than {max_len}")
                return v
            raise _wrong("int, float, bool, str or bin", v)
        return dec_scalar

    @staticmethod
    def _float_map(max_entries: int) -> Decoder:
        def dec_map(v: Any) -> dict[str, float]:
            if type(v) is not dict:
                raise _wrong("map", v)
            if len(v) > max_entries:
                raise _Bad(RejectCategory.BAD_VALUE, f"more than {max_entries} entries")
            out: dict[str, float] = {}
            for k, x in v.items():
                if type(k) is not str or not 1 <= len(k) <= 32:
                    raise _Bad(RejectCategory.WRONG_TYPE, "keys must be str of 1..32 chars")
                if type(x) is int:
                    x = float(x)
                if type(x) is not float:
                    raise _wrong("float", x)
                if not math.isfinite(x):
                    raise _Bad(RejectCategory.BAD_VALUE, f"{k}: must be finite")
                out[k] = x
            return out
        return dec_map

    @staticmethod
    def _records(spec: m.RecordsS) -> tuple[Decoder, Encoder]:
        dtype, size = spec.dtype, spec.dtype.itemsize
        lo, hi, check = spec.min_records, spec.max_records, spec.check

        def dec_records(v: Any) -> Any:
            if type(v) is not bytes:
                raise _wrong("bin", v)
            n, rest = divmod(len(v), size)
            if rest:
                raise _Bad(RejectCategory.BAD_VALUE,
                           f"{len(v)} bytes is not a multiple of the {size}-byte record")
            if not lo <= n <= hi:
                raise _Bad(RejectCategory.BAD_VALUE, f"{n} records, allowed {lo}..{hi}")
            rec = np.frombuffer(v, dtype=dtype)
            if check is not None:
                problem = check(rec)
                if problem is not None:
                    raise _Bad(RejectCategory.BAD_VALUE, problem)
            return rec

        def enc_records(v: Any) -> bytes:
            if not isinstance(v, np.ndarray) or v.dtype != dtype or v.ndim != 1:
                raise MessageError(f"records must be a 1-D array of dtype {dtype}")
            return v.tobytes()
        return dec_records, enc_records

    def struct(self, cls: type) -> tuple[Decoder, Encoder]:
        """Decoder/encoder of a dataclass as a map with exactly its field names."""
        if cls in self._structs:
            return self._structs[cls]
        # placeholder for recursive types (none today)
        hints = get_type_hints(cls, include_extras=True)
        plan: list[tuple[str, Decoder, Encoder | None]] = []
        special: str | None = None
        for f_ in fields(cls):
            spec = _spec_of(hints[f_.name])
            if isinstance(spec, m.ReplyDataS):
                special = f_.name
                continue
            dec, enc = self.compile(spec)
            plan.append((f_.name, dec, enc))
        names = frozenset(f_.name for f_ in fields(cls))
        n_names = len(names)
        reply_data = self._reply_data if special else None
        # every field is decoded (the key set is exact): fill the instance directly; a
        # frozen dataclass's __init__ would set each one through object.__setattr__, at
        # twice the cost of the whole decode of a small body
        new = object.__new__

        def dec_struct(v: Any) -> Any:
            if type(v) is not dict:
                raise _wrong("map", v)
            if len(v) != n_names or v.keys() != names:
                keys = set(v)
                missing = sorted(names - keys)
                if missing:
                    raise _Bad(RejectCategory.MISSING_FIELD, f"missing {', '.join(missing)}")
                extra = sorted(repr(k) for k in keys - names)
                raise _Bad(RejectCategory.EXTRA_FIELD, f"unknown {', '.join(extra)}")
            kw = {}
            for name, dec, _ in plan:
                try:
                    kw[name] = dec(v[name])
                except _Bad as e:
                    e.path.insert(0, name)
                    raise
            if reply_data is not None:
                assert special is not None
                try:
                    kw[special] = reply_data(kw["cmd"], kw["status"], v[special])
                except _Bad as e:
                    e.path.insert(0, special)
                    raise
            obj: Any = new(cls)
            obj.__dict__.update(kw)
            return obj

        encs = [(name, enc) for name, _, enc in plan]

        def enc_struct(v: Any) -> dict[str, Any]:
            out = {name: (getattr(v, name) if enc is None else enc(getattr(v, name)))
                   for name, enc in encs}
            if special is not None:
                data = getattr(v, special)
                if data is not None and not is_dataclass(data):
                    raise TypeError(f"reply data must be a message dataclass, got "
                                    f"{type(data).__name__}")
                out[special] = None if data is None else self.struct(type(data))[1](data)
            return out

        self._structs[cls] = (dec_struct, enc_struct)
        return dec_struct, enc_struct

    def _reply_data(self, cmd: MessageType, status: Status, v: Any) -> Any:
        if not cmd.is_request or cmd == MessageType.SET_MOTOR_REFS:
            raise _Bad(RejectCategory.BAD_VALUE, f"cmd {cmd.name} is not an acknowledged "
                                                 "request")
        if v is None:
            return None
        typ = REPLY_DATA.get(cmd)
        sdo = cmd in (MessageType.SDO_READ, MessageType.SDO_WRITE)
        if typ is None or not (status == Status.OK or (sdo and status == Status.SDO_ABORT)):
            raise _Bad(RejectCategory.BAD_VALUE,
                       f"must be nil for {cmd.name} with status {status.name}")
        return self.struct(typ)[0](v)


_COMPILER = _Compiler()
_CODECS: Mapping[type, tuple[Decoder, Encoder]] = {
    cls: _COMPILER.struct(cls) for cls in BODY_TYPES.values()
}
_DECODERS: Mapping[int, tuple[MessageType, Decoder]] = {
    int(t): (t, _CODECS[cls][0]) for t, cls in BODY_TYPES.items()
}
#: how deep a valid body of each type nests (the body's map = 1)
_BODY_DEPTH: Mapping[MessageType, int] = {t: _COMPILER.depth(cls) for t, cls in BODY_TYPES.items()}


_CONTAINERS = (tuple, list, dict)


def _too_deep(obj: Any, limit: int) -> bool:
    """True when containers nest deeper than ``limit`` (``obj`` counts 1)."""
    if type(obj) is dict and not any(type(x) in _CONTAINERS for x in obj.values()):
        return limit < 1  # the common flat body: no walk
    stack = [(obj, 1)]
    while stack:
        v, d = stack.pop()
        if d > limit:
            return True
        t = type(v)
        if t is tuple or t is list:
            stack.extend((x, d + 1) for x in v if type(x) in _CONTAINERS)
        elif t is dict:
            stack.extend((x, d + 1) for x in v.values() if type(x) in _CONTAINERS)
    return False


class Codec:
    """Encodes bodies into datagrams and decodes untrusted datagrams.

    :param authenticator: signs and verifies the tag (default :class:`NullAuthenticator`).
    :param limits: size limits for decoding.
    :param stats: where rejections are counted (a new :class:`DecodeStats` by default).
    """

    def __init__(self, authenticator: Authenticator | None = None,
                 limits: Limits | None = None, stats: DecodeStats | None = None) -> None:
        self.auth: Authenticator = authenticator or NullAuthenticator()
        self._null_auth = type(self.auth) is NullAuthenticator
        self._check: Callable[[bytes, bytes, MessageType, int, float, int],
                              tuple[RejectCategory, str] | None] | None = getattr(
            self.auth, "check", None)
        self.limits = limits or Limits()
        self.stats = stats if stats is not None else DecodeStats()
        self._packer = msgpack.Packer(use_bin_type=True)
        lim = self.limits
        # A body the schema accepts nests no deeper than its type's schema, so the depth
        # walk is needed first only where the limit is below that; elsewhere it runs
        # only for a body the schema refused, to name TOO_DEEP as the cause.
        self._walk_first = frozenset(t for t, d in _BODY_DEPTH.items()
                                     if d > lim.max_depth - 1)
        self._unpack_kw = dict(
            use_list=False, raw=False, strict_map_key=True,
            max_str_len=lim.max_str_len, max_bin_len=lim.max_bin_len,
            max_array_len=lim.max_array_len, max_map_len=lim.max_map_len,
            max_ext_len=lim.max_ext_len,
        )

    # -- encoding ------------------------------------------------------------------

    def encode(self, body: Body, *, seq: int, session_id: int, timestamp_s: float,
               validate: bool = False) -> bytes:
        """One datagram carrying ``body``.

        :param validate: also run the receiver's schema check on the body first.
        :raises MessageError: the body does not fit its schema (always for a wrong
            record dtype; for everything else only with ``validate``), or a header
            field is out of range.
        """
        if not (1 <= seq <= _MAX_ID and 0 <= session_id <= _MAX_ID):
            raise MessageError(f"seq {seq} / session id {session_id} out of range")
        try:
            dec, enc = _CODECS[type(body)]
        except KeyError:
            raise MessageError(f"{type(body).__name__} is not a message body") from None
        try:
            wire = enc(body)
        except (TypeError, ValueError, AttributeError, OverflowError) as exc:
            raise MessageError(f"{type(body).__name__}: cannot encode: {exc}") from None
        if validate:
            try:
                dec(wire)
            except _Bad as e:
                raise MessageError(f"{type(body).__name__}: {_where(e)}") from None
        try:
            head = self._packer.pack([PROTOCOL_VERSION, int(body.MSG_TYPE), seq,
                                      float(timestamp_s), session_id, wire])
        except (TypeError, ValueError, OverflowError) as exc:
            self._packer.reset()
            raise MessageError(f"{type(body).__name__}: cannot pack: {exc}") from None
        prefix = b"\x97" + head[1:]
        tag = self.auth.sign(prefix)
        if len(tag) > 255:
            raise MessageError("authentication tag longer than 255 bytes")
        return prefix + bytes((0xC4, len(tag))) + tag

    # -- decoding ------------------------------------------------------------------

    def decode(self, data: bytes) -> Message:
        """Decode and validate one datagram.

        :raises RemoteProtocolError: anything malformed (counted in :attr:`stats`
            by category first). Nothing else escapes.
        """
        try:
            msg = self._decode(data)
        except RemoteProtocolError as exc:
            self.stats.record(RejectCategory(exc.category))
            raise
        except Exception as exc:  # a validator bug must not escape either
            self.stats.record(RejectCategory.MALFORMED)
            raise RemoteProtocolError(RejectCategory.MALFORMED,
                                      f"{type(exc).__name__}: {exc}") from None
        self.stats.accepted += 1
        return msg

    def _decode(self, data: bytes) -> Message:
        lim = self.limits
        if type(data) is not bytes:
            if not isinstance(data, (bytes, bytearray, memoryview)):
                raise RemoteProtocolError(RejectCategory.MALFORMED,
                                          f"expected bytes, got {type(data).__name__}")
            data = bytes(data)
        if len(data) > lim.max_datagram_bytes:
            raise RemoteProtocolError(RejectCategory.TOO_LARGE,
                                      f"{len(data)} bytes > {lim.max_datagram_bytes}")
        try:
            obj = msgpack.unpackb(data, **self._unpack_kw)
        except msgpack.StackError:
            raise RemoteProtocolError(RejectCategory.TOO_DEEP, "nesting too deep") from None
        except ValueError as exc:
            text = str(exc)
            cat = RejectCategory.TOO_LARGE if "exceeds max" in text else \
                RejectCategory.NOT_MSGPACK
            raise RemoteProtocolError(cat, text or type(exc).__name__) from None
        except Exception as exc:
            raise RemoteProtocolError(RejectCategory.NOT_MSGPACK,
                                      f"{type(exc).__name__}: {exc}") from None
        if type(obj) is not tuple or not obj:
            raise RemoteProtocolError(RejectCategory.BAD_ENVELOPE,
                                      f"expected the envelope array, got {_tname(obj)}")
        version = obj[0]
        if type(version) is not int:
            raise RemoteProtocolError(RejectCategory.BAD_ENVELOPE, "version must be an int")
        seq = obj[2] if len(obj) > 2 and type(obj[2]) is int and 1 <= obj[2] <= _MAX_ID \
            else None  # only a valid seq may be named in a NACK
        if version != PROTOCOL_VERSION:
            mt = obj[1] if len(obj) > 1 and type(obj[1]) is int else None
            if not self._null_auth and not self._authentic(data, obj):
                seq = mt = None  # unauthenticated: nothing the session may answer
            raise RemoteProtocolError(RejectCategory.BAD_VERSION,
                                      f"protocol version {version}, expected "
                                      f"{PROTOCOL_VERSION}", seq=seq, msg_type=mt)
        if len(obj) != 7:
            raise RemoteProtocolError(RejectCategory.BAD_ENVELOPE,
                                      f"envelope has {len(obj)} elements, expected 7", seq=seq)
        _, type_value, seq, ts, sid, body, tag = obj
        if type(seq) is not int or not 1 <= seq <= _MAX_ID:
            raise RemoteProtocolError(RejectCategory.BAD_ENVELOPE, "seq must be 1..2^32-1")
        if type(sid) is not int or not 0 <= sid <= _MAX_ID:
            raise RemoteProtocolError(RejectCategory.BAD_ENVELOPE,
                                      "session id must be 0..2^32-1", seq=seq)
        if type(ts) is int:
            ts = float(ts) if abs(ts) < 2**53 else math.inf
        if type(ts) is not float or not math.isfinite(ts):
            raise RemoteProtocolError(RejectCategory.BAD_ENVELOPE,
                                      "timestamp must be a finite float", seq=seq)
        if type(tag) is not bytes or len(tag) > 255:
            raise RemoteProtocolError(RejectCategory.BAD_ENVELOPE,
                                      "auth tag must be a bin of <= 255 bytes", seq=seq)
        if type(type_value) is not int:
            raise RemoteProtocolError(RejectCategory.BAD_ENVELOPE, "msg_type must be an int",
                                      seq=seq)
        entry = _DECODERS.get(type_value)
        if entry is None:
            raise RemoteProtocolError(RejectCategory.UNKNOWN_TYPE,
                                      f"message type 0x{type_value:02X}", seq=seq,
                                      msg_type=type_value, session_id=sid)
        msg_type, decoder = entry
        tag_wire = bytes((0xC4, len(tag))) + tag
        if not data.endswith(tag_wire):
            raise RemoteProtocolError(RejectCategory.BAD_ENVELOPE,
                                      "auth tag must be the last element, as bin 8", seq=seq)
        if self._null_auth:
            if tag:
                raise RemoteProtocolError(RejectCategory.BAD_AUTH,
                                          "unexpected authentication tag", seq=seq,
                                          msg_type=msg_type, session_id=sid)
        elif self._check is not None:
            problem = self._check(data[:-len(tag_wire)], tag, msg_type, seq, ts, sid)
            if problem is not None:
                raise RemoteProtocolError(problem[0], problem[1])
        elif not self.auth.verify(data[:-len(tag_wire)], tag):
            raise RemoteProtocolError(RejectCategory.BAD_AUTH, "authentication tag rejected",
                                      seq=seq, msg_type=msg_type, session_id=sid)
        if type(body) is not dict:
            raise RemoteProtocolError(RejectCategory.BAD_ENVELOPE,
                                      f"body must be a map, got {_tname(body)}", seq=seq,
                                      msg_type=msg_type, session_id=sid)
        walk_first = msg_type in self._walk_first
        if walk_first and _too_deep(body, lim.max_depth - 1):
            raise self._too_deep_error(seq, msg_type, sid)
        try:
            value = decoder(body)
        except _Bad as e:
            if not walk_first and _too_deep(body, lim.max_depth - 1):
                raise self._too_deep_error(seq, msg_type, sid) from None
            raise RemoteProtocolError(e.category, f"{msg_type.name} {_where(e)}", seq=seq,
                                      msg_type=msg_type, session_id=sid) from None
        return Message(msg_type, seq, ts, sid, value, tag)

    def _too_deep_error(self, seq: int, msg_type: MessageType, sid: int) -> RemoteProtocolError:
        return RemoteProtocolError(RejectCategory.TOO_DEEP,
                                   f"nesting deeper than {self.limits.max_depth}", seq=seq,
                                   msg_type=msg_type, session_id=sid)

    def _authentic(self, data: bytes, obj: tuple[Any, ...]) -> bool:
        """The datagram has a 7-element envelope whose tag verifies (no replay check)."""
        tag = obj[-1]
        if len(obj) != 7 or type(tag) is not bytes or not tag:
            return False
        tag_wire = bytes((0xC4, len(tag))) + tag
        return data.endswith(tag_wire) and self.auth.verify(data[:-len(tag_wire)], tag)


def _where(e: _Bad) -> str:
    path = "body"
    for p in e.path:
        path += p if p.startswith("[") else f".{p}"
    return f"{path}: {e.detail}"
