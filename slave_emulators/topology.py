"""Minimal loader of the robot topology (``configs/marm.yaml``) for the emulated robot.

Only what the emulator needs: the nodes (id, device class, name, EDS path resolved relative
to the YAML file), the URDF path, the raw actuator table and the simulation settings.
The marmctl side has its own, fuller loader; the two only share the file.
"""

from __future__ import annotations

from collections.abc import Collection, Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import yaml

#: the MARM classes and ``generic``: any CANopen device emulated from its EDS alone
DEVICE_CLASSES = ("drive", "ft6", "imu", "power_board", "generic")


class TopologyError(ValueError):
    """The topology file is missing something the emulator needs."""


@dataclass(frozen=True)
class NodeSpec:
    """One node of the bus."""

    node_id: int
    device_class: str
    name: str
    eds_path: Path


@dataclass(frozen=True)
class SimulationSpec:
    """The ``simulation`` section."""

    substeps_per_cycle: int = 4
    brake_release_time_s: float = 0.06
    brake_engage_time_s: float = 0.04
    ambient_temperature_degC: float = 25.0


@dataclass(frozen=True)
class Topology:
    """What the emulator reads from the robot config."""

    path: Path
    robot_name: str
    urdf_path: Path
    nodes: tuple[NodeSpec, ...]
    actuators: Mapping[int, Mapping[str, Any]] = field(default_factory=dict)
    simulation: SimulationSpec = field(default_factory=SimulationSpec)
    sync_cob_id: int = 0x80
    #: ``bus.fd``: CAN FD PDOs (up to 64 bytes); ``False``: classical CAN only (8 bytes)
    fd: bool = True

    def nodes_of(self, device_class: str) -> list[NodeSpec]:
        """The nodes of one device class, in file order."""
        return [n for n in self.nodes if n.device_class == device_class]

    @property
    def joint_ids(self) -> list[int]:
        """Node ids of the drives (= joint ids)."""
        return [n.node_id for n in self.nodes_of("drive")]

    def subset(self, node_ids: Collection[int]) -> Topology:
        """The same robot with only ``node_ids`` on the bus (partial hardware in the loop:
        the other nodes are real, or emulated by another process).

        The URDF, the actuator table and the simulation settings stay whole: the physics
        keeps every joint of the robot, and the joints of the absent drives stay where
        their engaged brakes hold them.

        :raises TopologyError: ``node_ids`` is empty or names a node the file does not
            have (the message lists the ones it has).
        """
        wanted = {int(i) for i in node_ids}
        if not wanted:
            raise TopologyError(f"{self.path}: no nodes selected; the file has "
                                f"{_format_ids(n.node_id for n in self.nodes)}")
        known = {n.node_id for n in self.nodes}
        unknown = wanted - known
        if unknown:
            raise TopologyError(
                f"{self.path}: no node(s) {_format_ids(unknown)} in the topology; it has "
                f"{_format_ids(known)}")
        return replace(self, nodes=tuple(n for n in self.nodes if n.node_id in wanted))


def _format_ids(ids: Iterable[int]) -> str:
    """``11-16, 21`` (runs of three or more as ranges)."""
    values = sorted(set(ids))
    parts: list[str] = []
    i = 0
    while i < len(values):
        j = i
        while j + 1 < len(values) and values[j + 1] == values[j] + 1:
            j += 1
        parts.append(f"{values[i]}-{values[j]}" if j - i >= 2
                     else ", ".join(str(v) for v in values[i:j + 1]))
        i = j + 1
    return ", ".join(parts) or "none"


def parse_node_ids(text: str) -> tuple[int, ...]:
    """Parse ``11-16,21,40`` (ids and inclusive ranges, comma-separated) into sorted ids.

    :raises ValueError: an item is not an id or a range (the message names it).
    """
    out: set[int] = set()
    for item in (part.strip() for part in text.split(",")):
        if not item:
            continue
        first, sep, last = item.partition("-")
        try:
            low = int(first, 0)
            high = int(last, 0) if sep else low
        except ValueError:
            raise ValueError(f"{item!r} is not a node id or a range like 11-16") from None
        if high < low:
            raise ValueError(f"range {item!r} runs backwards (write {high}-{low})")
        out.update(range(low, high + 1))
    if not out:
        raise ValueError(f"no node ids in {text!r} (write e.g. 11-16,17)")
    return tuple(sorted(out))


def load_topology(path: Path) -> Topology:
    """Read ``path`` (YAML).

    :raises TopologyError: on a missing section, a bad node entry or a duplicate id.
    :raises OSError: if the file cannot be read.
    """
    path = Path(path).resolve()
    data = yaml.safe_load(path.read_text())
    if not isinstance(data, Mapping):
        raise TopologyError(f"{path}: not a YAML mapping")
    base = path.parent
    try:
        robot = data["robot"]
        urdf = base / str(robot["urdf"])
        raw_nodes = data["nodes"]
    except (KeyError, TypeError) as exc:
        raise TopologyError(f"{path}: missing {exc}") from None
    nodes: list[NodeSpec] = []
    seen: set[int] = set()
    for entry in raw_nodes:
        try:
            node_id = int(entry["id"])
            device_class = str(entry["class"])
            eds = base / str(entry["eds"])
        except (KeyError, TypeError, ValueError) as exc:
            raise TopologyError(f"{path}: bad node entry {entry!r}: {exc}") from None
        if not 1 <= node_id <= 127:
            raise TopologyError(f"{path}: node id {node_id} outside 1..127")
        if node_id in seen:
            raise TopologyError(f"{path}: duplicate node id {node_id}")
        if device_class not in DEVICE_CLASSES:
            raise TopologyError(f"{path}: node {node_id}: unknown class {device_class!r}")
        seen.add(node_id)
        nodes.append(NodeSpec(node_id, device_class, str(entry.get("name", node_id)), eds))
    sim = data.get("simulation") or {}
    simulation = SimulationSpec(
        substeps_per_cycle=int(sim.get("substeps_per_cycle", 4)),
        brake_release_time_s=float(sim.get("brake_release_time_ms", 60)) / 1000.0,
        brake_engage_time_s=float(sim.get("brake_engage_time_ms", 40)) / 1000.0,
        ambient_temperature_degC=float(sim.get("ambient_temperature_degC", 25.0)),
    )
    actuators = {int(k): dict(v) for k, v in (data.get("actuators") or {}).items()}
    bus = data.get("bus") or {}
    return Topology(
        path=path,
        robot_name=str(robot.get("name", "robot")),
        urdf_path=urdf,
        nodes=tuple(nodes),
        actuators=actuators,
        simulation=simulation,
        sync_cob_id=int(bus.get("sync_cob_id", 0x80)),
        fd=_boolean(bus.get("fd", True), path, "bus.fd"),
    )


def _boolean(value: Any, path: Path, name: str) -> bool:
    if not isinstance(value, bool):
        raise TopologyError(f"{path}: {name} must be true or false, not {value!r}")
    return value
