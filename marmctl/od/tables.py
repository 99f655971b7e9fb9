"""The CiA 301/402 tables: data types, NMT states, CiA 402 statusword masks, SDO abort
codes and EMCY error codes with their texts: the one copy of each in marmctl.

Tables only (no I/O, no canopen import): the wire protocol, the master, the server and the
CLI all read them from here. :func:`abort_text` names an SDO abort code the way CiA 301
(table "SDO abort codes") does, :func:`emcy_text` names an EMCY error code, falling back
to its error-code group when the exact code is not listed.
"""

from __future__ import annotations

from enum import IntEnum

__all__ = [
    "ABORT_CODES",
    "CIA402_STATUSWORD_MASKS",
    "EMCY_CODES",
    "ERROR_REGISTER_BITS",
    "MARM_VENDOR_ID",
    "MAX_PDO_BYTES",
    "RAW_TYPES",
    "SDO_PROTOCOL_TIMED_OUT",
    "Cia402State",
    "DataType",
    "NmtState",
    "abort_text",
    "emcy_text",
    "error_register_text",
]

#: Largest PDO payload (a CAN FD frame; classical CAN carries 8).
MAX_PDO_BYTES = 64

#: [DeviceInfo] VendorNumber of the MARM device classes ("MARM" in ASCII).
MARM_VENDOR_ID = 0x4D41524D

#: CiA 301 "SDO protocol timed out": the device did not answer in time (the one abort
#: worth a retry of an idempotent read).
SDO_PROTOCOL_TIMED_OUT = 0x05040000


class DataType(IntEnum):
    """CiA 301 basic data types (the ``DataType`` code of an EDS entry)."""

    BOOLEAN = 0x0001
    INTEGER8 = 0x0002
    INTEGER16 = 0x0003
    INTEGER32 = 0x0004
    UNSIGNED8 = 0x0005
    UNSIGNED16 = 0x0006
    UNSIGNED32 = 0x0007
    REAL32 = 0x0008
    VISIBLE_STRING = 0x0009
    OCTET_STRING = 0x000A
    UNICODE_STRING = 0x000B
    TIME_OF_DAY = 0x000C  #: 6 bytes (ms after midnight, days since 1984): kept as bytes
    TIME_DIFFERENCE = 0x000D  #: 6 bytes, as TIME_OF_DAY
    DOMAIN = 0x000F
    INTEGER24 = 0x0010
    REAL64 = 0x0011
    INTEGER40 = 0x0012
    INTEGER48 = 0x0013
    INTEGER56 = 0x0014
    INTEGER64 = 0x0015
    UNSIGNED24 = 0x0016
    UNSIGNED40 = 0x0018
    UNSIGNED48 = 0x0019
    UNSIGNED56 = 0x001A
    UNSIGNED64 = 0x001B

    @property
    def bits(self) -> int | None:
        """Size in bits; ``None`` for the variable-length string/domain types."""
        return _BITS.get(self)

    @property
    def is_signed(self) -> bool:
        """True for the INTEGERn types."""
        return self in _SIGNED

    @property
    def is_integer(self) -> bool:
        """True for INTEGERn and UNSIGNEDn (not BOOLEAN)."""
        return self in _SIGNED or self in _UNSIGNED

    @property
    def is_float(self) -> bool:
        """True for REAL32 and REAL64."""
        return self in (DataType.REAL32, DataType.REAL64)

    @property
    def is_string(self) -> bool:
        """True for the variable-length types (strings, DOMAIN)."""
        return self.bits is None

    @property
    def struct_format(self) -> str | None:
        """The little-endian :mod:`struct` code of a fixed-size type, or ``None`` for the
        odd-sized integers (24/40/48/56 bits) and the variable-length types."""
        return _FORMATS.get(self)

    def int_range(self) -> tuple[int, int] | None:
        """The (min, max) of an integer or BOOLEAN type, else ``None``."""
        if self is DataType.BOOLEAN:
            return 0, 1
        bits = self.bits
        if bits is None or not self.is_integer:
            return None
        if self.is_signed:
            return -(1 << (bits - 1)), (1 << (bits - 1)) - 1
        return 0, (1 << bits) - 1


_SIGNED = frozenset(
    {DataType.INTEGER8, DataType.INTEGER16, DataType.INTEGER24, DataType.INTEGER32,
     DataType.INTEGER40, DataType.INTEGER48, DataType.INTEGER56, DataType.INTEGER64}
)
_UNSIGNED = frozenset(
    {DataType.UNSIGNED8, DataType.UNSIGNED16, DataType.UNSIGNED24, DataType.UNSIGNED32,
     DataType.UNSIGNED40, DataType.UNSIGNED48, DataType.UNSIGNED56, DataType.UNSIGNED64}
)
_BITS: dict[DataType, int] = {
    DataType.BOOLEAN: 8,  # 1 bit in a PDO; one byte over SDO
    DataType.INTEGER8: 8, DataType.INTEGER16: 16, DataType.INTEGER24: 24,
    DataType.INTEGER32: 32, DataType.INTEGER40: 40, DataType.INTEGER48: 48,
    DataType.INTEGER56: 56, DataType.INTEGER64: 64,
    DataType.UNSIGNED8: 8, DataType.UNSIGNED16: 16, DataType.UNSIGNED24: 24,
    DataType.UNSIGNED32: 32, DataType.UNSIGNED40: 40, DataType.UNSIGNED48: 48,
    DataType.UNSIGNED56: 56, DataType.UNSIGNED64: 64,
    DataType.REAL32: 32, DataType.REAL64: 64,
}
_FORMATS: dict[DataType, str] = {
    DataType.BOOLEAN: "?",
    DataType.INTEGER8: "b", DataType.INTEGER16: "h", DataType.INTEGER32: "i",
    DataType.INTEGER64: "q",
    DataType.UNSIGNED8: "B", DataType.UNSIGNED16: "H", DataType.UNSIGNED32: "I",
    DataType.UNSIGNED64: "Q",
    DataType.REAL32: "f", DataType.REAL64: "d",
}


class NmtState(IntEnum):
    """CiA 301 NMT state of a node, as its latest heartbeat showed it (the heartbeat byte)."""

    INITIALISING = 0x00  #: boot-up
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F
    UNKNOWN = 0xFF  #: no heartbeat heard yet

    @classmethod
    def from_byte(cls, value: int) -> NmtState | None:
        """The state of a heartbeat byte (toggle bit 7 ignored for 0x04/0x05), or None."""
        for candidate in (value, value & 0x7F):
            if candidate != cls.UNKNOWN and candidate in cls._value2member_map_:
                return cls(candidate)
        return None


class Cia402State(IntEnum):
    """CiA 402 power state machine state, decoded from the statusword."""

    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7
    UNKNOWN = 255

    @classmethod
    def from_statusword(cls, statusword: int) -> Cia402State:
        """The state a statusword shows (CiA 402 masks); UNKNOWN for another pattern."""
        for mask, value, state in CIA402_STATUSWORD_MASKS:
            if statusword & mask == value:
                return state
        return cls.UNKNOWN


#: CiA 402 statusword (mask, value, state), in the order the standard lists them.
CIA402_STATUSWORD_MASKS: tuple[tuple[int, int, Cia402State], ...] = (
    (0x4F, 0x00, Cia402State.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, Cia402State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, Cia402State.READY_TO_SWITCH_ON),
    (0x6F, 0x23, Cia402State.SWITCHED_ON),
    (0x6F, 0x27, Cia402State.OPERATION_ENABLED),
    (0x6F, 0x07, Cia402State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, Cia402State.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, Cia402State.FAULT),
)


#: SDO abort code -> CiA 301 text.
ABORT_CODES: dict[int, str] = {
    0x05030000: "Toggle bit not alternated",
    0x05040000: "SDO protocol timed out",
    0x05040001: "Client/server command specifier not valid or unknown",
    0x05040002: "Invalid block size (block mode only)",
    0x05040003: "Invalid sequence number (block mode only)",
    0x05040004: "CRC error (block mode only)",
    0x05040005: "Out of memory",
    0x06010000: "Unsupported access to an object",
    0x06010001: "Attempt to read a write only object",
    0x06010002: "Attempt to write a read only object",
    0x06020000: "Object does not exist in the object dictionary",
    0x06040041: "Object cannot be mapped to the PDO",
    0x06040042: "The number and length of the objects to be mapped would exceed PDO length",
    0x06040043: "General parameter incompatibility reason",
    0x06040047: "General internal incompatibility in the device",
    0x06060000: "Access failed due to a hardware error",
    0x06070010: "Data type does not match, length of service parameter does not match",
    0x06070012: "Data type does not match, length of service parameter too high",
    0x06070013: "Data type does not match, length of service parameter too low",
    0x06090011: "Sub-index does not exist",
    0x06090030: "Value range of parameter exceeded (only for write access)",
    0x06090031: "Value of parameter written too high (download only)",
    0x06090032: "Value of parameter written too low (download only)",
    0x06090036: "Maximum value is less than minimum value",
    0x060A0023: "Resource not available: SDO connection",
    0x08000000: "General error",
    0x08000020: "Data cannot be transferred or stored to the application",
    0x08000021: "Data cannot be transferred or stored to the application because of local "
    "control",
    0x08000022: "Data cannot be transferred or stored to the application because of the "
    "present device state",
    0x08000023: "Object dictionary dynamic generation fails or no object dictionary is "
    "present",
    0x08000024: "No data available",
}

#: EMCY error code -> text (CiA 301 generic codes and the CiA 402 codes drives use).
EMCY_CODES: dict[int, str] = {
    0x0000: "Error reset or no error",
    0x1000: "Generic error",
    0x2000: "Current",
    0x2100: "Current, device input side",
    0x2200: "Current inside the device",
    0x2300: "Current, device output side",
    0x2310: "Continuous over current",
    0x2320: "Short circuit/earth leakage",
    0x3000: "Voltage",
    0x3100: "Mains voltage",
    0x3110: "Mains over-voltage",
    0x3120: "Mains under-voltage",
    0x3200: "Voltage inside the device",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x3300: "Output voltage",
    0x4000: "Temperature",
    0x4100: "Ambient temperature",
    0x4200: "Device temperature",
    0x4210: "Excess temperature device",
    0x4300: "Drive temperature",
    0x4310: "Excess temperature drive",
    0x5000: "Device hardware",
    0x5400: "Power section",
    0x5441: "Brake error",
    0x6000: "Device software",
    0x6100: "Internal software",
    0x6200: "User software",
    0x6300: "Data set",
    0x6320: "Parameter error",
    0x7000: "Additional modules",
    0x7100: "Power",
    0x7110: "Brake chopper",
    0x7120: "Motor",
    0x7121: "Motor blocked",
    0x7300: "Sensor",
    0x7305: "Incremental sensor 1 fault",
    0x7310: "Speed",
    0x7320: "Position",
    0x8000: "Monitoring",
    0x8100: "Communication",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "Life guard error or heartbeat error",
    0x8140: "Recovered from bus off",
    0x8150: "CAN-ID collision",
    0x8200: "Protocol error",
    0x8210: "PDO not processed due to length error",
    0x8220: "PDO length exceeded",
    0x8230: "DAM MPDO not processed, destination object not available",
    0x8240: "Unexpected SYNC data length",
    0x8250: "RPDO timeout",
    0x8400: "Velocity speed controller",
    0x8500: "Position controller",
    0x8600: "Positioning controller",
    0x8611: "Following error",
    0x8612: "Reference limit",
    0x9000: "External error",
    0xF000: "Additional functions",
    0xFF00: "Device specific",
}


def abort_text(code: int) -> str:
    """The CiA 301 text of an SDO abort code (``"unknown abort code"`` if unlisted)."""
    return ABORT_CODES.get(code, "unknown abort code")


def emcy_text(code: int) -> str:
    """The text of an EMCY error code, falling back to its group (``0x43xx`` -> ``0x4300``,
    then ``0x4000``); ``"Device specific"`` for ``0xFFxx``.
    """
    for key in (code, code & 0xFFF0, code & 0xFF00, code & 0xF000):
        text = EMCY_CODES.get(key)
        if text is not None:
            return text
    return "unknown error code"


#: The ``--type`` names of raw SDO access (objects outside the EDS) -> data type.
RAW_TYPES: dict[str, DataType] = {
    "u8": DataType.UNSIGNED8, "u16": DataType.UNSIGNED16, "u32": DataType.UNSIGNED32,
    "u64": DataType.UNSIGNED64, "i8": DataType.INTEGER8, "i16": DataType.INTEGER16,
    "i32": DataType.INTEGER32, "i64": DataType.INTEGER64, "f32": DataType.REAL32,
    "f64": DataType.REAL64, "bool": DataType.BOOLEAN, "str": DataType.VISIBLE_STRING,
    "hex": DataType.OCTET_STRING,
}


#: Error register (0x1001) bit -> name, CiA 301 (bit 6 is reserved).
ERROR_REGISTER_BITS: dict[int, str] = {
    0: "generic", 1: "current", 2: "voltage", 3: "temperature", 4: "communication",
    5: "device profile specific", 7: "manufacturer specific",
}


def error_register_text(register: int) -> str:
    """``"generic, temperature"`` for the set bits of an error register, ``"none"``."""
    names = [name for bit, name in ERROR_REGISTER_BITS.items() if register & (1 << bit)]
    return ", ".join(names) if names else "none"
