"""CiA 402 state machine: the whole transition table, the controlword decoding, the
statusword bits, and a walk by canopen's BaseNode402 over the lockstep emulator."""

from __future__ import annotations

import pytest
from emulatorkit import canopen_network, running_emulator, walk_402

from slave_emulators.cia402 import (
    SW_MASK,
    TRANSITIONS,
    Command,
    DeviceControl,
    IllegalTransition,
    State402,
    decode_controlword,
    state_bits,
    state_from_statusword,
    transition,
)

pytestmark = pytest.mark.timeout(60)


@pytest.mark.parametrize("state", list(State402), ids=lambda s: s.name)
@pytest.mark.parametrize("command", list(Command), ids=lambda c: c.name)
def test_every_state_command_pair(state: State402, command: Command) -> None:
    control = DeviceControl()
    control.state = state
    if (state, command) in TRANSITIONS:
        expected, number = TRANSITIONS[(state, command)]
        assert transition(state, command) == (expected, number)
        done = control.fire(command)
        assert done is not None and done.old is state and done.new is expected
        assert control.state is expected
    else:
        with pytest.raises(IllegalTransition):
            transition(state, command)
        assert control.fire(command) is None
        assert control.state is state  # ignored, as a drive does


def test_table_covers_the_cia402_transitions() -> None:
    numbers = {number for _, number in TRANSITIONS.values()}
    assert numbers == {str(n) for n in range(1, 17)} | {"3+4"}
    # every state can be left and (but NOT READY) entered
    sources = {state for state, _ in TRANSITIONS}
    targets = {target for target, _ in TRANSITIONS.values()}
    assert sources == set(State402)
    assert targets == set(State402) - {State402.NOT_READY_TO_SWITCH_ON}


@pytest.mark.parametrize(
    ("controlword", "previous", "command"),
    [
        (0x06, 0x00, Command.SHUTDOWN),
        (0x0E, 0x00, Command.SHUTDOWN),
        (0x07, 0x00, Command.SWITCH_ON),
        (0x0F, 0x00, Command.ENABLE_OPERATION),
        (0x00, 0x0F, Command.DISABLE_VOLTAGE),
        (0x0D, 0x00, Command.DISABLE_VOLTAGE),
        (0x02, 0x0F, Command.QUICK_STOP),
        (0x0B, 0x0F, Command.QUICK_STOP),
        (0x80, 0x00, Command.FAULT_RESET),
        (0x86, 0x06, Command.FAULT_RESET),
        (0x80, 0x80, Command.DISABLE_VOLTAGE),  # bit 7 held: no new edge
        (0x86, 0x80, Command.SHUTDOWN),
    ],
)
def test_decode_controlword(controlword: int, previous: int, command: Command) -> None:
    assert decode_controlword(controlword, previous) is command


def test_statusword_bits() -> None:
    for state, (mask, value) in SW_MASK.items():
        bits = state_bits(state)
        assert bits & mask == value, state
        assert state_from_statusword(bits) is state
    assert state_bits(State402.OPERATION_ENABLED) & 0x30 == 0x30  # voltage, no quick stop
    assert state_bits(State402.QUICK_STOP_ACTIVE) & 0x30 == 0x10  # quick stop active
    assert state_bits(State402.SWITCH_ON_DISABLED) & 0x10 == 0
    control = DeviceControl()
    control.initialised()
    word = control.statusword(warning=True, target_reached=True, internal_limit=True)
    assert word == 0x40 | 0x20 | 0x80 | 0x200 | 0x400 | 0x800


def test_controlword_walk_with_fault_reset_edge() -> None:
    control = DeviceControl()
    assert control.initialised() is not None
    assert control.state is State402.SWITCH_ON_DISABLED
    for word, state in (
        (0x06, State402.READY_TO_SWITCH_ON),
        (0x07, State402.SWITCHED_ON),
        (0x0F, State402.OPERATION_ENABLED),
        (0x02, State402.QUICK_STOP_ACTIVE),
        (0x0F, State402.OPERATION_ENABLED),
        (0x07, State402.SWITCHED_ON),
        (0x0F, State402.OPERATION_ENABLED),
    ):
        control.on_controlword(word)
        assert control.state is state
    assert control.on_controlword(0x0F) is None  # same command again: nothing happens
    assert [t.number for t in control.fault()] == ["13", "14"]
    assert control.state is State402.FAULT
    assert control.on_controlword(0x0F) is None  # enable is illegal in FAULT
    assert control.state is State402.FAULT
    done = control.on_controlword(0x8F)  # rising edge of bit 7
    assert done is not None and done.number == "15"
    assert control.state is State402.SWITCH_ON_DISABLED
    assert control.on_controlword(0x8F) is None  # bit 7 held high, 0x0F ignored in SOD


def test_basenode402_walk_over_the_lockstep_emulator() -> None:
    with running_emulator() as (emulator, _, channel), canopen_network(channel) as network:
        seen = walk_402(
            network,
            12,
            inject_fault=lambda: emulator.faults.encoder_fault(12),
            clear_fault=lambda: emulator.faults.encoder_fault(12, False),
        )
    assert seen == [
        "SWITCH ON DISABLED",
        "READY TO SWITCH ON",
        "SWITCHED ON",
        "OPERATION ENABLED",
        "FAULT",
        "OPERATION ENABLED",
        "SWITCH ON DISABLED",
    ]
