"""Benchmark of the flight recorder (prints figures, never asserts).

* its cost in the cyclic loop: one cycle's telemetry into the rings (18 motors, 3 FT6,
  3 IMU, 1 power board), the references of one SET_MOTOR_REFS (18 motors), one bus frame
  through the tap, as CPU time of the calling thread (``time.thread_time``) per call;
* the frames per cycle of the embedded simulator (what the frame ring is sized for);
* a dump of a full 10 s ring at 500 Hz: the writer's CPU time (the forked child's), the
  CPU time it costs the recording process, the wall time, the file size;
* how long the fork holds the interpreter lock of a ``MarmServer(sim=True)`` (the realtime
  threads wait that long once per dump), and that process's resident size.

Figures go into ``results`` (``flight_recorder.*``).
"""

from __future__ import annotations

import os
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


def _sim_server_figures() -> tuple[float, float, float]:
    """A ``MarmServer(sim=True)``: bus frames per cycle, the fork pause of one dump (s),
    the process's resident size (MB)."""
    from marmctl.config import load_robot_config
    from marmctl.server.core import MarmServer

    with MarmServer(load_robot_config(ROOT / "configs" / "marm.yaml"), sim=True, port=0,
                    flight_recorder_dir=tempfile.mkdtemp()) as srv:
        rec = srv.flight_recorder
        assert rec is not None
        time.sleep(1.0)
        f0, c0 = rec.frames.written, rec.motors.written
        time.sleep(2.0)
        per_cycle = (rec.frames.written - f0) / max(1, rec.motors.written - c0)
        rec.dump("COMM_BREAK", _bench_event, time.monotonic() - rec.after_trip_s)
        rec.wait_idle(120.0)
        pause = rec.dumps[-1].fork_pause_s
        with open("/proc/self/statm") as statm:
            rss_mb = int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
        return per_cycle, pause, rss_mb


def _bench_event(path: Path | None) -> m.SafetyEvent:
    return m.SafetyEvent(m.SafetyCause.COMM_BREAK, m.SafetyAction.RECOVERY,
                         m.ServerState.MOTORS_STOPPED, 0, 0, f"bench {path}", {})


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
            rec.dump("COMM_BREAK", _bench_event, time.monotonic() - rec.after_trip_s)
            rec.wait_idle(600.0)
            own_cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
            (dump,) = rec.dumps
        finally:
            rec.close()
    per_cycle_sim, sim_fork_pause, sim_rss_mb = _sim_server_figures()
    figures = {
        "flight_recorder.telemetry_per_cycle_us": round(telemetry_us, 2),
        "flight_recorder.refs_per_message_us": round(refs_us, 2),
        "flight_recorder.frame_us": round(frame_us, 3),
        "flight_recorder.sim_frames_per_cycle": round(per_cycle_sim, 1),
        "flight_recorder.cycle_cost_us": round(telemetry_us + refs_us
                                               + per_cycle_sim * frame_us, 1),
        "flight_recorder.dump_10s_cpu_s": round(dump.cpu_s, 2),
        "flight_recorder.dump_10s_recorder_cpu_s": round(own_cpu, 3),
        "flight_recorder.dump_10s_wall_s": round(wall, 2),
        "flight_recorder.dump_10s_bytes": dump.bytes_written,
        "flight_recorder.dump_state": dump.state,
        "flight_recorder.writer": "forked" if rec.fork else "thread",
        "flight_recorder.sim_server_fork_pause_ms": round(sim_fork_pause * 1e3, 2),
        "flight_recorder.sim_server_rss_mb": round(sim_rss_mb),
    }
    for k, v in figures.items():
        print(f"  {k:44s} {v}")
    results.update(figures)


if __name__ == "__main__":
    out: dict[str, Any] = {}
    run(out)
    write_results(out)
