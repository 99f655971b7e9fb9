"""The cyclic exchange: SYNC -> TPDOs in -> hooks -> RPDOs out, on raw python-can.

Theory of operation
-------------------
One cycle (:meth:`CyclicExchange._cycle`):

1. forget the previous cycle's TPDO arrivals, send SYNC (its send time is recorded);
2. each TPDO goes to a *fast handler* (one dict lookup by CAN id in
   :meth:`~marmctl.master.network.MasterNetwork.dispatch`) that stores the raw bytes in
   its frame slot and notes when every expected TPDO is in;
3. the cycle waits for that until the TPDO deadline (a missing TPDO is counted and the
   node keeps its previous values), decodes every node with its precompiled
   :class:`struct.Struct` and publishes an immutable :class:`ProcessImage`;
4. the hooks run (``hook(image, outputs)``: the server's safety and references);
5. the RPDOs are packed from the :class:`OutputImage` and sent in one batch.

Two ways to run it:

* **realtime** (:meth:`CyclicExchange.start`): a thread sleeps to absolute deadlines
  (``time.sleep(deadline - now)``, never a busy spin), tries ``SCHED_FIFO`` and silently
  falls back when not permitted; a cycle that overruns its slot by a whole period skips
  the slot and counts it as missed. While it runs, this thread owns ``bus.recv``
  (:meth:`~marmctl.master.network.MasterNetwork.pause_rx`): at each SYNC it first
  dispatches what queued up since the last cycle (heartbeats, SDO answers, a TPDO that
  came after its deadline), then receives until the TPDOs are in. Measured on the
  ``marmsim`` bus under load, that saves a thread hop worth ~0.3–1 ms per cycle; and
  waiting in ``recv`` between cycles instead of sleeping made the SYNC ~0.5 ms late, so
  it sleeps, except while an SDO transfer waits for its answer: then it receives until a
  half period before the SYNC (one SDO round trip per cycle otherwise);
* **lockstep** (:meth:`CyclicExchange.step` / :meth:`CyclicExchange.run_lockstep`): one
  cycle per call, as fast as the nodes answer (the emulated robot advances its physics
  per SYNC, so simulated time is cycles × period). ``step`` waits for the receiver
  thread; ``run_lockstep`` owns ``bus.recv`` for its whole run, like the realtime loop.

Consequence for subscribers: heartbeat and EMCY callbacks run in whichever thread
dispatches the frame — during the realtime loop, the cyclic thread. Keep them short.

A node may have several PDOs per direction (a classical CAN bus: 8 bytes a frame). Its
codec is then a joined one (:func:`~marmctl.master.pdo.combine_pdos`): one row per node
as with one PDO; each TPDO frame has its own slot (the node is complete when all of them
came; a missing one keeps its previous bytes) and the row is decoded from the frames'
bytes back to back; each RPDO frame is packed from its slice of the row.

The hot path does not log and allocates little: per cycle one list of decoded tuples,
one :class:`ProcessImage`, and the RPDO payloads are packed into preallocated messages.
"""

from __future__ import annotations

import array
import itertools
import logging
import os
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import can

from marmctl.errors import MasterError, PdoError
from marmctl.master.network import MasterNetwork
from marmctl.master.pdo import PdoCodec
from marmctl.od.dictionary import ObjectAddress
from marmctl.od.values import to_python
from marmctl.scheduling import os_named

__all__ = [
    "CycleHook",
    "CycleStats",
    "CyclicExchange",
    "OutputImage",
    "ProcessImage",
    "period_jitter_us",
    "try_realtime_scheduling",
]

LOG = logging.getLogger(__name__)

#: while an SDO answer is awaited, the realtime loop dispatches frames between cycles up
#: to this share of a period before the next SYNC, and sleeps the rest
_SYNC_GUARD_PERIODS = 0.5


def try_realtime_scheduling(priority: int = 10) -> bool:
    """Try ``SCHED_FIFO`` at ``priority`` for the calling thread; fall back silently.

    Threads started afterwards by this thread inherit the policy (POSIX default), so a
    master process that calls this before opening its bus also gets the bus's own
    threads (e.g. the TCP reader of a ``marmsim`` bus) and the master's receiver thread
    scheduled ahead of ordinary load. The cyclic thread itself runs at a higher priority
    (``CyclicExchange(fifo_priority=50)``). None of these threads spins, so FIFO cannot
    starve the machine.

    :return: True if SCHED_FIFO was obtained.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError, PermissionError, ValueError):
        return False
    return True


class ProcessImage:
    """The decoded inputs of one cycle (immutable once published).

    :ivar cycle: cycle counter (from 1).
    :ivar sync_time: ``time.perf_counter()`` just before the SYNC was sent.
    :ivar node_ids: the nodes with a TPDO, in slot order.
    :ivar values: per node (slot order) the decoded TPDO tuple, in mapping order; a
        node whose TPDO did not arrive this cycle keeps its previous tuple.
    :ivar missing: node ids whose TPDO did not arrive this cycle (usually empty).
    """

    __slots__ = ("_slot", "codecs", "cycle", "missing", "node_ids", "sync_time", "values")

    def __init__(
        self,
        cycle: int,
        sync_time: float,
        node_ids: tuple[int, ...],
        slot: Mapping[int, int],
        codecs: tuple[PdoCodec, ...],
        values: list[tuple[Any, ...]],
        missing: tuple[int, ...],
    ) -> None:
        self.cycle = cycle
        self.sync_time = sync_time
        self.node_ids = node_ids
        self._slot = slot
        self.codecs = codecs
        self.values = values
        self.missing = missing

    def row(self, node_id: int) -> tuple[Any, ...]:
        """The decoded TPDO tuple of a node.

        :raises KeyError: the node has no TPDO in the exchange.
        """
        return self.values[self._slot[node_id]]

    def get(self, node_id: int, obj: ObjectAddress) -> Any:
        """One value by node and object name/address (convenient, not for the hot path).

        :raises KeyError: the node has no TPDO in the exchange.
        :raises PdoError: the object is not mapped in the node's TPDO.
        """
        slot = self._slot[node_id]
        return self.values[slot][self.codecs[slot].field(obj)]

    def as_dict(self, node_id: int) -> dict[str, Any]:
        """``{name: value}`` of one node.

        :raises KeyError: the node has no TPDO in the exchange.
        """
        slot = self._slot[node_id]
        return dict(zip(self.codecs[slot].names, self.values[slot], strict=True))


class OutputImage:
    """The values the next RPDOs carry, per node in mapping order (thread-safe).

    :meth:`set` converts and checks against the EDS (type, limits); :meth:`row` gives the
    raw list for a hook that runs in the cyclic thread (hold :attr:`lock` when writing it
    from another thread).
    """

    def __init__(self, codecs: Mapping[int, PdoCodec]) -> None:
        self.codecs = dict(codecs)
        self.lock = threading.Lock()
        self._rows: dict[int, list[Any]] = {n: c.defaults() for n, c in self.codecs.items()}

    def _codec(self, node_id: int) -> PdoCodec:
        codec = self.codecs.get(node_id)
        if codec is None:
            raise PdoError(f"node {node_id} has no RPDO in the cyclic exchange")
        return codec

    def field(self, node_id: int, obj: ObjectAddress) -> int:
        """The position of an object in a node's RPDO row.

        :raises PdoError: no RPDO for the node, or the object is not mapped.
        """
        return self._codec(node_id).field(obj)

    def set(self, node_id: int, obj: ObjectAddress, value: Any) -> Any:
        """Set one output (converted and checked against the EDS).

        :return: the converted value.
        :raises PdoError: no RPDO for the node, or the object is not mapped.
        :raises SdoValidationError: the value does not fit the type or the EDS limits.
        """
        codec = self._codec(node_id)
        pos = codec.field(obj)
        converted = to_python(codec.entries[pos], value)
        with self.lock:
            self._rows[node_id][pos] = converted
        return converted

    def set_many(self, node_id: int, values: Mapping[ObjectAddress, Any]) -> None:
        """Set several outputs of one node atomically (all checked first).

        :raises PdoError: no RPDO for the node, or an object is not mapped.
        :raises SdoValidationError: a value does not fit the type or the EDS limits.
        """
        codec = self._codec(node_id)
        staged = []
        for obj, value in values.items():
            pos = codec.field(obj)
            staged.append((pos, to_python(codec.entries[pos], value)))
        with self.lock:
            row = self._rows[node_id]
            for pos, converted in staged:
                row[pos] = converted

    def set_all(self, obj: ObjectAddress, value: Any) -> None:
        """Set the same output on every node with an RPDO (all checked first).

        :raises PdoError: an RPDO does not map the object.
        :raises SdoValidationError: the value does not fit.
        """
        staged = []
        for node_id, codec in self.codecs.items():
            pos = codec.field(obj)
            staged.append((node_id, pos, to_python(codec.entries[pos], value)))
        with self.lock:
            for node_id, pos, converted in staged:
                self._rows[node_id][pos] = converted

    def get(self, node_id: int, obj: ObjectAddress) -> Any:
        """The current value of one output.

        :raises PdoError: no RPDO for the node, or the object is not mapped.
        """
        pos = self._codec(node_id).field(obj)
        with self.lock:
            return self._rows[node_id][pos]

    def row(self, node_id: int) -> list[Any]:
        """The raw row of a node (mutable; values are packed as they are).

        :raises PdoError: no RPDO for the node.
        """
        self._codec(node_id)
        return self._rows[node_id]

    def rows(self) -> dict[int, list[Any]]:
        """All raw rows (the dict itself: for hooks in the cyclic thread)."""
        return self._rows


#: ``hook(image, outputs)``, called in the cyclic thread after the TPDOs are in and
#: before the RPDOs are sent. Keep it short: it is inside the cycle's time budget.
CycleHook = Callable[[ProcessImage, OutputImage], None]


class MissedCycles(NamedTuple):
    """Cycles missed at one moment."""

    t: float  #: ``time.perf_counter()``: the SYNC of an incomplete cycle, or when the
    #: realtime loop noticed that it had to skip slots
    slots: int  #: 1 for an incomplete cycle, else the slots skipped
    skipped: bool  #: the master was late (slots skipped), not a node (TPDO missing)


@dataclass
class CycleStats:
    """Counters of the cyclic exchange (read while it runs; updated by its thread)."""

    cycles: int = 0
    #: realtime: slots skipped because a cycle overran by a whole period
    missed_cycles: int = 0
    #: cycles where at least one TPDO did not arrive before the TPDO deadline
    incomplete_cycles: int = 0
    missing_tpdos: int = 0
    malformed_tpdos: int = 0
    send_errors: int = 0
    hook_errors: int = 0
    encode_errors: int = 0
    #: thread CPU time of the realtime loop thread, s
    thread_cpu_s: float = 0.0
    #: wall time covered by the realtime loop, s
    wall_s: float = 0.0
    #: SCHED_FIFO obtained for the realtime thread
    sched_fifo: bool = False
    last_error: str = ""
    #: SYNC send times (perf_counter, s) of the last cycles (ring buffer)
    sync_times: array.array = field(default_factory=lambda: array.array("d"))
    #: cycle duration SYNC -> RPDOs sent (s) of the last cycles (ring buffer)
    cycle_times: array.array = field(default_factory=lambda: array.array("d"))
    #: when cycles were missed (the last 4096), for telling the master's misses from the
    #: machine's and the nodes'
    missed_at: deque[MissedCycles] = field(default_factory=lambda: deque(maxlen=4096))


class CyclicExchange:
    """SYNC, TPDOs in, hooks, RPDOs out; realtime or lockstep.

    :param network: the master's network (its receiver thread must be running).
    :param tpdos: node id -> compiled TPDO codec.
    :param rpdos: node id -> compiled RPDO codec.
    :param period_s: cycle period (realtime mode).
    :param sync_cob_id: the SYNC CAN id (0x80).
    :param tpdo_deadline: fraction of the period after SYNC the realtime cycle waits for
        the TPDOs (the rest is for hooks and RPDOs).
    :param history: SYNC/cycle times kept for the statistics (ring buffer length).
    :param fifo_priority: SCHED_FIFO priority tried for the realtime thread.
    """

    def __init__(
        self,
        network: MasterNetwork,
        tpdos: Mapping[int, PdoCodec],
        rpdos: Mapping[int, PdoCodec],
        period_s: float = 0.002,
        sync_cob_id: int = 0x80,
        tpdo_deadline: float = 0.8,
        history: int = 1 << 16,
        fifo_priority: int = 50,
    ) -> None:
        if period_s <= 0:
            raise ValueError("period_s must be > 0")
        if not 0.0 < tpdo_deadline < 1.0:
            raise ValueError("tpdo_deadline must be within (0, 1)")
        self.network = network
        self.period_s = period_s
        self.tpdo_deadline = tpdo_deadline
        self.fifo_priority = fifo_priority
        self.sync_cob_id = sync_cob_id
        self.tpdo_codecs = dict(tpdos)
        self.rpdo_codecs = dict(rpdos)
        self.outputs = OutputImage(self.rpdo_codecs)
        self.stats = CycleStats()
        self._history = history

        # --- TPDO slots: a row per node, a frame slot per TPDO frame
        self._node_ids = tuple(self.tpdo_codecs)
        self._slot = {n: i for i, n in enumerate(self._node_ids)}
        self._codecs = tuple(self.tpdo_codecs[n] for n in self._node_ids)
        self._unpack = tuple(c.unpack for c in self._codecs)
        self._sizes = tuple(c.size for c in self._codecs)
        #: per node: its frame slots (one for a single PDO)
        self._node_frames: tuple[tuple[int, ...], ...] = ()
        self._frame_codecs: list[PdoCodec] = []
        node_frames = []
        for codec in self._codecs:
            first = len(self._frame_codecs)
            self._frame_codecs.extend(codec.frames)
            node_frames.append(tuple(range(first, len(self._frame_codecs))))
        self._node_frames = tuple(node_frames)
        count = len(self._frame_codecs)
        self._expected = count
        self._raw: list[bytes | bytearray | None] = [None] * count
        #: the last bytes of each frame of a node with several (what a missing one keeps)
        self._last_raw: list[bytes] = [bytes(c.size) for c in self._frame_codecs]
        self._got = [False] * count
        self._n_got = 0
        self._rx_lock = threading.Lock()
        self._all_in = threading.Event()
        self._values: list[tuple[Any, ...]] = [c.payload.unpack(bytes(c.size))
                                               for c in self._codecs]
        self._image: ProcessImage | None = None
        self._image_cond = threading.Condition()

        # --- RPDOs: preallocated messages, packed in place each cycle (a node with
        # several RPDOs: each from its slice of the row)
        self._rpdo_items: list[tuple[list[Any], Callable[..., None], bytearray, int,
                                     slice | None]] = []
        self._rpdo_msgs: list[can.Message] = []
        rows = self.outputs.rows()
        for node_id, codec in self.rpdo_codecs.items():
            start = 0
            for part in codec.frames:
                msg = network.make_message(part.cob_id, bytes(part.frame_length))
                msg.data = bytearray(msg.data)
                self._rpdo_msgs.append(msg)
                fields = slice(start, start + len(part.entries)) if codec.parts else None
                start += len(part.entries)
                self._rpdo_items.append((rows[node_id], part.frame.pack_into, msg.data,
                                         node_id, fields))
        self._sync_msg = network.make_message(sync_cob_id, b"")

        self._hooks: list[CycleHook] = []
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._installed = False
        self._lockstep_lock = threading.Lock()
        self._reset_requested = False

    # --- wiring ---------------------------------------------------------------------

    @property
    def node_ids(self) -> tuple[int, ...]:
        """The nodes whose TPDO the exchange collects, in slot order."""
        return self._node_ids

    def install(self) -> None:
        """Register the TPDO fast handlers on the network (idempotent)."""
        if self._installed:
            return
        for frame_slot, codec in enumerate(self._frame_codecs):
            self.network.fast_handlers[codec.cob_id] = self._make_handler(frame_slot)
        self._installed = True

    def uninstall(self) -> None:
        """Remove the TPDO fast handlers."""
        for codec in self._frame_codecs:
            self.network.fast_handlers.pop(codec.cob_id, None)
        self._installed = False

    def _make_handler(self, slot: int) -> Callable[[can.Message], None]:
        raw = self._raw
        lock = self._rx_lock
        all_in = self._all_in

        def on_tpdo(msg: can.Message) -> None:
            with lock:
                raw[slot] = msg.data
                got = self._got
                if not got[slot]:
                    got[slot] = True
                    self._n_got += 1
                    if self._n_got == self._expected:
                        all_in.set()

        return on_tpdo

    def add_hook(self, hook: CycleHook) -> None:
        """Run ``hook(image, outputs)`` every cycle after the TPDOs are in."""
        self._hooks = [*self._hooks, hook]

    def remove_hook(self, hook: CycleHook) -> None:
        """Stop running ``hook``."""
        self._hooks = [h for h in self._hooks if h is not hook]

    # --- process image ----------------------------------------------------------------

    @property
    def image(self) -> ProcessImage | None:
        """The latest published process image (``None`` before the first cycle)."""
        return self._image

    def wait_image(self, after_cycle: int = 0, timeout_s: float = 1.0) -> ProcessImage:
        """Wait for an image of a cycle later than ``after_cycle``.

        :raises MasterError: none came in time.
        """
        deadline = time.monotonic() + timeout_s
        with self._image_cond:
            while self._image is None or self._image.cycle <= after_cycle:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise MasterError(f"no process image after cycle {after_cycle} within "
                                      f"{timeout_s:g} s")
                self._image_cond.wait(remaining)
            return self._image

    # --- one cycle --------------------------------------------------------------------

    def _receive_until(self, receive: BatchReceive, end: float,
                       done: threading.Event | None = None) -> None:
        """Receive and dispatch frames in this thread until ``end`` (monotonic) or until
        ``done`` is set (by a TPDO handler run from here)."""
        monotonic = time.monotonic
        dispatch = self.network.dispatch_batch
        while done is None or not done.is_set():
            # past the end, still take what is already queued (a master thread that was
            # preempted must not count frames that came in time as missing)
            remaining = max(0.0, end - monotonic())
            try:
                msgs = receive(remaining)
            except (can.CanError, OSError, ValueError) as exc:
                self.stats.last_error = f"receive: {exc}"
                if remaining <= 0.0:
                    return
                time.sleep(min(remaining, 0.001))
                continue
            if msgs:
                dispatch(msgs)
            elif remaining <= 0.0:
                return

    def _cycle(self, tpdo_timeout: float,
               receive: BatchReceive | None = None,
               perf: Callable[[], float] = time.perf_counter) -> ProcessImage:
        stats = self.stats
        if receive is not None:
            # frames queued since the last cycle (heartbeats, SDO answers, a TPDO that
            # came after its deadline) belong to before this SYNC
            dispatch = self.network.dispatch_batch
            try:
                while msgs := receive(0.0):
                    dispatch(msgs)
            except (can.CanError, OSError, ValueError) as exc:
                stats.last_error = f"receive: {exc}"
        with self._rx_lock:
            got = self._got = [False] * self._expected
            self._n_got = 0
            self._all_in.clear()
        t_sync = perf()
        try:
            self.network.send_batch((self._sync_msg,))
        except (can.CanError, ValueError) as exc:
            stats.send_errors += 1
            stats.last_error = f"SYNC: {exc}"
        if self._expected:
            if receive is None:
                self._all_in.wait(tpdo_timeout)
            else:
                self._receive_until(receive, time.monotonic() + tpdo_timeout, self._all_in)
        with self._rx_lock:
            raw = list(self._raw)
        values = self._values
        missing: tuple[int, ...] = ()
        node_frames = self._node_frames
        if self._n_got != self._expected or not all(got):
            missing = tuple(n for n, frames in zip(self._node_ids, node_frames, strict=True)
                            if not all(got[f] for f in frames))
            stats.incomplete_cycles += 1
            stats.missing_tpdos += got.count(False)
            stats.missed_at.append(MissedCycles(t_sync, 1, False))
        new_values = list(values)
        unpack = self._unpack
        for slot, frames in enumerate(node_frames):
            if len(frames) == 1:
                frame = frames[0]
                if got[frame]:
                    try:
                        new_values[slot] = unpack[slot](raw[frame])
                    except struct.error:
                        stats.malformed_tpdos += 1
            elif any(got[f] for f in frames):
                new_values[slot] = self._join_frames(slot, frames, got, raw)
        self._values = new_values
        stats.cycles += 1
        image = ProcessImage(stats.cycles, t_sync, self._node_ids, self._slot, self._codecs,
                             new_values, missing)
        with self._image_cond:
            self._image = image
            self._image_cond.notify_all()
        outputs = self.outputs
        for hook in self._hooks:
            try:
                hook(image, outputs)
            except Exception as exc:
                stats.hook_errors += 1
                stats.last_error = f"hook {getattr(hook, '__name__', hook)!r}: {exc!r}"
        if self._rpdo_msgs:
            with outputs.lock:
                for row, pack_into, buf, node_id, fields in self._rpdo_items:
                    try:
                        pack_into(buf, 0, *(row if fields is None else row[fields]))
                    except struct.error as exc:
                        stats.encode_errors += 1
                        stats.last_error = f"RPDO of node {node_id}: {exc}"
            try:
                self.network.send_batch(self._rpdo_msgs)
            except (can.CanError, ValueError) as exc:
                stats.send_errors += 1
                stats.last_error = f"RPDOs: {exc}"
        t_end = perf()
        self._record(t_sync, t_end - t_sync)
        return image

    def _join_frames(self, slot: int, frames: tuple[int, ...], got: list[bool],
                     raw: list[bytes | bytearray | None]) -> tuple[Any, ...]:
        """Decode the row of a node with several TPDOs from its frames' bytes (a frame
        that did not come this cycle keeps its previous bytes)."""
        last = self._last_raw
        codecs = self._frame_codecs
        for f in frames:
            data = raw[f]
            if got[f] and data is not None:
                size = codecs[f].size
                if len(data) < size:
                    self.stats.malformed_tpdos += 1
                    continue
                last[f] = bytes(data[:size])
        return self._codecs[slot].payload.unpack(b"".join(last[f] for f in frames))

    def _record(self, t_sync: float, duration: float) -> None:
        stats = self.stats
        if len(stats.sync_times) < self._history:
            stats.sync_times.append(t_sync)
            stats.cycle_times.append(duration)
        else:
            i = (stats.cycles - 1) % self._history
            stats.sync_times[i] = t_sync
            stats.cycle_times[i] = duration

    # --- lockstep ---------------------------------------------------------------------

    def step(self, timeout_s: float = 1.0) -> ProcessImage:
        """Run one cycle now, waiting up to ``timeout_s`` for the TPDOs (lockstep).

        :raises MasterError: the realtime loop is running.
        """
        if self.running:
            raise MasterError("step(): the realtime cyclic loop is running; stop() it first")
        self.install()
        with self._lockstep_lock:
            return self._cycle(timeout_s)

    def run_lockstep(
        self, cycles: int, timeout_s: float = 1.0,
        until: Callable[[ProcessImage], bool] | None = None,
    ) -> ProcessImage:
        """Run ``cycles`` lockstep cycles back to back (or until ``until(image)``).

        :return: the last image.
        :raises MasterError: the realtime loop is running, or ``cycles`` < 1.
        """
        if cycles < 1:
            raise MasterError("run_lockstep(): cycles must be >= 1")
        if self.running:
            raise MasterError("run_lockstep(): the realtime cyclic loop is running; stop() it "
                              "first")
        self.install()
        # For a run of cycles this thread owns the bus receive (as the realtime loop does):
        # one thread hop less per frame.
        owner = cycles > 1 and self.network.pause_rx()
        bus = self.network.bus
        receive = batch_receiver(bus) if owner and bus is not None else None
        try:
            with self._lockstep_lock:
                image = self._cycle(timeout_s, receive)
                for _ in range(cycles - 1):
                    if until is not None and until(image):
                        break
                    image = self._cycle(timeout_s, receive)
        finally:
            if owner:
                self.network.resume_rx()
        return image

    # --- realtime ---------------------------------------------------------------------

    @property
    def running(self) -> bool:
        """True while the realtime thread runs."""
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        """Start the realtime loop thread.

        :raises MasterError: already running.
        """
        if self.running:
            raise MasterError("the cyclic exchange is already running")
        self.install()
        self._running.set()
        self._thread = threading.Thread(target=os_named(self._run, "marm-master-cyclic"),
                                        name="marm-master-cyclic", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the realtime loop (after its current cycle)."""
        self._running.clear()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)
        self._thread = None

    def _try_sched_fifo(self) -> bool:
        return try_realtime_scheduling(self.fifo_priority)

    def _run(self) -> None:
        self.stats.sched_fifo = self._try_sched_fifo()
        period = self.period_s
        tpdo_wait = period * self.tpdo_deadline
        monotonic = time.monotonic
        sleep = time.sleep
        running = self._running.is_set
        # Own the bus receive while running: from the SYNC until the TPDOs are in, this
        # thread receives and dispatches every frame itself (first those that queued up
        # since the last cycle: heartbeats, SDO answers), one thread hop less per TPDO.
        # Between cycles it sleeps (measured on the marmsim bus, waiting in recv() there
        # instead made the wake-up, hence the SYNC, ~0.5 ms late under load), unless an
        # SDO answer is awaited: see below.
        network = self.network
        owner = network.pause_rx()
        bus = network.bus
        receive = batch_receiver(bus) if owner and bus is not None else None
        guard = _SYNC_GUARD_PERIODS * period
        cpu0 = time.thread_time()
        wall0 = monotonic()
        deadline = wall0 + period
        try:
            while running():
                if self._reset_requested:
                    self._do_reset()
                    cpu0, wall0 = time.thread_time(), monotonic()
                stats = self.stats
                delay = deadline - monotonic()
                if delay > 0 and receive is not None and network.awaiting_replies:
                    # an SDO transfer waits: its answers are dispatched as they come (one
                    # transfer per cycle otherwise); the last part of the wait stays a
                    # sleep, so the SYNC wakes as punctually as without
                    self._receive_until(receive, deadline - guard)
                    delay = deadline - monotonic()
                if delay > 0:
                    sleep(delay)
                # wait for the TPDOs until the TPDO deadline of this slot
                self._cycle(max(0.0, deadline + tpdo_wait - monotonic()), receive)
                deadline += period
                late = monotonic() - deadline
                if late > period:
                    skipped = int(late // period)
                    stats.missed_cycles += skipped
                    stats.missed_at.append(MissedCycles(time.perf_counter(), skipped, True))
                    deadline += skipped * period
                stats.thread_cpu_s = time.thread_time() - cpu0
                stats.wall_s = monotonic() - wall0
        finally:
            if owner:
                self.network.resume_rx()

    # --- statistics -------------------------------------------------------------------

    def sync_jitter_us(self) -> dict[str, float]:
        """SYNC period jitter |Δt − period| of the recorded cycles: p50, p99, max (µs)."""
        return period_jitter_us(list(self.stats.sync_times), self.period_s)

    def reset_stats(self) -> None:
        """Zero the counters and the recorded times (e.g. after a warm-up). While the
        realtime loop runs, its thread does it before its next cycle."""
        if self.running:
            self._reset_requested = True
            deadline = time.monotonic() + 10 * self.period_s + 0.1
            while self._reset_requested and self.running and time.monotonic() < deadline:
                time.sleep(self.period_s / 4)
        else:
            self._do_reset()

    def _do_reset(self) -> None:
        fifo = self.stats.sched_fifo
        self.stats = CycleStats(sched_fifo=fifo)
        self._reset_requested = False


#: receive what has come (waiting up to the timeout for the first frame): [] if nothing
BatchReceive = Callable[[float], Sequence[can.Message]]


def batch_receiver(bus: can.BusABC) -> BatchReceive:
    """The bus's ``recv_batch`` (marmsim, marmlocal: the frames read together in one
    call), else ``recv`` one frame at a time."""
    batch: BatchReceive | None = getattr(bus, "recv_batch", None)
    if batch is not None:
        return batch
    recv = bus.recv

    def one(timeout: float) -> Sequence[can.Message]:
        msg = recv(timeout)
        return () if msg is None else (msg,)

    return one


def period_jitter_us(times: Sequence[float], period_s: float) -> dict[str, float]:
    """p50/p99/max of |t[i+1] − t[i] − period| in µs (ordered times; ring buffers are
    sorted first, so wrap-around does not matter)."""
    ordered = sorted(times)
    if len(ordered) < 2:
        return {"p50": 0.0, "p99": 0.0, "max": 0.0, "n": float(len(ordered))}
    dev = sorted(abs(b - a - period_s) * 1e6 for a, b in itertools.pairwise(ordered))

    def pct(p: float) -> float:
        return dev[min(len(dev) - 1, round(p * (len(dev) - 1)))]

    return {"p50": pct(0.50), "p99": pct(0.99), "max": dev[-1], "n": float(len(dev))}

