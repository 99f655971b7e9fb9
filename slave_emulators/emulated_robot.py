"""The emulated MARM robot: all slaves of the robot on ONE python-can bus.

Theory of operation
-------------------
One :class:`EmulatedRobot` owns the shared :class:`RobotPhysics` and one :class:`Slave` per node
of the topology (18 drives, 3 FT6, the IMU, the power board), all served from a single
``can.BusABC`` (never one bus per slave: each extra receiver costs a deep copy per frame
on the ``virtual`` interface). Threads:

* **receive** - the only reader of the bus (optionally SCHED_FIFO); dispatches by
  COB-ID: 0x000 NMT, the SYNC COB-ID, 0x600 + id SDO requests, the RPDO COB-IDs of the
  nodes (re-routed whenever a node recompiles its PDOs). Everything else is ignored.
  In lockstep on a bus that can deliver frames directly (``attach_receiver``: the
  in-process ``marmlocal`` bus) there is no receive thread: the sender's thread runs the
  same dispatch, so a master's SYNC returns with the TPDOs queued and the physics stepped.
* **timer** - heartbeats by wall clock (both modes) and the SDO transfer timeout.
* **physics** (realtime mode only) - advances the physics with wall-clock time.

At a SYNC the emulator first samples and sends every node's TPDOs (one batch: the inputs
latched at the SYNC, so the answer is fast), then writes the RPDO data received before
the SYNC to the objects (the outputs actuated at the SYNC). The drives do their share of
this and of every physics step (demand, measurement) all at once on arrays
(:mod:`slave_emulators.drive_bank`), node by node only for what is not a plain cycle.
Then:

* **lockstep**: every node hands its demand to the physics, the physics advances by the
  drives' communication cycle period (0x1006, µs), every node reads it back. Physics time
  moves ONLY on SYNC, so the same frame sequence gives bit-identical TPDOs whatever the
  wall clock does (brake timings are simulated time too).
* **realtime**: the physics advances with wall-clock time, one step per ``period_s``
  (``dt`` = the measured time since the last step, at most ``MAX_CATCH_UP_PERIODS``
  periods), whether
  or not SYNCs come. While a master sends SYNC at least at the physics rate, the receive
  thread itself does the step right after it has answered a SYNC, when one is due (a
  period, less a quarter of jitter, since the last): the physics then never competes with
  the SYNC -> TPDO path, for the GIL or for ``emulator.lock``, and the next SYNC finds it
  done. Then the physics thread steps only when no SYNC did for 2.5 periods (a SYNC more
  than 1.5 periods late); without a master, or with one slower than 1.25 periods, it
  steps once per period. Drives whose master stopped sending SYNC for > 100 ms, or whose
  heartbeat consumer (0x1016) lost the master's heartbeat, react per 0x6007.

Locks, always taken in this order: ``emulator._step_lock`` makes one realtime step at a
time, ``emulator.lock`` guards every object store (each frame is handled under it),
``emulator.physics_lock`` guards the physics. Nodes touch the physics only in ``control()``
/ ``measure()``, which run under both; a realtime step in the physics thread holds only
the physics lock while it computes, so a SYNC is answered meanwhile.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import statistics
import threading
import time
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import can

from .drive import MASTER_LOSS_TIMEOUT_S, DriveSlave
from .drive_bank import DriveBank
from .faults import FaultInjector
from .generic import GenericSlave
from .nmt import NmtState
from .os_threads import os_named
from .persistence import ParameterStorage
from .physics import ActuatorParams, PhysicsOptions, RobotPhysics
from .sensors import Ft6Slave, ImuSlave, PowerBoardSlave
from .slave import Slave
from .topology import NodeSpec, Topology, load_topology

LOG = logging.getLogger(__name__)

Mode = Literal["lockstep", "realtime"]

#: Default realtime physics period and the default cycle if 0x1006 reads 0.
DEFAULT_PERIOD_S = 0.002
#: Realtime: a SYNC steps the physics if at least this fraction of a period has passed
#: since the last step (SYNC jitter tolerated; a faster master steps it every n-th SYNC).
SYNC_STEP_FRACTION = 0.75
#: a late realtime physics step covers at most this many periods of wall-clock time
MAX_CATCH_UP_PERIODS = 4
#: Realtime: SYNCs drive the physics while their mean period is below this many physics
#: periods (else the physics thread steps in between).
SYNC_DRIVES_BELOW = 1.25


@dataclass
class EmulatorCounters:
    """What the emulator has done since :meth:`EmulatedRobot.start`."""

    frames_received: int = 0
    syncs: int = 0
    tpdos_sent: int = 0
    rpdos_received: int = 0
    sdo_requests: int = 0
    nmt_commands: int = 0
    frames_sent: int = 0
    send_errors: int = 0
    physics_steps: int = 0
    #: Realtime physics steps done by the receive thread right after a SYNC.
    sync_steps: int = 0
    late_steps: int = 0
    #: Time from picking up a SYNC to the last of its TPDOs handed to the bus (s).
    sync_response_s: collections.deque[float] = field(
        default_factory=lambda: collections.deque(maxlen=20000)
    )

    def sync_response_percentiles(self) -> dict[str, float]:
        """p50/p99/max of :attr:`sync_response_s` in microseconds (empty if no SYNC)."""
        samples = sorted(self.sync_response_s)
        if not samples:
            return {}
        p99 = samples[min(len(samples) - 1, int(len(samples) * 0.99))]
        return {
            "p50_us": statistics.median(samples) * 1e6,
            "p99_us": p99 * 1e6,
            "max_us": samples[-1] * 1e6,
        }


def build_physics(topology: Topology) -> RobotPhysics:
    """The robot physics for ``topology`` (URDF + actuator table + simulation settings)."""
    return RobotPhysics.from_options(PhysicsOptions.from_topology(topology))


#: SCHED_FIFO priorities of the emulator's threads (``realtime_priority``): the SYNC path
#: (receive thread; a hub relaying to it should run at the same priority) above the
#: physics, the heartbeat timer below both.
RECEIVE_PRIORITY = 30
PHYSICS_PRIORITY = 10
TIMER_PRIORITY = 5


def try_realtime_priority(priority: int) -> bool:
    """SCHED_FIFO for the calling thread if the OS allows it; silently nothing otherwise.

    Threads created afterwards by this thread inherit the policy. Only for threads that
    block between short bursts of work (never a spinning loop).

    :return: whether it took effect.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError, PermissionError):
        return False
    return True


class EmulatedRobot:
    """All emulated slaves of the robot on one bus.

    :param config_path: the robot topology (``configs/marm.yaml``).
    :param bus: the one bus the slaves share (``virtual`` in process, ``hub.local_bus()``).
    :param mode: ``"lockstep"`` (physics advances only on SYNC) or ``"realtime"``.
    :param state_dir: where stored parameters live (``None``: in memory).
    :param physics: use this physics instead of building one from the topology.
    :param period_s: realtime physics period.
    :param sdo_timeout_s: a segmented SDO transfer idle this long is aborted.
    :param realtime_priority: in realtime mode, try SCHED_FIFO for the receive, physics
        and timer threads (:data:`RECEIVE_PRIORITY` > :data:`PHYSICS_PRIORITY` >
        :data:`TIMER_PRIORITY`). Only for a process of its own (``python -m
        slave_emulators``), whose other threads should be FIFO too (a thread the OS
        preempts while it holds the GIL or ``emulator.lock`` stalls the SYNC path).
    :param nodes: emulate only these node ids (partial hardware in the loop: the others
        are real, or another emulator's). The physics still simulates the whole robot; the
        joints of the drives not emulated here stay where their engaged brakes hold them.
    :raises TopologyError: a bad topology, or ``nodes`` names a node it does not have.
    """

    def __init__(
        self,
        config_path: Path,
        bus: can.BusABC,
        *,
        mode: Mode,
        state_dir: Path | None = None,
        physics: RobotPhysics | None = None,
        period_s: float = DEFAULT_PERIOD_S,
        sdo_timeout_s: float = 1.0,
        realtime_priority: bool = False,
        nodes: Collection[int] | None = None,
    ) -> None:
        if mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode must be 'lockstep' or 'realtime', not {mode!r}")
        #: The whole robot (the physics is built from it, every joint simulated).
        self.robot = load_topology(Path(config_path))
        #: The nodes this emulator emulates: all, or the ``nodes`` selection.
        self.topology = self.robot if nodes is None else self.robot.subset(nodes)
        self.bus = bus
        self.mode: Mode = mode
        self.period_s = period_s
        self._fifo = realtime_priority and mode == "realtime"
        self.lock = threading.RLock()
        self.physics_lock = threading.RLock()
        self.physics = physics if physics is not None else build_physics(self.robot)
        self.storage = ParameterStorage(state_dir)
        self.counters = EmulatorCounters()
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._started = False
        self._direct = False  # frames delivered by the bus in the sender's thread
        self._last_sync: float | None = None
        self._sync_interval = math.inf  # running mean of the SYNC period (realtime)
        # realtime stepping (monotonic times): the last step, the last one a SYNC drove
        self._step_lock = threading.Lock()
        self._last_step = time.monotonic()
        self._last_sync_step = -math.inf
        self.nodes: dict[int, Slave] = {}
        for spec in sorted(self.topology.nodes, key=lambda n: n.node_id):
            self.nodes[spec.node_id] = self._make_node(spec, sdo_timeout_s)
        self._slaves: tuple[Slave, ...] = tuple(self.nodes.values())
        self._drives: tuple[DriveSlave, ...] = tuple(
            n for n in self._slaves if isinstance(n, DriveSlave)
        )
        self._others: tuple[Slave, ...] = tuple(
            n for n in self._slaves if not isinstance(n, DriveSlave)
        )
        #: the nodes with per-SYNC bookkeeping (the others' on_sync is Slave's no-op)
        self._sync_counting: tuple[Slave, ...] = tuple(
            n for n in self._slaves if type(n).on_sync is not Slave.on_sync
        )
        self._drive_bank = DriveBank(self._drives, self.physics)
        self._vectorised_drives = True
        self._rpdo_routes: dict[int, Slave] = {}
        for node in self._slaves:
            node.on_pdo_config_changed = self._reroute
        self.faults = FaultInjector(self)

    @property
    def vectorised_drives(self) -> bool:
        """The drives' cyclic work runs on arrays (:mod:`slave_emulators.drive_bank`);
        ``False`` runs it node by node (the reference the tests compare it with)."""
        return self._vectorised_drives

    @vectorised_drives.setter
    def vectorised_drives(self, on: bool) -> None:
        with self.lock:
            self._drive_bank.write_back()  # the nodes' own objects are complete again
            self._drive_bank.invalidate()  # and the bank takes its snapshots anew
            self._vectorised_drives = bool(on)

    def _make_node(self, spec: NodeSpec, sdo_timeout_s: float) -> Slave:
        common: dict[str, Any] = {
            "lock": self.lock,
            "transmit": self._transmit,
            "storage": self.storage,
            "sdo_timeout_s": sdo_timeout_s,
            "fd": self.topology.fd,
        }
        if spec.device_class == "drive":
            actuator_cfg = self.topology.actuators.get(spec.node_id % 10)
            return DriveSlave(
                spec,
                physics=self.physics,
                actuator=ActuatorParams.from_mapping(actuator_cfg) if actuator_cfg else None,
                brake_release_time_s=self.topology.simulation.brake_release_time_s,
                **common,
            )
        if spec.device_class == "ft6":
            return Ft6Slave(spec, physics=self.physics, **common)
        if spec.device_class == "imu":
            return ImuSlave(spec, physics=self.physics, **common)
        if spec.device_class == "power_board":
            return PowerBoardSlave(spec, physics=self.physics, **common)
        return GenericSlave(spec, **common)

    # ------------------------------------------------------------------ life cycle
    def start(self) -> EmulatedRobot:
        """Start the threads and boot every node (boot-up messages, then heartbeats)."""
        if self._started:
            return self
        self._started = True
        self._stop.clear()
        # lockstep on an in-process bus that can deliver directly (marmlocal): the frames
        # are handled in the sender's thread, so a SYNC returns with the TPDOs queued and
        # the physics stepped: no thread hop per frame, the lockstep runs at CPU speed
        attach = getattr(self.bus, "attach_receiver", None) if self.mode == "lockstep" \
            else None
        self._direct = callable(attach)
        if attach is not None and self._direct:
            attach(self._handle)
        else:
            self._spawn(self._receive_loop, "emulator-rx")
        with self.lock, self.physics_lock:
            for node in self._slaves:
                node.boot()
        self._spawn(self._timer_loop, "emulator-timer")
        if self.mode == "realtime":
            self._spawn(self._physics_loop, "emulator-physics")
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the threads (the bus stays open: it belongs to the caller)."""
        if not self._started:
            return
        self._stop.set()
        if self._direct:
            self.bus.attach_receiver(None)  # type: ignore[attr-defined]
            self._direct = False
        for thread in self._threads:
            thread.join(timeout)
        self._threads.clear()
        self._started = False

    def __enter__(self) -> EmulatedRobot:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def _spawn(self, target: Callable[[], None], name: str) -> None:
        thread = threading.Thread(target=os_named(target, name), name=name, daemon=True)
        thread.start()
        self._threads.append(thread)

    # ------------------------------------------------------------------ bus
    def _transmit(self, messages: Sequence[can.Message]) -> None:
        if not messages:
            return
        bus = self.bus
        try:
            with self._send_lock:
                send_batch = getattr(bus, "send_batch", None)
                if send_batch is not None and len(messages) > 1:
                    send_batch(list(messages))
                else:
                    for message in messages:
                        bus.send(message, timeout=0.1)
            self.counters.frames_sent += len(messages)
        except (can.CanError, OSError, ValueError) as exc:
            self.counters.send_errors += 1
            LOG.debug("emulator send failed: %s", exc)

    def _reroute(self, node: Slave) -> None:
        routes = {cob: n for cob, n in self._rpdo_routes.items() if n is not node}
        sync = self.topology.sync_cob_id
        for cob in node.pdo.rpdos:
            if cob not in (sync, 0x000) and not 0x600 < cob < 0x680:  # those come first
                routes[cob] = node
        self._rpdo_routes = routes

    def _receive_loop(self) -> None:
        if self._fifo:
            try_realtime_priority(RECEIVE_PRIORITY)
        bus = self.bus
        handle = self._handle
        while not self._stop.is_set():
            try:
                message = bus.recv(timeout=0.05)
            except (can.CanError, OSError, ValueError):
                if self._stop.is_set():
                    return
                time.sleep(0.01)
                continue
            if message is not None:
                handle(message)

    def _handle(self, message: can.Message) -> None:
        """One received frame (the receive thread's, or the sender's thread when the bus
        delivers directly: see :meth:`start`)."""
        if message.is_error_frame or message.is_remote_frame or message.is_extended_id:
            return
        counters = self.counters
        counters.frames_received += 1
        cob = message.arbitration_id
        try:
            target = self._rpdo_routes.get(cob)  # the most frequent frames first
            if target is not None:
                counters.rpdos_received += 1
                with self.lock:
                    target.on_rpdo(cob, bytes(message.data))
            elif cob == self.topology.sync_cob_id:
                self._on_sync()
            elif cob == 0x000:
                self._on_nmt(bytes(message.data))
            elif 0x700 < cob < 0x780:  # a heartbeat: the drives' consumers (0x1016)
                now = time.monotonic()
                for drive in self._drives:
                    drive.on_heartbeat(cob - 0x700, now)
            elif 0x600 < cob < 0x680:
                node = self.nodes.get(cob - 0x600)
                if node is not None:
                    counters.sdo_requests += 1
                    with self.lock:
                        self._drive_bank.write_back(node.node_id)
                        node.on_sdo(bytes(message.data))
        except Exception:  # a bad frame must not kill the emulator
            LOG.exception("emulator: error handling frame 0x%03X", cob)

    def write_back(self, node_id: int | None = None) -> None:
        """Bring the drive objects (one, or all with None) up to date with the vectorised
        drive bank, before code outside the cycle acts on a drive (emulator lock held)."""
        self._drive_bank.write_back(node_id)

    def _on_nmt(self, data: bytes) -> None:
        if len(data) < 2:
            return
        self.counters.nmt_commands += 1
        command, target = data[0], data[1]
        with self.lock, self.physics_lock:  # a reset node restarts the application
            self._drive_bank.write_back(None if target == 0 else target)
            if target == 0:
                for node in self._slaves:
                    node.on_nmt(command)
            elif target in self.nodes:
                self.nodes[target].on_nmt(command)

    def _on_sync(self) -> None:
        started = time.perf_counter()
        picked_up = time.monotonic()
        self._track_sync(picked_up)
        counters = self.counters
        counters.syncs += 1
        frames: list[can.Message] = []
        with self.lock:
            drive_tpdos = self._drive_bank.sample_tpdos() if self._vectorised_drives else {}
            for node in self._slaves:
                if node.nmt_state is NmtState.OPERATIONAL:
                    tpdos = drive_tpdos.get(node.node_id)
                    frames.extend(node.sample_tpdos() if tpdos is None else tpdos)
        self._transmit(frames)
        counters.tpdos_sent += len(frames)
        counters.sync_response_s.append(time.perf_counter() - started)
        with self.lock:
            if self._vectorised_drives:
                self._drive_bank.apply_rpdos()
                for node in self._others:
                    node.apply_rpdos()
            else:
                for node in self._slaves:
                    node.apply_rpdos()
            for node in self._sync_counting:
                node.on_sync()
            if self.mode == "lockstep":
                with self.physics_lock:
                    self._control()
                    self.physics.step(self.cycle_period_s)
                    self._measure()
                return
        # realtime: the answer is out, the next SYNC is a period away: step now if due
        if picked_up - self._last_step >= SYNC_STEP_FRACTION * self.period_s:
            self._realtime_step(time.monotonic(), from_sync=True)

    def _track_sync(self, now: float) -> None:
        last = self._last_sync
        self._last_sync = now
        interval = math.inf if last is None else now - last
        if interval > 4 * self.period_s or math.isinf(self._sync_interval):
            self._sync_interval = interval  # (re)start the estimate
        else:
            self._sync_interval += 0.2 * (interval - self._sync_interval)

    def _realtime_step(self, now: float, *, from_sync: bool) -> bool:
        """One realtime step of the wall-clock time elapsed since the last one (either
        thread; one at a time). The physics thread's step releases ``emulator.lock`` while
        the physics computes. :return: whether it stepped."""
        if not self._step_lock.acquire(blocking=not from_sync):
            return False  # the physics thread is stepping right now
        try:
            period = self.period_s
            elapsed = now - self._last_step
            minimum = SYNC_STEP_FRACTION * period if from_sync else period
            if elapsed < minimum:
                return False  # the other thread stepped meanwhile
            self._last_step = now
            if from_sync:
                self._last_sync_step = now
                self.counters.sync_steps += 1
            if elapsed > 2 * period:
                self.counters.late_steps += 1
            # Catch up on a late step (the implicit integrator is stable for substeps up
            # to 2 ms); only a stall longer than MAX_CATCH_UP_PERIODS loses time.
            dt = min(elapsed, MAX_CATCH_UP_PERIODS * period)
            with self.lock, self.physics_lock:
                self._control()
            with self.physics_lock:
                self.physics.step(dt)
            with self.lock, self.physics_lock:
                self._measure()
                if self._input_backlog():
                    # frames not read yet may hold the master's heartbeat or SYNC: this
                    # emulator is behind, not the master gone (a drive has a CPU of its
                    # own; the emulator shares one). The next step decides.
                    return True
                last_sync = self._last_sync
                now = time.monotonic()
                for drive in self._drives:
                    if drive.heartbeat_expired(now):  # the master's heartbeat (0x1016)
                        self._drive_bank.write_back(drive.node_id)
                        drive.master_lost()
                if last_sync is not None:
                    since = now - last_sync
                    if since > MASTER_LOSS_TIMEOUT_S:  # else no drive reacts
                        self._drive_bank.write_back()
                        for drive in self._drives:
                            drive.check_master(since)
            return True
        finally:
            self._step_lock.release()

    def _input_backlog(self) -> int:
        """Frames the bus has received that the receive thread has not read yet (0 when
        the bus cannot tell)."""
        pending = getattr(self.bus, "pending", None)  # the marmsim buses
        if isinstance(pending, int):
            return pending
        queue = getattr(self.bus, "queue", None)  # python-can's virtual bus
        qsize = getattr(queue, "qsize", None)
        return int(qsize()) if callable(qsize) else 0

    @property
    def cycle_period_s(self) -> float:
        """The drives' communication cycle period (0x1006 of the first drive), seconds."""
        for node in self._drives:
            micros = int(node.store.values[(0x1006, 0)])  # not a measured object
            if micros > 0:
                return micros / 1e6
            break
        return DEFAULT_PERIOD_S

    def _control(self) -> None:
        """Every node hands its demand to the physics (both locks held)."""
        if self._vectorised_drives:
            self._drive_bank.control()
            for node in self._others:
                node.control()
            return
        for node in self._slaves:
            node.control()

    def _measure(self) -> None:
        """Every node reads the physics back (both locks held)."""
        if self._vectorised_drives:
            self._drive_bank.measure()
            for node in self._others:
                node.measure()
        else:
            for node in self._slaves:
                node.measure()
        self.counters.physics_steps += 1

    # ------------------------------------------------------------------ threads
    def _timer_loop(self) -> None:
        if self._fifo:
            try_realtime_priority(TIMER_PRIORITY)
        while not self._stop.is_set():
            now = time.monotonic()
            wake = now + 0.05
            frames: list[can.Message] = []
            with self.lock:
                for node in self._slaves:
                    due, out = node.poll(now)
                    wake = min(wake, due)
                    frames.extend(out)
            self._transmit(frames)
            self._stop.wait(max(0.0005, wake - time.monotonic()))

    def _physics_loop(self) -> None:
        if self._fifo:
            try_realtime_priority(PHYSICS_PRIORITY)
        period = self.period_s
        while not self._stop.is_set():
            last = self._last_step
            # SYNCs at the physics rate drive the physics: leave them a period and a half
            # of jitter. (A step follows a SYNC answer, so ``last + n * period`` is where
            # the next answers are: waking there would take the GIL from them; half-way
            # is free.) Slower SYNCs: step once per period in between.
            driven = (
                last - self._last_sync_step < 0.5 * period
                and self._sync_interval < SYNC_DRIVES_BELOW * period
            )
            due = last + (2.5 * period if driven else period)
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
                continue  # look again: a SYNC may have stepped meanwhile
            self._realtime_step(time.monotonic(), from_sync=False)

    # ------------------------------------------------------------------ helpers
    def stats(self) -> dict[str, object]:
        """The counters as plain data (for logs, ``--json`` and the ``stats`` command)."""
        c = self.counters
        return {
            "mode": self.mode,
            "physics_time_s": self.physics.time_s,
            "frames_received": c.frames_received,
            "frames_sent": c.frames_sent,
            "send_errors": c.send_errors,
            "syncs": c.syncs,
            "tpdos_sent": c.tpdos_sent,
            "rpdos_received": c.rpdos_received,
            "sdo_requests": c.sdo_requests,
            "nmt_commands": c.nmt_commands,
            "physics_steps": c.physics_steps,
            "sync_steps": c.sync_steps,
            "late_steps": c.late_steps,
            "sync_response": c.sync_response_percentiles(),
            "faults": self.faults.active(),
        }

    def node_ids(self, device_class: str | None = None) -> list[int]:
        """Node ids on the emulator (optionally of one class)."""
        return [n.node_id for n in self._slaves if device_class in (None, n.device_class)]
