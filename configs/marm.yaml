# MARM topology: the nodes on the fieldbus, their device descriptions and the robot model.
# Paths are relative to this file. Read by the server (marmctl) and by the emulated robot
# (slave_emulators); the bus and the EDS files are the only contract between them.
robot:
  name: MARM
  urdf: urdf/marm.urdf

bus:
  # python-can parameters of the fieldbus. `virtual` = in-process lockstep simulator;
  # `marmsim` + channel HOST:PORT = the realtime simulator of `marmctl sim`;
  # socketcan/pcan/... = real drives.
  interface: virtual
  channel: marm
  # CAN FD; set to false for classical CAN only (8-byte PDOs, 4 per drive each way)
  fd: true
  bitrate: 1000000        # nominal bit/s; `marmctl status` compares the bus load with it
  data_bitrate: 5000000   # CAN FD data phase (bit rate switch)
  sync_cob_id: 0x80
  heartbeat_period_ms: 100

nodes:
  # arm 1
  - {id: 11, class: drive, name: arm1_joint1, eds: ../eds/marm_drive.eds}
  - {id: 12, class: drive, name: arm1_joint2, eds: ../eds/marm_drive.eds}
  - {id: 13, class: drive, name: arm1_joint3, eds: ../eds/marm_drive.eds}
  - {id: 14, class: drive, name: arm1_joint4, eds: ../eds/marm_drive.eds}
  - {id: 15, class: drive, name: arm1_joint5, eds: ../eds/marm_drive.eds}
  - {id: 16, class: drive, name: arm1_joint6, eds: ../eds/marm_drive.eds}
  - {id: 17, class: ft6, name: arm1_wrist_ft, eds: ../eds/marm_ft6.eds}
  # arm 2
  - {id: 21, class: drive, name: arm2_joint1, eds: ../eds/marm_drive.eds}
  - {id: 22, class: drive, name: arm2_joint2, eds: ../eds/marm_drive.eds}
  - {id: 23, class: drive, name: arm2_joint3, eds: ../eds/marm_drive.eds}
  - {id: 24, class: drive, name: arm2_joint4, eds: ../eds/marm_drive.eds}
  - {id: 25, class: drive, name: arm2_joint5, eds: ../eds/marm_drive.eds}
  - {id: 26, class: drive, name: arm2_joint6, eds: ../eds/marm_drive.eds}
  - {id: 27, class: ft6, name: arm2_wrist_ft, eds: ../eds/marm_ft6.eds}
  # arm 3
  - {id: 31, class: drive, name: arm3_joint1, eds: ../eds/marm_drive.eds}
  - {id: 32, class: drive, name: arm3_joint2, eds: ../eds/marm_drive.eds}
  - {id: 33, class: drive, name: arm3_joint3, eds: ../eds/marm_drive.eds}
  - {id: 34, class: drive, name: arm3_joint4, eds: ../eds/marm_drive.eds}
  - {id: 35, class: drive, name: arm3_joint5, eds: ../eds/marm_drive.eds}
  - {id: 36, class: drive, name: arm3_joint6, eds: ../eds/marm_drive.eds}
  - {id: 37, class: ft6, name: arm3_wrist_ft, eds: ../eds/marm_ft6.eds}
  # base
  - {id: 40, class: imu, name: base_imu, eds: ../eds/marm_imu.eds}
  - {id: 41, class: power_board, name: power_board, eds: ../eds/marm_power_board.eds}

# Actuator parameters the URDF cannot hold, per joint index within an arm (1..6).
# armature_kgm2: rotor inertia reflected through the gearbox (needed for a stable
# simulation, see ARCHITECTURE.md); friction: viscous + Coulomb at the link.
actuators:
  1: {armature_kgm2: 0.30, viscous_Nms_per_rad: 2.0, coulomb_Nm: 1.5, brake_holding_Nm: 150.0, torque_constant_Nm_per_A: 8.0, gear_ratio_motor_rad_per_link_rad: 100}
  2: {armature_kgm2: 0.30, viscous_Nms_per_rad: 2.0, coulomb_Nm: 1.5, brake_holding_Nm: 150.0, torque_constant_Nm_per_A: 8.0, gear_ratio_motor_rad_per_link_rad: 100}
  3: {armature_kgm2: 0.15, viscous_Nms_per_rad: 1.0, coulomb_Nm: 0.8, brake_holding_Nm: 80.0, torque_constant_Nm_per_A: 5.0, gear_ratio_motor_rad_per_link_rad: 100}
  4: {armature_kgm2: 0.08, viscous_Nms_per_rad: 0.5, coulomb_Nm: 0.4, brake_holding_Nm: 40.0, torque_constant_Nm_per_A: 3.0, gear_ratio_motor_rad_per_link_rad: 100}
  5: {armature_kgm2: 0.05, viscous_Nms_per_rad: 0.3, coulomb_Nm: 0.3, brake_holding_Nm: 25.0, torque_constant_Nm_per_A: 2.0, gear_ratio_motor_rad_per_link_rad: 100}
  6: {armature_kgm2: 0.05, viscous_Nms_per_rad: 0.3, coulomb_Nm: 0.3, brake_holding_Nm: 25.0, torque_constant_Nm_per_A: 2.0, gear_ratio_motor_rad_per_link_rad: 100}

simulation:
  substeps_per_cycle: 4        # internal control/physics rate = SYNC rate × substeps
  brake_release_time_ms: 60    # time from release command to "released"
  brake_engage_time_ms: 40
  ambient_temperature_degC: 25.0

# Server safety settings (docs/safety.md). Optional, as is every key; the defaults are the
# paper's behaviour. `marmctl server` options override them.
safety:
  rolling_window: 100               # samples of the reference-rate rolling mean
  comm_break_threshold_ms: 10       # comm break: no reference for the period + this
  comm_break_hold_periods: 0        # then hold the last reference N periods (0: no hold)
  comm_break_controlled_stop_ms: 0  # then come to rest at the measured position (0: none)
  first_ref_max_jump_rad: 0.1       # first reference after START_MOTORS vs measured (0: off)
  client_silence_after_trip_ms: 3000  # a silent controller after a safety stop: dropped
  scope: robot                      # robot | arm: a node lost / EMCY / drive fault stops
                                    # every arm, or only the node's arm (docs/safety.md)
