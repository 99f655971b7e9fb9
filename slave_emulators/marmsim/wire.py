"""The marmsim wire format: how CAN frames travel between the hub and its participants.

Everything is little-endian. A connection is a TCP byte stream that starts with a
handshake and then carries batches of frames in both directions.

Handshake
=========

The client speaks first with an 8-byte HELLO, the hub answers with an 8-byte WELCOME::

    HELLO    offset  size  field
             0       4     magic        b"MRMS"
             4       1     version      PROTOCOL_VERSION of the client (uint8)
             5       1     flags        bit 0 RECEIVE_OWN: echo my own frames back to me
                                        bit 1 FD: informational, the client is CAN FD capable
                                        bits 2-7 reserved, must be 0
             6       2     reserved     must be 0 (uint16)

    WELCOME  offset  size  field
             0       4     magic        b"MRMS"
             4       1     version      PROTOCOL_VERSION of the hub (uint8)
             5       1     status       0 OK, 1 VERSION_MISMATCH, 2 BAD_HELLO (uint8)
             6       2     reserved     0 (uint16)

Magic and version keep their offsets in every future version, so that two sides that
disagree can always tell each other why. On a status other than OK the hub closes the
connection right after the WELCOME.

Batches
=======

After the handshake both directions carry a sequence of batches. A batch is an 8-byte
header followed by ``body_length`` bytes holding exactly ``count`` frames::

    BATCH    offset  size  field
             0       4     body_length  bytes of frames that follow (uint32)
             4       2     count        number of frames in the body, 1..MAX_BATCH_FRAMES
             6       1     batch_flags  bit 0 ECHO: set by the hub on a batch it sends back
                                        to its own sender (receive_own_messages); clients
                                        send 0; bits 1-7 reserved, must be 0
             7       1     reserved     must be 0

    FRAME    offset  size  field
             0       8     timestamp    sender's time.time() in seconds (float64)
             8       4     arbitration_id  (uint32; <= 0x7FF standard, <= 0x1FFFFFFF extended)
             12      1     flags        bit 0 extended id, bit 1 remote, bit 2 error frame,
                                        bit 3 FD, bit 4 bitrate_switch,
                                        bit 5 error_state_indicator, bits 6-7 reserved (0)
             13      1     length       number of data bytes that follow; for a remote frame
                                        the requested length (DLC) and NO data bytes follow
             14      length data

Rules: a classic frame carries at most 8 data bytes; an FD frame carries one of the CAN FD
lengths 0-8, 12, 16, 20, 24, 32, 48, 64 (the encoder pads the data with zero bytes up to
the next valid length, as a CAN FD controller would); FD frames cannot be remote frames;
bitrate_switch and error_state_indicator require FD. A batch is at most MAX_BATCH_FRAMES
frames; the encoder splits longer lists into several batches. Anything else is a protocol
error: :class:`WireError` (a ``ValueError``) and the connection is closed, because a
length-prefixed stream cannot be trusted after a bad header.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Iterator, Sequence
from typing import NamedTuple

import can

__all__ = [
    "BATCH",
    "BATCH_FLAG_ECHO",
    "FD_LENGTHS",
    "FRAME",
    "HANDSHAKE",
    "HELLO_FLAG_FD",
    "HELLO_FLAG_RECEIVE_OWN",
    "MAGIC",
    "MAX_BATCH_BYTES",
    "MAX_BATCH_FRAMES",
    "MAX_FRAME_BYTES",
    "PROTOCOL_VERSION",
    "STATUS_BAD_HELLO",
    "STATUS_OK",
    "STATUS_VERSION_MISMATCH",
    "BatchSplitter",
    "Hello",
    "RawBatch",
    "StreamDecoder",
    "Welcome",
    "WireError",
    "batch_header",
    "decode_batch",
    "encode",
    "encode_body",
    "pack_hello",
    "pack_welcome",
    "padded_length",
    "unpack_hello",
    "unpack_welcome",
    "validate_body",
]

MAGIC = b"MRMS"
PROTOCOL_VERSION = 1

#: HELLO and WELCOME share one layout: magic, version, flags-or-status, reserved.
HANDSHAKE = struct.Struct("<4sBBH")
HELLO_FLAG_RECEIVE_OWN = 0x01
HELLO_FLAG_FD = 0x02
_HELLO_KNOWN_FLAGS = HELLO_FLAG_RECEIVE_OWN | HELLO_FLAG_FD

STATUS_OK = 0
STATUS_VERSION_MISMATCH = 1
STATUS_BAD_HELLO = 2
_STATUS_TEXT = {
    STATUS_OK: "ok",
    STATUS_VERSION_MISMATCH: "protocol version mismatch",
    STATUS_BAD_HELLO: "malformed handshake",
}

BATCH = struct.Struct("<IHBB")
BATCH_FLAG_ECHO = 0x01

FRAME = struct.Struct("<dIBB")

_F_EXTENDED = 0x01
_F_REMOTE = 0x02
_F_ERROR = 0x04
_F_FD = 0x08
_F_BRS = 0x10
_F_ESI = 0x20
_F_KNOWN = _F_EXTENDED | _F_REMOTE | _F_ERROR | _F_FD | _F_BRS | _F_ESI

FD_LENGTHS: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
_FD_LENGTH_SET = frozenset(FD_LENGTHS)
#: _PAD_TO[n] is the smallest valid CAN FD length >= n (a table: this is on the hot path).
_PAD_TO: tuple[int, ...] = tuple(min(v for v in FD_LENGTHS if v >= n) for n in range(65))
_ZEROS = bytes(64)

MAX_FRAME_BYTES = FRAME.size + 64
MAX_BATCH_FRAMES = 4096
MAX_BATCH_BYTES = MAX_BATCH_FRAMES * MAX_FRAME_BYTES

_MAX_STD_ID = 0x7FF
_MAX_EXT_ID = 0x1FFFFFFF


class WireError(ValueError):
    """A frame cannot be encoded, or received bytes violate the wire format."""


class Hello(NamedTuple):
    """A decoded HELLO: what the client asked for."""

    version: int
    receive_own_messages: bool
    fd: bool


class Welcome(NamedTuple):
    """A decoded WELCOME: the hub's version and verdict."""

    version: int
    status: int

    @property
    def status_text(self) -> str:
        """Human-readable status (``"ok"``, ``"protocol version mismatch"``, ...)."""
        return _STATUS_TEXT.get(self.status, f"unknown status {self.status}")


class RawBatch(NamedTuple):
    """One batch as it came off the stream, frames still encoded (the hub relays these)."""

    frame_count: int
    flags: int
    body: bytes


def pack_hello(
    *, receive_own_messages: bool, fd: bool = True, version: int = PROTOCOL_VERSION
) -> bytes:
    """Build the client's HELLO (``version`` is only overridden by tests)."""
    flags = (HELLO_FLAG_RECEIVE_OWN if receive_own_messages else 0) | (
        HELLO_FLAG_FD if fd else 0
    )
    return HANDSHAKE.pack(MAGIC, version, flags, 0)


def unpack_hello(data: bytes) -> Hello:
    """Parse a HELLO; the version is returned as-is so the hub can report a mismatch.

    :raises WireError: bad magic, size, unknown flags or non-zero reserved field.
    """
    if len(data) != HANDSHAKE.size:
        raise WireError(f"HELLO must be {HANDSHAKE.size} bytes, got {len(data)}")
    magic, version, flags, reserved = HANDSHAKE.unpack(data)
    if magic != MAGIC:
        raise WireError(f"bad HELLO magic {magic!r}, expected {MAGIC!r} (not a marmsim client?)")
    if version == PROTOCOL_VERSION and (flags & ~_HELLO_KNOWN_FLAGS or reserved):
        # Only judge the flags of our own version: another version may define more bits.
        raise WireError(f"HELLO has unknown flags 0x{flags:02x} or reserved 0x{reserved:04x}")
    return Hello(version, bool(flags & HELLO_FLAG_RECEIVE_OWN), bool(flags & HELLO_FLAG_FD))


def pack_welcome(status: int, version: int = PROTOCOL_VERSION) -> bytes:
    """Build the hub's WELCOME."""
    return HANDSHAKE.pack(MAGIC, version, status, 0)


def unpack_welcome(data: bytes) -> Welcome:
    """Parse a WELCOME.

    :raises WireError: bad magic or size (the peer is not a marmsim hub).
    """
    if len(data) != HANDSHAKE.size:
        raise WireError(f"WELCOME must be {HANDSHAKE.size} bytes, got {len(data)}")
    magic, version, status, _reserved = HANDSHAKE.unpack(data)
    if magic != MAGIC:
        raise WireError(f"bad WELCOME magic {magic!r}, expected {MAGIC!r} (not a marmsim hub?)")
    return Welcome(version, status)


def padded_length(length: int) -> int:
    """Return the smallest valid CAN FD data length >= ``length``.

    :raises WireError: ``length`` is negative or above 64.
    """
    if not 0 <= length <= 64:
        raise WireError(f"CAN FD frames carry at most 64 data bytes, got {length}")
    return _PAD_TO[length]


def _encode_frame(msg: can.Message, timestamp: float | None, parts: list[bytes]) -> None:
    """Append one frame's header and data to ``parts``; validate as a controller would."""
    flags = 0
    arbitration_id = msg.arbitration_id
    if msg.is_extended_id:
        flags |= _F_EXTENDED
        id_limit = _MAX_EXT_ID
    else:
        id_limit = _MAX_STD_ID
    if msg.is_error_frame:
        flags |= _F_ERROR
        # Error frames carry error-class bits in the id (socketcan), not a bus id.
        id_limit = _MAX_EXT_ID
    if not 0 <= arbitration_id <= id_limit:
        kind = "an extended" if msg.is_extended_id else "a standard"
        raise WireError(
            f"arbitration id 0x{arbitration_id:X} out of range for {kind} frame "
            f"(max 0x{id_limit:X}); set is_extended_id=True for 29-bit ids"
        )
    data = msg.data if msg.data is not None else b""
    length = len(data)
    if msg.is_fd:
        flags |= _F_FD
        if msg.is_remote_frame:
            raise WireError(f"id 0x{arbitration_id:X}: CAN FD has no remote frames")
        if length > 64:
            raise WireError(
                f"id 0x{arbitration_id:X}: CAN FD frame with {length} data bytes (max 64)"
            )
        padded = _PAD_TO[length]
        if msg.bitrate_switch:
            flags |= _F_BRS
        if msg.error_state_indicator:
            flags |= _F_ESI
    else:
        if msg.bitrate_switch or msg.error_state_indicator:
            raise WireError(
                f"id 0x{arbitration_id:X}: bitrate_switch/error_state_indicator need is_fd=True"
            )
        if msg.is_remote_frame:
            flags |= _F_REMOTE
            dlc = msg.dlc
            if not 0 <= dlc <= 8:
                raise WireError(f"id 0x{arbitration_id:X}: remote frame with DLC {dlc} (max 8)")
            parts.append(FRAME.pack(_ts(msg, timestamp), arbitration_id, flags, dlc))
            return
        if length > 8:
            raise WireError(
                f"id 0x{arbitration_id:X}: classic CAN frame with {length} data bytes "
                "(max 8); set is_fd=True for longer frames"
            )
        padded = length
    parts.append(FRAME.pack(_ts(msg, timestamp), arbitration_id, flags, padded))
    if length:
        parts.append(bytes(data))
    if padded != length:
        parts.append(_ZEROS[: padded - length])


def _ts(msg: can.Message, timestamp: float | None) -> float:
    return msg.timestamp if timestamp is None else timestamp


def encode_body(msgs: Sequence[can.Message], timestamp: float | None = None) -> bytes:
    """Encode up to MAX_BATCH_FRAMES messages as one batch body (no batch header).

    :param timestamp: stamp every frame with this time; ``None`` keeps ``msg.timestamp``.
    :raises WireError: a message is invalid (see the module rules) or there are too many.
    """
    if not 0 < len(msgs) <= MAX_BATCH_FRAMES:
        raise WireError(f"a batch holds 1..{MAX_BATCH_FRAMES} frames, got {len(msgs)}")
    parts: list[bytes] = []
    for msg in msgs:
        _encode_frame(msg, timestamp, parts)
    return b"".join(parts)


def batch_header(body_length: int, count: int, flags: int = 0) -> bytes:
    """Build a batch header."""
    return BATCH.pack(body_length, count, flags, 0)


def encode(msgs: Iterable[can.Message], timestamp: float | None = None) -> bytes:
    """Encode messages into one bytes blob of batches, ready for one ``sendall``.

    Lists longer than MAX_BATCH_FRAMES become several consecutive batches. An empty
    input gives ``b""``. Validation happens before anything is returned, so an invalid
    message never leaves half a batch behind.

    :param timestamp: stamp every frame with this time; ``None`` keeps ``msg.timestamp``.
    :raises WireError: a message is invalid.
    """
    msgs = list(msgs)
    out: list[bytes] = []
    for start in range(0, len(msgs), MAX_BATCH_FRAMES):
        chunk = msgs[start : start + MAX_BATCH_FRAMES]
        body = encode_body(chunk, timestamp)
        out.append(BATCH.pack(len(body), len(chunk), 0, 0))
        out.append(body)
    return b"".join(out)


def _iter_frames(body: bytes, count: int) -> Iterator[tuple[float, int, int, int, int]]:
    """Walk a batch body, validating every frame.

    Yields ``(timestamp, arbitration_id, flags, length, data_offset)``; ``length`` is the
    DLC for remote frames (which carry no data bytes).
    """
    offset = 0
    end = len(body)
    unpack_from = FRAME.unpack_from
    header_size = FRAME.size
    for index in range(count):
        if end - offset < header_size:
            raise WireError(f"batch truncated in the header of frame {index} of {count}")
        ts, arbitration_id, flags, length = unpack_from(body, offset)
        offset += header_size
        if flags & ~_F_KNOWN:
            raise WireError(f"frame {index}: reserved flag bits set (0x{flags:02x})")
        if flags & _F_FD:
            if flags & _F_REMOTE:
                raise WireError(f"frame {index}: CAN FD remote frame")
            if length not in _FD_LENGTH_SET:
                raise WireError(f"frame {index}: invalid CAN FD length {length}")
        else:
            if flags & (_F_BRS | _F_ESI):
                raise WireError(f"frame {index}: BRS/ESI without FD")
            if length > 8:
                raise WireError(f"frame {index}: classic frame with length {length}")
        limit = _MAX_EXT_ID if flags & (_F_EXTENDED | _F_ERROR) else _MAX_STD_ID
        if arbitration_id > limit:
            raise WireError(f"frame {index}: arbitration id 0x{arbitration_id:X} out of range")
        data_offset = offset
        if not flags & _F_REMOTE:
            offset += length
            if offset > end:
                raise WireError(f"frame {index}: data runs past the end of the batch")
        yield ts, arbitration_id, flags, length, data_offset
    if offset != end:
        raise WireError(f"batch has {end - offset} bytes after its {count} frames")


def validate_body(body: bytes, count: int) -> None:
    """Check a batch body without building messages (the hub's cheap gate).

    :raises WireError: the body is malformed.
    """
    for _ in _iter_frames(body, count):
        pass


_Message = can.Message
_new_message = can.Message.__new__


def decode_batch(
    body: bytes, count: int, *, is_rx: bool = True, channel: str | None = None
) -> list[can.Message]:
    """Decode a batch body into messages.

    Each message is what ``can.Message(..., check=False)`` builds from the frame, its
    slots set directly: the constructor's keyword handling was most of a busy master's
    receive cost (~3.3 against ~1.3 µs a frame, measured on 30-frame FD batches).

    :param is_rx: value for ``Message.is_rx`` (False for echoes of our own frames).
    :raises WireError: the body is malformed.
    """
    out: list[can.Message] = []
    append = out.append
    for ts, arbitration_id, flags, length, offset in _iter_frames(body, count):
        msg = _new_message(_Message)
        msg.timestamp = ts
        msg.arbitration_id = arbitration_id
        msg.is_extended_id = bool(flags & _F_EXTENDED)
        msg.is_remote_frame = remote = bool(flags & _F_REMOTE)
        msg.is_error_frame = bool(flags & _F_ERROR)
        msg.channel = channel
        msg.is_fd = bool(flags & _F_FD)
        msg.is_rx = is_rx
        msg.bitrate_switch = bool(flags & _F_BRS)
        msg.error_state_indicator = bool(flags & _F_ESI)
        msg.data = bytearray() if remote else bytearray(body[offset : offset + length])
        msg.dlc = length
        append(msg)
    return out


class BatchSplitter:
    """Incremental splitter: feed arbitrary TCP chunks, get whole batches back.

    Checks batch headers only; frame bodies are left to :func:`validate_body` or
    :func:`decode_batch`.
    """

    def __init__(self) -> None:
        self._buf = bytearray()

    @property
    def buffered(self) -> int:
        """Bytes held back waiting for the rest of a batch."""
        return len(self._buf)

    def feed(self, chunk: bytes) -> list[RawBatch]:
        """Add ``chunk`` and return every batch it completes, in stream order.

        :raises WireError: a batch header is invalid; the stream cannot be resynchronised.
        """
        buf = self._buf
        buf += chunk
        out: list[RawBatch] = []
        pos = 0
        avail = len(buf)
        header_size = BATCH.size
        while avail - pos >= header_size:
            body_length, count, flags, reserved = BATCH.unpack_from(buf, pos)
            if not 0 < count <= MAX_BATCH_FRAMES:
                raise WireError(f"batch header with {count} frames (1..{MAX_BATCH_FRAMES})")
            if body_length > count * MAX_FRAME_BYTES or body_length < count * FRAME.size:
                raise WireError(f"batch header: {body_length} bytes cannot hold {count} frames")
            if flags & ~BATCH_FLAG_ECHO or reserved:
                raise WireError(f"batch header: reserved bits set (0x{flags:02x}/0x{reserved:02x})")
            start = pos + header_size
            stop = start + body_length
            if stop > avail:
                break
            out.append(RawBatch(count, flags, bytes(buf[start:stop])))
            pos = stop
        if pos:
            del buf[:pos]
        return out


class StreamDecoder:
    """Incremental decoder: feed arbitrary TCP chunks, get ``can.Message`` objects back.

    Frames of ECHO batches (our own, sent back by the hub) get ``is_rx=False``.
    """

    def __init__(self, channel: str | None = None) -> None:
        self._splitter = BatchSplitter()
        self._channel = channel

    def feed(self, chunk: bytes) -> list[can.Message]:
        """Add ``chunk`` and return every message it completes, in stream order.

        :raises WireError: the stream is malformed.
        """
        out: list[can.Message] = []
        for batch in self._splitter.feed(chunk):
            out.extend(
                decode_batch(
                    batch.body,
                    batch.frame_count,
                    is_rx=not batch.flags & BATCH_FLAG_ECHO,
                    channel=self._channel,
                )
            )
        return out

    def iter_feed(self, chunk: bytes) -> Iterator[can.Message]:
        """Generator form of :meth:`feed`."""
        yield from self.feed(chunk)
