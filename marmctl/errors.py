"""The one exception tree of marmctl.

Every error marmctl raises on purpose derives from :class:`MarmError`, so an
application can catch them all with one ``except`` clause, and the CLI maps them to
exit codes in one place::

    MarmError                  base of everything marmctl raises on purpose
    ├── ConfigError            a configuration file is missing, malformed or inconsistent
    ├── MissingExtraError      a feature needs an optional part that is not installed
                               (.extra: pip install 'marmctl[EXTRA]')
    ├── MotionRefused          a target, velocity profile or gains past a limit (URDF,
    │                          EDS 0x2002), refused before anything was sent (.problems)
    ├── EdsError               an EDS or DCF file cannot be read (file, section, key named)
    │   └── DcfError           a DCF cannot be read, or does not fit the node
    ├── MasterError            the CANopen master (marmctl.master)
    │   ├── SdoError           an SDO transfer failed
    │   │   ├── SdoValidationError   refused before sending (EDS access, type, limits, name)
    │   │   ├── SdoAbortError        the device aborted: .code and its CiA .text
    │   │   │                        (also a CommandError: the client raises it for an
    │   │   │                        SDO_ABORT reply relayed by the server)
    │   │   └── SdoTimeoutError      no (or an unexpected) SDO response in time
    │   ├── UnknownNodeError   a node id that is not in the configuration
    │   ├── PdoError           a PDO mapping cannot be compiled or configured
    │   ├── DiscoveryError     the bus does not match the configuration (.report)
    │   └── NodeLostError      a node stopped sending heartbeats
    ├── ServerError            the server cannot start or serve (socket bind, bus spec)
    ├── ProtocolError          the client/server protocol (marmctl.protocol)
    │   ├── RemoteProtocolError    bytes from the peer rejected (.category for counting)
    │   ├── MessageError           a message we were asked to send does not fit its schema
    │   └── IllegalTransition      an event not allowed in the current state (state kept)
    └── CommandError           a client command did not succeed (.command, .seq)
        ├── CommandTimeout     no reply after every attempt (.attempts, .waited_s)
        ├── CommandRejected    NACK: .status, .reason, .server_state, .allowed_states
        ├── NotAliveError      no server status for 1.5 s: the server is not alive
        ├── SafetyStop         the server's safety checks stopped the robot (.cause)
        └── SdoAbortError      (see above)

(The lead extends this tree; keep the drawing in step with the classes.)
"""

from __future__ import annotations

from collections.abc import Sequence

__all__ = [
    "CommandError",
    "CommandRejected",
    "CommandTimeout",
    "ConfigError",
    "DcfError",
    "DiscoveryError",
    "EdsError",
    "IllegalTransition",
    "MarmError",
    "MasterError",
    "MessageError",
    "MissingExtraError",
    "MotionRefused",
    "NodeLostError",
    "NotAliveError",
    "PdoError",
    "ProtocolError",
    "RemoteProtocolError",
    "SafetyStop",
    "SdoAbortError",
    "SdoError",
    "SdoTimeoutError",
    "SdoValidationError",
    "ServerError",
    "UnknownNodeError",
]


class MarmError(Exception):
    """Base class of all marmctl errors."""


class ConfigError(MarmError):
    """A configuration file is missing, malformed or inconsistent.

    The message names the file, the key and the line (``marm.yaml:12: nodes[3].id: ...``).
    """


class MissingExtraError(MarmError):
    """A feature needs an optional part of marmctl that is not installed.

    :ivar extra: the extra that installs it (``pip install 'marmctl[sim]'``).
    """

    def __init__(self, message: str, extra: str) -> None:
        super().__init__(message)
        self.extra = extra


class MotionRefused(MarmError):
    """A motion command past a limit, refused before anything was sent
    (:mod:`marmctl.motion_limits`): every problem is listed.

    :ivar what: the command or step (``move``, ``start_motors``, ``move_to``).
    :ivar problems: one text per problem (joint, value, limit and where it comes from).
    """

    def __init__(self, what: str, problems: Sequence[str],
                 consequence: str = "nothing was sent") -> None:
        self.what = what
        self.problems = tuple(problems)
        super().__init__(f"{what}: " + "; ".join(self.problems) + f"; {consequence}")


def _name(value: object) -> str:
    """``MOTORS_STARTED`` for an enum member, ``str(value)`` otherwise."""
    return str(getattr(value, "name", value))


# --- client commands (marmctl.protocol / marmctl.client) ----------------------------


class CommandError(MarmError):
    """A client command did not succeed.

    :ivar command: the command (a ``MessageType``), or ``None``.
    :ivar seq: the sequence number of the request, or ``None``.
    """

    def __init__(self, message: str, *, command: int | None = None,
                 seq: int | None = None) -> None:
        super().__init__(message)
        self.command = command
        self.seq = seq


class CommandTimeout(CommandError):
    """No reply to a command after every attempt.

    :ivar attempts: how many times the request was sent.
    :ivar waited_s: the time from the first send to giving up.
    """

    def __init__(self, command: int, attempts: int, waited_s: float, *,
                 seq: int | None = None) -> None:
        super().__init__(
            f"{_name(command)}: no reply from the server after {attempts} attempt(s) "
            f"in {waited_s:.2f} s",
            command=command, seq=seq,
        )
        self.attempts = attempts
        self.waited_s = waited_s


class CommandRejected(CommandError):
    """The server answered NACK.

    :ivar status: the wire status code (a ``Status``).
    :ivar reason: the server's human-readable reason.
    :ivar server_state: the server state the NACK names (a ``ServerState``) or ``None``.
    :ivar allowed_states: for WRONG_STATE, the server states where the command is
        allowed; empty otherwise.
    """

    def __init__(self, command: int, status: int, reason: str,
                 server_state: int | None = None,
                 allowed_states: Sequence[int] = (), *, seq: int | None = None) -> None:
        where = f" (server state {_name(server_state)})" if server_state is not None else ""
        super().__init__(f"{_name(command)} refused: {_name(status)}: {reason}{where}",
                         command=command, seq=seq)
        self.status = status
        self.reason = reason
        self.server_state = server_state
        self.allowed_states = tuple(allowed_states)


class NotAliveError(CommandError):
    """The server is not alive: no server status for the not-alive time (1.5 s)."""


class SafetyStop(CommandError):
    """The server's safety checks stopped the robot (recovery: brakes, actuators idle).

    :ivar cause: the safety cause (a ``SafetyCause``) or ``None``.
    :ivar reason: the server's description.
    """

    def __init__(self, reason: str, cause: int | None = None, *,
                 command: int | None = None, seq: int | None = None) -> None:
        what = f"{_name(command)}: " if command is not None else ""
        super().__init__(f"{what}safety stop: {reason}", command=command, seq=seq)
        self.cause = cause
        self.reason = reason


# --- object dictionary (marmctl.od) ------------------------------------------------


class EdsError(MarmError, ValueError):
    """An EDS or DCF file cannot be read or used (not INI, an object section the
    CiA 306 rules cannot make sense of); the message names the file, section and key.
    Also a ValueError: callers of the older readers caught that."""


class DcfError(EdsError):
    """A DCF cannot be read, a ParameterValue does not parse, or the file is for another
    device (the message names the file, the section and the key)."""


# --- CANopen master (marmctl.master) ----------------------------------------------


class MasterError(MarmError):
    """Base class of the CANopen master's errors."""


class SdoError(MasterError):
    """An SDO read or write failed."""


class SdoValidationError(SdoError):
    """An SDO request refused before anything was sent.

    The message quotes the EDS: ``calibration.torque_sensor_gain (0x2011:2, REAL32, rw)
    must be within 0.5..2.0 per marm_drive.eds; got 3.0``.
    """


class SdoAbortError(SdoError, CommandError):
    """The device aborted an SDO transfer; carries the abort code and its CiA text.

    Raised by the master for a local transfer and by the client for an SDO_ABORT reply
    (then ``.command`` and ``.seq`` name the request).

    :ivar code: the 32-bit CiA 301 abort code (``0x06090030``).
    :ivar text: its CiA text (``Value range of parameter exceeded ...``).
    :ivar node_id: the node that aborted (or ``None``).
    """

    def __init__(
        self, code: int, text: str, node_id: int | None = None, context: str = ""
    ) -> None:
        self.code = code
        self.text = text
        self.node_id = node_id
        self.context = context
        where = f"node {node_id}: " if node_id is not None else ""
        what = f"{context}: " if context else ""
        super().__init__(f"{where}{what}SDO abort 0x{code:08X} {text}")


class SdoTimeoutError(SdoError):
    """No SDO response (or an unexpected one) within the configured timeout."""


class UnknownNodeError(MasterError):
    """A node id that is not in the robot configuration."""


class PdoError(MasterError):
    """A PDO mapping cannot be compiled, or configuring it on a node failed."""


class DiscoveryError(MasterError):
    """The nodes on the bus do not match the configuration.

    :ivar report: the :class:`marmctl.master.discovery.DiscoveryReport` (or ``None``).
    """

    def __init__(self, message: str, report: object | None = None) -> None:
        super().__init__(message)
        self.report = report


class NodeLostError(MasterError):
    """A node stopped sending heartbeats (it was lost)."""


# --- server (marmctl.server) ---------------------------------------------------------


class ServerError(MarmError):
    """The server cannot start or serve: the UDP socket cannot be bound, a ``--bus``
    specification is malformed, the server is used before it was started."""


# --- protocol (marmctl.protocol) -------------------------------------------------------


class ProtocolError(MarmError):
    """Base class of the client/server protocol's errors."""


class RemoteProtocolError(ProtocolError):
    """Bytes from the peer were rejected (malformed, wrong version, bad schema, ...).

    The decoder counts every rejection by ``category`` before raising this.

    :ivar category: the rejection category (a ``RejectCategory``, a ``str``).
    :ivar detail: what was wrong, for logs (``body.period_s: must be finite``).
    :ivar seq: the sequence number, when the envelope could be read that far.
    :ivar msg_type: the message type value, when it could be read.
    :ivar session_id: the session id, when it could be read.
    """

    def __init__(self, category: str, detail: str, *, seq: int | None = None,
                 msg_type: int | None = None, session_id: int | None = None) -> None:
        super().__init__(f"{category}: {detail}")
        self.category = category
        self.detail = detail
        self.seq = seq
        self.msg_type = msg_type
        self.session_id = session_id


class MessageError(ProtocolError):
    """A message we were asked to send does not fit its schema (nothing was sent)."""


class IllegalTransition(ProtocolError):
    """An event that the state table does not allow in the current state.

    Raised without changing any state.

    :ivar state: the current state.
    :ivar event: the refused event.
    :ivar allowed: the states where the event is allowed.
    """

    def __init__(self, state: object, event: object, allowed: Sequence[object]) -> None:
        where = ", ".join(_name(s) for s in allowed) or "no state"
        super().__init__(f"{_name(event)} is not allowed in state {_name(state)} "
                         f"(allowed in: {where})")
        self.state = state
        self.event = event
        self.allowed = tuple(allowed)
