"""PDO mappings compiled into precompiled :class:`struct.Struct` codecs.

Theory of operation
-------------------
canopen's PDO variable API costs ~15–23 µs per frame each way (ARCHITECTURE.md), which
caps a 23-node cycle below 500 Hz. Here each PDO mapping — taken from the EDS default
mapping (``0x1600``/``0x1A00``) or given explicitly — is compiled once into a
:class:`PdoCodec`: a little-endian ``struct.Struct`` of the mapped objects in order, plus
(for the encoder) zero padding up to the next valid CAN FD length (0–8, 12, 16, 20, 24,
32, 48, 64). Decoding a TPDO is one ``unpack_from`` returning a tuple; encoding an RPDO
is one ``pack``. Fields keep their EDS names (``Statusword``,
``measurements.link_position_rad``) and :meth:`PdoCodec.field` turns a name or an
``0xINDEX:SUB`` address into the tuple position once, outside the hot path.

:func:`configure_pdo` writes a mapping to a node over SDO (CiA 301 procedure: the node in
PRE-OPERATIONAL, PDO disabled via bit 31 of its COB-ID, mapping count 0, entries, count,
transmission type, PDO enabled again).

Several PDOs per direction (a classical CAN bus: 8 bytes a frame, so a drive has TPDO1-4
and RPDO1-4): :func:`combine_pdos` joins a node's PDOs into one codec whose fields are
those of its parts in PDO order and whose ``parts`` are the frames; the rest of the
server sees one row per node either way. :func:`read_pdo_mappings` uploads a node's
enabled PDO mappings over SDO (what the master compiles on a classical bus, where the
EDS default, an FD layout, does not fit).
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Any

from marmctl.errors import PdoError, SdoValidationError
from marmctl.od.dictionary import EdsDictionary, ObjectAddress, ObjectEntry, PdoMapEntry
from marmctl.od.tables import DataType

__all__ = [
    "FD_LENGTHS",
    "PdoCodec",
    "PdoDirection",
    "combine_pdos",
    "compile_default_pdo",
    "compile_pdo",
    "configure_pdo",
    "fd_length",
    "read_pdo_mappings",
]

#: The data lengths a CAN FD frame can have.
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def fd_length(size: int) -> int:
    """The smallest valid CAN FD data length >= ``size``.

    :raises PdoError: more than 64 bytes.
    """
    for length in FD_LENGTHS:
        if length >= size:
            return length
    raise PdoError(f"{size} bytes do not fit a CAN FD frame (64 bytes at most)")


class PdoDirection(Enum):
    """TPDO: node -> master (decoded); RPDO: master -> node (encoded)."""

    TPDO = "tpdo"
    RPDO = "rpdo"

    @property
    def comm_index(self) -> int:
        """The communication parameter object of PDO 1 (0x1800 / 0x1400)."""
        return 0x1800 if self is PdoDirection.TPDO else 0x1400

    @property
    def map_index(self) -> int:
        """The mapping parameter object of PDO 1 (0x1A00 / 0x1600)."""
        return 0x1A00 if self is PdoDirection.TPDO else 0x1600


@dataclass(frozen=True)
class PdoCodec:
    """A compiled PDO: COB-ID, ordered fields and their precompiled struct.

    ``unpack(data)`` -> tuple of field values in mapping order (padding skipped);
    ``pack(*values)`` -> the padded frame payload.
    """

    node_id: int
    direction: PdoDirection
    cob_id: int
    entries: tuple[ObjectEntry, ...]  #: the mapped objects, in order (no padding)
    mapping: tuple[PdoMapEntry, ...]  #: the raw mapping, padding included
    payload: struct.Struct  #: the mapped bytes, no frame padding (decoding)
    frame: struct.Struct  #: mapped bytes + zero padding to the frame length (encoding)
    fd: bool
    number: int = 1  #: PDO number (1 = 0x1800/0x1A00 or 0x1400/0x1600)
    #: a node's several PDOs joined (:func:`combine_pdos`): the frames, in PDO order;
    #: empty for a single PDO
    parts: tuple[PdoCodec, ...] = ()

    @property
    def frames(self) -> tuple[PdoCodec, ...]:
        """The PDOs on the wire: the parts, or this PDO alone."""
        return self.parts or (self,)

    @property
    def names(self) -> tuple[str, ...]:
        """The field names in mapping order."""
        return tuple(e.name for e in self.entries)

    @property
    def size(self) -> int:
        """Mapped bytes."""
        return self.payload.size

    @property
    def frame_length(self) -> int:
        """Bytes on the wire (the FD length the payload is padded to)."""
        return self.frame.size

    @property
    def unpack(self) -> Callable[[Any], tuple[Any, ...]]:
        """``unpack(data)``: decode a received frame (may be longer than the payload).

        :raises struct.error: the frame is shorter than the mapping.
        """
        return self.payload.unpack_from

    @property
    def pack(self) -> Callable[..., bytes]:
        """``pack(*values)``: encode the padded frame payload.

        :raises struct.error: a value does not fit its field.
        """
        return self.frame.pack

    def field(self, obj: ObjectAddress) -> int:
        """The tuple position of a mapped object (by name, case-insensitive, or address).

        :raises PdoError: the object is not in this PDO.
        """
        if isinstance(obj, str):
            key = obj.strip().lower()
            for pos, entry in enumerate(self.entries):
                if entry.name.lower() == key:
                    return pos
        for pos, entry in enumerate(self.entries):
            if _matches(entry, obj):
                return pos
        raise PdoError(
            f"{obj!r} is not mapped in the {self.direction.name} of node {self.node_id} "
            f"(COB-ID 0x{self.cob_id:03X}); mapped: {', '.join(self.names)}"
        )

    def defaults(self) -> list[Any]:
        """The EDS default of every field, in order (0 where the EDS has none)."""
        values: list[Any] = []
        for entry in self.entries:
            value = entry.default_for(self.node_id)
            values.append(value if value is not None else _zero(entry.data_type))
        return values

    def decode_dict(self, data: bytes) -> dict[str, Any]:
        """Decode a frame into ``{name: value}`` (convenient, not for the hot path).

        :raises struct.error: the frame is shorter than the mapping.
        """
        return dict(zip(self.names, self.payload.unpack_from(data), strict=True))

    def map_values(self) -> list[int]:
        """The mapping entries as CiA 301 values ``index << 16 | sub << 8 | bits``."""
        values = []
        for item in self.mapping:
            if item.entry is None:
                values.append((_dummy_index(item.bits) << 16) | item.bits)
            else:
                values.append((item.entry.index << 16) | (item.entry.sub << 8) | item.bits)
        return values


def _matches(entry: ObjectEntry, obj: ObjectAddress) -> bool:
    if isinstance(obj, tuple):
        return (entry.index, entry.sub) == obj
    if isinstance(obj, int):
        return (entry.index, entry.sub) == (obj, 0)
    from marmctl.od.dictionary import parse_address

    address = parse_address(obj)
    return address is not None and (entry.index, entry.sub) == address


def _zero(data_type: DataType) -> Any:
    if data_type.is_float:
        return 0.0
    if data_type is DataType.BOOLEAN:
        return False
    return 0


_DUMMY = {8: 0x0005, 16: 0x0006, 32: 0x0007, 64: 0x001B}


def _dummy_index(bits: int) -> int:
    return _DUMMY.get(bits, 0x0005)


def compile_pdo(
    node_id: int,
    direction: PdoDirection,
    cob_id: int,
    mapping: Sequence[PdoMapEntry],
    fd: bool = True,
    number: int = 1,
) -> PdoCodec:
    """Compile a mapping into a :class:`PdoCodec`.

    :param number: the PDO number (1-512) whose parameters the mapping belongs to.
    :param fd: pad the encoded frame to a valid CAN FD length and allow up to 64 bytes;
        without it the PDO must fit 8 bytes (classic CAN).
    :raises PdoError: an entry is not byte aligned, has a type struct cannot pack (24/40/
        48/56-bit integers, strings), or the PDO does not fit a frame.
    """
    fmt = "<"
    entries: list[ObjectEntry] = []
    size = 0
    for item in mapping:
        if item.bits % 8:
            raise PdoError(
                f"node {node_id} {direction.name}: {item.bits}-bit entries are not supported "
                "(byte-aligned mappings only)"
            )
        if item.entry is None:
            fmt += f"{item.bits // 8}x"
        else:
            code = item.entry.data_type.struct_format
            if code is None or item.entry.data_type.bits != item.bits:
                raise PdoError(
                    f"node {node_id} {direction.name}: cannot compile "
                    f"{item.entry.describe()} ({item.bits} bits)"
                )
            fmt += code
            entries.append(item.entry)
        size += item.bits // 8
    limit = 64 if fd else 8
    if size > limit:
        raise PdoError(
            f"node {node_id} {direction.name}: {size} mapped bytes exceed the "
            f"{limit}-byte {'CAN FD' if fd else 'classic CAN'} frame"
        )
    payload = struct.Struct(fmt)
    length = fd_length(size) if fd else size
    frame = struct.Struct(fmt + (f"{length - size}x" if length > size else ""))
    return PdoCodec(
        node_id=node_id,
        direction=direction,
        cob_id=cob_id,
        entries=tuple(entries),
        mapping=tuple(mapping),
        payload=payload,
        frame=frame,
        fd=fd,
        number=number,
    )


def combine_pdos(parts: Sequence[PdoCodec]) -> PdoCodec:
    """One codec for a node's several PDOs of one direction: fields in PDO order,
    ``payload`` the parts' mapped bytes back to back (``frame`` likewise: pack a row
    with it, then cut it at the parts' sizes). A single part is returned as it is.

    :raises PdoError: no parts, or parts of different nodes or directions.
    """
    if not parts:
        raise PdoError("combine_pdos(): no PDOs")
    if len(parts) == 1:
        return parts[0]
    first = parts[0]
    if any(p.node_id != first.node_id or p.direction is not first.direction for p in parts):
        raise PdoError("combine_pdos(): PDOs of different nodes or directions")
    fmt = "<" + "".join(p.payload.format.lstrip("<") for p in parts)
    return PdoCodec(
        node_id=first.node_id,
        direction=first.direction,
        cob_id=first.cob_id,
        entries=tuple(e for p in parts for e in p.entries),
        mapping=tuple(m for p in parts for m in p.mapping),
        payload=struct.Struct(fmt),
        frame=struct.Struct(fmt),
        fd=first.fd,
        number=first.number,
        parts=tuple(parts),
    )


def read_pdo_mappings(
    read: Callable[[int, int], int],
    eds: EdsDictionary,
    node_id: int,
    direction: PdoDirection,
    fd: bool = True,
) -> PdoCodec | None:
    """Upload a node's enabled PDOs of one direction over SDO and compile them (joined
    by :func:`combine_pdos` when there are several).

    :param read: ``read(index, sub)`` -> the unsigned value of an SDO upload.
    :return: the codec, or ``None`` when no PDO of the EDS is enabled on the node.
    :raises PdoError: a mapping names an object the EDS lacks, or does not compile.
    :raises SdoError: an upload failed.
    """
    parts: list[PdoCodec] = []
    for number in range(1, 513):
        comm = direction.comm_index + number - 1
        mapping_index = direction.map_index + number - 1
        if eds.get(comm) is None or eds.get(mapping_index) is None:
            continue
        cob_id = read(comm, 1)
        if cob_id & 0x80000000:
            continue
        mapping: list[PdoMapEntry] = []
        for sub in range(1, read(mapping_index, 0) + 1):
            try:
                mapping.append(eds.decode_map_entry(read(mapping_index, sub)))
            except ValueError as exc:
                raise PdoError(f"node {node_id} {direction.name}{number}: {exc}") from None
        if mapping:
            parts.append(compile_pdo(node_id, direction, cob_id & 0x7FF, mapping, fd=fd,
                                     number=number))
    return combine_pdos(parts) if parts else None


def compile_default_pdo(
    eds: EdsDictionary,
    node_id: int,
    direction: PdoDirection,
    fd: bool = True,
    objects: Sequence[ObjectAddress] | None = None,
) -> PdoCodec | None:
    """Compile PDO 1 of a node from its EDS default mapping (or from ``objects``).

    :param objects: an explicit mapping (names or addresses) instead of the EDS default;
        each must be PDO-mappable and, for an RPDO, writable.
    :return: the codec, or ``None`` when the EDS has no such PDO (e.g. no RPDO).
    :raises PdoError: the mapping is invalid or does not compile.
    """
    comm = direction.comm_index
    cob_id = eds.default_int(comm, 1, node_id)
    if cob_id is None:
        return None
    if objects is None:
        try:
            mapping = eds.default_pdo_mapping(direction.map_index)
        except ValueError as exc:
            raise PdoError(str(exc)) from None
        if mapping is None:
            return None
    else:
        mapping = []
        for obj in objects:
            try:
                entry = eds.resolve(obj)
            except SdoValidationError as exc:
                raise PdoError(str(exc)) from None
            if not entry.pdo_mappable:
                raise PdoError(f"{entry.describe()} is not PDO-mappable per {eds.file_name}")
            if direction is PdoDirection.RPDO and not entry.writable:
                raise PdoError(f"{entry.describe()} is read-only per {eds.file_name}: "
                               "an RPDO cannot map it")
            bits = entry.data_type.bits
            if bits is None:
                raise PdoError(f"{entry.describe()} has no fixed size")
            mapping.append(PdoMapEntry(entry, bits))
    return compile_pdo(node_id, direction, cob_id & 0x7FF, mapping, fd=fd)


def configure_pdo(
    write: Callable[[int, int, int, int], None],
    codec: PdoCodec,
    transmission_type: int = 1,
) -> None:
    """Write ``codec``'s mapping to the node over SDO (node must be PRE-OPERATIONAL);
    a combined codec (:func:`combine_pdos`) writes each of its parts.

    :param write: ``write(index, sub, value, size_bytes)`` doing an SDO download (for
        instance :meth:`marmctl.master.sdo.SdoService.write_raw_int`).
    :param transmission_type: 1 = synchronous, every SYNC.
    :raises PdoError: a step failed (the message names it; the SDO error is chained).
    """
    if codec.parts:
        for part in codec.parts:
            configure_pdo(write, part, transmission_type)
        return
    comm = codec.direction.comm_index + codec.number - 1
    mapping_index = codec.direction.map_index + codec.number - 1
    values = codec.map_values()
    steps: list[tuple[str, int, int, int, int]] = [
        ("disable the PDO", comm, 1, 0x80000000 | codec.cob_id, 4),
        ("clear the mapping", mapping_index, 0, 0, 1),
    ]
    for sub, value in enumerate(values, start=1):
        steps.append((f"write mapping entry {sub}", mapping_index, sub, value, 4))
    steps += [
        ("set the mapping count", mapping_index, 0, len(values), 1),
        ("set the transmission type", comm, 2, transmission_type, 1),
        ("enable the PDO", comm, 1, codec.cob_id, 4),
    ]
    for what, index, sub, value, size in steps:
        try:
            write(index, sub, value, size)
        except Exception as exc:
            raise PdoError(
                f"node {codec.node_id} {codec.direction.name}: cannot {what} "
                f"(0x{index:04X}:{sub} = 0x{value:X}): {exc}"
            ) from exc
