"""Helpers of the master tests: the rig (lockstep emulator + master on one virtual channel),
a sniffer bus, a raw SDO responder for an unknown node, the emulator in its own process."""

from __future__ import annotations

import contextlib
import struct
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import can

from marmctl.master import Master
from marmctl.sim_process import SimProcess

ROOT = Path(__file__).resolve().parents[2]
CONFIG_PATH = ROOT / "configs" / "marm.yaml"


@dataclass
class Rig:
    emulator: object
    master: Master
    channel: str


@contextlib.contextmanager
def running_rig(config_path: Path, channel: str, interface: str = "virtual",
                fd: bool = True) -> Iterator[Rig]:
    """The lockstep emulator of ``config_path`` and a master on ``channel``."""
    from marmctl.config import load_robot_config
    from slave_emulators.emulated_robot import EmulatedRobot

    emulator_bus = can.Bus(interface=interface, channel=channel, fd=fd)
    master_bus = can.Bus(interface=interface, channel=channel, fd=fd)
    emulator = EmulatedRobot(config_path, emulator_bus, mode="lockstep")
    emulator.start()
    master = Master(load_robot_config(config_path), master_bus, sdo_timeout_s=0.3)
    try:
        yield Rig(emulator, master, channel)
    finally:
        master.close()
        emulator.stop()
        master_bus.shutdown()
        emulator_bus.shutdown()


class Sniffer:
    """A second bus on the channel that records every frame sent on it."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel, fd=True)

    def frames(self) -> list[can.Message]:
        out = []
        while (msg := self.bus.recv(0)) is not None:
            out.append(msg)
        return out

    def close(self) -> None:
        self.bus.shutdown()


class RawResponder:
    """A minimal node at ``node_id`` answering expedited SDO uploads of 0x1000/0x1018 and
    sending heartbeats: an unknown device for discovery."""

    def __init__(self, channel: str, node_id: int, identity: dict[tuple[int, int], int]
                 ) -> None:
        self.node_id = node_id
        self.identity = identity
        self.bus = can.Bus(interface="virtual", channel=channel, fd=True)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.02)
            if msg is None or msg.arbitration_id != 0x600 + self.node_id:
                continue
            command, index, sub = struct.unpack_from("<BHB", msg.data)
            if command != 0x40:
                continue
            value = self.identity.get((index, sub))
            if value is None:
                reply = struct.pack("<BHBI", 0x80, index, sub, 0x06020000)
            else:
                reply = struct.pack("<BHBI", 0x43, index, sub, value)
            self.bus.send(can.Message(arbitration_id=0x580 + self.node_id, data=reply,
                                      is_extended_id=False), timeout=0.1)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.bus.shutdown()


def realtime_emulator() -> SimProcess:
    """The emulated robot in its own process (``python -m slave_emulators``) on a marmsim
    hub, started; :meth:`SimProcess.inject` injects faults through its stdin."""
    return SimProcess(CONFIG_PATH).start()


