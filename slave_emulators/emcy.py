"""EMCY producer of one emulated node (CiA 301 §7.2.7).

An error is *reported* with its CiA error code and error-register bits: the error
register (0x1001) gets those bits plus bit 0 (generic), the code is pushed on the
pre-defined error field (0x1003, newest first, sub 0 = count), 0x603F takes the code
when the node has it, and an EMCY frame goes out on the COB-ID of 0x1014 (unless its
bit 31 says "not valid" or the NMT state does not allow EMCY): error code u16,
error register u8, 5 manufacturer bytes. :meth:`EmcyProducer.reset` clears the active
errors and sends the "error reset / no error" EMCY (code 0x0000).
"""

from __future__ import annotations

import struct
from collections.abc import Callable

from .od_store import ObjectStore

_FRAME = struct.Struct("<HB5s")

#: Error register bits.
GENERIC = 0x01
CURRENT = 0x02
VOLTAGE = 0x04
TEMPERATURE = 0x08
COMMUNICATION = 0x10
MANUFACTURER = 0x80

#: Error codes used by the emulator.
NO_ERROR = 0x0000
TEMPERATURE_DRIVE = 0x4310
BRAKE = 0x7121
ENCODER = 0x7305
HEARTBEAT_ERROR = 0x8130
PDO_LENGTH = 0x8210


class EmcyProducer:
    """Reports errors of one node.

    :param store: the node's objects (0x1001, 0x1003, 0x1014, 0x603F).
    :param send: sends ``(cob_id, data)`` on the bus.
    :param allowed: whether the NMT state allows EMCY now.
    """

    def __init__(
        self,
        store: ObjectStore,
        send: Callable[[int, bytes], None],
        allowed: Callable[[], bool],
    ) -> None:
        self._store = store
        self._send = send
        self._allowed = allowed
        self.active: dict[int, int] = {}
        history = store.entries.get(0x1003)
        self._history_size = max((s for s in history.members), default=0) if history else 0
        self._has_error_code = (0x603F, 0) in store
        #: Frames sent (emulator counter).
        self.sent = 0

    def error_register(self) -> int:
        bits = 0
        for value in self.active.values():
            bits |= value
        return (bits | GENERIC) if self.active else 0

    def report(self, code: int, register_bits: int = 0, manufacturer: bytes = b"") -> None:
        """Record error ``code`` and send its EMCY frame."""
        store = self._store
        with store.lock:
            self.active[code] = register_bits
            register = self.error_register()
            store.set((0x1001, 0), register)
            if self._history_size:
                count = int(store.get((0x1003, 0)))
                for sub in range(min(count + 1, self._history_size), 1, -1):
                    store.set((0x1003, sub), store.get((0x1003, sub - 1)))
                store.set((0x1003, 1), code & 0xFFFF)
                store.set((0x1003, 0), min(count + 1, self._history_size))
            if self._has_error_code:
                store.set((0x603F, 0), code & 0xFFFF)
        self._emit(code, register, manufacturer)

    def clear(self, code: int) -> None:
        """Forget an active error without sending anything."""
        with self._store.lock:
            self.active.pop(code, None)
            self._store.set((0x1001, 0), self.error_register())

    def reset(self) -> None:
        """Clear all active errors and send the "error reset" EMCY (code 0x0000)."""
        with self._store.lock:
            self.active.clear()
            self._store.set((0x1001, 0), 0)
            if self._has_error_code:
                self._store.set((0x603F, 0), 0)
        self._emit(NO_ERROR, 0, b"")

    def clear_history(self) -> None:
        """Empty the pre-defined error field (what writing 0 to 0x1003:0 does)."""
        with self._store.lock:
            for sub in range(1, self._history_size + 1):
                self._store.set((0x1003, sub), 0)
            if self._history_size:
                self._store.set((0x1003, 0), 0)

    def _emit(self, code: int, register: int, manufacturer: bytes) -> None:
        if not self._allowed():
            return
        cob = int(self._store.get((0x1014, 0)))
        if cob & (1 << 31):
            return
        self.sent += 1
        self._send(cob & 0x7FF, _FRAME.pack(code & 0xFFFF, register & 0xFF, manufacturer[:5]))
