"""CiA 402 drive state machine ("power drive systems" device control).

Theory of operation
-------------------
The master commands the drive with the controlword (0x6040); the drive answers with its
state in the statusword (0x6041). :func:`decode_controlword` turns a controlword (and the
previous one, for the rising edge of bit 7) into a :class:`Command`; :data:`TRANSITIONS`,
the one transition table, maps ``(state, command)`` to the next state and the CiA 402
transition number. Drive-internal events use the same table: ``INITIALISED`` (the
automatic transition 1 after power-on), ``FAULT_DETECTED`` (13, from every state but the
fault states) and ``FAULT_REACTION_DONE`` (14). A pair that is not in the table raises
:class:`IllegalTransition` from :func:`transition` and changes nothing; the
:class:`DeviceControl` the drive uses ignores such commands, as a real drive does.

State of the power stage and the brake per state (applied by :mod:`slave_emulators.drive`):
only OPERATION ENABLED drives the motor; QUICK STOP ACTIVE holds the position and
engages the brake; every other state has the power stage off and the brake engaged.

Statusword bits: 0 ready to switch on, 1 switched on, 2 operation enabled, 3 fault,
4 voltage enabled, 5 quick stop (1 = *no* quick stop), 6 switch on disabled, 7 warning,
9 remote, 10 target reached, 11 internal limit active; the state bits follow the masks
``SW_MASK``/``SW_VALUE`` of CiA 402.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class State402(enum.Enum):
    """CiA 402 states."""

    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


class Command(enum.Enum):
    """Controlword commands and drive-internal events."""

    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch on"  # 0x07: also "disable operation" in OPERATION ENABLED
    ENABLE_OPERATION = "enable operation"  # 0x0F: "switch on + enable operation"
    DISABLE_VOLTAGE = "disable voltage"
    QUICK_STOP = "quick stop"
    FAULT_RESET = "fault reset"
    INITIALISED = "initialised"
    FAULT_DETECTED = "fault detected"
    FAULT_REACTION_DONE = "fault reaction done"


#: Commands the controlword can carry (the rest are drive-internal events).
CONTROLWORD_COMMANDS = frozenset(
    {
        Command.SHUTDOWN,
        Command.SWITCH_ON,
        Command.ENABLE_OPERATION,
        Command.DISABLE_VOLTAGE,
        Command.QUICK_STOP,
        Command.FAULT_RESET,
    }
)

_S = State402
_C = Command

#: The one transition table: (state, command) -> (next state, CiA 402 transition).
TRANSITIONS: dict[tuple[State402, Command], tuple[State402, str]] = {
    (_S.NOT_READY_TO_SWITCH_ON, _C.INITIALISED): (_S.SWITCH_ON_DISABLED, "1"),
    (_S.SWITCH_ON_DISABLED, _C.SHUTDOWN): (_S.READY_TO_SWITCH_ON, "2"),
    (_S.READY_TO_SWITCH_ON, _C.SWITCH_ON): (_S.SWITCHED_ON, "3"),
    (_S.READY_TO_SWITCH_ON, _C.ENABLE_OPERATION): (_S.OPERATION_ENABLED, "3+4"),
    (_S.SWITCHED_ON, _C.ENABLE_OPERATION): (_S.OPERATION_ENABLED, "4"),
    (_S.OPERATION_ENABLED, _C.SWITCH_ON): (_S.SWITCHED_ON, "5"),
    (_S.SWITCHED_ON, _C.SHUTDOWN): (_S.READY_TO_SWITCH_ON, "6"),
    (_S.READY_TO_SWITCH_ON, _C.DISABLE_VOLTAGE): (_S.SWITCH_ON_DISABLED, "7"),
    (_S.READY_TO_SWITCH_ON, _C.QUICK_STOP): (_S.SWITCH_ON_DISABLED, "7"),
    (_S.OPERATION_ENABLED, _C.SHUTDOWN): (_S.READY_TO_SWITCH_ON, "8"),
    (_S.OPERATION_ENABLED, _C.DISABLE_VOLTAGE): (_S.SWITCH_ON_DISABLED, "9"),
    (_S.SWITCHED_ON, _C.DISABLE_VOLTAGE): (_S.SWITCH_ON_DISABLED, "10"),
    (_S.SWITCHED_ON, _C.QUICK_STOP): (_S.SWITCH_ON_DISABLED, "10"),
    (_S.OPERATION_ENABLED, _C.QUICK_STOP): (_S.QUICK_STOP_ACTIVE, "11"),
    (_S.QUICK_STOP_ACTIVE, _C.DISABLE_VOLTAGE): (_S.SWITCH_ON_DISABLED, "12"),
    **{
        (state, _C.FAULT_DETECTED): (_S.FAULT_REACTION_ACTIVE, "13")
        for state in (
            _S.NOT_READY_TO_SWITCH_ON,
            _S.SWITCH_ON_DISABLED,
            _S.READY_TO_SWITCH_ON,
            _S.SWITCHED_ON,
            _S.OPERATION_ENABLED,
            _S.QUICK_STOP_ACTIVE,
        )
    },
    (_S.FAULT_REACTION_ACTIVE, _C.FAULT_REACTION_DONE): (_S.FAULT, "14"),
    (_S.FAULT, _C.FAULT_RESET): (_S.SWITCH_ON_DISABLED, "15"),
    (_S.QUICK_STOP_ACTIVE, _C.ENABLE_OPERATION): (_S.OPERATION_ENABLED, "16"),
}

#: Statusword state bits (mask, value) per state, as in CiA 402.
SW_MASK: dict[State402, tuple[int, int]] = {
    _S.NOT_READY_TO_SWITCH_ON: (0x4F, 0x00),
    _S.SWITCH_ON_DISABLED: (0x4F, 0x40),
    _S.READY_TO_SWITCH_ON: (0x6F, 0x21),
    _S.SWITCHED_ON: (0x6F, 0x23),
    _S.OPERATION_ENABLED: (0x6F, 0x27),
    _S.QUICK_STOP_ACTIVE: (0x6F, 0x07),
    _S.FAULT_REACTION_ACTIVE: (0x4F, 0x0F),
    _S.FAULT: (0x4F, 0x08),
}

SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11

#: States where the power stage has its supply (statusword bit 4).
_VOLTAGE_ENABLED = frozenset(
    {
        _S.READY_TO_SWITCH_ON,
        _S.SWITCHED_ON,
        _S.OPERATION_ENABLED,
        _S.QUICK_STOP_ACTIVE,
        _S.FAULT_REACTION_ACTIVE,
    }
)
#: States where bit 5 (quick stop, active low) reads 1.
_NO_QUICK_STOP = frozenset(
    {_S.SWITCH_ON_DISABLED, _S.READY_TO_SWITCH_ON, _S.SWITCHED_ON, _S.OPERATION_ENABLED}
)


class IllegalTransition(Exception):
    """A (state, command) pair that is not in :data:`TRANSITIONS`."""


def transition(state: State402, command: Command) -> tuple[State402, str]:
    """The next state and CiA 402 transition number of ``command`` in ``state``.

    :raises IllegalTransition: if the pair is not in :data:`TRANSITIONS`.
    """
    try:
        return TRANSITIONS[(state, command)]
    except KeyError:
        raise IllegalTransition(f"{command.value!r} is not allowed in {state.value!r}") from None


def decode_controlword(controlword: int, previous: int) -> Command | None:
    """The command a controlword carries (CiA 402 table 48).

    A rising edge of bit 7 is FAULT RESET; otherwise bits 0-3 decide (bit 7 held high is
    ignored). Returns ``None`` for a controlword that names no command.
    """
    if controlword & 0x80 and not previous & 0x80:
        return Command.FAULT_RESET
    low = controlword & 0x0F
    if not low & 0b0010:
        return Command.DISABLE_VOLTAGE
    if low & 0b0110 == 0b0010:
        return Command.QUICK_STOP
    if low & 0b0111 == 0b0110:
        return Command.SHUTDOWN
    if low == 0b0111:
        return Command.SWITCH_ON
    if low == 0b1111:
        return Command.ENABLE_OPERATION
    return None


def _state_bits(state: State402) -> int:
    bits = SW_MASK[state][1]
    if state in _VOLTAGE_ENABLED:
        bits |= SW_VOLTAGE_ENABLED
    if state in _NO_QUICK_STOP:
        bits |= SW_QUICK_STOP
    return bits


_STATE_BITS = {state: _state_bits(state) for state in State402}


def state_bits(state: State402) -> int:
    """Statusword bits 0-6 of ``state`` (voltage enabled and quick stop included)."""
    return _STATE_BITS[state]


def state_from_statusword(statusword: int) -> State402 | None:
    """The state a statusword shows (``None`` if none matches)."""
    for state, (mask, value) in SW_MASK.items():
        if statusword & mask == value:
            return state
    return None


@dataclass(frozen=True)
class Transition:
    """A transition that happened."""

    old: State402
    new: State402
    number: str
    command: Command


class DeviceControl:
    """The state machine of one drive; starts in NOT READY TO SWITCH ON."""

    def __init__(self) -> None:
        self.state = State402.NOT_READY_TO_SWITCH_ON
        self.last_controlword = 0

    def reset(self) -> None:
        """Power-on: back to NOT READY TO SWITCH ON (then :meth:`initialised`)."""
        self.state = State402.NOT_READY_TO_SWITCH_ON
        self.last_controlword = 0

    def fire(self, command: Command) -> Transition | None:
        """Apply ``command``; an illegal one is ignored (``None``)."""
        try:
            new, number = transition(self.state, command)
        except IllegalTransition:
            return None
        old, self.state = self.state, new
        return Transition(old, new, number, command)

    def on_controlword(self, controlword: int) -> Transition | None:
        """Process a written controlword (edge detection included)."""
        command = decode_controlword(controlword, self.last_controlword)
        self.last_controlword = controlword
        return self.fire(command) if command is not None else None

    def initialised(self) -> Transition | None:
        """Automatic transition 1 once the drive has initialised."""
        return self.fire(Command.INITIALISED)

    def fault(self) -> list[Transition]:
        """A fault was detected: 13 then (the reaction is immediate) 14."""
        done = []
        first = self.fire(Command.FAULT_DETECTED)
        if first is not None:
            done.append(first)
        second = self.fire(Command.FAULT_REACTION_DONE)
        if second is not None:
            done.append(second)
        return done

    @property
    def operation_enabled(self) -> bool:
        """Only OPERATION ENABLED drives the motor."""
        return self.state is State402.OPERATION_ENABLED

    @property
    def faulted(self) -> bool:
        """FAULT or FAULT REACTION ACTIVE."""
        return self.state in (State402.FAULT, State402.FAULT_REACTION_ACTIVE)

    def statusword(
        self, *, warning: bool = False, target_reached: bool = False, internal_limit: bool = False
    ) -> int:
        """The statusword of the current state (bit 9 remote always set)."""
        word = _STATE_BITS[self.state] | SW_REMOTE
        if warning:
            word |= SW_WARNING
        if target_reached:
            word |= SW_TARGET_REACHED
        if internal_limit:
            word |= SW_INTERNAL_LIMIT
        return word
