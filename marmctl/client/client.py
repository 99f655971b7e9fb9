"""``MarmClient``: the blocking Python API a high-level application calls (paper §2, fig. 5-6).

(Long because it is the whole API: one short method per command, each with its docstring.)

Theory of operation
-------------------
The protocol logic lives in the sans-IO :class:`~marmctl.protocol.session.ClientSession`
(state machine of figure 5, sequence numbers, retransmissions, the not-alive watchdog,
NACK -> typed exception). This module only adds the I/O around it:

* one UDP socket *connected* to the server (non-blocking; sends never wait);
* one receive thread (:meth:`MarmClient.run`, started for you by :meth:`~MarmClient.connect`)
  that waits on the socket until the session's next deadline
  (:meth:`~marmctl.protocol.session.ClientSession.next_deadline`), feeds every datagram to
  ``receive``, runs ``poll`` (retransmissions, timeouts, NOT_ALIVE) and dispatches the
  events: a reply completes the waiting command (one small waiter per sequence number),
  a stream message replaces the latest-status store of its kind and calls the handlers
  registered with :meth:`~MarmClient.register_handler`;
* blocking commands (``start_motors``, ``read_sdo``, ...) that build the request under
  the session lock, register their waiter *before* sending (so a fast reply cannot be
  missed), wake the receive thread (its timer changed) and wait for the outcome in the
  caller's thread, where the session's typed error is raised;
* :meth:`~MarmClient.feed_motors`, which encodes and sends a reference message at once
  and never waits for the network.

The socket is :class:`~marmctl.client.transport.UdpTransport`'s, the latest messages and
the handlers :class:`~marmctl.client.streams.StreamStore`'s.

One lock (``_lock``) guards the session and the waiters; handlers are called without it,
so a handler may read accessors, but it must not call a blocking command (the receive
thread would wait for a reply only it can process: that raises ``RuntimeError``).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import TypeAlias, overload

import numpy as np
import numpy.typing as npt

from marmctl.client.streams import Handler, HandlerKey, StreamStore, Telemetry
from marmctl.client.transport import UdpTransport
from marmctl.errors import (
    CommandError,
    CommandRejected,
    CommandTimeout,
    MessageError,
    NotAliveError,
    ProtocolError,
    SafetyStop,
)
from marmctl.motion_limits import MotionLimits
from marmctl.protocol.codec import Authenticator, DecodeStats, Limits
from marmctl.protocol.messages import (
    DEFAULT_PORT,
    MOTOR_REF_DTYPE,
    AuxOp,
    Connect,
    ConnectReply,
    ControlMode,
    Disconnect,
    EngageBrakes,
    FaultKind,
    GetServerStatus,
    GetSlavesDescription,
    InjectFault,
    MessageType,
    MotorGains,
    MotorRef,
    MotorStart,
    MotorStatus,
    MotorStatusRecord,
    Ping,
    QuitServer,
    RefFlag,
    ReleaseBrakes,
    Reply,
    RequestBody,
    ResetFaults,
    Role,
    SafetyAction,
    SafetyEvent,
    SdoAssignment,
    SdoInfo,
    SdoInfoReply,
    SdoKey,
    SdoRead,
    SdoReadReply,
    SdoResult,
    SdoValue,
    SdoWrite,
    SdoWriteReply,
    ServerStatus,
    SetGains,
    SetLeds,
    SetMotorRefs,
    SetPeriod,
    SlavesDescription,
    StartMotors,
    Status,
    StopMotors,
    Takeover,
    make_records,
)
from marmctl.protocol.session import (
    ClientSession,
    CommandFailed,
    ControlLost,
    Event,
    ReplyReceived,
    SafetyEventReceived,
    StateChanged,
)
from marmctl.protocol.states import CLIENT_TABLE, ClientEvent, ClientState, transition

__all__ = [
    "DEFAULT_GAINS",
    "Handler",
    "HandlerKey",
    "MarmClient",
    "SdoObject",
    "Telemetry",
]

log = logging.getLogger("marmctl.client")

Records: TypeAlias = npt.NDArray[np.void]
#: An SDO object: an EDS name (``"gains.gain_1"``), ``"0x2011:2"``, an index (``0x6041``)
#: or ``(index, sub)``.
SdoObject: TypeAlias = str | int | tuple[int, int]
#: start_motors per motor: a mode (default gains) or (mode, 5 gains).
StartSpec: TypeAlias = ControlMode | int | tuple[ControlMode | int, Sequence[float]]

#: Default gains per control mode when ``start_motors`` is given a mode only (the
#: reference implementation's defaults). Position: Kp, Ki, Kd, 0, 0; impedance:
#: stiffness, damping, tau_p, tau_f, tau_d. Other modes: zeros.
DEFAULT_GAINS: Mapping[ControlMode, tuple[float, float, float, float, float]] = {
    ControlMode.POSITION: (200.0, 0.0, 10.0, 0.0, 0.0),
    ControlMode.IMPEDANCE: (1000.0, 10.0, 1.0, 0.7, 0.007),
}
_ZERO_GAINS = (0.0, 0.0, 0.0, 0.0, 0.0)

#: what an observer may send (TAKEOVER: to become the controller, :meth:`take_control`;
#: the reads go through the server's command queue and never move its state)
_OBSERVER_COMMANDS = frozenset({MessageType.CONNECT, MessageType.DISCONNECT,
                                MessageType.PING, MessageType.GET_SERVER_STATUS,
                                MessageType.TAKEOVER, MessageType.GET_SLAVES_DESCRIPTION,
                                MessageType.SDO_READ, MessageType.SDO_INFO})
_SESSION_OPENERS = frozenset({MessageType.CONNECT, MessageType.TAKEOVER})
_MAX_WAIT_S = 0.1  #: the receive thread re-checks its stop flag at least this often


@dataclass
class _Waiter:
    """One blocking command waiting for its outcome."""

    body: RequestBody
    done: threading.Event
    outcome: ReplyReceived | CommandFailed | None = None


def _version() -> str:
    try:
        from importlib.metadata import version
        return version("marmctl")[:64]
    except Exception:  # not installed (running from a source tree)
        return ""


def _sdo_type(data_type: str | None) -> str:
    """The wire's type name of a raw SDO access ("" = the EDS type).

    :raises MessageError: not a key of :data:`marmctl.od.tables.RAW_TYPES`.
    """
    from marmctl.od.tables import RAW_TYPES

    if not data_type:
        return ""
    if data_type not in RAW_TYPES:
        raise MessageError(f"unknown SDO type {data_type!r} (one of: {', '.join(RAW_TYPES)})")
    return data_type


def _obj_name(obj: SdoObject) -> str:
    """An SDO object as the wire names it (a name or ``0xINDEX[:SUB]``)."""
    if isinstance(obj, bool):
        raise MessageError(f"not an SDO object: {obj!r}")
    if isinstance(obj, int):
        if not 0 <= obj <= 0xFFFF:
            raise MessageError(f"SDO index 0x{obj:X} is outside 0x0000..0xFFFF")
        return f"0x{obj:04X}"
    if isinstance(obj, tuple):
        if len(obj) != 2 or not all(isinstance(v, int) for v in obj):
            raise MessageError(f"an SDO object tuple is (index, sub), got {obj!r}")
        index, sub = obj
        if not (0 <= index <= 0xFFFF and 0 <= sub <= 0xFF):
            raise MessageError(f"SDO address {obj!r} outside 0x0000..0xFFFF : 0..255")
        return f"0x{index:04X}:{sub}"
    if isinstance(obj, str) and obj:
        return obj
    raise MessageError(f"not an SDO object: {obj!r} (a name, an index or (index, sub))")


def _gains(values: Sequence[float], where: str) -> tuple[float, ...]:
    try:
        gains = tuple(float(g) for g in values)
    except (TypeError, ValueError):
        raise MessageError(f"{where}: gains must be 5 numbers, got {values!r}") from None
    if len(gains) != 5 or not all(math.isfinite(g) for g in gains):
        raise MessageError(f"{where}: gains must be 5 finite numbers, got {values!r}")
    return gains


def _mode(value: ControlMode | int, where: str) -> ControlMode:
    try:
        return ControlMode(value)
    except ValueError:
        names = ", ".join(f"{m.name} 0x{m.value:02X}" for m in ControlMode)
        raise MessageError(f"{where}: unknown control mode {value!r} ({names})") from None


def _ids(ids: Iterable[int] | None, where: str) -> tuple[int, ...]:
    if ids is None:
        return ()
    out = tuple(ids)
    if not all(isinstance(i, int) and not isinstance(i, bool) and 1 <= i <= 127
               for i in out):
        raise MessageError(f"{where}: ids must be node ids 1..127, got {out!r}")
    if len(set(out)) != len(out):
        raise MessageError(f"{where}: repeated ids in {out!r}")
    return out


class MarmClient:
    """The client of a MARM server: blocking commands, streamed references, telemetry.

    The usual sequence (paper figure 6)::

        with MarmClient("127.0.0.1") as client:      # stop_client() on exit
            client.set_period(0.004)
            client.connect()                          # also starts the receive thread
            client.retrieve_slave_info()
            client.start_motors({16: ControlMode.POSITION})
            client.release_brakes()
            rate = Rate(client.period_s)
            for q in trajectory:
                client.feed_motors({16: q})           # MULTI_REF
                rate.sleep()
            client.feed_motors({16: q}, RefFlag.LAST_REF)
            client.engage_brakes()
            client.stop_motors()

    Leaving the ``with`` block (also by an exception) calls :meth:`stop_client`, which
    sends DISCONNECT: the server then stops the motors safely (brakes engaged, actuators
    idle) if they were still running. Without DISCONNECT (the process is killed), the
    server's comm-break watchdog runs the same recovery once references stop.

    Commands wait ``timeout_s`` per attempt for the reply (START_MOTORS: +1 s per 10
    motors) and send the same request up to ``attempts`` times; then they raise
    :class:`~marmctl.errors.CommandTimeout`. A NACK raises
    :class:`~marmctl.errors.CommandRejected` (status, reason, server state, allowed
    states), :class:`~marmctl.errors.SdoAbortError` or :class:`~marmctl.errors.SafetyStop`.
    After ``not_alive_after_s`` (1.5 s) without a server status the client is
    ``NOT_ALIVE`` and commands that need the server raise
    :class:`~marmctl.errors.NotAliveError`; it recovers by itself when status resumes.

    Every blocking command takes ``timeout_s=`` (the wait per attempt, > 0; a bad value
    raises ``ValueError``), and raises ``RuntimeError`` when called from a handler.

    The client is thread-safe: commands, :meth:`feed_motors` and the accessors may be
    called from any thread (blocking commands are serialised only by the network).

    :param host: the server's host name or address.
    :param port: the server's UDP port.
    :param period_s: the period sent in CONNECT (2.0-4.44 ms; see :meth:`set_period`).
    :param timeout_s: how long each attempt waits for the reply.
    :param attempts: how many times a command is sent before CommandTimeout.
    :param client_name: sent in CONNECT (the server logs it; BUSY names it).
    :param authenticator: signs and verifies datagrams (a shared key:
        :class:`~marmctl.protocol.auth.HmacAuthenticator`); ``None``: no authentication.
    :param role: ``"controller"`` (default) or ``"observer"`` (streams only, next to the
        controller; :meth:`take_control` makes it the controller).
    :param not_alive_after_s: NOT_ALIVE after this long without a server status.
    :param start_timeout_per_10_motors_s: START_MOTORS waits this much longer per
        attempt for every (started) 10 motors.
    :param keepalive_s: while connected, send a PING when nothing was sent for this
        long (``None``: never). The server drops a silent controller (after 1 s while
        motors run, with the safety recovery): the keep-alive lets an application pause
        between commands. It does not replace references: while Motors Controlled the
        comm-break watchdog still wants one per period.
    :param limits: decoding limits (default: the codec's).
    :param last_ref_copies: how many copies of a LAST_REF datagram are sent (the same
        bytes: the server applies the first that arrives and drops the others as
        duplicates). A lost LAST_REF would leave the server expecting references, and
        its comm-break watchdog would stop the robot; 3 copies make that unlikely on a
        lossy link (5 % loss: 1 in 8000).
    :param motion_limits: the joint (URDF) and gain (EDS 0x2002) limits every
        START_MOTORS, SET_GAINS and reference is checked against before it is sent
        (:mod:`marmctl.motion_limits`), or a function that makes them when first needed;
        default: those of the default robot configuration (``$MARM_CONFIG`` or
        ``configs/marm.yaml``), read when first needed.
    :raises ValueError: a parameter out of range (attempts < 1, timeouts <= 0, a role
        that does not exist, last_ref_copies < 1).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *,
                 period_s: float = 0.004, timeout_s: float = 1.0, attempts: int = 3,
                 client_name: str = "marmctl", authenticator: Authenticator | None = None,
                 role: Role | str = Role.CONTROLLER, not_alive_after_s: float = 1.5,
                 start_timeout_per_10_motors_s: float = 1.0,
                 keepalive_s: float | None = 0.25,
                 limits: Limits | None = None, last_ref_copies: int = 3,
                 motion_limits: MotionLimits | Callable[[], MotionLimits] | None = None
                 ) -> None:
        if isinstance(role, str):
            try:
                role = Role[role.upper()]
            except KeyError:
                raise ValueError(f"role must be 'controller' or 'observer', got {role!r}") \
                    from None
        self._check_period(period_s)
        if keepalive_s is not None and not (math.isfinite(keepalive_s) and keepalive_s > 0):
            raise ValueError(f"keepalive_s must be > 0 or None, got {keepalive_s!r}")
        self.keepalive_s = keepalive_s
        if not (isinstance(last_ref_copies, int) and last_ref_copies >= 1):
            raise ValueError(f"last_ref_copies must be an integer >= 1, got "
                             f"{last_ref_copies!r}")
        self.last_ref_copies = last_ref_copies
        self._motion_limits = motion_limits
        self.host = host
        self.port = port
        self.role = Role(role)
        self._period_s = period_s
        self._session = ClientSession(
            client_name=client_name, client_version=_version(), role=self.role,
            reply_timeout_s=timeout_s, attempts=attempts,
            start_timeout_per_10_motors_s=start_timeout_per_10_motors_s,
            not_alive_after_s=not_alive_after_s, authenticator=authenticator,
            limits=limits)
        self._lock = threading.RLock()  # the session, the waiters, the socket
        self._close_lock = threading.Lock()  # serialises stop_client
        self._waiters: dict[int, _Waiter] = {}
        self._link = UdpTransport(host, port)
        self._thread: threading.Thread | None = None
        self._loop_ident: int | None = None
        self._stopping = threading.Event()
        self._loop_done = threading.Event()
        self._loop_done.set()
        self._streams = StreamStore()
        self._safety_stopped: SafetyEvent | None = None
        self._control_lost: SafetyEvent | None = None
        self._slaves: SlavesDescription | None = None
        self._started: dict[int, MotorStart] = {}
        #: motors a per-arm safety stop (ARM_STOPPED) took out since the last start
        self._arm_stopped: dict[int, SafetyEvent] = {}
        #: motors whose brakes a RELEASE_BRAKES was sent for since the server last
        #: acknowledged them engaged (see :attr:`brakes_maybe_released`)
        self._maybe_released: set[int] = set()
        self._ref_template: Records = np.zeros(0, dtype=MOTOR_REF_DTYPE)
        self._ref_rows: dict[int, int] = {}
        self.loop_error: BaseException | None = None  #: why the receive thread died
        self._keepalive_seq: int | None = None
        self._rtt_s: float | None = None

    # -- properties ------------------------------------------------------------------

    @property
    def state(self) -> ClientState:
        """The client state (figure 5)."""
        with self._lock:
            return self._session.state

    @property
    def motion_limits(self) -> MotionLimits:
        """The limits every motion command is checked against before it is sent (see
        the constructor); plan a move with :meth:`MotionLimits.check_move` on it.

        :raises ConfigError: the default robot configuration cannot be read.
        """
        limits = self._motion_limits
        if not isinstance(limits, MotionLimits):
            limits = self._motion_limits = (MotionLimits.default() if limits is None
                                            else limits())
        return limits

    @property
    def alive(self) -> bool:
        """Connected and a server status arrived within ``not_alive_after_s``."""
        return self.state not in (ClientState.IDLE, ClientState.NOT_ALIVE)

    @property
    def period_s(self) -> float:
        """The client period (sent in CONNECT; SET_PERIOD after)."""
        return self._period_s

    @property
    def session_id(self) -> int:
        """The session id the server gave (0 when not connected)."""
        with self._lock:
            return self._session.session_id

    @property
    def server_info(self) -> ConnectReply | None:
        """What the server said in its CONNECT ACK (None when not connected)."""
        with self._lock:
            return self._session.server

    @property
    def slaves(self) -> SlavesDescription | None:
        """The last :meth:`retrieve_slave_info` answer."""
        return self._slaves

    @property
    def started_motors(self) -> Mapping[int, MotorStart]:
        """The motors started (and how), as acknowledged by the server (a copy)."""
        with self._lock:
            return dict(self._started)

    @property
    def arm_stops(self) -> Mapping[int, SafetyEvent]:
        """Arm -> the ARM_STOPPED safety event of each arm a per-arm safety stop
        (``safety.scope: arm``) stopped since the motors were started (a copy). Its motors
        left :attr:`started_motors`; the other arms run on (state MOTORS_CONTROLLED)."""
        with self._lock:
            return {ev.arm: ev for ev in self._arm_stopped.values()}

    @property
    def brakes_maybe_released(self) -> frozenset[int]:
        """Motors whose brakes may be released, from acknowledged state only: a
        RELEASE_BRAKES (or a reference with the aux op BRAKE_RELEASE) was sent for them
        (ACKed or not: a lost ACK may hide a release) and no ACK of ENGAGE_BRAKES,
        START_MOTORS or STOP_MOTORS for them, nor a safety recovery, came since.
        Telemetry is not used: a sample can predate the release."""
        with self._lock:
            return frozenset(self._maybe_released)

    @property
    def rtt_s(self) -> float | None:
        """The last PING round-trip time (keep-alives included), or None."""
        return self._rtt_s

    @property
    def stats(self) -> DecodeStats:
        """Datagrams from the server rejected by the decoder/session, by category."""
        return self._session.stats

    @property
    def running(self) -> bool:
        """The receive thread (:meth:`run`) is running."""
        return not self._loop_done.is_set()

    @property
    def control_lost(self) -> SafetyEvent | None:
        """The CONTROL_TAKEN_OVER notice if another client took control of the robot
        since this one connected (the session has ended), else None."""
        with self._lock:
            return self._control_lost

    @property
    def last_safety_event(self) -> SafetyEvent | None:
        """The last SAFETY_EVENT received (None: none yet)."""
        return self._streams.safety_event

    @property
    def send_errors(self) -> int:
        """Datagrams that could not be sent (full buffer, ICMP refused); the session
        retries commands, a reference stays lost."""
        return self._link.send_errors

    @property
    def receive_drops(self) -> int | None:
        """Datagrams the kernel dropped for this client's socket because the receive
        thread did not read them in time (Linux; None elsewhere or when not connected)."""
        return self._link.kernel_drops()

    @property
    def handler_errors(self) -> int:
        """Handler calls that raised (logged)."""
        return self._streams.handler_errors

    # -- accessors (thread-safe) -----------------------------------------------------

    def motor_status(self) -> Telemetry | None:
        """The latest MOTOR_STATUS (records of ``MOTOR_STATUS_DTYPE``), or None."""
        return self._latest(MessageType.MOTOR_STATUS)

    def motor(self, motor_id: int) -> MotorStatusRecord | None:
        """The latest status of one motor, or None (no telemetry yet, or not in it)."""
        t = self._latest(MessageType.MOTOR_STATUS)
        if t is None:
            return None
        rows = t.records[t.records["motor_id"] == motor_id]
        if len(rows) == 0:
            return None
        return MotorStatus(t.cycle, rows[:1]).motors()[0]

    def ft6(self) -> Telemetry | None:
        """The latest FT6_STATUS (records of ``FT6_DTYPE``), or None."""
        return self._latest(MessageType.FT6_STATUS)

    def imu(self) -> Telemetry | None:
        """The latest IMU_STATUS (records of ``IMU_DTYPE``), or None."""
        return self._latest(MessageType.IMU_STATUS)

    def power(self) -> Telemetry | None:
        """The latest POWER_STATUS (records of ``POWER_DTYPE``), or None."""
        return self._latest(MessageType.POWER_STATUS)

    def server_status(self) -> ServerStatus | None:
        """The latest periodic SERVER_STATUS, or None (see also :meth:`get_server_status`)."""
        return self._streams.server_status

    def _latest(self, msg_type: MessageType) -> Telemetry | None:
        return self._streams.latest(msg_type)

    # -- handlers --------------------------------------------------------------------

    def register_handler(self, message_type: HandlerKey, callback: Handler) -> None:
        """Call ``callback(event)`` for every message of a stream or every event of a class.

        ``message_type`` is a stream type (``MessageType.MOTOR_STATUS``, ``FT6_STATUS``,
        ``IMU_STATUS``, ``POWER_STATUS``, ``SERVER_STATUS``, ``SAFETY_EVENT``; the callback
        gets the :class:`~marmctl.protocol.session.TelemetryReceived`,
        :class:`~marmctl.protocol.session.StatusReceived` or
        :class:`~marmctl.protocol.session.SafetyEventReceived`) or an event class of
        :mod:`marmctl.protocol.session` (``StateChanged``, ``NotAlive``, ``Alive``,
        ``Rejected``, ``ReplyReceived``, ``CommandFailed``, ``TelemetryReceived``: all
        telemetry). Several callbacks per key are called in registration order.

        Callbacks run in the receive thread (``StateChanged`` caused by
        :meth:`feed_motors` or :meth:`stop_client` runs in the caller's thread): keep them
        short, never block, never call a blocking command (``RuntimeError``). A callback
        that raises is logged and counted (:attr:`handler_errors`); the thread goes on.

        :raises ValueError: ``message_type`` is not a stream type or an event class.
        """
        self._streams.register(message_type, callback)

    def unregister_handler(self, message_type: HandlerKey, callback: Handler) -> bool:
        """Remove a callback registered for ``message_type``; False if it was not."""
        return self._streams.unregister(message_type, callback)

    # -- lifecycle -------------------------------------------------------------------

    @staticmethod
    def _check_period(period_s: float) -> None:
        if not (isinstance(period_s, (int, float)) and math.isfinite(period_s)
                and period_s > 0):
            raise ValueError(f"period_s must be a positive number of seconds, "
                             f"got {period_s!r}")

    def set_period(self, period_s: float, *, timeout_s: float | None = None) -> None:
        """Set the client period (the paper sets it before ``connect``).

        Before :meth:`connect` it only sets the period CONNECT will carry; once connected
        it sends SET_PERIOD (not allowed while references are streamed:
        MOTORS_CONTROLLED). The server allows 2.0-4.44 ms (225-500 Hz).

        :raises ValueError: ``period_s`` is not a positive number.
        :raises CommandRejected: OUT_OF_RANGE (outside the server's range), WRONG_STATE.
        :raises CommandTimeout: no reply after every attempt.
        :raises NotAliveError: the server is not alive.
        :raises IllegalTransition: not allowed in the client state (MOTORS_CONTROLLED).
        """
        self._check_period(period_s)
        if self.state == ClientState.IDLE:
            self._period_s = float(period_s)
            return
        self._command(SetPeriod(float(period_s)), timeout_s)

    def run(self, *, block: bool = False) -> None:
        """Start the receive loop (the paper's ``run``).

        :meth:`connect` calls it for you. ``block=False`` (default) starts it in a daemon
        thread and returns; ``block=True`` runs it in the calling thread until
        :meth:`stop_client` is called from another thread. Calling it while the loop
        runs does nothing.

        :raises OSError: the socket could not be created (bad host name, ...).
        """
        with self._lock:
            if self.running:
                return
            self._link.open()
            self._stopping.clear()
            self._loop_done.clear()
            if block:
                self._thread = threading.current_thread()
            else:
                self._thread = threading.Thread(target=self._loop, name="marmctl-client-rx",
                                                daemon=True)
                self._thread.start()
                return
        self._loop()

    def connect(self, period_s: float | None = None, *, takeover: bool = False,
                timeout_s: float | None = None) -> ConnectReply:
        """CONNECT: become the controlling client (starts the receive thread first).

        With ``takeover=True`` the request is a TAKEOVER: when another client controls
        the robot and its motors are not started, this client replaces it (it is told,
        and its session ends; the server logs it). While that client's motors run, the
        takeover is refused (``CommandRejected`` WRONG_STATE, naming it).

        :param period_s: the period to use (default: :attr:`period_s`, see
            :meth:`set_period`).
        :param takeover: take control from the current controller, if any.
        :returns: the server's answer: session id, server version, the period in force,
            the allowed period range and the status period.
        :raises CommandRejected: BUSY (another client controls the robot; see
            ``takeover``), WRONG_STATE / IN_PROGRESS (takeover refused: motors running,
            a command of the controller in progress), NOT_ALLOWED (takeovers refused by
            the server, or an observer asking for one: see :meth:`take_control`),
            OUT_OF_RANGE (period), UNSUPPORTED_VERSION.
        :raises CommandTimeout: no reply after every attempt (no server there?).
        :raises IllegalTransition: already connected.
        :raises OSError: the socket could not be created.
        """
        if period_s is not None:
            self._check_period(period_s)
            period = float(period_s)
        else:
            period = self._period_s
        if takeover and self.role == Role.OBSERVER:
            raise CommandRejected(MessageType.TAKEOVER, Status.NOT_ALLOWED,
                                  "an observer connects as an observer; connect, then "
                                  "take_control() to become the controller")
        self.run()
        with self._lock:
            s = self._session
            body: Connect | Takeover = (
                Takeover(period, s.client_name, s.client_version) if takeover
                else Connect(period, s.client_name, s.client_version, self.role))
        reply = self._command(body, timeout_s)
        data = reply.data
        assert isinstance(data, ConnectReply)
        self._period_s = data.period_s
        return data

    def take_control(self, period_s: float | None = None, *,
                     timeout_s: float | None = None) -> ConnectReply:
        """TAKEOVER: become the controller of the robot.

        From an observer client (connected with ``role="observer"``): its observer
        session becomes the controlling one (:attr:`role` is then ``CONTROLLER``). From a
        client that is not connected: :meth:`connect` with ``takeover=True``. Refused
        while the current controller's motors are started or controlled.

        :raises CommandRejected: WRONG_STATE (motors running), IN_PROGRESS, NOT_ALLOWED
            (the server refuses takeovers, or this client already is the controller).
        :raises CommandTimeout: no reply after every attempt.
        """
        with self._lock:
            state = self._session.state
        if state == ClientState.IDLE:
            role = self.role
            self.role = self._session.role = Role.CONTROLLER
            try:
                return self.connect(period_s, takeover=True, timeout_s=timeout_s)
            except BaseException:
                self.role = self._session.role = role
                raise
        if self.role != Role.OBSERVER:
            raise CommandRejected(MessageType.TAKEOVER, Status.NOT_ALLOWED,
                                  "this client already is the controller")
        period = self._period_s if period_s is None else float(period_s)
        self._check_period(period)
        with self._lock:
            s = self._session
            body = Takeover(period, s.client_name, s.client_version)
        reply = self._command(body, timeout_s)
        data = reply.data
        assert isinstance(data, ConnectReply)
        self.role = Role(data.role)
        self._period_s = data.period_s
        return data

    def stop_client(self, *, timeout_s: float | None = None) -> None:
        """Disconnect, stop the receive thread and close the socket (safe to call again).

        If connected, DISCONNECT is sent first and its reply awaited (``timeout_s`` per
        attempt; when the server is not alive, 0.2 s): on DISCONNECT the server stops the
        motors safely (brakes engaged, actuators idle) if they were still running. A
        failed DISCONNECT (timeout, NACK) is logged, not raised: the session is abandoned
        locally either way. Commands still waiting fail with ``CommandError``. The client
        may :meth:`connect` again afterwards.

        :raises RuntimeError: called from a handler (the receive thread).
        """
        self._not_in_loop("stop_client")
        with self._close_lock:
            state = self.state
            if state != ClientState.IDLE and self.running:
                if timeout_s is None and state == ClientState.NOT_ALIVE:
                    timeout_s = 0.2
                try:
                    self._command(Disconnect(), timeout_s)
                except (CommandError, ProtocolError) as exc:
                    log.warning("stop_client: DISCONNECT failed: %s", exc)
            self._stop_loop()
            with self._lock:
                events: list[Event] = []
                if self._session.state != ClientState.IDLE or self._session.pending:
                    events = list(self._session.reset())
                self._complete(events)
                self._link.close()
            self._streams.dispatch(events, time.monotonic())
            self._fail_waiters("the client was stopped")

    def __enter__(self) -> MarmClient:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop_client()

    def __repr__(self) -> str:
        return (f"MarmClient({self.host!r}, {self.port}, state={self.state.name}, "
                f"role={self.role.name})")

    # -- commands --------------------------------------------------------------------

    def retrieve_slave_info(self, *, timeout_s: float | None = None) -> SlavesDescription:
        """GET_SLAVES_DESCRIPTION: the slaves on the bus (Slaves Mapped; telemetry starts).

        :raises CommandRejected: the server refused (see the status and reason).
        :raises CommandTimeout: no reply after every attempt.
        :raises NotAliveError: the server is not alive.
        :raises IllegalTransition: not connected.
        """
        data = self._command(GetSlavesDescription(), timeout_s).data
        assert isinstance(data, SlavesDescription)
        self._slaves = data
        return data

    def start_motors(self, motors: Sequence[MotorStart] | Mapping[int, StartSpec], *,
                     timeout_s: float | None = None) -> None:
        """START_MOTORS: start the motor controllers.

        ``motors`` is a sequence of :class:`MotorStart`, or a mapping ``{id: mode}``
        (gains from :data:`DEFAULT_GAINS`) / ``{id: (mode, gains)}``. The reply wait is
        ``timeout_s`` (default: the client's) +1 s per 10 motors per attempt. The modes
        and gains are remembered for the :meth:`feed_motors` mapping shorthand.

        :raises MessageError: a bad mode, gains or id (nothing is sent).
        :raises MotionRefused: gains outside the EDS limits of 0x2002 or the mode's
            meaning (:attr:`motion_limits`; nothing is sent).
        :raises CommandRejected: UNKNOWN_MOTOR, OUT_OF_RANGE (gains), WRONG_STATE, ...
        :raises CommandTimeout: no reply after every attempt.
        :raises NotAliveError: the server is not alive.
        :raises IllegalTransition: not allowed in the client state (Slaves Mapped or
            Motors Stopped only).
        """
        starts = self._motor_starts(motors)
        self.motion_limits.check_gains(((m.motor_id, m.control_mode, m.gains)
                                        for m in starts), "start_motors")
        self._command(StartMotors(starts), timeout_s)

    def stop_motors(self, ids: Iterable[int] | None = None, *,
                    timeout_s: float | None = None) -> None:
        """STOP_MOTORS: stop motor controllers (``None``: every started motor).

        Engage the brakes first (:meth:`engage_brakes`), as in figure 6.

        :raises MessageError: bad ids.
        :raises CommandRejected: the server refused.
        :raises CommandTimeout: no reply after every attempt.
        :raises NotAliveError: the server is not alive.
        :raises IllegalTransition: motors not started.
        """
        self._command(StopMotors(_ids(ids, "stop_motors")), timeout_s)

    def release_brakes(self, ids: Iterable[int] | None = None, *,
                       timeout_s: float | None = None) -> None:
        """RELEASE_BRAKES; the ACK comes once every brake status reads RELEASED, and
        :meth:`motor` shows it when this returns.

        :raises MessageError: bad ids.
        :raises MotionRefused: a motor started in IDLE mode (no torque: its joint would
            fall; nothing is sent).
        :raises CommandRejected: TIMEOUT (a brake did not confirm), WRONG_STATE, ...
        :raises CommandTimeout: no reply after every attempt.
        :raises NotAliveError: the server is not alive.
        :raises IllegalTransition: motors not started.
        """
        wanted = _ids(ids, "release_brakes")
        modes = {i: m.control_mode for i, m in self._started.items()}
        self.motion_limits.check_brake_release(modes, wanted or modes)
        self._command(ReleaseBrakes(wanted), timeout_s)

    def engage_brakes(self, ids: Iterable[int] | None = None, *,
                      timeout_s: float | None = None) -> None:
        """ENGAGE_BRAKES; the ACK comes once every brake status reads ENGAGED, and
        :meth:`motor` shows it when this returns.

        :raises MessageError: bad ids.
        :raises CommandRejected: TIMEOUT (a brake did not confirm), WRONG_STATE, ...
        :raises CommandTimeout: no reply after every attempt.
        :raises NotAliveError: the server is not alive.
        :raises IllegalTransition: not allowed in the client state.
        """
        self._command(EngageBrakes(_ids(ids, "engage_brakes")), timeout_s)

    def reset_faults(self, ids: Iterable[int] | None = None, *,
                     timeout_s: float | None = None) -> None:
        """RESET_FAULTS: a CiA 402 fault reset (rising edge of controlword bit 7) of
        drives (``None``: every drive); the ACK comes once their fault bits and the
        FAULT state are gone. Refused while motors run (stop them first).

        :raises MessageError: bad ids.
        :raises CommandRejected: TIMEOUT (a fault is still there: its cause is present;
            the reason names each drive and its fault bits), UNKNOWN_MOTOR, WRONG_STATE.
        :raises CommandTimeout: no reply after every attempt.
        :raises NotAliveError: the server is not alive.
        :raises IllegalTransition: not allowed in the client state (Slaves Mapped and
            Motors Stopped only).
        """
        self._command(ResetFaults(_ids(ids, "reset_faults")), timeout_s)

    def set_gains(self, gains: Mapping[int, Sequence[float]] | Sequence[MotorGains], *,
                  timeout_s: float | None = None) -> None:
        """SET_GAINS: new controller gains (5 per motor) for started motors.

        :raises MessageError: not 5 finite gains, bad ids.
        :raises MotionRefused: gains outside the EDS limits of 0x2002 or the meaning of
            the motor's mode (nothing is sent).
        :raises CommandRejected: OUT_OF_RANGE, UNKNOWN_MOTOR, WRONG_STATE, ...
        :raises CommandTimeout: no reply after every attempt.
        :raises NotAliveError: the server is not alive.
        :raises IllegalTransition: motors not started.
        """
        if isinstance(gains, Mapping):
            items = tuple(MotorGains(int(i), _gains(g, f"set_gains: motor {i}"))
                          for i, g in gains.items())
        else:
            items = tuple(gains)
            if not all(isinstance(g, MotorGains) for g in items):
                raise MessageError("set_gains: give {id: gains} or a sequence of MotorGains")
        if not items:
            raise MessageError("set_gains: no motors given")
        _ids([g.motor_id for g in items], "set_gains")
        started = self._started
        self.motion_limits.check_gains(
            ((g.motor_id, started[g.motor_id].control_mode if g.motor_id in started
              else ControlMode.IDLE, g.gains) for g in items), "set_gains")
        self._command(SetGains(items), timeout_s)

    @overload
    def read_sdo(self, node: int, obj: SdoObject, /, *,
                 timeout_s: float | None = ..., data_type: str | None = ...) -> SdoValue: ...

    @overload
    def read_sdo(self, node: int, obj: SdoObject, obj2: SdoObject, /, *objects: SdoObject,
                 timeout_s: float | None = ..., data_type: str | None = ...
                 ) -> tuple[SdoValue, ...]: ...

    def read_sdo(self, node: int, *objects: SdoObject, timeout_s: float | None = None,
                 data_type: str | None = None) -> SdoValue | tuple[SdoValue, ...]:
        """SDO_READ of one node: one object -> its value; several -> a tuple of values.

        Objects are EDS names (``"gains.gain_1"``), ``"0x2011:2"``, an index (``0x6041``)
        or ``(index, sub)``. Allowed in every connected state. For several nodes or the
        resolved index/sub, use :meth:`sdo_read_many`. ``data_type`` (``u8``, ``u16``,
        ``u32``, ``i8``, ``i16``, ``i32``, ``f32``, ``str``, ``hex``, ...: the keys of
        :data:`marmctl.od.tables.RAW_TYPES`) also reaches objects the EDS lacks; the
        device answers.

        :raises MessageError: no object, a malformed one, or an unknown ``data_type``.
        :raises SdoAbortError: the device aborted (``.code``, ``.text``, ``.node_id``).
        :raises CommandRejected: UNKNOWN_MOTOR (no such node), ...
        :raises CommandTimeout: no reply after every attempt.
        :raises NotAliveError: the server is not alive.
        """
        if not objects:
            raise MessageError("read_sdo: name at least one object")
        type_name = _sdo_type(data_type)
        results = self.sdo_read_many([SdoKey(node, _obj_name(o), type_name) for o in objects],
                                     timeout_s=timeout_s)
        values = tuple(r.value for r in results)
        if any(v is None for v in values):  # an abort is a NACK; this is a server bug
            raise CommandError("read_sdo: the server returned no value", command=int(
                MessageType.SDO_READ))
        out: tuple[SdoValue, ...] = tuple(v for v in values if v is not None)
        return out[0] if len(objects) == 1 else out

    def sdo_read_many(self, keys: Sequence[SdoKey], *,
                      timeout_s: float | None = None) -> tuple[SdoResult, ...]:
        """SDO_READ of several objects, possibly of several nodes, in one request.

        :raises SdoAbortError: a device aborted.
        :raises CommandRejected: the server refused.
        :raises CommandTimeout: no reply after every attempt.
        :raises NotAliveError: the server is not alive.
        :raises MessageError: no keys, or too many (64).
        """
        data = self._command(SdoRead(tuple(keys)), timeout_s).data
        assert isinstance(data, SdoReadReply)
        return data.results

    def write_sdo(self, node: int, values: Mapping[SdoObject, SdoValue], *,
                  timeout_s: float | None = None, data_type: str | None = None
                  ) -> tuple[SdoResult, ...]:
        """SDO_WRITE ``{object: value}`` to one node, in order (stops at the first abort).

        Allowed only before the operative states or in Motors Stopped (figure 5).
        ``data_type`` as in :meth:`read_sdo`: an object outside the EDS is written with
        that type, without EDS checks.

        :raises MessageError: no value, a malformed object, NaN/inf, an unknown
            ``data_type``.
        :raises SdoAbortError: the device aborted (read-only, out of range, ...).
        :raises CommandRejected: WRONG_STATE, UNKNOWN_MOTOR, ...
        :raises CommandTimeout: no reply after every attempt.
        :raises NotAliveError: the server is not alive.
        :raises IllegalTransition: not allowed in the client state (motors started).
        """
        if not values:
            raise MessageError("write_sdo: give at least one {object: value}")
        type_name = _sdo_type(data_type)
        return self.sdo_write_many([SdoAssignment(node, _obj_name(o), v, type_name)
                                    for o, v in values.items()], timeout_s=timeout_s)

    def sdo_write_many(self, assignments: Sequence[SdoAssignment], *,
                       timeout_s: float | None = None) -> tuple[SdoResult, ...]:
        """SDO_WRITE of several objects, possibly of several nodes, in order.

        :raises SdoAbortError: a device aborted (the writes before it were done).
        :raises CommandRejected: the server refused.
        :raises CommandTimeout: no reply after every attempt.
        :raises NotAliveError: the server is not alive.
        :raises IllegalTransition: not allowed in the client state.
        :raises MessageError: no assignments, too many (64), NaN/inf.
        """
        data = self._command(SdoWrite(tuple(assignments)), timeout_s).data
        assert isinstance(data, SdoWriteReply)
        return data.results

    def sdo_info(self, node: int, *, timeout_s: float | None = None) -> SdoInfoReply:
        """SDO_INFO: the object dictionary of one node (names, types, access, limits).

        :raises CommandRejected: UNKNOWN_MOTOR, ...
        :raises CommandTimeout: no reply after every attempt.
        :raises NotAliveError: the server is not alive.
        :raises MessageError: ``node`` outside 1..127.
        """
        data = self._command(SdoInfo(node), timeout_s).data
        assert isinstance(data, SdoInfoReply)
        return data

    def ping(self, *, timeout_s: float | None = None) -> float:
        """PING: the round-trip time in seconds (from the last transmission).

        Allowed when not alive too (a liveness probe).

        :raises CommandTimeout: no reply after every attempt.
        :raises IllegalTransition: not connected.
        """
        return self._command_event(Ping(), timeout_s).rtt_s

    def get_server_status(self, *, timeout_s: float | None = None) -> ServerStatus:
        """GET_SERVER_STATUS: one server status now (state, rates, counters).

        :raises CommandTimeout: no reply after every attempt.
        :raises IllegalTransition: not connected.
        """
        data = self._command(GetServerStatus(), timeout_s).data
        assert isinstance(data, ServerStatus)
        return data

    def set_leds(self, ids: Iterable[int] | None, on: bool, *,
                 timeout_s: float | None = None) -> None:
        """SET_LEDS: switch LEDs of nodes on or off (``None``: every drive).

        :raises MessageError: bad ids.
        :raises CommandRejected: UNKNOWN_MOTOR, ...
        :raises CommandTimeout: no reply after every attempt.
        :raises NotAliveError: the server is not alive.
        """
        self._command(SetLeds(_ids(ids, "set_leds"), bool(on)), timeout_s)

    def quit_server(self, *, timeout_s: float | None = None) -> None:
        """QUIT_SERVER: ask the server process to exit (the session ends: state IDLE).

        Refused while motors are on, and unless the server was started allowing it.

        :raises CommandRejected: NOT_ALLOWED (no quit flag), WRONG_STATE.
        :raises CommandTimeout: no reply after every attempt.
        :raises NotAliveError: the server is not alive.
        :raises IllegalTransition: not allowed in the client state (motors on).
        """
        self._command(QuitServer(), timeout_s)

    def inject_fault(self, node: int, fault: FaultKind | str, *, clear: bool = False,
                     delta_degC: float = 0.0, code: int = 0,
                     timeout_s: float | None = None) -> None:
        """INJECT_FAULT (simulator only): inject, or with ``clear`` undo, a fault of the
        server's embedded emulated MARM; ACKed once the fault is in force.

        :param fault: a :class:`~marmctl.protocol.messages.FaultKind` (or its name,
            ``"node_lost"``).
        :param delta_degC: OVER_TEMPERATURE: the rise.
        :param code: EMCY: the error code; SDO_TIMEOUT: the object index.
        :raises ValueError: an unknown fault name.
        :raises CommandRejected: NOT_ALLOWED (a real bus, or no embedded emulator),
            UNKNOWN_MOTOR (no such node), OUT_OF_RANGE (the fault does not fit the node).
        :raises CommandTimeout: no reply after every attempt.
        """
        if isinstance(fault, str):
            try:
                kind = FaultKind[fault.upper()]
            except KeyError:
                raise ValueError(f"unknown fault {fault!r} (faults: "
                                 f"{', '.join(f.name.lower() for f in FaultKind)})") from None
        else:
            kind = FaultKind(fault)
        self._command(InjectFault(int(node), kind, bool(clear), float(delta_degC),
                                  int(code)), timeout_s)

    # -- references ------------------------------------------------------------------

    def feed_motors(self, refs: Mapping[int, float] | Sequence[MotorRef] | Records,
                    flag: RefFlag = RefFlag.MULTI_REF) -> None:
        """Stream one SET_MOTOR_REFS (no reply; never waits for the network).

        ``refs`` is one of:

        * ``{motor_id: position_rad}`` — the shorthand: control mode and gains are those
          the motor was started with (:meth:`start_motors` / :meth:`set_gains`);
        * a sequence of :class:`MotorRef` (every field explicit);
        * a numpy array of ``MOTOR_REF_DTYPE`` records (the fastest, e.g. from
          :func:`~marmctl.protocol.messages.make_records`).

        ``flag`` MULTI_REF for continuous control (Motors Started -> Motors Controlled),
        LAST_REF for the last reference of a motion (back to Motors Started; sent
        :attr:`last_ref_copies` times, see the constructor). Call it at
        the period (:class:`~marmctl.client.rate.Rate`): the server's rate monitor stops
        the robot when the mean reference period leaves 2.0-4.44 ms, and its comm-break
        watchdog when references stop while Motors Controlled.

        :raises SafetyStop: the server stopped the robot (a safety event with recovery,
            or its status says the motors this client started are stopped) since the
            motors were started, or ``refs`` name only motors of arms a per-arm safety
            stop stopped (:attr:`arm_stops`; those are left out of a message that names
            others too); start them again.
        :raises NotAliveError: the server is not alive.
        :raises IllegalTransition: references are not allowed in the client state
            (allowed in Motors Started and Motors Controlled).
        :raises MessageError: a bad flag, a motor that was not started (shorthand),
            repeated ids, NaN/inf, a wrong record layout (nothing is sent).
        :raises MotionRefused: a position past a joint limit, a velocity above its limit
            or gains outside their limits (:attr:`motion_limits`; nothing is sent).
        :raises CommandRejected: the client is an observer (NOT_ALLOWED).
        """
        cmd = MessageType.SET_MOTOR_REFS
        self._check_role(cmd)
        if flag not in (RefFlag.MULTI_REF, RefFlag.LAST_REF):
            raise MessageError(f"feed_motors: flag must be RefFlag.MULTI_REF or "
                               f"RefFlag.LAST_REF, got {flag!r}")
        flag = RefFlag(flag)
        with self._lock:
            stopped = self._safety_stopped
            if stopped is not None:
                raise SafetyStop(stopped.detail or stopped.cause.name, stopped.cause,
                                 command=cmd)
            if self._arm_stopped:
                refs = self._without_arm_stopped(refs, cmd)
            old = self._session.state
            event = ClientEvent.REFS_MULTI if flag == RefFlag.MULTI_REF else \
                ClientEvent.REFS_LAST
            if (old, event) not in CLIENT_TABLE:  # the state first, then the refs
                if old == ClientState.NOT_ALIVE:
                    raise NotAliveError(f"feed_motors: the server is not alive (no status "
                                        f"for {self._session.not_alive_after_s:.1f} s)",
                                        command=cmd)
                if old == ClientState.MOTORS_STOPPED and self._started:
                    # stopped by the server, not by us: its SAFETY_EVENT was lost (UDP)
                    raise SafetyStop("the server stopped the motors (its safety event was "
                                     "not received; `marmctl status` shows it); start "
                                     "them again", None, command=cmd)
                transition(CLIENT_TABLE, old, event)  # raises IllegalTransition
            message = self._refs_message(refs, flag)
            self.motion_limits.check_records(message.records)
            data = self._session.send_references(message, time.monotonic())
            aux = message.records["aux_op"]
            if aux.any():  # a brake released by a reference's aux op (not acknowledged)
                released = message.records["motor_id"][aux == int(AuxOp.BRAKE_RELEASE)]
                self._maybe_released.update(int(i) for i in released)
            new = self._session.state
            for _ in range(self.last_ref_copies if flag == RefFlag.LAST_REF else 1):
                self._link.send(data)
        if new != old:
            self._streams.dispatch([StateChanged(old, new, event)], time.monotonic())

    def _without_arm_stopped(self, refs: Mapping[int, float] | Sequence[MotorRef] | Records,
                             cmd: MessageType
                             ) -> Mapping[int, float] | Sequence[MotorRef] | Records:
        """``refs`` without the motors of the arms a per-arm safety stop stopped (the
        server leaves them out too); SafetyStop when nothing else is left."""
        stopped = self._arm_stopped
        if isinstance(refs, np.ndarray):
            if not (refs.dtype.names and "motor_id" in refs.dtype.names):
                return refs  # the layout check refuses it
            kept_rec = refs[~np.isin(refs["motor_id"], list(stopped))]
            kept: Mapping[int, float] | Sequence[MotorRef] | Records = kept_rec
            first = None if len(kept_rec) or not len(refs) else int(refs["motor_id"][0])
        elif isinstance(refs, Mapping):
            kept = {i: q for i, q in refs.items() if i not in stopped}
            first = next(iter(refs)) if refs and not kept else None
        else:
            items = list(refs)
            kept = [r for r in items if getattr(r, "motor_id", None) not in stopped]
            first = items[0].motor_id if items and not kept else None
        if first is not None:
            ev = stopped[first]
            raise SafetyStop(f"motor {first}: arm {ev.arm} was stopped by a safety stop "
                             f"({ev.detail or ev.cause.name}); stop the motors and start "
                             "them again to use it", ev.cause, command=cmd)
        return kept

    def _refs_message(self, refs: Mapping[int, float] | Sequence[MotorRef] | Records,
                      flag: RefFlag) -> SetMotorRefs:
        if isinstance(refs, np.ndarray):
            if refs.dtype != MOTOR_REF_DTYPE:
                raise MessageError(f"feed_motors: records must have MOTOR_REF_DTYPE, "
                                   f"got {refs.dtype}")
            return SetMotorRefs(flag, refs)
        if isinstance(refs, Mapping):
            if not refs:
                raise MessageError("feed_motors: no references given")
            try:
                rows = [self._ref_rows[i] for i in refs]
            except KeyError as exc:
                started = ", ".join(str(i) for i in sorted(self._ref_rows)) or "none"
                raise MessageError(f"feed_motors: motor {exc.args[0]!r} was not started "
                                   f"(started: {started}); the {{id: position}} "
                                   "shorthand needs start_motors first") from None
            rec = self._ref_template[rows]
            try:
                rec["position_ref_rad"] = list(refs.values())
            except (TypeError, ValueError):
                raise MessageError(f"feed_motors: positions must be numbers, got "
                                   f"{list(refs.values())!r}") from None
            return SetMotorRefs(flag, rec)
        items = list(refs)
        if not items or not all(isinstance(r, MotorRef) for r in items):
            raise MessageError("feed_motors: give {id: position}, a sequence of MotorRef or "
                               "MOTOR_REF_DTYPE records")
        return SetMotorRefs.build(flag, items)

    # -- internals: commands ---------------------------------------------------------

    def _not_in_loop(self, what: str) -> None:
        if self._loop_ident is not None and threading.get_ident() == self._loop_ident:
            raise RuntimeError(f"{what} cannot be called from a handler (the receive "
                               "thread would wait for a reply only it can process)")

    def _check_role(self, cmd: MessageType) -> None:
        if self.role == Role.OBSERVER and cmd not in _OBSERVER_COMMANDS:
            raise CommandRejected(cmd, Status.NOT_ALLOWED,
                                  f"an observer may not send {cmd.name}: it watches and "
                                  "reads (slaves, SDO reads); commands that move or write "
                                  "need control")
        lost = self._control_lost
        if lost is not None and cmd not in _SESSION_OPENERS:
            raise CommandRejected(cmd, Status.NOT_CONTROLLER,
                                  f"{lost.detail}; connect again (takeover=True) to take "
                                  "control back")

    def _command(self, body: RequestBody, timeout_s: float | None) -> Reply:
        return self._command_event(body, timeout_s).reply

    def _command_event(self, body: RequestBody, timeout_s: float | None) -> ReplyReceived:
        cmd = body.MSG_TYPE
        self._not_in_loop(cmd.name.lower())
        self._check_role(cmd)
        if timeout_s is not None and not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
        waiter = _Waiter(body, threading.Event())
        with self._lock:
            if not self.running:
                # no receive thread: nothing would ever complete the command
                state = self._session.state
                if state == ClientState.IDLE:  # IllegalTransition (allowed: ...)
                    transition(CLIENT_TABLE, state, ClientEvent(cmd.value))
                raise CommandError(f"{cmd.name}: the client is not running (connect() "
                                   "first)", command=cmd)
            sent = self._session.request(body, time.monotonic(), timeout_s=timeout_s)
            if isinstance(body, ReleaseBrakes):  # released once sent, whatever the reply
                self._maybe_released.update(body.motor_ids or self._started)
            self._waiters[sent.seq] = waiter
            self._link.send(sent.data)
        self._link.wake()
        log.debug("%s seq %d sent", cmd.name, sent.seq)
        per_attempt = timeout_s if timeout_s is not None else self._session.reply_timeout_s
        if timeout_s is None and isinstance(body, StartMotors):
            per_attempt += self._session.start_timeout_per_10_motors_s * math.ceil(
                len(body.motors) / 10)
        backstop = per_attempt * self._session.attempts + 2.0
        if not waiter.done.wait(backstop):
            # the receive thread should have reported a timeout long ago
            with self._lock:
                self._waiters.pop(sent.seq, None)
            raise CommandTimeout(cmd, self._session.attempts, backstop, seq=sent.seq)
        outcome = waiter.outcome
        if isinstance(outcome, ReplyReceived):
            return outcome
        assert isinstance(outcome, CommandFailed)
        raise outcome.error

    def _motor_starts(self, motors: Sequence[MotorStart] | Mapping[int, StartSpec]
                      ) -> tuple[MotorStart, ...]:
        out: list[MotorStart] = []
        if isinstance(motors, Mapping):
            for mid, spec in motors.items():
                where = f"start_motors: motor {mid}"
                if isinstance(spec, tuple):
                    if len(spec) != 2:
                        raise MessageError(f"{where}: give a mode or (mode, gains), got "
                                           f"{spec!r}")
                    mode = _mode(spec[0], where)
                    gains = _gains(spec[1], where)
                else:
                    mode = _mode(spec, where)
                    gains = DEFAULT_GAINS.get(mode, _ZERO_GAINS)
                out.append(MotorStart(mid, mode, gains))
        else:
            out = list(motors)
            if not all(isinstance(m, MotorStart) for m in out):
                raise MessageError("start_motors: give {id: mode}, {id: (mode, gains)} or "
                                   "a sequence of MotorStart")
        if not out:
            raise MessageError("start_motors: no motors given")
        _ids([m.motor_id for m in out], "start_motors")
        return tuple(out)

    def _rebuild_ref_template(self) -> None:
        ids = sorted(self._started)
        starts = [self._started[i] for i in ids]
        self._ref_template = make_records(
            MOTOR_REF_DTYPE, len(ids), motor_id=ids,
            control_mode=[int(s.control_mode) for s in starts],
            gains=np.array([s.gains for s in starts], dtype=np.float32).reshape(-1, 5))
        self._ref_template.flags.writeable = False
        self._ref_rows = {i: n for n, i in enumerate(ids)}

    def _on_ack(self, body: RequestBody, reply: Reply) -> None:
        """Client-side bookkeeping of an ACK (under the lock, before the caller wakes)."""
        if isinstance(body, (EngageBrakes, StartMotors, StopMotors)):
            # the server acknowledges these with every listed brake engaged
            ids = getattr(body, "motor_ids", None) or ()
            if isinstance(body, StartMotors):
                ids = tuple(m.motor_id for m in body.motors)
            if ids:
                self._maybe_released.difference_update(ids)
            else:
                self._maybe_released.clear()
        if isinstance(body, (Connect, Takeover)):
            self._safety_stopped = None
            self._control_lost = None
            self._maybe_released.clear()
            self._started.clear()
            self._arm_stopped.clear()
            self._rebuild_ref_template()
        elif isinstance(body, StartMotors):  # the started set is exactly these motors
            self._safety_stopped = None
            self._arm_stopped.clear()
            self._started = {m.motor_id: m for m in body.motors}
            self._rebuild_ref_template()
        elif isinstance(body, StopMotors):
            if body.motor_ids:
                for i in body.motor_ids:
                    self._started.pop(i, None)
            else:
                self._started.clear()
            self._rebuild_ref_template()
        elif isinstance(body, SetGains):
            for g in body.motors:
                s = self._started.get(g.motor_id)
                if s is not None:
                    self._started[g.motor_id] = MotorStart(s.motor_id, s.control_mode,
                                                           g.gains)
            self._rebuild_ref_template()
        elif isinstance(body, SetPeriod):
            self._period_s = body.period_s

    # -- internals: I/O --------------------------------------------------------------

    def _stop_loop(self) -> None:
        t = self._thread
        self._stopping.set()
        self._link.wake()
        if t is not None and self._loop_ident != threading.get_ident():
            if not self._loop_done.wait(5.0):
                log.error("the receive thread did not stop")
            elif t is not threading.current_thread() and t.daemon:
                t.join(timeout=1.0)
        self._thread = None

    def _fail_waiters(self, why: str) -> None:
        with self._lock:
            waiters, self._waiters = self._waiters, {}
        for seq, w in waiters.items():
            cmd = w.body.MSG_TYPE
            w.outcome = CommandFailed(seq, cmd, CommandError(f"{cmd.name}: {why}",
                                                             command=cmd, seq=seq))
            w.done.set()

    def _loop(self) -> None:
        """The receive loop: datagrams -> session -> events; timers at their deadline."""
        link = self._link
        self._loop_ident = threading.get_ident()
        try:
            while not self._stopping.is_set():
                with self._lock:
                    deadline = self._session.next_deadline()
                    keepalive_at = self._keepalive_due()
                if keepalive_at is not None:
                    deadline = keepalive_at if deadline is None else min(deadline,
                                                                         keepalive_at)
                wait = _MAX_WAIT_S
                if deadline is not None:
                    wait = min(wait, max(0.0, deadline - time.monotonic()))
                datagrams = link.receive(wait)
                if self._stopping.is_set():
                    break
                events: list[Event] = []
                now = time.monotonic()
                # one datagram per hold of the lock: a backlog of telemetry decoded in one
                # go would keep feed_motors() and the commands waiting (a waiting thread
                # gets the lock as soon as it is released). Each datagram's outcome is
                # completed in the same hold: a safety event moves the session to
                # MOTORS_STOPPED, and feed_motors() must then find the stop to raise
                # SafetyStop, not an illegal transition. The telemetry is stored before the
                # outcome is completed: the server sends a command's confirming telemetry
                # before its ACK, so the woken caller reads the state the ACK confirms
                store = self._streams.store
                for data in datagrams:
                    with self._lock:
                        received = self._session.receive(data, now)
                        store(received, now)
                        self._complete(received)
                    events.extend(received)
                with self._lock:
                    now = time.monotonic()
                    polled: list[Event] = []
                    for item in self._session.poll(now):
                        if isinstance(item, bytes):
                            link.send(item)  # a retransmission
                        else:
                            polled.append(item)
                    self._keepalive(now)
                    store(polled, now)
                    self._complete(polled)
                events.extend(polled)
                self._streams.notify(events)
        except BaseException as exc:  # a bug: fail every command rather than hang them
            self.loop_error = exc
            log.exception("the receive thread died")
            self._fail_waiters(f"the receive thread died: {exc!r}")
            raise
        finally:
            self._loop_ident = None
            self._loop_done.set()

    def _keepalive_due(self) -> float | None:
        """When the next keep-alive PING is due (under the lock); None: none needed."""
        if self.keepalive_s is None or self._session.session_id == 0:
            return None
        if self._keepalive_seq is not None and \
                self._keepalive_seq in self._session.pending:
            return None  # the last one is still out: one at a time
        return self._link.last_tx + self.keepalive_s

    def _keepalive(self, now: float) -> None:
        """Send a PING when nothing was sent for ``keepalive_s`` (under the lock).

        The server drops a controller that stays silent (1 s while motors run, then the
        safety recovery; 30 s otherwise): an application that is thinking between two
        commands must not lose the robot. Its reply measures :attr:`rtt_s`.
        """
        due = self._keepalive_due()
        if due is None or now < due:
            return
        try:
            sent = self._session.request(Ping(), now, timeout_s=self.keepalive_s)
        except (ProtocolError, CommandError):  # not allowed in this state
            return
        self._keepalive_seq = sent.seq
        self._link.send(sent.data)

    def _complete(self, events: list[Event]) -> None:
        """Hand command outcomes to their waiters (under the lock)."""
        for ev in events:
            if isinstance(ev, (ReplyReceived, CommandFailed)):
                if isinstance(ev, ReplyReceived) and ev.cmd == MessageType.PING:
                    self._rtt_s = ev.rtt_s
                w = self._waiters.pop(ev.seq, None)
                if w is None:
                    continue
                if isinstance(ev, ReplyReceived):
                    try:
                        self._on_ack(w.body, ev.reply)
                    except Exception:  # bookkeeping must never leave a caller hanging
                        log.exception("bookkeeping of %s failed", ev.cmd.name)
                w.outcome = ev
                w.done.set()
            elif isinstance(ev, SafetyEventReceived) and \
                    ev.event.action == SafetyAction.RECOVERY:
                self._safety_stopped = ev.event
                self._maybe_released.clear()  # the recovery engaged every brake
            elif isinstance(ev, SafetyEventReceived) and \
                    ev.event.action == SafetyAction.ARM_STOPPED:
                self._on_arm_stopped(ev.event)
            elif isinstance(ev, ControlLost):
                self._control_lost = ev.event
                self._started.clear()
                self._rebuild_ref_template()

    def _on_arm_stopped(self, event: SafetyEvent) -> None:
        """One arm's motors stopped (brakes engaged): out of the started set and of the
        shorthand's template; the state stays (the other arms run on)."""
        for i in event.motor_ids:
            self._started.pop(i, None)
            self._maybe_released.discard(i)
            self._arm_stopped[i] = event
        self._rebuild_ref_template()
