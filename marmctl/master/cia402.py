"""CiA 402 drive states from the statusword, and the controlword that leads to a state.

No I/O. The statusword masks are those of CiA 402 (ARCHITECTURE.md):
switch on disabled 0x4F -> 0x40, ready to switch on 0x6F -> 0x21, switched on
0x6F -> 0x23, operation enabled 0x6F -> 0x27, quick stop active 0x6F -> 0x07, fault
reaction active 0x4F -> 0x0F, fault 0x4F -> 0x08, not ready to switch on 0x4F -> 0x00.

:func:`controlword_towards` gives the controlword of the next step on the shortest path
from the current state to a target (one transition per cycle, as a master does over
the cyclic path); a fault is left with a rising edge of bit 7 (fault reset), so the
caller alternates 0x00 and 0x80 until the fault clears. :class:`Cia402Walk` applies it
to a set of drives over the cyclic exchange: one step per process image, written into
the output rows.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from enum import Enum, IntEnum
from typing import TYPE_CHECKING

from marmctl.od.tables import CIA402_STATUSWORD_MASKS

if TYPE_CHECKING:
    from marmctl.master.cyclic import OutputImage, ProcessImage
    from marmctl.master.pdo import PdoCodec

__all__ = ["Cia402Walk", "Controlword", "DriveState", "controlword_towards", "drive_state"]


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


#: the controlword's device-control command bits (CiA 402: 0-3 and 7, fault reset)
_COMMAND_BITS = 0x8F


class Cia402Walk:
    """Step drives' controlwords towards a CiA 402 state, one transition per image.

    The cyclic form of :func:`controlword_towards` for a set of drives: :meth:`step`
    reads each drive's statusword in a process image and writes the controlword of its
    next step into its output row. A drive already in ``target`` keeps its controlword if
    that holds the state; one that would lead away (a safe stop's "disable operation"
    the drive has not applied yet) is replaced by the holding one, and the drive counts
    as pending until a later image: a drive may show the target while its row already
    takes it out. Nothing here waits or locks: the
    caller feeds every new image and holds :attr:`OutputImage.lock
    <marmctl.master.cyclic.OutputImage>` when another thread writes the rows too.

    :param outputs: the output image the controlwords go into.
    :param tpdo_codecs: the drives' TPDO codecs (where each statusword is).
    :param node_ids: the drives.
    :param target: switch on disabled, ready to switch on, switched on or operation
        enabled.
    :raises ValueError: an unsupported target.
    :raises PdoError: a drive's RPDO does not map the Controlword or its TPDO the
        Statusword.
    """

    def __init__(self, outputs: OutputImage, tpdo_codecs: Mapping[int, PdoCodec],
                 node_ids: Iterable[int], target: DriveState) -> None:
        if target not in _ORDER:
            raise ValueError(f"Cia402Walk: unsupported target {target.value}")
        self.target = target
        self.node_ids = tuple(node_ids)
        self._rows = outputs.rows()
        #: (node id, statusword position in its TPDO row, controlword position in its
        #: RPDO row)
        self._drives = tuple((n, tpdo_codecs[n].field("Statusword"),
                              outputs.field(n, "Controlword")) for n in self.node_ids)

    def states(self, image: ProcessImage) -> dict[int, DriveState | None]:
        """Each drive's state in ``image`` (``None``: an undefined statusword)."""
        return {n: drive_state(int(image.row(n)[sw])) for n, sw, _ in self._drives}

    def pending(self, image: ProcessImage) -> list[int]:
        """The drives not in the target state in ``image`` (nothing is written)."""
        target = self.target
        return [n for n, sw, _ in self._drives
                if drive_state(int(image.row(n)[sw])) is not target]

    def step(self, image: ProcessImage) -> list[int]:
        """Write the next controlword of every drive not in the target state in
        ``image``.

        :return: those drives (empty: every drive is there).
        """
        target, rows = self.target, self._rows
        pending = []
        for n, sw, cw in self._drives:
            state = drive_state(int(image.row(n)[sw]))
            row = rows[n]
            if state is target:
                word = int(row[cw])
                hold = controlword_towards(state, target, word)
                if word & _COMMAND_BITS == hold:
                    continue
                row[cw] = (word & ~_COMMAND_BITS) | hold  # the other bits are not ours
                pending.append(n)
                continue
            pending.append(n)
            row[cw] = controlword_towards(state, target, int(row[cw]))
        return pending
