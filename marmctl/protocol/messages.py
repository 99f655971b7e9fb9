"""Every message of the MARM client/server protocol: enums with explicit values and one
frozen dataclass per message body.

(Long because it is the whole vocabulary: one small frozen dataclass per message body.)

Fields are typed, in SI units, with the unit in the name (``period_s``,
``position_ref_rad``). The wire schema of a field is attached to its annotation
(``Annotated[int, IntS(1, 127)]``); :mod:`marmctl.protocol.codec` compiles those specs into
validators, so this module is the single source of truth for what a body may contain.
The wire keys of a body map are exactly the field names; every key is required and no
other key is accepted. ``docs/protocol.md`` describes the same thing for people writing a
client in another language.

The cyclic messages (motor references, motor/FT6/IMU/power telemetry) carry their
per-device data as one ``bin`` of packed little-endian records with the documented
numpy dtypes below (``MOTOR_REF_DTYPE`` ...), not as maps: decoding 18 references is one
``np.frombuffer``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, fields
from enum import IntEnum, IntFlag, StrEnum
from typing import Annotated, Any, ClassVar, TypeVar

import numpy as np
import numpy.typing as npt

from marmctl.od.tables import Cia402State, NmtState
from marmctl.protocol.states import ServerState

__all__ = [
    "DEFAULT_PORT",
    "FT6_DTYPE",
    "IMU_DTYPE",
    "MAX_MOTORS",
    "MOTOR_REF_DTYPE",
    "MOTOR_STATUS_DTYPE",
    "PERIOD_MAX_S",
    "PERIOD_MIN_S",
    "POWER_DTYPE",
    "PROTOCOL_VERSION",
    "SAFETY_HISTORY",
    "AuxOp",
    "BrakeStatus",
    "Cia402State",
    "Connect",
    "ConnectReply",
    "ControlMode",
    "DeviceClass",
    "Disconnect",
    "EngageBrakes",
    "FaultBits",
    "FaultKind",
    "FieldLayout",
    "Ft6Record",
    "Ft6Status",
    "GetServerStatus",
    "GetSlavesDescription",
    "ImuRecord",
    "ImuStatus",
    "InjectFault",
    "MessageType",
    "MotorGains",
    "MotorRef",
    "MotorStart",
    "MotorStatus",
    "MotorStatusRecord",
    "Ping",
    "PingReply",
    "PowerRecord",
    "PowerStatus",
    "QuitServer",
    "RefFlag",
    "ReleaseBrakes",
    "Reply",
    "ResetFaults",
    "Role",
    "SafetyAction",
    "SafetyCause",
    "SafetyEvent",
    "SafetyRecord",
    "SdoAssignment",
    "SdoInfo",
    "SdoInfoReply",
    "SdoKey",
    "SdoObjectInfo",
    "SdoRead",
    "SdoReadReply",
    "SdoResult",
    "SdoWrite",
    "SdoWriteReply",
    "ServerStatus",
    "SetGains",
    "SetLeds",
    "SetMotorRefs",
    "SetPeriod",
    "SlaveInfo",
    "SlavesDescription",
    "StartMotors",
    "Status",
    "StatusFigures",
    "StopMotors",
    "StreamLayout",
    "Takeover",
    "as_bytes",
    "copy_records",
    "make_records",
    "stream_layouts",
]

#: The protocol version every envelope carries (element 0).
PROTOCOL_VERSION = 1
#: The server's UDP port (as in the reference implementation).
DEFAULT_PORT = 54321
#: The allowed client period: 500 Hz ...
PERIOD_MIN_S = 1.0 / 500.0
#: ... down to 225 Hz (4.44 ms).
PERIOD_MAX_S = 1.0 / 225.0
#: The relative slack of the server's rate check at both edges of that band (float noise,
#: a loop's scheduling quantum, a catch-up 1 % faster than 500 Hz): the rolling mean
#: trips beyond 2.0 ms - 2 % and 4.44 ms + 2 % (over a short window the fast edge allows
#: more: docs/safety.md, *The band's edge*).
RATE_BAND_TOLERANCE = 0.02
#: Most motors (records) one message may carry.
MAX_MOTORS = 64


# --- enums -------------------------------------------------------------------------


class MessageType(IntEnum):
    """Envelope element 1. 0x01-0x3F client requests, 0x40 the reply, 0x80-0xBF server
    streams. Unassigned values are rejected."""

    CONNECT = 0x01
    DISCONNECT = 0x02
    QUIT_SERVER = 0x03
    PING = 0x04
    GET_SERVER_STATUS = 0x05
    SET_PERIOD = 0x06
    GET_SLAVES_DESCRIPTION = 0x07
    START_MOTORS = 0x08
    STOP_MOTORS = 0x09
    RELEASE_BRAKES = 0x0A
    ENGAGE_BRAKES = 0x0B
    SET_GAINS = 0x0C
    SET_MOTOR_REFS = 0x0D  #: streamed, not acknowledged
    SDO_READ = 0x0E
    SDO_WRITE = 0x0F
    SDO_INFO = 0x10
    SET_LEDS = 0x11
    TAKEOVER = 0x12  #: become the controller in place of the current one
    RESET_FAULTS = 0x13  #: CiA 402 fault reset of drives (motors not running)
    #: simulator only: inject or clear an emulator fault (the top of the request range,
    #: kept clear of the robot's own commands)
    INJECT_FAULT = 0x3F
    REPLY = 0x40  #: ACK (status 0) or NACK of one request
    SERVER_STATUS = 0x80  #: periodic; also the heartbeat
    MOTOR_STATUS = 0x81
    FT6_STATUS = 0x82
    IMU_STATUS = 0x83
    POWER_STATUS = 0x84
    SAFETY_EVENT = 0x85

    @property
    def is_request(self) -> bool:
        """A client -> server message."""
        # as the int it is: self.value goes through the enum's descriptor, several times
        # the cost, on every datagram
        return self < 0x40

    @property
    def is_stream(self) -> bool:
        """A server -> client message that is not a reply."""
        return self >= 0x80


class Status(IntEnum):
    """The status of a REPLY: 0 is ACK, everything else a NACK reason."""

    OK = 0
    WRONG_STATE = 1  #: not allowed in the current server state (see ``allowed``)
    NOT_CONTROLLER = 2  #: the sender is not the connected controlling client
    BUSY = 3  #: another client is the controller
    BAD_REQUEST = 4  #: the request failed the schema check
    OUT_OF_RANGE = 5  #: a value outside its allowed range (period, gains, ...)
    UNKNOWN_MOTOR = 6  #: a motor/node id that is not on the bus
    SDO_ABORT = 7  #: a device aborted an SDO transfer (codes in the reply data)
    TIMEOUT = 8  #: the server timed out (e.g. brake status not confirmed)
    SAFETY_STOP = 9  #: refused or interrupted by the safety checks
    NOT_ALLOWED = 10  #: refused by server policy (quit without the flag, observers, ...)
    BAD_SESSION = 11  #: the session id is not the current one
    UNSUPPORTED_VERSION = 12  #: the server does not speak that protocol version
    IN_PROGRESS = 13  #: another state-changing command is still running
    INTERNAL = 14  #: the server failed (a bug): see the reason


class Role(IntEnum):
    """What a client asks to be in CONNECT: the one controller, or an observer (streams
    and reads: PING, GET_SERVER_STATUS, GET_SLAVES_DESCRIPTION, SDO_READ, SDO_INFO,
    DISCONNECT and TAKEOVER are all it may send)."""

    CONTROLLER = 0  #: commands the robot; at most one at a time
    OBSERVER = 1  #: receives the streams next to the controller (up to 8)


class ControlMode(IntEnum):
    """Joint controller mode (the drive's 0x2000 control_mode)."""

    IDLE = 0x00
    POSITION = 0x3B
    VELOCITY = 0x71
    IMPEDANCE = 0xD4
    TORQUE = 0xCC
    CURRENT = 0xDD


class RefFlag(IntFlag):
    """SET_MOTOR_REFS flags: exactly one of the two is set."""

    MULTI_REF = 1  #: continuous control: MOTORS_STARTED -> MOTORS_CONTROLLED
    LAST_REF = 2  #: last reference of a motion: back to MOTORS_STARTED


class AuxOp(IntEnum):
    """Auxiliary operation carried by a motor reference (unacknowledged)."""

    NONE = 0
    BRAKE_RELEASE = 1
    BRAKE_ENGAGE = 2
    LED_ON = 3
    LED_OFF = 4


class BrakeStatus(IntEnum):
    """Brake status bits of a drive (0x2007)."""

    UNKNOWN = 0b00
    RELEASED = 0b01
    ENGAGED = 0b10
    ERROR = 0b11


class FaultBits(IntFlag):
    """The drive's fault bits (0x2005, uint16)."""

    POS_REF_REJECTED = 1 << 0
    VEL_REF_REJECTED = 1 << 1
    TOR_REF_REJECTED = 1 << 2
    HARDWARE = 1 << 3
    PARAMS_OUT_OF_RANGE = 1 << 4
    TORQUE_ARRAY_NOT_LOADED = 1 << 5
    TORQUE_READ_ERROR = 1 << 6
    OUT_OF_LIMITS = 1 << 7
    LINK_ENCODER = 1 << 8
    DEFLECTION_ENCODER = 1 << 9
    TEMPERATURE_WARNING = 1 << 10
    TEMPERATURE_ERROR = 1 << 11
    MOTOR_ENCODER = 1 << 12
    BATTERY_VOLTAGE_READ = 1 << 13
    SANDBOX = 1 << 14
    SAFETY_OVERRIDE = 1 << 15


class SafetyCause(IntEnum):
    """Why a SAFETY_EVENT was sent."""

    RATE_DEGRADED = 1  #: rolling-mean reference period left 2.0-4.44 ms
    COMM_BREAK = 2  #: no reference for period + threshold
    NODE_LOST = 3  #: a node stopped sending heartbeats
    EMCY = 4  #: a node sent an emergency message
    REF_REJECTED = 5  #: a reference message was dropped (state, schema, limits)
    RATE_RECOVERED = 6  #: the reference rate is back in band
    CONTROL_TAKEN_OVER = 7  #: another client took control (TAKEOVER): this session ended
    #: the server's realtime process is gone: the drives stop by their heartbeat
    #: consumers (0x1016/0x6007); the server exits
    REALTIME_LOST = 8
    #: a started drive left OPERATION ENABLED by itself, without a fault (its own 0x6007
    #: reaction or quick stop): its brake and references no longer do what the client
    #: expects
    DRIVE_DISABLED = 9


class SafetyAction(IntEnum):
    """What the server did about a safety event."""

    NONE = 0  #: reported only
    RECOVERY = 1  #: brakes engaged, actuators idle, state MOTORS_STOPPED
    REFERENCE_DROPPED = 2  #: the offending reference message was not applied
    #: ``safety.scope: arm``: one arm's drives stopped (brakes engaged, actuators idle);
    #: the other arms keep their controller, the state is unchanged
    ARM_STOPPED = 3


class FaultKind(IntEnum):
    """The faults of the emulated MARM an INJECT_FAULT may inject (simulator only); the
    names in lower case are the procedures' (``node_lost``)."""

    NODE_LOST = 1  #: the node goes silent (no heartbeat, PDO or SDO)
    ENCODER = 2  #: a drive's link encoder freezes (fault bit 8, EMCY 0x7305)
    OVER_TEMPERATURE = 3  #: + ``delta_degC`` on a drive's motor (fault bits 10/11)
    BRAKE_STUCK = 4  #: a drive's brake never opens (fault bit 3, EMCY 0x7121)
    EMCY = 5  #: the node sends EMCY ``code`` (clear: the "error reset" EMCY)
    SDO_TIMEOUT = 6  #: the node never answers SDO for object index ``code``
    ALL = 7  #: with ``clear``: every injected fault (node_id 0)


class DeviceClass(StrEnum):
    """The device classes of the MARM bus (SlaveInfo.device_class; others may appear)."""

    DRIVE = "drive"
    FT6 = "ft6"
    IMU = "imu"
    POWER_BOARD = "power_board"


# --- wire specs (interpreted by marmctl.protocol.codec) ------------------------------


class Spec:
    """Base of the wire-schema descriptors attached to field annotations."""


@dataclass(frozen=True)
class IntS(Spec):
    """A msgpack integer within ``lo..hi`` (bool is not an integer here)."""

    lo: int
    hi: int


@dataclass(frozen=True)
class FloatS(Spec):
    """A msgpack float (an integer is accepted and converted). ``finite`` rejects NaN and
    ±inf; ``lo``/``hi`` bound the value (inclusive)."""

    finite: bool = True
    lo: float | None = None
    hi: float | None = None


@dataclass(frozen=True)
class BoolS(Spec):
    """msgpack true/false."""


@dataclass(frozen=True)
class StrS(Spec):
    """A UTF-8 msgpack str of ``min_len..max_len`` characters."""

    max_len: int
    min_len: int = 0


@dataclass(frozen=True)
class EnumS(Spec):
    """An integer that must be a member of ``enum`` (or of ``only`` when given)."""

    enum: type[IntEnum] | type[IntFlag]
    only: tuple[int, ...] | None = None


@dataclass(frozen=True)
class SeqS(Spec):
    """A msgpack array of ``min_len..max_len`` items of ``item`` (optionally unique)."""

    item: Spec | type
    max_len: int
    min_len: int = 0
    unique: bool = False


@dataclass(frozen=True)
class OptS(Spec):
    """nil or ``item``."""

    item: Spec | type


@dataclass(frozen=True)
class ScalarS(Spec):
    """An SDO value: int, float, bool, str or bin (``max_len`` for str/bin)."""

    finite: bool = True
    max_len: int = 4096


@dataclass(frozen=True)
class FloatMapS(Spec):
    """A map of str (<= 32 chars) to float (finite), at most ``max_entries``."""

    max_entries: int = 16


@dataclass(frozen=True)
class RecordsS(Spec):
    """A bin of packed records of ``dtype``; ``check`` returns an error text or None."""

    dtype: np.dtype[Any]
    min_records: int
    max_records: int
    check: Callable[[npt.NDArray[Any]], str | None] | None = None


@dataclass(frozen=True)
class ReplyDataS(Spec):
    """The ``data`` of a REPLY: its type depends on ``cmd`` and ``status``."""


U8 = Annotated[int, IntS(0, 0xFF)]
U16 = Annotated[int, IntS(0, 0xFFFF)]
U32 = Annotated[int, IntS(0, 0xFFFF_FFFF)]
U64 = Annotated[int, IntS(0, 0xFFFF_FFFF_FFFF_FFFF)]
NodeId = Annotated[int, IntS(1, 127)]
Seconds = Annotated[float, FloatS(lo=0.0)]
Real = Annotated[float, FloatS()]
Gains = Annotated[tuple[float, ...], SeqS(FloatS(), 5, 5)]
IdList = Annotated[tuple[int, ...], SeqS(IntS(1, 127), MAX_MOTORS, unique=True)]
Name = Annotated[str, StrS(64)]
Text = Annotated[str, StrS(512)]
ObjName = Annotated[str, StrS(128, 1)]
SdoValue = int | float | bool | str | bytes
#: the type of a raw SDO access ("" = the EDS type): a key of marmctl.od.tables.RAW_TYPES
SdoTypeName = Annotated[str, StrS(8)]
Records = npt.NDArray[np.void]


# --- record layouts of the cyclic messages -------------------------------------------

#: One motor reference (44 bytes, little-endian, no padding; a C struct of these fields
#: in this order has the same layout).
MOTOR_REF_DTYPE: np.dtype[np.void] = np.dtype([
    ("motor_id", "<u2"),  # joint id = node id, 1..127, once per message
    ("control_mode", "u1"),  # ControlMode
    ("aux_op", "u1"),  # AuxOp, executed once per message that carries it
    ("position_ref_rad", "<f4"),  # link side, the frame of MOTOR_STATUS positions; finite
    ("velocity_ref_rad_s", "<f4"),  # demand (VELOCITY), else the damping target; finite
    ("torque_ref_Nm", "<f4"),  # added feed-forward, or demand (TORQUE); A in CURRENT
    ("gains", "<f4", (5,)),  # as in MotorStart, applied with every reference; finite
    ("aux_value", "<f4"),  # operand of aux_op (unused by ops 1-4: 0); finite
    ("aux_index", "<u2"),  # operand of aux_op (unused by ops 1-4: 0)
    ("reserved", "<u2"),  # senders write 0, receivers ignore it
])

#: One motor's status (56 bytes).
MOTOR_STATUS_DTYPE: np.dtype[np.void] = np.dtype([
    ("motor_id", "<u2"),  # joint id = node id
    ("statusword", "<u2"),  # CiA 402 0x6041, raw
    ("fault_bits", "<u2"),  # FaultBits
    ("cia402_state", "u1"),  # Cia402State
    ("control_mode", "u1"),  # ControlMode the drive runs (0x2001)
    ("brake_status", "u1"),  # BrakeStatus
    ("error_register", "u1"),  # 0x1001
    ("reserved", "<u2"),  # senders write 0, receivers ignore it
    ("link_position_rad", "<f4"),  # NaN = not available (all float fields)
    ("motor_position_rad", "<f4"),  # link side, before the elastic element
    ("link_velocity_rad_s", "<f4"),
    ("motor_velocity_rad_s", "<f4"),
    ("torque_Nm", "<f4"),  # joint torque sensor
    ("current_A", "<f4"),
    ("motor_temperature_degC", "<f4"),
    ("board_temperature_degC", "<f4"),
    ("position_ref_fb_rad", "<f4"),  # the references the drive accepted (0x2009)
    ("velocity_ref_fb_rad_s", "<f4"),
    ("torque_ref_fb_Nm", "<f4"),
])

#: One FT6 sensor (32 bytes).
FT6_DTYPE: np.dtype[np.void] = np.dtype([
    ("node_id", "<u2"),
    ("sample_counter", "<u2"),  # increments per SYNC, wraps
    ("ft_status", "u1"),  # bit 0 saturated, bit 1 sensor fault
    ("reserved8", "u1"),
    ("reserved16", "<u2"),
    ("force_x_N", "<f4"),  # sensor frame, bias removed
    ("force_y_N", "<f4"),
    ("force_z_N", "<f4"),
    ("torque_x_Nm", "<f4"),
    ("torque_y_Nm", "<f4"),
    ("torque_z_Nm", "<f4"),
])

#: One IMU (48 bytes).
IMU_DTYPE: np.dtype[np.void] = np.dtype([
    ("node_id", "<u2"),
    ("reserved", "<u2"),
    ("angular_rate_rad_s", "<f4", (3,)),
    ("acceleration_m_s2", "<f4", (3,)),
    ("orientation_wxyz", "<f4", (4,)),  # unit quaternion w, x, y, z
    ("temperature_degC", "<f4"),
])

#: One power board (28 bytes).
POWER_DTYPE: np.dtype[np.void] = np.dtype([
    ("node_id", "<u2"),
    ("power_status", "<u2"),  # bit 0 undervoltage, 1 overcurrent, 2 overtemperature
    ("battery_voltage_V", "<f4"),
    ("load_voltage_V", "<f4"),
    ("load_current_A", "<f4"),
    ("pcb_temperature_degC", "<f4"),
    ("heatsink_temperature_degC", "<f4"),
    ("battery_temperature_degC", "<f4"),
])


def _lut16(low: Iterable[int], high: Iterable[int] | None) -> npt.NDArray[np.bool_]:
    """A 65536-entry table of valid little-endian uint16 words ``low | high << 8``
    (``high`` None: any high byte)."""
    table = np.zeros((256, 256), dtype=bool)  # [high, low]
    lows = list(low)
    if high is None:
        table[:, lows] = True
    else:
        for h in high:
            table[h, lows] = True
    return table.reshape(65536)


# The record checks run on the hot paths. They work on uint16 word views of the records
# and validate several words with ONE fancy-indexed lookup in a (k, 65536) table of valid
# words (two enum bytes per word); the detailed reason is worked out only on failure.
_ID_WORD_OK = np.zeros(65536, dtype=bool)
_ID_WORD_OK[1:128] = True
_MODE_AUX_OK = _lut16(ControlMode, AuxOp)  # reference word 1: control_mode | aux_op << 8
_CIA_MODE_OK = _lut16(Cia402State, ControlMode)  # status word 3: cia402_state | mode << 8
_BRAKE_OK = _lut16(BrakeStatus, None)  # status word 4: brake_status | error_register << 8
_STATUS_TABLES = np.stack([_ID_WORD_OK, _CIA_MODE_OK, _BRAKE_OK])
_STATUS_ROWS, _STATUS_COLS = np.arange(3), np.array([0, 3, 4])


def _check_refs(rec: npt.NDArray[Any]) -> str | None:
    n = len(rec)
    words = rec.view("<u2").reshape(n, MOTOR_REF_DTYPE.itemsize // 2)
    count = np.bincount(words[:, 0], minlength=128)  # ids 1..127, each at most once
    if count.shape[0] > 128 or count[0]:
        return "motor_id must be 1..127"
    if count.max() > 1:
        return "motor_id repeated"
    if not _MODE_AUX_OK.take(words[:, 1]).all():
        return "unknown control_mode or aux_op"
    # float32 words 1..9 (references, gains, aux_value): a float64 sum is finite iff
    # every term is (no overflow for <= 64 x 9 float32 values). +inf plus -inf is NaN
    # and numpy warns about it ("invalid value encountered"): the rejection is the
    # answer, a warning on every hostile datagram is noise.
    with np.errstate(invalid="ignore", over="ignore"):
        total = rec.view("<f4").reshape(n, 11)[:, 1:10].sum(dtype=np.float64)
    if not math.isfinite(total):
        return "NaN or infinite reference, gain or aux_value"
    return None


def _ids_ok(ids: npt.NDArray[Any]) -> bool:
    return bool(_ID_WORD_OK[ids].all())


def _check_motor_status(rec: npt.NDArray[Any]) -> str | None:
    words = rec.view("<u2").reshape(len(rec), MOTOR_STATUS_DTYPE.itemsize // 2)
    if _STATUS_TABLES[_STATUS_ROWS, words[:, _STATUS_COLS]].all():
        return None
    if not _ID_WORD_OK[words[:, 0]].all():
        return "motor_id must be 1..127"
    if not _CIA_MODE_OK[words[:, 3]].all():
        return "unknown cia402_state or control_mode"
    return "unknown brake_status"


def _check_node_ids(rec: npt.NDArray[Any]) -> str | None:
    return None if _ids_ok(rec["node_id"]) else "node_id must be 1..127"


def make_records(dtype: np.dtype[np.void], n: int, **columns: Any) -> Records:
    """A zeroed record array of ``n`` entries with the given columns filled (scalars and
    arrays broadcast): ``make_records(MOTOR_REF_DTYPE, 18, motor_id=ids,
    control_mode=ControlMode.POSITION, position_ref_rad=q)``.

    :raises ValueError: a column name that is not in ``dtype`` or a shape that does not
        broadcast.
    """
    rec = np.zeros(n, dtype=dtype)
    names = dtype.names or ()
    for name, value in columns.items():
        if name not in names:
            raise ValueError(f"{name!r} is not a field of this record layout ({names})")
        rec[name] = value
    return rec


_R = TypeVar("_R")


def _to_rows(cls: type[_R], rec: Records) -> list[_R]:
    """Record array -> list of record dataclasses (enum fields converted)."""
    out = []
    conv: list[tuple[str, Callable[[Any], Any]]] = []
    for f_ in fields(cls):  # type: ignore[arg-type]
        typ = _RECORD_TYPES.get((cls.__name__, f_.name))
        if typ is not None:
            conv.append((f_.name, typ))
        elif rec.dtype[f_.name].shape:
            conv.append((f_.name, lambda v: tuple(float(x) for x in v)))
        elif rec.dtype[f_.name].kind == "f":
            conv.append((f_.name, float))
        else:
            conv.append((f_.name, int))
    for row in rec:
        out.append(cls(**{name: c(row[name]) for name, c in conv}))
    return out


def _from_rows(dtype: np.dtype[np.void], rows: Iterable[Any]) -> Records:
    """List of record dataclasses -> record array."""
    items = list(rows)
    rec = np.zeros(len(items), dtype=dtype)
    for i, row in enumerate(items):
        for f_ in fields(row):
            rec[f_.name][i] = getattr(row, f_.name)
    return rec


def as_bytes(records: npt.NDArray[Any]) -> npt.NDArray[np.void]:
    """The same memory as ``records``, each record one opaque void item: what the
    per-cycle copies go through. numpy copies a packed structured dtype field by field
    (measured: a 0-d telemetry record 28.8 µs, 18 motor records 6.4 µs; as bytes 0.3 and
    0.9 µs). The last axis must be contiguous.
    """
    return records.view(np.dtype((np.void, records.dtype.itemsize)))


def copy_records(dst: npt.NDArray[Any], src: npt.NDArray[Any]) -> None:
    """``dst[...] = src``: as bytes when both hold the same dtype (see :func:`as_bytes`),
    field by field (numpy's conversions) otherwise."""
    if dst.dtype == src.dtype:
        as_bytes(dst)[...] = as_bytes(src)
    else:
        dst[...] = src


def _records_eq(a: Any, b: Any) -> bool:
    if type(a) is not type(b):
        return NotImplemented
    for f_ in fields(a):
        x, y = getattr(a, f_.name), getattr(b, f_.name)
        if isinstance(x, np.ndarray):
            if x.dtype != y.dtype or x.tobytes() != y.tobytes():
                return False
        elif x != y:
            return False
    return True


# --- record dataclasses (convenient per-device views of the record arrays) ------------


@dataclass(frozen=True)
class MotorRef:
    """One motor reference (a row of :data:`MOTOR_REF_DTYPE`)."""

    motor_id: int
    control_mode: ControlMode
    position_ref_rad: float = 0.0
    velocity_ref_rad_s: float = 0.0
    torque_ref_Nm: float = 0.0
    gains: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    aux_op: AuxOp = AuxOp.NONE
    aux_index: int = 0
    aux_value: float = 0.0


@dataclass(frozen=True)
class MotorStatusRecord:
    """One motor's status (a row of :data:`MOTOR_STATUS_DTYPE`)."""

    motor_id: int
    statusword: int
    fault_bits: FaultBits
    cia402_state: Cia402State
    control_mode: ControlMode
    brake_status: BrakeStatus
    error_register: int
    link_position_rad: float
    motor_position_rad: float
    link_velocity_rad_s: float
    motor_velocity_rad_s: float
    torque_Nm: float
    current_A: float
    motor_temperature_degC: float
    board_temperature_degC: float
    position_ref_fb_rad: float
    velocity_ref_fb_rad_s: float
    torque_ref_fb_Nm: float


@dataclass(frozen=True)
class Ft6Record:
    """One FT6 sensor (a row of :data:`FT6_DTYPE`)."""

    node_id: int
    sample_counter: int
    ft_status: int
    force_x_N: float
    force_y_N: float
    force_z_N: float
    torque_x_Nm: float
    torque_y_Nm: float
    torque_z_Nm: float


@dataclass(frozen=True)
class ImuRecord:
    """One IMU (a row of :data:`IMU_DTYPE`)."""

    node_id: int
    angular_rate_rad_s: tuple[float, ...]
    acceleration_m_s2: tuple[float, ...]
    orientation_wxyz: tuple[float, ...]
    temperature_degC: float


@dataclass(frozen=True)
class PowerRecord:
    """One power board (a row of :data:`POWER_DTYPE`)."""

    node_id: int
    power_status: int
    battery_voltage_V: float
    load_voltage_V: float
    load_current_A: float
    pcb_temperature_degC: float
    heatsink_temperature_degC: float
    battery_temperature_degC: float


_RECORD_TYPES: Mapping[tuple[str, str], Callable[[Any], Any]] = {
    ("MotorRef", "control_mode"): lambda v: ControlMode(int(v)),
    ("MotorRef", "aux_op"): lambda v: AuxOp(int(v)),
    ("MotorStatusRecord", "fault_bits"): lambda v: FaultBits(int(v)),
    ("MotorStatusRecord", "cia402_state"): lambda v: Cia402State(int(v)),
    ("MotorStatusRecord", "control_mode"): lambda v: ControlMode(int(v)),
    ("MotorStatusRecord", "brake_status"): lambda v: BrakeStatus(int(v)),
}


# --- requests (client -> server) ---------------------------------------------------


@dataclass(frozen=True)
class Connect:
    """Become the controlling client (or an observer). The server answers with a
    :class:`ConnectReply`.

    ``period_s`` is the period the client will stream references and wants telemetry at
    (2.0-4.44 ms; otherwise NACK OUT_OF_RANGE). ``role`` OBSERVER joins next to the
    controller: the streams only, the server state and period are not touched.
    """

    MSG_TYPE: ClassVar[MessageType] = MessageType.CONNECT
    period_s: Annotated[float, FloatS(lo=0.0, hi=1.0)]  #: s; must be 1/500..1/225
    client_name: Name = "marmctl"  #: for logs and the BUSY reason others get
    client_version: Name = ""  #: free text
    role: Role = Role.CONTROLLER  #: CONTROLLER, or OBSERVER (streams only)


@dataclass(frozen=True)
class Takeover:
    """Become the controlling client in place of the current one (a CONNECT that does not
    get BUSY). Granted while the motors are not started (states IDLE, CONNECTED,
    SLAVES_DESCRIBED, MOTORS_STOPPED): the previous controller's session ends and it is
    sent a SAFETY_EVENT CONTROL_TAKEN_OVER; the server state is kept. Refused with
    WRONG_STATE while motors are started or controlled, IN_PROGRESS while the
    controller's command runs, NOT_ALLOWED when the server refuses takeovers. The ACK
    carries a :class:`ConnectReply`, as for CONNECT.
    """

    MSG_TYPE: ClassVar[MessageType] = MessageType.TAKEOVER
    period_s: Annotated[float, FloatS(lo=0.0, hi=1.0)]  #: s; as in CONNECT
    client_name: Name = "marmctl"  #: for logs and the notice the previous controller gets
    client_version: Name = ""  #: free text


@dataclass(frozen=True)
class Disconnect:
    """End the session (motors are stopped and brakes engaged first by the server)."""

    MSG_TYPE: ClassVar[MessageType] = MessageType.DISCONNECT


@dataclass(frozen=True)
class QuitServer:
    """Ask the server process to exit (NOT_ALLOWED unless started with the flag)."""

    MSG_TYPE: ClassVar[MessageType] = MessageType.QUIT_SERVER


@dataclass(frozen=True)
class Ping:
    """Round-trip probe; answered with a :class:`PingReply`."""

    MSG_TYPE: ClassVar[MessageType] = MessageType.PING


@dataclass(frozen=True)
class GetServerStatus:
    """Ask for one :class:`ServerStatus` now (as reply data): its counters and figures are
    as of the request (the periodic status carries those of its own time, up to one
    status period old)."""

    MSG_TYPE: ClassVar[MessageType] = MessageType.GET_SERVER_STATUS


@dataclass(frozen=True)
class SetPeriod:
    """Change the client period (2.0-4.44 ms; otherwise NACK OUT_OF_RANGE)."""

    MSG_TYPE: ClassVar[MessageType] = MessageType.SET_PERIOD
    period_s: Annotated[float, FloatS(lo=0.0, hi=1.0)]  #: s; must be 1/500..1/225


@dataclass(frozen=True)
class GetSlavesDescription:
    """Describe the slaves on the bus; starts the telemetry streams."""

    MSG_TYPE: ClassVar[MessageType] = MessageType.GET_SLAVES_DESCRIPTION


@dataclass(frozen=True)
class MotorStart:
    """How to start one motor."""

    motor_id: NodeId  #: joint id = node id (11..16, 21..26, 31..36)
    control_mode: ControlMode
    #: position: Kp, Ki, Kd, 0, 0; impedance: stiffness, damping, tau_p, tau_f, tau_d
    gains: Gains = (0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class StartMotors:
    """Start motor controllers (the reply waits; the client allows +1 s per 10 motors)."""

    MSG_TYPE: ClassVar[MessageType] = MessageType.START_MOTORS
    #: one entry per motor
    motors: Annotated[tuple[MotorStart, ...], SeqS(MotorStart, MAX_MOTORS, 1)]


@dataclass(frozen=True)
class StopMotors:
    """Stop motor controllers (empty ``motor_ids``: every started motor)."""

    MSG_TYPE: ClassVar[MessageType] = MessageType.STOP_MOTORS
    motor_ids: IdList = ()  #: empty: all


@dataclass(frozen=True)
class ReleaseBrakes:
    """Release brakes; ACK once every brake status reads RELEASED, NACK TIMEOUT otherwise
    (empty ``motor_ids``: every started motor)."""

    MSG_TYPE: ClassVar[MessageType] = MessageType.RELEASE_BRAKES
    motor_ids: IdList = ()  #: empty: all


@dataclass(frozen=True)
class EngageBrakes:
    """Engage brakes; ACK once every brake status reads ENGAGED, NACK TIMEOUT otherwise."""

    MSG_TYPE: ClassVar[MessageType] = MessageType.ENGAGE_BRAKES
    motor_ids: IdList = ()  #: empty: all


@dataclass(frozen=True)
class ResetFaults:
    """CiA 402 fault reset (a rising edge of controlword bit 7) of drives; ACK once
    their fault bits and the FAULT state are gone, NACK TIMEOUT naming each drive that
    still shows them (its cause is still there). Refused while motors run (empty
    ``motor_ids``: every drive)."""

    MSG_TYPE: ClassVar[MessageType] = MessageType.RESET_FAULTS
    motor_ids: IdList = ()  #: empty: all


@dataclass(frozen=True)
class MotorGains:
    """New gains for one motor."""

    motor_id: NodeId
    gains: Gains  #: 5 gains, meaning per control mode (see MotorStart)


@dataclass(frozen=True)
class SetGains:
    """Change controller gains of started motors."""

    MSG_TYPE: ClassVar[MessageType] = MessageType.SET_GAINS
    #: one entry per motor
    motors: Annotated[tuple[MotorGains, ...], SeqS(MotorGains, MAX_MOTORS, 1)]


@dataclass(frozen=True, eq=False)
class SetMotorRefs:
    """Streamed motor references (not acknowledged): ``records`` is an array of
    :data:`MOTOR_REF_DTYPE`, at most one row per motor."""

    MSG_TYPE: ClassVar[MessageType] = MessageType.SET_MOTOR_REFS
    flags: Annotated[RefFlag, EnumS(RefFlag, only=(1, 2))]  #: MULTI_REF or LAST_REF
    #: unique motor ids, known modes and aux ops, no NaN/inf
    records: Annotated[Records, RecordsS(MOTOR_REF_DTYPE, 1, MAX_MOTORS, _check_refs)]

    __eq__ = _records_eq

    @classmethod
    def build(cls, flags: RefFlag, refs: Iterable[MotorRef]) -> SetMotorRefs:
        """From per-motor :class:`MotorRef` objects (convenient, slower than
        :func:`make_records`)."""
        return cls(flags, _from_rows(MOTOR_REF_DTYPE, refs))

    def refs(self) -> list[MotorRef]:
        """The records as :class:`MotorRef` objects."""
        return _to_rows(MotorRef, self.records)


@dataclass(frozen=True)
class SdoKey:
    """One object to read: by EDS name (``gains.gain_1``) or ``0xINDEX[:SUB]``."""

    node_id: NodeId
    obj: ObjName  #: EDS name (``Statusword``, ``gains.gain_1``) or ``0x6041``, ``0x2011:2``
    #: "" = the EDS type; else u8/u16/u32/u64/i8/i16/i32/i64/f32/f64/bool/str/hex, which
    #: also reaches an index the EDS lacks
    data_type: SdoTypeName = ""


@dataclass(frozen=True)
class SdoRead:
    """Read several objects (possibly of several nodes) in one request."""

    MSG_TYPE: ClassVar[MessageType] = MessageType.SDO_READ
    items: Annotated[tuple[SdoKey, ...], SeqS(SdoKey, 64, 1)]  #: read in this order


@dataclass(frozen=True)
class SdoAssignment:
    """One object to write and its value (no NaN/inf)."""

    node_id: NodeId
    obj: ObjName  #: as in SdoKey
    value: Annotated[SdoValue, ScalarS()]  #: checked against the EDS type and limits by the server
    data_type: SdoTypeName = ""  #: as in SdoKey (outside the EDS: no limits to check)


@dataclass(frozen=True)
class SdoWrite:
    """Write several objects in order; the server stops at the first abort."""

    MSG_TYPE: ClassVar[MessageType] = MessageType.SDO_WRITE
    #: written in this order
    items: Annotated[tuple[SdoAssignment, ...], SeqS(SdoAssignment, 64, 1)]


@dataclass(frozen=True)
class SdoInfo:
    """List the object dictionary of one node (from its EDS)."""

    MSG_TYPE: ClassVar[MessageType] = MessageType.SDO_INFO
    node_id: NodeId


@dataclass(frozen=True)
class SetLeds:
    """Switch LEDs of nodes on or off (empty ``node_ids``: every drive)."""

    MSG_TYPE: ClassVar[MessageType] = MessageType.SET_LEDS
    node_ids: IdList  #: empty: every drive
    on: bool  #: true: on


@dataclass(frozen=True)
class InjectFault:
    """Simulator only: inject (or, with ``clear``, undo) a fault of the embedded emulated
    MARM, as the emulator's fault injector does. A server on a real bus answers NACK
    NOT_ALLOWED and changes nothing."""

    MSG_TYPE: ClassVar[MessageType] = MessageType.INJECT_FAULT
    node_id: Annotated[int, IntS(0, 127)]  #: the node (0 only with fault ALL)
    fault: FaultKind  #: which fault
    clear: bool = False  #: undo the fault instead
    #: OVER_TEMPERATURE: the rise in degC
    delta_degC: Annotated[float, FloatS(lo=0.0, hi=1000.0)] = 0.0
    code: U16 = 0  #: EMCY: the error code; SDO_TIMEOUT: the object index


# --- reply data ----------------------------------------------------------------------


@dataclass(frozen=True)
class ConnectReply:
    """Data of the ACK of CONNECT."""

    session_id: Annotated[int, IntS(1, 0xFFFF_FFFF)]  #: put it in every later envelope
    server_version: Name  #: free text
    protocol_version: U8  #: the server's PROTOCOL_VERSION
    role: Role  #: the role granted
    period_s: Seconds  #: the period now in force
    period_min_s: Seconds  #: the allowed range (0.002)
    period_max_s: Seconds  #: ... (1/225 = 0.0044444...)
    status_period_s: Seconds  #: how often SERVER_STATUS is sent
    #: the server's bus is the simulator (emulated drives): false on a real robot, where
    #: clients ask before moving it (``--yes``)
    simulator: bool = False


@dataclass(frozen=True)
class PingReply:
    """Data of the ACK of PING."""

    server_time_s: Real  #: the server's clock (monotonic, arbitrary origin)


@dataclass(frozen=True)
class SlaveInfo:
    """One slave on the bus."""

    node_id: NodeId  #: CANopen node id
    device_class: Annotated[str, StrS(32, 1)]  #: a DeviceClass value
    name: Name  #: from the robot configuration (``arm1_joint1``)
    bus_position: U16  #: 0-based position in the configured bus order
    vendor_id: U32  #: identity 0x1018:1
    product_code: U32  #: identity 0x1018:2
    revision: U32  #: identity 0x1018:3
    serial_number: U32  #: identity 0x1018:4
    #: the state its latest heartbeat showed (UNKNOWN: none heard yet)
    nmt_state: Annotated[NmtState, EnumS(NmtState)] = NmtState.UNKNOWN
    #: seconds since its latest heartbeat, when the description was made (nil: none heard)
    heartbeat_age_s: Annotated[float | None, OptS(FloatS(lo=0.0))] = None
    #: "" when configured at start-up; after the node rebooted under the server, what
    #: the server did: "re-joining ...", "re-joined ...", "re-join failed ...: why"
    rejoin: Text = ""


@dataclass(frozen=True)
class FieldLayout:
    """One field of a record layout."""

    name: Name  #: the field name of the record layout tables
    dtype: Annotated[str, StrS(8, 2)]  #: numpy notation: ``<f4``, ``<u2``, ``|u1``
    offset_bytes: U16  #: from the start of the record
    count: U16  #: 1, or the length of a fixed array (gains: 5)


@dataclass(frozen=True)
class StreamLayout:
    """The record layout of one cyclic message (so a generic client can decode it)."""

    msg_type: MessageType  #: the message whose ``records`` follow this layout
    record_size_bytes: U16  #: the record size
    fields: Annotated[tuple[FieldLayout, ...], SeqS(FieldLayout, 64, 1)]  #: in offset order


@dataclass(frozen=True)
class SlavesDescription:
    """Data of the ACK of GET_SLAVES_DESCRIPTION."""

    slaves: Annotated[tuple[SlaveInfo, ...], SeqS(SlaveInfo, 128)]  #: in bus order
    #: the record layouts of section 10: MOTOR_REF (msg_type SET_MOTOR_REFS) and the
    #: four telemetry records
    streams: Annotated[tuple[StreamLayout, ...], SeqS(StreamLayout, 16)]


@dataclass(frozen=True)
class SdoResult:
    """The outcome for one object of an SDO read or write."""

    node_id: NodeId
    obj: ObjName  #: as requested
    index: U16  #: resolved object index  #: resolved (0 when the name did not resolve)
    sub: U8
    value: Annotated[SdoValue | None, OptS(ScalarS(finite=False))]  #: None on abort
    abort_code: U32  #: 0 = success
    error: Text  #: the CiA text of the abort code, "" on success


@dataclass(frozen=True)
class SdoReadReply:
    """Data of the reply to SDO_READ (also with status SDO_ABORT)."""

    results: Annotated[tuple[SdoResult, ...], SeqS(SdoResult, 64)]  #: one per item, in order


@dataclass(frozen=True)
class SdoWriteReply:
    """Data of the reply to SDO_WRITE (also with status SDO_ABORT)."""

    results: Annotated[tuple[SdoResult, ...], SeqS(SdoResult, 64)]  #: up to the first abort


@dataclass(frozen=True)
class SdoObjectInfo:
    """One entry of a node's object dictionary."""

    index: U16
    sub: U8
    name: ObjName  #: the addressing name
    data_type: Annotated[str, StrS(32, 1)]  #: CiA 301 name: UNSIGNED16, REAL32, ...
    access: Annotated[str, StrS(8, 1)]  #: ro, wo, rw, rwr, rww, const
    low: Annotated[SdoValue | None, OptS(ScalarS(finite=False))]  #: EDS LowLimit
    high: Annotated[SdoValue | None, OptS(ScalarS(finite=False))]  #: EDS HighLimit
    #: EDS DefaultValue for this node
    default: Annotated[SdoValue | None, OptS(ScalarS(finite=False))]
    pdo_mappable: bool  #: may be mapped into a PDO
    stored: bool  #: persisted by 0x1010:1 "save"


@dataclass(frozen=True)
class SdoInfoReply:
    """Data of the ACK of SDO_INFO."""

    node_id: NodeId
    objects: Annotated[tuple[SdoObjectInfo, ...], SeqS(SdoObjectInfo, 1024)]  #: in index order


# --- streams (server -> client) ------------------------------------------------------


@dataclass(frozen=True)
class StatusFigures:
    """The server core's part of a :class:`ServerStatus` (the session adds the rest)."""

    cycle: U64 = 0  #: cyclic-loop counter
    uptime_s: Seconds = 0.0
    ref_period_mean_s: Seconds = 0.0  #: rolling mean of the reference period; 0 = no data
    ref_window: U32 = 0  #: rolling-mean window (samples)
    refs_received: U64 = 0
    refs_rejected: U64 = 0
    rate_violations: U64 = 0
    comm_breaks: U64 = 0
    overruns: U64 = 0  #: cycles that missed their deadline
    cycle_jitter_p99_s: Seconds = 0.0  #: p99 of |cycle period - period| (recent cycles)
    comm_gaps_absorbed: U64 = 0  #: comm breaks whose references resumed within the hold
    refs_jump_refused: U64 = 0  #: first references refused: too far from the measured position


@dataclass(frozen=True)
class ServerStatus:
    """Periodic server status; also the heartbeat (the client is NOT_ALIVE after 1.5 s
    without one). Also the data of the ACK of GET_SERVER_STATUS."""

    MSG_TYPE: ClassVar[MessageType] = MessageType.SERVER_STATUS
    state: ServerState  #: the server state now
    rx_seq: U32  #: the highest client sequence number the server has processed (0 none)
    period_s: Seconds  #: the client period in force
    decode_errors: U64  #: messages rejected by the decoder since the server started
    cycle: U64  #: cyclic-loop counter
    uptime_s: Seconds  #: since the server started
    ref_period_mean_s: Seconds  #: rolling mean of the reference inter-arrival time; 0 = no data
    ref_window: U32  #: rolling-mean window (samples)
    refs_received: U64  #: reference messages received: applied plus refs_rejected
    refs_rejected: U64  #: reference messages dropped (state, schema, limits)
    rate_violations: U64  #: rolling mean left 2.0-4.44 ms
    comm_breaks: U64  #: comm-break recoveries
    overruns: U64  #: cycles that missed their deadline
    cycle_jitter_p99_s: Seconds = 0.0  #: p99 of |cycle period - period| (recent cycles)
    #: comm breaks whose references resumed within the hold (nothing tripped)
    comm_gaps_absorbed: U64 = 0
    #: first references after START_MOTORS refused: too far from the measured position
    refs_jump_refused: U64 = 0
    #: the server's last safety events, newest last: in the ACK of GET_SERVER_STATUS
    #: (empty in the periodic status)
    recent_safety_events: Annotated[tuple[SafetyRecord, ...],
                                    SeqS(SafetyRecord, SAFETY_HISTORY)] = ()

    @classmethod
    def make(cls, state: ServerState, rx_seq: int, period_s: float, decode_errors: int,
             figures: StatusFigures,
             recent_safety_events: tuple[SafetyRecord, ...] = ()) -> ServerStatus:
        """Combine the session's figures with the core's."""
        return cls(state, rx_seq, period_s, decode_errors, figures.cycle, figures.uptime_s,
                   figures.ref_period_mean_s, figures.ref_window, figures.refs_received,
                   figures.refs_rejected, figures.rate_violations, figures.comm_breaks,
                   figures.overruns, figures.cycle_jitter_p99_s, figures.comm_gaps_absorbed,
                   figures.refs_jump_refused, recent_safety_events)


@dataclass(frozen=True, eq=False)
class MotorStatus:
    """Per-cycle motor telemetry: ``records`` of :data:`MOTOR_STATUS_DTYPE`."""

    MSG_TYPE: ClassVar[MessageType] = MessageType.MOTOR_STATUS
    cycle: U64  #: the cyclic-loop counter of the sample (same in all streams of a cycle)
    records: Annotated[Records, RecordsS(MOTOR_STATUS_DTYPE, 0, MAX_MOTORS,
                                         _check_motor_status)]

    __eq__ = _records_eq

    def motors(self) -> list[MotorStatusRecord]:
        """The records as :class:`MotorStatusRecord` objects."""
        return _to_rows(MotorStatusRecord, self.records)

    @classmethod
    def build(cls, cycle: int, motors: Iterable[MotorStatusRecord]) -> MotorStatus:
        """From per-motor records."""
        return cls(cycle, _from_rows(MOTOR_STATUS_DTYPE, motors))


@dataclass(frozen=True, eq=False)
class Ft6Status:
    """Per-cycle FT6 telemetry: ``records`` of :data:`FT6_DTYPE`."""

    MSG_TYPE: ClassVar[MessageType] = MessageType.FT6_STATUS
    cycle: U64  #: as in MOTOR_STATUS
    records: Annotated[Records, RecordsS(FT6_DTYPE, 0, 16, _check_node_ids)]

    __eq__ = _records_eq

    def sensors(self) -> list[Ft6Record]:
        """The records as :class:`Ft6Record` objects."""
        return _to_rows(Ft6Record, self.records)


@dataclass(frozen=True, eq=False)
class ImuStatus:
    """Per-cycle IMU telemetry: ``records`` of :data:`IMU_DTYPE`."""

    MSG_TYPE: ClassVar[MessageType] = MessageType.IMU_STATUS
    cycle: U64  #: as in MOTOR_STATUS
    records: Annotated[Records, RecordsS(IMU_DTYPE, 0, 16, _check_node_ids)]

    __eq__ = _records_eq

    def sensors(self) -> list[ImuRecord]:
        """The records as :class:`ImuRecord` objects."""
        return _to_rows(ImuRecord, self.records)


@dataclass(frozen=True, eq=False)
class PowerStatus:
    """Per-cycle power-board telemetry: ``records`` of :data:`POWER_DTYPE`."""

    MSG_TYPE: ClassVar[MessageType] = MessageType.POWER_STATUS
    cycle: U64  #: as in MOTOR_STATUS
    records: Annotated[Records, RecordsS(POWER_DTYPE, 0, 16, _check_node_ids)]

    __eq__ = _records_eq

    def boards(self) -> list[PowerRecord]:
        """The records as :class:`PowerRecord` objects."""
        return _to_rows(PowerRecord, self.records)


@dataclass(frozen=True)
class SafetyEvent:
    """A safety event with its cause and the figures behind it
    (``{"ref_period_mean_s": 0.0051, "limit_s": 0.00444}``)."""

    MSG_TYPE: ClassVar[MessageType] = MessageType.SAFETY_EVENT
    cause: SafetyCause  #: why
    action: SafetyAction  #: what the server did
    state: ServerState  #: the server state after the action
    node_id: Annotated[int, IntS(0, 127)]  #: the node concerned, 0 = none
    emcy_code: U16  #: for EMCY, the error code; else 0
    detail: Text  #: one human-readable line
    #: the numbers behind it, SI units in the keys
    figures: Annotated[dict[str, float], FloatMapS(16)]
    #: ``safety.scope: arm``: the arm of the node whose fault it was (ARM_STOPPED: the
    #: arm stopped, the others run on); 0: robot-wide (scope robot, base node, rate, ...)
    arm: Annotated[int, IntS(0, 12)] = 0
    #: the motors the action stopped (RECOVERY, ARM_STOPPED); empty: none
    motor_ids: Annotated[tuple[int, ...], SeqS(IntS(1, 127), MAX_MOTORS)] = ()


#: how many safety events a server keeps for GET_SERVER_STATUS
SAFETY_HISTORY = 8


@dataclass(frozen=True)
class SafetyRecord:
    """One of the server's last safety events, as GET_SERVER_STATUS reports it."""

    age_s: Seconds  #: how long before this reply the server raised it
    event: SafetyEvent  #: the event as it was streamed


# --- the reply -------------------------------------------------------------------------

ReplyData = (ConnectReply | PingReply | ServerStatus | SlavesDescription | SdoReadReply
             | SdoWriteReply | SdoInfoReply)

#: cmd -> the type of the data of its ACK (``None``: an ACK carries nil)
REPLY_DATA: Mapping[MessageType, type | None] = {
    MessageType.CONNECT: ConnectReply,
    MessageType.TAKEOVER: ConnectReply,
    MessageType.PING: PingReply,
    MessageType.GET_SERVER_STATUS: ServerStatus,
    MessageType.GET_SLAVES_DESCRIPTION: SlavesDescription,
    MessageType.SDO_READ: SdoReadReply,
    MessageType.SDO_WRITE: SdoWriteReply,
    MessageType.SDO_INFO: SdoInfoReply,
}


@dataclass(frozen=True)
class Reply:
    """ACK (``status`` OK) or NACK of the request with sequence number ``re``.

    ``state`` is the server state after handling; for WRONG_STATE, ``allowed`` lists the
    states where the command is allowed (empty otherwise). ``data`` is the command's
    result (:data:`REPLY_DATA`) on ACK; nil on NACK, except SDO_ABORT which carries the
    SDO reply with the per-object abort codes.
    """

    MSG_TYPE: ClassVar[MessageType] = MessageType.REPLY
    re: Annotated[int, IntS(1, 0xFFFF_FFFF)]  #: the seq of the request answered
    cmd: MessageType  #: the type of the request answered
    status: Status  #: 0 = ACK
    reason: Text  #: human-readable; "" on ACK
    state: ServerState  #: the server state after handling the request
    #: WRONG_STATE: where the command is allowed; else empty
    allowed: Annotated[tuple[ServerState, ...], SeqS(ServerState, 8)] = ()
    data: Annotated[ReplyData | None, ReplyDataS()] = None  #: by cmd, see below

    @property
    def ok(self) -> bool:
        """An ACK."""
        return self.status == Status.OK


#: Every body class by its message type.
BODY_TYPES: Mapping[MessageType, type] = {
    cls.MSG_TYPE: cls
    for cls in (
        Connect, Disconnect, QuitServer, Ping, GetServerStatus, SetPeriod,
        GetSlavesDescription, StartMotors, StopMotors, ReleaseBrakes, EngageBrakes,
        SetGains, SetMotorRefs, SdoRead, SdoWrite, SdoInfo, SetLeds, Takeover,
        ResetFaults, InjectFault, Reply, ServerStatus,
        MotorStatus, Ft6Status, ImuStatus, PowerStatus, SafetyEvent,
    )
}

RequestBody = (Connect | Disconnect | QuitServer | Ping | GetServerStatus | SetPeriod
               | GetSlavesDescription | StartMotors | StopMotors | ReleaseBrakes
               | EngageBrakes | SetGains | SetMotorRefs | SdoRead | SdoWrite | SdoInfo
               | SetLeds | Takeover | ResetFaults | InjectFault)
StreamBody = ServerStatus | MotorStatus | Ft6Status | ImuStatus | PowerStatus | SafetyEvent
Body = RequestBody | Reply | StreamBody

_STREAM_DTYPES: Mapping[MessageType, np.dtype[np.void]] = {
    MessageType.SET_MOTOR_REFS: MOTOR_REF_DTYPE,
    MessageType.MOTOR_STATUS: MOTOR_STATUS_DTYPE,
    MessageType.FT6_STATUS: FT6_DTYPE,
    MessageType.IMU_STATUS: IMU_DTYPE,
    MessageType.POWER_STATUS: POWER_DTYPE,
}


def stream_layouts() -> tuple[StreamLayout, ...]:
    """The record layouts of every cyclic message, for :class:`SlavesDescription`."""
    out = []
    for msg_type, dtype in _STREAM_DTYPES.items():
        assert dtype.fields is not None
        flds = []
        for name in dtype.names or ():
            sub, offset = dtype.fields[name][:2]
            base, shape = (sub.base, sub.shape) if sub.shape else (sub, ())
            flds.append(FieldLayout(name, base.str, offset, math.prod(shape) if shape else 1))
        out.append(StreamLayout(msg_type, dtype.itemsize, tuple(flds)))
    return tuple(out)
