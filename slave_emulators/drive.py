"""Emulated MARM joint drive: CiA 402 device control over the shared physics.

Theory of operation
-------------------
The drive maps its object dictionary onto one joint of :class:`RobotPhysics`:

* **Device control** (:mod:`slave_emulators.cia402`): every write of the controlword
  (0x6040), by SDO or RPDO alike, runs the state machine at once and refreshes the
  statusword (0x6041). Only OPERATION ENABLED powers the motor. QUICK STOP ACTIVE holds
  the position where it was entered and engages the brake; every other state has the
  power stage off and the brake engaged. Entering FAULT REACTION ACTIVE / FAULT or leaving
  OPERATION ENABLED drops the brake-release demand, so the master has to release again.
  A fault reset (rising edge of controlword bit 7) clears the latched fault bits and
  sends the "error reset" EMCY -- in FAULT (transition 15) and also in any other state,
  where it acknowledges an error latched without a fault reaction (a refused RPDO gain:
  PARAMS_OUT_OF_RANGE); a fault still present faults the drive again at the next
  measurement.
* **Modes**: 0x6060 = -1 takes the MARM control mode of 0x2000 and the references of
  0x2003 (rad, rad/s, Nm); 8/9/10 (CSP/CSV/CST) take 0x607A (µrad), 0x60FF (µrad/s),
  0x6071 (‰ of 0x6076). 0x60B2 (‰) is a torque feed-forward in every mode. Gains are
  0x2002:1..5. Changing 0x6060 or the joint limits 0x2010 in OPERATION ENABLED aborts
  with 0x08000022; a mode other than -1/8/9/10 or a control mode that is not one of the
  six aborts with 0x06090030.
* **References** are checked when written against 0x2010 (position in [min, max],
  |velocity| <= max, |torque| <= max, finite). A rejected reference sets fault bit 0/1/2
  and is not applied: the drive keeps the last accepted one (reported in 0x2009).
* **Brake**: 0x2006 (1 release, 2 engage; 0 no change) or 0x60FE:1 bit 0 (1 = engaged,
  when enabled by the mask 0x60FE:2) set the demand; it is honoured only in OPERATION
  ENABLED. The status 0x2007 comes from the physics (release/engage times in simulated
  time). A brake that is still not released ``brake_release_time + 50 ms`` after the
  release sets fault bit 3 and sends EMCY 0x7121 (once per release).
* **Measurements** (after every physics step): 0x2004 (calibration 0x2011 applied),
  0x6064/0x606C (µrad, µrad/s), 0x6077 (‰), 0x2007, 0x2001, 0x6061, 0x2005 and the
  statusword. Faults: link encoder (bit 8, FAULT, EMCY 0x7305), over-temperature
  (warning bit 10 above 0x2010:6, statusword bit 7; error bit 11 + FAULT + EMCY 0x4310
  above 0x2010:7), joint outside its limits (bit 7, statusword bit 11).
* **Master loss** (realtime emulator only): when the SYNC stops for more than 100 ms while
  operation is enabled (and a SYNC was seen since it was enabled), or when the heartbeat
  consumer 0x1016:1 (producer node id in bits 16-23, time in ms in bits 0-15) has seen
  the producer's heartbeat and then none for longer than its time while operation is
  enabled, 0x6007 decides: 0 nothing, 1 fault (EMCY 0x8130), 2 disable voltage, 3 quick
  stop (the default; leaving OPERATION ENABLED engages the brake).

The joint limits 0x2010:1..5 and the drive info 0x2012 are commissioned from the URDF and
the actuator table at construction: they are the node's factory values (its defaults),
which stored parameters override.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from typing import Any

from . import emcy as codes
from .cia402 import Command, DeviceControl, State402, Transition
from .nmt import NmtState
from .od_store import AbortCode, Key, SdoAbort, Value, WriteSource
from .physics import ActuatorParams, BrakeStatus, ControlMode, JointCommand, RobotPhysics
from .slave import Slave

# Fault bits (0x2005).
FB_POSITION_REF = 1 << 0
FB_VELOCITY_REF = 1 << 1
FB_TORQUE_REF = 1 << 2
FB_HARDWARE = 1 << 3
FB_PARAMETER = 1 << 4
FB_OUT_OF_LIMITS = 1 << 7
FB_LINK_ENCODER = 1 << 8
FB_TEMPERATURE_WARNING = 1 << 10
FB_TEMPERATURE_ERROR = 1 << 11

MODE_MARM = -1
MODE_CSP = 8
MODE_CSV = 9
MODE_CST = 10
SUPPORTED_MODES = frozenset({MODE_MARM, MODE_CSP, MODE_CSV, MODE_CST})
VALID_CONTROL_MODES = frozenset(int(m) for m in ControlMode)

#: Master considered lost after this long without SYNC (realtime emulator).
MASTER_LOSS_TIMEOUT_S = 0.1
#: Extra time before a brake that did not release is reported.
BRAKE_FAILURE_MARGIN_S = 0.05
#: Target reached: position within this (rad), velocity within this (rad/s).
TARGET_POSITION_WINDOW_RAD = 0.01
TARGET_VELOCITY_WINDOW_RAD_S = 0.05
#: Gains the drive uses to hold the position in QUICK STOP ACTIVE.
QUICK_STOP_GAINS = (200.0, 0.0, 10.0, 0.0, 0.0)

_INT32 = (-(2**31), 2**31 - 1)
_INT16 = (-(2**15), 2**15 - 1)

# Object keys.
CONTROLWORD = (0x6040, 0)
STATUSWORD = (0x6041, 0)
MODES = (0x6060, 0)
MODES_DISPLAY = (0x6061, 0)
CONTROL_MODE = (0x2000, 0)
CONTROL_MODE_ACTUAL = (0x2001, 0)
GAINS = tuple((0x2002, s) for s in range(1, 6))
REF_POSITION, REF_VELOCITY, REF_TORQUE = (0x2003, 1), (0x2003, 2), (0x2003, 3)
MEAS = tuple((0x2004, s) for s in range(1, 9))
FAULT_BITS = (0x2005, 0)
BRAKE_COMMAND = (0x2006, 0)
BRAKE_STATUS = (0x2007, 0)
FEEDBACK = tuple((0x2009, s) for s in range(1, 4))
LIMITS = tuple((0x2010, s) for s in range(1, 8))
CAL_ENCODER_OFFSET, CAL_TORQUE_GAIN, CAL_TORQUE_OFFSET, CAL_TEMP_OFFSET = (
    (0x2011, 1),
    (0x2011, 2),
    (0x2011, 3),
    (0x2011, 4),
)
TARGET_POSITION, TARGET_VELOCITY, TARGET_TORQUE = (0x607A, 0), (0x60FF, 0), (0x6071, 0)
TORQUE_OFFSET = (0x60B2, 0)
RATED_TORQUE = (0x6076, 0)
POSITION_ACTUAL, VELOCITY_ACTUAL, TORQUE_ACTUAL = (0x6064, 0), (0x606C, 0), (0x6077, 0)
DIGITAL_OUTPUTS, DIGITAL_MASK = (0x60FE, 1), (0x60FE, 2)
ABORT_OPTION = (0x6007, 0)
HEARTBEAT_CONSUMER = (0x1016, 1)



def _entry(key: tuple[int, int], bits: int) -> int:
    return key[0] << 16 | key[1] << 8 | bits


#: The drive's PDOs on a classical CAN bus (docs/object-dictionary.md): what the master
#: needs every cycle in 4 x 8 bytes each way, at the CiA 301 COB-IDs of PDOs 1-4. Left
#: to SDO: the temperatures and reference feedbacks (TPDO), gain 5 and the LED (RPDO).
CLASSICAL_TPDOS = (
    [_entry(STATUSWORD, 16), _entry(CONTROL_MODE_ACTUAL, 8), _entry(BRAKE_STATUS, 8),
     _entry(MEAS[0], 32)],
    [_entry(MEAS[2], 32), _entry(MEAS[4], 32)],
    [_entry(MEAS[1], 32), _entry(MEAS[3], 32)],
    [_entry(MEAS[5], 32), _entry(FAULT_BITS, 16), _entry((0x1001, 0), 8),
     _entry(MODES_DISPLAY, 8)],
)
CLASSICAL_RPDOS = (
    [_entry(CONTROLWORD, 16), _entry(CONTROL_MODE, 8), _entry(BRAKE_COMMAND, 8),
     _entry(REF_POSITION, 32)],
    [_entry(REF_VELOCITY, 32), _entry(REF_TORQUE, 32)],
    [_entry(GAINS[0], 32), _entry(GAINS[1], 32)],
    [_entry(GAINS[2], 32), _entry(GAINS[3], 32)],
)

_MODE_OF_CIA = {
    MODE_CSP: ControlMode.POSITION,
    MODE_CSV: ControlMode.VELOCITY,
    MODE_CST: ControlMode.TORQUE,
}
_CONTROL_MODES = {int(m): m for m in ControlMode}
_IDLE = ControlMode.IDLE
_OPERATION_ENABLED = State402.OPERATION_ENABLED
_QUICK_STOP_ACTIVE = State402.QUICK_STOP_ACTIVE
_OFF_COMMAND = JointCommand()


def _f32(value: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", value))[0])


def _clamp_int(value: float, bounds: tuple[int, int]) -> int:
    """``value`` rounded and clamped to ``bounds``; 0 if it is not finite."""
    low, high = bounds
    if low <= value <= high:
        return round(value)
    if not math.isfinite(value):
        return 0
    return low if value < low else high


class DriveSlave(Slave):
    """One joint drive (node id = joint id).

    :param physics: the emulator's shared physics.
    :param actuator: the joint's actuator parameters (drive info 0x2012); optional.
    :param brake_release_time_s: nominal release time (for the brake failure check).
    :param kwargs: passed to :class:`~slave_emulators.slave.Slave`.
    """

    device_class = "drive"

    def __init__(
        self,
        spec: Any,
        *,
        physics: RobotPhysics,
        actuator: ActuatorParams | None = None,
        brake_release_time_s: float = 0.06,
        **kwargs: Any,
    ) -> None:
        super().__init__(spec, **kwargs)
        self.physics = physics
        self.joint_id = spec.node_id
        self.device = DeviceControl()
        self._brake_release_time_s = brake_release_time_s
        self._commission(actuator)
        self._install_drive_objects()
        self._hold_position = 0.0
        self._release_started_s: float | None = None
        self._control_key: tuple[Any, ...] | None = None
        self._rated_raw: Value | None = None
        self._rated_Nm = 0.001
        #: when the consumed producer's (0x1016:1) last heartbeat came (None: none yet)
        self._producer_heartbeat_at: float | None = None
        self._clear_application_state()

    def _clear_application_state(self) -> None:
        # slave_emulators.drive_bank does the cyclic part of control(), measure() and
        # _on_marm_reference() for all drives on arrays, from a snapshot of these: new
        # state they depend on goes into DriveBank._take_snapshot as well (the random
        # scenario of test_fast_paths compares the two bit for bit).
        self._fault_bits = 0  # latched and live fault bits (3-15)
        self._rejected = [0, 0]  # reference bits 0-2 per source: MARM, CiA 402
        self._brake_release = False
        self._release_started_s = None
        self._brake_failure_reported = False
        self._control_key = None
        self._accepted = [0.0, 0.0, 0.0]  # MARM refs: rad, rad/s, Nm
        self._targets = [0.0, 0.0, 0.0]  # CSP rad, CSV rad/s, CST Nm
        self._sync_seen_enabled = False

    def classical_pdo_layout(self, *, receive: bool) -> list[list[int]] | None:
        """:data:`CLASSICAL_RPDOS` / :data:`CLASSICAL_TPDOS`."""
        return [list(e) for e in (CLASSICAL_RPDOS if receive else CLASSICAL_TPDOS)]

    # ------------------------------------------------------------------ set-up
    def _commission(self, actuator: ActuatorParams | None) -> None:
        store = self.store
        jid = self.joint_id
        low, high = self.physics.position_limits(jid)
        torque_max = self.physics.effort_limit(jid)
        factory: dict[Key, float] = {
            LIMITS[0]: low,
            LIMITS[1]: high,
            LIMITS[2]: self.physics.velocity_limit(jid),
            LIMITS[3]: torque_max,
        }
        if actuator is not None:
            factory[LIMITS[4]] = torque_max / actuator.torque_constant_Nm_per_A
            factory[(0x2012, 1)] = actuator.gear_ratio_motor_rad_per_link_rad
            factory[(0x2012, 2)] = actuator.torque_constant_Nm_per_A
            factory[(0x2012, 3)] = actuator.brake_holding_Nm
        for key, value in factory.items():
            if key in store:
                store.set_factory_default(key, value)

    def _install_drive_objects(self) -> None:
        store = self.store
        store.add_validator(CONTROL_MODE, self._check_control_mode)
        store.add_validator(MODES, self._check_modes_of_operation)
        for key in LIMITS:
            store.add_validator(key, self._limit_validator(key))
        for key in GAINS:
            store.add_validator(key, self._check_finite)
        # All of them repeatable: writing the same value again changes nothing unless
        # the drive's state changed since, and every state change calls
        # invalidate_rpdo_cache() (_after_transition; a new controlword edge memory).
        self.add_hook(CONTROLWORD, self._on_controlword, repeatable=True)
        for key in (REF_POSITION, REF_VELOCITY, REF_TORQUE):
            self.add_hook(key, self._on_marm_reference, repeatable=True)
        for key in (TARGET_POSITION, TARGET_VELOCITY, TARGET_TORQUE):
            self.add_hook(key, self._on_cia_target, repeatable=True)
        self.add_hook(BRAKE_COMMAND, self._on_brake_command, repeatable=True)
        self.add_hook(DIGITAL_OUTPUTS, self._on_digital_outputs, repeatable=True)

    @staticmethod
    def _check_control_mode(value: Value) -> None:
        if int(value) not in VALID_CONTROL_MODES:
            raise SdoAbort(AbortCode.VALUE_RANGE_EXCEEDED, f"control mode 0x{int(value):02X}")

    def _check_modes_of_operation(self, value: Value) -> None:
        if int(value) not in SUPPORTED_MODES:
            raise SdoAbort(AbortCode.VALUE_RANGE_EXCEEDED, f"mode of operation {value!r}")
        if self.device.operation_enabled and value != self.store.get(MODES):
            raise SdoAbort(AbortCode.CANNOT_TRANSFER_DEVICE_STATE, "mode change while enabled")

    def _limit_validator(self, key: Key) -> Callable[[Value], None]:
        def check(value: Value) -> None:
            number = float(value)
            if not math.isfinite(number):
                raise SdoAbort(AbortCode.VALUE_RANGE_EXCEEDED, "limit must be finite")
            if self.device.operation_enabled and value != self.store.get(key):
                raise SdoAbort(
                    AbortCode.CANNOT_TRANSFER_DEVICE_STATE, "joint limits change while enabled"
                )
            if key == LIMITS[0] and number > float(self.store.get(LIMITS[1])):
                raise SdoAbort(AbortCode.VALUE_TOO_HIGH, "position_min above position_max")
            if key == LIMITS[1] and number < float(self.store.get(LIMITS[0])):
                raise SdoAbort(AbortCode.VALUE_TOO_LOW, "position_max below position_min")

        return check

    @staticmethod
    def _check_finite(value: Value) -> None:
        if not math.isfinite(float(value)):
            raise SdoAbort(AbortCode.VALUE_RANGE_EXCEEDED, "gain must be finite")

    # ------------------------------------------------------------------ application
    def application_reset(self) -> None:
        """Power-on state: NOT READY -> SWITCH ON DISABLED, brake engaged, no references."""
        self.device.reset()
        self._clear_application_state()
        self.device.initialised()
        self.control()
        self.measure()

    def on_nmt_state_changed(self, old: NmtState, new: NmtState) -> None:
        """NMT STOPPED while enabled is a lost connection (0x6007 reaction)."""
        if new is NmtState.STOPPED and self.device.operation_enabled:
            self.master_lost()

    # ------------------------------------------------------------------ hooks
    def _on_controlword(self, key: Key, value: Value, source: WriteSource) -> None:
        word = int(value)
        if word != self.device.last_controlword:
            # the edge detection's memory changes: the same word again may act differently
            self.invalidate_rpdo_cache()
        reset_edge = bool(word & 0x80 and not self.device.last_controlword & 0x80)
        transition = self.device.on_controlword(word)
        if transition is not None:
            self._after_transition(transition)
        elif reset_edge:
            # a fault reset outside FAULT (no transition) still acknowledges the errors
            # the drive latched without faulting: a gain or reference it refused
            self._acknowledge_faults()
        self._refresh_statusword()

    def _after_transition(self, transition: Transition) -> None:
        self.invalidate_rpdo_cache()
        new = transition.new
        if transition.old is State402.OPERATION_ENABLED:
            self._brake_release = False
            self._sync_seen_enabled = False
        if new is State402.QUICK_STOP_ACTIVE:
            self._hold_position = self._physical_position()
        if transition.command is Command.FAULT_RESET:
            self._acknowledge_faults()
        if new is not State402.OPERATION_ENABLED:
            self._brake_release = False

    def _acknowledge_faults(self) -> None:
        """A fault reset: clear the latched fault bits (a cause still present sets its
        bit again at the next measurement) and send the "error reset" EMCY."""
        self._fault_bits &= ~(FB_HARDWARE | FB_PARAMETER | FB_LINK_ENCODER | FB_TEMPERATURE_ERROR)
        self._rejected = [0, 0]
        self._publish_fault_bits()
        self.emcy.reset()

    def _reference_ok(self, kind: int, value: float) -> bool:
        if not math.isfinite(value):
            return False
        limits = self.store.values
        if kind == 0:
            return float(limits[LIMITS[0]]) <= value <= float(limits[LIMITS[1]])
        if kind == 1:
            return abs(value) <= float(limits[LIMITS[2]])
        return abs(value) <= float(limits[LIMITS[3]])

    def _accept(self, source: int, kind: int, value: float) -> bool:
        """Check a reference of ``source`` (0 MARM 0x2003, 1 CiA 402 targets)."""
        bit = 1 << kind
        accepted = self._reference_ok(kind, value)
        if accepted:
            self._rejected[source] &= ~bit
        else:
            self._rejected[source] |= bit
        self._publish_fault_bits()
        return accepted

    def _publish_fault_bits(self) -> int:
        """0x2005: the latched/live bits plus the reference bits of the active source."""
        source = 0 if int(self.store.values[MODES]) == MODE_MARM else 1
        bits = (self._fault_bits & ~0x7) | self._rejected[source]
        self.store.set(FAULT_BITS, bits)
        return bits

    def _on_marm_reference(self, key: Key, value: Value, source: WriteSource) -> None:
        # _accept(0, kind, number) inlined: this runs for 3 objects x 18 drives per cycle
        kind = key[1] - 1
        number = float(value)
        values = self.store.values
        if kind == 0:
            number -= float(values[CAL_ENCODER_OFFSET])
            accepted = float(values[LIMITS[0]]) <= number <= float(values[LIMITS[1]])
        elif kind == 1:
            accepted = abs(number) <= float(values[LIMITS[2]])
        else:
            accepted = abs(number) <= float(values[LIMITS[3]])
        rejected = self._rejected
        if accepted and math.isfinite(number):
            rejected[0] &= ~(1 << kind)
            self._accepted[kind] = number
        else:
            rejected[0] |= 1 << kind
        source_bits = rejected[0] if int(values[MODES]) == MODE_MARM else rejected[1]
        values[FAULT_BITS] = (self._fault_bits & ~0x7) | source_bits

    def _on_cia_target(self, key: Key, value: Value, source: WriteSource) -> None:
        if key == TARGET_POSITION:
            kind, number = 0, int(value) * 1e-6 - float(self.store.values[CAL_ENCODER_OFFSET])
        elif key == TARGET_VELOCITY:
            kind, number = 1, int(value) * 1e-6
        else:
            kind, number = 2, int(value) * self._rated_torque_Nm() / 1000.0
        if self._accept(1, kind, number):
            self._targets[kind] = number

    def _on_brake_command(self, key: Key, value: Value, source: WriteSource) -> None:
        command = int(value)
        if command == 1:
            self._demand_brake(release=True)
        elif command == 2:
            self._demand_brake(release=False)

    def _on_digital_outputs(self, key: Key, value: Value, source: WriteSource) -> None:
        if int(self.store.values[DIGITAL_MASK]) & 1:
            self._demand_brake(release=not int(value) & 1)

    def _demand_brake(self, *, release: bool) -> None:
        if release and not self.device.operation_enabled:
            return  # a drive that is not enabled keeps its brake engaged
        if release and not self._brake_release:
            self._release_started_s = None
            self._brake_failure_reported = False
        self._brake_release = release

    def on_pdo_value_rejected(self, key: Key, code: int) -> None:
        """An RPDO value the object refuses: fault bit 4 (parameter out of range)."""
        self._fault_bits |= FB_PARAMETER
        self._publish_fault_bits()

    # ------------------------------------------------------------------ helpers
    def _rated_torque_Nm(self) -> float:
        raw = self.store.values[RATED_TORQUE]
        if raw is not self._rated_raw:  # a constant (ro): recomputed only if replaced
            self._rated_raw = raw
            self._rated_Nm = max(int(raw), 1) / 1000.0
        return self._rated_Nm

    def _physical_position(self) -> float:
        """The last measured link position without the encoder offset (no physics call:
        hooks run outside the physics lock)."""
        values = self.store.values
        return float(values[MEAS[0]]) - float(values[CAL_ENCODER_OFFSET])

    def _fault(self, code: int, register: int, bit: int) -> None:
        """Latch ``bit``, report ``code`` and go to FAULT."""
        first = not self._fault_bits & bit
        self._fault_bits |= bit
        self._publish_fault_bits()
        transitions = self.device.fault()
        for transition in transitions:
            self._after_transition(transition)
        if first or transitions:
            self.emcy.report(code, register)
        self._refresh_statusword()

    def _refresh_statusword(
        self,
        mode: ControlMode | None = None,
        references: tuple[float, float, float] | None = None,
    ) -> None:
        """Recompute 0x2005 and the statusword (``mode``/``references``: the active mode
        and references if the caller has them at hand)."""
        bits = self._publish_fault_bits()
        warning = bool(bits & FB_TEMPERATURE_WARNING)
        limit = bool(bits & (FB_POSITION_REF | FB_VELOCITY_REF | FB_TORQUE_REF | FB_OUT_OF_LIMITS))
        word = self.device.statusword(
            warning=warning,
            target_reached=self._target_reached(mode, references),
            internal_limit=limit,
        )
        self.store.values[STATUSWORD] = word

    def _target_reached(
        self,
        mode: ControlMode | None = None,
        references: tuple[float, float, float] | None = None,
    ) -> bool:
        if self.device.state is not _OPERATION_ENABLED:
            return False
        if mode is None:
            mode = self._active_mode()
        values = self.store.values
        position = float(values[MEAS[0]]) - float(values[CAL_ENCODER_OFFSET])
        velocity = float(values[MEAS[2]])
        pos_ref, vel_ref, _ = references if references is not None else self._references()
        if mode in (ControlMode.POSITION, ControlMode.IMPEDANCE):
            return (
                abs(pos_ref - position) < TARGET_POSITION_WINDOW_RAD
                and abs(vel_ref - velocity) < TARGET_VELOCITY_WINDOW_RAD_S
            )
        if mode == ControlMode.VELOCITY:
            return abs(vel_ref - velocity) < TARGET_VELOCITY_WINDOW_RAD_S
        return True

    def _active_mode(self) -> ControlMode:
        values = self.store.values
        op = int(values[MODES])
        if op == MODE_MARM:
            return _CONTROL_MODES.get(int(values[CONTROL_MODE]), _IDLE)
        return _MODE_OF_CIA.get(op, _IDLE)

    def _references(self) -> tuple[float, float, float]:
        """Accepted (position, velocity, torque) of the active mode, physical units."""
        values = self.store.values
        op = int(values[MODES])
        offset = int(values[TORQUE_OFFSET]) * self._rated_torque_Nm() / 1000.0
        if op == MODE_MARM:
            return self._accepted[0], self._accepted[1], self._accepted[2] + offset
        if op == MODE_CSP:
            return self._targets[0], 0.0, offset
        if op == MODE_CSV:
            return 0.0, self._targets[1], offset
        return 0.0, 0.0, self._targets[2] + offset

    # ------------------------------------------------------------------ cycle
    def control(self) -> None:
        """Hand the demand to the physics (before each physics step)."""
        state = self.device.state
        if state is _OPERATION_ENABLED:
            values = self.store.values
            # everything the command depends on, as stored (cheap to compare)
            key: tuple[Any, ...] = (
                values[MODES],
                values[CONTROL_MODE],
                values[GAINS[0]],
                values[GAINS[1]],
                values[GAINS[2]],
                values[GAINS[3]],
                values[GAINS[4]],
                values[TORQUE_OFFSET],
                values[RATED_TORQUE],
                *self._accepted,
                *self._targets,
                self._brake_release,
            )
        elif state is _QUICK_STOP_ACTIVE:
            key = (_QUICK_STOP_ACTIVE, self._hold_position)
        else:
            key = ()
        if key != self._control_key:
            if state is _OPERATION_ENABLED:
                pos, vel, tor = self._references()
                command = JointCommand(
                    enabled=True,
                    mode=self._active_mode(),
                    gains=(
                        float(values[GAINS[0]]),
                        float(values[GAINS[1]]),
                        float(values[GAINS[2]]),
                        float(values[GAINS[3]]),
                        float(values[GAINS[4]]),
                    ),
                    position_ref_rad=pos,
                    velocity_ref_rad_s=vel,
                    torque_ref_Nm=tor,
                    brake_release=self._brake_release,
                )
            elif state is _QUICK_STOP_ACTIVE:
                command = JointCommand(
                    enabled=True,
                    mode=ControlMode.POSITION,
                    gains=QUICK_STOP_GAINS,
                    position_ref_rad=self._hold_position,
                    brake_release=False,
                )
            else:
                command = _OFF_COMMAND
            try:
                self.physics.set_command(self.joint_id, command)  # a no-op if unchanged
            except ValueError:
                self._control_key = None
                self.on_pdo_value_rejected(MODES, AbortCode.VALUE_RANGE_EXCEEDED)
                return
            self._control_key = key
        if state is _OPERATION_ENABLED and self._brake_release and self._release_started_s is None:
            self._release_started_s = self.physics.time_s

    def measure(self) -> None:
        """Read the joint back into the objects and check for faults (after each step)."""
        js = self.physics.joint_state(self.joint_id)
        values = self.store.values
        encoder_offset = float(values[CAL_ENCODER_OFFSET])
        gain = float(values[CAL_TORQUE_GAIN])
        torque = gain * js.torque_Nm + float(values[CAL_TORQUE_OFFSET])
        motor_temperature = js.motor_temperature_degC + int(values[CAL_TEMP_OFFSET]) / 100.0
        link_position = js.link_position_rad
        link_velocity = js.link_velocity_rad_s
        position = link_position + encoder_offset
        values[MEAS[0]] = position
        values[MEAS[1]] = js.motor_position_rad + encoder_offset
        values[MEAS[2]] = link_velocity
        values[MEAS[3]] = js.motor_velocity_rad_s
        values[MEAS[4]] = torque
        values[MEAS[5]] = js.current_A
        values[MEAS[6]] = motor_temperature
        values[MEAS[7]] = js.board_temperature_degC
        values[POSITION_ACTUAL] = _clamp_int(position * 1e6, _INT32)
        values[VELOCITY_ACTUAL] = _clamp_int(link_velocity * 1e6, _INT32)
        values[TORQUE_ACTUAL] = _clamp_int(torque / self._rated_torque_Nm() * 1000.0, _INT16)
        brake_status = js.brake_status
        values[BRAKE_STATUS] = int(brake_status)
        mode = self._active_mode()
        values[CONTROL_MODE_ACTUAL] = int(mode) if self.device.state is _OPERATION_ENABLED else 0
        values[MODES_DISPLAY] = int(values[MODES])
        references = self._references()
        pos_ref, vel_ref, tor_ref = references
        values[FEEDBACK[0]] = pos_ref + encoder_offset
        values[FEEDBACK[1]] = vel_ref
        values[FEEDBACK[2]] = tor_ref

        bits = self._fault_bits
        if float(values[LIMITS[0]]) <= link_position <= float(values[LIMITS[1]]):
            bits &= ~FB_OUT_OF_LIMITS
        else:
            bits |= FB_OUT_OF_LIMITS
        if motor_temperature > float(values[LIMITS[5]]):
            bits |= FB_TEMPERATURE_WARNING
        else:
            bits &= ~FB_TEMPERATURE_WARNING
        self._fault_bits = bits
        physics = self.physics
        if physics.encoder_fault(self.joint_id) and (
            not self.device.faulted or not bits & FB_LINK_ENCODER
        ):
            self._fault(codes.ENCODER, codes.MANUFACTURER, FB_LINK_ENCODER)
        too_hot = motor_temperature > float(values[LIMITS[6]])
        if too_hot and (not self.device.faulted or not self._fault_bits & FB_TEMPERATURE_ERROR):
            self._fault(codes.TEMPERATURE_DRIVE, codes.TEMPERATURE, FB_TEMPERATURE_ERROR)
        self._check_brake(brake_status)
        self._refresh_statusword(mode, references)

    def _check_brake(self, status: BrakeStatus) -> None:
        """Fault bit 3 + EMCY 0x7121 while a demanded release does not happen in time."""
        if not self._brake_release or status == BrakeStatus.RELEASED:
            self._fault_bits &= ~FB_HARDWARE
            if not self._brake_release:
                self._release_started_s = None
            return
        started = self._release_started_s
        if started is None:
            return
        limit = self._brake_release_time_s + BRAKE_FAILURE_MARGIN_S
        if self.physics.time_s - started > limit:
            self._fault_bits |= FB_HARDWARE
            if not self._brake_failure_reported:
                self._brake_failure_reported = True
                self.emcy.report(codes.BRAKE, codes.GENERIC)

    def on_sync(self) -> None:
        """Arm the master-loss watchdog once a SYNC is seen while enabled."""
        if self.device.operation_enabled:
            self._sync_seen_enabled = True

    def check_master(self, since_last_sync_s: float) -> None:
        """Realtime watchdog: react per 0x6007 when the SYNC stopped while enabled."""
        if (
            self._sync_seen_enabled
            and self.device.operation_enabled
            and since_last_sync_s > MASTER_LOSS_TIMEOUT_S
        ):
            self.master_lost()

    def _consumer(self) -> tuple[int, float]:
        """0x1016:1 as (producer node id, time in s); (0, 0.0) when not configured."""
        value = int(self.store.values.get(HEARTBEAT_CONSUMER, 0))
        return (value >> 16) & 0xFF, (value & 0xFFFF) / 1000.0

    def on_heartbeat(self, producer: int, now: float) -> None:
        """Another node's heartbeat on the bus (the emulator routes them all here)."""
        if producer == self._consumer()[0]:
            self._producer_heartbeat_at = now

    def heartbeat_expired(self, now: float) -> bool:
        """Heartbeat consumer: whether the consumed heartbeat (0x1016:1) has just timed out
        while operation is enabled (then react with :meth:`master_lost`, per 0x6007); a
        producer never heard is not watched, as CiA 301, and a timed-out one is watched
        again once heard."""
        last = self._producer_heartbeat_at
        if last is None or not self.device.operation_enabled:
            return False
        producer, time_s = self._consumer()
        if producer and time_s > 0 and now - last > time_s:
            self._producer_heartbeat_at = None
            return True
        return False

    def master_lost(self) -> None:
        """The abort connection option (0x6007) reaction."""
        self._sync_seen_enabled = False
        option = int(self.store.values[ABORT_OPTION])
        if option == 1:
            self._fault(codes.HEARTBEAT_ERROR, codes.COMMUNICATION, 0)
            return
        if option == 2:
            transition = self.device.fire(Command.DISABLE_VOLTAGE)
        elif option == 3:
            transition = self.device.fire(Command.QUICK_STOP)
        else:
            return
        if transition is not None:
            self._after_transition(transition)
        self._refresh_statusword()
