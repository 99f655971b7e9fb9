"""The MARM UDP server: one socket, the protocol session, the cyclic loop and safety.

Theory of operation
-------------------
:class:`MarmServer` wires the sans-IO :class:`~marmctl.protocol.session.ServerSession` to
the world. Three threads of its own plus the master's:

* **receive** — waits in ``select`` on the UDP socket (4 MB receive buffer), then drains
  it in rounds of up to 256 datagrams (``MSG_DONTWAIT``). Each datagram first passes the
  gate (:mod:`marmctl.server.gate`: a wrong tag length, or the controller's session id
  from another address, is dropped and counted from the raw bytes, before any decode or
  HMAC); the round handles the controller's and the observers' datagrams as they are read,
  strangers' after them, within 1 ms per round (the rest wait, a bounded backlog), so a
  flood never puts the controller's references behind junk. Each goes to
  ``session.receive`` under the session lock with its *arrival time*: the
  kernel's receive timestamp (``SO_TIMESTAMPNS``) mapped to the monotonic clock, so the
  reference-rate monitor measures the link, not this process's scheduling. The replies
  are sent at once. References are validated and stored for the next RPDOs here
  (:meth:`MarmServer.handle_references` → :meth:`RobotBridge.apply_references`).
* **command worker** — one thread, commands in order: everything that waits for the
  robot (start/stop motors, brakes, SDO, describe, period changes) runs here, then
  completes the session (``session.complete``) under the lock. The receive thread and
  the cyclic loop go on meanwhile.
* **cyclic** — the master's realtime :class:`~marmctl.master.cyclic.CyclicExchange`
  (SYNC → TPDOs → hook → RPDOs, absolute deadlines, SCHED_FIFO tried) at the client's
  period. The hook (:meth:`MarmServer._on_cycle`) runs the safety checks, then streams
  the telemetry (four messages built from the process image as numpy records; every
  cycle once the controller described the slaves, else every ``IDLE_TELEMETRY_PERIOD_S``
  to the observers alone) and, every ``status_period_s``, the server status (the
  heartbeat) with the figures.

Safety (paper section 3). Every accepted reference feeds a
:class:`~marmctl.server.safety.ReferenceRateMonitor` (rolling mean over the window) and a
:class:`~marmctl.server.safety.CommBreakLadder` (the comm-break watchdog and its staged
recovery: hold the last reference for N periods, a controlled stop at the measured
positions, then the recovery; the default is the paper's, recovery at the threshold),
both re-armed by the first reference of a motion and reset by LAST_REF. A reference that
arrives during the hold absorbs the gap (counted, nothing trips); during the controlled
stop references are refused. The recovery runs, in the cyclic thread, on a rate
trip, a comm break, a lost node (heartbeat), a node leaving OPERATIONAL, an EMCY of a
drive or a drive reporting FAULT while motors are started or controlled: brakes engaged,
control mode idle and disable operation in the output image (so the very next RPDOs carry
them), ``SAFETY_STOP`` fired (state MOTORS_STOPPED), a SAFETY_EVENT with the cause and the
figures, a log line. Nothing resumes by itself: motors must be started again. Under
``safety.scope: arm`` a node lost, an EMCY or a drive fault of one arm's node stops that
arm only (:meth:`MarmServer._stop_arm`, SAFETY_EVENT ARM_STOPPED naming the arm and its
motors; the state and the other arms' references stay), the whole robot once no arm
runs; the base nodes, rate and comm-break trips always stop the robot. A client
that stays silent longer than ``client_silence_s`` while motors run (no command of its
own in progress) gets the same recovery and loses its session; an idle client (motors
off) loses it after ``idle_timeout_s`` (``client_silence_after_trip_s`` once a safety stop
stopped its motors). A DISCONNECT while motors run stops them first. A node that reboots
under the server (boot-up, or back in PRE-OPERATIONAL) is configured again by the worker
(:meth:`MarmServer._rejoin_nodes`); START_MOTORS naming it waits for that.

``sim=True`` embeds the emulated MARM (:class:`slave_emulators.bench.Bench`, lockstep:
its physics advances by 0x1006 per SYNC, so SYNCs at the wall-clock period make it real
time) on a private in-process ``marmlocal`` channel: one process is a whole robot.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import itertools
import logging
import math
import os
import select
import socket
import struct
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator, Sequence
from importlib import metadata
from pathlib import Path
from types import TracebackType
from typing import Any

import can
import numpy as np

from marmctl.config import BusConfig, DeviceClass, RobotConfig, SafetyConfig, SafetyScope
from marmctl.errors import MarmError, ServerError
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
from marmctl.protocol.codec import Authenticator
from marmctl.protocol.messages import (
    DEFAULT_PORT,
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
    StatusFigures,
    StopMotors,
    Takeover,
)
from marmctl.protocol.session import (
    ClientConnected,
    ClientDisconnected,
    CommandRequest,
    CommandResult,
    ControlTakenOver,
    Datagram,
    Event,
    ObserverConnected,
    ObserverDisconnected,
    QuitRequested,
    Rejected,
    ServerSession,
    StateChanged,
    StreamBody,
    TakeoverRefused,
)
from marmctl.protocol.states import ServerEvent, ServerState
from marmctl.recording.can_trace import CanTraceRecorder, CanTraceStats, check_trace_path
from marmctl.server.flight_recorder import (
    FlightRecorder,
    default_flight_recorder_dir,
    with_flight_recorder_file,
)
from marmctl.server.gate import DatagramGate, RxBatch
from marmctl.server.robot import RobotBridge, StopPlan
from marmctl.server.safety import (
    CommBreakLadder,
    CommBreakPolicy,
    LadderStage,
    RateTrip,
    ReferenceRateMonitor,
)
from marmctl.server.telemetry import TelemetryEncoder

__all__ = ["MarmServer", "bus_config_from_spec", "server_version"]

LOG = logging.getLogger("marmctl.server")

_MOTORS_ON = frozenset({ServerState.MOTORS_STARTED, ServerState.MOTORS_CONTROLLED})
#: the telemetry period for observers while no controller has described the slaves
IDLE_TELEMETRY_PERIOD_S = 0.02
_TELEMETRY_STATES = frozenset({ServerState.SLAVES_DESCRIBED, ServerState.MOTORS_STARTED,
                               ServerState.MOTORS_CONTROLLED, ServerState.MOTORS_STOPPED})
#: Linux SO_TIMESTAMPNS / SCM_TIMESTAMPNS (Python's socket module lacks the constant)
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TIMESPEC = struct.Struct("@qq")
_ANC_SIZE = socket.CMSG_SPACE(_TIMESPEC.size)
_RECV_TIMEOUT_S = 0.05
#: datagrams taken from the socket per receive round at most
_RX_BATCH = 256
_RCVBUF_BYTES = 4 << 20
#: how often the receive thread re-reads the wall-clock/monotonic offset (NTP slews it)
_CLOCK_OFFSET_REFRESH_S = 0.5
_RX_FIFO_PRIORITY = 40
_SIM_FIFO_PRIORITY = 30
#: cycle-period deviations kept for the jitter figure (16 s at 500 Hz)
_JITTER_HISTORY = 8192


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


def _clock_offset() -> float:
    """``time.time() - time.monotonic()``, read so that a preemption between the two
    clock reads cannot bias it (the kernel's receive timestamps are wall-clock time; a
    biased offset would date a reference earlier than it arrived and make a comm break
    out of a silence that was shorter): the wall clock is read between two monotonic
    reads, and again when they are more than 50 µs apart."""
    best, spread = 0.0, math.inf
    for _ in range(5):
        m1 = time.monotonic()
        w = time.time()
        m2 = time.monotonic()
        if m2 - m1 < spread:
            best, spread = w - (m1 + m2) / 2, m2 - m1
            if spread < 50e-6:
                break
    return best


def _peer(peer: Any) -> str:
    try:
        return f"{peer[0]}:{peer[1]}"
    except (TypeError, IndexError):
        return str(peer)


def server_version() -> str:
    """``marmctl-server 0.1.0``."""
    try:
        return f"marmctl-server {metadata.version('marmctl')}"
    except metadata.PackageNotFoundError:  # pragma: no cover - running from a checkout
        return "marmctl-server"


#: python-can interfaces that only ever carry emulated nodes
_SIMULATED_INTERFACES = frozenset({"virtual", "marmlocal", "marmsim"})


def _is_simulated_bus(sim: bool, bus: can.BusABC | None, config: RobotConfig) -> bool:
    """The server's bus is the simulator: the embedded one, or an emulator-only interface
    (a given bus: by its python-can class)."""
    if sim:
        return True
    if bus is not None:
        kind = type(bus).__module__
        return kind.startswith(("can.interfaces.virtual", "slave_emulators."))
    return config.bus.interface in _SIMULATED_INTERFACES


def apply_fault(faults: Any, body: InjectFault) -> None:
    """Carry out an INJECT_FAULT on an emulator's ``FaultInjector``.

    :raises KeyError: no such node on the bench.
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


def bus_config_from_spec(spec: str, base: BusConfig) -> BusConfig:
    """The bus of a ``--bus`` option: ``virtual[:CHANNEL]``, ``marmsim:HOST:PORT``,
    ``socketcan:can0``, any ``INTERFACE[:CHANNEL]`` python-can knows. CAN FD, SYNC id and
    heartbeat come from ``base`` (the robot configuration).

    :raises ServerError: an empty spec, or marmsim without HOST:PORT.
    """
    text = spec.strip()
    if not text:
        raise ServerError("--bus: empty bus specification")
    interface, _, channel = text.partition(":")
    if not interface:
        raise ServerError(f"--bus {spec!r}: missing the interface (virtual, marmsim, "
                          "socketcan, pcan, ...)")
    if interface == "marmsim" and channel.count(":") != 1:
        raise ServerError(f"--bus {spec!r}: marmsim needs HOST:PORT "
                          "(e.g. marmsim:127.0.0.1:29536)")
    return dataclasses.replace(base, interface=interface, channel=channel or base.channel)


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


class MarmServer:
    """The MARM server: UDP protocol, command worker, cyclic loop and safety.

    :param config: the robot configuration.
    :param bus: the fieldbus (python-can); ``None`` opens ``config.bus`` (or, with
        ``sim``, a private marmlocal channel shared with the embedded emulator).
    :param bind: UDP address to bind (default loopback only).
    :param port: UDP port (0: any free port; see :attr:`address`).
    :param rolling_window: samples of the reference-rate rolling mean (>= 2); None: the
        robot configuration's ``safety.rolling_window``.
    :param comm_break_threshold_s: a comm break is a silence longer than the period plus
        this (None: ``safety.comm_break_threshold_ms``).
    :param comm_break_hold_periods: after the detection, hold the last reference up to
        this many periods; references resuming absorb the gap (None: the configuration's;
        0: no hold, the paper).
    :param comm_break_controlled_stop_s: then bring the drives to rest at their measured
        position over this long before the brakes (None: the configuration's; 0: none).
    :param first_ref_max_jump_rad: the first position reference of a motor after
        START_MOTORS may be at most this far from its measured position (None: the
        configuration's; 0: no check).
    :param allow_quit: accept QUIT_SERVER.
    :param allow_takeover: grant TAKEOVER (another client replacing the controller while
        the motors are not started); otherwise NACK NOT_ALLOWED.
    :param sim: embed the emulated MARM (lockstep) on a private in-process (marmlocal) bus.
    :param status_period_s: SERVER_STATUS period (the heartbeat).
    :param client_silence_s: while motors run, a controller that sends nothing for this
        long (and has no command in progress) is lost: recovery, then CLIENT_LOST
        (0 disables).
    :param idle_timeout_s: with motors off, a silent controller loses its session after
        this long (0 disables).
    :param client_silence_after_trip_s: after a safety stop stopped the motors, a
        controller silent for this long loses its session (None: the configuration's
        ``safety.client_silence_after_trip_ms``): a killed client must not lock the robot
        out for ``idle_timeout_s``.
    :param brake_timeout_s: how long a brake command waits for the brake status.
    :param idle_period_s: the cyclic period while no client is connected (the loop keeps
        running — drives expect their SYNC — but slower: an idle ``--sim`` server then
        costs a fraction of the CPU); a client's CONNECT sets its own period.
    :param authenticator: signs/verifies datagrams (default none).
    :param switch_interval_s: if given, ``sys.setswitchinterval`` for the server's
        lifetime (a short one lets the cyclic thread take the GIL sooner; the CLI uses
        0.5 ms).
    :param can_trace: write every frame the master sends and receives (from discovery
        on) to this python-can log (``.blf``, ``.asc`` or ``.log``), formatted in a
        writer process so that the cyclic loop never waits for the disk.
    :param report_real_bus: tell clients the bus is a real robot even when it is the
        simulator (CONNECT ``simulator`` false; INJECT_FAULT refused): for testing what
        clients do against a real robot.
    :param flight_recorder_s: seconds of references, telemetry and bus frames kept in
        memory and written to an MCAP file on every safety trip (None: the
        configuration's ``safety.flight_recorder_s``; 0: no flight recorder).
    :param flight_recorder_dir: where the dumps go (None: the configuration's
        ``safety.flight_recorder_dir``, else the server's state directory).
    :raises ValueError: a bad parameter (e.g. a CAN trace that is not .blf/.asc/.log).
    """

    def __init__(self, config: RobotConfig, bus: can.BusABC | None = None, *,
                 bind: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 rolling_window: int | None = None,
                 comm_break_threshold_s: float | None = None,
                 comm_break_hold_periods: int | None = None,
                 comm_break_controlled_stop_s: float | None = None,
                 first_ref_max_jump_rad: float | None = None,
                 allow_quit: bool = False, allow_takeover: bool = True, sim: bool = False,
                 status_period_s: float = 0.1,
                 client_silence_s: float = 1.0, idle_timeout_s: float = 30.0,
                 client_silence_after_trip_s: float | None = None,
                 brake_timeout_s: float = 1.0, idle_period_s: float = 0.010,
                 authenticator: Authenticator | None = None,
                 switch_interval_s: float | None = None,
                 can_trace: Path | str | None = None,
                 report_real_bus: bool = False,
                 flight_recorder_s: float | None = None,
                 flight_recorder_dir: Path | str | None = None) -> None:
        if can_trace is not None:
            check_trace_path(Path(can_trace))
        if status_period_s <= 0 or not math.isfinite(status_period_s):
            raise ValueError("status_period_s must be > 0")
        safety: SafetyConfig = config.safety
        if rolling_window is None:
            rolling_window = safety.rolling_window
        if comm_break_threshold_s is None:
            comm_break_threshold_s = safety.comm_break_threshold_ms / 1e3
        if comm_break_hold_periods is None:
            comm_break_hold_periods = safety.comm_break_hold_periods
        if comm_break_controlled_stop_s is None:
            comm_break_controlled_stop_s = safety.comm_break_controlled_stop_ms / 1e3
        if first_ref_max_jump_rad is None:
            first_ref_max_jump_rad = safety.first_ref_max_jump_rad
        if comm_break_threshold_s <= 0:
            raise ValueError("comm_break_threshold_s must be > 0")
        if not (math.isfinite(first_ref_max_jump_rad) and first_ref_max_jump_rad >= 0):
            raise ValueError("first_ref_max_jump_rad must be >= 0")
        self.policy = CommBreakPolicy(comm_break_threshold_s, comm_break_hold_periods,
                                      comm_break_controlled_stop_s)
        self.first_ref_max_jump_rad = first_ref_max_jump_rad
        self.flight_recorder_s = (safety.flight_recorder_s if flight_recorder_s is None
                                  else flight_recorder_s)
        if not (math.isfinite(self.flight_recorder_s) and self.flight_recorder_s >= 0):
            raise ValueError("flight_recorder_s must be >= 0")
        self.flight_recorder_dir = Path(
            flight_recorder_dir if flight_recorder_dir is not None
            else safety.flight_recorder_dir or default_flight_recorder_dir())
        #: the flight recorder while the server runs (None: off, or not started)
        self.flight_recorder: FlightRecorder | None = None
        self.config = config
        self.bind = bind
        self.port = port
        self.sim = sim
        self.status_period_s = status_period_s
        self.client_silence_s = client_silence_s
        self.idle_timeout_s = idle_timeout_s
        if client_silence_after_trip_s is None:
            client_silence_after_trip_s = safety.client_silence_after_trip_ms / 1e3
        self.client_silence_after_trip_s = client_silence_after_trip_s
        #: a safety stop stopped this controller's motors (and it has not started them
        #: again): its silence limit is ``client_silence_after_trip_s``
        self._tripped = False
        self.brake_timeout_s = brake_timeout_s
        self.idle_period_s = idle_period_s
        self.switch_interval_s = switch_interval_s
        self.can_trace_path = None if can_trace is None else Path(can_trace)
        #: the CAN trace recorder while the server runs (``can_trace``)
        self.can_trace: CanTraceRecorder | None = None
        #: its figures once the server is closed
        self.can_trace_stats: CanTraceStats | None = None
        self.rate = ReferenceRateMonitor(rolling_window)
        #: the comm-break watchdog and its recovery ladder
        self.ladder = CommBreakLadder(idle_period_s, self.policy)
        self._stop_plan: StopPlan | None = None
        self.session = ServerSession(self, server_version=server_version(),
                                     allow_quit=allow_quit, status_period_s=status_period_s,
                                     authenticator=authenticator, pending_timeout_s=20.0,
                                     allow_takeover=allow_takeover)
        #: the bus is the simulator (what CONNECT tells clients; fault injection needs it)
        self.simulator = not report_real_bus and _is_simulated_bus(sim, bus, config)
        self.session.simulator = self.simulator
        self._given_bus = bus
        self._owned_buses: list[can.BusABC] = []
        self.bench: Any = None  #: the embedded emulator (``sim``), else None
        #: the ``marmlocal`` channel of the embedded emulator (``sim``): another
        #: ``can.Bus(interface="marmlocal", channel=...)`` in this process joins its bus
        self.sim_channel: str | None = None
        self.master: Master | None = None
        self.cyclic: CyclicExchange | None = None
        self.bridge: RobotBridge | None = None
        self.present: tuple[int, ...] = ()
        self._telemetry: TelemetryEncoder | None = None
        self._sock: socket.socket | None = None
        self._lock = threading.RLock()
        self._jobs: collections.deque[tuple[int, MessageType, Callable[[], CommandResult]]] \
            = collections.deque()
        self._jobs_ready = threading.Condition()
        self._jobs_running = 0  #: the controller's (and the server's own) queued jobs
        #: tokens of observers' queued reads: they neither pause nor reset the
        #: controller's silence clock
        self._observer_jobs: set[int] = set()
        self._threads: list[threading.Thread] = []
        self._closing = threading.Event()
        self._quit = threading.Event()
        self._started = False
        self._trips: collections.deque[tuple[str, Any, float]] = collections.deque()
        self._last_rx = 0.0
        self._t0 = time.monotonic()
        self._cycle = 0
        self._next_status = 0.0
        self._next_idle_telemetry = 0.0
        self._last_sync: float | None = None
        self._jitter = np.zeros(_JITTER_HISTORY)
        self._jitter_n = 0
        self._refs_accepted = 0
        self._rate_violations = 0
        self._comm_breaks = 0
        self._last_gap_log = -math.inf
        self._lost: set[int] = set()
        self._rx_busy = False
        #: when the receive thread last found the socket empty (monotonic)
        self._rx_drained_at = 0.0
        self._clock_offset, self._clock_offset_at = _clock_offset(), time.monotonic()
        tag_len = getattr(authenticator, "tag_len", None)
        self._gate = DatagramGate(tag_len if isinstance(tag_len, int) else None,
                                  self.session.stats)
        self._rx_batch = RxBatch()
        self._old_switch: float | None = None
        self._info = LOG.isEnabledFor(logging.INFO)
        self._debug = LOG.isEnabledFor(logging.DEBUG)
        self._last_mean_log = 0.0
        self._safety_log: list[SafetyEvent] = []
        #: nodes that rebooted under the server and what it did about it (rejoin)
        self._rejoin: dict[int, _Rejoin] = {}
        self._rejoin_queued = False
        self._configured_at = math.inf  #: when start-up had configured the nodes

    # --- life cycle -------------------------------------------------------------------

    @property
    def address(self) -> tuple[str, int]:
        """The bound UDP address (host, port).

        :raises ServerError: not started.
        """
        if self._sock is None:
            raise ServerError("the server is not started")
        host, port = self._sock.getsockname()[:2]
        return str(host), int(port)

    @property
    def safety_events(self) -> list[SafetyEvent]:
        """Every safety event of this server, oldest first (also when not streamed)."""
        return list(self._safety_log)

    def start(self) -> MarmServer:
        """Open the bus (or the embedded emulator), discover the nodes, set up and start
        the cyclic loop, bind the socket and start the threads.

        :raises ServerError: the socket cannot be bound or the fieldbus fails to start.
        :raises MarmError: the master failed (bus, EDS, SDO) during start-up.
        """
        if self._started:
            return self
        self._started = True
        self._info = LOG.isEnabledFor(logging.INFO)
        self._debug = LOG.isEnabledFor(logging.DEBUG)
        try:
            self._start_fieldbus()
            self._start_network()
        except BaseException:
            self.close()
            raise
        if self.switch_interval_s is not None:
            self._old_switch = sys.getswitchinterval()
            sys.setswitchinterval(self.switch_interval_s)
        return self

    def _start_fieldbus(self) -> None:
        config = self.config
        bus = self._given_bus
        if self.sim:
            from slave_emulators.bench import Bench  # --sim only: embed the emulator

            self.sim_channel = f"marmctl-sim-{uuid.uuid4().hex[:12]}"
            # marmlocal: python-can virtual's semantics at a lower cost per frame
            bench_bus = can.Bus(interface="marmlocal", channel=self.sim_channel,
                                fd=config.bus.fd)
            self._owned_buses.append(bench_bus)
            self.bench = Bench(config.source_path, bench_bus, mode="lockstep")
            # The emulator's threads inherit SCHED_FIFO (below the receive and cyclic
            # threads) when permitted: starved by other processes, a lockstep emulator
            # falls behind the SYNCs for good (its queue only grows) and the robot looks
            # lost; it must keep up with the master like a real bus does.
            with _inherited_fifo(_SIM_FIFO_PRIORITY):
                self.bench.start()
            if bus is None:
                bus = can.Bus(interface="marmlocal", channel=self.sim_channel,
                              fd=config.bus.fd)
                self._owned_buses.append(bus)
        if bus is None:
            bus = open_bus(config.bus)
            self._owned_buses.append(bus)
        # the embedded lockstep emulator shares this process: under load it answers later
        master = Master(config, bus, sdo_timeout_s=1.0 if self.sim else 0.5)
        self.master = master
        if self.can_trace_path is not None:
            self.can_trace = CanTraceRecorder(self.can_trace_path)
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
                        "" if self.sim else "; did you mean --sim?")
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
                                period_s=self.idle_period_s,
                                sync_cob_id=config.bus.sync_cob_id)
        cyclic.install()
        self.cyclic = cyclic
        self._write_cycle_period(self.idle_period_s)
        bridge = RobotBridge(master, cyclic, config, self.present,
                             brake_timeout_s=self.brake_timeout_s,
                             first_ref_max_jump_rad=self.first_ref_max_jump_rad)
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
        if self.flight_recorder_s <= 0:
            return
        config = self.config
        self.flight_recorder = recorder = FlightRecorder(
            self.flight_recorder_s, self.flight_recorder_dir,
            motors=len(config.drive_ids), ft6=len(config.nodes_of(DeviceClass.FT6)),
            imu=len(config.nodes_of(DeviceClass.IMU)),
            power=len(config.nodes_of(DeviceClass.POWER_BOARD)), nodes=len(config.nodes),
            metadata={"server_version": server_version(), "robot": config.name,
                      "simulator": str(self.simulator).lower()},
            moving=lambda: self.session.state == ServerState.MOTORS_CONTROLLED)
        recorder.attach(master.network)

    def _start_network(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            # room for a flood's bursts while the receive thread sorts a batch (the
            # kernel caps it at net.core.rmem_max)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF_BYTES)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
            sock.bind((self.bind, self.port))
        except OSError as exc:
            sock.close()
            raise ServerError(f"cannot bind udp://{self.bind}:{self.port}: "
                              f"{exc.strerror or exc}") from exc
        # non-blocking: the receive thread waits in select and drains with MSG_DONTWAIT
        # (a timeout socket would turn each EAGAIN into a wait of its timeout)
        sock.setblocking(False)
        self._sock = sock
        for target, name in ((self._rx_loop, "marm-server-rx"),
                             (self._worker_loop, "marm-server-worker")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        LOG.info("listening on udp://%s:%d", *self.address)

    def serve_forever(self, stop: threading.Event | None = None) -> None:
        """Block until a QUIT_SERVER was accepted or ``stop`` is set (then return; the
        caller closes)."""
        while not self._quit.is_set() and not (stop is not None and stop.is_set()):
            self._quit.wait(0.1)

    @property
    def quit_requested(self) -> bool:
        """A QUIT_SERVER was accepted."""
        return self._quit.is_set()

    def close(self) -> None:
        """Safe stop (if motors run), stop the threads, release the socket, the master,
        the emulator and the buses this server opened. Idempotent."""
        if self._closing.is_set():
            return
        self._closing.set()
        bridge, cyclic = self.bridge, self.cyclic
        if bridge is not None and cyclic is not None and cyclic.running:
            started = bridge.safe_stop()
            if started:
                LOG.warning("server stopping: motors %s stopped, brakes engaged",
                            ", ".join(map(str, started)))
            # let the safe outputs go out on a few RPDOs
            image = cyclic.image
            with contextlib.suppress(MarmError):
                if image is not None:
                    cyclic.wait_image(image.cycle + 3, 0.5)
        with self._jobs_ready:
            self._jobs_ready.notify_all()
        for thread in self._threads:
            thread.join(2.0)
        self._threads.clear()
        if cyclic is not None:
            cyclic.stop()
            cyclic.uninstall()
        if self.flight_recorder is not None:
            self.flight_recorder.close()  # a dump still queued is written first
        if self._sock is not None:
            self._sock.close()
        if self.master is not None:
            self.master.close()
        if self.can_trace is not None:
            self.can_trace_stats = stats = self.can_trace.close()
            self.can_trace = None
            LOG.info("CAN trace %s: %d frames written (%d received, %d sent, %d dropped)",
                     self.can_trace_path, stats.written, stats.received, stats.sent,
                     stats.dropped)
        if self.bench is not None:
            self.bench.stop()
        for bus in self._owned_buses:
            with contextlib.suppress(Exception):
                bus.shutdown()
        self._owned_buses.clear()
        if self._old_switch is not None:
            sys.setswitchinterval(self._old_switch)
            self._old_switch = None

    def __enter__(self) -> MarmServer:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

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
        if self.session.controller is not None:
            return CommandResult.ok()
        return self._set_period(self.idle_period_s)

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

    # --- sending, events ----------------------------------------------------------------

    def _dispatch(self, out: Iterable[Datagram | Event], now: float) -> None:
        """Send the datagrams, handle the events (call with the lock held)."""
        sock = self._sock
        for item in out:
            if isinstance(item, Datagram):
                if sock is None:
                    continue
                peer: Any = item.peer
                try:
                    sock.sendto(item.data, peer)
                except OSError as exc:
                    if self._debug:
                        LOG.debug("send to %s failed: %s", item.peer, exc)
            else:
                self._on_event(item, now)

    def _on_event(self, event: Event, now: float) -> None:
        if isinstance(event, StateChanged):
            LOG.info("state %s -> %s (%s)", event.old.name, event.new.name, event.event.name)
            if event.new not in _MOTORS_ON:
                self._disarm()
        elif isinstance(event, ClientConnected):
            self._last_rx = now
            self._tripped = False
            LOG.info("client %r connected from %s (session %d)", event.client_name,
                     _peer(event.peer), event.session_id)
        elif isinstance(event, ClientDisconnected):
            self._disarm()
            self.rate.reset()
            LOG.info("client %s disconnected: %s", _peer(event.peer), event.reason)
            self._queue(0, MessageType.DISCONNECT, self._idle_period_if_free)
        elif isinstance(event, (ObserverConnected, ObserverDisconnected)):
            # observers never drive the robot: no watchdog, period or safe-stop logic
            LOG.info("observer %s %s", _peer(event.peer),
                     f"{event.client_name!r} connected" if isinstance(
                         event, ObserverConnected) else f"left: {event.reason}")
        elif isinstance(event, ControlTakenOver):
            LOG.warning("TAKEOVER: %r from %s takes control from %r at %s (session %d "
                        "ended) in state %s", event.client_name, _peer(event.peer),
                        event.previous_name, _peer(event.previous_peer),
                        event.previous_session_id, event.state.name)
        elif isinstance(event, TakeoverRefused):
            LOG.warning("TAKEOVER by %r from %s refused (%s): %s", event.client_name,
                        _peer(event.peer), event.status.name, event.reason)
        elif isinstance(event, QuitRequested):
            LOG.info("quit requested by %s", _peer(event.peer))
            self._quit.set()
        elif isinstance(event, Rejected) and self._debug:
            LOG.debug("rejected from %s: %s %s", event.peer, event.category.value,
                      event.detail)

    # --- receive thread ---------------------------------------------------------------

    def _rx_loop(self) -> None:
        # below the cyclic thread (50): a receive thread preempted by other processes
        # while it holds the GIL would stall the cyclic loop and delay the references
        try_realtime_scheduling(_RX_FIFO_PRIORITY)
        sock = self._sock
        assert sock is not None
        session = self.session
        gate, batch = self._gate, self._rx_batch
        monotonic = time.monotonic
        wait = select.select
        dontwait = socket.MSG_DONTWAIT
        while not self._closing.is_set():
            # Wait without taking a datagram (unless strangers' datagrams are waiting),
            # then flag BEFORE taking them: once recvmsg has returned, a datagram is no
            # longer visible to the cyclic thread's look into the socket, and this thread
            # may still be waiting for the GIL; the flag covers that (_check_comm_break).
            try:
                if not batch.strangers and not wait([sock], [], [], _RECV_TIMEOUT_S)[0]:
                    self._rx_drained_at = monotonic()
                    self._poll_session(monotonic())
                    continue
            except (OSError, ValueError):
                if self._closing.is_set():
                    return
                time.sleep(0.01)
                continue
            self._rx_busy = True  # arrived, not yet handled
            controller, sid = session.controller, session.session_id
            known = {controller, *session.observers} if controller is not None else \
                set(session.observers)
            # drain the socket (bounded): the known peers' datagrams are handled as they
            # come (a reply goes out before the next read), everybody else's wait for
            # the end of the round, so the controller's never wait behind junk
            for _ in range(_RX_BATCH):
                try:
                    data, ancillary, _flags, peer = sock.recvmsg(65536, _ANC_SIZE, dontwait)
                except BlockingIOError:
                    self._rx_drained_at = monotonic()
                    break
                except (OSError, ValueError):
                    break
                if gate.admit(data, peer, controller, sid):
                    batch.add(data, peer, self._arrival(ancillary), known)
                    for data, peer, arrival in batch.known:
                        self._handle_datagram(data, peer, arrival)
                    batch.known.clear()
            self._rx_busy = False
            end = monotonic() + batch.stranger_budget_s
            strangers = batch.strangers
            while strangers:
                data, peer, arrival = strangers.popleft()
                self._handle_datagram(data, peer, arrival)
                if monotonic() >= end:
                    break
            self._poll_session(monotonic())

    def _arrival(self, ancillary: list[tuple[int, int, bytes]]) -> float:
        """The kernel's receive timestamp on the monotonic clock (now without one)."""
        now = time.monotonic()
        for level, kind, cdata in ancillary:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and \
                    len(cdata) >= _TIMESPEC.size:
                if now - self._clock_offset_at > _CLOCK_OFFSET_REFRESH_S:
                    self._clock_offset, self._clock_offset_at = _clock_offset(), now
                sec, nsec = _TIMESPEC.unpack(cdata[:_TIMESPEC.size])
                return min(now, sec + nsec * 1e-9 - self._clock_offset)
        return now

    def _handle_datagram(self, data: bytes, peer: Any, arrival: float) -> None:
        if self._info:
            self._log_request(data)
        session = self.session
        now = time.monotonic()
        with self._lock:
            if peer == session.controller:
                self._last_rx = now
            self._dispatch(session.receive(data, peer, arrival), now)

    def _poll_session(self, now: float) -> None:
        deadline = self.session.next_deadline()
        if deadline is not None and now >= deadline:
            with self._lock:
                self._dispatch(self.session.poll(now), now)

    def _log_request(self, data: bytes) -> None:
        # envelope: fixarray(7), version, msg_type (a positive fixint for requests)
        if len(data) > 2 and data[0] == 0x97 and data[2] < 0x40:
            try:
                name = MessageType(data[2]).name
            except ValueError:
                return
            if data[2] == MessageType.SET_MOTOR_REFS:
                if self._debug:
                    LOG.debug("REPL REQ : %s", name)
            else:
                LOG.info("REPL REQ : %s", name)

    # --- command handler (called by the session under the lock) -------------------------

    def handle_command(self, request: CommandRequest) -> CommandResult | None:
        """The robot side of a command (see :class:`~marmctl.protocol.session.
        CommandHandler`): immediate answers here, waiting ones go to the worker."""
        bridge = self.bridge
        assert bridge is not None
        body = request.body
        cmd = request.cmd
        if isinstance(body, (Connect, Takeover)):
            return self._later(request, lambda: self._set_period(body.period_s))
        if isinstance(body, SetPeriod):
            return self._later(request, lambda: self._set_period(body.period_s))
        if cmd == MessageType.DISCONNECT:
            if request.state in _MOTORS_ON:
                return self._later(request, self._stop_for_disconnect)
            return CommandResult.ok()
        if cmd == MessageType.QUIT_SERVER:
            return CommandResult.ok()
        if cmd == MessageType.GET_SLAVES_DESCRIPTION:
            return self._later(request, self._describe)
        if isinstance(body, StartMotors):
            refusal = bridge.check_start(body.motors) or self._rejoin_refusal(
                m.motor_id for m in body.motors)
            if refusal is not None:
                return refusal
            motors = body.motors
            return self._later(request, lambda: self._start_motors(motors))
        if isinstance(body, StopMotors):
            _, refusal = bridge.check_stop(body.motor_ids)
            if refusal is not None:
                return refusal
            ids = body.motor_ids
            return self._later(request, lambda: bridge.stop_motors(ids))
        if isinstance(body, (ReleaseBrakes, EngageBrakes)):
            release = isinstance(body, ReleaseBrakes)
            ids = body.motor_ids
            return self._later(request, lambda: bridge.set_brakes(ids, release))
        if isinstance(body, ResetFaults):
            return self._later(request, lambda: self._reset_faults(body))
        if isinstance(body, SetGains):
            gains = body.motors
            if bridge.gains_by_sdo:  # classical CAN: SDO writes wait for the bus (worker)
                return self._later(request, lambda: bridge.set_gains(gains))
            return bridge.set_gains(gains)
        if isinstance(body, SetLeds):
            return bridge.set_leds(body.node_ids, body.on)
        if isinstance(body, SdoRead):
            items = body.items
            return self._later(request, lambda: bridge.sdo_read(items))
        if isinstance(body, SdoWrite):
            assignments = body.items
            return self._later(request, lambda: bridge.sdo_write(assignments))
        if isinstance(body, SdoInfo):
            node_id = body.node_id
            return self._later(request, lambda: bridge.sdo_info(node_id))
        if isinstance(body, InjectFault):
            return self._inject_fault(request, body)
        return CommandResult.nack(Status.INTERNAL, f"{cmd.name} has no handler")

    def _reset_faults(self, body: ResetFaults) -> CommandResult:
        """RESET_FAULTS in the worker: the bridge's CiA 402 fault reset, logged."""
        bridge = self.bridge
        assert bridge is not None
        result = bridge.reset_faults(body.motor_ids)
        LOG.info("fault reset of %s: %s", ", ".join(map(str, body.motor_ids)) or "every drive",
                 "done" if result.status == Status.OK else result.reason)
        return result
    def _inject_fault(self, request: CommandRequest, body: InjectFault) -> CommandResult | None:
        """INJECT_FAULT: the embedded emulator's fault injector, simulator only."""
        if not self.simulator or self.bench is None:
            why = ("this server reports a real bus" if not self.simulator
                   else "the emulator runs in another process (marmctl sim): inject its "
                        "faults there")
            return CommandResult.nack(Status.NOT_ALLOWED, f"fault injection needs the "
                                      f"embedded simulator (marmctl server --sim): {why}")
        if body.fault is not FaultKind.ALL and body.node_id not in self.bench.nodes:
            return CommandResult.nack(Status.UNKNOWN_MOTOR,
                                      f"no node {body.node_id} on the emulated bus")
        if body.fault is FaultKind.ALL and not body.clear:
            return CommandResult.nack(Status.BAD_REQUEST, "fault 'all' only with clear")
        faults = self.bench.faults
        LOG.warning("fault injection: %s %s on node %d", "clear" if body.clear else "inject",
                    body.fault.name.lower(), body.node_id)

        def inject() -> CommandResult:
            try:
                apply_fault(faults, body)
            except (KeyError, ValueError) as exc:
                return CommandResult.nack(Status.OUT_OF_RANGE, str(exc).strip("'\""))
            return CommandResult.ok()

        return self._later(request, inject)

    def _later(self, request: CommandRequest,
               job: Callable[[], CommandResult]) -> CommandResult | None:
        """Queue a waiting command for the worker (None: the session answers later)."""
        self._queue(request.token, request.cmd, job, observer=request.observer)
        return None

    def _queue(self, token: int, cmd: MessageType, job: Callable[[], CommandResult], *,
               observer: bool = False) -> None:
        """Queue a job for the worker (token 0: the server's own, no reply)."""
        with self._jobs_ready:
            self._jobs.append((token, cmd, job))
            if observer:
                self._observer_jobs.add(token)
            else:
                self._jobs_running += 1
            self._jobs_ready.notify()

    def _start_motors(self, motors: Any) -> CommandResult:
        bridge = self.bridge
        assert bridge is not None
        result = bridge.start_motors(motors)
        if result.status == Status.OK:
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
        started = bridge.safe_stop()
        self._disarm()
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

    def _worker_loop(self) -> None:
        while not self._closing.is_set():
            with self._jobs_ready:
                while not self._jobs and not self._closing.is_set():
                    self._jobs_ready.wait(0.2)
                if self._closing.is_set():
                    return
                token, cmd, job = self._jobs.popleft()
            try:
                result = job()
            except Exception as exc:  # a bug must not kill the worker or hang the client
                LOG.exception("%s failed", cmd.name)
                result = CommandResult.nack(Status.INTERNAL, f"{cmd.name} failed: {exc!r}")
            now = time.monotonic()
            with self._lock:
                observer = token in self._observer_jobs
                if observer:
                    self._observer_jobs.discard(token)
                else:
                    self._last_rx = max(self._last_rx, now)
                self._dispatch(self.session.complete(token, result, now), now)
                if not observer:
                    self._jobs_running -= 1
            if self._info and token:
                LOG.info("send request reply %s %s%s", cmd.name, result.status.name,
                         f": {result.reason}" if result.reason else "")

    # --- references (called by the session under the lock) -------------------------------

    def handle_references(self, refs: SetMotorRefs, peer: Any, now: float) -> str | None:
        """Validate and store references; feed the safety monitors (see
        :class:`~marmctl.protocol.session.CommandHandler`)."""
        bridge = self.bridge
        assert bridge is not None
        ladder = self.ladder
        if ladder.stopping:
            return ("references refused: the comm-break controlled stop is in progress "
                    "(the motion is over; start the motors again when it has ended)")
        problem = bridge.apply_references(refs)
        if problem is not None:
            return problem
        recorder = self.flight_recorder
        if recorder is not None:
            recorder.on_references(refs, now)
        rate = self.rate
        if self.session.state == ServerState.MOTORS_STARTED:  # first reference of a motion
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
        if self._trips:
            self._handle_trips(now)
        session = self.session
        state = session.state
        motors_on = state in _MOTORS_ON
        if motors_on:
            deadline = self.ladder.deadline()
            if deadline is not None and now >= deadline:
                self._check_comm_break(now, image)
            bridge = self.bridge
            assert bridge is not None
            plan = self._stop_plan
            if plan is not None:
                bridge.controlled_stop_step(plan, now)
            if bridge.awaiting_first_refs:
                bridge.track_measured(image)
            faulted = bridge.faulted(image, bridge.started)
            if faulted:
                self._drive_fault(faulted, image, now)
        controller = session.controller
        if controller is not None and not self._jobs_running:
            limit = self._silence_limit_s(motors_on)
            if limit > 0 and now - self._last_rx > limit:
                self._client_silent(now, motors_on)
        recorder = self.flight_recorder
        bodies = None
        if recorder is not None:
            telemetry = self._telemetry
            assert telemetry is not None
            bodies = telemetry.build(image, self._cycle)
            recorder.on_telemetry(bodies, now)
        if controller is not None and state in _TELEMETRY_STATES:
            self._stream_telemetry(image, now, bodies)
        elif now >= self._next_idle_telemetry and session.observers:
            # nobody described the slaves: observers still see the robot, at a lower rate
            self._next_idle_telemetry = max(self._next_idle_telemetry
                                            + IDLE_TELEMETRY_PERIOD_S, now - 0.5 *
                                            IDLE_TELEMETRY_PERIOD_S)
            self._stream_telemetry(image, now, bodies)
        if now >= self._next_status:
            self._next_status = max(self._next_status + self.status_period_s, now)
            self._send_status(now)

    def _stream_telemetry(self, image: ProcessImage, now: float,
                          bodies: Sequence[StreamBody] | None = None) -> None:
        """The four telemetry messages of this cycle (``bodies``: already built) to
        whoever the session streams to."""
        if bodies is None:
            telemetry = self._telemetry
            assert telemetry is not None
            bodies = telemetry.build(image, self._cycle)
        session = self.session
        with self._lock:
            for body in bodies:
                self._dispatch(session.stream(body, now), now)

    def _send_status(self, now: float) -> None:
        figures = self.figures(now)
        with self._lock:
            self._dispatch(self.session.send_status(now, figures), now)
        if self._info and figures.ref_period_mean_s and self.ladder.armed:
            LOG.info("mean refs freq mean %.9f", figures.ref_period_mean_s)
        if self._debug and self._jitter_n:
            i = (self._jitter_n - 1) % _JITTER_HISTORY
            LOG.debug("periodicActivity tdiff %.9f", self._jitter[i])

    def cycle_jitter_s(self) -> float:
        """p99 of |cycle period − period| over the recent cycles (s)."""
        n = min(self._jitter_n, _JITTER_HISTORY)
        cyclic = self.cyclic
        if n < 2 or cyclic is None:
            return 0.0
        dev = np.abs(self._jitter[:n] - cyclic.period_s)
        k = min(n - 1, math.ceil(0.99 * (n - 1)))
        return float(np.partition(dev, k)[k])

    def figures(self, now: float | None = None) -> StatusFigures:
        """The core's part of the server status."""
        now = time.monotonic() if now is None else now
        cyclic = self.cyclic
        mean = self.rate.mean_period_s
        rejected = self.session.refs_rejected
        return StatusFigures(
            cycle=self._cycle, uptime_s=max(0.0, now - self._t0),
            ref_period_mean_s=mean if mean is not None else 0.0,
            ref_window=self.rate.window,
            refs_received=self._refs_accepted + rejected, refs_rejected=rejected,
            rate_violations=self._rate_violations, comm_breaks=self._comm_breaks,
            overruns=cyclic.stats.missed_cycles if cyclic is not None else 0,
            cycle_jitter_p99_s=self.cycle_jitter_s(),
            comm_gaps_absorbed=self.ladder.gaps_absorbed,
            refs_jump_refused=self.bridge.refs_jump_refused if self.bridge else 0)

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
        if self.session.state != ServerState.MOTORS_CONTROLLED:
            return
        self._rate_violations += 1
        self._recover(SafetyCause.RATE_DEGRADED, trip.describe(), {
            "ref_period_mean_s": trip.mean_period_s,
            "ref_period_fitted_s": trip.fitted_period_s, "window": float(trip.window),
            "min_period_s": trip.min_period_s, "max_period_s": trip.max_period_s,
        }, now)

    def _check_comm_break(self, now: float, image: ProcessImage) -> None:
        ladder = self.ladder
        sock = self._sock
        deadline = ladder.deadline()
        acts = ladder.next_stage() in (LadderStage.CONTROLLED_STOP, LadderStage.BRAKES)
        if acts and sock is not None and deadline is not None and \
                now < deadline + ladder.threshold_s:
            # a datagram is waiting in the socket, or received and waiting for the GIL or
            # the lock: the receive thread is late, not the client; wait for it (at most
            # one more threshold) before acting on the drives
            if self._rx_busy:
                return
            # something waits in the socket and the receive thread has not emptied it
            # since the deadline passed (once it has, the silence is the client's: junk
            # of a flood keeps the socket readable and must not defer the reaction)
            with contextlib.suppress(OSError, ValueError):
                if self._rx_drained_at < deadline and select.select([sock], [], [], 0)[0]:
                    return
        with self._lock:
            if self.session.state != ServerState.MOTORS_CONTROLLED:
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
            self._recover(SafetyCause.COMM_BREAK, trip.describe(), figures, now)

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

    def _recover(self, cause: SafetyCause, detail: str, figures: dict[str, float],
                 now: float, *, node_id: int = 0, emcy_code: int = 0,
                 stop: bool = True) -> None:
        """The recovery (motors on and ``stop``) or a report, as a SAFETY_EVENT. Under
        ``safety.scope: arm`` a node's fault stops its arm only (:meth:`_arm_in_scope`),
        the whole robot once no arm is left running."""
        bridge = self.bridge
        assert bridge is not None
        arm = self._arm_in_scope(cause, node_id)
        with self._lock:
            session = self.session
            action = SafetyAction.NONE
            out: list[Datagram | Event] = []
            stopped: list[int] = []
            if stop and session.state in _MOTORS_ON:
                if arm:
                    stopped = self._stop_arm(arm, cause, detail)
                    if stopped:
                        action = SafetyAction.ARM_STOPPED
                if not arm or not bridge.started:  # robot-wide, or no arm left running
                    stopped = sorted({*stopped, *bridge.safe_stop()})
                    self._disarm()
                    self.rate.reset()
                    out.extend(session.fire(ServerEvent.SAFETY_STOP, now, detail))
                    action = SafetyAction.RECOVERY
                    self._tripped = True
                figures = {**figures, "motors_stopped": float(len(stopped))}
            state = session.state
            kept = dict(itertools.islice(figures.items(), 16))

            def event_for(dump: Path | None) -> SafetyEvent:
                text = detail if dump is None else with_flight_recorder_file(detail, dump)
                return SafetyEvent(cause, action, state, node_id, emcy_code, text[:512],
                                   kept, arm=arm, motor_ids=tuple(stopped))

            event, dump = self._flight_dump(cause, event_for, now)
            self._safety_log.append(event)
            out.extend(session.stream(event, now))
            self._dispatch(out, now)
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
        """The arm a safety event stops under ``safety.scope: arm`` (a node lost, an EMCY
        or a drive fault of a node of that arm), 0: the whole robot (``scope: robot``, a
        base node, rate and comm-break trips)."""
        if self.config.safety.scope is not SafetyScope.ARM or not node_id or \
                cause not in (SafetyCause.NODE_LOST, SafetyCause.EMCY):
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
        if motors_on:
            return self.client_silence_s
        idle = self.idle_timeout_s
        if self._tripped and self.client_silence_after_trip_s > 0:
            return min(idle, self.client_silence_after_trip_s) if idle > 0 else \
                self.client_silence_after_trip_s
        return idle

    def _client_silent(self, now: float, motors_on: bool) -> None:
        with self._lock:
            silence = now - self._last_rx
            if motors_on:
                self._recover(SafetyCause.COMM_BREAK,
                              f"client silent for {silence:.2f} s while motors run "
                              f"(limit {self.client_silence_s:.2f} s)",
                              {"silence_s": silence, "limit_s": self.client_silence_s}, now)
            if self.session.controller is not None:
                reason = f"client silent for {silence:.1f} s" + (
                    " after a safety stop" if self._tripped and not motors_on else "")
                LOG.warning("client lost: %s", reason)
                self._dispatch(self.session.fire(ServerEvent.CLIENT_LOST, now, reason), now)
