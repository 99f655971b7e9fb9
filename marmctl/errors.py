"""The one exception tree of marmctl.

Every error marmctl raises on purpose derives from :class:`MarmError`, so an
application can catch them all with one ``except`` clause, and the CLI maps them to
exit codes in one place::

    MarmError                  base of everything marmctl raises on purpose
    ├── ConfigError            a configuration file is missing, malformed or inconsistent
    └── MasterError            the CANopen master (marmctl.master)
        ├── SdoError           an SDO transfer failed
        │   ├── SdoValidationError   refused before sending (EDS access, type, limits, name)
        │   ├── SdoAbortError        the device aborted: .code and its CiA .text
        │   └── SdoTimeoutError      no (or an unexpected) SDO response in time
        ├── UnknownNodeError   a node id that is not in the configuration
        ├── PdoError           a PDO mapping cannot be compiled or configured
        ├── DiscoveryError     the bus does not match the configuration (.report)
        └── NodeLostError      a node stopped sending heartbeats

(The lead extends this tree; keep the drawing in step with the classes.)
"""

from __future__ import annotations

__all__ = [
    "ConfigError",
    "DiscoveryError",
    "MarmError",
    "MasterError",
    "NodeLostError",
    "PdoError",
    "SdoAbortError",
    "SdoError",
    "SdoTimeoutError",
    "SdoValidationError",
    "UnknownNodeError",
]


class MarmError(Exception):
    """Base class of all marmctl errors."""


class ConfigError(MarmError):
    """A configuration file is missing, malformed or inconsistent.

    The message names the file, the key and the line (``marm.yaml:12: nodes[3].id: ...``).
    """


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


class SdoAbortError(SdoError):
    """The device aborted an SDO transfer; carries the abort code and its CiA text.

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
