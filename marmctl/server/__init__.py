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

from marmctl.server.core import MarmServer, bus_config_from_spec, server_version
from marmctl.server.robot import JointLimits, RobotBridge
from marmctl.server.safety import (
    CommBreakLadder,
    CommBreakPolicy,
    CommBreakWatchdog,
    ReferenceRateMonitor,
)
from marmctl.server.telemetry import TelemetryEncoder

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
