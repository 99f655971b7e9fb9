"""Synthetic MARM telemetry for the recording tests: real protocol bodies, passed through
the codec (encode + decode) so that they are exactly what a client receives."""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from marmctl.protocol.codec import Codec
from marmctl.protocol.messages import (
    FT6_DTYPE,
    IMU_DTYPE,
    MOTOR_STATUS_DTYPE,
    POWER_DTYPE,
    BrakeStatus,
    Cia402State,
    ControlMode,
    Ft6Status,
    ImuStatus,
    MotorStatus,
    PowerStatus,
    SafetyAction,
    SafetyCause,
    SafetyEvent,
    ServerStatus,
    StatusFigures,
    make_records,
)
from marmctl.protocol.states import ServerState

JOINTS = np.array([a * 10 + j for a in (1, 2, 3) for j in range(1, 7)], dtype=np.uint16)
FT6_IDS = np.array([17, 27, 37], dtype=np.uint16)
IMU_IDS = np.array([40], dtype=np.uint16)
POWER_IDS = np.array([41], dtype=np.uint16)
PERIOD_S = 0.002
STATUS_EVERY = 50  # SERVER_STATUS every 50 cycles (10 Hz at 500 Hz)

_CODEC = Codec()


@dataclass(frozen=True)
class Sample:
    """One message as a client handler sees it."""

    body: Any
    seq: int
    timestamp_s: float
    cycle: int


def _through_codec(body: Any, seq: int, ts: float) -> Any:
    data = _CODEC.encode(body, seq=seq, session_id=7, timestamp_s=ts, validate=True)
    return _CODEC.decode(data).body


def motor_status(cycle: int, t: float) -> MotorStatus:
    n = len(JOINTS)
    k = np.arange(n, dtype=np.float64)
    ref = 0.5 * np.sin(2 * math.pi * 0.5 * t + k * 0.3)
    pos = 0.5 * np.sin(2 * math.pi * 0.5 * (t - 0.04) + k * 0.3)
    vel = 0.5 * 2 * math.pi * 0.5 * np.cos(2 * math.pi * 0.5 * t + k * 0.3)
    motor_pos = pos + 0.001 * np.sin(7 * t + k)
    motor_pos[5] = math.nan  # one drive without a deflection encoder
    rec = make_records(
        MOTOR_STATUS_DTYPE, n, motor_id=JOINTS, statusword=0x0237,
        cia402_state=Cia402State.OPERATION_ENABLED, control_mode=ControlMode.POSITION,
        brake_status=BrakeStatus.RELEASED, link_position_rad=pos, motor_position_rad=motor_pos,
        link_velocity_rad_s=vel, motor_velocity_rad_s=vel * 1.01,
        torque_Nm=20 * np.sin(t + k) + 0.1 * k, current_A=2 * np.sin(t + k),
        motor_temperature_degC=35 + 0.5 * t + k * 0.1, board_temperature_degC=30 + 0.2 * t,
        position_ref_fb_rad=ref, velocity_ref_fb_rad_s=vel, torque_ref_fb_Nm=0.0,
        fault_bits=(cycle // 1000) % 2)
    return MotorStatus(cycle, rec)


def ft6_status(cycle: int, t: float) -> Ft6Status:
    n = len(FT6_IDS)
    return Ft6Status(cycle, make_records(
        FT6_DTYPE, n, node_id=FT6_IDS, sample_counter=cycle & 0xFFFF,
        force_x_N=np.sin(t) + np.arange(n), force_y_N=1.5, force_z_N=-9.81 * np.arange(1, n + 1),
        torque_x_Nm=0.01 * t, torque_y_Nm=0.0, torque_z_Nm=-0.25))


def imu_status(cycle: int, t: float) -> ImuStatus:
    q = np.array([math.cos(t / 4), 0.0, 0.0, math.sin(t / 4)])
    return ImuStatus(cycle, make_records(
        IMU_DTYPE, 1, node_id=IMU_IDS, angular_rate_rad_s=[[0.01, -0.02, 0.5]],
        acceleration_m_s2=[[0.0, 0.1 * math.sin(t), 9.81]], orientation_wxyz=[q],
        temperature_degC=31.5))


def power_status(cycle: int, t: float) -> PowerStatus:
    return PowerStatus(cycle, make_records(
        POWER_DTYPE, 1, node_id=POWER_IDS, battery_voltage_V=48.0 - 0.01 * t,
        load_voltage_V=47.5, load_current_A=3.0 + math.sin(t), pcb_temperature_degC=40.0,
        heatsink_temperature_degC=45.0, battery_temperature_degC=28.0))


def server_status(cycle: int, t: float) -> ServerStatus:
    figures = StatusFigures(cycle=cycle, uptime_s=t, ref_period_mean_s=PERIOD_S * (1 + 0.05 *
                            math.sin(t)), ref_window=100, refs_received=cycle, refs_rejected=0,
                            rate_violations=0, comm_breaks=0, overruns=cycle // 2000)
    return ServerStatus.make(ServerState.MOTORS_CONTROLLED, cycle, PERIOD_S, 0, figures)


def safety_event(t: float) -> SafetyEvent:
    return SafetyEvent(SafetyCause.RATE_DEGRADED, SafetyAction.NONE,
                       ServerState.MOTORS_CONTROLLED, 0, 0,
                       'rolling mean 4.6 ms, "out of band",\nallowed 2.0-4.44 ms',
                       {"ref_period_mean_s": 0.0046, "limit_s": 0.00444, "t_s": t})


def stream(duration_s: float = 10.0, *, period_s: float = PERIOD_S,
           codec: bool = True) -> Iterator[Sample]:
    """Every message of ``duration_s`` of telemetry at 1/period_s, in send order: per cycle
    motor, FT6, IMU, power; a server status every STATUS_EVERY cycles; two safety events."""
    seq = 1
    cycles = round(duration_s / period_s)
    for cycle in range(cycles):
        t = cycle * period_s
        bodies: list[Any] = [motor_status(cycle, t), ft6_status(cycle, t), imu_status(cycle, t),
                             power_status(cycle, t)]
        if cycle % STATUS_EVERY == 0:
            bodies.append(server_status(cycle, t))
        if cycle in (cycles // 3, 2 * cycles // 3):
            bodies.append(safety_event(t))
        for body in bodies:
            yield Sample(_through_codec(body, seq, 100.0 + t) if codec else body, seq,
                         100.0 + t, cycle)
            seq += 1


def expected_counts(duration_s: float = 10.0, period_s: float = PERIOD_S) -> dict[str, int]:
    """How many messages :func:`stream` yields per stream."""
    cycles = round(duration_s / period_s)
    return {"motor_status": cycles, "ft6": cycles, "imu": cycles, "power": cycles,
            "server_status": math.ceil(cycles / STATUS_EVERY), "safety_events": 2}


def example_recording(path: Any, duration_s: float = 10.0, seed: int = 7) -> None:
    """A realistic-looking recording for the plot example (docs/img/plot_example.png):
    jittered receive times around 2 ms, a stretch at ~3.3 ms, a short excursion above
    4.44 ms that the server reports (RATE_DEGRADED, then RATE_RECOVERED), and the server's
    rolling mean of the reference period in SERVER_STATUS."""
    from marmctl.recording.writer import TelemetryRecorder

    rng = np.random.default_rng(seed)
    t, times, periods = 0.0, [], []
    while t < duration_s:
        if 4.0 <= t < 6.0:
            nominal = 0.0033
        elif 6.4 <= t < 7.2:
            nominal = 0.0052
        else:
            nominal = 0.002
        p = max(0.0012, nominal + rng.normal(0.0, 0.00012) + (rng.random() < 0.01) * 0.0015)
        periods.append(p)
        times.append(t)
        t += p
    window = 100
    t0_ns = 1_700_000_000_000_000_000
    degraded = False
    with TelemetryRecorder(path, queue_size=1 << 20,
                           metadata={"source": "synthetic example"}) as rec:
        seq = 1
        for cycle, t in enumerate(times):
            log_ns = t0_ns + int(t * 1e9)
            for body in (motor_status(cycle, t), ft6_status(cycle, t), imu_status(cycle, t),
                         power_status(cycle, t)):
                rec.record(None, body, log_ns, seq=seq, server_time_s=100.0 + t)
                seq += 1
            recent = periods[max(0, cycle - window + 1):cycle + 1]
            mean = float(np.mean(recent))
            if cycle % STATUS_EVERY == 0:
                figures = StatusFigures(cycle=cycle, uptime_s=t, ref_period_mean_s=mean,
                                        ref_window=window, refs_received=cycle)
                rec.record(None, ServerStatus.make(ServerState.MOTORS_CONTROLLED, cycle,
                                                   PERIOD_S, 0, figures), log_ns, seq=seq)
                seq += 1
            if cycle >= window and (mean > 1 / 225) != degraded:
                degraded = not degraded
                cause = SafetyCause.RATE_DEGRADED if degraded else SafetyCause.RATE_RECOVERED
                rec.record(None, SafetyEvent(cause, SafetyAction.NONE,
                                             ServerState.MOTORS_CONTROLLED, 0, 0,
                                             f"rolling mean {mean * 1e3:.2f} ms",
                                             {"ref_period_mean_s": mean}), log_ns, seq=seq)
                seq += 1


if __name__ == "__main__":  # regenerate the README's example plot
    import sys
    from pathlib import Path

    from marmctl.recording.plots import plot_recording
    from marmctl.recording.reader import load_recording

    out = Path(sys.argv[1] if len(sys.argv) > 1 else "docs/img/plot_example.png")
    mcap_path = out.with_suffix(".mcap")
    example_recording(mcap_path)
    plot_recording(load_recording(mcap_path), [11, 12, 13], out,
                   title="marmctl plot run.mcap --joints 11,12,13 (synthetic recording)")
    mcap_path.unlink()
    print(out)
