"""Telemetry of one cycle: the process image of the TPDOs -> the four stream messages.

Theory of operation
-------------------
:class:`TelemetryEncoder` is built once from the compiled TPDO codecs of the cyclic
exchange and the robot configuration. For each device class it precomputes a *plan*:
which TPDO entry (by EDS name, so a custom PDO mapping works too) feeds which field of
the wire record (:data:`~marmctl.protocol.messages.MOTOR_STATUS_DTYPE` and friends); an
entry a mapping lacks leaves the field zero. Every cycle :meth:`TelemetryEncoder.build`
stacks the decoded TPDO tuples of a class into one float64 array (one ``np.array`` call)
and copies the columns into a preallocated record array: no per-field dicts, no Python
loop over the fields of a motor. The record arrays are reused from cycle to cycle, which
is safe because the session encodes a stream message at once
(:meth:`~marmctl.protocol.session.ServerSession.stream`).

The CiA 402 state of a motor is derived from its statusword with one table lookup.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from marmctl.config import DeviceClass, RobotConfig
from marmctl.master.cyclic import ProcessImage
from marmctl.master.pdo import PdoCodec
from marmctl.od.tables import CIA402_STATUSWORD_MASKS
from marmctl.protocol.messages import (
    FT6_DTYPE,
    IMU_DTYPE,
    MOTOR_STATUS_DTYPE,
    POWER_DTYPE,
    Cia402State,
    Ft6Status,
    ImuStatus,
    MotorStatus,
    PowerStatus,
)

__all__ = ["CIA402_STATE_OF_STATUSWORD", "TelemetryEncoder"]


def _state_table() -> npt.NDArray[np.uint8]:
    words = np.arange(65536)
    table = np.full(65536, int(Cia402State.UNKNOWN), dtype=np.uint8)
    # later masks win: apply in reverse priority so that the first matching mask of
    # Cia402State.from_statusword is what remains
    for mask, value, state in reversed(CIA402_STATUSWORD_MASKS):
        table[(words & mask) == value] = int(state)
    return table


#: statusword -> :class:`Cia402State` value (65536 entries).
CIA402_STATE_OF_STATUSWORD = _state_table()

# wire record field -> TPDO entry name (EDS name of the default mapping)
_MOTOR_FIELDS: Mapping[str, str] = {
    "statusword": "Statusword",
    "fault_bits": "fault_bits",
    "control_mode": "control_mode_actual",
    "brake_status": "brake_status",
    "error_register": "Error register",
    "link_position_rad": "measurements.link_position_rad",
    "motor_position_rad": "measurements.motor_position_rad",
    "link_velocity_rad_s": "measurements.link_velocity_rad_s",
    "motor_velocity_rad_s": "measurements.motor_velocity_rad_s",
    "torque_Nm": "measurements.torque_Nm",
    "current_A": "measurements.current_A",
    "motor_temperature_degC": "measurements.motor_temperature_degC",
    "board_temperature_degC": "measurements.board_temperature_degC",
    "position_ref_fb_rad": "reference_feedback.position_ref_rad",
    "velocity_ref_fb_rad_s": "reference_feedback.velocity_ref_rad_s",
    "torque_ref_fb_Nm": "reference_feedback.torque_ref_Nm",
}
_FT6_FIELDS: Mapping[str, Sequence[str]] = {
    "sample_counter": ("sample_counter",),
    "ft_status": ("ft_status",),
    "force_x_N": ("wrench.force_x_N",),
    "force_y_N": ("wrench.force_y_N",),
    "force_z_N": ("wrench.force_z_N",),
    "torque_x_Nm": ("wrench.torque_x_Nm",),
    "torque_y_Nm": ("wrench.torque_y_Nm",),
    "torque_z_Nm": ("wrench.torque_z_Nm",),
}
_IMU_FIELDS: Mapping[str, Sequence[str]] = {
    "angular_rate_rad_s": ("angular_rate.x_rad_s", "angular_rate.y_rad_s",
                           "angular_rate.z_rad_s"),
    "acceleration_m_s2": ("acceleration.x_m_s2", "acceleration.y_m_s2",
                          "acceleration.z_m_s2"),
    "orientation_wxyz": ("orientation.qw", "orientation.qx", "orientation.qy",
                         "orientation.qz"),
    "temperature_degC": ("imu_temperature_degC",),
}
_POWER_FIELDS: Mapping[str, Sequence[str]] = {
    "power_status": ("power_status",),
    "battery_voltage_V": ("power.battery_voltage_V",),
    "load_voltage_V": ("power.load_voltage_V",),
    "load_current_A": ("power.load_current_A",),
    "pcb_temperature_degC": ("power.pcb_temperature_degC",),
    "heatsink_temperature_degC": ("power.heatsink_temperature_degC",),
    "battery_temperature_degC": ("power.battery_temperature_degC",),
}


def _position(codec: PdoCodec, name: str) -> int | None:
    try:
        return codec.names.index(name)
    except ValueError:
        return None


def _columns(codec: PdoCodec, fields: Mapping[str, Sequence[str]]
             ) -> list[tuple[str, list[int]]]:
    """(record field, TPDO positions) for the fields whose entries the codec maps."""
    out = []
    for field, names in fields.items():
        found = [_position(codec, n) for n in names]
        cols = [c for c in found if c is not None]
        if len(cols) == len(found):
            out.append((field, cols))
    return out


class _ClassPlan:
    """The records of one device class: which TPDO columns fill which record fields."""

    def __init__(self, dtype: np.dtype[np.void], id_field: str, node_ids: Sequence[int],
                 slots: Sequence[int], codecs: Sequence[PdoCodec],
                 fields: Mapping[str, Sequence[str]]) -> None:
        self.slots = tuple(slots)
        self.records = np.zeros(len(node_ids), dtype=dtype)
        self.records[id_field] = node_ids
        self.per_node = [_columns(c, fields) for c in codecs]
        # the nodes of a class share one mapping unless a custom mapping says otherwise
        self.uniform = len({c.names for c in codecs}) <= 1
        self.columns = self.per_node[0] if self.per_node else []
        rec = self.records
        # the field views and column indexes, resolved once: a field lookup or a list
        # turned into an index every cycle cost as much as the copies
        self._scalars = [(rec[f], cols[0]) for f, cols in self.columns if len(cols) == 1]
        self._scalar_cols = np.array([c for _, c in self._scalars], dtype=np.intp)
        self._vectors = [(rec[f], np.array(cols, dtype=np.intp))
                         for f, cols in self.columns if len(cols) > 1]

    def fill(self, values: list[tuple[Any, ...]]) -> npt.NDArray[np.void]:
        rec = self.records
        if not self.slots:
            return rec
        if self.uniform and len(self.slots) == 1:  # one node (IMU, power board): no table
            row = values[self.slots[0]]
            for view, col in self._scalars:
                view[0] = row[col]
            for view, positions in self._vectors:
                view[0] = [row[c] for c in positions]
            return rec
        if self.uniform:
            table = np.array([values[s] for s in self.slots], dtype=np.float64)
            for (view, _), column in zip(self._scalars, table[:, self._scalar_cols].T,
                                         strict=True):
                view[...] = column
            for view, positions in self._vectors:
                view[...] = table[:, positions]
            return rec
        for i, (slot, columns) in enumerate(zip(self.slots, self.per_node, strict=True)):
            row = values[slot]
            for field, cols in columns:
                rec[field][i] = row[cols[0]] if len(cols) == 1 else [row[c] for c in cols]
        return rec


class TelemetryEncoder:
    """Builds MOTOR/FT6/IMU/POWER status bodies from a :class:`ProcessImage`.

    :param config: the robot configuration (which node is which device class).
    :param tpdo_codecs: node id -> compiled TPDO codec (the cyclic exchange's).
    :param node_ids: the nodes in the process image, in slot order.
    :param present: only these nodes are reported (default: every configured node with
        a TPDO); a node that is configured but not on the bus is left out.
    """

    def __init__(self, config: RobotConfig, tpdo_codecs: Mapping[int, PdoCodec],
                 node_ids: Sequence[int], present: Sequence[int] | None = None) -> None:
        slot = {n: i for i, n in enumerate(node_ids)}
        keep = set(present) if present is not None else set(tpdo_codecs)

        def plan(device_class: DeviceClass, dtype: np.dtype[np.void], id_field: str,
                 fields: Mapping[str, Sequence[str]]) -> _ClassPlan:
            ids = [n.node_id for n in config.nodes_of(device_class)
                   if n.node_id in slot and n.node_id in keep]
            return _ClassPlan(dtype, id_field, ids, [slot[n] for n in ids],
                              [tpdo_codecs[n] for n in ids], fields)

        motor_fields = {k: (v,) for k, v in _MOTOR_FIELDS.items()}
        self._motors = plan(DeviceClass.DRIVE, MOTOR_STATUS_DTYPE, "motor_id", motor_fields)
        self._ft6 = plan(DeviceClass.FT6, FT6_DTYPE, "node_id", _FT6_FIELDS)
        self._imu = plan(DeviceClass.IMU, IMU_DTYPE, "node_id", _IMU_FIELDS)
        self._power = plan(DeviceClass.POWER_BOARD, POWER_DTYPE, "node_id", _POWER_FIELDS)

    @property
    def motor_ids(self) -> tuple[int, ...]:
        """The motors reported, in record order."""
        return tuple(int(i) for i in self._motors.records["motor_id"])

    def build(self, image: ProcessImage, cycle: int) -> tuple[
            MotorStatus, Ft6Status, ImuStatus, PowerStatus]:
        """The four telemetry bodies of one cycle (their record arrays are reused by
        the next call: encode them before building again)."""
        values = image.values
        motors = self._motors.fill(values)
        motors["cia402_state"] = CIA402_STATE_OF_STATUSWORD[motors["statusword"]]
        return (MotorStatus(cycle, motors), Ft6Status(cycle, self._ft6.fill(values)),
                ImuStatus(cycle, self._imu.fill(values)),
                PowerStatus(cycle, self._power.fill(values)))
