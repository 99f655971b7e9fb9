# The GMV test procedure (paper figure 11) in the step format. `marmctl procedure run
# gmv` runs the built-in implementation (marmctl.apps.gmv.run_gmv: the same flow with
# the decision as a step of its own); this file is the same flow as a script:
#   marmctl procedure run configs/procedures/gmv.yaml
#
#   start motors (impedance) -> release brake, no wait -> torque refs compensating
#   gravity -> brake status released? -- yes --> torque trajectory, K and D to zero
#                                       \- no --> stop procedure (brakes engaged,
#                                                 motors stopped)
# The "no" branch is the runner's rule: a step that fails runs the stop procedure.
name: gmv_scripted
description: GMV test procedure (figure 11) as a scripted procedure
period_ms: 4

steps:
  - connect
  - discover: {expect: robot}
  - name: start motors in impedance mode
    start_motors: {joints: all, mode: impedance}   # 1000, 10, 1.0, 0.7, 0.007
  - name: release brakes without waiting, gravity torques, brake status released?
    release_brakes: {joints: all, confirm: telemetry, gravity_torque: true, timeout_s: 0.5}
  - name: torque trajectory with stiffness and damping reduced to zero
    torque_trajectory: {duration_s: 2.0, ramp_s: 1.0, gravity: true, drift_limit_rad: 0.05}
  - expect: {no_faults: all, state: motors_started}
  - engage_brakes
  - stop_motors
  - expect: {brakes: engaged, within_s: 0.5}
