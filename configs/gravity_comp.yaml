# Gravity compensation (marmctl.apps): the motors start in impedance mode, the brakes
# are released, stiffness and damping are ramped smoothly to zero while the gravity
# torques (pinocchio, from the URDF, at the measured joint positions) are sent every
# period; at the end (or on Ctrl-C) the gains are ramped back, the impedance controller
# holds the position, then the brakes engage and the motors stop.
# Same format as trajectory.yaml (paper, figure 10); loaded and validated by
# marmctl.apps.usecase_config.load_gravity_config before anything moves.
# ${PWD} = the directory of THIS file; ${NAME} = environment variable NAME.

network:
  hostname: localhost
  port: 54321
  timeout: 1000          # reply timeout, ms

UDP_period_ms: 2         # 2.0 .. 4.44 ms (225 .. 500 Hz)

# impedance gains the motors start with and return to:
# stiffness, damping, tau_p, tau_f, tau_d (only stiffness and damping are ramped)
gains: [1000.0, 10.0, 1.0, 0.7, 0.007]

ramp_time_sec: 2.0       # each ramp: gains -> 0 at the start, 0 -> gains at the end
duration_sec: 10.0       # time at zero gains between the ramps; null = until Ctrl-C

joints: all              # or a list of drive ids, e.g. [11, 12, 13, 14, 15, 16]

model:
  urdf_path: ${PWD}/urdf/marm.urdf
