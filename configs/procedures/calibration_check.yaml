# Calibration check: read the identity, the calibration and the joint limits of the
# drives by SDO and compare them with what they must be; no motion. Run it:
#   marmctl procedure run calibration_check --junit calibration.xml
# Object names are those of the EDS (docs/object-dictionary.md).
name: calibration_check
description: identity, calibration and limits of the drives by SDO (no motion)
period_ms: 4

steps:
  - connect
  - discover: {expect: robot}
  - name: vendor of drive 11 is MARM
    sdo_read: {node: 11, object: "0x1018:1", expect: 0x4D41524D}
  - name: product code of drive 11 (joint drive)
    sdo_read: {node: 11, object: "0x1018:2", expect: 0x00010402}
  - name: serial number of drive 12
    sdo_read: {node: 12, object: "0x1018:4", expect: {min: 1}}
  - name: FT6 of arm 1 is an FT6
    sdo_read: {node: 17, object: "0x1018:2", expect: 0x00020006}
  - name: encoder offset of joint 11 within +-0.05 rad
    sdo_read: {node: 11, object: calibration.encoder_offset_rad,
               expect: {equals: 0.0, tolerance: 0.05}}
  - name: torque sensor gain of joint 12 near 1
    sdo_read: {node: 12, object: calibration.torque_sensor_gain,
               expect: {min: 0.9, max: 1.1}}
  - name: encoder counts per revolution of joint 13
    sdo_read: {node: 13, object: calibration.encoder_counts_per_rev,
               expect: {one_of: [524288, 1048576]}}
  - name: temperature error limit of joint 14
    sdo_read: {node: 14, object: joint_limits.temperature_error_degC,
               expect: {equals: 85.0, tolerance: 0.5}}
  - name: shoulder 12 position limits
    sdo_read: {node: 12, object: joint_limits.position_max_rad, expect: {min: 1.5, max: 2.5}}
  - name: heartbeat of drive 16 is 100 ms
    sdo_read: {node: 16, object: "0x1017", expect: 100}
  - name: scratch write and read back
    sdo_write: {node: 15, values: {user_data.uint16_value: 1234}}
  - sdo_read: {node: 15, object: user_data.uint16_value, expect: 1234}
