"""Cost of the shared multi-body physics: one ``step(0.002)`` of the 18-joint MARM.

Figures (median over batches, µs per 2 ms cycle):

* ``physics.step_us``: ``step(0.002)`` (4 substeps) with all brakes released, every
  joint in POSITION mode (Kp 3000 / Kd 60) holding the arms against gravity with a
  feed-forward, a joint moving on a sine -- the emulator in operation;
* ``physics.realtime_factor``: 2000 µs / ``physics.step_us``;
* ``physics.step_braked_us``: the same step with all brakes engaged (at rest);
* ``physics.cycle_us``: step plus what the emulated devices read per SYNC
  (18 ``joint_state``, 3 ``wrist_wrench``, ``imu``, ``power``).

Run: ``python -m bench.bench_physics`` (or ``python -m bench physics``).
"""

from __future__ import annotations

import math
import statistics
import time
from pathlib import Path
from typing import Any

from slave_emulators.physics import ControlMode, JointCommand, RobotPhysics, physics_from_config

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "marm.yaml"
DT = 0.002
BATCH = 250
BATCHES = 12


def _operating(phys: RobotPhysics) -> None:
    gravity = phys.gravity_torques()
    for jid in phys.joint_ids:
        phys.set_command(jid, JointCommand(
            enabled=True, mode=ControlMode.POSITION, gains=(3000.0, 0.0, 60.0, 0.0, 0.0),
            torque_ref_Nm=gravity[jid], brake_release=True))
    for _ in range(100):  # brakes released, transients over
        phys.step(DT)


def _median_us(phys: RobotPhysics, read_devices: bool) -> float:
    samples = []
    k = 0
    for _ in range(BATCHES):
        start = time.perf_counter()
        for _ in range(BATCH):
            k += 1
            phys.set_command(11, JointCommand(
                enabled=True, mode=ControlMode.POSITION, gains=(3000.0, 0.0, 60.0, 0.0, 0.0),
                position_ref_rad=0.3 * math.sin(0.005 * k), brake_release=True))
            phys.step(DT)
            if read_devices:
                for jid in phys.joint_ids:
                    phys.joint_state(jid)
                for arm in (1, 2, 3):
                    phys.wrist_wrench(arm)
                phys.imu()
                phys.power()
        samples.append((time.perf_counter() - start) / BATCH * 1e6)
    return statistics.median(samples)


def run(results: dict[str, Any]) -> None:
    """Measure and print the physics figures; store them in ``results``."""
    braked = physics_from_config(CONFIG)
    for _ in range(100):
        braked.step(DT)
    step_braked = _median_us(braked, read_devices=False)

    phys = physics_from_config(CONFIG)
    _operating(phys)
    step = _median_us(phys, read_devices=False)
    cycle = _median_us(phys, read_devices=True)

    results["physics.step_us"] = round(step, 1)
    results["physics.realtime_factor"] = round(DT * 1e6 / step, 1)
    results["physics.step_braked_us"] = round(step_braked, 1)
    results["physics.cycle_us"] = round(cycle, 1)
    print(f"   step(0.002), 18 joints, 4 substeps, operating: {step:7.1f} µs "
          f"({DT * 1e6 / step:.1f}x real time)")
    print(f"   step(0.002), all brakes engaged:              {step_braked:7.1f} µs")
    print(f"   step + 18 joint_state + 3 wrench + imu + power: {cycle:5.1f} µs")


if __name__ == "__main__":
    run({})
