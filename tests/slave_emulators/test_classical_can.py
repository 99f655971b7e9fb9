"""A classical-CAN MARM (``bus.fd: false``): 8-byte PDOs, several per node, and python
canopen's BaseNode402 driving a drive through them as its users write it."""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator
from pathlib import Path

import can
import canopen
import pytest
from emulatorkit import CONFIG, DRIVE_EDS, DRIVE_IDS, NODE_IDS, running_emulator

from slave_emulators.drive import CLASSICAL_RPDOS, CLASSICAL_TPDOS
from slave_emulators.emulated_robot import EmulatedRobot
from slave_emulators.marmsim import Hub
from slave_emulators.topology import TopologyError, load_topology

ROOT = CONFIG.parents[1]


def classical_config(directory: Path, fd: str = "false") -> Path:
    """configs/marm.yaml with ``bus.fd: <fd>``, its relative paths made absolute."""
    text = CONFIG.read_text().replace("fd: true", f"fd: {fd}")
    text = text.replace("../eds/", f"{ROOT / 'eds'}/").replace(
        "urdf: urdf/", f"urdf: {CONFIG.parent / 'urdf'}/")
    path = directory / "marm_classic.yaml"
    path.write_text(text)
    return path


def pdo_frames(bus: can.BusABC, timeout_s: float = 1.0) -> list[can.Message]:
    """The PDO frames (COB-IDs 0x180-0x57F) received within ``timeout_s``."""
    out = []
    deadline = time.monotonic() + timeout_s
    while (msg := bus.recv(max(0.0, deadline - time.monotonic()))) is not None:
        if 0x180 <= msg.arbitration_id < 0x580:
            out.append(msg)
    return out


def test_topology_reads_bus_fd(tmp_path: Path) -> None:
    assert load_topology(CONFIG).fd is True
    assert load_topology(classical_config(tmp_path)).fd is False
    with pytest.raises(TopologyError, match=r"bus\.fd must be true or false"):
        load_topology(classical_config(tmp_path, fd="'no'"))


def test_classical_emulator_sends_only_8_byte_classical_pdos(tmp_path: Path) -> None:
    with running_emulator(config=classical_config(tmp_path)) as (_, master, _):
        master.nmt(0x01)
        master.clear()
        master.sync()
        frames = master.wait_count(0x180 + 40, 1)  # the IMU's TPDO1
        time.sleep(0.2)
        frames = master.frames(lambda m: 0x180 <= m.arbitration_id < 0x580)
    assert frames and all(not m.is_fd and len(m.data) <= 8 for m in frames)
    cob_ids = {m.arbitration_id for m in frames}
    for drive in DRIVE_IDS:  # TPDO1-4 at the CiA 301 COB-IDs
        assert {0x180 + drive, 0x280 + drive, 0x380 + drive, 0x480 + drive} <= cob_ids
    # 18 drives x 4, 3 FT6 x 4, power board 4, IMU 6 (44 bytes: TPDO5/6 at id + 0x1C0/0x2C0)
    assert len(frames) == 18 * 4 + 3 * 4 + 4 + 6
    assert {0x180 + 40 + 0x40, 0x280 + 40 + 0x40} <= cob_ids


def test_classical_drive_mapping_is_the_documented_one(tmp_path: Path) -> None:
    with running_emulator(config=classical_config(tmp_path)) as (emulator, _, _):
        store = emulator.nodes[12].store
        for comm, mapping, layout in ((0x1800, 0x1A00, CLASSICAL_TPDOS),
                                      (0x1400, 0x1600, CLASSICAL_RPDOS)):
            for n, entries in enumerate(layout):
                assert store.values[(mapping + n, 0)] == len(entries)
                assert [store.values[(mapping + n, s + 1)] for s in range(len(entries))] \
                    == entries
                base = 0x180 if comm == 0x1800 else 0x200
                assert store.values[(comm + n, 1)] == base + 0x100 * n + 12


def test_classical_emulator_refuses_a_mapping_longer_than_8_bytes(tmp_path: Path) -> None:
    with running_emulator(config=classical_config(tmp_path)) as (_, master, _):
        # RPDO2 of drive 12 (2 entries of 32 bits): a third 32-bit entry makes 12 bytes
        sdo = master.sdo
        assert sdo(12, bytes([0x2F, 0x01, 0x16, 0x00, 0, 0, 0, 0])) is not None  # count 0
        sdo(12, bytes([0x23, 0x01, 0x16, 0x03]) + (0x20020520).to_bytes(4, "little"))
        response = sdo(12, bytes([0x2F, 0x01, 0x16, 0x00, 3, 0, 0, 0]))
    assert response is not None and response[0] == 0x80
    assert int.from_bytes(response[4:8], "little") == 0x06040042


def test_fd_emulator_keeps_fd_frames_for_short_pdos() -> None:
    """CANopen FD: a PDO that would fit 8 bytes still goes out as FD on an FD bus."""
    with running_emulator() as (_, master, _):
        sdo = master.sdo
        # shorten drive 12's TPDO1 to the statusword (2 bytes)
        assert sdo(12, bytes([0x2F, 0x00, 0x1A, 0x00, 1, 0, 0, 0])) is not None
        master.nmt(0x01)
        master.clear()
        master.sync()
        frame = master.wait_count(0x180 + 12, 1)[0]
    assert frame.is_fd and len(frame.data) == 2


@contextlib.contextmanager
def classical_marmsim(config: Path) -> Iterator[str]:
    """An emulator of ``config`` in realtime mode on a marmsim hub; yields the channel."""
    with Hub() as hub:
        channel = f"{hub.host}:{hub.port}"
        emulator_bus = can.Bus(interface="marmsim", channel=channel, fd=True)
        emulator = EmulatedRobot(config, emulator_bus, mode="realtime")
        try:
            emulator.start()
            yield channel
        finally:
            emulator.stop()
            emulator_bus.shutdown()


def test_basenode402_walks_a_classical_drive_through_its_pdos(tmp_path: Path) -> None:
    """canopen 2.4 as its users write it: SYNC producer, a periodic RPDO, statusword by
    TPDO; a classical listener (``can.logger`` without ``--fd``) hears every PDO."""
    logging.getLogger("canopen.pdo.base").setLevel(logging.ERROR)
    with classical_marmsim(classical_config(tmp_path)) as channel:
        listener = can.Bus(interface="marmsim", channel=channel, fd=False)
        network = canopen.Network()
        network.connect(interface="marmsim", channel=channel, fd=False)
        try:
            node = canopen.BaseNode402(12, str(DRIVE_EDS))
            network.add_node(node)
            node.nmt.wait_for_heartbeat(2.0)
            node.setup_402_state_machine()  # reads the PDO mappings over SDO
            assert node.rpdo[1].map[0].index == 0x6040
            node.nmt.state = "OPERATIONAL"
            network.sync.start(0.01)
            node.rpdo[1].start(0.01)  # the controlword goes out in RPDO1
            node.state = "OPERATION ENABLED"
            assert node.state == "OPERATION ENABLED"
            assert node.tpdo[1]["Statusword"].raw & 0x6F == 0x27
            node.state = "SWITCH ON DISABLED"
            assert node.state == "SWITCH ON DISABLED"
            network.nmt.state = "OPERATIONAL"  # every node (broadcast)
            time.sleep(0.1)
            heard = pdo_frames(listener, 0.3)
        finally:
            with contextlib.suppress(Exception):
                network.sync.stop()
            network.disconnect()
            listener.shutdown()
    heard_ids = {m.arbitration_id for m in heard}
    assert {0x18C, 0x28C, 0x38C, 0x48C, 0x20C} <= heard_ids
    assert {n + 0x180 for n in NODE_IDS} <= heard_ids
    assert all(len(m.data) <= 8 and not m.is_fd for m in heard)
