"""The set-up of the robot physics: from the URDF and the robot description to the model.

:func:`build_setup` builds the pinocchio model of the URDF, maps the joints
``arm{a}_joint{j}`` to their drive ids, gathers the actuator parameters into per-joint
arrays (velocity-index order), checks the initial positions against the URDF's limits and
finds the wrist FT sensor frames and the IMU's pose: the constants
:class:`~slave_emulators.physics.RobotPhysics` steps with. :class:`PhysicsOptions` is what
a physics is built from, read from ``configs/marm.yaml`` (:meth:`PhysicsOptions.from_config`)
or from a loaded :class:`~slave_emulators.topology.Topology`
(:meth:`PhysicsOptions.from_topology`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from .topology import Topology

__all__ = [
    "ActuatorParams",
    "BatteryParams",
    "PhysicsOptions",
    "PhysicsSetup",
    "actuator_params_from_config",
    "build_setup",
    "joint_id_from_name",
]

FloatArray = npt.NDArray[np.float64]

_JOINT_NAME = re.compile(r"^arm(\d+)_joint(\d+)$")


@dataclass(frozen=True)
class ActuatorParams:
    """Per-joint actuator parameters the URDF cannot hold (all link side).

    The first six come from ``configs/marm.yaml`` (``actuators``); the thermal and
    mechanical extras have plausible defaults.

    :ivar armature_kgm2: rotor inertia reflected through the gearbox.
    :ivar viscous_Nms_per_rad: viscous friction.
    :ivar coulomb_Nm: Coulomb friction (smoothed with tanh near zero velocity).
    :ivar brake_holding_Nm: static holding torque of the brake.
    :ivar torque_constant_Nm_per_A: link-side torque constant.
    :ivar gear_ratio_motor_rad_per_link_rad: the gearbox ratio N (motor turns per link
        turn). The drive's motor-side loops (POSITION, VELOCITY) output a motor torque
        that the gearbox multiplies by N (see the module doc); the armature is already
        the rotor inertia times N**2.
    :ivar winding_resistance_ohm: phase resistance for the I^2*R copper loss.
    :ivar thermal_resistance_K_per_W: winding-to-ambient thermal resistance.
    :ivar thermal_time_constant_s: winding thermal time constant.
    :ivar board_resistance_ohm: power-stage loss resistance heating the drive board.
    :ivar board_thermal_resistance_K_per_W: board-to-ambient thermal resistance.
    :ivar board_time_constant_s: board thermal time constant.
    :ivar stiffness_Nm_per_rad: gearbox (harmonic drive) compliance.
    :ivar brake_kinetic_ratio: kinetic / static brake friction while slipping.
    """

    armature_kgm2: float
    viscous_Nms_per_rad: float
    coulomb_Nm: float
    brake_holding_Nm: float
    torque_constant_Nm_per_A: float
    gear_ratio_motor_rad_per_link_rad: float
    winding_resistance_ohm: float = 0.3
    thermal_resistance_K_per_W: float = 0.8
    thermal_time_constant_s: float = 120.0
    board_resistance_ohm: float = 0.03
    board_thermal_resistance_K_per_W: float = 2.0
    board_time_constant_s: float = 300.0
    stiffness_Nm_per_rad: float = 20000.0
    brake_kinetic_ratio: float = 0.8

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> ActuatorParams:
        """Build from one ``actuators`` entry of the robot config (unknown keys rejected).

        :raises ValueError: on an unknown or missing key or a non-positive value.
        """
        known = set(cls.__dataclass_fields__)
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown actuator parameter(s): {', '.join(sorted(unknown))}")
        try:
            params = cls(**{k: float(v) for k, v in values.items()})
        except TypeError as exc:
            raise ValueError(f"incomplete actuator parameters: {exc}") from None
        params.validate()
        return params

    def validate(self) -> None:
        """Check the values are physically meaningful.

        :raises ValueError: if a value that must be positive is not (friction and
            holding torque may be zero).
        """
        for name in self.__dataclass_fields__:
            value = getattr(self, name)
            if not math.isfinite(value):
                raise ValueError(f"actuator parameter {name} is not finite: {value}")
            may_be_zero = name in ("viscous_Nms_per_rad", "coulomb_Nm", "brake_holding_Nm",
                                   "board_resistance_ohm", "winding_resistance_ohm")
            if value < 0 or (value == 0 and not may_be_zero):
                raise ValueError(f"actuator parameter {name} must be positive, got {value}")
        if self.brake_kinetic_ratio > 1.0:
            raise ValueError("brake_kinetic_ratio must not exceed 1")


@dataclass(frozen=True)
class BatteryParams:
    """Battery and power-board model (a 13S Li-ion pack, 48 V nominal).

    Open-circuit voltage ``v_empty + (v_full - v_empty) * soc``; terminal voltage sags
    with the internal resistance, the load voltage further with the harness/switch.
    """

    v_empty_V: float = 42.0
    v_full_V: float = 54.0
    initial_soc: float = 0.5
    capacity_Ah: float = 20.0
    internal_resistance_ohm: float = 0.08
    harness_resistance_ohm: float = 0.02
    quiescent_current_A: float = 0.8
    enabled_drive_current_A: float = 0.05
    pcb_power_W: float = 4.0
    pcb_thermal_resistance_K_per_W: float = 2.5
    pcb_time_constant_s: float = 600.0
    heatsink_resistance_ohm: float = 0.02
    heatsink_thermal_resistance_K_per_W: float = 0.6
    heatsink_time_constant_s: float = 900.0
    battery_thermal_resistance_K_per_W: float = 1.5
    battery_time_constant_s: float = 3600.0


def joint_id_from_name(name: str) -> int:
    """Map a URDF joint name ``arm{a}_joint{j}`` to its drive id ``10*a + j``.

    :raises ValueError: if the name does not follow the pattern.
    """
    match = _JOINT_NAME.match(name)
    if match is None:
        raise ValueError(f"joint {name!r} is not named arm<a>_joint<j>")
    arm, index = int(match.group(1)), int(match.group(2))
    if not 1 <= index <= 9:
        raise ValueError(f"joint {name!r}: joint index must be 1..9")
    return 10 * arm + index



@dataclass(frozen=True)
class PhysicsSetup:
    """The model and the constants of a robot physics (per-joint arrays are in velocity
    index order; see :class:`ActuatorParams` for the actuator fields)."""

    model: Any  #: the pinocchio model of the URDF
    data: Any  #: its data for the dynamics
    kin_data: Any  #: its data for the kinematics (wrench sensors, IMU, gravity)
    joint_ids: tuple[int, ...]
    index: dict[int, int]  #: joint id -> velocity index
    armature: FloatArray
    viscous: FloatArray
    coulomb: FloatArray
    holding: FloatArray  #: static brake holding torque
    kinetic: FloatArray  #: kinetic brake torque while slipping
    kt: FloatArray
    gear_ratios: list[float]
    r_winding: FloatArray
    r_th: FloatArray
    tau_th: FloatArray
    r_board: FloatArray
    r_th_board: FloatArray
    tau_board: FloatArray
    stiffness: FloatArray
    lower: FloatArray  #: URDF position limits
    upper: FloatArray
    effort: FloatArray  #: URDF effort limits
    velocity_limit: FloatArray
    q0: FloatArray  #: the initial positions
    #: arm -> (frame id of its wrist FT sensor, the tool inertia on that frame)
    ft_frames: dict[int, tuple[int, Any]]
    gravity: FloatArray
    imu_orientation: tuple[float, float, float, float]  #: (w, x, y, z) in the world
    imu_specific_force: tuple[float, float, float]  #: in the IMU frame, at rest

    @property
    def n(self) -> int:
        """Number of joints (velocity dimension)."""
        return int(self.model.nv)


def build_setup(urdf_path: str | Path, joint_ids: Sequence[int],
                actuators: Mapping[int, ActuatorParams],
                initial_positions: Mapping[int, float] | None = None) -> PhysicsSetup:
    """The model and constants of a robot (parameters as for
    :class:`~slave_emulators.physics.RobotPhysics`).

    :raises ValueError: on a mismatch between ``joint_ids``, ``actuators`` and the URDF,
        or an initial position outside the joint's limits.
    """
    model = pin.buildModelFromUrdf(str(urdf_path))
    if model.nq != model.nv:
        raise ValueError("every moving joint must be 'revolute' (nq != nv)")
    data = model.createData()
    kin_data = model.createData()
    n = int(model.nv)

    # --- joint id <-> velocity index -------------------------------------------
    by_id: dict[int, int] = {}
    for jindex in range(1, model.njoints):
        if model.joints[jindex].nv != 1:
            raise ValueError(f"joint {model.names[jindex]!r} is not a 1-DOF joint")
        by_id[joint_id_from_name(model.names[jindex])] = int(model.joints[jindex].idx_v)
    ids = tuple(int(j) for j in joint_ids)
    if len(set(ids)) != len(ids):
        raise ValueError("joint_ids contains duplicates")
    if set(ids) != set(by_id):
        raise ValueError(
            f"joint_ids {sorted(ids)} do not match the URDF's joints {sorted(by_id)}"
        )
    missing = [j for j in ids if j not in actuators]
    if missing:
        raise ValueError(f"no actuator parameters for joint(s) {missing}")
    index: dict[int, int] = {j: by_id[j] for j in ids}

    def per_joint(attr: str) -> FloatArray:
        out = np.zeros(n)
        for jid, i in index.items():
            out[i] = float(getattr(actuators[jid], attr))
        return out

    for params in actuators.values():
        params.validate()
    holding = per_joint("brake_holding_Nm")
    lower = np.array(model.lowerPositionLimit, dtype=float)
    upper = np.array(model.upperPositionLimit, dtype=float)
    effort = np.array(model.effortLimit, dtype=float)
    velocity_limit = np.array(model.velocityLimit, dtype=float)
    if np.any(effort <= 0):
        raise ValueError("every joint needs a positive effort limit in the URDF")

    # --- initial positions -------------------------------------------------------
    q0 = np.zeros(n)
    for jid, value in (initial_positions or {}).items():
        if jid not in index:
            raise ValueError(f"initial position for unknown joint id {jid}")
        i = index[jid]
        if not lower[i] <= value <= upper[i]:
            raise ValueError(
                f"initial position {value} of joint {jid} outside "
                f"[{lower[i]}, {upper[i]}]"
            )
        q0[i] = float(value)

    # --- wrist FT sensors and IMU ------------------------------------------------------
    ft_frames: dict[int, tuple[int, Any]] = {}
    for fid, frame in enumerate(model.frames):
        m = re.match(r"^arm(\d+)_ft_sensor$", frame.name)
        if m is None:
            continue
        # Links on fixed joints are merged into their parent: the tool's inertia is
        # kept on the fixed-joint frame, expressed in that (= the sensor) frame.
        parent = model.frames[frame.parentFrame]
        ft_frames[int(m.group(1))] = (fid, parent.inertia.copy())
    gravity = np.array(model.gravity.linear, dtype=float)
    imu_orientation: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    imu_specific_force: tuple[float, float, float] = (0.0, 0.0, -gravity[2])
    if model.existFrame("imu_link"):
        fid = model.getFrameId("imu_link")
        pin.framesForwardKinematics(model, kin_data, q0)
        rot = np.array(kin_data.oMf[fid].rotation)
        x, y, z, w = (float(c) for c in pin.Quaternion(rot).coeffs())
        imu_orientation = (w, x, y, z)
        f = rot.T @ (-gravity)  # fixed base: specific force = -g
        imu_specific_force = (float(f[0]), float(f[1]), float(f[2]))

    return PhysicsSetup(
        model=model, data=data, kin_data=kin_data, joint_ids=ids, index=index,
        armature=per_joint("armature_kgm2"),
        viscous=per_joint("viscous_Nms_per_rad"),
        coulomb=per_joint("coulomb_Nm"),
        holding=holding,
        kinetic=holding * per_joint("brake_kinetic_ratio"),
        kt=per_joint("torque_constant_Nm_per_A"),
        # a list: read once per command change, cheaper than numpy scalar indexing
        gear_ratios=per_joint("gear_ratio_motor_rad_per_link_rad").tolist(),
        r_winding=per_joint("winding_resistance_ohm"),
        r_th=per_joint("thermal_resistance_K_per_W"),
        tau_th=per_joint("thermal_time_constant_s"),
        r_board=per_joint("board_resistance_ohm"),
        r_th_board=per_joint("board_thermal_resistance_K_per_W"),
        tau_board=per_joint("board_time_constant_s"),
        stiffness=per_joint("stiffness_Nm_per_rad"),
        lower=lower, upper=upper, effort=effort, velocity_limit=velocity_limit, q0=q0,
        ft_frames=ft_frames, gravity=gravity, imu_orientation=imu_orientation,
        imu_specific_force=imu_specific_force,
    )


def actuator_params_from_config(
    config: Mapping[str, Any], joint_ids: Sequence[int]
) -> dict[int, ActuatorParams]:
    """Actuator parameters by joint id from the robot config's ``actuators`` section.

    The section is keyed by the joint index within an arm (1..6): joint id ``10*a + j``
    gets entry ``j``.

    :raises ValueError: if a joint's index has no entry or an entry is malformed.
    """
    section = config.get("actuators")
    if not isinstance(section, Mapping):
        raise ValueError("robot config has no 'actuators' mapping")
    by_index = {int(k): ActuatorParams.from_mapping(v) for k, v in section.items()}
    out: dict[int, ActuatorParams] = {}
    for jid in joint_ids:
        index = int(jid) % 10
        if index not in by_index:
            raise ValueError(f"no actuator parameters for joint index {index} (joint {jid})")
        out[int(jid)] = by_index[index]
    return out


@dataclass(frozen=True)
class PhysicsOptions:
    """What a :class:`~slave_emulators.physics.RobotPhysics` is built from (its
    parameters, as it takes them)."""

    urdf_path: Path
    joint_ids: tuple[int, ...]
    actuators: Mapping[int, ActuatorParams]
    substeps_per_cycle: int = 4
    brake_release_time_s: float = 0.06
    brake_engage_time_s: float = 0.04
    ambient_temperature_degC: float = 25.0

    @classmethod
    def from_config(cls, config_path: str | Path) -> PhysicsOptions:
        """From ``configs/marm.yaml``: the joints are the ``drive`` nodes, the URDF path
        is relative to the config file, ``simulation`` gives substeps, brake times and
        ambient temperature.

        :raises ValueError: on a malformed config.
        :raises OSError: if the config cannot be read.
        """
        import yaml

        path = Path(config_path)
        config = yaml.safe_load(path.read_text())
        if not isinstance(config, Mapping):
            raise ValueError(f"{path}: not a mapping")
        try:
            urdf = path.parent / str(config["robot"]["urdf"])
            joint_ids = [int(n["id"]) for n in config["nodes"] if n.get("class") == "drive"]
        except (KeyError, TypeError) as exc:
            raise ValueError(f"{path}: missing robot.urdf or nodes: {exc}") from None
        sim = config.get("simulation") or {}
        return cls(
            urdf,
            tuple(joint_ids),
            actuator_params_from_config(config, joint_ids),
            substeps_per_cycle=int(sim.get("substeps_per_cycle", 4)),
            brake_release_time_s=float(sim.get("brake_release_time_ms", 60)) / 1000.0,
            brake_engage_time_s=float(sim.get("brake_engage_time_ms", 40)) / 1000.0,
            ambient_temperature_degC=float(sim.get("ambient_temperature_degC", 25.0)),
        )

    @classmethod
    def from_topology(cls, topology: Topology) -> PhysicsOptions:
        """From a loaded topology (URDF, actuator table, simulation settings)."""
        joint_ids = topology.joint_ids
        actuators = {
            jid: ActuatorParams.from_mapping(topology.actuators[jid % 10]) for jid in joint_ids
        }
        sim = topology.simulation
        return cls(
            topology.urdf_path,
            tuple(joint_ids),
            actuators,
            substeps_per_cycle=sim.substeps_per_cycle,
            brake_release_time_s=sim.brake_release_time_s,
            brake_engage_time_s=sim.brake_engage_time_s,
            ambient_temperature_degC=sim.ambient_temperature_degC,
        )
