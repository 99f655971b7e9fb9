"""A CAN bus recorder for HIL tests and benchmarks: what the drives were told, what they
answered, on the bus itself rather than in the server's own state.

Join the bus next to the server (the emulator's ``marmsim`` hub, or a second interface on
the real bus) and check, for instance, that the brakes were commanded on every drive
within some time after the last reference::

    recorder = BusRecorder(can.Bus(interface="marmsim", channel=address, fd=True), config)
    ...
    t = recorder.wait_all("rpdo", lambda f: f.brake == BRAKE_ENGAGE, after=t_last,
                          timeout_s=1.0)

The drives' PDOs are decoded with the robot configuration's EDS default mappings (the
same compiled codecs as the master's), so a drive's fields are found by their EDS names,
not by byte offsets. Frame times are the bus timestamps: on ``marmsim`` the sender's
``time.time()``; on a real interface, the interface's receive time.
"""

from __future__ import annotations

import collections
import itertools
import math
import struct
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any, Literal, NamedTuple

import can

from marmctl.config import RobotConfig
from marmctl.control.realtime import try_fifo
from marmctl.errors import MarmError
from marmctl.master.pdo import PdoCodec, PdoDirection, compile_default_pdo
from marmctl.od.dictionary import load_eds

#: the drive objects recorded, by their EDS names (RPDO, then TPDO), in field order
RPDO_OBJECTS = ("Controlword", "control_mode", "brake_command",
                "references.position_ref_rad", "references.velocity_ref_rad_s")
TPDO_OBJECTS = ("Statusword", "measurements.link_position_rad",
                "measurements.link_velocity_rad_s", "brake_status")

_SDO_REQUEST = struct.Struct("<BHBI")  # command specifier, index, sub, data bytes 4..7
_SDO_RX_BASE = 0x600


class RpdoFrame(NamedTuple):
    """A drive RPDO seen on the bus (master -> drive)."""

    t: float
    node: int
    controlword: int
    control_mode: int
    brake: int  #: brake_command
    position_ref: float
    velocity_ref: float


class TpdoFrame(NamedTuple):
    """A drive TPDO seen on the bus (drive -> master)."""

    t: float
    node: int
    statusword: int
    link_position: float
    link_velocity: float
    brake_status: int


class SdoRequest(NamedTuple):
    """An SDO request to a node (client -> server, COB-ID 0x600 + node)."""

    t: float
    node: int
    ccs: int  #: the command byte (``ccs >> 5 == 1``: initiate download)
    object_index: int
    subindex: int
    value: int  #: data bytes 4..7 as a little-endian uint32


class _Decoder(NamedTuple):
    unpack: Callable[[Any], tuple[Any, ...]]
    size: int
    positions: tuple[int, ...]


def _decoder(codec: PdoCodec, objects: Sequence[str]) -> _Decoder:
    try:
        positions = tuple(codec.field(name) for name in objects)
    except MarmError as exc:
        raise MarmError(f"BusRecorder: drive {codec.node_id}: {exc}") from None
    return _Decoder(codec.unpack, codec.size, positions)


def _drive_pdo_decoders(config: RobotConfig, nodes: Iterable[int]
                        ) -> tuple[dict[int, _Decoder], dict[int, _Decoder]]:
    """COB-ID -> decoder of the RPDO and of the TPDO of each drive in ``nodes``, from the
    EDS default mappings of ``config``.

    :raises MarmError: a drive's PDO does not map one of the recorded objects.
    """
    by_id = {n.node_id: n for n in config.nodes}
    rpdos: dict[int, _Decoder] = {}
    tpdos: dict[int, _Decoder] = {}
    for node_id in nodes:
        node = by_id.get(node_id)
        if node is None:
            raise MarmError(f"BusRecorder: node {node_id} is not in the configuration")
        eds = load_eds(node.eds_path)
        for direction, objects, target in ((PdoDirection.RPDO, RPDO_OBJECTS, rpdos),
                                           (PdoDirection.TPDO, TPDO_OBJECTS, tpdos)):
            codec = compile_default_pdo(eds, node_id, direction, fd=config.bus.fd)
            if codec is None:
                raise MarmError(f"BusRecorder: node {node_id} has no {direction.name} 1 "
                                f"in {eds.file_name}: only drives can be recorded")
            target[codec.cob_id] = _decoder(codec, objects)
    return rpdos, tpdos


class BusRecorder:
    """Records every drive RPDO and TPDO, every SYNC and every SDO request on ``bus``, in
    a thread of its own, until :meth:`close` (which also shuts the bus down).

    Frames are kept as plain tuples in bounded deques (``keep``: about 50 s of 18 drives
    at 500 Hz): tuples of numbers leave the garbage collector's tracking, so hundreds of
    thousands of them do not make its full collections stall the process.

    :param config: the robot configuration (the drives' EDS files give the PDO layout).
    :param nodes: the drives recorded (default: every drive of ``config``).
    :param fifo_priority: SCHED_FIFO priority tried for the recording thread (when
        permitted; keep it below the test's own client).
    """

    def __init__(self, bus: can.BusABC, config: RobotConfig,
                 nodes: Sequence[int] | None = None, keep: int = 500_000,
                 fifo_priority: int = 20) -> None:
        self.bus = bus
        self.nodes: tuple[int, ...] = tuple(config.drive_ids if nodes is None else nodes)
        self.sync_cob_id = config.bus.sync_cob_id
        self._rpdo_decoders, self._tpdo_decoders = _drive_pdo_decoders(config, self.nodes)
        self._rpdo: collections.deque[tuple[Any, ...]] = collections.deque(maxlen=keep)
        self._tpdo: collections.deque[tuple[Any, ...]] = collections.deque(maxlen=keep)
        #: bus times of every SYNC
        self.syncs: collections.deque[float] = collections.deque(maxlen=keep // 10)
        self._sdo: collections.deque[tuple[Any, ...]] = collections.deque(maxlen=keep // 10)
        #: record the drives' PDOs (False: only SYNC and SDO, a lighter load on this
        #: process while a test streams at 500 Hz and needs no PDO timings)
        self.pdos = True
        self._fifo_priority = fifo_priority
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="marm-bus-recorder",
                                        daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try_fifo([], self._fifo_priority)  # this thread's own: nothing to undo
        rpdo_of, tpdo_of = self._rpdo_decoders, self._tpdo_decoders
        rpdo, tpdo = self._rpdo.append, self._tpdo.append
        sdo, sync = self._sdo.append, self.syncs.append
        sync_cob = self.sync_cob_id
        unpack_sdo = _SDO_REQUEST.unpack_from
        recv = self.bus.recv
        while not self._stop.is_set():
            try:
                msg = recv(0.05)
            except (can.CanError, OSError, ValueError):
                if self._stop.wait(0.05):
                    return
                continue
            if msg is None:
                continue
            cob, data = msg.arbitration_id, msg.data
            if cob == sync_cob:
                sync(msg.timestamp)
            elif cob & ~0x7F == _SDO_RX_BASE:
                if len(data) >= 8:
                    sdo((msg.timestamp, cob & 0x7F, *unpack_sdo(data)))
            elif self.pdos:
                dec = rpdo_of.get(cob)
                target = rpdo
                if dec is None:
                    dec = tpdo_of.get(cob)
                    target = tpdo
                if dec is None or len(data) < dec.size:
                    continue
                values = dec.unpack(data)
                target((msg.timestamp, cob & 0x7F, *[values[p] for p in dec.positions]))

    # --- what was recorded ---------------------------------------------------------

    @property
    def rpdo(self) -> list[RpdoFrame]:
        """Every RPDO recorded, oldest first."""
        return [RpdoFrame(*f) for f in list(self._rpdo)]

    @property
    def tpdo(self) -> list[TpdoFrame]:
        """Every TPDO recorded, oldest first."""
        return [TpdoFrame(*f) for f in list(self._tpdo)]

    @property
    def sdo(self) -> list[SdoRequest]:
        """Every SDO request recorded, oldest first."""
        return [SdoRequest(*f) for f in list(self._sdo)]

    def rpdo_after(self, t: float) -> list[RpdoFrame]:
        """The RPDOs recorded after ``t``."""
        return [RpdoFrame(*f) for f in list(self._rpdo) if f[0] > t]

    def tpdo_after(self, t: float) -> list[TpdoFrame]:
        """The TPDOs recorded after ``t``."""
        return [TpdoFrame(*f) for f in list(self._tpdo) if f[0] > t]

    def rpdos(self, node: int, after: float, before: float = math.inf) -> list[RpdoFrame]:
        """One drive's RPDOs recorded in (``after``, ``before``)."""
        return [RpdoFrame(*f) for f in list(self._rpdo)
                if f[1] == node and after < f[0] < before]

    def first_all(self, frames: Iterable[RpdoFrame | TpdoFrame],
                  predicate: Callable[[Any], bool], after: float,
                  nodes: Sequence[int] | None = None) -> float | None:
        """When every node in ``nodes`` (default: all recorded) first had a frame matching
        ``predicate`` after ``after``: the latest of those first times; None if some
        node had none."""
        wanted = self.nodes if nodes is None else tuple(nodes)
        times: dict[int, float] = {}
        for f in frames:
            if f.node in wanted and f.node not in times and f.t > after and predicate(f):
                times[f.node] = f.t
        return max(times.values()) if len(times) == len(set(wanted)) else None

    def wait_all(self, kind: Literal["rpdo", "tpdo"], predicate: Callable[[Any], bool],
                 after: float, timeout_s: float, nodes: Sequence[int] | None = None
                 ) -> float:
        """Poll until every node had a ``kind`` frame matching ``predicate`` after
        ``after``; that time (see :meth:`first_all`).

        :raises AssertionError: not within ``timeout_s``.
        """
        found = self.poll_all(kind, predicate, after, timeout_s, nodes)
        if found is None:
            wanted = self.nodes if nodes is None else tuple(nodes)
            raise AssertionError(f"no {kind} matching on every node {list(wanted)} "
                                 f"within {timeout_s} s")
        return found

    def poll_all(self, kind: Literal["rpdo", "tpdo"], predicate: Callable[[Any], bool],
                 after: float, timeout_s: float, nodes: Sequence[int] | None = None
                 ) -> float | None:
        """:meth:`wait_all` returning None instead of raising (for benchmarks)."""
        deadline = time.monotonic() + timeout_s
        while True:
            frames = self.rpdo_after(after) if kind == "rpdo" else self.tpdo_after(after)
            t = self.first_all(frames, predicate, after, nodes)
            if t is not None or time.monotonic() > deadline:
                return t
            time.sleep(0.02)

    def max_sync_gap(self, after: float, before: float) -> float:
        """The longest interval between SYNCs in (after, before): a stalled master."""
        ts = [t for t in list(self.syncs) if after <= t <= before]
        return max((b - a for a, b in itertools.pairwise(ts)), default=math.inf)

    def sdo_downloads(self, node: int, index: int, sub: int, after: float = 0.0
                      ) -> list[int]:
        """The values (uint32 of the expedited payload) of every initiate-download
        request (``ccs >> 5 == 1``) for one object seen on the bus, in order."""
        return [r.value for r in self.sdo
                if r.node == node and r.object_index == index and r.subindex == sub
                and r.ccs >> 5 == 1 and r.t > after]

    def clear(self) -> None:
        """Forget everything recorded so far."""
        self._rpdo.clear()
        self._tpdo.clear()
        self.syncs.clear()
        self._sdo.clear()

    def close(self) -> None:
        """Stop recording and shut the bus down."""
        self._stop.set()
        self._thread.join(1.0)
        self.bus.shutdown()

    def __enter__(self) -> BusRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
