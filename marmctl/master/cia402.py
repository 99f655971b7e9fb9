"""CiA 402 drive states from the statusword, and the controlword that leads to a state.

Pure functions, no I/O. The statusword masks are those of CiA 402 (ARCHITECTURE.md):
switch on disabled 0x4F -> 0x40, ready to switch on 0x6F -> 0x21, switched on
0x6F -> 0x23, operation enabled 0x6F -> 0x27, quick stop active 0x6F -> 0x07, fault
reaction active 0x4F -> 0x0F, fault 0x4F -> 0x08, not ready to switch on 0x4F -> 0x00.

:func:`controlword_towards` gives the controlword of the next step on the shortest path
from the current state to a target (one transition per cycle, as a master does over
the cyclic path); a fault is left with a rising edge of bit 7 (fault reset), so the
caller alternates 0x00 and 0x80 until the fault clears.
"""

from __future__ import annotations

from enum import Enum, IntEnum

from marmctl.od.tables import CIA402_STATUSWORD_MASKS

__all__ = ["Controlword", "DriveState", "controlword_towards", "drive_state"]


class DriveState(Enum):
    """The CiA 402 power state machine states."""

    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


class Controlword(IntEnum):
    """CiA 402 controlword commands."""

    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007
    ENABLE_OPERATION = 0x000F
    FAULT_RESET = 0x0080


#: the CiA 402 masks of :mod:`marmctl.od.tables`, naming this module's states
_MASKS = tuple((mask, value, DriveState[state.name])
               for mask, value, state in CIA402_STATUSWORD_MASKS)


def drive_state(statusword: int) -> DriveState | None:
    """The state a statusword reports (``None`` for an undefined bit pattern)."""
    for mask, value, state in _MASKS:
        if statusword & mask == value:
            return state
    return None


_ORDER = (
    DriveState.SWITCH_ON_DISABLED,
    DriveState.READY_TO_SWITCH_ON,
    DriveState.SWITCHED_ON,
    DriveState.OPERATION_ENABLED,
)
_UP = {
    DriveState.SWITCH_ON_DISABLED: Controlword.SHUTDOWN,
    DriveState.READY_TO_SWITCH_ON: Controlword.SWITCH_ON,
    DriveState.SWITCHED_ON: Controlword.ENABLE_OPERATION,
}
_DOWN = {
    DriveState.OPERATION_ENABLED: Controlword.SWITCH_ON,  # disable operation
    DriveState.SWITCHED_ON: Controlword.SHUTDOWN,
    DriveState.READY_TO_SWITCH_ON: Controlword.DISABLE_VOLTAGE,
}


def controlword_towards(
    current: DriveState | None, target: DriveState, previous_controlword: int = 0
) -> int:
    """The controlword to send now to move from ``current`` one step towards ``target``.

    ``target`` must be one of switch on disabled, ready to switch on, switched on,
    operation enabled. From FAULT the answer alternates 0x0000 / 0x0080 (a rising edge
    of bit 7 resets the fault) based on ``previous_controlword``; from quick stop it is
    disable voltage.

    :raises ValueError: an unsupported target.
    """
    if target not in _ORDER:
        raise ValueError(f"controlword_towards: unsupported target {target.value}")
    if current in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
        return 0x0000 if previous_controlword & 0x80 else int(Controlword.FAULT_RESET)
    if current in (None, DriveState.NOT_READY_TO_SWITCH_ON):
        return int(Controlword.DISABLE_VOLTAGE)
    if current is DriveState.QUICK_STOP_ACTIVE:
        return int(Controlword.DISABLE_VOLTAGE)
    here, there = _ORDER.index(current), _ORDER.index(target)
    if here < there:
        return int(_UP[current])
    if here > there:
        return int(_DOWN[current])
    # Hold the state: the controlword that keeps it.
    return int({
        DriveState.SWITCH_ON_DISABLED: Controlword.DISABLE_VOLTAGE,
        DriveState.READY_TO_SWITCH_ON: Controlword.SHUTDOWN,
        DriveState.SWITCHED_ON: Controlword.SWITCH_ON,
        DriveState.OPERATION_ENABLED: Controlword.ENABLE_OPERATION,
    }[current])
