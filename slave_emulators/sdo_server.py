"""Lean SDO server of one emulated node (CiA 301 §7.2.4), sans I/O.

Theory of operation
-------------------
The emulator hands every request frame addressed to 0x600 + node id to :meth:`SdoServer.handle`
together with the current time; the method returns the 8-byte response to send on
0x580 + node id, or ``None`` (no answer: an abort from the client, or a request the fault
injector silences). A transfer is in one of three states, kept in ``_transfer``:

* idle (``None``);
* a segmented **download** (:class:`_Download`): opened by an initiate without the
  expedited bit; segments must come with the toggle bit alternating from 0; the last one
  (``c`` = 1) commits the assembled bytes;
* a segmented **upload** (:class:`_Upload`): the value is read at the initiate and sent
  7 bytes per segment request, toggle alternating from 0.

A new initiate always replaces a pending transfer; an abort from the client clears it;
:meth:`SdoServer.expire` aborts (0x05040000) a transfer left idle for longer than
``timeout_s``. Expedited transfers never leave the idle state. Block transfers are not
supported (0x05040001).

Checks and their abort codes: object/subindex existence (0x06020000 / 0x06090011), access
(0x06010001 read of write-only, 0x06010002 write to read-only - at the INITIATE, before
any segment), length (0x06070012/0x06070013 against the data type, 0x06070010 when the
segments do not add up to the size announced by the initiate), value range (0x06090030,
0x06090031, 0x06090032) and device state (0x08000022) through the object store and the
device's validators, toggle bit (0x05030000), unknown command (0x05040001).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass, field

from .od_store import AbortCode, ObjectInfo, ObjectStore, SdoAbort, Value

_HEADER = struct.Struct("<BHB")
_ABORT = struct.Struct("<BHBI")
_INITIATE_SIZE = struct.Struct("<BHBI")

#: Commit a validated download: store the value and make it take effect. May raise
#: :class:`SdoAbort` (e.g. a command the device refuses in its present state).
Commit = Callable[[ObjectInfo, Value], None]


@dataclass
class _Download:
    info: ObjectInfo
    size: int | None
    last_activity: float
    toggle: int = 0
    buffer: bytearray = field(default_factory=bytearray)


@dataclass
class _Upload:
    info: ObjectInfo
    data: bytes
    last_activity: float
    toggle: int = 0
    offset: int = 0


def abort_frame(index: int, subindex: int, code: int) -> bytes:
    """The 8 bytes of an SDO abort transfer frame."""
    return _ABORT.pack(0x80, index, subindex, int(code))


class SdoServer:
    """SDO server for one node over its :class:`ObjectStore`.

    :param store: the node's objects.
    :param commit: stores a validated download and applies its effect.
    :param timeout_s: a segmented transfer idle this long is aborted with 0x05040000.
    """

    def __init__(self, store: ObjectStore, commit: Commit, *, timeout_s: float = 1.0) -> None:
        self._store = store
        self._commit = commit
        self.timeout_s = timeout_s
        self._transfer: _Download | _Upload | None = None
        self._muted: set[tuple[int, int | None]] = set()
        #: Requests handled / aborts sent (emulator counters).
        self.requests = 0
        self.aborts = 0

    # -- fault injection ---------------------------------------------------------------

    def mute(self, index: int, subindex: int | None = None) -> None:
        """Never answer requests for ``index`` (``subindex`` ``None`` = every subindex)."""
        self._muted.add((index, subindex))

    def unmute_all(self) -> None:
        """Answer every object again."""
        self._muted.clear()

    def _is_muted(self, index: int, subindex: int) -> bool:
        return bool(self._muted) and (
            (index, None) in self._muted or (index, subindex) in self._muted
        )

    # -- protocol ----------------------------------------------------------------------

    @property
    def busy(self) -> bool:
        """True while a segmented transfer is open."""
        return self._transfer is not None

    def reset(self) -> None:
        """Forget any open transfer (NMT reset communication)."""
        self._transfer = None

    def expire(self, now: float) -> bytes | None:
        """Abort a segmented transfer idle for longer than ``timeout_s``.

        :return: the abort frame to send, or ``None``.
        """
        transfer = self._transfer
        if transfer is None or now - transfer.last_activity <= self.timeout_s:
            return None
        self._transfer = None
        self.aborts += 1
        info = transfer.info
        return abort_frame(info.index, info.subindex, AbortCode.SDO_PROTOCOL_TIMED_OUT)

    def handle(self, data: bytes, now: float) -> bytes | None:
        """Process one request frame; return the response (``None``: send nothing)."""
        if len(data) < 8:
            data = bytes(data).ljust(8, b"\x00")
        self.requests += 1
        command = data[0]
        ccs = command >> 5
        if ccs == 4:  # abort from the client
            self._transfer = None
            return None
        if ccs in (1, 2, 5, 6):
            _, index, subindex = _HEADER.unpack_from(data)
            if self._is_muted(index, subindex):
                return None
        try:
            if ccs == 1:
                return self._initiate_download(data, now)
            if ccs == 0:
                return self._download_segment(data, now)
            if ccs == 2:
                return self._initiate_upload(data, now)
            if ccs == 3:
                return self._upload_segment(data, now)
            # 5 block upload, 6 block download, 7 undefined
            _, index, subindex = _HEADER.unpack_from(data)
            raise _Abort(index, subindex, AbortCode.INVALID_COMMAND_SPECIFIER)
        except _Abort as abort:
            self._transfer = None
            self.aborts += 1
            return abort_frame(abort.index, abort.subindex, abort.code)

    def _resolve(self, index: int, subindex: int) -> ObjectInfo:
        try:
            return self._store.resolve(index, subindex)
        except SdoAbort as exc:
            raise _Abort(index, subindex, exc.code) from None

    def _write(self, info: ObjectInfo, payload: bytes) -> None:
        try:
            _, value = self._store.prepare_write(info.index, info.subindex, payload)
            self._commit(info, value)
        except SdoAbort as exc:
            raise _Abort(info.index, info.subindex, exc.code) from None

    def _initiate_download(self, data: bytes, now: float) -> bytes:
        command, index, subindex = _HEADER.unpack_from(data)
        self._transfer = None
        info = self._resolve(index, subindex)
        try:
            self._store.check_writable(info)
        except SdoAbort as exc:
            raise _Abort(index, subindex, exc.code) from None
        expedited = bool(command & 0x02)
        size_indicated = bool(command & 0x01)
        object_size = info.size
        if expedited:
            if size_indicated:
                payload = data[4 : 8 - ((command >> 2) & 0x3)]
            else:
                payload = data[4 : 4 + min(object_size or 4, 4)]
            self._write(info, payload)
        else:
            size = _INITIATE_SIZE.unpack_from(data)[3] if size_indicated else None
            if size is not None and object_size is not None and size != object_size:
                code = AbortCode.LENGTH_TOO_HIGH if size > object_size else AbortCode.LENGTH_TOO_LOW
                raise _Abort(index, subindex, code)
            self._transfer = _Download(info, size, now)
        return _HEADER.pack(0x60, index, subindex) + b"\x00\x00\x00\x00"

    def _download_segment(self, data: bytes, now: float) -> bytes:
        transfer = self._transfer
        if not isinstance(transfer, _Download):
            raise _Abort(0, 0, AbortCode.INVALID_COMMAND_SPECIFIER)
        info = transfer.info
        command = data[0]
        toggle = (command >> 4) & 1
        if toggle != transfer.toggle:
            raise _Abort(info.index, info.subindex, AbortCode.TOGGLE_BIT_NOT_ALTERNATED)
        unused = (command >> 1) & 0x7
        transfer.buffer += data[1 : 8 - unused]
        transfer.last_activity = now
        transfer.toggle ^= 1
        if transfer.size is not None and len(transfer.buffer) > transfer.size:
            raise _Abort(info.index, info.subindex, AbortCode.TYPE_LENGTH_MISMATCH)
        if command & 0x01:  # last segment
            self._transfer = None
            if transfer.size is not None and len(transfer.buffer) != transfer.size:
                raise _Abort(info.index, info.subindex, AbortCode.TYPE_LENGTH_MISMATCH)
            self._write(info, bytes(transfer.buffer))
        return bytes((0x20 | (toggle << 4),)) + b"\x00" * 7

    def _initiate_upload(self, data: bytes, now: float) -> bytes:
        _, index, subindex = _HEADER.unpack_from(data)
        self._transfer = None
        info = self._resolve(index, subindex)
        try:
            self._store.check_readable(info)
            payload = self._store.read_bytes(index, subindex)
        except SdoAbort as exc:
            raise _Abort(index, subindex, exc.code) from None
        if 0 < len(payload) <= 4:
            command = 0x43 | ((4 - len(payload)) << 2)
            return _HEADER.pack(command, index, subindex) + payload.ljust(4, b"\x00")
        self._transfer = _Upload(info, payload, now)
        return _INITIATE_SIZE.pack(0x41, index, subindex, len(payload))

    def _upload_segment(self, data: bytes, now: float) -> bytes:
        transfer = self._transfer
        if not isinstance(transfer, _Upload):
            raise _Abort(0, 0, AbortCode.INVALID_COMMAND_SPECIFIER)
        info = transfer.info
        toggle = (data[0] >> 4) & 1
        if toggle != transfer.toggle:
            raise _Abort(info.index, info.subindex, AbortCode.TOGGLE_BIT_NOT_ALTERNATED)
        chunk = transfer.data[transfer.offset : transfer.offset + 7]
        transfer.offset += len(chunk)
        transfer.toggle ^= 1
        transfer.last_activity = now
        last = transfer.offset >= len(transfer.data)
        if last:
            self._transfer = None
        command = (toggle << 4) | ((7 - len(chunk)) << 1) | int(last)
        return bytes((command,)) + chunk.ljust(7, b"\x00")


class _Abort(Exception):
    def __init__(self, index: int, subindex: int, code: int) -> None:
        super().__init__(f"0x{index:04X}:{subindex} 0x{code:08X}")
        self.index = index
        self.subindex = subindex
        self.code = int(code)
