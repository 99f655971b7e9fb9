"""PDO engine of one emulated node: mappings compiled to precompiled ``struct.Struct``.

The communication (0x1400+n / 0x1800+n) and mapping (0x1600+n / 0x1A00+n) parameters are
read from the object store and each PDO is compiled once into a :class:`CompiledPdo`: one
little-endian ``struct.Struct`` for the whole frame (padding to the next valid CAN FD
length included) and an ``operator.itemgetter`` over the store's value dict. Sampling a
TPDO is then one ``itemgetter`` call and one ``pack``; an RPDO is one ``unpack_from``.
No canopen object is touched on the cyclic path.

Mapping entries are ``index << 16 | subindex << 8 | bits``; the bit length must equal the
object's size (whole bytes), dummy entries (indices 0x0002-0x0007) become pad bytes.
:func:`compile_pdo` raises :class:`SdoAbort` 0x06040041 for an object that cannot be
mapped and 0x06040042 when the mapping exceeds 64 bytes (8 on a classical CAN bus, where
a PDO is sent unpadded, as long as its mapping). :func:`classical_split` cuts a mapping
too long for a classical frame into PDOs of at most 8 bytes.

Transmission types: TPDOs 0-240 go out on every n-th SYNC (0 and 1: every SYNC); the
event-driven types 254/255 (and the event timer) are not produced. RPDOs 0-240 are
applied at the next SYNC, 254/255 on receipt.
"""

from __future__ import annotations

import operator
import struct
from collections.abc import Callable
from dataclasses import dataclass

from .od_store import AbortCode, Key, ObjectInfo, ObjectStore, SdoAbort, Value

#: Valid CAN FD data lengths.
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
MAX_PDO_BYTES = 64
#: The most a classical CAN frame carries.
CLASSICAL_PDO_BYTES = 8
PDO_NOT_VALID = 1 << 31

#: Dummy mapping indices and their byte size (CiA 301 static data types).
_DUMMY_SIZES = {0x0002: 1, 0x0003: 2, 0x0004: 4, 0x0005: 1, 0x0006: 2, 0x0007: 4}

TPDO_COMM, TPDO_MAP = 0x1800, 0x1A00
RPDO_COMM, RPDO_MAP = 0x1400, 0x1600


def fd_length(size: int) -> int:
    """The smallest valid CAN FD data length that holds ``size`` bytes."""
    for length in FD_LENGTHS:
        if length >= size:
            return length
    raise ValueError(f"{size} bytes do not fit a CAN FD frame")


def is_pdo_parameter(index: int) -> bool:
    """True for PDO communication and mapping parameter indices."""
    return 0x1400 <= index <= 0x1BFF


@dataclass(frozen=True)
class CompiledPdo:
    """One PDO ready for the cyclic path.

    ``keys`` are the mapped objects in order (dummies excluded); ``codec`` packs/unpacks
    them into a frame of ``frame_length`` bytes (``length`` of them mapped data).
    """

    number: int
    receive: bool
    cob_id: int
    enabled: bool
    trans_type: int
    keys: tuple[Key, ...]
    infos: tuple[ObjectInfo, ...]
    codec: struct.Struct
    length: int
    frame_length: int
    getter: Callable[[dict[Key, Value]], tuple[Value, ...]]

    @property
    def synchronous(self) -> bool:
        """Transmission types 0-240 are SYNC-driven."""
        return self.trans_type <= 240

    def pack(self, values: dict[Key, Value]) -> bytes:
        """Sample ``values`` into the frame bytes."""
        return self.codec.pack(*self.getter(values))


def _getter(keys: tuple[Key, ...]) -> Callable[[dict[Key, Value]], tuple[Value, ...]]:
    if not keys:
        return lambda values: ()
    if len(keys) == 1:
        single = keys[0]
        return lambda values: (values[single],)
    return operator.itemgetter(*keys)


def compile_pdo(store: ObjectStore, number: int, *, receive: bool, fd: bool = True
                ) -> CompiledPdo:
    """Compile PDO ``number`` (1-based) of ``store`` from its current parameters.

    :param fd: a CAN FD bus (up to 64 bytes, padded to a valid FD length); ``False``:
        classical CAN (up to 8 bytes, not padded).

    :raises SdoAbort: 0x06040041 an entry cannot be mapped, 0x06040042 too long.
    :raises KeyError: the PDO does not exist in this node's dictionary.
    """
    comm = (RPDO_COMM if receive else TPDO_COMM) + number - 1
    mapping = (RPDO_MAP if receive else TPDO_MAP) + number - 1
    values = store.values
    cob_raw = int(values[(comm, 1)])
    trans_type = int(values.get((comm, 2), 255))
    count = int(values[(mapping, 0)])
    fmt = ["<"]
    keys: list[Key] = []
    infos: list[ObjectInfo] = []
    length = 0
    for sub in range(1, count + 1):
        entry_key = (mapping, sub)
        if entry_key not in store:
            raise SdoAbort(AbortCode.PDO_LENGTH_EXCEEDED, f"0x{mapping:04X} has no entry {sub}")
        entry = int(values[entry_key])
        index, subindex, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
        if bits % 8:
            raise SdoAbort(AbortCode.CANNOT_BE_MAPPED, f"entry 0x{entry:08X}: bit-level mapping")
        if index in _DUMMY_SIZES:
            if bits != _DUMMY_SIZES[index] * 8:
                raise SdoAbort(AbortCode.CANNOT_BE_MAPPED, f"dummy 0x{entry:08X}")
            fmt.append(f"{bits // 8}x")
            length += bits // 8
            continue
        if (index, subindex) not in store:
            raise SdoAbort(AbortCode.CANNOT_BE_MAPPED, f"entry 0x{entry:08X}: no such object")
        info = store.info((index, subindex))
        char = info.struct_format
        allowed = info.writable if receive else info.readable
        if not info.pdo_mappable or char is None or not allowed or info.bits != bits:
            raise SdoAbort(AbortCode.CANNOT_BE_MAPPED, f"entry 0x{entry:08X} ({info.qualname})")
        fmt.append(char)
        keys.append(info.key)
        infos.append(info)
        length += bits // 8
    limit = MAX_PDO_BYTES if fd else CLASSICAL_PDO_BYTES
    if length > limit:
        raise SdoAbort(AbortCode.PDO_LENGTH_EXCEEDED,
                       f"{length} bytes > {limit}" + ("" if fd else " (classical CAN bus)"))
    frame_length = fd_length(length) if fd else length
    if frame_length > length:
        fmt.append(f"{frame_length - length}x")
    key_tuple = tuple(keys)
    return CompiledPdo(
        number=number,
        receive=receive,
        cob_id=cob_raw & 0x7FF,
        enabled=not cob_raw & PDO_NOT_VALID,
        trans_type=trans_type,
        keys=key_tuple,
        infos=tuple(infos),
        codec=struct.Struct("".join(fmt)),
        length=length,
        frame_length=frame_length,
        getter=_getter(key_tuple),
    )


def classical_split(entries: list[int], pdos: int) -> list[list[int]]:
    """Cut the mapping ``entries`` (in order) into at most ``pdos`` mappings of at most
    8 bytes each, an entry never split; the entries that do not fit are left out."""
    out: list[list[int]] = []
    size = CLASSICAL_PDO_BYTES * 8
    for entry in entries:
        bits = entry & 0xFF
        if size + bits > CLASSICAL_PDO_BYTES * 8:
            if len(out) == pdos:
                break
            out.append([])
            size = 0
        out[-1].append(entry)
        size += bits
    return out


def pdo_numbers(store: ObjectStore, *, receive: bool) -> list[int]:
    """The PDO numbers present in ``store`` (both parameter records exist)."""
    comm, mapping = (RPDO_COMM, RPDO_MAP) if receive else (TPDO_COMM, TPDO_MAP)
    return [
        n
        for n in range(1, 513)
        if comm + n - 1 in store.entries and mapping + n - 1 in store.entries
    ]


class PdoEngine:
    """The compiled PDOs of one node, and the RPDO data waiting for the next SYNC."""

    def __init__(self, store: ObjectStore, *, fd: bool = True) -> None:
        self._store = store
        self.fd = fd
        self._tpdo_numbers = pdo_numbers(store, receive=False)
        self._rpdo_numbers = pdo_numbers(store, receive=True)
        self.tpdos: list[CompiledPdo] = []
        self.rpdos: dict[int, CompiledPdo] = {}
        self._pending: dict[int, bytes] = {}
        self._sync_count = 0
        #: Errors found at the last compilation (a PDO in error is left out).
        self.errors: dict[tuple[bool, int], SdoAbort] = {}

    def compile(self) -> None:
        """(Re)compile every PDO from the store; PDOs in error are disabled."""
        tpdos: list[CompiledPdo] = []
        rpdos: dict[int, CompiledPdo] = {}
        self.errors.clear()
        with self._store.lock:
            for receive, numbers in ((False, self._tpdo_numbers), (True, self._rpdo_numbers)):
                for number in numbers:
                    try:
                        pdo = compile_pdo(self._store, number, receive=receive, fd=self.fd)
                    except SdoAbort as exc:
                        self.errors[(receive, number)] = exc
                        continue
                    if not pdo.enabled:
                        continue
                    if receive:
                        rpdos[pdo.cob_id] = pdo
                    else:
                        tpdos.append(pdo)
        self.tpdos = tpdos
        self.rpdos = rpdos
        self._pending.clear()

    def clear(self) -> None:
        """Drop every compiled PDO and pending RPDO (leaving OPERATIONAL)."""
        self._pending.clear()
        self._sync_count = 0

    def sample(self) -> list[tuple[int, bytes]]:
        """The ``(cob_id, data)`` of the TPDOs due at this SYNC (caller holds the lock)."""
        self._sync_count += 1
        values = self._store.values
        count = self._sync_count
        frames = []
        for pdo in self.tpdos:
            trans = pdo.trans_type
            if trans <= 1 or (trans <= 240 and count % trans == 0):
                frames.append((pdo.cob_id, pdo.codec.pack(*pdo.getter(values))))
        return frames

    def receive(self, cob_id: int, data: bytes) -> CompiledPdo | None:
        """Store RPDO data for the next SYNC.

        :return: the RPDO if it is event-driven (apply it now), else ``None``.
        """
        pdo = self.rpdos.get(cob_id)
        if pdo is None:
            return None
        if pdo.synchronous:
            self._pending[cob_id] = bytes(data)
            return None
        return pdo

    def take_pending(self) -> list[tuple[CompiledPdo, bytes]]:
        """The RPDO data received since the last SYNC, in COB-ID order."""
        if not self._pending:
            return []
        pending = self._pending
        self._pending = {}
        rpdos = self.rpdos
        return [(rpdos[cob], data) for cob, data in sorted(pending.items()) if cob in rpdos]
