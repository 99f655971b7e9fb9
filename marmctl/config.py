"""Robot configuration: ``configs/marm.yaml`` -> frozen, validated dataclasses.

:func:`load_robot_config` reads the topology file (robot model, fieldbus, nodes with
their EDS files, actuator parameters, simulation settings) and returns a
:class:`RobotConfig`. Relative paths in the file are resolved against the file's own
directory. Field names carry their unit (``heartbeat_period_ms``, ``armature_kgm2``).

Every problem raises :class:`~marmctl.errors.ConfigError` with a message that names
the file, the line and the key, e.g.::

    configs/marm.yaml:24: nodes[6].id: duplicate node id 16 (first at line 23)

The YAML is composed into nodes (not loaded into plain dicts) so that every value keeps
its line; duplicate keys inside one mapping are an error too (plain YAML loading keeps
the last one silently).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from types import MappingProxyType

import yaml

from marmctl.errors import ConfigError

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
    "YamlReader",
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
    """Settings of the emulated bench."""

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


#: The keys of the ``safety`` section and their ranges (inclusive).
SAFETY_RANGES: Mapping[str, tuple[float, float]] = MappingProxyType({
    "rolling_window": (2, 100_000),
    "comm_break_threshold_ms": (0.1, 10_000.0),
    "comm_break_hold_periods": (0, 100_000),
    "comm_break_controlled_stop_ms": (0.0, 10_000.0),
    "first_ref_max_jump_rad": (0.0, 10.0),
    "client_silence_after_trip_ms": (100.0, 600_000.0),
    "flight_recorder_s": (0.0, 600.0),
})
#: the keys of the ``safety`` section that are not numbers
SAFETY_PATHS = ("flight_recorder_dir",)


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
    return _Reader(Path(path)).read()


# --------------------------------------------------------------------------- reader

_Node = yaml.Node


class _Reader:
    """Walks the composed YAML node tree, converting and checking as it goes."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.base = path.resolve().parent
        self._constructor = yaml.SafeLoader("")

    # -- errors
    def error(self, node: _Node | None, where: str, text: str) -> ConfigError:
        line = f":{node.start_mark.line + 1}" if node is not None else ""
        prefix = f"{where}: " if where else ""
        return ConfigError(f"{self.path}{line}: {prefix}{text}")

    @staticmethod
    def line(node: _Node) -> int:
        return int(node.start_mark.line) + 1

    # -- generic shapes
    def mapping(self, node: _Node, where: str) -> list[tuple[object, _Node, _Node]]:
        """(key, key node, value node) of a mapping, refusing duplicate keys."""
        if not isinstance(node, yaml.MappingNode):
            raise self.error(node, where, f"expected a mapping, got {self.kind(node)}")
        seen: dict[object, _Node] = {}
        items = []
        for key_node, value_node in node.value:
            key = self.scalar(key_node, where)
            if key in seen:
                raise self.error(key_node, self.join(where, key),
                                 f"duplicate key (first at line {self.line(seen[key])})")
            seen[key] = key_node
            items.append((key, key_node, value_node))
        return items

    def fields(self, node: _Node, where: str, names: tuple[str, ...],
               optional: tuple[str, ...] = ()) -> dict[str, _Node]:
        """The values of a mapping with exactly these string keys (and, if present, some
        of the ``optional`` ones)."""
        values: dict[str, _Node] = {}
        known = names + optional
        for key, key_node, value_node in self.mapping(node, where):
            if key not in known:
                raise self.error(key_node, self.join(where, key),
                                 f"unknown key (expected one of: {', '.join(known)})")
            values[str(key)] = value_node
        missing = [n for n in names if n not in values]
        if missing:
            raise self.error(node, self.join(where, missing[0]),
                             f"missing key {missing[0]!r}" + (f" (also missing: "
                             f"{', '.join(missing[1:])})" if missing[1:] else ""))
        return values

    def scalar(self, node: _Node, where: str) -> object:
        if not isinstance(node, yaml.ScalarNode):
            raise self.error(node, where, f"expected a single value, got {self.kind(node)}")
        return self._constructor.construct_object(node)

    @staticmethod
    def kind(node: _Node) -> str:
        if isinstance(node, yaml.MappingNode):
            return "a mapping"
        if isinstance(node, yaml.SequenceNode):
            return "a list"
        return f"{node.value!r}"

    @staticmethod
    def join(where: str, key: object) -> str:
        if isinstance(key, int):
            return f"{where}[{key}]" if where else f"[{key}]"
        return f"{where}.{key}" if where else str(key)

    def string(self, node: _Node, where: str) -> str:
        value = self.scalar(node, where)
        if not isinstance(value, str) or not value:
            raise self.error(node, where, f"expected a non-empty string, got {value!r}")
        return value

    def integer(self, node: _Node, where: str, low: int | None = None,
                high: int | None = None) -> int:
        value = self.scalar(node, where)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(node, where, f"expected an integer, got {value!r}")
        self.check_range(node, where, value, low, high)
        return value

    def number(self, node: _Node, where: str, low: float | None = None,
               high: float | None = None) -> float:
        value = self.scalar(node, where)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.error(node, where, f"expected a number, got {value!r}")
        self.check_range(node, where, value, low, high)
        return float(value)

    def boolean(self, node: _Node, where: str) -> bool:
        value = self.scalar(node, where)
        if not isinstance(value, bool):
            raise self.error(node, where, f"expected true or false, got {value!r}")
        return value

    def check_range(self, node: _Node, where: str, value: float,
                    low: float | None, high: float | None) -> None:
        if (low is not None and value < low) or (high is not None and value > high):
            bounds = f"{low if low is not None else '-inf'}..{high if high is not None else 'inf'}"
            raise self.error(node, where, f"{value!r} is outside {bounds}")

    def file(self, node: _Node, where: str, must_exist: bool) -> Path:
        path = (self.base / self.string(node, where)).resolve()
        if must_exist and not path.is_file():
            raise self.error(node, where, f"file not found: {path}")
        return path

    # -- the document
    def compose(self) -> _Node:
        """Read the file and compose it into a node tree (every node keeps its line).

        :raises ConfigError: the file cannot be read, is not valid YAML or is empty.
        """
        try:
            text = self.path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"{self.path}: cannot read: {exc.strerror or exc}") from exc
        try:
            root = yaml.compose(text, Loader=yaml.SafeLoader)
        except yaml.MarkedYAMLError as exc:
            mark = exc.problem_mark or exc.context_mark
            line = f":{mark.line + 1}" if mark is not None else ""
            raise ConfigError(f"{self.path}{line}: invalid YAML: {exc.problem}") from exc
        except yaml.YAMLError as exc:
            raise ConfigError(f"{self.path}: invalid YAML: {exc}") from exc
        if root is None:
            raise ConfigError(f"{self.path}: the file is empty")
        return root

    def read(self) -> RobotConfig:
        root = self.compose()
        # `safety` is optional (the paper's behaviour without it); the others are required
        top = self.fields(root, "", ("robot", "bus", "nodes", "actuators", "simulation"),
                          optional=("safety",))
        safety_node = top.get("safety")

        robot = self.fields(top["robot"], "robot", ("name", "urdf"))
        nodes = self.nodes(top["nodes"])
        actuators = self.actuators(top["actuators"])
        for i, (node_cfg, node) in enumerate(nodes):
            if node_cfg.device_class is DeviceClass.DRIVE and (
                node_cfg.node_id % 10 not in actuators
            ):
                raise self.error(node, f"nodes[{i}].id",
                                 f"drive {node_cfg.node_id} has joint index "
                                 f"{node_cfg.node_id % 10}, which has no entry in actuators")
        return RobotConfig(
            name=self.string(robot["name"], "robot.name"),
            urdf_path=self.file(robot["urdf"], "robot.urdf", must_exist=False),
            bus=self.bus(top["bus"]),
            nodes=tuple(n for n, _ in nodes),
            actuators=MappingProxyType(actuators),
            simulation=self.simulation(top["simulation"]),
            source_path=self.path,
            safety=self.safety(safety_node) if safety_node is not None else SafetyConfig(),
        )

    def bus(self, node: _Node) -> BusConfig:
        f = self.fields(node, "bus",
                        ("interface", "channel", "fd", "sync_cob_id", "heartbeat_period_ms"),
                        ("bitrate", "data_bitrate"))
        return BusConfig(
            interface=self.string(f["interface"], "bus.interface"),
            channel=str(self.scalar(f["channel"], "bus.channel")),
            fd=self.boolean(f["fd"], "bus.fd"),
            sync_cob_id=self.integer(f["sync_cob_id"], "bus.sync_cob_id", 1, 0x7FF),
            heartbeat_period_ms=self.integer(f["heartbeat_period_ms"],
                                             "bus.heartbeat_period_ms", 0, 0xFFFF),
            bitrate=(self.integer(f["bitrate"], "bus.bitrate", 10_000, 1_000_000)
                     if "bitrate" in f else 1_000_000),
            data_bitrate=(self.integer(f["data_bitrate"], "bus.data_bitrate", 10_000,
                                       20_000_000) if "data_bitrate" in f else 5_000_000),
        )

    def nodes(self, node: _Node) -> list[tuple[NodeConfig, _Node]]:
        if not isinstance(node, yaml.SequenceNode):
            raise self.error(node, "nodes", f"expected a list, got {self.kind(node)}")
        if not node.value:
            raise self.error(node, "nodes", "the list is empty")
        result: list[tuple[NodeConfig, _Node]] = []
        ids: dict[int, _Node] = {}
        names: dict[str, _Node] = {}
        classes = ", ".join(c.value for c in DeviceClass)
        for i, item in enumerate(node.value):
            where = f"nodes[{i}]"
            f = self.fields(item, where, ("id", "class", "name", "eds"),
                            optional=("check_identity",))
            node_id = self.integer(f["id"], f"{where}.id", MIN_NODE_ID, MAX_NODE_ID)
            if node_id in ids:
                raise self.error(f["id"], f"{where}.id", f"duplicate node id {node_id} "
                                 f"(first at line {self.line(ids[node_id])})")
            ids[node_id] = f["id"]
            class_text = self.string(f["class"], f"{where}.class")
            try:
                device_class = DeviceClass(class_text)
            except ValueError:
                raise self.error(f["class"], f"{where}.class", f"unknown device class "
                                 f"{class_text!r} (expected one of: {classes})") from None
            name = self.string(f["name"], f"{where}.name")
            if name in names:
                raise self.error(f["name"], f"{where}.name", f"duplicate node name {name!r} "
                                 f"(first at line {self.line(names[name])})")
            names[name] = f["name"]
            eds = self.file(f["eds"], f"{where}.eds", must_exist=True)
            check = (self.boolean(f["check_identity"], f"{where}.check_identity")
                     if "check_identity" in f else True)
            result.append((NodeConfig(node_id, device_class, name, eds, check), item))
        return result

    def actuators(self, node: _Node) -> dict[int, ActuatorConfig]:
        names = ("armature_kgm2", "viscous_Nms_per_rad", "coulomb_Nm", "brake_holding_Nm",
                 "torque_constant_Nm_per_A", "gear_ratio_motor_rad_per_link_rad")
        result: dict[int, ActuatorConfig] = {}
        for key, key_node, value_node in self.mapping(node, "actuators"):
            index = self.integer(key_node, f"actuators[{key!r}]", 1, JOINTS_PER_ARM)
            where = f"actuators[{index}]"
            f = self.fields(value_node, where, names)
            strictly_positive = {"torque_constant_Nm_per_A",
                                 "gear_ratio_motor_rad_per_link_rad"}
            values = {n: self.number(f[n], f"{where}.{n}", 0.0) for n in names}
            for n in strictly_positive:
                if values[n] <= 0:
                    raise self.error(f[n], f"{where}.{n}", f"{values[n]!r} must be > 0")
            result[index] = ActuatorConfig(joint_index=index, **values)
        return result

    def simulation(self, node: _Node) -> SimulationConfig:
        f = self.fields(node, "simulation", ("substeps_per_cycle", "brake_release_time_ms",
                                             "brake_engage_time_ms", "ambient_temperature_degC"))
        return SimulationConfig(
            substeps_per_cycle=self.integer(f["substeps_per_cycle"],
                                            "simulation.substeps_per_cycle", 1, 1000),
            brake_release_time_ms=self.number(f["brake_release_time_ms"],
                                              "simulation.brake_release_time_ms", 0.0),
            brake_engage_time_ms=self.number(f["brake_engage_time_ms"],
                                             "simulation.brake_engage_time_ms", 0.0),
            ambient_temperature_degC=self.number(f["ambient_temperature_degC"],
                                                 "simulation.ambient_temperature_degC",
                                                 -50.0, 150.0),
        )


    def safety(self, node: _Node) -> SafetyConfig:
        if isinstance(node, yaml.ScalarNode) and node.tag.endswith(":null"):
            return SafetyConfig()  # `safety:` with nothing under it
        f = self.fields(node, "safety", (), optional=(*SAFETY_RANGES, *SAFETY_PATHS, "scope"))
        values: dict[str, float | int | str | SafetyScope] = {}
        for name, value_node in f.items():
            if name == "scope":
                values[name] = self.safety_scope(value_node)
                continue
            where = f"safety.{name}"
            if name in SAFETY_PATHS:
                values[name] = str((self.base / self.string(value_node, where)).resolve())
                continue
            low, high = SAFETY_RANGES[name]
            if name in ("rolling_window", "comm_break_hold_periods"):
                values[name] = self.integer(value_node, where, int(low), int(high))
            else:
                values[name] = self.number(value_node, where, low, high)
        return SafetyConfig(**values)  # type: ignore[arg-type]

    def safety_scope(self, node: _Node) -> SafetyScope:
        text = self.string(node, "safety.scope")
        try:
            return SafetyScope(text)
        except ValueError:
            raise self.error(node, "safety.scope", f"{text!r} is not a safety scope "
                             "(expected robot or arm)") from None


class YamlReader(_Reader):
    """The line-aware YAML reader of this module, for other configuration loaders.

    ``YamlReader(path).compose()`` gives the node tree; ``fields``, ``mapping``,
    ``scalar``, ``string``, ``integer``, ``number``, ``boolean`` and ``file`` convert
    nodes and raise :class:`~marmctl.errors.ConfigError` naming the file, the line and
    the key (``where``), exactly as :func:`load_robot_config` does. Relative paths are
    resolved against the file's directory (``base``).
    """
