"""Benchmark of the flight recorder (prints figures, never asserts).

* its cost in the cyclic loop: one cycle's telemetry into the rings (18 motors, 3 FT6,
  3 IMU, 1 power board), the references of one SET_MOTOR_REFS (18 motors), one bus frame
  through the tap, as CPU time of the calling thread (``time.thread_time``) per call;
* the frames per cycle of the embedded simulator (what the frame ring is sized for);
* a dump of a full 10 s ring at 500 Hz: the writer thread's CPU time and wall time, the
  file size.

Figures go into ``results`` (``flight_recorder.*``).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

from bench import write_results
from marmctl.protocol import messages as m
from marmctl.server.flight_recorder import FlightRecorder

ROOT = Path(__file__).resolve().parent.parent
CALLS = 20_000


def _per_call_us(fn: Any, calls: int = CALLS) -> float:
    t0 = time.thread_time()
    for _ in range(calls):
        fn()
    return (time.thread_time() - t0) / calls * 1e6


def _frames_per_cycle() -> float:
    from marmctl.config import load_robot_config
    from marmctl.server.core import MarmServer

    with MarmServer(load_robot_config(ROOT / "configs" / "marm.yaml"), sim=True, port=0,
                    flight_recorder_dir=tempfile.mkdtemp()) as srv:
        rec = srv.flight_recorder
        assert rec is not None
        time.sleep(1.0)
        f0, c0 = rec.frames.written, rec.motors.written
        time.sleep(2.0)
        return (rec.frames.written - f0) / max(1, rec.motors.written - c0)


def run(results: dict[str, Any]) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        rec = FlightRecorder(10.0, tmp, motors=18, ft6=3, imu=3, power=1, nodes=25)
        try:
            bodies = (m.MotorStatus(1, np.zeros(18, m.MOTOR_STATUS_DTYPE)),
                      m.Ft6Status(1, np.zeros(3, m.FT6_DTYPE)),
                      m.ImuStatus(1, np.zeros(3, m.IMU_DTYPE)),
                      m.PowerStatus(1, np.zeros(1, m.POWER_DTYPE)))
            refs = m.SetMotorRefs(m.RefFlag.MULTI_REF, m.make_records(
                m.MOTOR_REF_DTYPE, 18, motor_id=np.arange(11, 29)))
            frame = can.Message(arbitration_id=0x18B, data=bytes(64), is_fd=True,
                                is_extended_id=False)
            telemetry_us = _per_call_us(lambda: rec.on_telemetry(bodies, time.monotonic()))
            refs_us = _per_call_us(lambda: rec.on_references(refs, time.monotonic()))
            frame_us = _per_call_us(lambda: rec.frames.on_sent(frame), 200_000)
            # fill the rings as 10 s at 500 Hz would (47 frames per cycle)
            for _ in range(rec.motors.capacity):
                rec.on_telemetry(bodies, time.monotonic())
                rec.on_references(refs, time.monotonic())
            for _ in range(rec.frames.capacity):
                rec.frames.on_sent(frame)
            cpu0, wall0 = time.process_time(), time.monotonic()
            rec.dump("COMM_BREAK", lambda p: m.SafetyEvent(
                m.SafetyCause.COMM_BREAK, m.SafetyAction.RECOVERY, m.ServerState.MOTORS_STOPPED,
                0, 0, f"bench {p}", {}), time.monotonic() - rec.after_trip_s)
            rec.wait_idle(600.0)
            cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
            (dump,) = rec.dumps
            size = dump.bytes_written
            state = dump.state
        finally:
            rec.close()
    per_cycle_sim = _frames_per_cycle()
    figures = {
        "flight_recorder.telemetry_per_cycle_us": round(telemetry_us, 2),
        "flight_recorder.refs_per_message_us": round(refs_us, 2),
        "flight_recorder.frame_us": round(frame_us, 3),
        "flight_recorder.sim_frames_per_cycle": round(per_cycle_sim, 1),
        "flight_recorder.cycle_cost_us": round(telemetry_us + refs_us
                                               + per_cycle_sim * frame_us, 1),
        "flight_recorder.dump_10s_cpu_s": round(cpu, 2),
        "flight_recorder.dump_10s_wall_s": round(wall, 2),
        "flight_recorder.dump_10s_bytes": size,
        "flight_recorder.dump_state": state,
    }
    for k, v in figures.items():
        print(f"  {k:44s} {v}")
    results.update(figures)


if __name__ == "__main__":
    out: dict[str, Any] = {}
    run(out)
    write_results(out)
