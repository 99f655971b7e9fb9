"""Test helpers for the emulated robot: a raw CAN master and the drive PDO layouts.

Everything here talks to the emulator through CAN frames only (the bus is the contract).
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import struct
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import can
import canopen

from slave_emulators.emulated_robot import EmulatedRobot, Mode

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "configs" / "marm.yaml"
DRIVE_EDS = ROOT / "eds" / "marm_drive.eds"
NODE_IDS = [
    11,
    12,
    13,
    14,
    15,
    16,
    17,
    21,
    22,
    23,
    24,
    25,
    26,
    27,
    31,
    32,
    33,
    34,
    35,
    36,
    37,
    40,
    41,
]
DRIVE_IDS = [n for n in NODE_IDS if n % 10 <= 6 and n < 40]

#: Default drive RPDO1: controlword, control_mode, brake_command, refs x3, gains x5, led.
RPDO_DRIVE = struct.Struct("<HBB3f5fB11x")
#: Default drive TPDO1: statusword, mode display, control mode actual, measurements x8,
#: fault bits, brake status, reference feedback x3, error register.
TPDO_DRIVE = struct.Struct("<HbB8fHB3fB12x")

_channels = itertools.count()


def unique_channel(prefix: str = "emulator") -> str:
    """A virtual channel name no other test uses."""
    return f"{prefix}-{next(_channels)}-{time.monotonic_ns()}"


@dataclass(frozen=True)
class DriveTpdo:
    """Decoded drive TPDO1."""

    statusword: int
    mode_display: int
    control_mode_actual: int
    link_position_rad: float
    motor_position_rad: float
    link_velocity_rad_s: float
    motor_velocity_rad_s: float
    torque_Nm: float
    current_A: float
    motor_temperature_degC: float
    board_temperature_degC: float
    fault_bits: int
    brake_status: int
    position_ref_rad: float
    velocity_ref_rad_s: float
    torque_ref_Nm: float
    error_register: int

    @classmethod
    def decode(cls, data: bytes) -> DriveTpdo:
        return cls(*TPDO_DRIVE.unpack(bytes(data)))


def drive_rpdo(
    controlword: int = 0,
    control_mode: int = 0,
    brake: int = 0,
    refs: tuple[float, float, float] = (0.0, 0.0, 0.0),
    gains: tuple[float, float, float, float, float] = (200.0, 0.0, 10.0, 0.0, 0.0),
    led: int = 0,
) -> bytes:
    """The bytes of a drive RPDO1 (48-byte FD frame)."""
    return RPDO_DRIVE.pack(controlword, control_mode, brake, *refs, *gains, led)


class RawMaster:
    """A raw python-can participant that records every frame it receives."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self._frames: list[can.Message] = []
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.05)
            except (can.CanError, ValueError, OSError):
                return
            if msg is None:
                continue
            with self._cond:
                self._frames.append(msg)
                self._cond.notify_all()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)

    # -- sending --------------------------------------------------------------------
    def send(self, cob_id: int, data: bytes = b"", *, fd: bool = False) -> None:
        self.bus.send(
            can.Message(
                arbitration_id=cob_id,
                data=data,
                is_extended_id=False,
                is_fd=fd,
                bitrate_switch=fd,
            ),
            timeout=1.0,
        )

    def nmt(self, command: int, node: int = 0) -> None:
        self.send(0x000, bytes((command, node)))

    def sync(self) -> None:
        self.send(0x080)

    # -- receiving ------------------------------------------------------------------
    def clear(self) -> None:
        with self._cond:
            self._frames.clear()

    def frames(self, predicate: Callable[[can.Message], bool] | None = None) -> list[can.Message]:
        with self._cond:
            return [m for m in self._frames if predicate is None or predicate(m)]

    def by_cob(self, cob_id: int) -> list[can.Message]:
        return self.frames(lambda m: m.arbitration_id == cob_id)

    def wait_for(
        self, predicate: Callable[[list[can.Message]], bool], timeout: float = 2.0
    ) -> bool:
        deadline = time.monotonic() + timeout
        with self._cond:
            while not predicate(self._frames):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
            return True

    def wait_count(self, cob_id: int, count: int, timeout: float = 5.0) -> list[can.Message]:
        ok = self.wait_for(
            lambda frames: sum(1 for m in frames if m.arbitration_id == cob_id) >= count, timeout
        )
        found = self.by_cob(cob_id)
        assert ok, f"only {len(found)} of {count} frames 0x{cob_id:03X} within {timeout} s"
        return found

    def sdo(self, node: int, request: bytes, timeout: float = 1.0) -> bytes | None:
        """Send one raw SDO request and return the next response (None on timeout)."""
        before = len(self.by_cob(0x580 + node))
        self.send(0x600 + node, request.ljust(8, b"\x00"))
        ok = self.wait_for(
            lambda frames: sum(1 for m in frames if m.arbitration_id == 0x580 + node) > before,
            timeout,
        )
        if not ok:
            return None
        return bytes(self.by_cob(0x580 + node)[before].data)

    def run_cycles(
        self,
        count: int,
        *,
        rpdos: Callable[[int], dict[int, bytes]] | None = None,
        watch: int = 0x18B,
        timeout: float = 30.0,
    ) -> list[bytes]:
        """Send ``count`` SYNCs (with the RPDOs of each cycle before it) as one burst and
        return the ``watch`` TPDO of every cycle, in order."""
        before = len(self.by_cob(watch))
        for cycle in range(count):
            if rpdos is not None:
                for cob, data in rpdos(cycle).items():
                    self.send(cob, data, fd=True)
            self.sync()
        found = self.wait_count(watch, before + count, timeout)
        return [bytes(m.data) for m in found[before : before + count]]


def abort_code(response: bytes | None) -> int | None:
    """The abort code of an SDO response (None if it is not an abort)."""
    if response is None or response[0] != 0x80:
        return None
    return int(struct.unpack_from("<I", response, 4)[0])


@contextlib.contextmanager
def running_emulator(
    mode: Mode = "lockstep",
    state_dir: Path | None = None,
    config: Path = CONFIG,
    **kwargs: object,
) -> Iterator[tuple[EmulatedRobot, RawMaster, str]]:
    """A started emulator (of the topology ``config``) on a fresh virtual channel with a raw
    master attached before boot."""
    channel = unique_channel()
    emulator_bus = can.Bus(interface="virtual", channel=channel)
    master_bus = can.Bus(interface="virtual", channel=channel)
    master = RawMaster(master_bus)
    emulator = EmulatedRobot(config, emulator_bus, mode=mode, state_dir=state_dir, **kwargs)  # type: ignore[arg-type]
    try:
        emulator.start()
        yield emulator, master, channel
    finally:
        emulator.stop()
        master.close()
        emulator_bus.shutdown()
        master_bus.shutdown()


@contextlib.contextmanager
def canopen_network(channel: str) -> Iterator[canopen.Network]:
    """An independent canopen master on the virtual ``channel``."""
    network = canopen.Network(can.Bus(interface="virtual", channel=channel))
    network.connect()
    try:
        yield network
    finally:
        network.disconnect()


def wait_state(node: canopen.BaseNode402, state: str, timeout: float = 3.0) -> None:
    """Poll the node's statusword until it shows ``state``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with contextlib.suppress(RuntimeError):
            node.check_statusword(0.3)
        if node.state == state:
            return
    raise AssertionError(f"node {node.id} is {node.state}, not {state}")


def walk_402(
    network: canopen.Network,
    node_id: int,
    inject_fault: Callable[[], None],
    clear_fault: Callable[[], None],
    sync_period_s: float = 0.005,
) -> list[str]:
    """The CiA 402 walk with canopen's BaseNode402 (statusword from TPDO1, controlword by
    SDO): SWITCH ON DISABLED -> OPERATION ENABLED -> fault -> reset -> OPERATION ENABLED
    -> SWITCH ON DISABLED. Returns the states seen, in order."""
    logging.getLogger("canopen.pdo.base").setLevel(logging.ERROR)
    logging.getLogger("canopen.profiles.p402").setLevel(logging.ERROR)
    node = canopen.BaseNode402(node_id, str(DRIVE_EDS))
    network.add_node(node)
    node.nmt.wait_for_heartbeat(2.0)
    assert node.nmt.state == "PRE-OPERATIONAL"
    node.tpdo.read()  # TPDO1 mapping over SDO: the statusword comes by PDO
    node.setup_402_state_machine(read_pdos=False)
    node.nmt.state = "OPERATIONAL"
    network.sync.start(sync_period_s)
    seen = []
    try:
        wait_state(node, "SWITCH ON DISABLED")
        seen.append(node.state)
        for target in ("READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED"):
            node.state = target
            seen.append(node.state)
        assert node.sdo[0x6041].raw & 0x6F == 0x27
        node.emcy.reset()
        inject_fault()
        wait_state(node, "FAULT")
        seen.append(node.state)
        assert node.sdo[0x2005].raw & (1 << 8), "fault bit 8 (link encoder)"
        deadline = time.monotonic() + 2.0
        while not any(e.code == 0x7305 for e in node.emcy.log) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert any(e.code == 0x7305 for e in node.emcy.log), node.emcy.log
        assert node.sdo[0x1001].raw & 0x01
        assert node.sdo[0x603F].raw == 0x7305
        clear_fault()
        node.reset_from_fault()
        seen.append(node.state)
        assert any(e.code == 0x0000 for e in node.emcy.log), "error reset EMCY"
        assert node.sdo[0x2005].raw & (1 << 8) == 0
        node.state = "SWITCH ON DISABLED"
        seen.append(node.state)
    finally:
        network.sync.stop()
    return seen
