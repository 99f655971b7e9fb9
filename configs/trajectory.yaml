# Trajectory generator (marmctl.apps): the client/server configuration file of the
# reference implementation (paper, figure 10), key names kept. Loaded and validated by
# marmctl.apps.usecase_config.load_trajectory_config before anything moves.
#
# Joint ids are drive ids (arm a, joint j -> 10*a + j); positions in rad, times in s.
# Path variables: ${PWD} = the directory of THIS file (not the shell's working
# directory); ${NAME} = environment variable NAME; relative paths are relative to this
# file.

network:
  hostname: localhost
  port: 54321
  timeout: 1000          # reply timeout, ms

#####position#####
control_mode: position
# position gains: Kp, Ki, Kd, 0, 0 -- of the drive's motor-side loop: the link sees
# N x them (20 000 Nm/rad, 1 000 Nm s/rad at N = 100; docs/object-dictionary.md, "Gains")
gains: [200.0, 0.0, 10.0, 0.0, 0.0]
#####position#####

#####impedance#####
#control_mode: impedance
# impedance gains: stiffness, damping, tau_p, tau_f, tau_d
#gains: [1000.0, 10.0, 1.0, 0.7, 0.007]
#####impedance#####

UDP_period_ms: 4         # 2.0 .. 4.44 ms (225 .. 500 Hz, the server's safety band)

# Checked against configs/urdf/marm.urdf (joint limits: j1 +-2.9, j2 +-2.0, j3 +-2.6,
# j4 +-3.0, j5 +-2.0, j6 +-3.0 rad). The paper's homing pose fits as it is.
homing_position: {11: -0.75, 12: -1.0, 13: -1.0, 14: -0.75, 15: 1.0, 16: -0.75,
                  21: -0.75, 22: -1.0, 23: -1.0, 24: -0.75, 25: 1.0, 26: -0.75,
                  31: -0.75, 32: -1.0, 33: -1.0, 34: -0.75, 35: 1.0, 36: -0.75}
homing_time_sec: 3

# Adapted from the paper (12: -1.9, 13: -2.3): those are inside our limits, but only
# 0.1 rad from the shoulder's -2.0 stop; -1.6 / -2.0 keep >= 0.4 rad of margin.
trajectory: {11: 0.0, 12: -1.6, 13: -2.0, 14: 0.0, 15: -0.4, 16: 0.0,
             21: 0.0, 22: -1.6, 23: -2.0, 24: 0.0, 25: -0.4, 26: 0.0,
             31: 0.0, 32: -1.6, 33: -2.0, 34: 0.0, 35: -0.4, 36: 0.0}
trajectory_time_sec: 3   # each way: homing -> trajectory and trajectory -> homing
repeat_trj: 3            # homing -> trajectory -> homing round trips

slave_id_led: [16, 26, 35]

# Replaces the paper's XBotInterface / ModelInterface sections (no SRDF, no joint map:
# the URDF's joint arm{a}_joint{j} is drive 10*a + j).
model:
  urdf_path: ${PWD}/urdf/marm.urdf
  # optional: send the gravity torque of the reference pose as torque feed-forward
  # (computed from the URDF); without it the default gains let the extended shoulder
  # sag ~5 mrad (92 Nm / 20 000 Nm/rad).
  gravity_feedforward: true
