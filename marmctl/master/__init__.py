"""CANopen master of the MARM fieldbus: discovery, NMT, heartbeat, EMCY, SDO by name or
index (checked against the EDS), compiled PDO codecs and the cyclic SYNC/PDO exchange.

It works on any python-can bus the configuration names (``virtual``, ``marmsim``,
``socketcan``, ``pcan``...) and knows nothing about what answers on it::

    from marmctl.config import load_robot_config
    from marmctl.master import Master, open_bus

    config = load_robot_config()
    with Master(config, open_bus(config.bus)) as master:
        report = master.discover()
        print(report.text())
        master.sdo_write(11, "calibration.torque_sensor_gain", 1.2)
        cyclic = master.setup_cyclic(period_s=0.002)
        master.start_operational()
        cyclic.start()
"""

from marmctl.master.cia402 import (
    Cia402Walk,
    Controlword,
    DriveState,
    controlword_towards,
    drive_state,
)
from marmctl.master.cyclic import (
    CycleHook,
    CycleStats,
    CyclicExchange,
    OutputImage,
    ProcessImage,
    period_jitter_us,
    try_realtime_scheduling,
)
from marmctl.master.discovery import (
    DiscoveryReport,
    FoundNode,
    MismatchedNode,
    MissingNode,
    NodeIdentity,
    UnexpectedNode,
)
from marmctl.master.emcy import EmcyEvent
from marmctl.master.heartbeat import (
    BootUp,
    HeartbeatEvent,
    Liveness,
    NmtState,
    NodeLost,
    NodeRecovered,
    NodeStateChanged,
)
from marmctl.master.master import Master
from marmctl.master.network import MasterNetwork, open_bus
from marmctl.master.nmt import NmtCommand, NmtController
from marmctl.master.pdo import PdoCodec, PdoDirection, compile_default_pdo, fd_length
from marmctl.master.sdo import ObjectInfo, SdoService
from marmctl.od.dictionary import EdsDictionary, ObjectAddress, ObjectEntry, load_eds
from marmctl.od.tables import DataType, abort_text, emcy_text

__all__ = [
    "BootUp",
    "Cia402Walk",
    "Controlword",
    "CycleHook",
    "CycleStats",
    "CyclicExchange",
    "DataType",
    "DiscoveryReport",
    "DriveState",
    "EdsDictionary",
    "EmcyEvent",
    "FoundNode",
    "HeartbeatEvent",
    "Liveness",
    "Master",
    "MasterNetwork",
    "MismatchedNode",
    "MissingNode",
    "NmtCommand",
    "NmtController",
    "NmtState",
    "NodeIdentity",
    "NodeLost",
    "NodeRecovered",
    "NodeStateChanged",
    "ObjectAddress",
    "ObjectEntry",
    "ObjectInfo",
    "OutputImage",
    "PdoCodec",
    "PdoDirection",
    "ProcessImage",
    "SdoService",
    "UnexpectedNode",
    "abort_text",
    "compile_default_pdo",
    "controlword_towards",
    "drive_state",
    "emcy_text",
    "fd_length",
    "load_eds",
    "open_bus",
    "period_jitter_us",
    "try_realtime_scheduling",
]
