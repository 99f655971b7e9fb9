"""Documented exit codes of marmctl (README "Exit codes" lists the same table)."""

from __future__ import annotations

from enum import IntEnum


class ExitCode(IntEnum):
    """What a marmctl process returns; scripts and CI can branch on these."""

    OK = 0
    ERROR = 1  # any other failure (bad config, I/O, internal); diff/drift/check: differs
    USAGE = 2  # bad command line (click's own convention)
    TIMEOUT = 3  # no reply from the server in time (absent, other key), no telemetry
    #: the server refused the command (wrong state, not controller, out of range) or the
    #: robot did not follow in time (NACK TIMEOUT: drive not enabled, brake not confirmed)
    NACK = 4
    SDO_ABORT = 5  # an SDO abort code (0x05040000: the node did not answer the SDO)
    SAFETY_STOP = 6  # a safety check stopped the robot (rate, comm break, node lost, fault)
    INTERRUPTED = 130  # Ctrl-C, after the safe stop
