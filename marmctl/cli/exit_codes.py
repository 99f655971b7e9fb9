"""Documented exit codes of marmctl (README "Exit codes" lists the same table)."""

from __future__ import annotations

from enum import IntEnum


class ExitCode(IntEnum):
    """What a marmctl process returns; scripts and CI can branch on these."""

    OK = 0
    ERROR = 1  # any other failure (bad config, I/O, internal)
    USAGE = 2  # bad command line (click's own convention)
    TIMEOUT = 3  # no reply in time: server absent, bus node silent, brake not confirmed
    NACK = 4  # the server refused the command (wrong state, not controller, out of range)
    SDO_ABORT = 5  # a device answered an SDO with an abort code
    SAFETY_STOP = 6  # a safety check stopped the robot (rate, comm break, node lost, fault)
    INTERRUPTED = 130  # Ctrl-C, after the safe stop
