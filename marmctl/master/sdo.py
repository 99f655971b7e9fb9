"""SDO access by EDS name or ``0xINDEX:SUB``, checked against the EDS before sending.

Theory of operation
-------------------
:class:`SdoService` resolves an object against the node's EDS
(:class:`~marmctl.od.dictionary.EdsDictionary`), converts and checks the value (access,
data type range, EDS ``LowLimit``/``HighLimit``) and only then transfers it with
canopen's SDO client (expedited or segmented). Nothing reaches the bus for a refused
request: :class:`~marmctl.errors.SdoValidationError`, quoting the EDS.

canopen's client is configured sanely per node: a response timeout
(``timeout_s``) and ``MAX_RETRIES = attempts`` (never 0, which loops forever). Its
errors become the master's: ``SdoAbortedError`` -> :class:`~marmctl.errors.SdoAbortError`
carrying the abort code and its CiA 301 text; ``SdoCommunicationError`` (timeout or an
unexpected response) -> :class:`~marmctl.errors.SdoTimeoutError`. One lock per node
serialises transfers (canopen's client keeps one response queue per node).

The canopen nodes get an *empty* object dictionary: canopen is the transport only;
types and limits come from our EDS model, which also reads the REAL32 limits canopen
ignores.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import can
import canopen
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from marmctl.errors import (
    SdoAbortError,
    SdoError,
    SdoTimeoutError,
    SdoValidationError,
    UnknownNodeError,
)
from marmctl.master.network import MasterNetwork
from marmctl.od.dictionary import EdsDictionary, ObjectAddress, ObjectEntry
from marmctl.od.tables import abort_text
from marmctl.od.values import decode

__all__ = ["ObjectInfo", "SdoService"]

#: how long to wait for a stray late SDO answer before asking again
_LATE_RESPONSE_SETTLE_S = 0.05


@dataclass(frozen=True)
class ObjectInfo:
    """One object as :meth:`SdoService.info` lists it (for the CLI and the link)."""

    index: int
    sub: int
    address: str
    name: str
    data_type: str
    access: str
    low: int | float | None
    high: int | float | None
    default: Any
    pdo_mappable: bool
    stored: bool

    def as_dict(self) -> dict[str, Any]:
        """A JSON-friendly dict (bytes defaults as hex)."""
        default = self.default.hex() if isinstance(self.default, bytes) else self.default
        return {
            "index": self.index, "sub": self.sub, "address": self.address, "name": self.name,
            "data_type": self.data_type, "access": self.access, "low": self.low,
            "high": self.high, "default": default, "pdo_mappable": self.pdo_mappable,
            "stored": self.stored,
        }


class SdoService:
    """SDO reads and writes for the configured nodes (and raw access to any node id).

    :param network: the master's network.
    :param dictionaries: node id -> its EDS model.
    :param timeout_s: SDO response timeout per request.
    :param attempts: requests sent before a timeout is reported (>= 1).
    """

    def __init__(
        self,
        network: MasterNetwork,
        dictionaries: Mapping[int, EdsDictionary],
        timeout_s: float = 0.5,
        attempts: int = 1,
    ) -> None:
        if attempts < 1:
            raise ValueError("attempts must be >= 1 (canopen's MAX_RETRIES=0 loops forever)")
        self.network = network
        self.dictionaries = dict(dictionaries)
        self.timeout_s = timeout_s
        self.attempts = attempts
        self._nodes: dict[int, canopen.RemoteNode] = {}
        self._locks: dict[int, threading.Lock] = {}
        self._guard = threading.Lock()

    # --- nodes ----------------------------------------------------------------------

    def remote_node(self, node_id: int) -> canopen.RemoteNode:
        """The canopen :class:`~canopen.RemoteNode` used as SDO transport for a node id
        (created on first use, with an empty object dictionary).

        :raises UnknownNodeError: the id is outside 1..127.
        """
        if not 1 <= node_id <= 127:
            raise UnknownNodeError(f"node id {node_id} is outside 1..127")
        with self._guard:
            node = self._nodes.get(node_id)
            if node is None:
                node = canopen.RemoteNode(node_id, canopen.ObjectDictionary())
                node.sdo.RESPONSE_TIMEOUT = self.timeout_s
                node.sdo.MAX_RETRIES = self.attempts
                node.sdo.RETRY_DELAY = 0.01
                self.network.add_node(node)
                self._nodes[node_id] = node
                self._locks[node_id] = threading.Lock()
            return node

    def dictionary(self, node_id: int) -> EdsDictionary:
        """The EDS model of a configured node.

        :raises UnknownNodeError: the node is not in the configuration.
        """
        od = self.dictionaries.get(node_id)
        if od is None:
            known = ", ".join(str(n) for n in sorted(self.dictionaries))
            raise UnknownNodeError(f"node {node_id} is not configured (configured: {known})")
        return od

    def resolve(self, node_id: int, obj: ObjectAddress, data_type: str | None = None
                ) -> ObjectEntry:
        """Resolve a name or address against the node's EDS (with ``data_type``, a key of
        :data:`marmctl.od.tables.RAW_TYPES`, an index the EDS lacks too).

        :raises UnknownNodeError: the node is not configured.
        :raises SdoValidationError: no such object, or a type the EDS contradicts.
        """
        try:
            return self.dictionary(node_id).resolve_typed(obj, data_type)
        except SdoValidationError as exc:
            raise SdoValidationError(f"node {node_id}: {exc}") from None

    # --- typed access ---------------------------------------------------------------

    def read(self, node_id: int, obj: ObjectAddress, data_type: str | None = None) -> Any:
        """Read an object and convert it by its EDS data type (or by ``data_type``, for
        an object outside the EDS: see :meth:`resolve`).

        :raises UnknownNodeError: the node is not configured.
        :raises SdoValidationError: no such object, or it is write-only (nothing sent).
        :raises SdoAbortError: the device aborted (code and CiA text).
        :raises SdoTimeoutError: no response in time.
        """
        od = self.dictionary(node_id)
        entry = self.resolve(node_id, obj, data_type)
        try:
            od.check_read(entry)
        except SdoValidationError as exc:
            raise SdoValidationError(f"node {node_id}: {exc}") from None
        data = self._transfer(node_id, entry.index, entry.sub, None, entry.describe())
        try:
            return decode(entry, data)
        except SdoValidationError as exc:
            raise SdoValidationError(f"node {node_id}: {exc}") from None

    def write(self, node_id: int, obj: ObjectAddress, value: Any,
              data_type: str | None = None) -> Any:
        """Convert, check and write a value (a Python value or a string to parse); with
        ``data_type`` also to an object outside the EDS (converted by that type only).

        :return: the value as written (converted to the data type).
        :raises UnknownNodeError: the node is not configured.
        :raises SdoValidationError: no such object, read-only, the value does not convert,
            does not fit the data type or lies outside the EDS limits (nothing sent).
        :raises SdoAbortError: the device aborted (code and CiA text).
        :raises SdoTimeoutError: no response in time.
        """
        od = self.dictionary(node_id)
        entry = self.resolve(node_id, obj, data_type)
        try:
            converted, data = od.check_write(entry, value, node_id)
        except SdoValidationError as exc:
            raise SdoValidationError(f"node {node_id}: {exc}") from None
        self._transfer(node_id, entry.index, entry.sub, data, entry.describe())
        return converted

    def info(self, node_id: int) -> list[ObjectInfo]:
        """Every object of the node's EDS: index, sub, name, type, access, limits, default,
        PDO-mappable, stored.

        :raises UnknownNodeError: the node is not configured.
        """
        return [
            ObjectInfo(
                index=e.index, sub=e.sub, address=e.address, name=e.name,
                data_type=e.data_type.name, access=e.access, low=e.low, high=e.high,
                default=e.default_for(node_id), pdo_mappable=e.pdo_mappable, stored=e.stored,
            )
            for e in self.dictionary(node_id)
        ]

    # --- raw access -----------------------------------------------------------------

    def read_raw(self, node_id: int, index: int, sub: int = 0) -> bytes:
        """Upload the bytes of index:sub from any node id (no EDS checks).

        :raises SdoAbortError: the device aborted.
        :raises SdoTimeoutError: no response in time.
        """
        return self._transfer(node_id, index, sub, None, f"0x{index:04X}:{sub}")

    def write_raw(self, node_id: int, index: int, sub: int, data: bytes) -> None:
        """Download bytes to index:sub of any node id (no EDS checks).

        :raises SdoAbortError: the device aborted.
        :raises SdoTimeoutError: no response in time.
        """
        self._transfer(node_id, index, sub, bytes(data), f"0x{index:04X}:{sub}")

    def write_raw_int(self, node_id: int, index: int, sub: int, value: int, size: int) -> None:
        """Download an unsigned integer of ``size`` bytes (used to configure PDOs).

        :raises SdoAbortError: the device aborted.
        :raises SdoTimeoutError: no response in time.
        """
        self.write_raw(node_id, index, sub, int(value).to_bytes(size, "little"))

    def _transfer(
        self, node_id: int, index: int, sub: int, data: bytes | None, what: str
    ) -> bytes:
        node = self.remote_node(node_id)
        lock = self._locks[node_id]
        with lock, self.network.awaiting_reply():
            try:
                try:
                    return self._transfer_once(node, index, sub, data)
                except SdoCommunicationError as exc:
                    if "instead" not in str(exc):
                        raise
                    # A late answer to an earlier, timed-out request was taken for this
                    # one (canopen only drains its queue before sending). Let the real
                    # answer arrive, drop it, and ask again once.
                    time.sleep(_LATE_RESPONSE_SETTLE_S)
                    node.sdo.responses = queue.Queue()
                    return self._transfer_once(node, index, sub, data)
            except SdoAbortedError as exc:
                raise SdoAbortError(exc.code, abort_text(exc.code), node_id, what) from None
            except SdoCommunicationError as exc:
                raise SdoTimeoutError(
                    f"node {node_id}: {what}: no valid SDO response within "
                    f"{self.timeout_s:g} s ({exc})"
                ) from None
            except can.CanError as exc:
                raise SdoError(f"node {node_id}: {what}: cannot send the SDO request: {exc}"
                               ) from exc

    @staticmethod
    def _transfer_once(node: Any, index: int, sub: int, data: bytes | None) -> bytes:
        if data is None:
            return bytes(node.sdo.upload(index, sub))
        node.sdo.download(index, sub, data)
        return data
