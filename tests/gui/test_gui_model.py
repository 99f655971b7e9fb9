"""The GUI model's pure parts: SDO values checked against the server's dictionary entry,
and the telemetry history the plots draw."""

from __future__ import annotations

import time
from types import SimpleNamespace
from typing import Any

import pytest

from marmctl.errors import SdoValidationError
from marmctl.gui.model import TelemetryHistory, gain_labels, parse_sdo_value
from marmctl.protocol.messages import (
    MOTOR_STATUS_DTYPE,
    ControlMode,
    SdoObjectInfo,
    make_records,
)


def info(name: str, data_type: str, access: str = "rw", low: Any = None,
         high: Any = None, index: int = 0x2011, sub: int = 2) -> SdoObjectInfo:
    return SdoObjectInfo(index, sub, name, data_type, access, low, high, None, False, False)


def test_values_are_converted_and_checked_like_sdo_write() -> None:
    gain = info("calibration.torque_sensor_gain", "REAL32", low=0.5, high=2.0)
    assert parse_sdo_value(gain, "1.05") == pytest.approx(1.05, abs=1e-6)
    with pytest.raises(SdoValidationError, match=r"must be within 0\.5\.\.2\.0"):
        parse_sdo_value(gain, "3")
    with pytest.raises(SdoValidationError, match="read-only"):
        parse_sdo_value(info("Statusword", "UNSIGNED16", "ro", index=0x6041, sub=0), "1")
    u8 = info("user_data.uint8_value", "UNSIGNED8")
    assert parse_sdo_value(u8, "0x10") == 16
    with pytest.raises(SdoValidationError):
        parse_sdo_value(u8, "256")
    with pytest.raises(SdoValidationError):
        parse_sdo_value(u8, "ten")
    assert parse_sdo_value(info("flag", "BOOLEAN"), "on") is True


def test_gain_names_follow_the_mode() -> None:
    assert gain_labels(ControlMode.POSITION)[:3] == ("Kp", "Ki", "Kd")
    assert gain_labels(ControlMode.IMPEDANCE) == ("stiffness", "damping", "tau_p", "tau_f",
                                                 "tau_d")


class FakeClient:
    def __init__(self) -> None:
        self.handlers: list[Any] = []

    def register_handler(self, key: Any, cb: Any) -> None:
        self.handlers.append(cb)

    def unregister_handler(self, key: Any, cb: Any) -> bool:
        self.handlers.remove(cb)
        return True


def test_history_samples_at_its_interval_and_returns_columns() -> None:
    client = FakeClient()
    history = TelemetryHistory(client, interval_s=0.0, length=3)  # type: ignore[arg-type]
    (handler,) = client.handlers
    for k in range(5):
        rec = make_records(MOTOR_STATUS_DTYPE, 2, motor_id=[11, 16],
                           link_position_rad=[k, 10 + k], torque_Nm=[0.5 * k, -k])
        handler(SimpleNamespace(body=SimpleNamespace(records=rec)))
        time.sleep(0.001)
    assert history.series(16, "link_position_rad") == [12.0, 13.0, 14.0]  # the last 3
    got = history.series_many([11, 16, 99], ["torque_Nm"])
    assert got[(11, "torque_Nm")] == [1.0, 1.5, 2.0]
    assert got[(16, "torque_Nm")] == [-2.0, -3.0, -4.0]
    assert got[(99, "torque_Nm")] == []
    history.close()
    assert client.handlers == []
