"""An example test of a MARM application, using only the marmctl pytest plugin.

Copy it next to your own tests. With marmctl installed, the plugin is active (pytest11
entry point): ``marm_client`` is a MarmClient connected to a fresh simulated MARM (a
lockstep emulator with its server on a free port), slaves retrieved; after the test the
plugin holds, engages the brakes, stops the motors and disconnects, whatever happened.

    pytest examples/test_marm_example.py                          # simulated MARM
    pytest examples/test_marm_example.py --marm-target udp://robot:54321   # a real one

The test: start the wrist of arm 1 in position mode, release its brake, move it by
0.1 rad along a minimum-jerk profile streamed at the client's period, expect it there,
engage the brake, stop the motor.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import pytest

from marmctl import BrakeStatus, ControlMode, MarmClient, Rate, RefFlag

JOINT = 16  # the wrist of arm 1
DELTA_RAD = 0.1
MOVE_S = 1.0
TOLERANCE_RAD = 0.01

pytestmark = pytest.mark.marm


def min_jerk(u: float) -> float:
    """10u^3 - 15u^4 + 6u^5 on [0, 1]: zero velocity and acceleration at both ends."""
    u = min(max(u, 0.0), 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


def wait_until(condition: Callable[[], bool], timeout_s: float = 2.0) -> None:
    """Poll ``condition`` until it holds (fail after ``timeout_s``)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.01)


def test_wrist_moves_by_a_tenth_of_a_radian(marm_client: MarmClient) -> None:
    client = marm_client
    client.start_motors({JOINT: ControlMode.POSITION})  # gains 200, 0, 10, 0, 0
    client.release_brakes([JOINT])
    status = client.motor(JOINT)
    assert status is not None and status.brake_status == BrakeStatus.RELEASED
    q0 = status.link_position_rad
    target = q0 + DELTA_RAD

    rate = Rate(client.period_s)  # absolute deadlines at the client's period
    t0 = time.monotonic()
    while (t := time.monotonic() - t0) < MOVE_S:
        client.feed_motors({JOINT: q0 + DELTA_RAD * min_jerk(t / MOVE_S)})  # MULTI_REF
        rate.sleep()
    client.feed_motors({JOINT: target}, RefFlag.LAST_REF)

    def at_target() -> bool:
        now = client.motor(JOINT)
        return now is not None and abs(now.link_position_rad - target) < TOLERANCE_RAD

    wait_until(at_target)

    client.engage_brakes([JOINT])
    client.stop_motors()
    status = client.motor(JOINT)
    assert status is not None and status.brake_status == BrakeStatus.ENGAGED
    assert abs(status.link_position_rad - target) < TOLERANCE_RAD
