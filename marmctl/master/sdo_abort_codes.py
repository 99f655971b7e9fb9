"""CiA 301 SDO abort codes and CiA 301/402 emergency error codes with their texts.

Tables only (no I/O): :func:`abort_text` names an SDO abort code the way CiA 301
(table "SDO abort codes") does, :func:`emcy_text` names an EMCY error code, falling back
to its error-code group when the exact code is not listed.
"""

from __future__ import annotations

__all__ = ["ABORT_CODES", "EMCY_CODES", "abort_text", "emcy_text"]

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
