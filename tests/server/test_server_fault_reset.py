"""RESET_FAULTS right after another one (issue 14.3): the CiA 402 fault reset is a
rising edge of controlword bit 7, so the bridge lets the drive see a 0 before the 0x80.
Without it a reset that follows a refused one ("the cause is still there") within the
same cycle -- the user repairs the cause and runs `motors reset` again -- wrote 0x80
over 0x80 and reset nothing."""

from __future__ import annotations

from marmctl.config import load_robot_config
from marmctl.protocol.messages import FaultBits, Status
from marmctl.server.core import MarmServer
from marmctl.testing import wait_until

JOINT = 16


def test_a_reset_right_after_a_refused_one_clears_the_repaired_fault() -> None:
    srv = MarmServer(load_robot_config(), sim=True, port=0, switch_interval_s=0.0005).start()
    try:
        bridge, faults = srv.bridge, srv.emulator.faults
        assert bridge is not None
        node = srv.emulator.nodes[JOINT]
        faults.encoder_fault(JOINT)
        wait_until(lambda: node.device.state.name == "FAULT", 2.0, "drive 16 in FAULT")
        refused = bridge.reset_faults([JOINT])  # the encoder is still frozen
        assert refused.status == Status.TIMEOUT and "LINK_ENCODER" in refused.reason
        faults.encoder_fault(JOINT, False)  # repaired
        done = bridge.reset_faults([JOINT])  # at once: within the same cycle
        assert done.status == Status.OK, done.reason
        assert node.device.state.name != "FAULT"
        assert not int(node.store.get((0x2005, 0))) & FaultBits.LINK_ENCODER
    finally:
        srv.close()
