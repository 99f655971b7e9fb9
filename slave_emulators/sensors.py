"""Emulated FT6 wrist sensors, base IMU and power board: objects filled from the physics.

Each sensor reads the shared :class:`RobotPhysics` after every physics step
(:meth:`measure`) and counts SYNCs (:meth:`on_sync`); its TPDO (mapping from the EDS)
is then sampled by the PDO engine like any other.

* FT6 (node 10*arm + 7): the wrist wrench of its arm, first-order low-pass filtered with
  the cut-off 0x2105, minus the bias 0x2102, in 0x2100:1..6. Writing 1 to the tare
  command 0x2103 makes the current (filtered) raw reading the bias; the command reads 0
  again afterwards. 0x2104 counts SYNCs (wraps at 16 bits). 0x2101 bit 0 flags a reading
  outside the measuring range.
* IMU: angular rate minus the gyro bias 0x2204, specific force, orientation, temperature.
* Power board: 0x2300:1..6 from the battery model; 0x2301 bits 0 undervoltage
  (battery below 0x2302:1), 1 overcurrent (load above 0x2302:2), 2 overtemperature (any
  temperature above :data:`OVERTEMPERATURE_DEGC`).
"""

from __future__ import annotations

import math
from typing import Any

from .od_store import Key, Value, WriteSource
from .physics import RobotPhysics
from .slave import Slave

#: Measuring range of the FT6 (saturation flag beyond it).
FORCE_RANGE_N = 1500.0
TORQUE_RANGE_NM = 120.0
#: Power-board overtemperature threshold.
OVERTEMPERATURE_DEGC = 80.0

WRENCH = tuple((0x2100, s) for s in range(1, 7))
FT_STATUS = (0x2101, 0)
BIAS = tuple((0x2102, s) for s in range(1, 7))
TARE = (0x2103, 0)
SAMPLE_COUNTER = (0x2104, 0)
CUTOFF = (0x2105, 0)


class Ft6Slave(Slave):
    """Six-axis force-torque sensor at the wrist of arm ``node_id // 10``."""

    device_class = "ft6"

    def __init__(self, spec: Any, *, physics: RobotPhysics, **kwargs: Any) -> None:
        super().__init__(spec, **kwargs)
        self.physics = physics
        self.arm = spec.node_id // 10
        self._filtered: list[float] | None = None
        self._last_time_s: float | None = None
        self._alpha_for: tuple[float, float, float] = (math.nan, math.nan, 0.0)
        self.add_hook(TARE, self._on_tare)

    def application_reset(self) -> None:
        """Restart the filter and the sample counter."""
        self._filtered = None
        self._last_time_s = None
        self.measure()

    def _on_tare(self, key: Key, value: Value, source: WriteSource) -> None:
        if int(value) == 1:
            raw = self._filtered or [0.0] * 6  # the last measurement (no physics call)
            for bias_key, reading in zip(BIAS, raw, strict=True):
                self.store.set(bias_key, self.store.normalise(bias_key, reading))
            self._publish()
        self.store.set(TARE, 0)

    def measure(self) -> None:
        """Filter the wrist wrench into 0x2100 (bias removed)."""
        raw = self.physics.wrist_wrench(self.arm)
        now = self.physics.time_s
        filtered = self._filtered
        if filtered is None or self._last_time_s is None:
            filtered = list(raw)
        else:
            dt = max(0.0, now - self._last_time_s)
            cutoff = float(self.store.values[CUTOFF])
            last_cutoff, last_dt, alpha = self._alpha_for  # the same every cycle
            if cutoff != last_cutoff or dt != last_dt:
                alpha = 1.0 - math.exp(-2.0 * math.pi * cutoff * dt)
                self._alpha_for = (cutoff, dt, alpha)
            filtered = [f + (r - f) * alpha for f, r in zip(filtered, raw, strict=True)]
        self._filtered = filtered
        self._last_time_s = now
        self._publish()

    def _publish(self) -> None:
        values = self.store.values
        filtered = self._filtered or [0.0] * 6
        for key, bias_key, reading in zip(WRENCH, BIAS, filtered, strict=True):
            values[key] = reading - float(values[bias_key])
        fx, fy, fz, tx, ty, tz = filtered  # (spelt out: ~3x faster than any() on slices)
        saturated = (abs(fx) > FORCE_RANGE_N or abs(fy) > FORCE_RANGE_N
                     or abs(fz) > FORCE_RANGE_N or abs(tx) > TORQUE_RANGE_NM
                     or abs(ty) > TORQUE_RANGE_NM or abs(tz) > TORQUE_RANGE_NM)
        values[FT_STATUS] = 1 if saturated else 0

    def on_sync(self) -> None:
        """Count the sample."""
        values = self.store.values
        values[SAMPLE_COUNTER] = (int(values[SAMPLE_COUNTER]) + 1) & 0xFFFF


RATE = tuple((0x2200, s) for s in range(1, 4))
ACCELERATION = tuple((0x2201, s) for s in range(1, 4))
ORIENTATION = tuple((0x2202, s) for s in range(1, 5))
IMU_TEMPERATURE = (0x2203, 0)
GYRO_BIAS = tuple((0x2204, s) for s in range(1, 4))


class ImuSlave(Slave):
    """The base IMU."""

    device_class = "imu"

    def __init__(self, spec: Any, *, physics: RobotPhysics, **kwargs: Any) -> None:
        super().__init__(spec, **kwargs)
        self.physics = physics

    def application_reset(self) -> None:
        """Take a first reading."""
        self.measure()

    def measure(self) -> None:
        """Copy the IMU reading into 0x2200..0x2203 (gyro bias removed)."""
        state = self.physics.imu()
        values = self.store.values
        for key, bias_key, rate in zip(RATE, GYRO_BIAS, state.angular_rate_rad_s, strict=True):
            values[key] = rate - float(values[bias_key])
        for key, value in zip(ACCELERATION, state.acceleration_m_s2, strict=True):
            values[key] = value
        for key, value in zip(ORIENTATION, state.orientation_wxyz, strict=True):
            values[key] = value
        values[IMU_TEMPERATURE] = state.temperature_degC


POWER = tuple((0x2300, s) for s in range(1, 7))
POWER_STATUS = (0x2301, 0)
UNDERVOLTAGE, OVERCURRENT = (0x2302, 1), (0x2302, 2)


class PowerBoardSlave(Slave):
    """The power board (battery, load, temperatures)."""

    device_class = "power_board"

    def __init__(self, spec: Any, *, physics: RobotPhysics, **kwargs: Any) -> None:
        super().__init__(spec, **kwargs)
        self.physics = physics

    def application_reset(self) -> None:
        """Take a first reading."""
        self.measure()

    def measure(self) -> None:
        """Copy the power reading into 0x2300 and derive the status bits 0x2301."""
        state = self.physics.power()
        readings = (
            state.battery_voltage_V,
            state.load_voltage_V,
            state.load_current_A,
            state.pcb_temperature_degC,
            state.heatsink_temperature_degC,
            state.battery_temperature_degC,
        )
        values = self.store.values
        for key, value in zip(POWER, readings, strict=True):
            values[key] = value
        status = 0
        if state.battery_voltage_V < float(values[UNDERVOLTAGE]):
            status |= 0x1
        if state.load_current_A > float(values[OVERCURRENT]):
            status |= 0x2
        if max(readings[3:]) > OVERTEMPERATURE_DEGC:
            status |= 0x4
        values[POWER_STATUS] = status
