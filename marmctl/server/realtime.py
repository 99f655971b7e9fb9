"""The realtime half of the MARM server: the fieldbus and every safety reaction.

(Long because every safety reaction is decided here, in one cyclic hook over one process image.)

Theory of operation
-------------------
:class:`RealtimeCore` owns the fieldbus: the CANopen :class:`~marmctl.master.master.
Master`, the cyclic exchange (SYNC → TPDOs → hook → RPDOs at the client's period), the
process image, the :class:`~marmctl.server.robot.RobotBridge`, the command worker that
runs the bus jobs (start/stop motors, brakes, SDO, gains, fault reset, period changes,
re-joining rebooted nodes) and the flight recorder. It has no socket and no protocol
session: it reaches the link half (:mod:`marmctl.server.link`) only through the shared
memory of :mod:`marmctl.server.shared_image` and the pipe of :mod:`marmctl.server.ipc`.
It runs in a process of its own (``marmctl server``), or in a thread of the link's
process behind the same interfaces (tests with an in-process virtual bus).

Every safety reaction is decided here, in the cyclic hook (:meth:`RealtimeCore._on_cycle`),
from what the hook can see without the link:

* the references the link accepted, read from the reference ring at the start of the
  hook, each with its arrival time (the kernel's receive timestamp): they feed the
  :class:`~marmctl.server.safety.ReferenceRateMonitor` and the
  :class:`~marmctl.server.safety.CommBreakLadder`, so the rate check and the comm-break
  watchdog measure the link, not this process's scheduling; a reference the bridge
  refuses goes back to the link as ``("rejected", why)``;
* the link record: the session state, the controller's session id and when it was last
  heard (client silence, idle timeout);
* the master's heartbeat and EMCY events, and the drives' statuswords (drive fault).

The recovery (brakes engaged, control mode idle, disable operation in the output image:
the very next RPDOs carry them) happens here at once; the link is told afterwards
(``("safety", event, recovery)``) and fires SAFETY_STOP in its session. Until the session
has (the link record's ``trips_acked``), this process treats the motors as stopped. A
link that is gone (its pipe closed: killed, crashed) sends no more references: while the
robot moves, the comm-break ladder stops it as for any silence (within period + threshold
plus a cycle); motors started but not moving are stopped at once; then this process
exits — nobody is left to serve (``marmctl server`` is one command: it is restarted as a
whole).
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import itertools
import logging
import math
import os
import signal
import threading
import time
import traceback
import uuid
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import can
import numpy as np
import numpy.typing as npt

from marmctl.config import DeviceClass, RobotConfig, SafetyScope
from marmctl.errors import MarmError
from marmctl.extras import require_simulator
from marmctl.master.cyclic import (
    CyclicExchange,
    OutputImage,
    ProcessImage,
    try_realtime_scheduling,
)
from marmctl.master.emcy import EmcyEvent
from marmctl.master.heartbeat import (
    BootUp,
    HeartbeatEvent,
    NmtState,
    NodeLost,
    NodeRecovered,
    NodeStateChanged,
)
from marmctl.master.master import Master
from marmctl.master.network import open_bus
from marmctl.master.nmt import NmtCommand
from marmctl.protocol.messages import (
    BrakeStatus,
    Connect,
    EngageBrakes,
    FaultKind,
    InjectFault,
    MessageType,
    RefFlag,
    ReleaseBrakes,
    ResetFaults,
    SafetyAction,
    SafetyCause,
    SafetyEvent,
    SdoInfo,
    SdoRead,
    SdoWrite,
    SetGains,
    SetLeds,
    SetMotorRefs,
    SetPeriod,
    SlavesDescription,
    StartMotors,
    Status,
    StopMotors,
    Takeover,
    as_bytes,
)
from marmctl.protocol.session import CommandResult
from marmctl.protocol.states import SERVER_TABLE, ServerEvent, ServerState
from marmctl.recording.can_trace import CanTraceRecorder, CanTraceStats
from marmctl.scheduling import name_os_thread, os_named
from marmctl.server.flight_recorder import FlightRecorder, with_flight_recorder_file
from marmctl.server.ipc import Endpoints, ReadyInfo, Rings
from marmctl.server.robot import RobotBridge, StopPlan
from marmctl.server.safety import (
    CommBreakLadder,
    CommBreakPolicy,
    LadderStage,
    RateTrip,
    ReferenceRateMonitor,
)
from marmctl.server.shared_image import LINK_DTYPE, SeqlockRing
from marmctl.server.telemetry import TelemetryEncoder

__all__ = ["RealtimeCore", "RealtimeOptions", "apply_fault", "realtime_main"]

LOG = logging.getLogger("marmctl.server")

_MOTORS_ON = frozenset({ServerState.MOTORS_STARTED, ServerState.MOTORS_CONTROLLED})
_SIM_FIFO_PRIORITY = 30
#: the pipe reader and the command worker, below the cyclic thread (50)
_PIPE_FIFO_PRIORITY = 40
_WORKER_FIFO_PRIORITY = 35
#: the fieldbus's own threads (a marmsim bus's reader, the master's receiver and its
#: heartbeat producer): the cyclic thread waits for the TPDOs they take in, the drives'
#: heartbeat consumers for the heartbeat they send. Under SCHED_OTHER, ordinary load on
#: the machine delayed them by 300 ms (every node "lost" at once, SYNC gaps of 159 ms).
#: Above ordinary load, below an application's realtime threads (marmctl's clients ask
#: for 20): they handle every frame of the bus, and must not preempt a controller's
#: thread that holds its interpreter lock (its other threads would wait)
_FIELDBUS_FIFO_PRIORITY = 10
#: cycle-period deviations kept for the jitter figure (16 s at 500 Hz)
_JITTER_HISTORY = 8192
#: how often the jitter p99 figure is recomputed (a partition of 8192 values)
_FIGURES_PERIOD_S = 0.1
#: commands whose ACK confirms what the telemetry shows (brake status, CiA 402 state,
#: fault bits): their result waits for the telemetry of the image that confirmed it, so
#: a client reads the confirmed state as soon as the ACK is in
_CONFIRMED_IN_TELEMETRY = frozenset({
    MessageType.START_MOTORS, MessageType.STOP_MOTORS, MessageType.RELEASE_BRAKES,
    MessageType.ENGAGE_BRAKES, MessageType.RESET_FAULTS})
#: how many cycles a result waits at most for that telemetry (the link may be gone)
_PUBLISH_WAIT_CYCLES = 3
#: the streams of a telemetry ring record, in TelemetryEncoder.build's order
_TELEMETRY_FIELDS = ("motors", "ft6", "imu", "power")


@contextlib.contextmanager
def _inherited_fifo(priority: int) -> Iterator[None]:
    """SCHED_FIFO for the calling thread while the block runs (the threads it starts
    inherit it), then its previous policy again; nothing if not permitted."""
    try:
        policy = os.sched_getscheduler(0)
        param = os.sched_getparam(0)
    except (AttributeError, OSError):
        yield
        return
    changed = try_realtime_scheduling(priority)
    try:
        yield
    finally:
        if changed:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, policy, param)


def _raise_to_fifo(threads: Iterable[threading.Thread], priority: int) -> None:
    """SCHED_FIFO at ``priority`` for running ``threads`` (Linux: by thread id); nothing
    where not permitted."""
    for thread in threads:
        tid = thread.native_id
        if tid is not None:
            with contextlib.suppress(AttributeError, OSError):
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))


def apply_fault(faults: Any, body: InjectFault) -> None:
    """Carry out an INJECT_FAULT on an emulator's ``FaultInjector``.

    :raises KeyError: no such node on the emulator.
    :raises ValueError: the fault does not fit the node (not a drive).
    """
    node, on = body.node_id, not body.clear
    kind = body.fault
    if kind is FaultKind.ALL:
        faults.clear_all()
    elif kind is FaultKind.NODE_LOST:
        (faults.drop_node if on else faults.restore_node)(node)
    elif kind is FaultKind.ENCODER:
        faults.encoder_fault(node, on)
    elif kind is FaultKind.OVER_TEMPERATURE:
        faults.over_temperature(node, body.delta_degC if on else 0.0)
    elif kind is FaultKind.BRAKE_STUCK:
        faults.brake_fails(node, on)
    elif kind is FaultKind.EMCY:
        if on:
            faults.emcy(node, body.code)
        else:
            faults.clear_emcy(node)
    elif kind is FaultKind.SDO_TIMEOUT:
        if on:
            faults.sdo_timeout(node, body.code)
        else:
            faults.clear_sdo(node)


@dataclasses.dataclass(frozen=True)
class RealtimeOptions:
    """The realtime core's settings (picklable: they cross to a spawned process)."""

    policy: CommBreakPolicy
    rolling_window: int
    first_ref_max_jump_rad: float
    client_silence_s: float
    idle_timeout_s: float
    client_silence_after_trip_s: float
    brake_timeout_s: float
    idle_period_s: float
    sim: bool = False
    simulator: bool = False  #: the bus is the simulator (fault injection allowed)
    can_trace: Path | None = None
    flight_recorder_s: float = 0.0
    flight_recorder_dir: Path | None = None
    server_version: str = "marmctl-server"
    switch_interval_s: float | None = None
    log_level: int | None = None  #: a process of its own: the "marmctl.server" level
    #: a process of its own: exit when the link is gone (after the safe stop)
    exit_without_link: bool = False


@dataclasses.dataclass
class _Rejoin:
    """A node that rebooted under the running server (it lost its configuration)."""

    why: str  #: what showed it ("boot-up message", "back in PRE_OPERATIONAL")
    since: float  #: monotonic time it was seen
    stage: str = "re-joining"  #: "re-joining", "re-joined" or "re-join failed"
    problem: str = ""  #: why the re-join failed
    again: bool = False  #: it booted again while being re-joined
    configuring: bool = False  #: the worker is configuring it now

    def note(self, now: float) -> str:
        """What ``slaves`` shows for the node."""
        if self.stage == "re-join failed":
            return f"re-join failed ({self.why}): {self.problem}"[:512]
        return f"{self.stage} after a reboot ({self.why}, {now - self.since:.0f} s ago)"


class RealtimeCore:
    """The fieldbus, the cyclic loop, the command worker and every safety reaction.

    :param config: the robot configuration.
    :param bus: the fieldbus (python-can); None opens ``config.bus`` (or, with
        ``options.sim``, a private marmlocal channel shared with the embedded emulator).
    :param options: the settings.
    :param endpoints: the shared memory and the pipe to the link.
    """

    def __init__(self, config: RobotConfig, bus: can.BusABC | None, options: RealtimeOptions,
                 endpoints: Endpoints) -> None:
        self.config = config
        self.options = options
        self.policy = options.policy
        self._given_bus = bus
        self._owned_buses: list[can.BusABC] = []
        self._conn = endpoints.conn
        self._send_lock = threading.Lock()
        self._tick = endpoints.tick
        self._endpoints = endpoints
        self.emulator: Any = None  #: the embedded emulator (``sim``), else None
        self.sim_channel: str | None = None
        self.master: Master | None = None
        self.cyclic: CyclicExchange | None = None
        self.bridge: RobotBridge | None = None
        self.present: tuple[int, ...] = ()
        self.flight_recorder: FlightRecorder | None = None
        self.can_trace: CanTraceRecorder | None = None
        self.can_trace_stats: CanTraceStats | None = None
        self._telemetry: TelemetryEncoder | None = None
        #: the telemetry ring's scratch record and, per stream, (count field, the
        #: encoder's records, their byte view, the slot's byte view): see _publish
        self._telemetry_copies: tuple[Any, list[tuple[str, Any, Any, Any]]] | None = None
        self.rate = ReferenceRateMonitor(options.rolling_window)
        self.ladder = CommBreakLadder(options.idle_period_s, self.policy)
        self._stop_plan: StopPlan | None = None
        self._lock = threading.RLock()
        self._jobs: collections.deque[tuple[int, MessageType, Callable[[], CommandResult],
                                            bool]] = collections.deque()
        self._jobs_ready = threading.Condition()
        self._jobs_running = 0  #: the controller's (and this core's own) jobs
        self._job_done_at = 0.0  #: when a controller's job last completed
        self._threads: list[threading.Thread] = []
        self._closing = threading.Event()
        #: set once the core has stopped (closed by the link, or the link is gone)
        self.finished = threading.Event()
        self._started = False
        self._trips: collections.deque[tuple[str, Any, float]] = collections.deque()
        self._t0 = time.monotonic()
        self._cycle = 0
        #: the process-image cycle whose telemetry the ring holds last
        self._published_image = 0
        self._published = threading.Condition()
        self._last_sync: float | None = None
        self._jitter = np.zeros(_JITTER_HISTORY)
        self._jitter_n = 0
        self._jitter_p99 = 0.0
        self._next_figures = 0.0
        self._refs_accepted = 0
        self._refs_refused = 0
        self._rate_violations = 0
        self._comm_breaks = 0
        self._last_gap_log = -math.inf
        self._lost: set[int] = set()
        self._info = LOG.isEnabledFor(logging.INFO)
        self._debug = LOG.isEnabledFor(logging.DEBUG)
        self._rejoin: dict[int, _Rejoin] = {}
        self._rejoin_queued = False
        self._configured_at = math.inf
        self._safety_log: list[SafetyEvent] = []
        #: the link's session state as this core last read it, and its record
        self._link = np.zeros((), LINK_DTYPE)
        self._state = ServerState.IDLE
        self._trips_sent = 0  #: robot-wide recoveries sent to the link
        #: a safety stop stopped this controller's motors (and it has not started them
        #: again): its silence limit is ``client_silence_after_trip_s``
        self._tripped = False
        self._session_id = 0  #: the controller's session this core last saw
        self._lost_session = 0  #: the controller session this core declared lost
        self._link_gone = False
        self._link_port = 0  #: the link's UDP port (the comm-break check peeks its queue)
        self._link_pid = 0  #: the link's process (0: unknown)
        self._link_stopped_at = 0.0  #: the link gone, the robot stopped: since when
        self._old_switch: float | None = None
        self._rings: Rings | None = None
        self._refs_ring: SeqlockRing | None = None
        self._link_ring: SeqlockRing | None = None
        self._telemetry_ring: SeqlockRing | None = None

    # --- life cycle -------------------------------------------------------------------

    @property
    def safety_events(self) -> list[SafetyEvent]:
        """Every safety event of this core, oldest first."""
        return list(self._safety_log)

    def start(self) -> None:
        """Attach the shared memory, open the bus (or the embedded emulator), discover
        the nodes, start the cyclic loop, the worker and the pipe reader; then send
        ``("ready", ReadyInfo)``.

        :raises MarmError: the master failed (bus, EDS, SDO) during start-up.
        """
        if self._started:
            return
        self._started = True
        self._info = LOG.isEnabledFor(logging.INFO)
        self._debug = LOG.isEnabledFor(logging.DEBUG)
        self._rings = rings = Rings.attach(self._endpoints)
        self._refs_ring, self._link_ring, self._telemetry_ring = (rings.refs, rings.link,
                                                                  rings.telemetry)
        self._refs_ring.read_index = self._refs_ring.head
        self._start_fieldbus()
        for target, name in ((self._worker_loop, "marm-rt-worker"),
                             (self._pipe_loop, "marm-rt-pipe")):
            thread = threading.Thread(target=os_named(target, name), name=name,
                                      daemon=True)
            thread.start()
            self._threads.append(thread)
        self._send(("ready", ReadyInfo(
            self.present, self.sim_channel, os.getpid(),
            tuple(self.emulator.nodes) if self.emulator is not None else ())))

    def _start_fieldbus(self) -> None:
        config = self.config
        options = self.options
        bus = self._given_bus
        if options.sim:
            require_simulator("the server's embedded simulator (sim=True)")
            from slave_emulators.emulated_robot import EmulatedRobot  # --sim only: embedded

            self.sim_channel = f"marmctl-sim-{uuid.uuid4().hex[:12]}"
            # marmlocal: python-can virtual's semantics at a lower cost per frame
            emulator_bus = can.Bus(interface="marmlocal", channel=self.sim_channel,
                                fd=config.bus.fd)
            self._owned_buses.append(emulator_bus)
            self.emulator = EmulatedRobot(config.source_path, emulator_bus, mode="lockstep")
            # The emulator's threads inherit SCHED_FIFO (below the cyclic thread) when
            # permitted: starved by other processes, a lockstep emulator falls behind
            # the SYNCs for good (its queue only grows) and the robot looks lost.
            with _inherited_fifo(_SIM_FIFO_PRIORITY):
                self.emulator.start()
            if bus is None:
                bus = can.Bus(interface="marmlocal", channel=self.sim_channel,
                              fd=config.bus.fd)
                self._owned_buses.append(bus)
        if bus is None:
            with _inherited_fifo(_FIELDBUS_FIFO_PRIORITY):  # its reader thread, if any
                bus = open_bus(config.bus)
            self._owned_buses.append(bus)
        # the EDS files read and checked under the ordinary policy (a second of CPU), the
        # master's threads then raised; the embedded lockstep emulator shares this
        # process: under load it answers later
        master = Master(config, bus, sdo_timeout_s=1.0 if options.sim else 0.5)
        _raise_to_fifo(master.service_threads(), _FIELDBUS_FIFO_PRIORITY)
        self.master = master
        # the writers stay ordinary: a flight-recorder dump is seconds of CPU right after
        # a trip, when the controller starts again
        if options.can_trace is not None:
            self.can_trace = CanTraceRecorder(options.can_trace)
            self.can_trace.attach(master.network)
        self._start_flight_recorder(master)
        master.subscribe_heartbeat(self._on_heartbeat)
        master.subscribe_emcy(self._on_emcy)
        report = master.discover()
        LOG.info("%s", report.text())
        for problem in report.problems():
            LOG.warning("fieldbus: %s", problem)
        self.present = tuple(f.node_id for f in report.found)
        if not self.present:
            LOG.warning("no node answered on the fieldbus (%s %s)%s", config.bus.interface,
                        config.bus.channel if bus is None else bus.channel_info,
                        "" if options.sim else "; did you mean --sim?")
        else:
            master.nmt_all(NmtCommand.START, timeout_s=1.0, node_ids=self.present)
            try:
                master.configure_heartbeat_consumers(self.present)
            except MarmError as exc:
                LOG.warning("configuring the drives' heartbeat consumers (0x1016): %s", exc)
        self._configured_at = time.monotonic()  # heartbeat news from before: start-up
        tpdos, rpdos = master.compile_pdos()
        keep = set(self.present)
        cyclic = CyclicExchange(master.network,
                                {n: c for n, c in tpdos.items() if n in keep},
                                {n: c for n, c in rpdos.items() if n in keep},
                                period_s=options.idle_period_s,
                                sync_cob_id=config.bus.sync_cob_id)
        cyclic.install()
        self.cyclic = cyclic
        self._write_cycle_period(options.idle_period_s)
        bridge = RobotBridge(master, cyclic, config, self.present,
                             brake_timeout_s=options.brake_timeout_s,
                             first_ref_max_jump_rad=options.first_ref_max_jump_rad)
        self.bridge = bridge
        try:
            bridge.read_limits()
        except MarmError as exc:
            LOG.warning("reading the joint limits at start-up: %s (retried at describe "
                        "and start)", exc)
            bridge.limits.clear()
        bridge.all_idle()
        self._telemetry = TelemetryEncoder(config, cyclic.tpdo_codecs, cyclic.node_ids,
                                           self.present)
        cyclic.add_hook(self._on_cycle)
        cyclic.start()

    def _start_flight_recorder(self, master: Master) -> None:
        """The flight recorder's rings, tapping the bus from discovery on (docs/safety.md)."""
        options = self.options
        if options.flight_recorder_s <= 0 or options.flight_recorder_dir is None:
            return
        config = self.config
        self.flight_recorder = recorder = FlightRecorder(
            options.flight_recorder_s, options.flight_recorder_dir,
            motors=len(config.drive_ids), ft6=len(config.nodes_of(DeviceClass.FT6)),
            imu=len(config.nodes_of(DeviceClass.IMU)),
            power=len(config.nodes_of(DeviceClass.POWER_BOARD)), nodes=len(config.nodes),
            metadata={"server_version": options.server_version, "robot": config.name,
                      "simulator": str(options.simulator).lower()},
            moving=lambda: self._state == ServerState.MOTORS_CONTROLLED)
        recorder.attach(master.network)

    def safe_stop(self) -> None:
        """Motors stopped, brakes engaged, and a few RPDOs out with it (idempotent)."""
        bridge, cyclic = self.bridge, self.cyclic
        if bridge is None or cyclic is None or not cyclic.running:
            return
        with self._lock:
            started = bridge.safe_stop()
            self._disarm()
        if started:
            LOG.warning("server stopping: motors %s stopped, brakes engaged",
                        ", ".join(map(str, started)))
        image = cyclic.image
        with contextlib.suppress(MarmError):
            if image is not None:
                cyclic.wait_image(image.cycle + 3, 0.5)

    def close(self) -> None:
        """Safe stop (if motors run), stop the threads, release the master, the
        emulator, the buses this core opened and the shared memory. Idempotent."""
        if self._closing.is_set():
            return
        self.safe_stop()
        self._closing.set()
        with self._jobs_ready:
            self._jobs_ready.notify_all()
        current = threading.current_thread()
        for thread in self._threads:
            if thread is not current:
                thread.join(2.0)
        self._threads.clear()
        cyclic = self.cyclic
        if cyclic is not None:
            cyclic.stop()
            cyclic.uninstall()
        if self.flight_recorder is not None:
            self.flight_recorder.close()  # a dump still queued is written first
        if self.master is not None:
            self.master.close()
        if self.can_trace is not None:
            self.can_trace_stats = stats = self.can_trace.close()
            self.can_trace = None
            LOG.info("CAN trace %s: %d frames written (%d received, %d sent, %d dropped)",
                     self.options.can_trace, stats.written, stats.received, stats.sent,
                     stats.dropped)
        if self.emulator is not None:
            self.emulator.stop()
        for bus in self._owned_buses:
            with contextlib.suppress(Exception):
                bus.shutdown()
        self._owned_buses.clear()
        if self._rings is not None:
            self._rings.close()
        self._refs_ring = self._link_ring = self._telemetry_ring = None
        self._send(("closed", self.can_trace_stats))
        self.finished.set()

    # --- the pipe -----------------------------------------------------------------------

    def _send(self, message: tuple[Any, ...]) -> None:
        """To the link (any thread); a link that is gone is noted, never raised."""
        if self._link_gone:
            return
        try:
            with self._send_lock:
                self._conn.send(message)
        except (OSError, EOFError):
            self._link_gone = True
        except Exception as exc:  # pickling: nothing was written, the pipe is intact
            LOG.exception("cannot send %s to the link", message[0])
            if message[0] == "result":
                self._send(("result", message[1], CommandResult.nack(
                    Status.INTERNAL, f"the result could not be sent: {exc!r}"[:512])))

    def _pipe_loop(self) -> None:
        # SCHED_FIFO below the cyclic thread (when permitted), as the worker: a thread of
        # this process preempted by other processes while it holds the interpreter lock
        # would hold up the cyclic loop (measured: a comm-break recovery 10 ms late, right
        # after this thread woke on the dead link's end of pipe at load 10)
        try_realtime_scheduling(_PIPE_FIFO_PRIORITY)
        conn = self._conn
        while not self._closing.is_set():
            try:
                if not conn.poll(0.2):
                    continue
                message = conn.recv()
            except (EOFError, OSError):
                break
            kind = message[0]
            if kind == "cmd":
                _, token, cmd, body, state, observer = message
                self._command(token, cmd, body, state, observer)
            elif kind == "bound":
                self._link_port, self._link_pid = int(message[1]), int(message[2])
            elif kind == "left":
                self._controller_left(bool(message[1]))
            elif kind == "call":
                _, token, name, args, kwargs = message
                self._call(token, name, args, kwargs)
            elif kind == "close":
                self.close()
                return
        if not self._closing.is_set():
            self._link_gone = True
            LOG.warning("the link process is gone: no more references; the realtime "
                        "process stops the robot and exits")

    def _call(self, token: int, name: str, args: Any, kwargs: Any) -> None:
        """A call on the embedded emulator's fault injector (tests)."""
        try:
            if self.emulator is None:
                raise RuntimeError("no embedded emulator")
            value: Any = getattr(self.emulator.faults, name)(*args, **kwargs)
        except Exception as exc:
            value = exc
        self._send(("called", token, value))

    def _controller_left(self, controller_remains: bool) -> None:
        with self._lock:
            self._disarm()
            self.rate.reset()
        if not controller_remains:
            self._queue(0, MessageType.DISCONNECT, self._idle_period_if_free)

    # --- commands (from the link) ------------------------------------------------------

    def _command(self, token: int, cmd: MessageType, body: Any, state: ServerState,
                 observer: bool) -> None:
        """A command for the robot: answered at once or queued for the worker."""
        try:
            result = self._handle(token, cmd, body, state, observer)
        except Exception as exc:  # a bug must not kill the pipe thread or hang the client
            LOG.exception("%s failed", cmd.name)
            result = CommandResult.nack(Status.INTERNAL, f"{cmd.name} failed: {exc!r}")
        if result is not None:
            self._send(("result", token, result))

    def _handle(self, token: int, cmd: MessageType, body: Any, state: ServerState,
                observer: bool) -> CommandResult | None:
        bridge = self.bridge
        assert bridge is not None

        def later(job: Callable[[], CommandResult]) -> None:
            self._queue(token, cmd, job, observer=observer)

        if isinstance(body, (Connect, Takeover, SetPeriod)):
            period = body.period_s
            later(lambda: self._set_period(period))
        elif cmd == MessageType.DISCONNECT:
            later(self._stop_for_disconnect)
        elif cmd == MessageType.GET_SLAVES_DESCRIPTION:
            later(self._describe)
        elif isinstance(body, StartMotors):
            refusal = bridge.check_start(body.motors) or self._rejoin_refusal(
                m.motor_id for m in body.motors)
            if refusal is not None:
                return refusal
            motors = body.motors
            later(lambda: self._start_motors(motors))
        elif isinstance(body, StopMotors):
            _, refusal = bridge.check_stop(body.motor_ids)
            if refusal is not None:
                return refusal
            ids = body.motor_ids
            later(lambda: bridge.stop_motors(ids))
        elif isinstance(body, (ReleaseBrakes, EngageBrakes)):
            release = isinstance(body, ReleaseBrakes)
            ids = body.motor_ids
            later(lambda: bridge.set_brakes(ids, release))
        elif isinstance(body, ResetFaults):
            later(lambda: self._reset_faults(body))
        elif isinstance(body, SetGains):
            gains = body.motors
            if bridge.gains_by_sdo:  # classical CAN: SDO writes wait for the bus (worker)
                later(lambda: bridge.set_gains(gains))
            else:
                return bridge.set_gains(gains)
        elif isinstance(body, SetLeds):
            return bridge.set_leds(body.node_ids, body.on)
        elif isinstance(body, SdoRead):
            items = body.items
            later(lambda: bridge.sdo_read(items))
        elif isinstance(body, SdoWrite):
            assignments = body.items
            later(lambda: bridge.sdo_write(assignments))
        elif isinstance(body, SdoInfo):
            node_id = body.node_id
            later(lambda: bridge.sdo_info(node_id))
        elif isinstance(body, InjectFault):
            return self._inject_fault(token, cmd, body, observer)
        else:
            return CommandResult.nack(Status.INTERNAL, f"{cmd.name} has no handler")
        return None

    def _reset_faults(self, body: ResetFaults) -> CommandResult:
        """RESET_FAULTS in the worker: the bridge's CiA 402 fault reset, logged."""
        bridge = self.bridge
        assert bridge is not None
        result = bridge.reset_faults(body.motor_ids)
        LOG.info("fault reset of %s: %s", ", ".join(map(str, body.motor_ids)) or "every drive",
                 "done" if result.status == Status.OK else result.reason)
        return result

    def _inject_fault(self, token: int, cmd: MessageType, body: InjectFault,
                      observer: bool) -> CommandResult | None:
        """INJECT_FAULT: the embedded emulator's fault injector, simulator only."""
        if not self.options.simulator or self.emulator is None:
            why = ("this server reports a real bus" if not self.options.simulator
                   else "the emulator runs in another process (marmctl sim): inject its "
                        "faults there")
            return CommandResult.nack(Status.NOT_ALLOWED, f"fault injection needs the "
                                      f"embedded simulator (marmctl server --sim): {why}")
        if body.fault is not FaultKind.ALL and body.node_id not in self.emulator.nodes:
            return CommandResult.nack(Status.UNKNOWN_MOTOR,
                                      f"no node {body.node_id} on the emulated bus")
        if body.fault is FaultKind.ALL and not body.clear:
            return CommandResult.nack(Status.BAD_REQUEST, "fault 'all' only with clear")
        faults = self.emulator.faults
        LOG.warning("fault injection: %s %s on node %d", "clear" if body.clear else "inject",
                    body.fault.name.lower(), body.node_id)

        def inject() -> CommandResult:
            try:
                apply_fault(faults, body)
            except (KeyError, ValueError) as exc:
                return CommandResult.nack(Status.OUT_OF_RANGE, str(exc).strip("'\""))
            return CommandResult.ok()

        self._queue(token, cmd, inject, observer=observer)
        return None

    def _queue(self, token: int, cmd: MessageType, job: Callable[[], CommandResult], *,
               observer: bool = False) -> None:
        """Queue a job for the worker (token 0: the core's own, no reply)."""
        with self._jobs_ready:
            self._jobs.append((token, cmd, job, observer))
            if not observer:
                self._jobs_running += 1
            self._jobs_ready.notify()

    def _worker_loop(self) -> None:
        try_realtime_scheduling(_WORKER_FIFO_PRIORITY)  # see _pipe_loop
        while not self._closing.is_set():
            with self._jobs_ready:
                while not self._jobs and not self._closing.is_set():
                    self._jobs_ready.wait(0.2)
                if self._closing.is_set():
                    return
                token, cmd, job, observer = self._jobs.popleft()
            try:
                result = job()
            except Exception as exc:  # a bug must not kill the worker or hang the client
                LOG.exception("%s failed", cmd.name)
                result = CommandResult.nack(Status.INTERNAL, f"{cmd.name} failed: {exc!r}")
            if not observer:
                self._job_done_at = time.monotonic()
            if token and cmd in _CONFIRMED_IN_TELEMETRY:
                self._await_published()
            if token:
                self._send(("result", token, result))
            if not observer:
                with self._jobs_ready:
                    self._jobs_running -= 1

    def _await_published(self) -> None:
        """Wait until the telemetry ring holds the latest process image's telemetry
        (the image a job just decided from), at most a few cycles."""
        cyclic = self.cyclic
        image = cyclic.image if cyclic is not None else None
        if cyclic is None or image is None:
            return
        timeout = _PUBLISH_WAIT_CYCLES * cyclic.period_s
        with self._published:
            self._published.wait_for(lambda: self._published_image >= image.cycle, timeout)

    # --- fieldbus helpers -------------------------------------------------------------

    def _write_cycle_period(self, period_s: float) -> None:
        """0x1006 (µs) of every present node that has it (errors are logged)."""
        master = self.master
        if master is None:
            return
        micros = round(period_s * 1e6)
        for n in self.present:
            if self.config.node(n).device_class is DeviceClass.GENERIC:
                continue  # a third-party device keeps its own cycle period
            entry = master.dictionaries[n].get(0x1006)
            if entry is None or not entry.writable:
                continue
            try:
                master.sdo_write(n, 0x1006, micros)
            except MarmError as exc:
                LOG.warning("node %d: cannot write the cycle period 0x1006: %s", n, exc)

    def _idle_period_if_free(self) -> CommandResult:
        """After the controller left: the idle period, unless a new controller came
        meanwhile (a TAKEOVER queues its own period before the old session's end does)."""
        link = self._read_link()
        if link is not None and int(link["controller"]):
            return CommandResult.ok()
        return self._set_period(self.options.idle_period_s)

    def _set_period(self, period_s: float) -> CommandResult:
        """Run the cyclic exchange at ``period_s`` (worker thread)."""
        cyclic = self.cyclic
        assert cyclic is not None
        self.ladder.period_s = period_s
        if abs(cyclic.period_s - period_s) > 1e-9:
            cyclic.stop()
            cyclic.period_s = period_s
            self._last_sync = None
            self._jitter_n = 0
            cyclic.start()
            self._write_cycle_period(period_s)
            LOG.info("cyclic period %.3f ms (%.0f Hz)", period_s * 1e3, 1.0 / period_s)
        return CommandResult.ok()

    def _start_motors(self, motors: Any) -> CommandResult:
        bridge = self.bridge
        assert bridge is not None
        result = bridge.start_motors(motors)
        if result.status == Status.OK:
            with self._lock:
                self._tripped = False
                self.rate.reset()
                self._disarm()
        return result

    def _disarm(self) -> None:
        """No motion: the comm-break ladder idle, any controlled stop abandoned."""
        self.ladder.disarm()
        self._stop_plan = None

    def _stop_for_disconnect(self) -> CommandResult:
        bridge = self.bridge
        cyclic = self.cyclic
        assert bridge is not None and cyclic is not None
        with self._lock:
            started = bridge.safe_stop()
            self._disarm()
        if not started:
            return CommandResult.ok()
        LOG.info("disconnect while motors run: motors %s stopped, brakes engaged",
                 ", ".join(map(str, started)))
        deadline = time.monotonic() + bridge.stop_timeout_s
        while time.monotonic() < deadline:
            try:
                image = cyclic.wait_image(cyclic.image.cycle if cyclic.image else 0, 0.2)
            except MarmError:
                continue
            if not bridge.operation_enabled(image):
                break
        return CommandResult.ok()

    # --- references (from the ring, cyclic thread) ---------------------------------------

    def _take_references(self) -> None:
        ring = self._refs_ring
        if ring is None:
            return
        for record in ring.read_new():
            count = int(record["count"])
            refs = SetMotorRefs(RefFlag(int(record["flags"])),
                                record["records"][:count].copy())
            problem = self._apply_references(refs, ServerState(int(record["state"])),
                                             float(record["arrival"]))
            if problem is not None:
                self._refs_refused += 1
                self._send(("rejected", problem))

    def _apply_references(self, refs: SetMotorRefs, state: ServerState,
                          now: float) -> str | None:
        """Validate and store references; feed the safety monitors (``state``: the
        session's when they arrived, ``now``: their arrival time)."""
        bridge = self.bridge
        assert bridge is not None
        ladder = self.ladder
        if ladder.stopping:
            return ("references refused: the comm-break controlled stop is in progress "
                    "(the motion is over; start the motors again when it has ended)")
        if self._stopped_since_sent(state):
            return ("references refused: a safety stop stopped the motors (start them "
                    "again)")
        problem = bridge.apply_references(refs)
        if problem is not None:
            return problem
        recorder = self.flight_recorder
        if recorder is not None:
            recorder.on_references(refs, now)
        rate = self.rate
        # the first reference this core accepts in a motion arms the watchdog; not the
        # session's MOTORS_STARTED: a refused first reference moved the session on already
        if not ladder.armed:
            rate.reset()
            ladder.arm(now)
        self._refs_accepted += 1
        gap = ladder.on_reference(now)
        if gap is not None and now - self._last_gap_log >= 1.0:
            self._last_gap_log = now
            LOG.warning("comm gap of %.1f ms absorbed by the hold (held %.1f ms of %d "
                        "periods; %d gaps absorbed so far)", gap.gap_s * 1e3,
                        gap.held_s * 1e3, self.policy.hold_periods, ladder.gaps_absorbed)
        trip = rate.on_reference(now)
        if trip is not None:
            rate.reset()  # one trip per window
            self._trips.append(("rate", trip, now))
        if refs.flags != RefFlag.MULTI_REF:
            ladder.disarm()
            rate.reset()
        if self._debug:
            mean = rate.mean_period_s
            LOG.debug("mean refs freq mean %s", "-" if mean is None else f"{mean:.9f}")
        return None

    def _stopped_since_sent(self, state: ServerState) -> bool:
        """A recovery this core sent has not reached the session yet, and the
        references arrived before it did: the motors they drive are stopped."""
        return state in _MOTORS_ON and self._trips_sent > int(self._link["trips_acked"])

    # --- the link record --------------------------------------------------------------

    def _read_link(self) -> npt.NDArray[np.void] | None:
        ring = self._link_ring
        if ring is None:
            return None
        return ring.latest()

    def _update_state(self) -> None:
        """The session state as the link last published it; MOTORS_STOPPED while a
        recovery of this core has not reached the session yet."""
        ring = self._link_ring
        if ring is None or ring.latest(self._link) is None:
            return
        link = self._link
        state = ServerState(int(link["state"]))
        if state in _MOTORS_ON and self._trips_sent > int(link["trips_acked"]):
            state = ServerState.MOTORS_STOPPED
        if state not in _MOTORS_ON and self._state in _MOTORS_ON:
            self._disarm()
        self._state = state
        sid = int(link["session_id"])
        if sid != self._session_id:
            self._session_id = sid
            if sid:
                self._tripped = False  # a new controller

    # --- fieldbus events (master threads: queue them for the cyclic thread) ------------

    def _on_heartbeat(self, event: HeartbeatEvent) -> None:
        self._trips.append(("heartbeat", event, time.monotonic()))

    def _on_emcy(self, event: EmcyEvent) -> None:
        self._trips.append(("emcy", event, time.monotonic()))

    # --- the cyclic hook --------------------------------------------------------------

    def _on_cycle(self, image: ProcessImage, outputs: OutputImage) -> None:
        now = time.monotonic()
        self._cycle += 1
        last, self._last_sync = self._last_sync, image.sync_time
        if last is not None:
            self._jitter[self._jitter_n % _JITTER_HISTORY] = image.sync_time - last
            self._jitter_n += 1
        self._update_state()
        self._take_references()
        if self._trips:
            self._handle_trips(now)
        state = self._state
        motors_on = state in _MOTORS_ON
        bridge = self.bridge
        assert bridge is not None
        if motors_on:
            deadline = self.ladder.deadline()
            if deadline is not None and now >= deadline:
                self._check_comm_break(now, image)
            plan = self._stop_plan
            if plan is not None:
                bridge.controlled_stop_step(plan, now)
            if bridge.awaiting_first_refs:
                bridge.track_measured(image)
            faulted = bridge.faulted(image, bridge.started)
            if faulted:
                self._drive_fault(faulted, image, now)
            else:
                disabled = bridge.left_operation_enabled(image)
                if disabled:
                    self._drive_disabled(disabled, image, now)
        link = self._link
        if int(link["controller"]) and not self._jobs_running and \
                int(link["session_id"]) != self._lost_session:
            limit = self._silence_limit_s(motors_on)
            heard = max(float(link["last_rx"]), self._job_done_at)
            if limit > 0 and now - heard > limit:
                self._client_silent(now, motors_on, now - heard)
        if self._link_gone:
            self._without_link(now, image)
        self._publish(image, now)

    def _publish(self, image: ProcessImage, now: float) -> None:
        """This cycle's telemetry and figures into the telemetry ring, then the tick."""
        telemetry, ring = self._telemetry, self._telemetry_ring
        if telemetry is None or ring is None:
            return
        bodies = telemetry.build(image, self._cycle)
        recorder = self.flight_recorder
        if recorder is not None:
            recorder.on_telemetry(bodies, now)
        if self._link_gone:
            return
        rec = ring.slot()
        rec["cycle"] = self._cycle
        rec["time"] = now
        motors, ft6, imu, power = bodies
        arrays = (motors.records, ft6.records, imu.records, power.records)
        cached = self._telemetry_copies
        if cached is None or cached[0] is not rec or any(
                array is not copy[1] for array, copy in zip(arrays, cached[1], strict=True)):
            # the encoder fills the same arrays every cycle and the slot is the ring's
            # scratch record: the byte views are made once (a view costs more than the
            # copy)
            copies = []
            for field, array in zip(_TELEMETRY_FIELDS, arrays, strict=True):
                if array.dtype != rec[field].dtype:
                    raise TypeError(f"telemetry {field}: records of {array.dtype}, the "
                                    f"ring holds {rec[field].dtype}")
                copies.append(("n_" + field, array, as_bytes(array), as_bytes(rec[field])))
            cached = self._telemetry_copies = (rec, copies)
        for count, records, source, slot in cached[1]:
            n = len(records)
            rec[count] = n
            if n:
                slot[:n] = source
        self._fill_figures(rec["figures"], now)
        ring.commit()
        with self._published:
            self._published_image = image.cycle
            self._published.notify_all()
        with contextlib.suppress(OSError):
            self._tick.send(b"t")

    def _fill_figures(self, fig: npt.NDArray[np.void], now: float) -> None:
        if now >= self._next_figures:
            self._next_figures = now + _FIGURES_PERIOD_S
            self._jitter_p99 = self.cycle_jitter_s()
        cyclic = self.cyclic
        mean = self.rate.mean_period_s
        fig["cycle"] = self._cycle
        fig["uptime_s"] = max(0.0, now - self._t0)
        fig["ref_period_mean_s"] = mean if mean is not None else 0.0
        fig["ref_window"] = self.rate.window
        fig["refs_accepted"] = self._refs_accepted
        fig["refs_refused"] = self._refs_refused
        fig["rate_violations"] = self._rate_violations
        fig["comm_breaks"] = self._comm_breaks
        fig["overruns"] = cyclic.stats.missed_cycles if cyclic is not None else 0
        fig["cycle_jitter_p99_s"] = self._jitter_p99
        fig["comm_gaps_absorbed"] = self.ladder.gaps_absorbed
        fig["refs_jump_refused"] = self.bridge.refs_jump_refused if self.bridge else 0
        fig["period_s"] = cyclic.period_s if cyclic is not None else 0.0
        fig["ladder_armed"] = self.ladder.armed

    def cycle_jitter_s(self) -> float:
        """p99 of |cycle period − period| over the recent cycles (s)."""
        n = min(self._jitter_n, _JITTER_HISTORY)
        cyclic = self.cyclic
        if n < 2 or cyclic is None:
            return 0.0
        dev = np.abs(self._jitter[:n] - cyclic.period_s)
        k = min(n - 1, math.ceil(0.99 * (n - 1)))
        return float(np.partition(dev, k)[k])

    def _without_link(self, now: float, image: ProcessImage) -> None:
        """The link is gone: a robot that moves is left to the comm-break ladder (its
        references have stopped); one that does not is stopped now; once every brake
        reads ENGAGED (the cycles go on until then, 2 s at most), this core closes (from
        another thread: not the cyclic one it joins)."""
        if self.ladder.armed and self._state == ServerState.MOTORS_CONTROLLED:
            return
        if self._state in _MOTORS_ON:  # started, not moving: nothing will come
            self._recover(SafetyCause.COMM_BREAK, "the link process is gone while motors "
                          "were started", {}, now)
            return
        if not self._link_stopped_at:
            self._link_stopped_at = now
        bridge = self.bridge
        assert bridge is not None
        engaged = all(bridge.brake_status(image, n) == BrakeStatus.ENGAGED
                      for n in bridge.drive_ids)
        if not engaged and now - self._link_stopped_at < 2.0:
            return
        if self.options.exit_without_link and not self._closing.is_set() and \
                not getattr(self, "_closer", None):
            self._closer = threading.Thread(target=self.close, name="marm-rt-close",
                                            daemon=True)
            self._closer.start()

    # --- safety -----------------------------------------------------------------------

    def _handle_trips(self, now: float) -> None:
        trips = self._trips
        while trips:
            kind, event, _at = trips.popleft()
            if kind == "rate":
                self._rate_trip(event, now)
            elif kind == "heartbeat":
                self._heartbeat_event(event, now)
            elif kind == "emcy":
                self._emcy_event(event, now)

    def _rate_trip(self, trip: RateTrip, now: float) -> None:
        if self._state != ServerState.MOTORS_CONTROLLED:
            return
        self._rate_violations += 1
        self._recover(SafetyCause.RATE_DEGRADED, trip.describe(), {
            "ref_period_mean_s": trip.mean_period_s,
            "ref_period_fitted_s": trip.fitted_period_s, "window": float(trip.window),
            "min_period_s": trip.min_period_s, "max_period_s": trip.max_period_s,
        }, now)

    def _check_comm_break(self, now: float, image: ProcessImage) -> None:
        ladder = self.ladder
        deadline = ladder.deadline()
        acts = ladder.next_stage() in (LadderStage.CONTROLLED_STOP, LadderStage.BRAKES)
        link = self._link
        if acts and deadline is not None and not self._link_gone and \
                now < deadline + ladder.threshold_s:
            # the link's receive thread holds datagrams it has not handled yet (for less
            # than a period): it is late, not the client; one more cycle
            if int(link["rx_busy"]) and now - float(link["rx_busy_since"]) < ladder.period_s:
                return
            # a datagram waits in the link's socket (the kernel's queue of its port) and
            # the link, alive (its pipe is open) but starved, has not emptied it since the
            # deadline passed: wait for it, at most one more threshold (once it has, the
            # silence is the client's: a flood's junk must not defer the reaction)
            if float(link["rx_drained_at"]) < deadline and _udp_queued(self._link_port) \
                    and not _dying(self._link_pid):
                return
        with self._lock:
            if self._state != ServerState.MOTORS_CONTROLLED:
                self._disarm()
                return
            for entered in ladder.poll(now):
                self._ladder_stage(entered.stage, entered.silence_s, image, now)

    def _ladder_stage(self, stage: LadderStage, silence_s: float, image: ProcessImage,
                      now: float) -> None:
        """Act on a stage of the comm-break ladder (cyclic thread, lock held)."""
        bridge = self.bridge
        assert bridge is not None
        policy = self.policy
        if stage is LadderStage.HOLD:
            LOG.warning("comm break: no reference for %.1f ms: holding the last reference "
                        "for up to %d periods (%.1f ms)", silence_s * 1e3,
                        policy.hold_periods, policy.hold_periods * self.ladder.period_s * 1e3)
        elif stage is LadderStage.CONTROLLED_STOP:
            self._stop_plan = bridge.begin_controlled_stop(image, now,
                                                           policy.controlled_stop_s)
            bridge.controlled_stop_step(self._stop_plan, now)
            LOG.warning("comm break: no reference for %.1f ms: controlled stop of %.1f ms "
                        "at the measured positions (%d drives)", silence_s * 1e3,
                        policy.controlled_stop_s * 1e3, len(self._stop_plan.motors))
        elif stage is LadderStage.BRAKES:
            trip = self.ladder.trip()
            assert trip is not None
            self._stop_plan = None
            self._comm_breaks += 1
            figures = {"silence_s": trip.silence_s, "period_s": trip.period_s,
                       "threshold_s": trip.threshold_s,
                       "hold_periods": float(trip.hold_periods),
                       "controlled_stop_s": trip.controlled_stop_s,
                       **trip.timings.figures()}
            detail = trip.describe()
            if self._link_gone:
                detail += " (the link process is gone)"
            self._recover(SafetyCause.COMM_BREAK, detail, figures, now)

    def _heartbeat_event(self, event: HeartbeatEvent, now: float) -> None:
        if self._rejoin_after_reboot(event, now):
            return
        if isinstance(event, NodeRecovered):
            self._lost.discard(event.node_id)
            LOG.warning("node %d is back (NMT %s)", event.node_id,
                        event.state.name if event.state else "?")
            return
        if isinstance(event, NodeLost):
            if event.node_id in self._lost or event.node_id not in self.present:
                return
            self._lost.add(event.node_id)
            detail = (f"node {event.node_id} lost: no heartbeat for "
                      f"{(event.detected_at - event.last_seen) * 1e3:.0f} ms (period "
                      f"{event.period * 1e3:.0f} ms)")
            figures = {"silence_s": event.detected_at - event.last_seen,
                       "heartbeat_period_s": event.period}
        elif isinstance(event, BootUp):
            if event.node_id not in self.present:
                return
            detail = f"node {event.node_id} rebooted (boot-up message)"
            figures = {}
        elif isinstance(event, NodeStateChanged):
            if event.node_id not in self.present or event.new is NmtState.OPERATIONAL \
                    or event.old is None:
                return
            detail = (f"node {event.node_id} left OPERATIONAL (NMT "
                      f"{event.new.name if event.new else '?'})")
            figures = {}
        else:
            return
        self._recover(SafetyCause.NODE_LOST, detail, figures, now, node_id=event.node_id)

    # --- nodes that rebooted under the server: re-join them --------------------------------

    def _rejoin_after_reboot(self, event: HeartbeatEvent, now: float) -> bool:
        """A boot-up, or a node back (or dropping) in PRE_OPERATIONAL or INITIALISING, means
        it rebooted and lost its configuration (the boot-up itself is missed when the bus
        comes back after the node, e.g. a simulator restarted under the server): queue
        :meth:`_rejoin_nodes`. True when the event is the server's own doing (a node it is
        configuring passes through PRE_OPERATIONAL): nothing else to report; otherwise
        the event goes on to the safety checks as before."""
        node = event.node_id
        at = event.detected_at if isinstance(event, NodeLost) else event.at
        if node not in self.present or at < self._configured_at:
            return False  # the start-up's own boot-ups and NMT changes
        if isinstance(event, NodeStateChanged) and event.old is None:
            return False
        record = self._rejoin.get(node)
        pending = record is not None and record.stage == "re-joining"
        if isinstance(event, BootUp):
            why = "boot-up message"
        elif isinstance(event, (NodeRecovered, NodeStateChanged)):
            state = event.state if isinstance(event, NodeRecovered) else event.new
            if state not in (NmtState.PRE_OPERATIONAL, NmtState.INITIALISING):
                return False
            if pending:
                assert record is not None
                return record.configuring  # the re-join's own ENTER_PRE_OPERATIONAL
            why = f"back in {state.name}" if isinstance(event, NodeRecovered) else \
                f"dropped to {state.name}"
        else:
            return False
        with self._lock:
            if pending:
                assert record is not None
                record.again = True  # booted again meanwhile: one more pass
            else:
                self._rejoin[node] = _Rejoin(why, now)
                LOG.warning("node %d rebooted (%s): it lost its configuration; re-joining "
                            "it (PDO mapping, 0x1006, heartbeat, NMT start)", node, why)
            if not self._rejoin_queued:
                self._rejoin_queued = True
                self._queue(0, MessageType.GET_SLAVES_DESCRIPTION, self._rejoin_nodes)
        return False

    def _rejoin_nodes(self) -> CommandResult:
        """Configure the rebooted nodes again as at start-up (worker thread): PRE-
        OPERATIONAL, the PDO mappings the cyclic exchange decodes, 0x1006 at the current
        period, the heartbeat producer 0x1017, the master's heartbeat consumer 0x1016,
        NMT START."""
        master, cyclic = self.master, self.cyclic
        assert master is not None and cyclic is not None
        with self._lock:
            self._rejoin_queued = False
            nodes = sorted(n for n, r in self._rejoin.items() if r.stage == "re-joining")
            for n in nodes:
                self._rejoin[n].again = False
                self._rejoin[n].configuring = True
        if not nodes:
            return CommandResult.ok()
        failed: dict[int, str] = {}
        codecs = [c for n in nodes for c in (cyclic.tpdo_codecs.get(n),
                                             cyclic.rpdo_codecs.get(n)) if c is not None]
        try:
            # ENTER_PRE_OPERATIONAL first, node by node: the others keep running
            master.configure_pdos(codecs, broadcast=False)
        except MarmError as exc:
            failed = dict.fromkeys(nodes, f"PDO mapping: {exc}")
        period_us = round(cyclic.period_s * 1e6)
        heartbeat_ms = self.config.bus.heartbeat_period_ms
        for n in nodes:
            if n in failed:
                continue
            od = master.dictionaries[n]
            try:
                for index, value in ((0x1006, period_us), (0x1017, heartbeat_ms)):
                    entry = od.get(index)
                    if entry is not None and entry.writable and (index != 0x1017 or value):
                        master.sdo_write(n, index, value)
            except MarmError as exc:
                failed[n] = f"0x1006/0x1017: {exc}"
                continue
            try:  # a reboot forgot the master's heartbeat consumer too
                master.configure_heartbeat_consumers([n])
            except MarmError as exc:
                failed[n] = f"0x1016: {exc}"
        started = [n for n in nodes if n not in failed]
        if started:
            try:
                master.nmt_all(NmtCommand.START, timeout_s=1.0, node_ids=started,
                               broadcast=False)
            except MarmError as exc:
                failed.update(dict.fromkeys(started, f"NMT start: {exc}"))
        with self._lock:
            for n in nodes:
                record = self._rejoin[n]
                record.configuring = False
                if record.again:  # booted again meanwhile: its pass is queued
                    continue
                if n in failed:
                    record.stage, record.problem = "re-join failed", failed[n]
                else:
                    record.stage = "re-joined"
        done = [n for n in nodes if n not in failed]
        if done:
            LOG.warning("node(s) %s re-joined after a reboot: PDO mapping, 0x1006 %d us, "
                        "heartbeat %d ms, NMT OPERATIONAL", ", ".join(map(str, done)),
                        period_us, heartbeat_ms)
        for n, why in sorted(failed.items()):
            LOG.warning("node %d: re-join after a reboot failed: %s (retried at its next "
                        "boot-up or state change, or when START_MOTORS names it)", n, why)
        return CommandResult.ok()

    def _rejoin_refusal(self, ids: Iterable[int]) -> CommandResult | None:
        """START_MOTORS of a node that is re-joining (or failed to: then it is tried
        again): say which, and why."""
        now = time.monotonic()
        with self._lock:
            waiting = {n: r for n in ids if (r := self._rejoin.get(n)) is not None
                       and r.stage != "re-joined"}
            if not waiting:
                return None
            text = "; ".join(f"node {n} {r.note(now)}" for n, r in sorted(waiting.items()))
            failed = [r for r in waiting.values() if r.stage == "re-join failed"]
            for record in failed:  # the START asks for it: one more pass
                record.stage, record.problem = "re-joining", ""
            if failed and not self._rejoin_queued:
                self._rejoin_queued = True
                self._queue(0, MessageType.GET_SLAVES_DESCRIPTION, self._rejoin_nodes)
        return CommandResult.nack(Status.IN_PROGRESS, (
            f"{text}: its configuration is being restored"
            + (" (trying again now)" if failed else "")
            + "; try again in a moment (see `marmctl slaves`)")[:512])

    def _describe(self) -> CommandResult:
        """GET_SLAVES_DESCRIPTION with each re-joined node's note (``SlaveInfo.rejoin``)."""
        bridge = self.bridge
        assert bridge is not None
        result = bridge.describe()
        data = result.data
        if not self._rejoin or not isinstance(data, SlavesDescription):
            return result
        now = time.monotonic()
        with self._lock:
            notes = {n: r.note(now) for n, r in self._rejoin.items()}
        slaves = tuple(dataclasses.replace(s, rejoin=notes[s.node_id])
                       if s.node_id in notes else s for s in data.slaves)
        return CommandResult.ok(dataclasses.replace(data, slaves=slaves))

    def _emcy_event(self, event: EmcyEvent, now: float) -> None:
        if event.is_reset:
            LOG.info("node %d: EMCY error reset", event.node_id)
            return
        bridge = self.bridge
        is_drive = bridge is not None and event.node_id in bridge.drive_ids
        self._recover(SafetyCause.EMCY, str(event), {
            "emcy_code": float(event.code), "error_register": float(event.register),
        }, now, node_id=event.node_id, emcy_code=event.code, stop=is_drive)

    def _drive_fault(self, faulted: list[int], image: ProcessImage, now: float) -> None:
        bridge = self.bridge
        master = self.master
        assert bridge is not None and master is not None
        node = faulted[0]
        active = master.emcy.active(node)
        detail = "drive(s) in FAULT: " + ", ".join(str(n) for n in faulted)
        if active is not None:
            detail += f" ({active})"
        self._recover(SafetyCause.EMCY, detail[:512], {"drives_faulted": float(len(faulted))},
                      now, node_id=node, emcy_code=active.code if active else 0)

    def _drive_disabled(self, disabled: list[int], image: ProcessImage, now: float) -> None:
        bridge = self.bridge
        assert bridge is not None
        detail = "drive(s) left operation enabled by themselves: " + "; ".join(
            f"{bridge.describe_drive(image, n)}, statusword 0x{bridge.statusword(image, n):04X}"
            for n in disabled)
        self._recover(SafetyCause.DRIVE_DISABLED, detail[:512],
                      {"drives_disabled": float(len(disabled))}, now, node_id=disabled[0])

    def _recover(self, cause: SafetyCause, detail: str, figures: dict[str, float],
                 now: float, *, node_id: int = 0, emcy_code: int = 0,
                 stop: bool = True) -> None:
        """The recovery (motors on and ``stop``) or a report, as a SAFETY_EVENT to the
        link. Under ``safety.scope: arm`` a node's fault stops its arm only
        (:meth:`_arm_in_scope`), the whole robot once no arm is left running."""
        bridge = self.bridge
        assert bridge is not None
        arm = self._arm_in_scope(cause, node_id)
        with self._lock:
            action = SafetyAction.NONE
            stopped: list[int] = []
            recovery = False
            state = self._state
            if stop and state in _MOTORS_ON:
                if arm:
                    stopped = self._stop_arm(arm, cause, detail)
                    if stopped:
                        action = SafetyAction.ARM_STOPPED
                if not arm or not bridge.started:  # robot-wide, or no arm left running
                    stopped = sorted({*stopped, *bridge.safe_stop()})
                    self._disarm()
                    self.rate.reset()
                    action = SafetyAction.RECOVERY
                    self._tripped = True
                    recovery = True
                    state = SERVER_TABLE.get((state, ServerEvent.SAFETY_STOP), state)
                    self._state = state
                figures = {**figures, "motors_stopped": float(len(stopped))}
            kept = dict(itertools.islice(figures.items(), 16))

            def event_for(dump: Path | None) -> SafetyEvent:
                text = detail if dump is None else with_flight_recorder_file(detail, dump)
                return SafetyEvent(cause, action, state, node_id, emcy_code, text[:512],
                                   kept, arm=arm, motor_ids=tuple(stopped))

            event, dump = self._flight_dump(cause, event_for, now)
            self._safety_log.append(event)
            if recovery:
                self._trips_sent += 1
            self._send(("safety", event, recovery))
        where = "" if dump is None else f" (flight recorder: {dump})"
        if action == SafetyAction.RECOVERY:
            LOG.warning("SAFETY %s: %s -> recovery: brakes engaged, drives idle, "
                        "MOTORS_STOPPED%s", cause.name, detail, where)
        elif action == SafetyAction.ARM_STOPPED:
            LOG.warning("SAFETY %s: %s -> arm %d stopped: motors %s brakes engaged, drives "
                        "idle; motors %s run on%s", cause.name, detail, arm,
                        ", ".join(map(str, stopped)), ", ".join(map(str, bridge.started)),
                        where)
        else:
            LOG.warning("SAFETY %s: %s%s", cause.name, detail, where)

    def _flight_dump(self, cause: SafetyCause, event_for: Callable[[Path | None], SafetyEvent],
                     now: float) -> tuple[SafetyEvent, Path | None]:
        """The SAFETY_EVENT of a trip, naming the flight-recorder file queued for it."""
        recorder = self.flight_recorder
        if recorder is None:
            return event_for(None), None
        path, event = recorder.dump(cause.name, event_for, now)
        return event, path

    def _arm_in_scope(self, cause: SafetyCause, node_id: int) -> int:
        """The arm a safety event stops under ``safety.scope: arm`` (a node lost, an
        EMCY, a drive fault or a drive that disabled itself, of a node of that arm; one
        arm per event), 0: the whole robot (``scope: robot``, a base node, rate and
        comm-break trips)."""
        if self.config.safety.scope is not SafetyScope.ARM or not node_id or \
                cause not in (SafetyCause.NODE_LOST, SafetyCause.EMCY,
                              SafetyCause.DRIVE_DISABLED):
            return 0
        return self.config.arm_stopped_by(node_id)

    def _stop_arm(self, arm: int, cause: SafetyCause, detail: str) -> list[int]:
        """Brakes engaged and drives idle on one arm (next RPDOs); the other arms keep
        their references (lock held). :return: the arm's motors that were started."""
        bridge = self.bridge
        assert bridge is not None
        why = f"the safety stop of arm {arm} ({cause.name}: {detail})"
        return bridge.safe_stop_drives(self.config.arm_drive_ids(arm), why[:200])

    def _silence_limit_s(self, motors_on: bool) -> float:
        """How long the controller may stay silent (0: no limit): ``client_silence_s``
        while motors run, ``client_silence_after_trip_s`` once a safety stop stopped its
        motors, else ``idle_timeout_s``."""
        options = self.options
        if motors_on:
            return options.client_silence_s
        idle = options.idle_timeout_s
        after = options.client_silence_after_trip_s
        if self._tripped and after > 0:
            return min(idle, after) if idle > 0 else after
        return idle

    def _client_silent(self, now: float, motors_on: bool, silence: float) -> None:
        with self._lock:
            if motors_on:
                self._recover(SafetyCause.COMM_BREAK,
                              f"client silent for {silence:.2f} s while motors run "
                              f"(limit {self.options.client_silence_s:.2f} s)",
                              {"silence_s": silence,
                               "limit_s": self.options.client_silence_s}, now)
            reason = f"client silent for {silence:.1f} s" + (
                " after a safety stop" if self._tripped and not motors_on else "")
            LOG.warning("client lost: %s", reason)
            sid = int(self._link["session_id"])
            self._lost_session = sid
            self._send(("lost", reason, sid))


def _udp_queued(port: int) -> bool:
    """Bytes wait in the receive queue of the IPv4 UDP socket bound to ``port``
    (``/proc/net/udp``; read only when a comm-break stage is due)."""
    if not port:
        return False
    suffix = f":{port:04X}"
    try:
        with open("/proc/net/udp") as table:
            for line in table:
                fields = line.split()
                if len(fields) > 4 and fields[1].endswith(suffix):
                    return int(fields[4].split(":")[1], 16) > 0
    except (OSError, ValueError, IndexError):
        pass
    return False


def _dying(pid: int) -> bool:
    """The process is gone, a zombie, or has a SIGKILL pending (it is being killed: its
    socket and pipe outlive the signal by the time its exit takes, milliseconds under
    load); 0: this process (never)."""
    if not pid or pid == os.getpid():
        return False
    try:
        with open(f"/proc/{pid}/status") as status:
            for line in status:
                key, _, value = line.partition(":")
                if key == "State" and value.split()[0] in ("Z", "X"):
                    return True
                if key in ("ShdPnd", "SigPnd") and int(value, 16) & (1 << (9 - 1)):
                    return True
    except (OSError, ValueError, IndexError):
        return True
    return False


def realtime_main(spec: tuple[str, Any, Any], options: RealtimeOptions,
                  endpoints: Endpoints) -> None:
    """The realtime process (``multiprocessing`` ``spawn`` target): run the core until
    the link closes it or is gone. ``spec``: the configuration file and its bus and
    safety sections as the link has them. Ctrl-C and SIGTERM are the link's to handle
    (it asks for the safe stop): they are ignored here."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    name_os_thread("marm-realtime")  # the process's name in ps and top
    from marmctl.config import load_robot_config

    path, bus, safety = spec
    config = dataclasses.replace(load_robot_config(Path(path)), bus=bus, safety=safety)
    if options.log_level is not None:
        from marmctl.server.log_format import configure_server_logging

        configure_server_logging(options.log_level, process="realtime")
    if options.switch_interval_s is not None:
        import sys

        sys.setswitchinterval(options.switch_interval_s)
    core = RealtimeCore(config, None, dataclasses.replace(options, exit_without_link=True),
                        endpoints)
    try:
        core.start()
    except BaseException as exc:
        with contextlib.suppress(Exception):
            endpoints.conn.send(("failed", f"{type(exc).__name__}: {exc}"))
        LOG.debug("realtime start-up failed:\n%s", traceback.format_exc())
        with contextlib.suppress(Exception):
            core.close()
        raise SystemExit(1) from None
    import gc

    gc.freeze()
    core.finished.wait()
    endpoints.close()
