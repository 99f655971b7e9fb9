"""NMT slave state machine (CiA 301 §7.3.2).

Theory of operation
-------------------
A node powers up in INITIALISING, loads its object dictionary, sends its boot-up message
(0x700 + id, one byte 0x00) and enters PRE-OPERATIONAL by itself (``BOOT_COMPLETE``). The
master's NMT commands (COB-ID 0x000: command specifier, node id or 0 for all) move it
between PRE-OPERATIONAL, OPERATIONAL and STOPPED; RESET NODE and RESET COMMUNICATION
take it back to INITIALISING from any state, after which it boots again. What a state
allows: SDO in PRE-OPERATIONAL and OPERATIONAL, PDOs only in OPERATIONAL, EMCY in
PRE-OPERATIONAL and OPERATIONAL, heartbeat (the state byte) in every state but
INITIALISING, NMT commands always.

``TRANSITIONS`` is the one table of legal transitions; :func:`transition` raises
:class:`IllegalTransition` for any other pair and changes nothing.
"""

from __future__ import annotations

import enum


class NmtState(enum.IntEnum):
    """NMT states; the values are the heartbeat state bytes."""

    INITIALISING = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class NmtEvent(enum.IntEnum):
    """NMT commands (values = command specifiers) and the internal boot completion."""

    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82
    BOOT_COMPLETE = 0x100


class IllegalTransition(Exception):
    """A (state, event) pair that is not in :data:`TRANSITIONS`."""


_S = NmtState
_E = NmtEvent

#: The one transition table: (state, event) -> next state.
TRANSITIONS: dict[tuple[NmtState, NmtEvent], NmtState] = {
    (_S.INITIALISING, _E.BOOT_COMPLETE): _S.PRE_OPERATIONAL,
    **{
        (state, event): target
        for state in (_S.PRE_OPERATIONAL, _S.OPERATIONAL, _S.STOPPED)
        for event, target in (
            (_E.START, _S.OPERATIONAL),
            (_E.STOP, _S.STOPPED),
            (_E.ENTER_PRE_OPERATIONAL, _S.PRE_OPERATIONAL),
            (_E.RESET_NODE, _S.INITIALISING),
            (_E.RESET_COMMUNICATION, _S.INITIALISING),
        )
    },
    # A reset command during initialisation restarts it.
    (_S.INITIALISING, _E.RESET_NODE): _S.INITIALISING,
    (_S.INITIALISING, _E.RESET_COMMUNICATION): _S.INITIALISING,
}


def transition(state: NmtState, event: NmtEvent) -> NmtState:
    """The state after ``event`` in ``state``.

    :raises IllegalTransition: if the pair is not in :data:`TRANSITIONS`.
    """
    try:
        return TRANSITIONS[(state, event)]
    except KeyError:
        raise IllegalTransition(f"NMT {event.name} is not allowed in {state.name}") from None


def sdo_allowed(state: NmtState) -> bool:
    """SDO is served in PRE-OPERATIONAL and OPERATIONAL."""
    return state in (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL)


def pdo_allowed(state: NmtState) -> bool:
    """PDOs are exchanged only in OPERATIONAL."""
    return state is NmtState.OPERATIONAL


def emcy_allowed(state: NmtState) -> bool:
    """EMCY is produced in PRE-OPERATIONAL and OPERATIONAL."""
    return state in (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL)
