"""The link half of the MARM server: the UDP socket, the protocol session and telemetry.

(Long because it is one half of the server: threads that share a session lock, socket and pipe.)

Theory of operation
-------------------
:class:`MarmServer` wires the sans-IO :class:`~marmctl.protocol.session.ServerSession` to
the world and to the realtime half (:class:`~marmctl.server.realtime.RealtimeCore`: the
fieldbus and every safety reaction). The realtime half runs in a process of its own
(``realtime_half="process"``: ``marmctl server``) or in a thread of this process behind
the same interfaces (``realtime_half="thread"``, the default of the in-process API: tests with a
virtual bus, which python-can keeps in one process). What crosses between them
(:mod:`marmctl.server.ipc`, :mod:`marmctl.server.shared_image`): accepted references
with their arrival times and this link's state through shared memory, each cycle's
telemetry and figures back through shared memory, commands, results and safety events
through a pipe.

Threads of the link:

* **receive** — waits in ``select`` on the UDP socket (4 MB receive buffer), then drains
  it in rounds of up to 256 datagrams (``MSG_DONTWAIT``). Each datagram first passes the
  gate (:mod:`marmctl.server.gate`: a wrong tag length, or the controller's session id
  from another address, is dropped and counted from the raw bytes, before any decode or
  HMAC); the round handles the controller's and the observers' datagrams as they are read,
  strangers' after them, within 1 ms per round (the rest wait, a bounded backlog), so a
  flood never puts the controller's references behind junk. Each goes to
  ``session.receive`` under the session lock with its *arrival time*: the kernel's receive
  timestamp (``SO_TIMESTAMPNS``) mapped to the monotonic clock (shared by both
  processes), so the realtime side's rate monitor and comm-break watchdog measure the
  link, not either process's scheduling. Accepted references go into the reference ring
  (:meth:`MarmServer.handle_references`); commands to the realtime process's worker
  (:meth:`MarmServer.handle_command`); replies are sent at once.
* **realtime reader** — wakes on the realtime process's tick (one per cycle) and on its
  messages: streams the cycle's telemetry (every cycle once the controller described the
  slaves, else every ``IDLE_TELEMETRY_PERIOD_S`` to the observers alone), the server
  status every ``status_period_s``, completes commands (``session.complete``), and turns
  safety events into SAFETY_EVENT datagrams and session transitions (SAFETY_STOP,
  CLIENT_LOST). If the realtime process dies (its pipe closes), the link tells the
  clients (SAFETY_EVENT ``REALTIME_LOST``), logs it and quits: :attr:`MarmServer.failure`
  says why (``marmctl server`` then exits non-zero). The drives stop by themselves: each
  consumes the master's heartbeat (0x1016) and reacts by its 0x6007 option code.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import multiprocessing as mp
import os
import select
import socket
import struct
import sys
import threading
import time
from collections.abc import Iterable
from importlib import metadata
from pathlib import Path
from types import TracebackType
from typing import Any

import can
import numpy as np
import numpy.typing as npt

from marmctl.config import BusConfig, RobotConfig, SafetyConfig
from marmctl.errors import ServerError
from marmctl.master.cyclic import try_realtime_scheduling
from marmctl.protocol.codec import Authenticator, RejectCategory
from marmctl.protocol.messages import (
    DEFAULT_PORT,
    Ft6Status,
    ImuStatus,
    MessageType,
    MotorStatus,
    PowerStatus,
    SafetyAction,
    SafetyCause,
    SafetyEvent,
    SetMotorRefs,
    Status,
    StatusFigures,
    as_bytes,
    copy_records,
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
    TakeoverRefused,
)
from marmctl.protocol.states import IllegalTransition, ServerEvent, ServerState
from marmctl.recording.can_trace import CanTraceStats, check_trace_path
from marmctl.scheduling import ordinary_scheduling, os_named
from marmctl.server.flight_recorder import default_flight_recorder_dir
from marmctl.server.gate import DatagramGate, RxBatch
from marmctl.server.ipc import Channel, ReadyInfo, open_channel
from marmctl.server.realtime import RealtimeCore, RealtimeOptions, realtime_main
from marmctl.server.safety import CommBreakPolicy
from marmctl.server.shared_image import TELEMETRY_DTYPE, SeqlockRing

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
#: Linux SO_RXQ_OVFL: each datagram carries the socket's count of kernel drops so far
_SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)
_DROPS = struct.Struct("@I")
_ANC_SIZE = socket.CMSG_SPACE(_TIMESPEC.size) + socket.CMSG_SPACE(_DROPS.size)
_RECV_TIMEOUT_S = 0.05
#: datagrams taken from the socket per receive round at most
_RX_BATCH = 256
_RCVBUF_BYTES = 4 << 20
#: how often the receive thread re-reads the wall-clock/monotonic offset (NTP slews it)
_CLOCK_OFFSET_REFRESH_S = 0.5
_RX_FIFO_PRIORITY = 40
#: the realtime reader (telemetry streams) above the receive thread, as the cyclic thread
#: that streamed them was before the split
_READER_FIFO_PRIORITY = 45
#: how long the realtime half may take to discover the bus and start
_START_TIMEOUT_S = 120.0
#: how long close() waits for the realtime half's safe stop
_CLOSE_TIMEOUT_S = 10.0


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


class _FaultsProxy:
    """``emulator.faults`` of an emulator in the realtime process: calls are forwarded."""

    def __init__(self, server: MarmServer) -> None:
        self._server = server

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)

        def forward(*args: Any, **kwargs: Any) -> Any:
            return self._server._call_realtime(name, args, kwargs)

        forward.__name__ = name
        return forward


class _EmulatorProxy:
    """The realtime process's embedded emulator (fault injection only)."""

    def __init__(self, server: MarmServer, nodes: tuple[int, ...]) -> None:
        self.faults = _FaultsProxy(server)
        self.nodes = dict.fromkeys(nodes)



#: overrides the configuration's ``safety.flight_recorder_s`` when the caller gives none:
#: a test rig or CI that trips the robot on purpose many times keeps shorter dumps
FLIGHT_RECORDER_S_ENV = "MARM_FLIGHT_RECORDER_S"


def _flight_recorder_s_from_env(default: float) -> float:
    """``$MARM_FLIGHT_RECORDER_S`` if set, else ``default``.

    :raises ServerError: the variable is not a number of seconds in 0..600.
    """
    text = os.environ.get(FLIGHT_RECORDER_S_ENV, "").strip()
    if not text:
        return default
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and 0.0 <= value <= 600.0):
        raise ServerError(f"{FLIGHT_RECORDER_S_ENV}={text!r}: expected the seconds the "
                          "flight recorder keeps, 0..600 (0: none)")
    return value


class MarmServer:
    """The MARM server: the UDP link here, the fieldbus and safety in the realtime half.

    :param config: the robot configuration.
    :param bus: the fieldbus (python-can); ``None`` opens ``config.bus`` (or, with
        ``sim``, a private marmlocal channel shared with the embedded emulator). A given
        bus lives in this process: the realtime half then runs in a thread.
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
    :param sim: embed the emulated MARM (lockstep) on a private in-process (marmlocal) bus
        of the realtime half.
    :param status_period_s: SERVER_STATUS period (the heartbeat).
    :param client_silence_s: while motors run, a controller that sends nothing for this
        long (and has no command in progress) is lost: recovery, then CLIENT_LOST
        (0 disables).
    :param idle_timeout_s: with motors off, a silent controller loses its session after
        this long (0 disables).
    :param client_silence_after_trip_s: after a safety stop stopped the motors, a
        controller silent for this long loses its session (None: the configuration's
        ``safety.client_silence_after_trip_ms``).
    :param brake_timeout_s: how long a brake command waits for the brake status.
    :param idle_period_s: the cyclic period while no client is connected.
    :param authenticator: signs/verifies datagrams (default none).
    :param switch_interval_s: if given, ``sys.setswitchinterval`` for the server's
        lifetime (in both processes).
    :param can_trace: write every frame the master sends and receives (from discovery
        on) to this python-can log (``.blf``, ``.asc`` or ``.log``).
    :param report_real_bus: tell clients the bus is a real robot even when it is the
        simulator (CONNECT ``simulator`` false; INJECT_FAULT refused).
    :param flight_recorder_s: seconds of references, telemetry and bus frames kept in
        memory and written to an MCAP file on every safety trip (None: the
        configuration's ``safety.flight_recorder_s``; 0: no flight recorder).
    :param flight_recorder_dir: where the dumps go (None: the configuration's
        ``safety.flight_recorder_dir``, else the server's state directory).
    :param realtime_half: ``"thread"`` (default): the realtime half in a thread of this
        process; ``"process"``: in a process of its own (``marmctl server``; needs
        ``bus=None``).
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
                 flight_recorder_dir: Path | str | None = None,
                 realtime_half: str = "thread") -> None:
        if can_trace is not None:
            check_trace_path(Path(can_trace))
        if status_period_s <= 0 or not math.isfinite(status_period_s):
            raise ValueError("status_period_s must be > 0")
        if realtime_half not in ("thread", "process"):
            raise ValueError("realtime_half must be 'thread' or 'process'")
        if realtime_half == "process" and bus is not None:
            raise ValueError("a given bus lives in this process: realtime_half='thread'")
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
        if rolling_window < 2:
            raise ValueError("rolling_window must be >= 2")
        self.policy = CommBreakPolicy(comm_break_threshold_s, comm_break_hold_periods,
                                      comm_break_controlled_stop_s)
        self.first_ref_max_jump_rad = first_ref_max_jump_rad
        self.flight_recorder_s = (_flight_recorder_s_from_env(safety.flight_recorder_s)
                                  if flight_recorder_s is None else flight_recorder_s)
        if not (math.isfinite(self.flight_recorder_s) and self.flight_recorder_s >= 0):
            raise ValueError("flight_recorder_s must be >= 0")
        self.flight_recorder_dir = Path(
            flight_recorder_dir if flight_recorder_dir is not None
            else safety.flight_recorder_dir or default_flight_recorder_dir())
        self.config = config
        self.bind = bind
        self.port = port
        self.sim = sim
        #: where the realtime half runs: "thread" (this process) or "process"
        self.realtime_half = realtime_half
        self.status_period_s = status_period_s
        self.client_silence_s = client_silence_s
        self.idle_timeout_s = idle_timeout_s
        if client_silence_after_trip_s is None:
            client_silence_after_trip_s = safety.client_silence_after_trip_ms / 1e3
        self.client_silence_after_trip_s = client_silence_after_trip_s
        self.brake_timeout_s = brake_timeout_s
        self.idle_period_s = idle_period_s
        self.switch_interval_s = switch_interval_s
        self.can_trace_path = None if can_trace is None else Path(can_trace)
        #: the CAN trace's figures once the server is closed
        self.can_trace_stats: CanTraceStats | None = None
        self.rolling_window = rolling_window
        self.session = ServerSession(self, server_version=server_version(),
                                     allow_quit=allow_quit, status_period_s=status_period_s,
                                     authenticator=authenticator, pending_timeout_s=20.0,
                                     allow_takeover=allow_takeover)
        #: the bus is the simulator (what CONNECT tells clients; fault injection needs it)
        self.simulator = not report_real_bus and _is_simulated_bus(sim, bus, config)
        self.session.simulator = self.simulator
        self.session.figures_now = self.figures
        self._given_bus = bus
        #: the realtime half when it runs in a thread of this process
        self.core: RealtimeCore | None = None
        self._process: Any = None  #: the realtime process (``realtime_half="process"``)
        self._ready: ReadyInfo | None = None
        self._emulator_proxy: _EmulatorProxy | None = None
        #: why the server stopped on its own (the realtime process died); None: it did not
        self.failure: str | None = None
        self._sock: socket.socket | None = None
        self._lock = threading.RLock()
        self._send_lock = threading.Lock()
        self._link_lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        self._closing = threading.Event()
        self._quit = threading.Event()
        self._started = False
        self._channel: Channel | None = None
        self._conn: Any = None
        self._tick: socket.socket | None = None
        self._refs: SeqlockRing | None = None
        self._link: SeqlockRing | None = None
        self._telemetry_ring: SeqlockRing | None = None
        self._tm = np.zeros((), TELEMETRY_DTYPE)
        self._tm_bytes = as_bytes(self._tm)
        self._tm_valid = False
        self._last_rx = 0.0
        self._rx_busy = False
        self._rx_busy_since = 0.0
        self._rx_drained_at = 0.0
        self._trips_acked = 0
        self._next_status = 0.0
        self._next_idle_telemetry = 0.0
        self._last_stream_cycle = 0
        self._clock_offset, self._clock_offset_at = _clock_offset(), time.monotonic()
        self._kernel_drops = 0  #: the socket's SO_RXQ_OVFL count last seen
        tag_len = getattr(authenticator, "tag_len", None)
        self._gate = DatagramGate(tag_len if isinstance(tag_len, int) else None,
                                  self.session.stats)
        self._rx_batch = RxBatch()
        self._old_switch: float | None = None
        self._info = LOG.isEnabledFor(logging.INFO)
        self._debug = LOG.isEnabledFor(logging.DEBUG)
        self._safety_log: list[SafetyEvent] = []
        self._calls: dict[int, tuple[threading.Event, list[Any]]] = {}
        #: the commands the realtime half is working on, by token (for the log)
        self._commands: dict[int, MessageType] = {}
        self._call_seq = 0
        self._closed = threading.Event()

    # --- the realtime half, as tests reach it in this process -----------------------

    @property
    def emulator(self) -> Any:
        """The embedded emulator (``sim``): the object itself with a realtime thread, a
        proxy forwarding ``faults`` calls with a realtime process; else None."""
        if self.core is not None:
            return self.core.emulator
        return self._emulator_proxy

    @property
    def bridge(self) -> Any:
        """The robot bridge (realtime thread only, else None)."""
        return self.core.bridge if self.core is not None else None

    @property
    def cyclic(self) -> Any:
        """The cyclic exchange (realtime thread only, else None)."""
        return self.core.cyclic if self.core is not None else None

    @property
    def master(self) -> Any:
        """The CANopen master (realtime thread only, else None)."""
        return self.core.master if self.core is not None else None

    @property
    def flight_recorder(self) -> Any:
        """The flight recorder (realtime thread only, else None)."""
        return self.core.flight_recorder if self.core is not None else None

    @property
    def can_trace(self) -> Any:
        """The CAN trace recorder while the server runs (realtime thread only, else
        None; the figures: :attr:`can_trace_stats` once closed)."""
        return self.core.can_trace if self.core is not None else None

    @property
    def rate(self) -> Any:
        """The reference-rate monitor (realtime thread only, else None)."""
        return self.core.rate if self.core is not None else None

    @property
    def ladder(self) -> Any:
        """The comm-break ladder (realtime thread only, else None)."""
        return self.core.ladder if self.core is not None else None

    @property
    def _lost(self) -> set[int]:
        return self.core._lost if self.core is not None else set()

    @property
    def present(self) -> tuple[int, ...]:
        """The nodes that answered at start-up."""
        return self._ready.present if self._ready is not None else ()

    @property
    def sim_channel(self) -> str | None:
        """The embedded emulator's ``marmlocal`` channel (``sim``; another
        ``can.Bus(interface="marmlocal", channel=...)`` in the realtime half's process
        joins its bus)."""
        return self._ready.sim_channel if self._ready is not None else None

    @property
    def realtime_pid(self) -> int:
        """The realtime half's process id (this process's with a realtime thread)."""
        return self._ready.pid if self._ready is not None else os.getpid()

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
        """Start the realtime half (open the bus or the embedded emulator, discover the
        nodes, start the cyclic loop), then bind the socket and start the threads.

        :raises ServerError: the socket cannot be bound or the realtime half fails.
        :raises MarmError: the master failed (bus, EDS, SDO) during start-up.
        """
        if self._started:
            return self
        self._started = True
        self._info = LOG.isEnabledFor(logging.INFO)
        self._debug = LOG.isEnabledFor(logging.DEBUG)
        try:
            self._start_realtime()
            self._start_network()
        except BaseException:
            self.close()
            raise
        if self.switch_interval_s is not None:
            self._old_switch = sys.getswitchinterval()
            sys.setswitchinterval(self.switch_interval_s)
        return self

    def _options(self) -> RealtimeOptions:
        return RealtimeOptions(
            policy=self.policy, rolling_window=self.rolling_window,
            first_ref_max_jump_rad=self.first_ref_max_jump_rad,
            client_silence_s=self.client_silence_s, idle_timeout_s=self.idle_timeout_s,
            client_silence_after_trip_s=self.client_silence_after_trip_s,
            brake_timeout_s=self.brake_timeout_s, idle_period_s=self.idle_period_s,
            sim=self.sim, simulator=self.simulator, can_trace=self.can_trace_path,
            flight_recorder_s=self.flight_recorder_s,
            flight_recorder_dir=self.flight_recorder_dir, server_version=server_version(),
            switch_interval_s=self.switch_interval_s,
            log_level=LOG.getEffectiveLevel() if self.realtime_half == "process" else None)

    def _start_realtime(self) -> None:
        ctx = mp.get_context("spawn")
        self._channel = channel = open_channel(ctx)
        rings = channel.rings
        self._refs, self._link, self._telemetry_ring = rings.refs, rings.link, rings.telemetry
        self._publish_link()
        self._conn, self._tick = channel.conn, channel.tick
        endpoints = channel.endpoints
        options = self._options()
        if self.realtime_half == "thread":
            self.core = RealtimeCore(self.config, self._given_bus, options, endpoints)
            self.core.start()
        else:
            # a RobotConfig holds mapping proxies: the child loads the file again and
            # takes the bus and safety sections as given (the CLI's overrides)
            config = self.config
            if config.source_path is None:
                raise ServerError("realtime_half='process' needs a configuration loaded from "
                                  "a file")
            spec = (str(config.source_path), config.bus, config.safety)
            self._process = ctx.Process(target=realtime_main, name="marm-realtime",
                                        args=(spec, options, endpoints), daemon=True)
            # its threads take their own priorities once it is set up
            with ordinary_scheduling():
                self._process.start()
        deadline = time.monotonic() + _START_TIMEOUT_S
        while True:
            if self._conn.poll(0.1):
                try:
                    message = self._conn.recv()
                except (EOFError, OSError):
                    message = ("failed", "the realtime process exited during start-up")
                if message[0] == "ready":
                    self._ready = info = message[1]
                    if self.core is None and info.sim_channel is not None:
                        self._emulator_proxy = _EmulatorProxy(self, info.emulator_nodes)
                    break
                if message[0] == "failed":
                    raise ServerError(f"the realtime process failed to start: {message[1]}")
            elif self._process is not None and not self._process.is_alive():
                raise ServerError("the realtime process exited during start-up (exit code "
                                  f"{self._process.exitcode})")
            if time.monotonic() > deadline:
                raise ServerError("the realtime half did not start within "
                                  f"{_START_TIMEOUT_S:.0f} s")

    def _start_network(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            # room for a flood's bursts while the receive thread sorts a batch (the
            # kernel caps it at net.core.rmem_max)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF_BYTES)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, _SO_RXQ_OVFL, 1)
            sock.bind((self.bind, self.port))
        except OSError as exc:
            sock.close()
            raise ServerError(f"cannot bind udp://{self.bind}:{self.port}: "
                              f"{exc.strerror or exc}") from exc
        # non-blocking: the receive thread waits in select and drains with MSG_DONTWAIT
        sock.setblocking(False)
        self._sock = sock
        self._send(("bound", self.address[1], os.getpid()))
        for target, name in ((self._rx_loop, "marm-server-rx"),
                             (self._realtime_loop, "marm-server-realtime-reader")):
            thread = threading.Thread(target=os_named(target, name), name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        LOG.info("listening on udp://%s:%d (realtime %s, pid %d)", *self.address,
                 self.realtime_half, self.realtime_pid)

    def serve_forever(self, stop: threading.Event | None = None) -> None:
        """Block until a QUIT_SERVER was accepted, the realtime half died or ``stop`` is
        set (then return; the caller closes)."""
        while not self._quit.is_set() and not (stop is not None and stop.is_set()):
            self._quit.wait(0.1)

    @property
    def quit_requested(self) -> bool:
        """A QUIT_SERVER was accepted."""
        return self._quit.is_set() and self.failure is None

    def close(self) -> None:
        """Safe stop (if motors run) in the realtime half, stop it and the threads,
        release the socket and the shared memory. Idempotent."""
        if self._closing.is_set():
            return
        self._closing.set()
        core, process = self.core, self._process
        if core is not None:
            core.close()
            self.can_trace_stats = core.can_trace_stats
        elif process is not None and process.pid is not None:
            self._send(("close",))
            process.join(_CLOSE_TIMEOUT_S)
            if process.is_alive():
                LOG.warning("the realtime process did not stop within %.0f s: killed",
                            _CLOSE_TIMEOUT_S)
                process.kill()
                process.join(2.0)
        for thread in self._threads:
            thread.join(2.0)
        self._threads.clear()
        self._closed.set()
        if self._sock is not None:
            self._sock.close()
        if self._channel is not None:
            self._channel.close()
        self._refs = self._link = self._telemetry_ring = None
        if self._old_switch is not None:
            sys.setswitchinterval(self._old_switch)
            self._old_switch = None

    def __enter__(self) -> MarmServer:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # --- to the realtime half -----------------------------------------------------------

    def _send(self, message: tuple[Any, ...]) -> bool:
        conn = self._conn
        if conn is None:
            return False
        try:
            with self._send_lock:
                conn.send(message)
        except (OSError, EOFError):
            return False
        except Exception:  # pickling: nothing was written, the pipe is intact
            LOG.exception("cannot send %s to the realtime half", message[0])
            return False
        return True

    def _publish_link(self) -> None:
        """This link's state into the link record (any thread)."""
        ring = self._link
        if ring is None:
            return
        session = self.session
        with self._link_lock:
            rec = ring.slot()
            rec["beat"] = time.monotonic()
            rec["state"] = int(session.state)
            controller = session.controller is not None
            rec["controller"] = controller
            rec["session_id"] = session.session_id if controller else 0
            rec["last_rx"] = self._last_rx
            rec["rx_busy"] = self._rx_busy
            rec["rx_busy_since"] = self._rx_busy_since
            rec["rx_drained_at"] = self._rx_drained_at
            rec["trips_acked"] = self._trips_acked
            ring.commit()

    def _call_realtime(self, name: str, args: Any, kwargs: Any,
                       timeout_s: float = 10.0) -> Any:
        """A call on the realtime process's emulator fault injector.

        :raises ServerError: no answer in time.
        """
        with self._lock:
            self._call_seq += 1
            token = self._call_seq
            done, box = threading.Event(), list[Any]()
            self._calls[token] = (done, box)
        self._send(("call", token, name, list(args), dict(kwargs)))
        if not done.wait(timeout_s):
            raise ServerError(f"faults.{name}: no answer from the realtime process")
        value = box[0]
        if isinstance(value, BaseException):
            raise value
        return value

    # --- sending, events ----------------------------------------------------------------

    def _dispatch(self, out: Iterable[Datagram | Event], now: float) -> None:
        """Send the datagrams, handle the events (call with the lock held)."""
        sock = self._sock
        changed = False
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
                changed = True
                self._on_event(item, now)
        if changed:
            self._publish_link()

    def _on_event(self, event: Event, now: float) -> None:
        if isinstance(event, StateChanged):
            LOG.info("state %s -> %s (%s)", event.old.name, event.new.name, event.event.name)
        elif isinstance(event, ClientConnected):
            self._last_rx = now
            LOG.info("client %r connected from %s (session %d)", event.client_name,
                     _peer(event.peer), event.session_id)
        elif isinstance(event, ClientDisconnected):
            LOG.info("client %s disconnected: %s", _peer(event.peer), event.reason)
            self._send(("left", self.session.controller is not None))
        elif isinstance(event, (ObserverConnected, ObserverDisconnected)):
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

    def _set_busy(self, busy: bool) -> None:
        self._rx_busy = busy
        if busy:
            self._rx_busy_since = time.monotonic()
        self._publish_link()

    def _rx_loop(self) -> None:
        # a receive thread preempted by other processes delays the references
        try_realtime_scheduling(_RX_FIFO_PRIORITY)
        sock = self._sock
        assert sock is not None
        session = self.session
        gate, batch = self._gate, self._rx_batch
        monotonic = time.monotonic
        wait = select.select
        dontwait = socket.MSG_DONTWAIT
        while not self._closing.is_set():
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
            self._set_busy(True)  # arrived, not yet handled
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
                        # the link record goes out once, with the busy flag's end below
                        self._handle_datagram(data, peer, arrival, publish=False)
                    batch.known.clear()
            self._set_busy(False)
            end = monotonic() + batch.stranger_budget_s
            strangers = batch.strangers
            while strangers:
                data, peer, arrival = strangers.popleft()
                self._handle_datagram(data, peer, arrival)
                if monotonic() >= end:
                    break
            self._poll_session(monotonic())

    def _arrival(self, ancillary: list[tuple[int, int, bytes]]) -> float:
        """The kernel's receive timestamp on the monotonic clock (now without one); the
        kernel's drops since the last datagram are counted (``socket_overflow``)."""
        now = time.monotonic()
        arrival = now
        for level, kind, cdata in ancillary:
            if level != socket.SOL_SOCKET:
                continue
            if kind == _SO_TIMESTAMPNS and len(cdata) >= _TIMESPEC.size:
                if now - self._clock_offset_at > _CLOCK_OFFSET_REFRESH_S:
                    self._clock_offset, self._clock_offset_at = _clock_offset(), now
                sec, nsec = _TIMESPEC.unpack(cdata[:_TIMESPEC.size])
                arrival = min(now, sec + nsec * 1e-9 - self._clock_offset)
            elif kind == _SO_RXQ_OVFL and len(cdata) >= _DROPS.size:
                (drops,) = _DROPS.unpack(cdata[:_DROPS.size])
                if drops > self._kernel_drops:  # a cumulative count
                    self.session.stats.counts[RejectCategory.SOCKET_OVERFLOW] += \
                        drops - self._kernel_drops
                    self._kernel_drops = drops
        return arrival

    def _handle_datagram(self, data: bytes, peer: Any, arrival: float, *,
                         publish: bool = True) -> None:
        """One datagram through the session (``publish``: the controller's also updates
        the link record now; False: the caller publishes it soon)."""
        if self._info:
            self._log_request(data)
        session = self.session
        now = time.monotonic()
        with self._lock:
            if peer == session.controller:
                self._last_rx = now
                self._dispatch(session.receive(data, peer, arrival), now)
                if publish:
                    self._publish_link()
            else:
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
        CommandHandler`): what the link answers itself here, the rest goes to the
        realtime half (its answer completes the session later)."""
        cmd = request.cmd
        if cmd == MessageType.DISCONNECT and request.state not in _MOTORS_ON:
            return CommandResult.ok()
        if cmd == MessageType.QUIT_SERVER:
            return CommandResult.ok()
        self._commands[request.token] = cmd
        if len(self._commands) > 4096:  # timed-out commands' tokens
            self._commands.pop(next(iter(self._commands)))
        if not self._send(("cmd", request.token, cmd, request.body, request.state,
                           request.observer)):
            return CommandResult.nack(Status.INTERNAL, "the realtime process is gone")
        return None

    def handle_references(self, refs: SetMotorRefs, peer: Any, now: float) -> str | None:
        """Hand accepted references to the realtime half through the reference ring
        (with their arrival time and the session's state): it validates, applies and
        measures them there (see :class:`~marmctl.protocol.session.CommandHandler`; a
        refusal comes back as a REF_REJECTED event)."""
        ring = self._refs
        if ring is None:
            return "the server is stopping"
        records = refs.records
        rec = ring.slot()
        rec["arrival"] = now
        rec["state"] = int(self.session.state)
        rec["flags"] = int(refs.flags)
        n = len(records)
        rec["count"] = n
        if n:
            copy_records(rec["records"][:n], records)
        ring.commit()
        return None

    # --- the realtime reader ----------------------------------------------------------

    def _realtime_loop(self) -> None:
        # SCHED_FIFO as the receive thread (when permitted): this thread holds the
        # interpreter lock while it streams; preempted by other processes meanwhile, it
        # would keep the receive thread (and the references) waiting for the lock
        try_realtime_scheduling(_READER_FIFO_PRIORITY)
        conn, tick = self._conn, self._tick
        assert conn is not None and tick is not None
        wait = select.select
        # runs until the realtime half has closed (its "closed" message, or its pipe's
        # end): close() asks it to, and its last words carry the CAN trace's figures
        while not self._closed.is_set():
            if self._closing.is_set() and self._process is not None and \
                    not self._process.is_alive() and not conn.poll():
                self._closed.set()
                return
            try:
                ready = wait([conn, tick], [], [], 0.2 if self._closing.is_set() else 0.5)[0]
            except (OSError, ValueError):
                break
            if tick in ready:
                with contextlib.suppress(OSError):
                    while tick.recv(16):
                        pass
                self._on_tick()
            if conn in ready:
                try:
                    while conn.poll():
                        self._on_message(conn.recv())
                except (EOFError, OSError):
                    self._closed.set()
                    if not self._closing.is_set():
                        self._realtime_lost()
                    return
            if not ready and not self._closing.is_set():
                self._publish_link()  # the link's beat
                if self._process is not None and not self._process.is_alive() and \
                        not self._closing.is_set():
                    self._realtime_lost()
                    return

    def _on_message(self, message: tuple[Any, ...]) -> None:
        kind = message[0]
        now = time.monotonic()
        session = self.session
        if kind == "result":
            _, token, result = message
            if session.controller is not None and session.state in _TELEMETRY_STATES:
                # the telemetry of the image that confirmed the result goes out before
                # its ACK (the realtime half committed it first): a client reads the
                # state the ACK confirms as soon as the ACK is in
                self._stream_new_telemetry()
            with self._lock:
                replied = session.complete(token, result, now)
                self._dispatch(replied, now)
            cmd = self._commands.pop(token, None)
            if self._info and replied and cmd is not None:
                # the reply the link just sent (figure 8's log line)
                LOG.info("send request reply %s %s%s", cmd.name, result.status.name,
                         f": {result.reason}" if result.reason else "")
        elif kind == "safety":
            _, event, recovery = message
            with self._lock:
                out: list[Datagram | Event] = []
                if recovery:
                    with contextlib.suppress(IllegalTransition):
                        out.extend(session.fire(ServerEvent.SAFETY_STOP, now, event.detail))
                    self._trips_acked += 1
                self._safety_log.append(event)
                out.extend(session.stream(event, now))
                self._dispatch(out, now)
                self._publish_link()
        elif kind == "lost":
            _, reason, sid = message
            with self._lock:
                if session.controller is not None and session.session_id == sid:
                    with contextlib.suppress(IllegalTransition):
                        self._dispatch(session.fire(ServerEvent.CLIENT_LOST, now, reason),
                                       now)
                self._publish_link()
        elif kind == "rejected":
            with self._lock:
                self._dispatch(session.reference_refused(message[1], now), now)
        elif kind == "called":
            _, token, value = message
            with self._lock:
                waiter = self._calls.pop(token, None)
            if waiter is not None:
                waiter[1].append(value)
                waiter[0].set()
        elif kind == "closed":
            self.can_trace_stats = message[1]
            self._closed.set()

    def _realtime_lost(self) -> None:
        """The realtime process died: tell the clients, log, quit (non-zero exit)."""
        process = self._process
        code = process.exitcode if process is not None else None
        if process is not None and code is None:
            process.join(0.5)
            code = process.exitcode
        how = f"exit code {code}" if code is not None and code >= 0 else (
            f"killed by signal {-code}" if code is not None else "its pipe closed")
        detail = (f"the server's realtime process is gone ({how}): the drives stop by "
                  "their heartbeat consumers; the server exits")
        self.failure = f"realtime process lost ({how})"
        LOG.error("realtime process lost (%s): the fieldbus master is gone, the drives "
                  "stop by their heartbeat consumers (0x1016/0x6007); the server exits",
                  how)
        now = time.monotonic()
        with self._lock:
            session = self.session
            out: list[Datagram | Event] = []
            if session.state in _MOTORS_ON:
                with contextlib.suppress(IllegalTransition):
                    out.extend(session.fire(ServerEvent.SAFETY_STOP, now, detail))
            event = SafetyEvent(SafetyCause.REALTIME_LOST, SafetyAction.NONE, session.state,
                                0, 0, detail[:512], {})
            self._safety_log.append(event)
            out.extend(session.stream(event, now))
            self._dispatch(out, now)
        self._quit.set()

    def _on_tick(self) -> None:
        ring = self._telemetry_ring
        if ring is None:
            return
        session = self.session
        if session.controller is not None and session.state in _TELEMETRY_STATES:
            if not self._stream_new_telemetry():
                return
            now = time.monotonic()
            if now >= self._next_status:
                self._next_status = max(self._next_status + self.status_period_s, now)
                self._send_status(now)
            return
        ring.read_index = ring.head  # nobody takes every cycle: no backlog to stream later
        if ring.latest(self._tm) is None:
            return
        self._tm_valid = True
        tm = self._tm
        cycle = int(tm["cycle"])
        if cycle == self._last_stream_cycle:
            return
        self._last_stream_cycle = cycle
        now = time.monotonic()
        if now >= self._next_idle_telemetry and session.observers:
            # nobody described the slaves: observers still see the robot, at a lower rate
            self._next_idle_telemetry = max(self._next_idle_telemetry
                                            + IDLE_TELEMETRY_PERIOD_S, now - 0.5 *
                                            IDLE_TELEMETRY_PERIOD_S)
            self._stream_telemetry(tm, cycle, now)
        if now >= self._next_status:
            self._next_status = max(self._next_status + self.status_period_s, now)
            self._send_status(now)

    def _stream_new_telemetry(self) -> bool:
        """Stream every cycle's telemetry the ring holds since the last call, in order
        (False: none): a tick the link was late for (its thread not scheduled, the
        interpreter lock held) streams the cycles since the last one."""
        ring = self._telemetry_ring
        records = ring.read_new() if ring is not None else None
        if not records:
            return False
        now = time.monotonic()
        for tm in records:
            cycle = int(tm["cycle"])
            if cycle != self._last_stream_cycle:
                self._last_stream_cycle = cycle
                self._stream_telemetry(tm, cycle, now)
        self._tm_bytes[...] = as_bytes(records[-1])
        self._tm_valid = True
        return True

    def _stream_telemetry(self, tm: npt.NDArray[np.void], cycle: int, now: float) -> None:
        """The four telemetry messages of a cycle to whoever the session streams to."""
        bodies = (MotorStatus(cycle, tm["motors"][:int(tm["n_motors"])]),
                  Ft6Status(cycle, tm["ft6"][:int(tm["n_ft6"])]),
                  ImuStatus(cycle, tm["imu"][:int(tm["n_imu"])]),
                  PowerStatus(cycle, tm["power"][:int(tm["n_power"])]))
        session = self.session
        with self._lock:
            for body in bodies:
                self._dispatch(session.stream(body, now), now)

    def _send_status(self, now: float) -> None:
        figures = self.figures(now)
        with self._lock:
            self._dispatch(self.session.send_status(now, figures), now)
        if self._info and figures.ref_period_mean_s and int(self._tm["figures"]["ladder_armed"]):
            LOG.info("mean refs freq mean %.9f", figures.ref_period_mean_s)

    def cycle_jitter_s(self) -> float:
        """p99 of |cycle period − period| over the recent cycles (s), as the realtime
        half last published it."""
        return float(self._tm["figures"]["cycle_jitter_p99_s"]) if self._tm_valid else 0.0

    def figures(self, now: float | None = None) -> StatusFigures:
        """The realtime half's part of the server status (its newest figures)."""
        if not self._tm_valid and self._telemetry_ring is not None:
            self._tm_valid = self._telemetry_ring.latest(self._tm) is not None
        fig = self._tm["figures"]
        mean = float(fig["ref_period_mean_s"])
        rejected = self.session.refs_rejected
        accepted = max(0, int(fig["refs_accepted"]))
        return StatusFigures(
            cycle=int(fig["cycle"]), uptime_s=float(fig["uptime_s"]),
            ref_period_mean_s=mean, ref_window=int(fig["ref_window"]) or self.rolling_window,
            refs_received=accepted + rejected, refs_rejected=rejected,
            rate_violations=int(fig["rate_violations"]), comm_breaks=int(fig["comm_breaks"]),
            overruns=int(fig["overruns"]), cycle_jitter_p99_s=float(fig["cycle_jitter_p99_s"]),
            comm_gaps_absorbed=int(fig["comm_gaps_absorbed"]),
            refs_jump_refused=int(fig["refs_jump_refused"]))

