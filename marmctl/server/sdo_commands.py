"""SDO_READ, SDO_WRITE and SDO_INFO: the server's SDO commands on the master.

:class:`SdoCommands` checks every item against the EDS before the bus sees any of it (a
name that does not resolve, a write-only object to read, a value out of the EDS limits,
an object the RPDOs carry: the whole request is refused), then reads or writes in order
under the bridge's SDO lock (one SDO conversation at a time with the drives' limit
reads). A read reports every object, a write stops at the first abort; a timeout is
reported as CiA 301 abort 0x05040000.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, TypeVar

from marmctl.config import RobotConfig
from marmctl.errors import (
    SdoAbortError,
    SdoError,
    SdoTimeoutError,
    SdoValidationError,
    UnknownNodeError,
)
from marmctl.master.master import Master
from marmctl.master.pdo import PdoCodec
from marmctl.od.dictionary import ObjectEntry
from marmctl.od.tables import SDO_PROTOCOL_TIMED_OUT, abort_text
from marmctl.protocol.messages import (
    SdoAssignment,
    SdoInfoReply,
    SdoKey,
    SdoObjectInfo,
    SdoReadReply,
    SdoResult,
    SdoWriteReply,
    Status,
)
from marmctl.protocol.session import CommandResult

__all__ = ["LIMIT_INDICES", "SDO_TIMEOUT_ABORT", "SdoCommands"]

#: CiA 301 abort code for an SDO request the device did not answer in time
SDO_TIMEOUT_ABORT = SDO_PROTOCOL_TIMED_OUT
_SDO_TIMEOUT_TEXT = abort_text(SDO_PROTOCOL_TIMED_OUT)
#: CiA 301 "Data type does not match, length of service parameter does not match": what
#: an upload whose length does not fit the type (the EDS's or the raw --type) reports
_TYPE_MISMATCH_ABORT = 0x06070010
#: the objects of the joint limits (0x2010) and the encoder offset (0x2011): a write
#: there invalidates the bridge's cached limits of that drive
LIMIT_INDICES = frozenset({0x2010, 0x2011})

_Item = TypeVar("_Item", SdoKey, SdoAssignment)


def _names(ids: Iterable[int]) -> str:
    return ", ".join(str(i) for i in ids)


class SdoCommands:
    """The SDO commands of the server (run them in the command worker thread).

    :param master: the CANopen master.
    :param config: the robot configuration (the nodes an SDO may address).
    :param rpdo_codecs: the RPDO codecs of the cyclic exchange (objects they carry are
        not written by SDO).
    :param lock: held around the bus traffic (shared with the joint limits' reads).
    :param on_limit_write: called with a node id before a write to its limits
        (:data:`LIMIT_INDICES`).
    """

    def __init__(self, master: Master, config: RobotConfig,
                 rpdo_codecs: Mapping[int, PdoCodec], lock: threading.Lock,
                 on_limit_write: Callable[[int], None]) -> None:
        self._master = master
        self._config = config
        self._rpdo_codecs = rpdo_codecs
        self._lock = lock
        self._on_limit_write = on_limit_write

    def _check_nodes(self, node_ids: Iterable[int]) -> CommandResult | None:
        configured = {n.node_id for n in self._config.nodes}
        bad = sorted({n for n in node_ids if n not in configured})
        if bad:
            return CommandResult.nack(Status.UNKNOWN_MOTOR,
                                      f"node(s) {_names(bad)} not configured "
                                      f"(configured: {_names(sorted(configured))})")
        return None

    def _staged(self, items: Sequence[_Item],
                refuse: Callable[[_Item, ObjectEntry], CommandResult | None]
                ) -> tuple[list[tuple[_Item, ObjectEntry]], CommandResult | None]:
        """Each item with its dictionary entry, or the first refusal: a node that is not
        configured, a name that does not resolve (BAD_REQUEST), what ``refuse`` says
        of an item and its entry (checked in item order)."""
        refusal = self._check_nodes(i.node_id for i in items)
        if refusal is not None:
            return [], refusal
        staged = []
        for item in items:
            try:
                entry = self._master.sdo.resolve(item.node_id, item.obj, item.data_type)
            except SdoValidationError as exc:
                return [], CommandResult.nack(Status.BAD_REQUEST,
                                              _node_text(item.node_id, exc))
            refusal = refuse(item, entry)
            if refusal is not None:
                return [], refusal
            staged.append((item, entry))
        return staged, None

    def _refuse_read(self, item: SdoKey, entry: ObjectEntry) -> CommandResult | None:
        try:
            self._master.dictionaries[item.node_id].check_read(entry)
        except SdoValidationError as exc:
            return CommandResult.nack(Status.BAD_REQUEST, _node_text(item.node_id, exc))
        return None

    def _refuse_write(self, item: SdoAssignment, entry: ObjectEntry) -> CommandResult | None:
        try:
            self._master.dictionaries[item.node_id].check_write(entry, item.value,
                                                                item.node_id)
        except SdoValidationError as exc:
            return CommandResult.nack(Status.OUT_OF_RANGE, _node_text(item.node_id, exc))
        codec = self._rpdo_codecs.get(item.node_id)
        if codec is not None and any(e.index == entry.index and e.sub == entry.sub
                                     for e in codec.entries):
            return CommandResult.nack(
                Status.NOT_ALLOWED, f"node {item.node_id}: {entry.describe()} is process "
                                    "data (RPDO): the server writes it every cycle; use "
                                    "the motor commands")
        return None

    def read(self, items: Sequence[SdoKey]) -> CommandResult:
        """SDO_READ of several objects: every object is read; NACK SDO_ABORT (with every
        result) if one aborted or timed out (abort code 0x05040000). Names that do not
        resolve, or write-only objects, refuse the whole request (nothing is read)."""
        staged, refusal = self._staged(items, self._refuse_read)
        if refusal is not None:
            return refusal
        results = []
        failed = False
        with self._lock:
            for item, entry in staged:
                try:
                    value = self._master.sdo_read(item.node_id, (entry.index, entry.sub),
                                                  item.data_type)
                    results.append(SdoResult(item.node_id, item.obj, entry.index, entry.sub,
                                             _wire_value(value), 0, ""))
                except SdoAbortError as exc:
                    failed = True
                    results.append(SdoResult(item.node_id, item.obj, entry.index, entry.sub,
                                             None, exc.code, exc.text[:512]))
                except SdoValidationError as exc:  # the answer does not fit the type
                    failed = True
                    results.append(SdoResult(item.node_id, item.obj, entry.index, entry.sub,
                                             None, _TYPE_MISMATCH_ABORT,
                                             f"{abort_text(_TYPE_MISMATCH_ABORT)}: {exc}"
                                             [:512]))
                except (SdoTimeoutError, SdoError) as exc:
                    failed = True
                    results.append(SdoResult(item.node_id, item.obj, entry.index, entry.sub,
                                             None, SDO_TIMEOUT_ABORT,
                                             f"{_SDO_TIMEOUT_TEXT}: {exc}"[:512]))
        reply = SdoReadReply(tuple(results))
        if failed:
            return CommandResult(Status.SDO_ABORT, "an SDO read failed", reply)
        return CommandResult.ok(reply)

    def write(self, items: Sequence[SdoAssignment]) -> CommandResult:
        """SDO_WRITE of several objects, in order, stopping at the first abort. Every
        item is checked first (name, access, type, EDS limits; objects the RPDO carries
        are refused: the server drives them every cycle): a refusal writes nothing."""
        staged, refusal = self._staged(items, self._refuse_write)
        if refusal is not None:
            return refusal
        results = []
        with self._lock:
            for item, entry in staged:
                if entry.index in LIMIT_INDICES:
                    self._on_limit_write(item.node_id)
                try:
                    value = self._master.sdo_write(item.node_id, (entry.index, entry.sub),
                                                   item.value, item.data_type)
                    results.append(SdoResult(item.node_id, item.obj, entry.index, entry.sub,
                                             _wire_value(value), 0, ""))
                except SdoAbortError as exc:
                    results.append(SdoResult(item.node_id, item.obj, entry.index, entry.sub,
                                             None, exc.code, exc.text[:512]))
                    return CommandResult(Status.SDO_ABORT,
                                         f"node {item.node_id} aborted the write of {item.obj}",
                                         SdoWriteReply(tuple(results)))
                except SdoError as exc:
                    results.append(SdoResult(item.node_id, item.obj, entry.index, entry.sub,
                                             None, SDO_TIMEOUT_ABORT,
                                             f"{_SDO_TIMEOUT_TEXT}: {exc}"[:512]))
                    return CommandResult(Status.SDO_ABORT,
                                         f"node {item.node_id}: the write of {item.obj} "
                                         "timed out", SdoWriteReply(tuple(results)))
        return CommandResult.ok(SdoWriteReply(tuple(results)))

    def info(self, node_id: int) -> CommandResult:
        """SDO_INFO: a node's object dictionary from its EDS."""
        try:
            infos = self._master.sdo_info(node_id)
        except UnknownNodeError as exc:
            return CommandResult.nack(Status.UNKNOWN_MOTOR, str(exc))
        objects = tuple(
            SdoObjectInfo(i.index, i.sub, i.name[:128], i.data_type, i.access,
                          _opt_value(i.low), _opt_value(i.high), _opt_value(i.default),
                          i.pdo_mappable, i.stored)
            for i in infos[:1024])
        return CommandResult.ok(SdoInfoReply(node_id, objects))


def _node_text(node_id: int, exc: Exception) -> str:
    text = str(exc)
    return text if text.startswith(f"node {node_id}") else f"node {node_id}: {text}"


def _wire_value(value: Any) -> int | float | bool | str | bytes:
    if isinstance(value, (bool, int, float, str, bytes)):
        return value
    if isinstance(value, bytearray):
        return bytes(value)
    return str(value)


def _opt_value(value: Any) -> int | float | bool | str | bytes | None:
    return None if value is None else _wire_value(value)
