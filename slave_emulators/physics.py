"""Shared multi-body physics of the emulated MARM and the power stages of its joint drives.

(Long because the dynamics, brakes and sensors of a substep share one set of joint arrays.)

The model and its constants are built in :mod:`slave_emulators.physics_setup`; this module
steps them.

Theory of operation
===================

One :class:`RobotPhysics` owns the whole robot (3 arms x 6 revolute joints on a fixed
base, built by pinocchio from the URDF) and the "inner" side of all 18 drives: the joint
controllers, the power stages, friction, brakes, joint-limit stops and a thermal model.
There is no CAN in here: each drive's CANopen side hands its demand over as a
:class:`JointCommand` (:meth:`RobotPhysics.set_command`) and reads its sensors back as a
:class:`JointState` (:meth:`RobotPhysics.joint_state`). The FT6 sensors, the IMU and the
power board read :meth:`~RobotPhysics.wrist_wrench`, :meth:`~RobotPhysics.imu` and
:meth:`~RobotPhysics.power`.

``step(dt)`` advances by ``dt`` in ``substeps_per_cycle`` equal substeps ``h``; the
joint controllers run at every substep (the drives' internal rate, above the SYNC rate)
on the *measured* state. Every substep is one forward-dynamics solve (``pinocchio.aba``)
for all joints at once, with every per-joint law evaluated as a numpy vector:

* **Linearly-implicit joint laws.** Every torque that depends linearly on the joint's
  own state (the PD / impedance / velocity laws, viscous friction, the linearised
  Coulomb friction, the joint-limit spring-damper) is written as
  ``tau = tau0 - c * a`` with ``tau0`` evaluated at the predicted state
  (``q + h*v``, ``v``) and ``c = h*D + h**2*K``. ``c`` is added to the rotor armature
  (``model.armature``, which the URDF cannot hold and the config supplies), so ``aba``
  solves the implicit step exactly for the joint's own coordinate. This keeps even
  Kp 3000 / Kd 60 on a light wrist stable at any ``h`` (plain semi-implicit Euler is not).
  The torque actually applied is ``tau0 - c*a``; effort saturation is decided on that
  applied torque (deciding it on ``tau0`` chatters): saturated joints are re-solved with
  an explicit, clamped torque.
* **Brakes.** An engaged, sticking brake locks its joint with a huge armature (1e6) and
  a zeroed velocity; the holding torque falls out as ``-1e6 * a``. If that exceeds the
  holding torque -- judged on the solve with the motor torques actually applied, after
  saturation, not on a trial solve of an unsaturated stiff law -- the joint is re-solved
  slipping against kinetic friction (``brake_kinetic_ratio * holding``) and sticks again
  when its velocity reverses. A brake that engages on a moving joint starts out
  slipping, so it brakes the joint to rest instead of stopping it in one substep.
  Release and engage take their configured times, during which the status keeps
  reporting the previous state.
* **Sensors.** The joint torque sensor sits between gearbox and link: it reads the
  motor torque plus friction and brake torque minus the rotor's inertial torque
  (``armature * a``), i.e. the torque transmitted to the link. The motor position is the
  link position plus the deflection of a harmonic-drive compliance (``torque /
  stiffness``), both link side. The current is ``motor torque / kt`` (kt link side).
  Motor temperature is a first-order thermal model driven by the I^2*R copper loss.
* **Drive laws** (gains are the 5 floats of object 0x2002; N = the gear ratio of the
  robot config, ``gear_ratio_motor_rad_per_link_rad``; docs/object-dictionary.md,
  "Gains", says what this was matched against):
  POSITION (0x3B, the reference's "motor position control"; also CiA CSP) is a loop on
  the *motor* encoder (read, as the drive reports it, in link-side radians) whose output
  is a *motor* torque, so the link receives N times it:
  ``N*(Kp*(q_ref-q) + Ki*int(q_ref-q) + Kd*(v_ref-v)) + tau_ref``: the paper's defaults
  200 / 0 / 10 hold a link with 20 000 Nm/rad and 1 000 Nm s/rad at N = 100;
  VELOCITY (0x71, "motor speed control"; also CiA CSV), the same on the motor speed:
  ``N*(Kv*(v_ref-v) + Ki*int(v_ref-v)) + tau_ref``;
  IMPEDANCE (0xD4) is link side on the link encoder:
  ``K*(q_ref-q) + D*(v_ref-v) + tau_ref`` in Nm/rad and Nm s/rad (gains 3..5, the inner
  torque-loop gains tau_p/tau_f/tau_d, are ignored: the power stage is an ideal torque
  source); TORQUE ``tau_ref``; CURRENT ``kt * i_ref`` (``torque_ref_Nm`` carries the
  current in A); IDLE or not enabled: no motor torque. ``tau_ref`` is always a link
  torque (Nm). The transmission is rigid in the dynamics: the loops see ``q``, ``v``
  (the harmonic drive's deflection shows in the reported motor position only), and the
  rotor inertia is the armature (already reflected, ``J_rotor * N**2``). Every law goes
  through the linearly-implicit step above, so even the stiff motor-side loops are
  stable at the 0.5 ms substeps. The integrator is cleared whenever the mode changes or
  the power stage is off, and holds while the output saturates.
* **Faults.** A brake that fails to release stays ENGAGED and never reports RELEASED
  (optionally ERROR after the release time); a link-encoder fault freezes the link
  reading (an impedance law then works blind; the motor-side loops read the motor
  encoder and keep working); a temperature offset adds to the reading.
* **Power board.** The drives draw their mechanical power plus copper/board losses from
  the DC bus (regeneration is burnt in braking resistors); a 48 V battery with internal
  and harness resistance sags under that constant-power load; pcb, heatsink and
  battery temperatures follow slow first-order models.
* **Not modelled:** back-EMF (no torque-speed envelope; the URDF velocity limit is only
  reported), contacts, base motion (the IMU reads a static base).

Everything is deterministic: the same sequence of calls gives bit-identical states.

pinocchio caveats this module relies on (ARCHITECTURE.md): ``aba`` ignores URDF damping,
friction and limits (applied here); joints are ``revolute`` (nq == nv); the simulator's
model carries the armature, so a controller must build its own model for ``rnea``;
after the LOCAL ``aba`` ``data.oMi`` is stale, so the kinematics for the wrench sensors
run separately on their own ``Data``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from .physics_setup import (
    ActuatorParams,
    BatteryParams,
    PhysicsOptions,
    actuator_params_from_config,
    build_setup,
)

__all__ = [
    "ActuatorParams",
    "BatteryParams",
    "BrakeStatus",
    "ControlMode",
    "ImuState",
    "JointCommand",
    "JointState",
    "PhysicsOptions",
    "PowerState",
    "RobotPhysics",
    "actuator_params_from_config",
    "physics_from_config",
]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]

#: Armature that locks a braked joint (kg m^2).
BRAKE_LOCK_ARMATURE_KGM2 = 1.0e6
#: Velocity scale of the smooth Coulomb friction ``-fc * tanh(v / scale)`` (rad/s).
COULOMB_SMOOTHING_RAD_S = 0.01
#: Joint-limit stop: stiffness (Nm/rad) and damping (Nm s/rad), active while penetrating.
LIMIT_STOP_STIFFNESS_NM_PER_RAD = 1.0e5
LIMIT_STOP_DAMPING_NMS_PER_RAD = 500.0
#: A joint below this speed when its brake engages sticks at once instead of slipping.
BRAKE_STICK_SPEED_RAD_S = 1e-9
#: At most this many dynamics solves per substep (first solve + re-solves for
#: saturation and brake slip).
_MAX_SOLVES = 4


class ControlMode(IntEnum):
    """Drive control modes (object 0x2000 / 0x2001), values of the reference system."""

    IDLE = 0x00
    POSITION = 0x3B
    VELOCITY = 0x71
    IMPEDANCE = 0xD4
    TORQUE = 0xCC
    CURRENT = 0xDD


class BrakeStatus(IntEnum):
    """Brake status (object 0x2007): bits 00 unknown, 01 released, 10 engaged, 11 error."""

    UNKNOWN = 0
    RELEASED = 1
    ENGAGED = 2
    ERROR = 3


@dataclass
class JointCommand:
    """What a drive's CANopen side asks of its power stage.

    :ivar enabled: CiA 402 "operation enabled": power stage on; ``False`` = no torque.
    :ivar mode: control mode; IDLE gives no torque even when enabled.
    :ivar gains: the 5 gains of object 0x2002 (meaning per mode, see the module doc;
        POSITION and VELOCITY gains are motor side, scaled by the gear ratio).
    :ivar position_ref_rad: position reference (POSITION, IMPEDANCE).
    :ivar velocity_ref_rad_s: velocity reference (VELOCITY) / damping target (POSITION,
        IMPEDANCE).
    :ivar torque_ref_Nm: feed-forward (POSITION, VELOCITY, IMPEDANCE), demand (TORQUE);
        in CURRENT mode the current demand in A.
    :ivar brake_release: demanded brake state (``False`` = engaged).
    """

    enabled: bool = False
    mode: ControlMode = ControlMode.IDLE
    gains: tuple[float, float, float, float, float] = (200.0, 0.0, 10.0, 0.0, 0.0)
    position_ref_rad: float = 0.0
    velocity_ref_rad_s: float = 0.0
    torque_ref_Nm: float = 0.0
    brake_release: bool = False


@dataclass(frozen=True, slots=True)
class JointState:
    """What a drive measures (object 0x2004 and the brake status 0x2007).

    Positions and velocities are link side (the motor values are before the elastic
    element of the gearbox); ``torque_Nm`` is the joint torque sensor, ``current_A`` the
    motor current (``motor torque / kt``, kt link side).
    """

    link_position_rad: float
    motor_position_rad: float
    link_velocity_rad_s: float
    motor_velocity_rad_s: float
    torque_Nm: float
    current_A: float
    motor_temperature_degC: float
    board_temperature_degC: float
    brake_status: BrakeStatus


@dataclass(frozen=True, slots=True)
class ImuState:
    """Base IMU reading (object 0x2200..0x2203).

    :ivar angular_rate_rad_s: x, y, z in the IMU frame.
    :ivar acceleration_m_s2: specific force x, y, z in the IMU frame (+9.81 on z at rest).
    :ivar orientation_wxyz: orientation of the IMU frame in the world, (w, x, y, z).
    :ivar temperature_degC: sensor temperature.
    """

    angular_rate_rad_s: tuple[float, float, float]
    acceleration_m_s2: tuple[float, float, float]
    orientation_wxyz: tuple[float, float, float, float]
    temperature_degC: float


@dataclass(frozen=True, slots=True)
class PowerState:
    """Power-board reading (object 0x2300)."""

    battery_voltage_V: float
    load_voltage_V: float
    load_current_A: float
    pcb_temperature_degC: float
    heatsink_temperature_degC: float
    battery_temperature_degC: float


def _first_order(alpha: float, state: float, target: float) -> float:
    return state + (target - state) * alpha


class RobotPhysics:
    """The multi-body model of the robot and the inner controllers of its drives.

    :param urdf_path: the robot's URDF (joints ``arm{a}_joint{j}``, revolute).
    :param joint_ids: drive ids of the joints, e.g. ``[11..16, 21..26, 31..36]``; must
        name every moving joint of the URDF exactly once.
    :param actuators: actuator parameters by joint id.
    :param substeps_per_cycle: physics/controller substeps per :meth:`step`.
    :param brake_release_time_s: time from the release demand to "released".
    :param brake_engage_time_s: time from the engage demand to "engaged".
    :param ambient_temperature_degC: ambient for all thermal models.
    :param initial_positions: start positions by joint id (default 0); the model starts
        at rest with all brakes engaged.
    :param battery: battery / power-board parameters.
    :raises ValueError: on a mismatch between ``joint_ids``, ``actuators`` and the URDF,
        or an initial position outside the joint's limits.
    """

    def __init__(
        self,
        urdf_path: str | Path,
        joint_ids: Sequence[int],
        actuators: Mapping[int, ActuatorParams],
        substeps_per_cycle: int = 4,
        brake_release_time_s: float = 0.06,
        brake_engage_time_s: float = 0.04,
        ambient_temperature_degC: float = 25.0,
        initial_positions: Mapping[int, float] | None = None,
        battery: BatteryParams | None = None,
    ) -> None:
        if substeps_per_cycle < 1:
            raise ValueError("substeps_per_cycle must be >= 1")
        if brake_release_time_s < 0 or brake_engage_time_s < 0:
            raise ValueError("brake times must not be negative")
        setup = build_setup(urdf_path, joint_ids, actuators, initial_positions)
        model = setup.model
        self._model: Any = model
        self._data: Any = setup.data
        self._kin_data: Any = setup.kin_data
        n = setup.n
        self._n = n
        self.joint_ids: tuple[int, ...] = setup.joint_ids
        self._index: dict[int, int] = setup.index
        # the constants of the set-up, per joint in velocity-index order
        (self._armature, self._viscous, self._coulomb, self._holding, self._kinetic,
         self._kt) = (setup.armature, setup.viscous, setup.coulomb, setup.holding,
                      setup.kinetic, setup.kt)
        self._gear_ratios: list[float] = setup.gear_ratios
        (self._r_winding, self._r_th, self._tau_th, self._r_board, self._r_th_board,
         self._tau_board) = (setup.r_winding, setup.r_th, setup.tau_th, setup.r_board,
                             setup.r_th_board, setup.tau_board)
        self._stiffness = setup.stiffness
        self._coulomb_gain = self._coulomb / COULOMB_SMOOTHING_RAD_S
        self._lower, self._upper = setup.lower, setup.upper
        self._effort, self._velocity_limit = setup.effort, setup.velocity_limit

        # --- state ------------------------------------------------------------------
        self._q = setup.q0
        self._v = np.zeros(n)
        self._a = np.zeros(n)
        self.time_s: float = 0.0
        self._integral = np.zeros(n)

        # --- controller coefficients (rebuilt by set_command) --------------------------
        # tau_motor = kp*(qr - qm - h*vm) + kd*(vr - vm) + ki*integral + ff
        self._command_keys: list[tuple[Any, ...] | None] = [None] * n
        self._no_command_keys: list[tuple[Any, ...] | None] = [None] * n
        self._kp = np.zeros(n)
        self._kd = np.zeros(n)
        self._ki = np.zeros(n)
        self._ff = np.zeros(n)
        self._ff_per_torque_ref = np.zeros(n)  # ff = this * torque_ref (set_references)
        self._qr = np.zeros(n)
        self._vr = np.zeros(n)
        self._sel_pos = np.zeros(n)  # integrate the position error
        self._sel_vel = np.zeros(n)  # integrate the velocity error
        self._enabled = np.zeros(n, dtype=bool)
        self._mode = [ControlMode.IDLE] * n
        self._h = -1.0  # substep of the cached implicit coefficients
        self._all_indices = np.arange(n, dtype=np.intp)
        self._c_motor = np.zeros(n)
        self._bias = np.zeros(n)
        self._kdh = np.zeros(n)
        self._c_friction0 = np.zeros(n)
        self._h_coulomb_gain = np.zeros(n)
        self._c_stop = 0.0
        self._zeros = np.zeros(n)

        # --- brakes --------------------------------------------------------------------
        self._release_time = float(brake_release_time_s)
        self._engage_time = float(brake_engage_time_s)
        self._stuck = np.ones(n)  # 1.0: brake engaged and sticking (joint locked)
        self._slipping = np.zeros(n)  # 1.0: brake engaged and slipping
        self._slip_dir = np.zeros(n)  # sign of the velocity while slipping
        self._brake_mech_engaged = [True] * n
        self._brake_demand_release = [False] * n
        self._brake_deadline = [math.inf] * n
        self._brake_fault = [False] * n
        self._brake_fault_error = [False] * n
        self._brake_error = [False] * n
        self._next_deadline = math.inf
        self._brake_status = [BrakeStatus.ENGAGED] * n
        self._brake_status_floats: FloatArray | None = None  # cached, None: rebuild

        # --- sensors, faults, thermal ----------------------------------------------------
        self._ambient = float(ambient_temperature_degC)
        self._ambient_per_joint = np.full(n, self._ambient)  # (array op array: faster)
        self._t_motor = np.full(n, self._ambient)
        self._t_board = np.full(n, self._ambient)
        self._temp_offset = np.zeros(n)
        self._encoder_fault = np.zeros(n, dtype=bool)
        self._any_encoder_fault = False
        self._link_feedback = np.zeros(n, dtype=bool)  # the law reads the link encoder
        self._reads_link = [False] * n  # the same as a list (cheap per-command reads)
        self._blind = np.zeros(n, dtype=bool)  # ... and that encoder is faulty
        self._any_blind = False
        self._q_stuck = np.zeros(n)
        self._tau_motor = np.zeros(n)  # applied motor torque, last substep
        self._tau_sensor = np.zeros(n)  # joint torque sensor, last substep
        self._deflection = np.zeros(n)
        self._motor_velocity = np.zeros(n)
        self._current_sq_mean = np.zeros(n)
        self._alpha_cache: dict[float, tuple[FloatArray, FloatArray, float, float, float]] = {}
        self._state_cache: list[JointState] | None = None
        self._kin_valid = False
        self._substeps = int(substeps_per_cycle)

        # --- wrist FT sensors and IMU ------------------------------------------------------
        self._ft_frames: dict[int, tuple[int, Any]] = setup.ft_frames
        self._wrench_cache: dict[int, tuple[float, float, float, float, float, float]] = {}
        self._gravity = setup.gravity
        self._minus_gravity = pin.Motion(-self._gravity, np.zeros(3))
        self._imu_orientation: tuple[float, float, float, float] = setup.imu_orientation
        self._imu_specific_force: tuple[float, float, float] = setup.imu_specific_force

        # --- power board -----------------------------------------------------------------
        self._battery = battery or BatteryParams()
        self._soc = self._battery.initial_soc
        self._load_current = self._battery.quiescent_current_A
        self._v_batt = self._open_circuit_voltage() - (
            self._battery.internal_resistance_ohm * self._load_current
        )
        self._v_load = self._v_batt - self._battery.harness_resistance_ohm * self._load_current
        self._t_pcb = self._ambient
        self._t_heatsink = self._ambient
        self._t_battery = self._ambient
        # At rest with all brakes engaged, the brakes hold gravity: the torque sensors
        # read it from the start (and the gearboxes are deflected by it).
        self._tau_sensor = np.array(
            pin.computeGeneralizedGravity(model, self._kin_data, self._q), dtype=float
        )
        self._deflection = self._tau_sensor / self._stiffness
        self._update_measurements(0.0)

    @classmethod
    def from_options(cls, options: PhysicsOptions,
                     initial_positions: Mapping[int, float] | None = None) -> RobotPhysics:
        """The physics :class:`~slave_emulators.physics_setup.PhysicsOptions` describe."""
        return cls(
            options.urdf_path,
            options.joint_ids,
            options.actuators,
            substeps_per_cycle=options.substeps_per_cycle,
            brake_release_time_s=options.brake_release_time_s,
            brake_engage_time_s=options.brake_engage_time_s,
            ambient_temperature_degC=options.ambient_temperature_degC,
            initial_positions=initial_positions,
        )

    # ------------------------------------------------------------------ properties
    def _joint_index(self, joint_id: int) -> int:
        try:
            return self._index[joint_id]
        except KeyError:
            raise KeyError(f"unknown joint id {joint_id}") from None

    def position_limits(self, joint_id: int) -> tuple[float, float]:
        """Lower and upper position limit of a joint from the URDF (rad).

        :raises KeyError: for an unknown joint id.
        """
        i = self._joint_index(joint_id)
        return float(self._lower[i]), float(self._upper[i])

    def velocity_limit(self, joint_id: int) -> float:
        """Velocity limit of a joint from the URDF (rad/s); not enforced here.

        :raises KeyError: for an unknown joint id.
        """
        return float(self._velocity_limit[self._joint_index(joint_id)])

    def effort_limit(self, joint_id: int) -> float:
        """Effort limit from the URDF (Nm): the motor torque saturates at it.

        :raises KeyError: for an unknown joint id.
        """
        return float(self._effort[self._joint_index(joint_id)])

    @property
    def arms(self) -> tuple[int, ...]:
        """Arm numbers that carry a wrist FT sensor frame."""
        return tuple(sorted(self._ft_frames))

    # ------------------------------------------------------------------ commands
    def set_command(self, joint_id: int, cmd: JointCommand) -> None:
        """Hand a drive's demand to its power stage; takes effect at the next substep.

        Cheap when nothing changed (the drive may call it every cycle). A change of
        ``brake_release`` starts the brake's release/engage transition.

        :raises KeyError: for an unknown joint id.
        :raises ValueError: for gains that are not 5 finite numbers, non-finite
            references or an unknown mode; the previous command then stays in force.
        """
        # set_references() repeats what this does with the references: keep them alike
        i = self._joint_index(joint_id)
        gains = cmd.gains if type(cmd.gains) is tuple else tuple(cmd.gains)
        key = (cmd.enabled, cmd.mode, gains, cmd.position_ref_rad, cmd.velocity_ref_rad_s,
               cmd.torque_ref_Nm, cmd.brake_release)
        if key == self._command_keys[i]:
            return
        numbers = (*gains, cmd.position_ref_rad, cmd.velocity_ref_rad_s, cmd.torque_ref_Nm)
        if len(gains) != 5 or not all(math.isfinite(x) for x in numbers):
            raise ValueError(f"joint {joint_id}: gains must be 5 finite numbers, refs finite")
        mode = cmd.mode if type(cmd.mode) is ControlMode else ControlMode(cmd.mode)
        self._command_keys[i] = key
        active = bool(cmd.enabled) and mode != ControlMode.IDLE
        if not active or mode != self._mode[i]:
            self._integral[i] = 0.0
        self._mode[i] = mode if active else ControlMode.IDLE
        self._enabled[i] = bool(cmd.enabled)
        kp = kd = ki = ff = 0.0
        sel_pos = sel_vel = 0.0
        link_feedback = False
        if active:
            # The motor-side loops (0x3B, 0x71) output a motor torque: the gearbox hands
            # N times it to the link (module doc, "Drive laws").
            n = self._gear_ratios[i]
            if mode == ControlMode.POSITION:
                kp, ki, kd = n * float(gains[0]), n * float(gains[1]), n * float(gains[2])
                ff, sel_pos = float(cmd.torque_ref_Nm), 1.0
            elif mode == ControlMode.VELOCITY:
                kd, ki = n * float(gains[0]), n * float(gains[1])
                ff, sel_vel = float(cmd.torque_ref_Nm), 1.0
            elif mode == ControlMode.IMPEDANCE:
                kp, kd = float(gains[0]), float(gains[1])
                ff, link_feedback = float(cmd.torque_ref_Nm), True
            elif mode == ControlMode.TORQUE:
                ff = float(cmd.torque_ref_Nm)
            elif mode == ControlMode.CURRENT:
                ff = float(self._kt[i]) * float(cmd.torque_ref_Nm)
        self._kp[i], self._kd[i], self._ki[i], self._ff[i] = kp, kd, ki, ff
        # how ff follows the torque reference in this mode (the same products as above)
        self._ff_per_torque_ref[i] = (
            (float(self._kt[i]) if mode == ControlMode.CURRENT else 1.0) if active else 0.0
        )
        self._sel_pos[i], self._sel_vel[i] = sel_pos, sel_vel
        if link_feedback is not self._reads_link[i]:
            self._reads_link[i] = link_feedback
            self._link_feedback[i] = link_feedback
            if self._any_encoder_fault:
                self._update_blind()
        self._qr[i] = float(cmd.position_ref_rad)
        self._vr[i] = float(cmd.velocity_ref_rad_s)
        self._h = -1.0  # the vectorised law's coefficients must be rebuilt
        release = bool(cmd.brake_release)
        if release != self._brake_demand_release[i]:
            self._brake_demand_release[i] = release
            self._schedule_brake(i)

    def joint_indices(self, joint_ids: Sequence[int]) -> IntArray:
        """The positions of ``joint_ids`` in the per-joint arrays (:meth:`set_references`,
        :meth:`measurement_arrays`).

        :raises KeyError: for an unknown joint id.
        """
        return np.array([self._joint_index(j) for j in joint_ids], dtype=np.intp)

    @property
    def all_joint_indices(self) -> IntArray:
        """Every joint, in the per-joint arrays' order (:meth:`set_references` takes its
        fast path for this very array; do not modify it)."""
        return self._all_indices

    def set_references(
        self,
        indices: IntArray,
        position_rad: FloatArray,
        velocity_rad_s: FloatArray,
        torque_Nm: FloatArray,
    ) -> None:
        """New references for several joints at once, everything else of their last
        :meth:`set_command` kept (mode, gains, enable, brake demand): what
        ``set_command`` with only the references changed does, without a
        :class:`JointCommand` per joint (the emulated drives' cyclic path).

        :param indices: from :meth:`joint_indices`.
        :raises ValueError: for a non-finite reference (nothing changes).
        """
        # (list membership, not .all(): numpy's reductions cost 2-4 µs each on 18 joints)
        finite = np.isfinite(position_rad) & np.isfinite(velocity_rad_s) & np.isfinite(torque_Nm)
        if False in finite.tolist():
            raise ValueError("references must be finite")
        # no gather / scatter for all joints (np.array_equal would cost more than it saves)
        idx: Any = slice(None) if indices is self._all_indices else indices
        self._qr[idx] = position_rad
        self._vr[idx] = velocity_rad_s
        per_ref = self._ff_per_torque_ref[idx]
        ff = per_ref * torque_Nm
        np.copyto(ff, 0.0, where=per_ref == 0.0)  # 0, not -0.0, where it does not apply
        self._ff[idx] = ff
        keys = self._command_keys  # the next set_command applies whatever it brings
        if indices is self._all_indices:
            keys[:] = self._no_command_keys
        else:
            for i in indices.tolist():
                keys[i] = None
        if self._h > 0.0:
            # only the bias of the implicit law depends on the references: the same
            # products as _implicit_coefficients, for these joints (not a whole rebuild)
            self._bias[idx] = self._kp[idx] * self._qr[idx] + self._kd[idx] * self._vr[idx] + ff

    # ------------------------------------------------------------------ faults
    def set_brake_fault(
        self, joint_id: int, fails_to_release: bool, report_error: bool = False
    ) -> None:
        """Inject a brake that does not open.

        While active, a release demand leaves the brake mechanically engaged: the status
        stays ENGAGED and never becomes RELEASED (the CANopen side sees the demand/status
        mismatch). With ``report_error`` the status becomes ERROR (3) once the release
        time has elapsed, as a drive with brake-feedback monitoring would report.
        Clearing the fault while release is still demanded releases the brake after the
        release time. A brake that is already released is not affected.

        :raises KeyError: for an unknown joint id.
        """
        i = self._joint_index(joint_id)
        self._brake_fault[i] = bool(fails_to_release)
        self._brake_fault_error[i] = bool(fails_to_release) and bool(report_error)
        if not fails_to_release:
            self._brake_error[i] = False
            if self._brake_demand_release[i] and self._brake_mech_engaged[i]:
                self._schedule_brake(i)
        self._refresh_brake_status(i)

    def set_temperature_offset(self, joint_id: int, delta_degC: float) -> None:
        """Over-temperature injection: ``delta_degC`` is added to the motor temperature.

        :raises KeyError: for an unknown joint id.
        """
        i = self._joint_index(joint_id)
        self._temp_offset[i] = float(delta_degC)
        self._state_cache = None

    def set_encoder_fault(self, joint_id: int, active: bool) -> None:
        """Inject a link-encoder fault: the link position reading freezes at its last
        value (finite, never NaN) and the link velocity reads 0; the drive's own
        controller then works on that frozen reading. The motor position keeps working.

        :raises KeyError: for an unknown joint id.
        """
        i = self._joint_index(joint_id)
        if active and not self._encoder_fault[i]:
            self._q_stuck[i] = self._q[i]
        self._encoder_fault[i] = bool(active)
        self._any_encoder_fault = bool(self._encoder_fault.any())
        self._update_blind()
        self._state_cache = None

    def _update_blind(self) -> None:
        """Which laws lost their feedback: those on the link encoder while it is faulty
        (impedance); the motor-side loops read the motor encoder and keep working."""
        blind = self._encoder_fault & self._link_feedback
        if not np.array_equal(blind, self._blind):
            self._blind = blind
            self._any_blind = bool(blind.any())
            self._h = -1.0

    @property
    def encoder_faults(self) -> npt.NDArray[np.bool_]:
        """Per joint (:meth:`joint_indices` order): a link-encoder fault is injected."""
        return self._encoder_fault

    def encoder_fault(self, joint_id: int) -> bool:
        """Whether a link-encoder fault is injected (the drive raises fault bit 8).

        :raises KeyError: for an unknown joint id.
        """
        return bool(self._encoder_fault[self._joint_index(joint_id)])

    # ------------------------------------------------------------------ brakes
    def _schedule_brake(self, i: int) -> None:
        """Start (or cancel) the brake transition towards the demanded state."""
        want_engaged = not self._brake_demand_release[i]
        if want_engaged == self._brake_mech_engaged[i]:
            self._brake_deadline[i] = math.inf
            if want_engaged:
                self._brake_error[i] = False
        else:
            duration = self._engage_time if want_engaged else self._release_time
            self._brake_deadline[i] = self.time_s + duration
        self._next_deadline = min(self._brake_deadline)
        self._refresh_brake_status(i)

    def _refresh_brake_status(self, i: int) -> None:
        if self._brake_error[i]:
            status = BrakeStatus.ERROR
        elif self._brake_mech_engaged[i]:
            status = BrakeStatus.ENGAGED
        else:
            status = BrakeStatus.RELEASED
        if status != self._brake_status[i]:
            self._brake_status[i] = status
            self._brake_status_floats = None
            self._state_cache = None

    def _brake_transitions(self, now: float) -> None:
        """Complete the brake transitions that are due at ``now``."""
        for i, deadline in enumerate(self._brake_deadline):
            if deadline > now + 1e-12:
                continue
            self._brake_deadline[i] = math.inf
            if self._brake_demand_release[i]:
                if self._brake_fault[i]:
                    self._brake_error[i] = self._brake_fault_error[i]
                else:
                    self._brake_mech_engaged[i] = False
                    self._stuck[i] = 0.0
                    self._slipping[i] = 0.0
            else:
                self._brake_mech_engaged[i] = True
                self._brake_error[i] = False
                v = float(self._v[i])
                if abs(v) <= BRAKE_STICK_SPEED_RAD_S:
                    self._stuck[i], self._slipping[i] = 1.0, 0.0
                    self._v[i] = 0.0
                else:
                    self._stuck[i], self._slipping[i] = 0.0, 1.0
                    self._slip_dir[i] = math.copysign(1.0, v)
            self._refresh_brake_status(i)
        self._next_deadline = min(self._brake_deadline)

    # ------------------------------------------------------------------ dynamics
    def _implicit_coefficients(self, h: float) -> None:
        """Rebuild the coefficients of the vectorised joint laws for substep ``h``.

        The motor law becomes ``tau = bias - kp*qm - kdh*vm`` (+ integral), with
        ``bias = kp*q_ref + kd*v_ref + ff`` and ``kdh = kp*h + kd`` (the stiffness is
        evaluated at ``q + h*v``); its implicit coefficient is ``c = h*kd + h**2*kp``.
        """
        measured = ~self._blind  # a frozen encoder reading gives no feedback
        self._c_motor = np.where(measured, h * self._kd + h * h * self._kp, 0.0)
        self._bias = self._kp * self._qr + self._kd * self._vr + self._ff
        self._kdh = self._kp * h + self._kd
        self._c_friction0 = h * self._viscous + h * self._coulomb_gain
        self._h_coulomb_gain = h * self._coulomb_gain
        self._c_stop = h * LIMIT_STOP_DAMPING_NMS_PER_RAD + h * h * LIMIT_STOP_STIFFNESS_NM_PER_RAD
        # the substep and the Coulomb smoothing as arrays: numpy 2 multiplies an array by
        # an array ~2x faster than by a Python float (the same products)
        self._h_per_joint = np.full(self._n, h)
        self._inv_eps_per_joint = np.full(self._n, 1.0 / COULOMB_SMOOTHING_RAD_S)
        # what every step used to recompute from them (the same operations, once)
        self._integrating = bool(np.count_nonzero(self._ki))
        self._neg_coulomb = -self._coulomb
        # rotor + friction at zero velocity: the friction's implicit part is this less
        # h * coulomb_gain * tanh**2 (one operation per substep fewer)
        self._armature_c_f0 = self._armature + self._c_friction0
        self._sq_mean_denominator = self._substeps * self._kt * self._kt
        self._h = h

    def step(self, dt_s: float) -> None:
        """Advance the simulation by ``dt_s`` seconds in ``substeps_per_cycle`` substeps.

        :raises ValueError: for a non-positive or non-finite ``dt_s``.
        """
        if not dt_s > 0 or not math.isfinite(dt_s):
            raise ValueError(f"dt must be positive and finite, got {dt_s}")
        n_sub = self._substeps
        h = dt_s / n_sub
        if h != self._h:
            self._implicit_coefficients(h)
        model, data = self._model, self._data
        q, v = self._q, self._v
        kp, kdh, ki, bias = self._kp, self._kdh, self._ki, self._bias
        c_motor, c_stop = self._c_motor, self._c_stop
        c_f0, h_cg = self._c_friction0, self._h_coulomb_gain
        neg_coulomb, viscous = self._neg_coulomb, self._viscous
        lower, upper, effort, holding = self._lower, self._upper, self._effort, self._holding
        armature_base = self._armature
        integrating = self._integrating
        armature_c_f0 = self._armature_c_f0
        inv_eps, h_vec = self._inv_eps_per_joint, self._h_per_joint
        sq_sum = np.zeros(self._n)
        tau_motor = tau_f = c_f_tanh = c_lock = a = self._a
        # Whether any brake holds or slips: counted when the brakes change (a transition;
        # a breakaway or re-stick below sets them), not per substep. A flag left True
        # for an array gone all zero changes no result (it multiplies or adds zeros).
        any_stuck = bool(np.count_nonzero(self._stuck))
        any_slip = bool(np.count_nonzero(self._slipping))
        for k in range(n_sub):
            t_sub = self.time_s + k * h
            if t_sub >= self._next_deadline - 1e-12:
                self._brake_transitions(t_sub)
                any_stuck = bool(np.count_nonzero(self._stuck))
                any_slip = bool(np.count_nonzero(self._slipping))
            stuck, slipping = self._stuck, self._slipping
            if self._any_blind:
                qm = np.where(self._blind, self._q_stuck, q)
                vm = np.where(self._blind, 0.0, v)
            else:
                qm, vm = q, v
            # Joint controllers (explicit part at the predicted state q + h*v).
            tau_m = bias - kp * qm - kdh * vm
            if integrating:
                tau_m += ki * self._integral
            # Friction: viscous + smooth Coulomb, linearised around v.
            th = np.tanh(v * inv_eps)
            tau_f = neg_coulomb * th - viscous * v
            c_f_tanh = h_cg * (th * th)
            tau_other = tau_f
            c_other = armature_c_f0 - c_f_tanh
            # Joint-limit stops: spring-damper while the predicted position penetrates.
            q_pred = q + h_vec * v
            if np.count_nonzero((q_pred > upper) | (q_pred < lower)):
                pen = np.maximum(q_pred - upper, 0.0) + np.minimum(q_pred - lower, 0.0)
                inside = pen != 0.0
                tau_other = tau_other - (LIMIT_STOP_STIFFNESS_NM_PER_RAD * pen
                                         + LIMIT_STOP_DAMPING_NMS_PER_RAD * v * inside)
                c_other = c_other + c_stop * inside
            # Brakes: locked joints get a huge armature and no velocity; slipping ones
            # feel kinetic friction against their direction of motion.
            if any_slip:
                tau_other = tau_other - self._kinetic * self._slip_dir * slipping
            if any_stuck:
                v *= 1.0 - stuck
                c_lock = BRAKE_LOCK_ARMATURE_KGM2 * stuck
                c_other = c_other + c_lock
            else:
                c_lock = self._zeros
            cm = c_motor
            tm = tau_m
            applied = None  # tm - cm * a of the last solve, once computed
            for solve in range(_MAX_SOLVES):
                model.armature = c_other + cm
                a = pin.aba(model, data, q, v, tm + tau_other)
                applied = None
                if solve == _MAX_SOLVES - 1:
                    break
                applied = tm - cm * a
                sat = np.abs(applied) > effort
                redo = False
                if np.count_nonzero(sat):
                    # Saturated joints: an explicit torque at the limit, signed by the
                    # torque the implicit law would actually have applied.
                    tm = np.where(sat, np.copysign(effort, applied), tm)
                    cm = np.where(sat, 0.0, cm)
                    redo = True
                elif any_stuck:
                    # Breakaway is decided on the accelerations of the motor torques
                    # actually applied: a trial solve with an unsaturated stiff law
                    # loads the brakes of its neighbours with torques that never act.
                    slip = np.abs(c_lock * a) > holding
                    if np.count_nonzero(slip):
                        # Breakaway: slip towards where the locked joint was pushed.
                        self._slip_dir = np.where(slip, np.sign(a), self._slip_dir)
                        stuck = stuck * ~slip
                        slipping = slipping + slip
                        self._stuck, self._slipping = stuck, slipping
                        c_other = c_other - c_lock * slip
                        c_lock = c_lock * ~slip
                        tau_other = tau_other - self._kinetic * self._slip_dir * slip
                        any_slip = True
                        redo = True
                if not redo:
                    break
            tau_motor = tm - cm * a if applied is None else applied
            v += h_vec * a
            if any_slip:
                # A slipping brake sticks again when the joint's velocity reverses.
                restick = (slipping > 0.0) & (v * self._slip_dir <= 0.0)
                if np.count_nonzero(restick):
                    stuck = stuck + restick
                    self._stuck, self._slipping = stuck, slipping * ~restick
                    any_stuck = True
            if any_stuck:
                v *= 1.0 - stuck
            q += h_vec * v
            if integrating:
                err = self._sel_pos * (self._qr - qm) + self._sel_vel * (self._vr - vm)
                self._integral += h * err * (np.abs(tau_motor) < effort)
            sq_sum += tau_motor * tau_motor
        # Joint torque sensor (last substep): what the gearbox passes on to the link --
        # motor, friction and brake torque minus the rotor's inertial torque (the limit
        # stop acts on the link directly).
        c_f = c_f0 - c_f_tanh
        tau_sensor = tau_motor + tau_f - (c_f + armature_base + c_lock) * a
        if any_slip:
            tau_sensor -= self._kinetic * self._slip_dir * slipping
        self._tau_sensor = tau_sensor
        self._a = a * (1.0 - self._stuck)
        self._tau_motor = tau_motor
        self.time_s += dt_s
        if self.time_s >= self._next_deadline - 1e-12:
            self._brake_transitions(self.time_s)
        self._current_sq_mean = sq_sum / self._sq_mean_denominator  # n_sub * kt * kt
        self._update_measurements(dt_s)

    # ------------------------------------------------------------------ sensors
    def _alphas(self, dt: float) -> tuple[FloatArray, FloatArray, float, float, float]:
        cached = self._alpha_cache.get(dt)
        if cached is None:
            b = self._battery
            cached = (
                -np.expm1(-dt / self._tau_th),
                -np.expm1(-dt / self._tau_board),
                -math.expm1(-dt / b.pcb_time_constant_s),
                -math.expm1(-dt / b.heatsink_time_constant_s),
                -math.expm1(-dt / b.battery_time_constant_s),
            )
            if len(self._alpha_cache) > 16:
                self._alpha_cache.clear()
            self._alpha_cache[dt] = cached
        return cached

    def _open_circuit_voltage(self) -> float:
        b = self._battery
        return b.v_empty_V + (b.v_full_V - b.v_empty_V) * min(max(self._soc, 0.0), 1.0)

    def _update_measurements(self, dt: float) -> None:
        """Per-step sensor bookkeeping: deflection, thermal and battery models."""
        deflection = self._tau_sensor / self._stiffness
        if dt > 0:
            self._motor_velocity = self._v + (deflection - self._deflection) / dt
        else:
            self._motor_velocity = self._v.copy()
        self._deflection = deflection
        self._state_cache = None
        self._kin_valid = False
        self._wrench_cache.clear()
        if dt <= 0:
            return
        a_m, a_b, a_pcb, a_hs, a_bat = self._alphas(dt)
        i_sq = self._current_sq_mean
        copper = self._r_winding * i_sq
        self._t_motor += (self._ambient_per_joint + self._r_th * copper - self._t_motor) * a_m
        board = self._r_board * i_sq
        self._t_board += (self._ambient_per_joint + self._r_th_board * board - self._t_board) * a_b
        # Power board: the drives draw their mechanical power plus losses from the DC bus
        # (regeneration goes into braking resistors, so the bus power is floored at 0).
        b = self._battery
        # (sum of lists: numpy's .sum() costs ~2 µs on 18 joints here)
        p_drives = float(np.dot(self._tau_motor, self._v)) + (
            sum(copper.tolist()) + sum(board.tolist()))
        # Constant-power load on a source with resistance r: r*i**2 - v_oc*i + p = 0. Past
        # the maximum power point (v_oc**2 / 4r) the bus browns out at v_oc / 2.
        v_oc = self._open_circuit_voltage()
        r = b.internal_resistance_ohm + b.harness_resistance_ohm
        p = max(p_drives, 0.0)
        disc = v_oc * v_oc - 4.0 * r * p
        i_drives = 2.0 * p / (v_oc + math.sqrt(disc)) if disc > 0.0 else v_oc / (2.0 * r)
        current = (i_drives + b.quiescent_current_A
                   + b.enabled_drive_current_A * int(np.count_nonzero(self._enabled)))
        self._load_current = current
        self._soc -= current * dt / (3600.0 * b.capacity_Ah)
        self._v_batt = self._open_circuit_voltage() - b.internal_resistance_ohm * current
        self._v_load = self._v_batt - b.harness_resistance_ohm * current
        amb = self._ambient
        self._t_pcb = _first_order(
            a_pcb, self._t_pcb, amb + b.pcb_thermal_resistance_K_per_W * b.pcb_power_W
        )
        self._t_heatsink = _first_order(
            a_hs, self._t_heatsink,
            amb + b.heatsink_thermal_resistance_K_per_W * b.heatsink_resistance_ohm * current**2,
        )
        self._t_battery = _first_order(
            a_bat, self._t_battery,
            amb + b.battery_thermal_resistance_K_per_W * b.internal_resistance_ohm * current**2,
        )

    def measurement_arrays(self) -> tuple[FloatArray, ...]:
        """What every joint's drive measures now, as arrays over the joints (the fields
        of :class:`JointState` in order, the brake status as floats): link position,
        motor position, link velocity, motor velocity, torque, current, motor
        temperature, board temperature, brake status."""
        q = np.where(self._encoder_fault, self._q_stuck, self._q) if self._any_encoder_fault \
            else self._q
        v = np.where(self._encoder_fault, 0.0, self._v) if self._any_encoder_fault else self._v
        return (
            q,
            self._q + self._deflection,
            v,
            self._motor_velocity,
            self._tau_sensor,
            self._tau_motor / self._kt,
            self._t_motor + self._temp_offset,
            self._t_board,
            self._brake_status_array(),
        )

    def _brake_status_array(self) -> FloatArray:
        floats = self._brake_status_floats
        if floats is None:
            floats = self._brake_status_floats = np.array(self._brake_status, dtype=float)
            floats.flags.writeable = False  # shared by every measurement until it changes
        return floats

    def _build_states(self) -> list[JointState]:
        columns = [a.tolist() for a in self.measurement_arrays()[:8]]
        return [JointState(*row) for row in zip(*columns, self._brake_status, strict=True)]

    def joint_state(self, joint_id: int) -> JointState:
        """What the joint's drive measures now.

        :raises KeyError: for an unknown joint id.
        """
        i = self._joint_index(joint_id)
        states = self._state_cache
        if states is None:
            states = self._state_cache = self._build_states()
        return states[i]

    def joint_states(self) -> dict[int, JointState]:
        """All joints' measurements, by joint id (cheaper than 18 separate calls)."""
        states = self._state_cache
        if states is None:
            states = self._state_cache = self._build_states()
        return {jid: states[i] for jid, i in self._index.items()}

    def true_position(self, joint_id: int) -> float:
        """The simulated (not measured) link position: for tests and visualisation.

        :raises KeyError: for an unknown joint id.
        """
        return float(self._q[self._joint_index(joint_id)])

    def wrist_wrench(self, arm: int) -> tuple[float, float, float, float, float, float]:
        """Reading of the arm's wrist FT sensor in the sensor frame.

        The wrench the tool exerts on the sensor (force x, y, z in N, torque x, y, z in
        Nm about the sensor origin): its weight plus its inertial load. At rest the force
        is the tool's weight, pointing down in the world.

        :raises KeyError: if the arm has no ``arm{a}_ft_sensor`` frame.
        """
        cached = self._wrench_cache.get(arm)
        if cached is not None:
            return cached
        try:
            fid, inertia = self._ft_frames[arm]
        except KeyError:
            raise KeyError(f"no wrist FT sensor frame for arm {arm}") from None
        model, data = self._model, self._kin_data
        if not self._kin_valid:
            pin.forwardKinematics(model, data, self._q, self._v, self._a)
            self._kin_valid = True
        placement = pin.updateFramePlacement(model, data, fid)
        vel = pin.getFrameVelocity(model, data, fid, pin.LOCAL)
        # minus gravity in the sensor frame: the world's (-g, 0) moved into it (a pure
        # linear motion: R^T (-g), what rotation.T @ -g gives, in pinocchio's C++; the
        # same bits at half the cost of the numpy spelling)
        acc_minus_g = (pin.getFrameAcceleration(model, data, fid, pin.LOCAL)
                       + placement.actInv(self._minus_gravity))
        needed = inertia * acc_minus_g + vel.cross(inertia * vel)
        f = (-needed.vector).tolist()  # force x, y, z, torque x, y, z
        result = (f[0], f[1], f[2], f[3], f[4], f[5])
        self._wrench_cache[arm] = result
        return result

    def imu(self) -> ImuState:
        """Reading of the base IMU (the base is fixed: no rotation, specific force = -g)."""
        return ImuState(
            angular_rate_rad_s=(0.0, 0.0, 0.0),
            acceleration_m_s2=self._imu_specific_force,
            orientation_wxyz=self._imu_orientation,
            temperature_degC=self._ambient + 0.5 * (self._t_pcb - self._ambient),
        )

    def power(self) -> PowerState:
        """Reading of the power board: battery and load voltage, load current, temperatures."""
        return PowerState(
            battery_voltage_V=self._v_batt,
            load_voltage_V=self._v_load,
            load_current_A=self._load_current,
            pcb_temperature_degC=self._t_pcb,
            heatsink_temperature_degC=self._t_heatsink,
            battery_temperature_degC=self._t_battery,
        )

    def gravity_torques(self) -> dict[int, float]:
        """Gravity torque of each joint at the current (true) configuration, in Nm.

        What a motor must apply to hold the robot still: a convenience for tests and
        scripted scenarios (a controller should use its own model).
        """
        g = pin.computeGeneralizedGravity(self._model, self._kin_data, self._q)
        self._kin_valid = False
        return {jid: float(g[i]) for jid, i in self._index.items()}


# ---------------------------------------------------------------------- config loading
def physics_from_config(
    config_path: str | Path, initial_positions: Mapping[int, float] | None = None
) -> RobotPhysics:
    """Build :class:`RobotPhysics` from ``configs/marm.yaml``
    (:meth:`PhysicsOptions.from_config <slave_emulators.physics_setup.PhysicsOptions>`).

    :raises ValueError: on a malformed config.
    :raises OSError: if the config or URDF cannot be read.
    """
    return RobotPhysics.from_options(PhysicsOptions.from_config(config_path),
                                     initial_positions)
