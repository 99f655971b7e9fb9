"""RobotBridge and TelemetryEncoder against the emulated robot (lockstep, on a virtual
bus) with the master's realtime cyclic loop at 4 ms: references validated before they
reach a drive, the CiA 402 walk, brakes acknowledged only when the status confirms, the
safe stop, SDO, describe; telemetry records equal to the process image."""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from marmctl.config import RobotConfig, load_robot_config
from marmctl.master import CyclicExchange, Master
from marmctl.protocol import messages as m
from marmctl.protocol.codec import Codec
from marmctl.protocol.messages import AuxOp, BrakeStatus, Cia402State, ControlMode, RefFlag, Status
from marmctl.server.robot import BRAKE_ENGAGE, BRAKE_RELEASE, RobotBridge
from marmctl.server.telemetry import TelemetryEncoder
from marmctl.testing import wait_until

ROOT = Path(__file__).resolve().parents[2]
CONFIG_PATH = ROOT / "configs" / "marm.yaml"
ARM1 = (11, 12, 13, 14, 15, 16)
PERIOD = 0.004
GAINS = (200.0, 0.0, 10.0, 0.0, 0.0)


@dataclass
class Rig:
    emulator: Any
    master: Master
    cyclic: CyclicExchange
    bridge: RobotBridge

    def store(self, node: int, key: tuple[int, int]) -> Any:
        return self.emulator.nodes[node].store.get(key)

    def state(self, node: int) -> str:
        return str(self.emulator.nodes[node].device.state.name)

    def brake(self, node: int) -> BrakeStatus:
        return BrakeStatus(int(self.emulator.physics.joint_state(node).brake_status))

    def row(self, node: int) -> list[Any]:
        return list(self.cyclic.outputs.row(node))


@pytest.fixture(scope="module")
def config() -> RobotConfig:
    return load_robot_config(CONFIG_PATH)


@pytest.fixture
def rig(config: RobotConfig) -> Iterator[Rig]:
    from slave_emulators.emulated_robot import EmulatedRobot

    channel = f"bridge-test-{uuid.uuid4().hex[:10]}"
    emulator_bus = can.Bus(interface="virtual", channel=channel, fd=True)
    master_bus = can.Bus(interface="virtual", channel=channel, fd=True)
    emulator = EmulatedRobot(CONFIG_PATH, emulator_bus, mode="lockstep").start()
    master = Master(config, master_bus, sdo_timeout_s=1.0)
    cyclic = None
    try:
        present = [f.node_id for f in master.discover().found]
        master.start_operational()
        for n in present:  # lockstep physics: 4 ms per SYNC, as the loop runs
            master.sdo_write(n, 0x1006, round(PERIOD * 1e6))
        tpdos, rpdos = master.compile_pdos()
        cyclic = CyclicExchange(master.network, tpdos, rpdos, period_s=PERIOD)
        cyclic.install()
        bridge = RobotBridge(master, cyclic, config, present, brake_timeout_s=0.5)
        bridge.read_limits()
        bridge.all_idle()
        cyclic.start()
        cyclic.wait_image(2, 2.0)
        yield Rig(emulator, master, cyclic, bridge)
    finally:
        if cyclic is not None:
            cyclic.stop()
        master.close()
        emulator.stop()
        master_bus.shutdown()
        emulator_bus.shutdown()


def start(rig: Rig, ids: tuple[int, ...] = ARM1, mode: ControlMode = ControlMode.POSITION
          ) -> None:
    result = rig.bridge.start_motors([m.MotorStart(i, mode, GAINS) for i in ids])
    assert result.status == Status.OK, result.reason


def refs(ids: list[int], mode: int = ControlMode.POSITION, **cols: Any) -> m.SetMotorRefs:
    rec = m.make_records(m.MOTOR_REF_DTYPE, len(ids), motor_id=ids, control_mode=mode,
                         gains=[GAINS] * len(ids), **cols)
    return m.SetMotorRefs(RefFlag.MULTI_REF, rec)


def test_start_walks_cia402_and_holds_the_measured_position(rig: Rig) -> None:
    before = {n: float(rig.store(n, (0x2004, 1))) for n in ARM1}
    start(rig)
    assert {rig.state(n) for n in ARM1} == {"OPERATION_ENABLED"}
    assert {rig.state(n) for n in (21, 31)} == {"SWITCH_ON_DISABLED"}  # not listed
    for n in ARM1:
        assert int(rig.store(n, (0x2000, 0))) == ControlMode.POSITION
        assert float(rig.store(n, (0x2002, 1))) == 200.0
        assert float(rig.store(n, (0x2003, 1))) == pytest.approx(before[n], abs=1e-3)
        assert rig.brake(n) == BrakeStatus.ENGAGED  # starting does not release
    assert rig.bridge.started == ARM1
    assert rig.bridge.started_mode(11) == ControlMode.POSITION


def test_references_are_validated_before_anything_is_written(rig: Rig) -> None:
    bridge = rig.bridge
    # an encoder offset shifts the drive's own position check: bridge and drive agree
    assert rig.master.sdo_write(12, "calibration.encoder_offset_rad", 0.5) == 0.5
    bridge.invalidate_limits(12)
    start(rig, (11, 12))
    result = bridge.start_motors([m.MotorStart(11, ControlMode.POSITION, GAINS),
                                  m.MotorStart(12, ControlMode.POSITION, GAINS),
                                  m.MotorStart(13, ControlMode.CURRENT, GAINS)])
    assert result.status == Status.OK, result.reason
    limits = bridge.limits
    assert limits[12].encoder_offset_rad == pytest.approx(0.5)
    snapshot = {n: rig.row(n) for n in (11, 12, 13)}
    pos_max = limits[11].position_max_rad
    max12 = limits[12].position_max_rad  # physical: in measured coordinates + 0.5
    bad = [
        (refs([11], position_ref_rad=[pos_max + 0.1]), "outside the joint limits"),
        (refs([11], velocity_ref_rad_s=[limits[11].velocity_max_rad_s * 1.1]),
         "velocity_ref_rad_s"),
        (refs([11], torque_ref_Nm=[-limits[11].torque_max_Nm * 1.1]), "torque_ref"),
        (refs([13], mode=ControlMode.CURRENT,
              torque_ref_Nm=[limits[13].current_max_A * 1.1]), " A"),
        (refs([11], mode=ControlMode.IMPEDANCE), "started in POSITION"),
        (refs([21]), "not started"),
        (refs([40]), "40 is not a configured drive"),
        (refs([11, 12], position_ref_rad=[0.0, max12 + 0.6]), "motor 12"),  # all or nothing
    ]
    for message, why in bad:
        problem = bridge.apply_references(message)
        assert problem is not None and why in problem, (why, problem)
    nan = refs([11])
    nan.records["position_ref_rad"][0] = np.nan  # the codec refuses it; the bridge too
    assert "NaN" in (bridge.apply_references(nan) or "")
    assert {n: rig.row(n) for n in (11, 12, 13)} == snapshot  # nothing written
    # in range for 12 only thanks to its offset; the drive accepts it as well
    ok = refs([11, 12], position_ref_rad=[0.1, max12 + 0.4], velocity_ref_rad_s=[0.0, 0.1],
              torque_ref_Nm=[1.0, 0.0], aux_op=[AuxOp.LED_ON, AuxOp.BRAKE_RELEASE])
    assert bridge.apply_references(ok) is None
    row = rig.row(12)
    out = rig.cyclic.outputs
    assert row[out.field(12, "references.position_ref_rad")] == pytest.approx(max12 + 0.4)
    assert row[out.field(12, "brake_command")] == BRAKE_RELEASE
    assert rig.row(11)[out.field(11, "led")] == 1
    wanted = np.float32(max12 + 0.4)
    deadline = time.monotonic() + 2.0
    image = rig.cyclic.wait_image(rig.cyclic.image.cycle + 3)
    while image.get(12, "reference_feedback.position_ref_rad") != wanted:
        assert time.monotonic() < deadline, "the drive did not report the reference"
        image = rig.cyclic.wait_image(image.cycle)
    assert image.get(12, "fault_bits") & 0x7 == 0  # not rejected by the drive either
    assert image.get(11, "reference_feedback.torque_ref_Nm") == pytest.approx(1.0)


def test_a_drive_that_does_not_enable_is_named_and_the_others_go_back(rig: Rig) -> None:
    rig.emulator.faults.encoder_fault(14)
    result = rig.bridge.start_motors([m.MotorStart(i, ControlMode.POSITION, GAINS)
                                      for i in ARM1])
    assert result.status == Status.TIMEOUT
    assert "14 fault" in result.reason and "LINK_ENCODER" in result.reason
    assert "; 1" not in result.reason  # no other drive is named
    # the others were sent back (disable voltage) when the start gave up: a few cycles,
    # longer on a loaded machine
    wait_until(lambda: "OPERATION_ENABLED" not in {rig.state(n) for n in ARM1}, 2.0,
               "every drive of arm 1 out of OPERATION ENABLED")
    assert rig.bridge.started == ()


def test_brakes_are_acknowledged_only_when_the_status_confirms(rig: Rig) -> None:
    start(rig)

    def cycles_of(release: bool) -> int:
        """how many cycles (the emulator's time: one physics step of 4 ms per SYNC; the
        wall clock is shorter when the loop catches up a late slot) the ACK took"""
        c0 = rig.cyclic.image.cycle  # type: ignore[union-attr]
        assert rig.bridge.set_brakes((), release=release).status == Status.OK
        return rig.cyclic.image.cycle - c0  # type: ignore[union-attr]

    released_after = cycles_of(True)
    assert {rig.brake(n) for n in ARM1} == {BrakeStatus.RELEASED}
    assert released_after >= round(0.060 / PERIOD)  # the emulated release time: the ACK
    assert cycles_of(False) >= round(0.040 / PERIOD)  # waited for it; and the engage time
    assert {rig.brake(n) for n in ARM1} == {BrakeStatus.ENGAGED}
    wrong = rig.bridge.set_brakes((21,), release=True)
    assert wrong.status == Status.UNKNOWN_MOTOR and "not started" in wrong.reason


def test_a_brake_that_does_not_release_is_nacked_and_engaged_again(rig: Rig) -> None:
    start(rig)
    rig.emulator.faults.brake_fails(13)
    result = rig.bridge.set_brakes((), release=True)
    assert result.status == Status.TIMEOUT
    assert "13 ENGAGED" in result.reason and "engaged again" in result.reason
    assert "11 " not in result.reason.split("drive(s):")[1]
    out = rig.cyclic.outputs
    assert {rig.row(n)[out.field(n, "brake_command")] for n in ARM1} == {BRAKE_ENGAGE}
    deadline = time.monotonic() + 1.0
    while {rig.brake(n) for n in ARM1} != {BrakeStatus.ENGAGED}:
        assert time.monotonic() < deadline, "brakes not engaged again"
        time.sleep(0.01)


def test_the_safe_stop_interrupts_a_waiting_command(rig: Rig) -> None:
    start(rig)
    rig.emulator.faults.brake_fails(13)
    box: list[Any] = []
    waiter = threading.Thread(target=lambda: box.append(rig.bridge.set_brakes((), True)))
    waiter.start()
    time.sleep(0.1)
    t0 = time.monotonic()
    assert rig.bridge.safe_stop() == sorted(ARM1)
    waiter.join(1.0)
    assert box and box[0].status == Status.SAFETY_STOP
    assert time.monotonic() - t0 < 0.2
    out = rig.cyclic.outputs
    for n in ARM1:
        row = rig.row(n)
        assert row[out.field(n, "control_mode")] == 0
        assert row[out.field(n, "brake_command")] == BRAKE_ENGAGE
        assert row[out.field(n, "Controlword")] == 0x07  # disable operation
    # the drives leave OPERATION ENABLED once the cyclic exchange has carried the
    # controlword: a few cycles, which a loaded machine can stretch past a fixed sleep
    wait_until(lambda: "OPERATION_ENABLED" not in {rig.state(n) for n in ARM1}, 2.0,
               "arm 1's drives to leave OPERATION ENABLED")


def test_a_start_right_after_a_safe_stop_enables_the_drives_again(rig: Rig) -> None:
    """The safe stop's disable goes out with the next RPDOs, so for a few cycles the
    images still show the drives OPERATION ENABLED: a START_MOTORS at once must not take
    them as enabled (it was done at once, and its drives then disabled and stayed so: the
    brake release that followed timed out with every brake ENGAGED)."""
    start(rig)
    assert rig.bridge.set_brakes((), True).status == Status.OK
    rig.bridge.safe_stop()
    start(rig)  # at once
    assert {rig.state(n) for n in ARM1} == {"OPERATION_ENABLED"}
    assert all(rig.row(n)[rig.cyclic.outputs.field(n, "Controlword")] == 0x0F for n in ARM1)
    result = rig.bridge.set_brakes((), True)
    assert result.status == Status.OK, result.reason


def test_stop_motors_stops_all_started_motors(rig: Rig) -> None:
    start(rig)
    partial = rig.bridge.stop_motors((11,))
    assert partial.status == Status.OUT_OF_RANGE and "12, 13, 14, 15, 16" in partial.reason
    assert rig.bridge.stop_motors(()).status == Status.OK
    assert {rig.state(n) for n in ARM1} == {"SWITCHED_ON"}
    for n in ARM1:
        assert int(rig.store(n, (0x2000, 0))) == 0  # idle


def test_sdo_read_write_info(rig: Rig) -> None:
    bridge = rig.bridge
    ok = bridge.sdo_read([m.SdoKey(11, "gains.gain_3"), m.SdoKey(40, "0x1008"),
                          m.SdoKey(41, "power_status")])
    assert ok.status == Status.OK
    assert [(r.index, r.sub, r.value) for r in ok.data.results] == [
        (0x2002, 3, 10.0), (0x1008, 0, "MARM IMU"), (0x2301, 0, 0)]
    assert bridge.sdo_read([m.SdoKey(99, "Statusword")]).status == Status.UNKNOWN_MOTOR
    assert bridge.sdo_read([m.SdoKey(11, "nope")]).status == Status.BAD_REQUEST
    # a refusal before sending writes nothing, not even the good items before it
    refused = bridge.sdo_write([m.SdoAssignment(11, "user_data.int16_value", 7),
                                m.SdoAssignment(11, "calibration.torque_sensor_gain", 9.0)])
    assert refused.status == Status.OUT_OF_RANGE
    assert int(rig.store(11, (0x2030, 3))) == 0
    mapped = bridge.sdo_write([m.SdoAssignment(11, "brake_command", 1)])
    assert mapped.status == Status.NOT_ALLOWED and "RPDO" in mapped.reason
    # the device aborts the second item: the first is written, the third is not tried
    aborted = bridge.sdo_write([m.SdoAssignment(11, "user_data.int16_value", 7),
                                m.SdoAssignment(11, "Modes of operation", 5),
                                m.SdoAssignment(11, "user_data.int32_value", 9)])
    assert aborted.status == Status.SDO_ABORT
    results = aborted.data.results
    assert [r.abort_code for r in results] == [0, 0x06090030]
    assert int(rig.store(11, (0x2030, 3))) == 7 and int(rig.store(11, (0x2030, 4))) == 0
    rig.emulator.faults.sdo_timeout(12, 0x2030)
    timed_out = bridge.sdo_read([m.SdoKey(12, "user_data.int8_value"),
                                 m.SdoKey(12, "gains.gain_1")])
    assert timed_out.status == Status.SDO_ABORT
    assert [r.abort_code for r in timed_out.data.results] == [0x05040000, 0]
    # limits written by SDO are re-read before the next start
    assert bridge.sdo_write([m.SdoAssignment(15, "joint_limits.velocity_max_rad_s",
                                             1.25)]).status == Status.OK
    assert 15 not in bridge.limits
    start(rig, (15,))
    assert bridge.limits[15].velocity_max_rad_s == 1.25
    info = bridge.sdo_info(41)
    assert info.status == Status.OK
    names = {o.name: o for o in info.data.objects}
    assert names["thresholds.undervoltage_V"].stored
    assert bridge.sdo_info(99).status == Status.UNKNOWN_MOTOR


def test_describe_lists_every_slave_with_its_identity(rig: Rig, config: RobotConfig) -> None:
    result = rig.bridge.describe()
    assert result.status == Status.OK
    slaves = result.data.slaves
    assert [s.node_id for s in slaves] == [n.node_id for n in config.nodes]
    assert [s.bus_position for s in slaves] == list(range(len(config.nodes)))
    imu = next(s for s in slaves if s.node_id == 40)
    assert (imu.device_class, imu.name, imu.product_code, imu.serial_number) == (
        "imu", "base_imu", 0x00030009, 0x4D000028)
    assert len(rig.bridge.limits) == 18


def test_telemetry_records_equal_the_process_image(rig: Rig, config: RobotConfig) -> None:
    start(rig, (11,))
    image = rig.cyclic.wait_image(rig.cyclic.image.cycle + 1)
    encoder = TelemetryEncoder(config, rig.cyclic.tpdo_codecs, rig.cyclic.node_ids)
    motors, ft6, imu, power = encoder.build(image, 77)
    assert encoder.motor_ids == tuple(config.drive_ids)
    for rec in motors.records:
        row = image.as_dict(int(rec["motor_id"]))
        assert rec["statusword"] == row["Statusword"]
        assert rec["cia402_state"] == Cia402State.from_statusword(row["Statusword"])
        assert rec["brake_status"] == row["brake_status"]
        assert rec["control_mode"] == row["control_mode_actual"]
        assert rec["link_position_rad"] == np.float32(row["measurements.link_position_rad"])
        assert rec["torque_ref_fb_Nm"] == np.float32(row["reference_feedback.torque_ref_Nm"])
    assert motors.records["cia402_state"][0] == Cia402State.OPERATION_ENABLED
    assert [int(r["node_id"]) for r in ft6.records] == [17, 27, 37]
    assert ft6.records["force_z_N"][0] == np.float32(image.get(17, "wrench.force_z_N"))
    assert imu.records["acceleration_m_s2"][0][2] == pytest.approx(9.81, abs=0.05)
    assert imu.records["orientation_wxyz"][0][0] == np.float32(image.get(40, "orientation.qw"))
    assert power.records["battery_voltage_V"][0] == np.float32(
        image.get(41, "power.battery_voltage_V"))
    # what the server sends passes the client's schema checks
    codec = Codec()
    for body in (motors, ft6, imu, power):
        decoded = codec.decode(codec.encode(body, seq=1, session_id=1, timestamp_s=0.0))
        assert decoded.body == body and decoded.body.cycle == 77


def test_a_drive_out_of_operation_enabled_by_itself_is_told_from_a_late_command(
        rig: Rig) -> None:
    """QUICK STOP ACTIVE is the drive's own doing (0x6007); SWITCHED ON only follows a
    controlword: a late echo of one of the server's, which its next RPDOs undo."""
    start(rig)

    def judged(node: int = 12) -> tuple[int, list[int]]:
        """(the node's statusword, the drives judged out by themselves) of a new image"""
        image = rig.cyclic.wait_image(rig.cyclic.image.cycle, 1.0)  # type: ignore[union-attr]
        return rig.bridge.statusword(image, node), rig.bridge.left_operation_enabled(image)

    assert judged()[1] == []
    seen: list[tuple[int, list[int]]] = []
    for _ in range(20):
        with rig.emulator.lock:  # a late 0x07 (disable operation), as from an old RPDO
            rig.emulator.write_back(12)
            rig.emulator.nodes[12].write((0x6040, 0), 0x07)
        # (the next RPDO's 0x0F may overwrite it before any SYNC applies it: again)
        seen += [judged() for _ in range(4)]
        if any(word & 0x6F == 0x23 for word, _ in seen):
            break
    assert any(word & 0x6F == 0x23 for word, _ in seen), seen  # SWITCHED ON was seen
    assert all(out == [] for _, out in seen), seen
    wait_until(lambda: rig.state(12) == "OPERATION_ENABLED", 1.0, "drive 12 enabled again")
    for _ in range(20):  # its own quick stop (which the next RPDOs' 0x0F may undo
        rig.emulator.faults.abort_connection(13)  # before any TPDO shows it: again)
        if any(judged(13)[1] == [13] for _ in range(4)):
            break
    else:
        raise AssertionError("drive 13's own quick stop was never judged out by itself")
    rig.bridge.stop_motors(())
    assert judged()[1] == []  # stopped by the server: released


def test_a_restart_waits_for_the_drives_to_show_the_safe_stop_they_were_sent(
        rig: Rig) -> None:
    """A drive that answers late (an emulator process behind the bus, a slow CAN drive)
    still shows OPERATION ENABLED after a safe stop's "disable operation" went out: a
    START_MOTORS then must not take that old state for its own. It is done once each
    drive has shown the stop and then the enable of the new start."""
    start(rig)
    result: list[Any] = []
    with rig.emulator.lock:  # the drives answer nothing new for a while: stale images
        rig.bridge.safe_stop()
        sent = rig.cyclic.image.cycle  # type: ignore[union-attr]
        rig.cyclic.wait_image(sent + 3, 1.0)  # the disable went out in the RPDOs
        worker = threading.Thread(target=lambda: result.append(rig.bridge.start_motors(
            [m.MotorStart(i, ControlMode.POSITION, GAINS) for i in ARM1])))
        worker.start()
        rig.cyclic.wait_image(rig.cyclic.image.cycle + 10, 1.0)  # type: ignore[union-attr]
        assert result == [], "START_MOTORS was done on images from before the stop"
    worker.join(5.0)
    assert result and result[0].status == Status.OK, result
    assert {rig.state(n) for n in ARM1} == {"OPERATION_ENABLED"}
    assert rig.bridge.left_operation_enabled(rig.cyclic.image) == []  # type: ignore[arg-type]
