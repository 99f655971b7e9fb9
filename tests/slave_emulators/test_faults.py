"""Every fault injection, as a CANopen master sees it on the bus."""

from __future__ import annotations

import struct
import time

import canopen
import pytest
from emulatorkit import (
    DRIVE_EDS,
    DriveTpdo,
    RawMaster,
    canopen_network,
    drive_rpdo,
    running_emulator,
)

pytestmark = pytest.mark.timeout(60)

TORQUE = 0xCC


def _emcy(raw: RawMaster, node: int, code: int, timeout: float = 2.0) -> tuple[int, int]:
    """Wait for EMCY ``code`` from ``node``; return (code, error register)."""

    def found(frames: list) -> bool:  # type: ignore[type-arg]
        return any(
            m.arbitration_id == 0x80 + node and struct.unpack_from("<H", m.data)[0] == code
            for m in frames
        )

    assert raw.wait_for(found, timeout), f"no EMCY 0x{code:04X} from node {node}"
    for m in raw.by_cob(0x80 + node):
        value, register = struct.unpack_from("<HB", m.data)
        if value == code:
            assert len(m.data) == 8
            return value, register
    raise AssertionError


def _enable(raw: RawMaster, node: int, mode: int, brake: int = 0) -> list[DriveTpdo]:
    words = (0x06, 0x07, 0x0F)
    frames = raw.run_cycles(
        3,
        rpdos=lambda c: {0x200 + node: drive_rpdo(words[c], mode, brake)},
        watch=0x180 + node,
    )
    return [DriveTpdo.decode(f) for f in frames]


def test_dropped_node_goes_silent_and_comes_back() -> None:
    with running_emulator() as (emulator, raw, channel), canopen_network(channel) as network:
        node = network.add_node(12, str(DRIVE_EDS))
        raw.wait_count(0x70C, 1)
        emulator.faults.drop_node(12)
        assert emulator.faults.active() == ["node 12 dropped"]
        raw.clear()
        time.sleep(0.3)
        assert not raw.by_cob(0x70C)  # no heartbeat
        assert len(raw.by_cob(0x70B)) >= 2  # the others go on
        with pytest.raises(canopen.SdoCommunicationError):
            _ = node.sdo[0x1000].raw
        raw.nmt(0x01, 0)
        raw.sync()
        raw.wait_count(0x18B, 1)
        time.sleep(0.05)
        assert not raw.by_cob(0x18C)  # no PDO either
        emulator.faults.restore_node(12)
        assert node.sdo[0x1000].raw == 0x00020192
        raw.wait_count(0x70C, 1)
        assert emulator.faults.active() == []


def test_encoder_fault_sends_emcy_and_sets_the_fault_bits() -> None:
    with running_emulator() as (emulator, raw, _):
        raw.wait_count(0x70B, 1)
        raw.nmt(0x01, 11)
        assert _enable(raw, 11, 0x3B)[-1].statusword & 0x6F == 0x23  # SWITCHED ON, then OE
        emulator.faults.encoder_fault(11)
        frames = raw.run_cycles(3, rpdos=lambda c: {0x20B: drive_rpdo(0x0F, 0x3B)}, watch=0x18B)
        _, register = _emcy(raw, 11, 0x7305)
        assert register & 0x01
        last = DriveTpdo.decode(frames[-1])
        assert last.statusword & 0x4F == 0x08  # FAULT
        assert last.fault_bits & (1 << 8)
        assert last.error_register & 0x01
        assert last.brake_status == 2
        # still broken: a fault reset faults again; repaired: the reset sticks
        emulator.faults.encoder_fault(11, False)
        frames = raw.run_cycles(
            3, rpdos=lambda c: {0x20B: drive_rpdo((0x00, 0x80, 0x80)[c], 0x3B)}, watch=0x18B
        )
        last = DriveTpdo.decode(frames[-1])
        assert last.statusword & 0x4F == 0x40 and last.fault_bits == 0
        _emcy(raw, 11, 0x0000)  # error reset


def test_a_refused_gain_latches_params_out_of_range_until_a_fault_reset() -> None:
    """A negative gain in the RPDO (below the EDS low limit 0 of 0x2002) is refused and
    latches fault bit 4 without a fault reaction; a fault reset (rising edge of bit 7)
    acknowledges it in that state too (it used to stay until the emulator restarted)."""
    params = 1 << 4
    with running_emulator() as (_, raw, _):
        raw.wait_count(0x70B, 1)
        raw.nmt(0x01, 11)
        bad = (-50.0, 0.0, 10.0, 0.0, 0.0)
        frames = raw.run_cycles(
            3, rpdos=lambda c: {0x20B: drive_rpdo(0x00, 0x3B, gains=bad)}, watch=0x18B
        )
        last = DriveTpdo.decode(frames[-1])
        assert last.fault_bits & params and last.statusword & 0x4F == 0x40  # no FAULT
        frames = raw.run_cycles(3, rpdos=lambda c: {0x20B: drive_rpdo(0x00, 0x3B)}, watch=0x18B)
        assert DriveTpdo.decode(frames[-1]).fault_bits & params  # latched
        frames = raw.run_cycles(
            3, rpdos=lambda c: {0x20B: drive_rpdo((0x80, 0x00, 0x00)[c], 0x3B)}, watch=0x18B
        )
        last = DriveTpdo.decode(frames[-1])
        assert last.fault_bits == 0 and last.statusword & 0x4F == 0x40
        _emcy(raw, 11, 0x0000)  # error reset


def test_over_temperature_warning_then_error() -> None:
    with running_emulator() as (emulator, raw, _):
        raw.wait_count(0x70D, 1)
        raw.nmt(0x01, 13)
        _enable(raw, 13, TORQUE)
        emulator.faults.over_temperature(13, 50.0)  # 25 + 50 > 70: warning only
        frames = raw.run_cycles(3, rpdos=lambda c: {0x20D: drive_rpdo(0x0F, TORQUE)}, watch=0x18D)
        last = DriveTpdo.decode(frames[-1])
        assert last.fault_bits & (1 << 10) and not last.fault_bits & (1 << 11)
        assert last.statusword & 0x80  # warning
        assert last.statusword & 0x6F == 0x27  # still enabled
        emulator.faults.over_temperature(13, 70.0)  # > 85: error
        frames = raw.run_cycles(3, rpdos=lambda c: {0x20D: drive_rpdo(0x0F, TORQUE)}, watch=0x18D)
        _, register = _emcy(raw, 13, 0x4310)
        assert register & 0x08  # temperature bit of the error register
        last = DriveTpdo.decode(frames[-1])
        assert last.fault_bits & (1 << 11)
        assert last.statusword & 0x4F == 0x08
        assert last.motor_temperature_degC > 85.0


def test_brake_that_fails_to_release_stays_engaged() -> None:
    with running_emulator() as (emulator, raw, _):
        raw.wait_count(0x70C, 1)
        raw.nmt(0x01, 12)
        emulator.faults.brake_fails(12)
        _enable(raw, 12, TORQUE)
        frames = raw.run_cycles(
            100, rpdos=lambda c: {0x20C: drive_rpdo(0x0F, TORQUE, 1)}, watch=0x18C
        )  # 200 ms simulated, release time is 60 ms
        tpdos = [DriveTpdo.decode(f) for f in frames]
        assert all(t.brake_status == 2 for t in tpdos)
        assert tpdos[-1].link_position_rad == pytest.approx(tpdos[0].link_position_rad, abs=1e-6)
        assert tpdos[-1].fault_bits & (1 << 3)
        _emcy(raw, 12, 0x7121)
        # a working brake on the same joint releases
        emulator.faults.brake_fails(12, False)
        frames = raw.run_cycles(
            60, rpdos=lambda c: {0x20C: drive_rpdo(0x0F, TORQUE, 1)}, watch=0x18C
        )
        assert DriveTpdo.decode(frames[-1]).brake_status == 1


def test_sdo_timeout_on_the_chosen_object_only() -> None:
    with running_emulator() as (emulator, raw, channel), canopen_network(channel) as network:
        node = network.add_node(11, str(DRIVE_EDS))
        other = network.add_node(12, str(DRIVE_EDS))
        raw.wait_count(0x70B, 1)
        emulator.faults.sdo_timeout(11, 0x1018, 4)
        with pytest.raises(canopen.SdoCommunicationError):
            _ = node.sdo[0x1018][4].raw
        assert node.sdo[0x1018][1].raw == 0x4D41524D
        assert other.sdo[0x1018][4].raw == 0x4D00000C
        emulator.faults.sdo_timeout(11, 0x2030)
        with pytest.raises(canopen.SdoCommunicationError):
            node.sdo.download(0x2030, 12, b"a long string value")
        emulator.faults.clear_all()
        assert node.sdo[0x1018][4].raw == 0x4D00000B
        node.sdo.download(0x2030, 12, b"a long string value")


def test_emcy_injection_and_error_history() -> None:
    with running_emulator() as (emulator, raw, channel), canopen_network(channel) as network:
        node = network.add_node(40, "eds/marm_imu.eds")
        raw.wait_count(0x728, 1)
        emulator.faults.emcy(40, 0x5000)
        emulator.faults.emcy(40, 0x6100)
        _emcy(raw, 40, 0x6100)
        assert node.sdo[0x1003][0].raw == 2
        assert node.sdo[0x1003][1].raw == 0x6100  # newest first
        assert node.sdo[0x1003][2].raw == 0x5000
        assert node.sdo[0x1001].raw & 0x01
        with pytest.raises(canopen.SdoAbortedError):
            node.sdo[0x1003][0].raw = 1  # only 0 clears
        node.sdo[0x1003][0].raw = 0
        assert node.sdo[0x1003][0].raw == 0
        assert node.sdo[0x1003][1].raw == 0
