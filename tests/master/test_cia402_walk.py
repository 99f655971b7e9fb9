"""Unit tests of :class:`~marmctl.master.cia402.Cia402Walk`: the walk's controlwords go to
the emulator's CiA 402 device control (the drive's own state machine), its statuswords
come back in process images built from the MARM drive's real PDO codecs; no bus."""

from __future__ import annotations

from pathlib import Path

import pytest

from marmctl.errors import PdoError
from marmctl.master.cia402 import Cia402Walk, Controlword, DriveState
from marmctl.master.cyclic import OutputImage, ProcessImage
from marmctl.master.od import load_eds
from marmctl.master.pdo import PdoCodec, PdoDirection, compile_default_pdo
from slave_emulators.cia402 import DeviceControl, State402

EDS = Path(__file__).resolve().parents[2] / "eds"
NODES = (11, 12, 13)


class Drives:
    """Three drives' device controls behind an output image and a process image."""

    def __init__(self) -> None:
        eds = load_eds(EDS / "marm_drive.eds")
        self.rpdo = {}
        self.tpdo: dict[int, PdoCodec] = {}
        for n in NODES:
            rpdo = compile_default_pdo(eds, n, PdoDirection.RPDO)
            tpdo = compile_default_pdo(eds, n, PdoDirection.TPDO)
            assert rpdo is not None and tpdo is not None
            self.rpdo[n], self.tpdo[n] = rpdo, tpdo
        self.outputs = OutputImage(self.rpdo)
        self.control = {n: DeviceControl() for n in NODES}
        for c in self.control.values():
            c.initialised()  # switch on disabled
        self.cycle = 0

    def controlword(self, n: int) -> int:
        return int(self.outputs.get(n, "Controlword"))

    def image(self) -> ProcessImage:
        """The drives' statuswords, as the TPDOs of the next SYNC carry them."""
        self.cycle += 1
        values = []
        for n in NODES:
            row = list(self.tpdo[n].defaults())
            row[self.tpdo[n].field("Statusword")] = self.control[n].statusword()
            values.append(tuple(row))
        return ProcessImage(self.cycle, 0.0, NODES, {n: i for i, n in enumerate(NODES)},
                            tuple(self.tpdo[n] for n in NODES), values, ())

    def apply(self) -> None:
        """Each drive processes the controlword of its RPDO (as at a SYNC)."""
        for n in NODES:
            self.control[n].on_controlword(self.controlword(n))

    def walk(self, walk: Cia402Walk, max_images: int = 20) -> list[list[int]]:
        """Run the walk until it is done; the controlwords it wrote, image by image."""
        written = []
        for _ in range(max_images):
            if not walk.step(self.image()):
                return written
            written.append([self.controlword(n) for n in NODES])
            self.apply()
        raise AssertionError(f"the walk did not end: {walk.states(self.image())}")


@pytest.fixture
def drives() -> Drives:
    return Drives()


def test_walk_up_to_operation_enabled_one_transition_per_image(drives: Drives) -> None:
    walk = Cia402Walk(drives.outputs, drives.tpdo, NODES, DriveState.OPERATION_ENABLED)
    written = drives.walk(walk)
    assert [w[0] for w in written] == [Controlword.SHUTDOWN, Controlword.SWITCH_ON,
                                       Controlword.ENABLE_OPERATION]
    assert all(c.state is State402.OPERATION_ENABLED for c in drives.control.values())
    image = drives.image()
    assert walk.pending(image) == [] and walk.step(image) == []
    assert set(walk.states(image).values()) == {DriveState.OPERATION_ENABLED}


def test_walk_down_to_switch_on_disabled(drives: Drives) -> None:
    drives.walk(Cia402Walk(drives.outputs, drives.tpdo, NODES,
                           DriveState.OPERATION_ENABLED))
    written = drives.walk(Cia402Walk(drives.outputs, drives.tpdo, NODES,
                                     DriveState.SWITCH_ON_DISABLED))
    assert [w[0] for w in written] == [Controlword.SWITCH_ON, Controlword.SHUTDOWN,
                                       Controlword.DISABLE_VOLTAGE]
    assert all(c.state is State402.SWITCH_ON_DISABLED for c in drives.control.values())


def test_a_drive_already_there_keeps_its_controlword(drives: Drives) -> None:
    drives.control[12].on_controlword(int(Controlword.SHUTDOWN))  # 12: ready to switch on
    drives.outputs.set(12, "Controlword", int(Controlword.SHUTDOWN))
    walk = Cia402Walk(drives.outputs, drives.tpdo, NODES, DriveState.READY_TO_SWITCH_ON)
    image = drives.image()
    assert walk.pending(image) == [11, 13]
    assert drives.controlword(11) == 0  # pending() writes nothing
    assert walk.step(image) == [11, 13]
    assert [drives.controlword(n) for n in NODES] == [Controlword.SHUTDOWN] * 3
    drives.apply()
    assert walk.step(drives.image()) == []


def test_a_drive_there_whose_controlword_would_take_it_out_gets_the_holding_one(
        drives: Drives) -> None:
    """A safe stop's "disable operation" in 12's row, not applied yet: the image still
    shows 12 operation enabled, and a walk to it must not stop there (the drive would
    disable right after, and stay so)."""
    drives.walk(Cia402Walk(drives.outputs, drives.tpdo, NODES,
                           DriveState.OPERATION_ENABLED))
    drives.outputs.set(12, "Controlword", int(Controlword.SWITCH_ON))  # disable operation
    walk = Cia402Walk(drives.outputs, drives.tpdo, NODES, DriveState.OPERATION_ENABLED)
    image = drives.image()
    assert set(walk.states(image).values()) == {DriveState.OPERATION_ENABLED}
    assert walk.step(image) == [12]
    assert [drives.controlword(n) for n in NODES] == [Controlword.ENABLE_OPERATION] * 3
    drives.apply()
    assert walk.step(drives.image()) == []
    assert all(c.state is State402.OPERATION_ENABLED for c in drives.control.values())


def test_a_fault_is_reset_by_a_rising_edge_then_the_walk_goes_on(drives: Drives) -> None:
    drives.control[13].fault()
    walk = Cia402Walk(drives.outputs, drives.tpdo, NODES, DriveState.SWITCHED_ON)
    assert walk.states(drives.image())[13] is DriveState.FAULT
    written = drives.walk(walk)
    # 13: fault reset (0x80) -> switch on disabled, then shutdown, switch on
    assert [w[2] for w in written] == [Controlword.FAULT_RESET, Controlword.SHUTDOWN,
                                       Controlword.SWITCH_ON]
    assert all(c.state is State402.SWITCHED_ON for c in drives.control.values())


def test_a_fault_that_stays_alternates_the_reset_edge(drives: Drives) -> None:
    drives.control[11].fault()
    walk = Cia402Walk(drives.outputs, drives.tpdo, [11], DriveState.SWITCH_ON_DISABLED)
    words = []
    for _ in range(4):
        assert walk.step(drives.image()) == [11]
        words.append(drives.controlword(11))  # the drive does not apply it: still faulted
    assert words == [0x80, 0x00, 0x80, 0x00]


def test_refusals(drives: Drives) -> None:
    with pytest.raises(ValueError, match="unsupported target"):
        Cia402Walk(drives.outputs, drives.tpdo, NODES, DriveState.FAULT)
    eds = load_eds(EDS / "marm_drive.eds")
    no_statusword = compile_default_pdo(eds, 11, PdoDirection.TPDO,
                                        objects=["brake_status"])
    assert no_statusword is not None
    with pytest.raises(PdoError):
        Cia402Walk(drives.outputs, {11: no_statusword}, [11], DriveState.SWITCHED_ON)
