# A smoke test of the whole chain (client -> server -> CANopen -> drives): connect,
# discover the MARM, move the wrist of arm 1 by +0.1 rad in position mode and back,
# check the telemetry, stop. Run it:   marmctl procedure run smoke
# (against `marmctl server --sim`, or a real robot). Format: docs/procedures.md.
name: smoke
description: connect, discover, wrist 16 +0.1 rad and back, telemetry checks, stop
period_ms: 4

steps:
  - connect
  - name: discover the whole MARM
    discover: {expect: robot}           # every node of configs/marm.yaml, nothing else
  - expect:
      no_faults: all
      brakes: engaged
      temperature: {below_degC: 60}
      ft: {force_N: [-50, 50], torque_Nm: [-5, 5]}
  - start_motors: {joints: [16], mode: position}   # gains: the default 200, 0, 10, 0, 0
  - release_brakes: {joints: [16]}
  - name: wrist 16 by +0.1 rad
    move_to: {positions: {16: 0.1}, relative: true, duration_s: 1.0, tolerance_rad: 0.01}
  - hold: {duration_s: 0.5}
  - name: wrist 16 back
    move_to: {positions: {16: -0.1}, relative: true, duration_s: 1.0, tolerance_rad: 0.01}
  - expect:
      no_faults: [16]
      brakes: {joints: [16], status: released}
      state: motors_started
  - engage_brakes
  - stop_motors
  - name: brakes engaged after the stop
    expect: {brakes: {joints: all, status: engaged}, within_s: 0.5}
