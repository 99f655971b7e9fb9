"""Lockstep emulator over a virtual bus, seen through CANopen frames only (NMT, SDO, PDO)."""

from __future__ import annotations

import struct
import time

import can
import canopen
import pytest
from emulatorkit import (
    CONFIG,
    DRIVE_EDS,
    NODE_IDS,
    DriveTpdo,
    RawMaster,
    abort_code,
    canopen_network,
    drive_rpdo,
    running_emulator,
)

from slave_emulators.emulated_robot import EmulatedRobot

pytestmark = pytest.mark.timeout(60)

START, STOP, PRE_OP, RESET_NODE, RESET_COMM = 0x01, 0x02, 0x80, 0x81, 0x82
TORQUE, POSITION = 0xCC, 0x3B


def _upload(raw: RawMaster, node: int, index: int, sub: int) -> bytes | None:
    return raw.sdo(node, struct.pack("<BHB", 0x40, index, sub), timeout=0.3)


def _enable(raw: RawMaster, cob: int, mode: int, refs: tuple[float, float, float]) -> None:
    """Shutdown, switch on, enable: one SYNC each (RPDOs take effect at the SYNC)."""
    words = (0x06, 0x07, 0x0F)
    raw.run_cycles(
        3, rpdos=lambda cycle: {cob: drive_rpdo(words[cycle], mode, 0, refs)}, watch=cob - 0x80
    )


def test_all_nodes_boot_and_send_heartbeats() -> None:
    with running_emulator() as (emulator, raw, _):
        assert raw.wait_for(
            lambda frames: (
                {m.arbitration_id - 0x700 for m in frames if m.data == b"\x00"} >= set(NODE_IDS)
            ),
            timeout=2.0,
        )
        raw.clear()
        time.sleep(0.35)
        for node in NODE_IDS:
            beats = [m for m in raw.by_cob(0x700 + node)]
            assert len(beats) >= 2, node
            assert all(bytes(m.data) == b"\x7f" for m in beats)  # PRE-OPERATIONAL
        assert sorted(emulator.nodes) == NODE_IDS


def test_nmt_states_gate_sdo_and_pdo() -> None:
    with running_emulator() as (_, raw, _):
        assert raw.wait_count(0x70B, 1)
        raw.sync()  # PRE-OPERATIONAL: no PDO
        assert _upload(raw, 11, 0x1000, 0) is not None  # SDO served
        assert not raw.by_cob(0x18B)
        raw.nmt(START, 11)
        raw.sync()
        raw.wait_count(0x18B, 1)
        assert not raw.by_cob(0x18C)  # node 12 not started
        raw.nmt(STOP, 11)
        assert _upload(raw, 11, 0x1000, 0) is None  # STOPPED: no SDO
        raw.clear()
        time.sleep(0.25)
        assert {bytes(m.data) for m in raw.by_cob(0x70B)} == {b"\x04"}
        raw.nmt(PRE_OP, 11)
        assert _upload(raw, 11, 0x1000, 0) is not None
        # reset node: boot-up again, values back to their defaults
        assert raw.sdo(11, struct.pack("<BHBI", 0x2B, 0x1017, 0, 50)) is not None
        raw.clear()
        raw.nmt(RESET_NODE, 11)
        raw.wait_for(lambda frames: any(m.arbitration_id == 0x70B for m in frames), 1.0)
        assert bytes(raw.by_cob(0x70B)[0].data) == b"\x00"
        response = _upload(raw, 11, 0x1017, 0)
        assert response is not None and struct.unpack_from("<H", response, 4)[0] == 100
        # reset communication of all nodes: 23 boot-ups
        raw.clear()
        raw.nmt(RESET_COMM, 0)
        assert raw.wait_for(
            lambda frames: len({m.arbitration_id for m in frames if m.data == b"\x00"}) == 23, 1.0
        )


def test_heartbeat_period_follows_0x1017() -> None:
    with running_emulator() as (_, raw, _):
        raw.wait_count(0x70B, 1)
        assert raw.sdo(11, struct.pack("<BHBH", 0x2B, 0x1017, 0, 20)) is not None
        raw.clear()
        time.sleep(0.3)
        assert len(raw.by_cob(0x70B)) >= 10
        assert raw.sdo(11, struct.pack("<BHBH", 0x2B, 0x1017, 0, 0)) is not None
        time.sleep(0.05)
        raw.clear()
        time.sleep(0.25)
        assert not raw.by_cob(0x70B)


def test_tpdo_is_fd_and_padded() -> None:
    with running_emulator() as (_, raw, _):
        raw.wait_count(0x70B, 1)
        raw.nmt(START, 0)
        raw.sync()

        def is_tpdo(m: can.Message) -> bool:
            return 0x180 < m.arbitration_id < 0x200

        raw.wait_for(lambda f: len({m.arbitration_id for m in f if is_tpdo(m)}) == 23)
        lengths = {m.arbitration_id - 0x180: len(m.data) for m in raw.frames(is_tpdo)}
        assert all(raw.by_cob(0x180 + n)[0].is_fd for n in NODE_IDS)
        assert lengths[11] == 64 and lengths[17] == 32 and lengths[40] == 48 and lengths[41] == 32
        tpdo = DriveTpdo.decode(raw.by_cob(0x18C)[0].data)
        assert tpdo.statusword & 0x4F == 0x40  # SWITCH ON DISABLED
        assert tpdo.brake_status == 2  # engaged
        assert tpdo.torque_Nm == pytest.approx(-91.86, abs=0.5)  # the brake holds gravity


def _brake_scenario(raw: RawMaster, release: bool, cycles: int = 200) -> list[DriveTpdo]:
    """Joint 12 (gravity-loaded shoulder) in torque mode with 0 Nm."""
    raw.nmt(START, 12)
    _enable(raw, 0x20C, TORQUE, (0.0, 0.0, 0.0))
    brake = 1 if release else 2
    frames = raw.run_cycles(
        cycles,
        rpdos=lambda cycle: {0x20C: drive_rpdo(0x0F, TORQUE, brake, (0.0, 0.0, 0.0))},
        watch=0x18C,
    )
    return [DriveTpdo.decode(f) for f in frames]


def test_gravity_loaded_joint_falls_with_the_brake_released() -> None:
    with running_emulator() as (_, raw, _):
        raw.wait_count(0x70C, 1)
        tpdos = _brake_scenario(raw, release=True)
    assert tpdos[-1].statusword & 0x6F == 0x27
    assert tpdos[-1].brake_status == 1  # released
    assert tpdos[0].brake_status == 2  # release takes 60 ms (simulated)
    assert abs(tpdos[-1].link_position_rad - tpdos[0].link_position_rad) > 0.05


def test_joint_leaving_its_limits_sets_fault_bit_7() -> None:
    with running_emulator() as (_, raw, _):
        raw.wait_count(0x70C, 1)
        for sub, value in ((1, -0.02), (2, 0.02)):  # narrow limits, before enabling
            request = struct.pack("<BHBf", 0x23, 0x2010, sub, value)
            assert abort_code(raw.sdo(12, request)) is None
        tpdos = _brake_scenario(raw, release=True)
    assert not tpdos[0].fault_bits & 0x80
    assert abs(tpdos[-1].link_position_rad) > 0.02
    assert tpdos[-1].fault_bits & 0x80  # out of limits
    assert tpdos[-1].statusword & 0x800  # internal limit active


def test_brake_by_digital_outputs() -> None:
    """0x60FE:1 bit 0 (1 = brake set) under the mask 0x60FE:2, written by SDO."""
    with running_emulator() as (_, raw, _):
        raw.wait_count(0x70C, 1)
        raw.nmt(START, 12)
        _enable(raw, 0x20C, TORQUE, (0.0, 0.0, 0.0))
        keep = {0x20C: drive_rpdo(0x0F, TORQUE, 0)}  # brake_command 0: no change
        assert abort_code(raw.sdo(12, struct.pack("<BHBI", 0x23, 0x60FE, 1, 0))) is None
        frames = raw.run_cycles(60, rpdos=lambda c: keep, watch=0x18C)
        assert DriveTpdo.decode(frames[-1]).brake_status == 1  # released
        assert abort_code(raw.sdo(12, struct.pack("<BHBI", 0x23, 0x60FE, 1, 1))) is None
        frames = raw.run_cycles(40, rpdos=lambda c: keep, watch=0x18C)
        assert DriveTpdo.decode(frames[-1]).brake_status == 2  # engaged again
        # not enabled: a release demand is not honoured
        raw.run_cycles(1, rpdos=lambda c: {0x20C: drive_rpdo(0x00, TORQUE, 0)}, watch=0x18C)
        assert abort_code(raw.sdo(12, struct.pack("<BHBI", 0x23, 0x60FE, 1, 0))) is None
        frames = raw.run_cycles(60, rpdos=lambda c: {0x20C: drive_rpdo(0x00)}, watch=0x18C)
        assert DriveTpdo.decode(frames[-1]).brake_status == 2


def test_gravity_loaded_joint_holds_with_the_brake_engaged() -> None:
    with running_emulator() as (_, raw, _):
        raw.wait_count(0x70C, 1)
        tpdos = _brake_scenario(raw, release=False)
    assert tpdos[-1].statusword & 0x6F == 0x27
    assert all(t.brake_status == 2 for t in tpdos)
    assert abs(tpdos[-1].link_position_rad - tpdos[0].link_position_rad) < 1e-5


def test_position_mode_tracks_a_step() -> None:
    """Joint 16 (wrist, no gravity torque) with the default gains Kp 200, Kd 10."""
    with running_emulator() as (_, raw, _):
        raw.wait_count(0x710, 1)
        raw.nmt(START, 16)
        _enable(raw, 0x210, POSITION, (0.0, 0.0, 0.0))
        step = 0.3
        frames = raw.run_cycles(
            500,  # 1 s simulated
            rpdos=lambda cycle: {0x210: drive_rpdo(0x0F, POSITION, 1, (step, 0.0, 0.0))},
            watch=0x190,
        )
    tpdos = [DriveTpdo.decode(f) for f in frames]
    assert tpdos[-1].control_mode_actual == POSITION
    assert tpdos[-1].position_ref_rad == pytest.approx(step)
    assert tpdos[100].link_position_rad > 0.8 * step  # 0.2 s after the step
    assert tpdos[-1].link_position_rad == pytest.approx(step, abs=0.005)
    assert abs(tpdos[-1].link_velocity_rad_s) < 0.01
    assert tpdos[-1].statusword & 0x400, tpdos[-1]  # target reached


def test_csp_mode_and_rejected_references() -> None:
    with running_emulator() as (_, raw, _):
        raw.wait_count(0x70B, 1)
        # CSP: 0x6060 = 8, target 0x607A in µrad (by SDO, before enabling)
        assert abort_code(raw.sdo(11, struct.pack("<BHBb", 0x2F, 0x6060, 0, 8))) is None
        assert abort_code(raw.sdo(11, struct.pack("<BHBi", 0x23, 0x607A, 0, 200_000))) is None
        raw.nmt(START, 11)
        _enable(raw, 0x20B, 0, (0.0, 0.0, 0.0))
        frames = raw.run_cycles(1000, rpdos=lambda c: {0x20B: drive_rpdo(0x0F, 0, 1)}, watch=0x18B)
        last = DriveTpdo.decode(frames[-1])
        assert last.mode_display == 8 and last.control_mode_actual == POSITION
        assert last.link_position_rad == pytest.approx(0.2, abs=0.02)
        # a target outside the joint limits is rejected: fault bit 0, old target kept
        assert abort_code(raw.sdo(11, struct.pack("<BHBi", 0x23, 0x607A, 0, 9_000_000))) is None
        frames = raw.run_cycles(5, rpdos=lambda c: {0x20B: drive_rpdo(0x0F, 0, 1)}, watch=0x18B)
        last = DriveTpdo.decode(frames[-1])
        assert last.fault_bits & 0x1
        assert last.position_ref_rad == pytest.approx(0.2)
        assert last.statusword & 0x800  # internal limit active
        assert last.statusword & 0x6F == 0x27  # a rejected reference is no fault


def test_nan_reference_is_rejected_via_pdo() -> None:
    with running_emulator() as (_, raw, _):
        raw.wait_count(0x70B, 1)
        raw.nmt(START, 11)
        _enable(raw, 0x20B, POSITION, (0.1, 0.0, 0.0))
        bad = (float("nan"), 0.0, float("inf"))
        frames = raw.run_cycles(3, rpdos=lambda c: {0x20B: drive_rpdo(0x0F, POSITION, 0, bad)})
        last = DriveTpdo.decode(frames[-1])
        assert last.fault_bits & 0x5 == 0x5  # position and torque references rejected
        assert last.position_ref_rad == pytest.approx(0.1)
        assert last.torque_ref_Nm == 0.0


def _deterministic_run() -> list[bytes]:
    with running_emulator() as (_, raw, _):
        raw.wait_count(0x70C, 1)
        raw.nmt(START, 0)

        def rpdos(cycle: int) -> dict[int, bytes]:
            controlword = (0x06, 0x07, 0x0F)[min(cycle, 2)]
            return {
                0x20C: drive_rpdo(controlword, TORQUE, 1, (0.0, 0.0, 5.0)),
                0x20B: drive_rpdo(controlword, POSITION, 1, (0.2, 0.0, 0.0)),
                0x215: drive_rpdo(controlword, POSITION, 1, (-0.3, 0.0, 0.0)),
            }

        before = len(raw.frames())
        raw.run_cycles(150, rpdos=rpdos, watch=0x18B)
        raw.wait_for(lambda f: sum(1 for m in f if m.arbitration_id == 0x1A9) >= 150)
        tpdos = [bytes(m.data) for m in raw.frames()[before:] if 0x180 < m.arbitration_id < 0x200]
    return tpdos


def test_lockstep_runs_are_bit_identical() -> None:
    first = _deterministic_run()
    time.sleep(0.05)  # a different wall-clock phase
    second = _deterministic_run()
    assert len(first) == len(second) == 150 * 23
    assert first == second
    # and the physics did move
    assert DriveTpdo.decode(first[-23 + 1]).link_position_rad != 0.0


def test_sync_answer_time() -> None:
    """23 TPDOs leave the emulator well under 1 ms after it picks the SYNC up."""
    with running_emulator() as (emulator, raw, _):
        raw.wait_count(0x70B, 1)
        raw.nmt(START, 0)
        for _ in range(300):
            raw.sync()
            time.sleep(0.002)
        raw.wait_for(lambda f: sum(1 for m in f if m.arbitration_id == 0x1A9) >= 300, 10)
        stats = emulator.counters.sync_response_percentiles()
        print("lockstep SYNC -> 23 TPDOs (virtual bus, master in the same process):", stats)
        assert emulator.counters.tpdos_sent >= 300 * 23
        assert stats["p50_us"] < 1000


def test_emulator_rejects_an_unknown_mode() -> None:
    bus = can.Bus(interface="virtual", channel="unused-mode")
    try:
        with pytest.raises(ValueError):
            EmulatedRobot(CONFIG, bus, mode="fast")  # type: ignore[arg-type]
    finally:
        bus.shutdown()


def test_sensor_tpdos_and_tare() -> None:
    ft = struct.Struct("<6fBH5x")
    imu = struct.Struct("<11f4x")
    power = struct.Struct("<6fH6x")
    with running_emulator() as (emulator, raw, _):
        raw.wait_count(0x711, 1)
        raw.nmt(START, 0)
        frames = raw.run_cycles(5, watch=0x191)
        wrench = ft.unpack(frames[-1])
        expected = emulator.physics.wrist_wrench(1)
        assert wrench[:6] == pytest.approx(expected, abs=1e-3)
        assert wrench[2] == pytest.approx(-4.905, abs=0.01)  # the tool's weight
        assert [ft.unpack(f)[7] for f in frames] == [0, 1, 2, 3, 4]  # sample counter
        imu_values = imu.unpack(raw.by_cob(0x1A8)[-1].data)
        assert imu_values[3:6] == pytest.approx((0.0, 0.0, 9.81), abs=1e-3)
        assert imu_values[6:10] == pytest.approx((1.0, 0.0, 0.0, 0.0), abs=1e-6)
        power_values = power.unpack(raw.by_cob(0x1A9)[-1].data)
        assert 42.0 < power_values[0] < 54.0 and power_values[6] == 0
        # tare: the present reading becomes the bias, the wrench reads zero
        assert abort_code(raw.sdo(17, struct.pack("<BHBB", 0x2F, 0x2103, 0, 1))) is None
        tared = ft.unpack(raw.run_cycles(2, watch=0x191)[-1])
        assert tared[:6] == pytest.approx((0.0,) * 6, abs=1e-3)
        response = raw.sdo(17, struct.pack("<BHB", 0x40, 0x2102, 3))
        assert response is not None
        assert struct.unpack_from("<f", response, 4)[0] == pytest.approx(-4.905, abs=0.01)
        response = raw.sdo(17, struct.pack("<BHB", 0x40, 0x2103, 0))
        assert response is not None and response[4] == 0  # the command reads 0 again


def test_rpdo_too_short_is_an_emcy() -> None:
    with running_emulator() as (_, raw, _):
        raw.wait_count(0x70B, 1)
        raw.nmt(START, 11)
        raw.send(0x20B, b"\x06\x00", fd=True)
        raw.sync()
        assert raw.wait_for(
            lambda f: any(m.arbitration_id == 0x8B and m.data[:2] == b"\x10\x82" for m in f)
        )


def test_pdo_remapping_by_sdo() -> None:
    """CiA 301 sequence: disable the PDO, zero the count, write entries, set the count,
    enable. (canopen's ``PdoMap.save()`` cannot be used: it iterates the mapping array
    through its count, which reads 0 right after it zeroed it, so it writes no entry.)"""
    with running_emulator() as (_, raw, channel), canopen_network(channel) as network:
        node = network.add_node(11, str(DRIVE_EDS))
        raw.wait_count(0x70B, 1)
        node.sdo[0x1800][1].raw = 0x8000018B  # disable
        node.sdo[0x1A00][0].raw = 0
        node.sdo[0x1A00][1].raw = 0x60410010
        node.sdo[0x1A00][2].raw = 0x60640020
        node.sdo[0x1A00][0].raw = 2
        node.sdo[0x1800][1].raw = 0x18B  # enable
        raw.nmt(START, 11)
        frames = raw.run_cycles(2, watch=0x18B)
        assert len(frames[-1]) == 6
        statusword, position = struct.unpack("<Hi", frames[-1])
        assert statusword & 0x4F == 0x40 and position == 0
        with pytest.raises(canopen.SdoAbortedError) as info:
            node.sdo[0x1A00][0].raw = 0  # mapping frozen in OPERATIONAL
        assert info.value.code == 0x08000022
        raw.nmt(PRE_OP, 11)
        node.sdo[0x1A00][0].raw = 0
        node.sdo[0x1A00][1].raw = 0x60760020  # rated torque: not mappable
        with pytest.raises(canopen.SdoAbortedError) as info:
            node.sdo[0x1A00][0].raw = 1
        assert info.value.code == 0x06040041
        for sub in range(1, 18):
            node.sdo[0x1A00][sub].raw = 0x20040120
        with pytest.raises(canopen.SdoAbortedError) as info:
            node.sdo[0x1A00][0].raw = 17  # 68 bytes
        assert info.value.code == 0x06040042
        assert node.sdo[0x1A00][0].raw == 0
        node.sdo[0x1A00][0].raw = 16  # 64 bytes fit
        raw.nmt(START, 11)
        frames = raw.run_cycles(1, watch=0x18B)
        assert len(frames[-1]) == 64
