"""The CANopen master: one object that owns the network, SDO, NMT, heartbeat, EMCY,
discovery and the cyclic exchange of the configured nodes.

Theory of operation
-------------------
:class:`Master` is built from a :class:`~marmctl.config.RobotConfig` and a python-can
bus (or opens one from ``config.bus``). It knows nothing about what is on the other
side of the bus: the configuration and the EDS files are all it uses.

* one receiver thread (:class:`~marmctl.master.network.MasterNetwork`) dispatches
  frames: heartbeats (0x701..0x77F) to the :class:`HeartbeatConsumer`, EMCY
  (0x081..0x0FF) to the :class:`EmcyConsumer`, TPDOs to the cyclic exchange, everything
  else (SDO responses) to canopen;
* a heartbeat poller thread reports lost nodes (every ``period / 10``) and produces the
  master's own heartbeat (node :data:`MASTER_NODE_ID`, the bus's heartbeat period);
  :meth:`Master.configure_heartbeat_consumers` makes the drives consume it (0x1016), so
  they stop by their 0x6007 reaction when the master's process is gone;
* SDO by name or index through :class:`~marmctl.master.sdo.SdoService`;
* :attr:`Master.cyclic` compiles one TPDO decoder per node and one RPDO encoder per
  node with an RPDO, from the EDS default mappings (or the ``mappings`` argument).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import can

from marmctl.config import DeviceClass, NodeConfig, RobotConfig
from marmctl.errors import MasterError, PdoError, SdoTimeoutError, UnknownNodeError
from marmctl.master.cyclic import CyclicExchange
from marmctl.master.discovery import Discovery, DiscoveryReport
from marmctl.master.emcy import EmcyConsumer, EmcyEvent
from marmctl.master.heartbeat import HeartbeatConsumer, HeartbeatEvent, NmtState
from marmctl.master.network import MasterNetwork, open_bus
from marmctl.master.nmt import NmtCommand, NmtController
from marmctl.master.pdo import (
    PdoCodec,
    PdoDirection,
    compile_default_pdo,
    configure_pdo,
    read_pdo_mappings,
)
from marmctl.master.sdo import ObjectInfo, SdoService
from marmctl.od.check import log_eds_findings
from marmctl.od.dictionary import EdsDictionary, ObjectAddress, load_eds
from marmctl.scheduling import os_named

__all__ = ["CONSUMER_TIME_PERIODS", "MASTER_NODE_ID", "Master"]

#: the node id of the master's own heartbeat (0x700 + id), consumed by the drives
MASTER_NODE_ID = 0x7F
#: the drives' consumer time (0x1016) in the master's heartbeat periods
CONSUMER_TIME_PERIODS = 2.5

LOG = logging.getLogger(__name__)


class Master:
    """The CANopen master of the configured nodes.

    :param config: the robot configuration (nodes, EDS files, bus).
    :param bus: a python-can bus; ``None`` opens one from ``config.bus`` (and
        :meth:`close` shuts it down; a given bus is left to its owner).
    :param sdo_timeout_s: SDO response timeout per request.
    :param sdo_attempts: SDO requests sent before a timeout is reported (>= 1).
    :param lost_after_periods: heartbeat periods without a heartbeat before a node is
        reported lost (<= 2.5 keeps detection within 3 periods).
    :raises ConfigError: an EDS file of the configuration cannot be read.
    :raises MasterError: the bus cannot be opened.
    """

    def __init__(
        self,
        config: RobotConfig,
        bus: can.BusABC | None = None,
        *,
        sdo_timeout_s: float = 0.5,
        sdo_attempts: int = 1,
        lost_after_periods: float = 2.5,
    ) -> None:
        from marmctl.errors import ConfigError

        self.config = config
        self._owns_bus = bus is None
        self.bus = bus if bus is not None else open_bus(config.bus)
        self.dictionaries: dict[int, EdsDictionary] = {}
        for node in config.nodes:
            try:
                self.dictionaries[node.node_id] = load_eds(node.eds_path)
            except (OSError, ValueError) as exc:
                raise ConfigError(f"node {node.node_id} ({node.name}): cannot read "
                                  f"{node.eds_path}: {exc}") from exc
        for path in sorted({node.eds_path for node in config.nodes}):
            log_eds_findings(path)
        self.network = MasterNetwork(self.bus, fd=config.bus.fd)
        self.sdo = SdoService(self.network, self.dictionaries, sdo_timeout_s, sdo_attempts)
        self.heartbeat = HeartbeatConsumer(lost_after=lost_after_periods)
        self.emcy = EmcyConsumer()
        self.nmt = NmtController(self.network, self.heartbeat)
        for node in config.nodes:
            self.heartbeat.watch(node.node_id, self.heartbeat_period_s(node.node_id))
        for node_id in range(1, 128):
            self.network.fast_handlers[0x700 + node_id] = self._heartbeat_handler(node_id)
            self.network.fast_handlers[0x80 + node_id] = self._emcy_handler(node_id)
        for node in config.nodes:
            self.sdo.remote_node(node.node_id)
        self._cyclic: CyclicExchange | None = None
        self._closed = threading.Event()
        self.network.start()
        self._poller = threading.Thread(
            target=os_named(self._poll_heartbeats, "marm-master-heartbeat"),
            name="marm-master-heartbeat", daemon=True)
        self._poller.start()

    def service_threads(self) -> tuple[threading.Thread, ...]:
        """The master's own threads: the receiver (every frame of the bus) and the
        heartbeat producer/consumer poller, for a caller that schedules them."""
        rx = self.network.rx_thread
        return (self._poller,) if rx is None else (rx, self._poller)

    # --- frames -----------------------------------------------------------------------

    def _heartbeat_handler(self, node_id: int) -> Callable[[can.Message], None]:
        feed = self.heartbeat.on_heartbeat
        monotonic = time.monotonic

        def on_heartbeat(msg: can.Message) -> None:
            if msg.data:
                feed(node_id, msg.data[0], monotonic())

        return on_heartbeat

    def _emcy_handler(self, node_id: int) -> Callable[[can.Message], None]:
        feed = self.emcy.on_frame

        def on_emcy(msg: can.Message) -> None:
            if msg.data:
                feed(node_id, msg.data, msg.timestamp)

        return on_emcy

    def _poll_heartbeats(self) -> None:
        periods = [self.heartbeat_period_s(n.node_id) for n in self.config.nodes]
        interval = max(0.002, min([p for p in periods if p > 0] or [0.1]) / 10)
        produce_s = self.config.bus.heartbeat_period_ms / 1000.0
        next_beat = time.monotonic()
        while not self._closed.wait(interval):
            now = time.monotonic()
            self.heartbeat.poll(now)
            if produce_s > 0 and now >= next_beat:
                # the master's own heartbeat (NMT OPERATIONAL): the drives' consumers
                # (0x1016) stop them by 0x6007 when this process is gone
                next_beat = max(next_beat + produce_s, now)
                with contextlib.suppress(MasterError, can.CanError):
                    self.network.send_message(0x700 + MASTER_NODE_ID, b"\x05")

    def configure_heartbeat_consumers(self, node_ids: Iterable[int]) -> list[int]:
        """Make every node that has 0x1016 consume the master's heartbeat (producer
        :data:`MASTER_NODE_ID`, :data:`CONSUMER_TIME_PERIODS` heartbeat periods); the
        nodes configured. Nothing when the master produces no heartbeat.

        :raises MasterError: an SDO write failed.
        """
        period_ms = self.config.bus.heartbeat_period_ms
        if period_ms <= 0:
            return []
        value = (MASTER_NODE_ID << 16) | min(0xFFFF, round(CONSUMER_TIME_PERIODS * period_ms))
        done = []
        for node_id in node_ids:
            od = self.dictionaries.get(node_id)
            if od is None or od.get(0x1016, 1) is None:
                continue
            self.sdo_write(node_id, (0x1016, 1), value)
            done.append(node_id)
        return done

    # --- configuration ----------------------------------------------------------------

    def node_config(self, node_id: int) -> NodeConfig:
        """The configuration of a node.

        :raises UnknownNodeError: not configured.
        """
        try:
            return self.config.node(node_id)
        except KeyError:
            raise UnknownNodeError(f"node {node_id} is not in {self.config.source_path}"
                                   ) from None

    def heartbeat_period_s(self, node_id: int) -> float:
        """The expected heartbeat period of a node: the bus config, else the EDS 0x1017
        (always the EDS for a generic device: the bus setting is the MARM nodes')."""
        generic = any(n.node_id == node_id and n.device_class is DeviceClass.GENERIC
                      for n in self.config.nodes)
        if self.config.bus.heartbeat_period_ms > 0 and not generic:
            return self.config.bus.heartbeat_period_ms / 1000.0
        od = self.dictionaries.get(node_id)
        value = od.default_int(0x1017, 0, node_id) if od else None
        return (value or 0) / 1000.0

    # --- discovery, NMT ---------------------------------------------------------------

    def discover(
        self,
        timeout_s: float = 0.3,
        probe_window_s: float = 0.1,
        scan_unconfigured: bool = True,
        listen_s: float = 0.0,
    ) -> DiscoveryReport:
        """Scan the bus and match every node to its configured EDS (see
        :mod:`marmctl.master.discovery`). Found nodes are watched by the heartbeat
        consumer from now on even if no heartbeat was seen yet.

        :raises MasterError: the scan requests could not be sent.
        """
        try:
            report = Discovery(self.network, self.heartbeat, self.config.nodes,
                               self.dictionaries).run(timeout_s, probe_window_s,
                                                      scan_unconfigured, listen_s)
        except can.CanError as exc:
            raise MasterError(f"discovery: cannot send on the bus: {exc}") from exc
        now = time.monotonic()
        for found in report.found:
            self.heartbeat.watch(found.node_id, self.heartbeat_period_s(found.node_id), now)
        return report

    def nmt_all(self, command: NmtCommand, timeout_s: float = 1.0,
                node_ids: Iterable[int] | None = None, *, broadcast: bool = True) -> None:
        """Send an NMT command to all (or the given) configured nodes and wait until their
        heartbeats confirm the new state. ``broadcast=False`` addresses each given node
        on its own: the others keep their state.

        :raises MasterError: not sent, or some nodes did not confirm in time.
        """
        ids = list(node_ids) if node_ids is not None else [n.node_id for n in
                                                           self.config.nodes]
        self.nmt.command_and_wait(command, ids, timeout_s, broadcast=broadcast)

    def nmt_state(self, node_id: int) -> NmtState | None:
        """The NMT state of a node's last heartbeat (None if never heard)."""
        return self.heartbeat.state(node_id)

    # --- SDO --------------------------------------------------------------------------

    def sdo_read(self, node_id: int, obj: ObjectAddress, data_type: str | None = None) -> Any:
        """Read an object by EDS name or ``0xINDEX:SUB``, converted by its data type (or
        by ``data_type``, for an object outside the EDS).

        :raises UnknownNodeError: the node is not configured.
        :raises SdoValidationError: no such object, or write-only (nothing sent).
        :raises SdoAbortError: the device aborted (code and CiA text).
        :raises SdoTimeoutError: no response in time.
        """
        return self.sdo.read(node_id, obj, data_type)

    def sdo_write(self, node_id: int, obj: ObjectAddress, value: Any,
                  data_type: str | None = None) -> Any:
        """Write an object (value or string, converted and checked against the EDS; with
        ``data_type`` also an object outside the EDS).

        :return: the value written.
        :raises UnknownNodeError: the node is not configured.
        :raises SdoValidationError: refused before sending (access, type, EDS limits).
        :raises SdoAbortError: the device aborted (code and CiA text).
        :raises SdoTimeoutError: no response in time.
        """
        return self.sdo.write(node_id, obj, value, data_type)

    def sdo_info(self, node_id: int) -> list[ObjectInfo]:
        """The objects of a node's EDS (index, sub, name, type, access, limits, ...).

        :raises UnknownNodeError: the node is not configured.
        """
        return self.sdo.info(node_id)

    # --- events -----------------------------------------------------------------------

    def subscribe_emcy(self, callback: Callable[[EmcyEvent], None]) -> None:
        """Call ``callback(EmcyEvent)`` for every EMCY (receiver thread: be quick)."""
        self.emcy.subscribe(callback)

    def subscribe_heartbeat(self, callback: Callable[[HeartbeatEvent], None]) -> None:
        """Call ``callback(event)`` for NodeLost / NodeRecovered / BootUp /
        NodeStateChanged."""
        self.heartbeat.subscribe(callback)

    # --- PDOs and the cyclic exchange ---------------------------------------------------

    def compile_pdos(
        self,
        mappings: Mapping[int, Mapping[str, Sequence[ObjectAddress]]] | None = None,
    ) -> tuple[dict[int, PdoCodec], dict[int, PdoCodec]]:
        """Compile the PDOs of every configured node: TPDOs and RPDOs (a generic
        device's only when ``mappings`` names it: its default PDOs are not the robot's).

        On a CAN FD bus: PDO 1 from the EDS default mapping. On a classical bus
        (``bus.fd: false``) the EDS default is the FD layout, which does not fit 8 bytes:
        the nodes' enabled PDOs are read over SDO (several per direction, joined into one
        codec per node; a node that does not answer is left out).

        :param mappings: node id -> {"tpdo": [objects], "rpdo": [objects]} to override the
            EDS default mapping of some nodes (PDO 1).
        :raises PdoError: a mapping is invalid.
        :raises SdoError: reading a mapping of a classical-CAN node failed (not a timeout).
        """
        tpdos: dict[int, PdoCodec] = {}
        rpdos: dict[int, PdoCodec] = {}
        fd = self.config.bus.fd
        for node in self.config.nodes:
            od = self.dictionaries[node.node_id]
            custom = (mappings or {}).get(node.node_id, {})
            if node.device_class is DeviceClass.GENERIC and not custom:
                continue
            for direction, target in ((PdoDirection.TPDO, tpdos), (PdoDirection.RPDO, rpdos)):
                objects = custom.get(direction.value)
                if not fd and objects is None:
                    def read(index: int, sub: int, node_id: int = node.node_id) -> int:
                        return int.from_bytes(self.sdo.read_raw(node_id, index, sub),
                                              "little")

                    try:
                        codec = read_pdo_mappings(read, od, node.node_id, direction, fd=False)
                    except SdoTimeoutError:
                        LOG.warning("node %d does not answer: no %s in the cyclic exchange",
                                    node.node_id, direction.name)
                        continue
                else:
                    codec = compile_default_pdo(od, node.node_id, direction, fd=fd,
                                                objects=objects)
                if codec is not None:
                    target[node.node_id] = codec
        return tpdos, rpdos

    def setup_cyclic(
        self,
        period_s: float | None = None,
        mappings: Mapping[int, Mapping[str, Sequence[ObjectAddress]]] | None = None,
        configure_nodes: bool = False,
        write_cycle_period: bool = True,
        prime_outputs: bool = True,
        tpdo_deadline: float = 0.8,
    ) -> CyclicExchange:
        """Build (or rebuild) the cyclic exchange.

        :param period_s: the cycle period; default: the EDS 0x1006 of the first node.
        :param mappings: custom PDO mappings (see :meth:`compile_pdos`).
        :param configure_nodes: write the mappings to the nodes over SDO (puts them in
            PRE-OPERATIONAL first).
        :param write_cycle_period: write 0x1006 (µs) to every node that has it.
        :param prime_outputs: initialise each RPDO row from an SDO read of the mapped
            objects, so that starting the exchange does not overwrite them.
        :raises PdoError: a mapping is invalid or configuring it failed.
        :raises SdoError: writing 0x1006 or priming the outputs failed.
        """
        if self._cyclic is not None and self._cyclic.running:
            raise MasterError("stop the cyclic exchange before setting it up again")
        if period_s is None:
            first = self.config.nodes[0].node_id
            value = self.dictionaries[first].default_int(0x1006, 0, first)
            period_s = (value or 2000) / 1e6
        tpdos, rpdos = self.compile_pdos(mappings)
        if configure_nodes:
            self.configure_pdos(list(tpdos.values()) + list(rpdos.values()))
        if write_cycle_period:
            period_us = round(period_s * 1e6)
            for node in self.config.nodes:
                if node.device_class is DeviceClass.GENERIC:
                    continue  # a third-party device keeps its own cycle period
                od = self.dictionaries[node.node_id]
                entry = od.get(0x1006)
                if entry is not None and entry.writable:
                    self.sdo.write(node.node_id, 0x1006, period_us)
        if self._cyclic is not None:
            self._cyclic.uninstall()
        cyclic = CyclicExchange(self.network, tpdos, rpdos, period_s=period_s,
                                sync_cob_id=self.config.bus.sync_cob_id,
                                tpdo_deadline=tpdo_deadline)
        if prime_outputs:
            for node_id, codec in rpdos.items():
                row = cyclic.outputs.row(node_id)
                for pos, entry in enumerate(codec.entries):
                    if entry.readable:
                        row[pos] = self.sdo.read(node_id, (entry.index, entry.sub))
        cyclic.install()
        self._cyclic = cyclic
        return cyclic

    @property
    def cyclic(self) -> CyclicExchange:
        """The cyclic exchange (set up with the defaults on first use).

        :raises PdoError: a default mapping does not compile.
        :raises SdoError: the setup SDO transfers failed.
        """
        if self._cyclic is None:
            return self.setup_cyclic()
        return self._cyclic

    def configure_pdos(self, codecs: Sequence[PdoCodec], *, broadcast: bool = True) -> None:
        """Write PDO mappings to their nodes over SDO (the nodes go PRE-OPERATIONAL; with
        ``broadcast=False`` only these nodes, see :meth:`nmt_all`).

        :raises PdoError: a step failed.
        """
        node_ids = sorted({c.node_id for c in codecs})
        try:
            self.nmt_all(NmtCommand.ENTER_PRE_OPERATIONAL, node_ids=node_ids,
                         broadcast=broadcast)
        except MasterError as exc:
            raise PdoError(f"PDO configuration: {exc}") from exc
        for codec in codecs:
            def write(index: int, sub: int, value: int, size: int,
                      node_id: int = codec.node_id) -> None:
                self.sdo.write_raw_int(node_id, index, sub, value, size)

            configure_pdo(write, codec)

    def start_operational(self, timeout_s: float = 1.0) -> None:
        """NMT start every configured node and wait for the heartbeats to confirm.

        :raises MasterError: not confirmed in time.
        """
        self.nmt_all(NmtCommand.START, timeout_s)

    # --- lifetime -----------------------------------------------------------------------

    def close(self) -> None:
        """Stop the cyclic exchange and the threads; shut the bus down if the master
        opened it. Idempotent."""
        if self._closed.is_set():
            return
        self._closed.set()
        if self._cyclic is not None:
            self._cyclic.stop()
        self._poller.join(1.0)
        self.network.disconnect()
        if self._owns_bus:
            self.bus.shutdown()

    def __enter__(self) -> Master:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

