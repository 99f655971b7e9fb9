"""The whole server + MarmClient on a classical-CAN MARM (``bus.fd: false``): the master
reads the nodes' 8-byte PDOs (4 per drive each way) and a short move of one joint works."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from serverkit import CONFIG_PATH, IMPEDANCE_GAINS, ROOT, min_jerk, realtime, server_process

from marmctl.protocol.messages import ControlMode, MotorRef, RefFlag


def classical_config(directory: Path) -> Path:
    """configs/marm.yaml with ``bus.fd: false``, its relative paths made absolute."""
    text = CONFIG_PATH.read_text().replace("fd: true", "fd: false")
    text = text.replace("../eds/", f"{ROOT / 'eds'}/").replace(
        "urdf: urdf/", f"urdf: {CONFIG_PATH.parent / 'urdf'}/")
    path = directory / "marm_classic.yaml"
    path.write_text(text)
    return path


def test_server_moves_a_joint_of_a_classical_can_marm(tmp_path: Path) -> None:
    from marmctl.client import MarmClient, Rate

    config = classical_config(tmp_path)
    # the comm-break threshold of the tests' servers (DEFAULT_TEST_COMM_BREAK_S): the
    # classical PDOs are under test here, and this process shares two cores with others
    with server_process("--comm-break-ms", "50",
                        global_args=("--config", str(config))) as (_, (host, port)), \
            realtime(), MarmClient(host, port, period_s=0.004, client_name="classic") as client:
        client.connect()
        client.retrieve_slave_info()
        deadline = time.monotonic() + 2.0
        while client.motor(11) is None and time.monotonic() < deadline:
            time.sleep(0.02)
        # joint 1: no gravity load, impedance mode holds it where it is
        assert client.motor(11) is not None, "no telemetry of drive 11"
        client.start_motors({11: (ControlMode.IMPEDANCE, IMPEDANCE_GAINS)})
        # gains 1-4 go in RPDO3/4; gain 5 is in no classical RPDO: the server wrote it by SDO
        assert client.read_sdo(11, "gains.gain_5") == pytest.approx(IMPEDANCE_GAINS[4])
        assert client.read_sdo(11, "gains.gain_1") == pytest.approx(IMPEDANCE_GAINS[0])
        client.release_brakes([11])
        status = client.motor(11)
        assert status is not None
        q0 = {11: float(status.link_position_rad)}
        target = min_jerk(q0, {11: 0.1}, 0.5)
        rate = Rate(client.period_s)
        t0 = time.monotonic()
        while (t := time.monotonic() - t0) < 0.7:
            client.feed_motors(target(t))
            rate.sleep()
        client.feed_motors(target(0.7), RefFlag.LAST_REF)
        time.sleep(0.5)  # impedance mode: let the joint settle on its last reference
        q = client.read_sdo(11, "measurements.link_position_rad")
        # the compliant impedance spring ends 0.02-0.03 rad past it, as on the FD bus
        assert q - q0[11] == pytest.approx(0.1, abs=0.04)
        assert client.read_sdo(11, "references.position_ref_rad") == pytest.approx(
            q0[11] + 0.1, abs=1e-5)
        # SET_GAINS changes gain 5 by SDO; a reference that would change it is refused
        new_gains = (*IMPEDANCE_GAINS[:4], 0.01)
        client.set_gains({11: new_gains})
        assert client.read_sdo(11, "gains.gain_5") == pytest.approx(0.01)
        hold = client.read_sdo(11, "references.position_ref_rad")
        client.feed_motors([MotorRef(11, ControlMode.IMPEDANCE, hold + 0.05,
                                     gains=(*IMPEDANCE_GAINS[:4], 0.02))])
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and (
                client.last_safety_event is None
                or "SET_GAINS" not in client.last_safety_event.detail):
            time.sleep(0.01)
        event = client.last_safety_event
        assert event is not None and "gain 5 is 0.02" in event.detail, event
        assert client.read_sdo(11, "references.position_ref_rad") == pytest.approx(hold)
        client.engage_brakes([11])
        client.stop_motors()
        client.stop_client()
