"""The MARM server: UDP + msgpack protocol, the CANopen master's cyclic loop, safety.

* :class:`~marmctl.server.core.MarmServer` — the server (``marmctl server``): the link
  half (:mod:`~marmctl.server.link`) and the realtime half
  (:mod:`~marmctl.server.realtime`), in two processes;
* :class:`~marmctl.server.robot.RobotBridge` — the robot side of every command;
* :class:`~marmctl.server.telemetry.TelemetryEncoder` — process image -> telemetry;
* :mod:`~marmctl.server.safety` — the rolling-mean rate monitor and the comm-break
  watchdog of the paper's section 3, with its recovery ladder (hold, controlled stop,
  brakes: :class:`~marmctl.server.safety.CommBreakLadder`).

Behaviour and timings: ``docs/protocol.md``, section 14.
"""

from importlib import import_module
from typing import Any

#: the public names and their modules: imported on first use, so that a module of the
#: package (the log format ``marmctl --help`` needs) does not bring the whole server in
_WHERE = {
    "CommBreakLadder": "safety", "CommBreakPolicy": "safety", "CommBreakWatchdog": "safety",
    "JointLimits": "joint_limits", "MarmServer": "core", "ReferenceRateMonitor": "safety",
    "RobotBridge": "robot", "TelemetryEncoder": "telemetry",
    "bus_config_from_spec": "core", "server_version": "core",
}


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module 'marmctl.server' has no attribute {name!r}")
    value = getattr(import_module(f"marmctl.server.{_WHERE[name]}"), name)
    globals()[name] = value
    return value


__all__ = [
    "CommBreakLadder",
    "CommBreakPolicy",
    "CommBreakWatchdog",
    "JointLimits",
    "MarmServer",
    "ReferenceRateMonitor",
    "RobotBridge",
    "TelemetryEncoder",
    "bus_config_from_spec",
    "server_version",
]
