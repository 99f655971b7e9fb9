"""Robot configuration: ``configs/marm.yaml`` -> frozen, validated dataclasses.

:func:`load_robot_config` reads the topology file (robot model, fieldbus, nodes with
their EDS files, actuator parameters, simulation settings) and returns a
:class:`RobotConfig`. Relative paths in the file are resolved against the file's own
directory. Field names carry their unit (``heartbeat_period_ms``, ``armature_kgm2``).

Every problem raises :class:`~marmctl.errors.ConfigError` with a message that names
the file, the line and the key, e.g.::

    configs/marm.yaml:24: nodes[6].id: duplicate node id 16 (first at line 23)

The file's layout is a set of pydantic models in :mod:`marmctl.config_schema` (imported
only when a file is read); :mod:`marmctl.yaml_models` keeps the line of every YAML node
and maps a validation error back to it. Duplicate keys inside one mapping are an error
too (plain YAML loading keeps the last one silently).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

__all__ = [
    "DEFAULT_CONFIG_PATH",
    "ENV_CONFIG",
    "ActuatorConfig",
    "BusConfig",
    "DeviceClass",
    "NodeConfig",
    "RobotConfig",
    "SafetyConfig",
    "SafetyScope",
    "SimulationConfig",
    "load_robot_config",
]

#: The packaged default topology.
DEFAULT_CONFIG_PATH = Path(__file__).resolve().parent.parent / "configs" / "marm.yaml"
#: Environment variable naming the topology file when no path is given.
ENV_CONFIG = "MARM_CONFIG"

MIN_NODE_ID = 1
MAX_NODE_ID = 127
JOINTS_PER_ARM = 6


class DeviceClass(Enum):
    """The class of a fieldbus node; each MARM class has one EDS in ``eds/``. ``generic``
    is any other CANopen device, with its own EDS: SDO, NMT and heartbeat, no PDOs in
    the cyclic image, never part of the drive bridge."""

    DRIVE = "drive"
    FT6 = "ft6"
    IMU = "imu"
    POWER_BOARD = "power_board"
    GENERIC = "generic"


@dataclass(frozen=True)
class BusConfig:
    """The fieldbus: python-can interface and channel, CAN FD, SYNC and heartbeat."""

    interface: str
    channel: str
    fd: bool
    sync_cob_id: int
    heartbeat_period_ms: int
    #: nominal (arbitration) bit rate, bit/s: what the bus-load estimate compares with
    bitrate: int = 1_000_000
    #: CAN FD data-phase bit rate, bit/s (bit rate switch)
    data_bitrate: int = 5_000_000


@dataclass(frozen=True)
class NodeConfig:
    """One CANopen node on the fieldbus."""

    node_id: int
    device_class: DeviceClass
    name: str
    eds_path: Path
    #: discovery compares 0x1000 and 0x1018:1..2 with the EDS (``check_identity: false``
    #: in the topology skips it: a generic device whose EDS is not its own exact one)
    check_identity: bool = True

    @property
    def arm(self) -> int:
        """The tens digit of the node id: the arm (1..3) of a joint or wrist sensor."""
        return self.node_id // 10


@dataclass(frozen=True)
class ActuatorConfig:
    """Actuator parameters the URDF cannot hold, for one joint index within an arm."""

    joint_index: int
    armature_kgm2: float
    viscous_Nms_per_rad: float
    coulomb_Nm: float
    brake_holding_Nm: float
    torque_constant_Nm_per_A: float
    gear_ratio_motor_rad_per_link_rad: float


@dataclass(frozen=True)
class SimulationConfig:
    """Settings of the emulated robot."""

    substeps_per_cycle: int
    brake_release_time_ms: float
    brake_engage_time_ms: float
    ambient_temperature_degC: float


class SafetyScope(Enum):
    """What a node lost, an EMCY or a drive fault stops (``safety.scope``)."""

    ROBOT = "robot"  #: every arm (the paper's behaviour)
    ARM = "arm"  #: the arm the node belongs to; the other arms keep their controller


@dataclass(frozen=True)
class SafetyConfig:
    """The server's safety settings: the ``safety`` section (optional, as is every key in
    it; the defaults are the paper's behaviour). ``marmctl server`` options override
    them. See ``docs/safety.md`` for what each one does.
    """

    #: samples of the reference-rate rolling mean (paper: 100)
    rolling_window: int = 100
    #: a comm break is a silence longer than the period plus this (paper: 10 ms)
    comm_break_threshold_ms: float = 10.0
    #: after the detection, hold the last reference this many periods; references
    #: resuming within the hold absorb the gap (0: no hold, the paper)
    comm_break_hold_periods: int = 0
    #: then bring the drives to rest at their measured position over this long before
    #: the brakes (0: no controlled stop, the paper)
    comm_break_controlled_stop_ms: float = 0.0
    #: after START_MOTORS, a motor's first position reference may be at most this far
    #: from its measured position (position and impedance modes; 0: no check)
    first_ref_max_jump_rad: float = 0.1
    #: a controller whose motors a safety stop stopped, and that has sent nothing since,
    #: loses its session after this much silence (instead of the idle 30 s), so that a
    #: killed client does not lock the robot out
    client_silence_after_trip_ms: float = 3000.0
    #: the flight recorder keeps this many seconds of references, telemetry and bus
    #: frames and writes them to an MCAP file on every safety trip (0: off)
    flight_recorder_s: float = 10.0
    #: where the flight recorder writes (relative: to this file; "": the server's state
    #: directory, ``$XDG_STATE_HOME/marmctl/flight-recorder``)
    flight_recorder_dir: str = ""
    #: what a node lost, an EMCY or a drive fault stops: the whole robot, or only the arm
    #: of the node (the base nodes, rate and comm-break trips always stop the robot)
    scope: SafetyScope = SafetyScope.ROBOT


@dataclass(frozen=True)
class RobotConfig:
    """The whole robot topology, as read from the YAML file.

    ``actuators`` maps the joint index within an arm (1..6) to its parameters; it is a
    read-only mapping.
    """

    name: str
    urdf_path: Path
    bus: BusConfig
    nodes: tuple[NodeConfig, ...]
    actuators: Mapping[int, ActuatorConfig]
    simulation: SimulationConfig
    source_path: Path
    safety: SafetyConfig = SafetyConfig()

    @property
    def drive_ids(self) -> tuple[int, ...]:
        """Node ids of the joint drives, in file order."""
        return tuple(n.node_id for n in self.nodes if n.device_class is DeviceClass.DRIVE)

    def nodes_of(self, device_class: DeviceClass) -> tuple[NodeConfig, ...]:
        """The nodes of one device class, in file order."""
        return tuple(n for n in self.nodes if n.device_class is device_class)

    def node(self, node_id: int) -> NodeConfig:
        """The node with this id.

        :raises KeyError: no node has this id.
        """
        for n in self.nodes:
            if n.node_id == node_id:
                return n
        raise KeyError(f"no node with id {node_id} in {self.source_path}")

    @staticmethod
    def arm_of(node_id: int) -> int:
        """The arm of a node: the tens digit of its id (11..17 -> 1, 40 -> 4 = base)."""
        return node_id // 10

    def arm_stopped_by(self, node_id: int) -> int:
        """The arm a fault of this node stops under ``safety.scope: arm``: the arm of its
        drives for a drive or that arm's wrist sensor; 0 (the whole robot) for a node of
        the base (IMU, power board) or of no arm with drives."""
        arm = self.arm_of(node_id)
        return arm if any(self.arm_of(d) == arm for d in self.drive_ids) else 0

    def arm_drive_ids(self, arm: int) -> tuple[int, ...]:
        """The drives of an arm, in configuration order."""
        return tuple(d for d in self.drive_ids if self.arm_of(d) == arm)

    def actuator_of(self, node_id: int) -> ActuatorConfig:
        """The actuator parameters of a drive: its joint index is the units digit.

        :raises KeyError: the node is not a drive.
        """
        if self.node(node_id).device_class is not DeviceClass.DRIVE:
            raise KeyError(f"node {node_id} is not a drive")
        return self.actuators[node_id % 10]


def load_robot_config(path: Path | str | None = None) -> RobotConfig:
    """Load and validate a robot topology file.

    :param path: the YAML file; ``None`` reads ``$MARM_CONFIG`` if set, else the
        packaged ``configs/marm.yaml``.
    :raises ConfigError: the file cannot be read or parsed, a key is unknown or
        missing, a value has the wrong type or range, a node id is duplicated or
        outside 1..127, a device class is unknown, or an EDS file does not exist.
    """
    if path is None:
        path = os.environ.get(ENV_CONFIG) or DEFAULT_CONFIG_PATH
    from marmctl.config_schema import read_robot_config  # pydantic: only when a file is read

    return read_robot_config(Path(path))
