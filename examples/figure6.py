"""The paper's figure 6, through MarmClient only: a small move of one wrist joint.

Run a simulated MARM and its server, then this program::

    marmctl server --sim &          # the server on 127.0.0.1:54321 over the simulator
    python examples/figure6.py --joint 16 --delta 0.2

Sequence: set_period, connect (starts the receive thread, the paper's ``run``),
retrieve_slave_info, start_motors (position mode), release_brakes, feed_motors at the
period (MULTI_REF) along a minimum-jerk profile until the measured position (motor status
stream) reaches the target, LAST_REF, engage_brakes, stop_motors, stop_client (on leaving
the ``with`` block). Every step runs only if the previous one succeeded: a failure raises
a typed exception (CommandTimeout, CommandRejected, NotAliveError, SafetyStop ...) and the
``with`` block still disconnects, which makes the server stop the motors safely.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

from marmctl import ControlMode, MarmClient, MarmError, Rate, RefFlag


def smoothstep5(u: float) -> float:
    """The minimum-jerk profile s(u) = 10u^3 - 15u^4 + 6u^5 on [0, 1]."""
    u = min(max(u, 0.0), 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


def move_joint(client: MarmClient, joint: int, delta_rad: float, duration_s: float,
               tolerance_rad: float, settle_timeout_s: float) -> float:
    """Figure 6 from retrieve_slave_info to stop_motors; returns the final position error.

    :raises MarmError: any step failed (see the exception's type and message).
    :raises TimeoutError: the joint did not reach the target in time.
    """
    slaves = client.retrieve_slave_info()
    print(f"{len(slaves.slaves)} slaves on the bus", file=sys.stderr)
    client.start_motors({joint: ControlMode.POSITION})  # default gains 200, 0, 10, 0, 0
    client.release_brakes([joint])

    # where the joint is now (telemetry flows since retrieve_slave_info)
    deadline = time.monotonic() + 2.0
    while (status := client.motor(joint)) is None:
        if time.monotonic() > deadline:
            raise TimeoutError(f"no motor status for joint {joint}")
        time.sleep(client.period_s)
    q0 = status.link_position_rad
    target = q0 + delta_rad
    print(f"joint {joint}: {q0:+.4f} rad -> {target:+.4f} rad in {duration_s:.1f} s",
          file=sys.stderr)

    rate = Rate(client.period_s)
    t0 = time.monotonic()
    give_up = t0 + duration_s + settle_timeout_s
    while True:
        t = time.monotonic() - t0
        client.feed_motors({joint: q0 + delta_rad * smoothstep5(t / duration_s)})
        status = client.motor(joint)
        if (t >= duration_s and status is not None
                and abs(status.link_position_rad - target) <= tolerance_rad):
            break
        if time.monotonic() > give_up:
            raise TimeoutError(f"joint {joint} did not reach {target:+.4f} rad")
        rate.sleep()
    client.feed_motors({joint: target}, RefFlag.LAST_REF)  # back to Motors Started

    client.engage_brakes([joint])
    client.stop_motors()
    assert status is not None
    return status.link_position_rad - target


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=54321)
    parser.add_argument("--period-ms", type=float, default=4.0)
    parser.add_argument("--timeout-ms", type=float, default=1000.0,
                        help="reply wait per attempt (3 attempts)")
    parser.add_argument("--joint", type=int, default=16, help="a wrist joint: 16, 26, 36")
    parser.add_argument("--delta", type=float, default=0.2, help="move by this (rad)")
    parser.add_argument("--duration", type=float, default=1.0, help="move time (s)")
    parser.add_argument("--tolerance", type=float, default=0.01, help="rad")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)

    try:
        with MarmClient(args.host, args.port, timeout_s=args.timeout_ms / 1000.0) as client:
            client.set_period(args.period_ms / 1000.0)
            info = client.connect()
            print(f"connected to {info.server_version!r}, session {info.session_id}, "
                  f"period {info.period_s * 1e3:.2f} ms", file=sys.stderr)
            error = move_joint(client, args.joint, args.delta, args.duration,
                               args.tolerance, settle_timeout_s=3.0)
            print(f"done: final error {error * 1e3:+.2f} mrad")
    except (MarmError, TimeoutError) as exc:
        print(f"figure6: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
