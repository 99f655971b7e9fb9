"""The drive laws seen as a user sees them: through the server (``marm_server``: the
lockstep emulator and its server in a process of their own) and MarmClient.

Position mode with the paper's default gains (200, 0, 10): once the brakes of the
gravity-loaded joints open (shoulder pitch and elbow of every arm, from the stretched
out start pose) and no reference is sent for 1.5 s, no joint leaves the braked pose by
more than 0.01 rad (measured: 4.6 mrad at the shoulders, 1.7 mrad at the elbows: the
drive's motor-side loop holds the link with N * Kp = 20 000 Nm/rad). Impedance mode with
the paper's impedance gains (1000, 10, 1.0, 0.7, 0.007) is compliant: the same joints
give way to gravity as a 1000 Nm/rad spring does (~0.1 rad at the shoulders).
"""

from __future__ import annotations

import time
from typing import Any

import pytest

from marmctl.protocol.messages import BrakeStatus, Cia402State, ControlMode

pytestmark = pytest.mark.timeout(60)

#: the gravity-loaded joints of the stretched-out arms: shoulder pitch and elbow
LOADED = (12, 13, 22, 23, 32, 33)
WATCH_S = 1.5
HOLD_RAD = 0.01
POSITION_GAINS = (200.0, 0.0, 10.0, 0.0, 0.0)
IMPEDANCE_GAINS = (1000.0, 10.0, 1.0, 0.7, 0.007)


def wait_for(cond: Any, timeout_s: float = 5.0) -> None:
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            raise AssertionError("condition not met in time")
        time.sleep(0.005)


def released_and_enabled(client: Any) -> bool:
    states = [client.motor(j) for j in LOADED]
    return all(s is not None and s.brake_status == BrakeStatus.RELEASED
               and s.cia402_state == Cia402State.OPERATION_ENABLED for s in states)


def excursions_after_release(client: Any, mode: ControlMode,
                             gains: tuple[float, ...]) -> tuple[dict[int, float],
                                                                dict[int, float]]:
    """Start ``mode`` on the loaded joints, open their brakes and watch WATCH_S without
    references: the largest distance from the braked pose and the last one, by joint."""
    braked = {j: client.motor(j).link_position_rad for j in LOADED}
    client.start_motors({j: (mode, gains) for j in LOADED})
    client.release_brakes(list(LOADED))
    wait_for(lambda: released_and_enabled(client))
    worst = dict.fromkeys(LOADED, 0.0)
    last: dict[int, float] = {}
    end = time.monotonic() + WATCH_S
    while time.monotonic() < end:
        for j in LOADED:
            status = client.motor(j)
            assert status is not None
            assert status.brake_status == BrakeStatus.RELEASED
            last[j] = status.link_position_rad - braked[j]
            worst[j] = max(worst[j], abs(last[j]))
        time.sleep(0.004)
    client.engage_brakes(list(LOADED))
    client.stop_motors()
    return worst, last


def test_position_mode_holds_every_loaded_joint_when_its_brake_opens(
        marm_client: Any) -> None:
    worst, _last = excursions_after_release(marm_client, ControlMode.POSITION,
                                            POSITION_GAINS)
    assert all(worst[j] < HOLD_RAD for j in LOADED), worst
    # the loop does hold against gravity (a measurable sag, not a brake still closed)
    assert all(worst[j] > 1e-4 for j in (12, 22, 32)), worst


def test_impedance_mode_stays_compliant(marm_client: Any) -> None:
    worst, last = excursions_after_release(marm_client, ControlMode.IMPEDANCE,
                                           IMPEDANCE_GAINS)
    # 92 Nm of gravity on a 1000 Nm/rad spring: ~0.09 rad at the shoulders, swinging
    # (damping ratio ~0.05) but bounded; twenty times the position mode's sag
    for j in (12, 22, 32):
        assert 0.05 < worst[j] < 0.3, worst
        assert 0.03 < last[j] < 0.25, last
