"""Issue 14.3 at the server: a client that skips the client-side check (a third-party
client written from docs/protocol.md) cannot send negative gains either. START_MOTORS
and SET_GAINS are refused with OUT_OF_RANGE naming the gain, references with such
gains are rejected (REF_REJECTED), and the drive never latches PARAMS_OUT_OF_RANGE
(which `motors reset` could not clear while the bad gains stayed in its RPDO).

The emulator is embedded (``MarmServer(sim=True)``, lockstep), so the test reads the
drive's own gains 0x2002 and fault bits 0x2005 on the emulator.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest
from serverkit import POSITION_GAINS, Driver, raw_request

from marmctl.config import load_robot_config
from marmctl.protocol import messages as m
from marmctl.protocol.messages import ControlMode, FaultBits, RefFlag, SafetyCause, Status
from marmctl.protocol.states import ServerState
from marmctl.server.core import MarmServer
from marmctl.testing import wait_until

JOINT = 16


@pytest.fixture
def served() -> Iterator[tuple[MarmServer, Driver]]:
    srv = MarmServer(load_robot_config(), sim=True, port=0,
                     switch_interval_s=0.0005).start()
    d = Driver(srv.address)
    try:
        d.connect(0.004)
        d.call(m.GetSlavesDescription())
        yield srv, d
    finally:
        d.close()
        srv.close()


def drive_faults(srv: MarmServer) -> int:
    return int(srv.emulator.nodes[JOINT].store.get((0x2005, 0)))


def drive_gain_1(srv: MarmServer) -> float:
    return float(srv.emulator.nodes[JOINT].store.get((0x2002, 1)))


def test_negative_gains_in_start_motors_are_refused_naming_the_gain(
        served: tuple[MarmServer, Driver]) -> None:
    srv, d = served
    bad = d.fail(m.StartMotors((m.MotorStart(JOINT, ControlMode.POSITION,
                                             (-50.0, 0.0, 10.0, 0.0, 0.0)),)))
    assert bad.error.status == Status.OUT_OF_RANGE
    assert "joint 16: position gain Kp = -50 is below 0" in bad.error.reason
    assert "0x2002:1" in bad.error.reason
    # impedance: a negative time constant is refused by the mode's meaning too
    bad = d.fail(m.StartMotors((m.MotorStart(JOINT, ControlMode.IMPEDANCE,
                                             (1000.0, 10.0, 1.0, 0.7, -0.007)),)))
    assert bad.error.status == Status.OUT_OF_RANGE and "tau_d = -0.007" in bad.error.reason
    assert srv.session.state == ServerState.SLAVES_DESCRIBED  # nothing started
    time.sleep(0.05)
    assert not drive_faults(srv) & FaultBits.PARAMS_OUT_OF_RANGE


def test_negative_gains_in_set_gains_and_references_never_reach_the_drive(
        served: tuple[MarmServer, Driver]) -> None:
    srv, d = served
    d.call(m.StartMotors((m.MotorStart(JOINT, ControlMode.POSITION, POSITION_GAINS),)))
    wait_until(lambda: drive_gain_1(srv) == pytest.approx(200.0), 1.0, "gains applied")
    bad = d.fail(m.SetGains((m.MotorGains(JOINT, (200.0, 0.0, -10.0, 0.0, 0.0)),)))
    assert bad.error.status == Status.OUT_OF_RANGE and "Kd = -10" in bad.error.reason

    q0 = d.positions()[JOINT]
    rec = m.make_records(m.MOTOR_REF_DTYPE, 1, motor_id=[JOINT],
                         control_mode=int(ControlMode.POSITION), position_ref_rad=[q0],
                         gains=[(-50.0, 0.0, 10.0, 0.0, 0.0)])
    d.sock.sendto(raw_request(d._codec, m.SetMotorRefs(RefFlag.LAST_REF, rec), 5000,
                              d.session.session_id), d.address)
    event = d.wait_safety(SafetyCause.REF_REJECTED, 2.0)
    assert "joint 16: position gain Kp = -50 is below 0" in event.detail
    assert srv.session.refs_rejected == 1
    time.sleep(0.05)  # a dozen cycles: a gain that got through would be in 0x2002 now
    assert drive_gain_1(srv) == pytest.approx(200.0)
    assert not drive_faults(srv) & FaultBits.PARAMS_OUT_OF_RANGE
