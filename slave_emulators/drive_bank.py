"""The cyclic work of all emulated drives at once, on arrays.

Theory of operation
-------------------
Each :class:`~slave_emulators.drive.DriveSlave` stays the one place its behaviour is
written down (CiA 402, hooks, faults, SDO, NMT, store/restore) and the reference the
tests compare this module with. Per cycle, though, a drive mostly does the same few
things: take three new references from its RPDO, hand them to the physics, read the
joint back into ~20 objects and recompute its statusword. :class:`DriveBank` does that
for every drive in a handful of numpy operations, from a *snapshot* of everything else
the cycle depends on (state, modes, gains, limits, calibration, brake demand, latched
fault bits), taken from the node.

A snapshot stays valid while the node's RPDO generation (bumped by every SDO or
internal write, NMT change, reset and state transition: see
:mod:`slave_emulators.slave`) has not moved and the bank has not sent the node down
its own per-node path since. A drive whose snapshot is not valid, or for which
something other than the references happens in a cycle (another RPDO field changed, a
reference the limits refuse, a fault to latch, a brake that does not open, a remapped
RPDO), runs that phase through its own ``apply_rpdos`` / ``control`` / ``measure``,
exactly as it would without the bank; its snapshot is taken again after the cycle's
measurement, and its first control after that is per-node too (so the physics command
matches the new snapshot). The results are the same bits either way
(tests/slave_emulators/test_fast_paths.py runs a random scenario both ways).

Between two cycles the bank keeps what its fast phases computed (the measured objects,
the statusword, the fault bits, the references and what the drive made of them) in its
arrays, and the default TPDO1 of a drive is packed from them, all drives in one go. They
are written into the node (its object dictionary, the attributes its own code reads)
whenever anything else is about to look: before an SDO request or an NMT command to it
(the emulator calls :meth:`DriveBank.write_back`), before any of its per-node paths, before
``store.get`` / an SDO upload (``ObjectStore.before_read``), and before a TPDO that is
not the default one.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import can
import numpy as np

from .cia402 import SW_INTERNAL_LIMIT, SW_REMOTE, SW_TARGET_REACHED, SW_WARNING, State402
from .cia402 import state_bits as cia402_state_bits
from .drive import (
    BRAKE_FAILURE_MARGIN_S,
    BRAKE_STATUS,
    CAL_ENCODER_OFFSET,
    CAL_TEMP_OFFSET,
    CAL_TORQUE_GAIN,
    CAL_TORQUE_OFFSET,
    CONTROL_MODE_ACTUAL,
    FAULT_BITS,
    FB_HARDWARE,
    FB_LINK_ENCODER,
    FB_OUT_OF_LIMITS,
    FB_TEMPERATURE_ERROR,
    FB_TEMPERATURE_WARNING,
    FEEDBACK,
    LIMITS,
    MEAS,
    MODE_MARM,
    MODES,
    MODES_DISPLAY,
    POSITION_ACTUAL,
    REF_POSITION,
    REF_TORQUE,
    REF_VELOCITY,
    STATUSWORD,
    TARGET_POSITION_WINDOW_RAD,
    TARGET_VELOCITY_WINDOW_RAD_S,
    TORQUE_ACTUAL,
    VELOCITY_ACTUAL,
    DriveSlave,
)
from .nmt import NmtState
from .physics import BrakeStatus, ControlMode, RobotPhysics
from .slave import _HOOKED, _fd_frame

#: The drive's default RPDO1 (docs/object-dictionary.md): controlword, control mode,
#: brake command, the 3 references, the 5 gains, the LED; 37 bytes in a 48-byte frame.
DEFAULT_RPDO_KEYS = (
    (0x6040, 0), (0x2000, 0), (0x2006, 0), REF_POSITION, REF_VELOCITY, REF_TORQUE,
    *((0x2002, s) for s in range(1, 6)), (0x2008, 0),
)
DEFAULT_RPDO_FORMAT = "<HBBffffffffB11x"  # as compile_pdo spells it
#: The drive's default TPDO1: statusword, mode display, control mode actual, the 8
#: measurements, fault bits, brake status, the 3 reference feedbacks, error register.
ERROR_REGISTER = (0x1001, 0)
DEFAULT_TPDO_KEYS = (
    STATUSWORD, MODES_DISPLAY, CONTROL_MODE_ACTUAL, *MEAS, FAULT_BITS, BRAKE_STATUS,
    *FEEDBACK, ERROR_REGISTER,
)
DEFAULT_TPDO_FORMAT = "<HbBffffffffHBfffB12x"  # as compile_pdo spells it
_TPDO_DTYPE = np.dtype([
    ("statusword", "<u2"), ("modes_display", "i1"), ("control_mode_actual", "u1"),
    ("measurements", "<f4", (8,)), ("fault_bits", "<u2"), ("brake_status", "u1"),
    ("feedback", "<f4", (3,)), ("error_register", "u1"), ("padding", "V12"),
])
#: Where the references sit in that frame (three little-endian float32).
_RPDO_DTYPE = np.dtype([("head", "V4"), ("references", "<f4", (3,)), ("tail", "V32")])
_REF_BIT_VALUES = np.array([1, 2, 4])  # fault bits 0-2: position, velocity, torque
_HEAD, _TAIL = slice(0, 4), slice(16, None)

#: What a measurement writes: floats, then integers (DriveBank._floats / _ints rows).
_FLOAT_KEYS = (*MEAS, *FEEDBACK)
_INT_KEYS = (POSITION_ACTUAL, VELOCITY_ACTUAL, TORQUE_ACTUAL, BRAKE_STATUS,
             CONTROL_MODE_ACTUAL, MODES_DISPLAY, FAULT_BITS, STATUSWORD)
_KEYS = _FLOAT_KEYS + _INT_KEYS
#: Fault bits a measurement leaves as they are (it decides these three).
_MEASURED_KEEP = ~(FB_OUT_OF_LIMITS | FB_TEMPERATURE_WARNING | FB_HARDWARE)
#: Fault bit 10 (temperature warning) shifted onto statusword bit 7 (warning).
_WARNING_SHIFT = FB_TEMPERATURE_WARNING.bit_length() - SW_WARNING.bit_length()
_REF_BITS = 0x7
_LIMIT_BITS = _REF_BITS | FB_OUT_OF_LIMITS
_RELEASED = float(BrakeStatus.RELEASED)
#: Target-reached rule per mode (drive._target_reached): position window, velocity
#: window only, always.
_POSITION_LIKE, _VELOCITY_LIKE, _ALWAYS = 0, 1, 2
_TARGET_RULE = {ControlMode.POSITION: _POSITION_LIKE, ControlMode.IMPEDANCE: _POSITION_LIKE,
                ControlMode.VELOCITY: _VELOCITY_LIKE}


class DriveBank:
    """The per-cycle work of ``drives`` on arrays (see the module notes).

    :param drives: the emulator's drives, in node id order.
    :param physics: their shared physics.
    """

    def __init__(self, drives: Sequence[DriveSlave], physics: RobotPhysics) -> None:
        self.drives = tuple(drives)
        self.physics = physics
        n = len(self.drives)
        self._n = n
        self._joints = physics.joint_indices([d.joint_id for d in self.drives])
        #: Node RPDO generation each snapshot was taken at (-1: none yet).
        self._generation = [-1] * n
        #: Went down its per-node path since its snapshot: not valid until retaken.
        self._stale = [True] * n
        #: The next control is per-node (the physics command follows a new snapshot).
        self._control_per_node = [True] * n
        #: The last RPDO data applied and the node generation right after it (None:
        #: the next application writes every field, per node).
        self._last_data: list[bytes | None] = [None] * n
        #: Its head and tail (all but the references) when it is a 48-byte frame, else
        #: None: what the next RPDO must repeat to take the fast path (the fast path
        #: changes only the references, so it keeps them).
        self._last_key: list[tuple[bytes, bytes] | None] = [None] * n
        self._data_generation = [-1] * n
        #: The node's own RPDO plan was told it remembers a frame older than ours.
        self._plan_invalidated = [False] * n
        self._rpdo_ok = [False] * n
        self._cob = [0x200 + d.node_id for d in self.drives]
        self._all_valid = [True] * n  # what _valid() returns when every snapshot holds
        self._all_fast = [False] * n  # the control's "per node" list when none is
        zeros = np.zeros(n)
        # snapshot
        self._enabled = np.zeros(n, dtype=bool)
        self._faulted = np.zeros(n, dtype=bool)
        self._state_bits = np.zeros(n, dtype=np.int64)
        self._marm = np.zeros(n, dtype=bool)
        self._fixed_refs = np.zeros((n, 3))
        self._torque_offset = zeros.copy()
        self._encoder_offset = zeros.copy()
        self._torque_gain = zeros.copy()
        self._torque_cal_offset = zeros.copy()
        self._temperature_offset = zeros.copy()
        self._limits = np.zeros((n, 7))
        self._ref_low = np.zeros((n, 3))
        self._ref_high = np.zeros((n, 3))
        self._ref_offset = np.zeros((n, 3))
        self._rated_Nm = np.ones(n)
        self._brake_release = np.zeros(n, dtype=bool)
        self._release_started = np.full(n, np.nan)
        self._failure_reported = np.zeros(n, dtype=bool)
        self._brake_limit = np.array(
            [d._brake_release_time_s + BRAKE_FAILURE_MARGIN_S for d in self.drives])
        self._fault_bits = np.zeros(n, dtype=np.int64)
        self._rejected = np.zeros((n, 2), dtype=np.int64)
        self._accepted = np.zeros((n, 3))
        #: References last handed to the physics by the bank (NaN: unknown), and the
        #: drives whose own control has not seen them (it must send its whole command).
        self._sent_refs = np.full((n, 3), np.nan)
        self._bank_sent = np.zeros(n, dtype=bool)
        self._all_joints = n == len(physics.joint_ids) and bool(
            (self._joints == np.arange(n)).all())
        self._no_position_window = np.ones(n, dtype=bool)
        #: _references() of the current inputs (None: compute anew)
        self._refs: np.ndarray | None = None
        self._no_velocity_window = np.ones(n, dtype=bool)
        # the measurement's constants, one per drive: numpy 2 computes array op array
        # ~2x faster than array op Python scalar (the same results)
        def per_drive(value: float, dtype: type = np.int64) -> np.ndarray:
            return np.full(n, value, dtype=dtype)

        self._c_micro = per_drive(1e6, np.float64)
        self._c_permille = per_drive(1000.0, np.float64)
        self._c_released = per_drive(_RELEASED, np.float64)
        self._c_position_window = per_drive(TARGET_POSITION_WINDOW_RAD, np.float64)
        self._c_velocity_window = per_drive(TARGET_VELOCITY_WINDOW_RAD_S, np.float64)
        self._c_keep = per_drive(_MEASURED_KEEP)
        self._c_out_of_limits = per_drive(FB_OUT_OF_LIMITS)
        self._c_temperature_warning = per_drive(FB_TEMPERATURE_WARNING)
        self._c_hardware = per_drive(FB_HARDWARE)
        self._c_not_ref_bits = per_drive(~_REF_BITS)
        self._c_warning_shift = per_drive(_WARNING_SHIFT)
        self._c_target_reached = per_drive(SW_TARGET_REACHED)
        self._c_limit_bits = per_drive(_LIMIT_BITS)
        self._c_internal_limit = per_drive(SW_INTERNAL_LIMIT)
        self._c_zero = per_drive(0)
        # measurement outputs, one row per object; ints 4-5 come from the snapshot
        self._floats = np.zeros((len(_FLOAT_KEYS), n))
        self._ints = np.zeros((len(_INT_KEYS), n), dtype=np.int64)
        self._scaled = np.zeros((3, n))
        # 0x6064, 0x606C (INTEGER32), 0x6077 (INTEGER16)
        self._int_low = np.array([[-(2.0**31)], [-(2.0**31)], [-(2.0**15)]])
        self._int_high = np.array([[2.0**31 - 1], [2.0**31 - 1], [2.0**15 - 1]])
        #: Counters: drive phases (RPDO application, control, measurement) done on the
        #: arrays and node by node.
        self.fast_phases = 0
        self.per_node_phases = 0
        # what the node has not been told yet (see the module notes)
        self._unwritten_references = [False] * n  # 0x2003, 0x2005, _accepted, _rejected
        self._unwritten_measurements = [False] * n  # _KEYS, _fault_bits
        self._raw_refs = np.zeros((n, 3))  # 0x2003:1..3 as received
        self._applied_count = [0] * n  # rpdos_applied
        self._unchanged_count = [0] * n  # rpdos_unchanged
        self._tpdo_count = [0] * n  # tpdos_sent, the PDO engine's SYNC count
        self._tpdo_ok = [False] * n
        self._tpdo = np.zeros(n, dtype=_TPDO_DTYPE)
        # views of its fields (a field lookup per cycle less for each)
        self._tpdo_fields = tuple(self._tpdo[name] for name in (
            "statusword", "modes_display", "control_mode_actual", "measurements",
            "fault_bits", "brake_status", "feedback", "error_register"))
        self._tpdo_messages = [_fd_frame(0x180 + d.node_id, bytes(64)) for d in self.drives]
        self._position = {d.node_id: i for i, d in enumerate(self.drives)}
        for i, node in enumerate(self.drives):
            node.store.before_read = self._read_hook(i)

    # ------------------------------------------------------------------ write-back
    def _read_hook(self, i: int) -> Callable[[], None]:
        lock = self.drives[i].store.lock

        def before_read() -> None:
            if self._unwritten_references[i] or self._unwritten_measurements[i]:
                with lock:  # the emulator holds it during a cycle's phases
                    self._write_back(i)

        return before_read

    def write_back(self, node_id: int | None = None) -> None:
        """Write what the arrays hold into drive ``node_id`` (every drive if ``None``;
        nothing for a node that is not a drive); the caller holds the emulator lock."""
        if node_id is None:
            for i in range(self._n):
                self._write_back(i)
            return
        index = self._position.get(node_id)
        if index is not None:
            self._write_back(index)

    def _write_back(self, i: int) -> None:
        node = self.drives[i]
        values = node.store.values
        if self._unwritten_references[i]:
            self._unwritten_references[i] = False
            values[REF_POSITION], values[REF_VELOCITY], values[REF_TORQUE] = \
                self._raw_refs[i].tolist()
            values[FAULT_BITS] = int(self._ints[6, i])
            node._accepted[:] = self._accepted[i].tolist()
            node._rejected[0] = int(self._rejected[i, 0])
            node.rpdos_applied += self._applied_count[i]
            node.rpdos_unchanged += self._unchanged_count[i]
            self._applied_count[i] = self._unchanged_count[i] = 0
        if self._unwritten_measurements[i]:
            self._unwritten_measurements[i] = False
            values.update(zip(_KEYS, self._floats[:, i].tolist() + self._ints[:, i].tolist(),
                              strict=True))
            node._fault_bits = int(self._fault_bits[i])
        if self._tpdo_count[i]:
            node.tpdos_sent += self._tpdo_count[i]
            node.pdo._sync_count += self._tpdo_count[i]
            self._tpdo_count[i] = 0

    # ------------------------------------------------------------------ snapshot
    def invalidate(self) -> None:
        """Forget every snapshot (the drives ran without the bank meanwhile)."""
        self._stale = [True] * self._n
        self._last_data = [None] * self._n
        self._last_key = [None] * self._n

    def _valid(self) -> list[bool]:
        stale, gens = self._stale, self._generation
        # the usual cycle: no snapshot stale, no generation moved (one list, one compare)
        if True not in stale and [d._rpdo_generation for d in self.drives] == gens:
            return self._all_valid
        return [not stale[i] and d._rpdo_generation == gens[i]
                for i, d in enumerate(self.drives)]

    def _take_snapshot(self, i: int) -> None:
        self._write_back(i)
        node = self.drives[i]
        values = node.store.values
        state = node.device.state
        enabled = state is State402.OPERATION_ENABLED
        mode = node._active_mode()
        op = int(values[MODES])
        self._enabled[i] = enabled
        self._faulted[i] = node.device.faulted
        self._state_bits[i] = cia402_state_bits(state) | SW_REMOTE
        self._marm[i] = op == MODE_MARM
        rule = _TARGET_RULE.get(mode, _ALWAYS)
        self._no_position_window[i] = rule != _POSITION_LIKE
        self._no_velocity_window[i] = rule == _ALWAYS
        self._ints[4, i] = int(mode) if enabled else 0  # 0x2001
        self._ints[5, i] = op  # 0x6061
        self._fixed_refs[i] = node._references()
        self._torque_offset[i] = int(values[(0x60B2, 0)]) * node._rated_torque_Nm() / 1000.0
        self._encoder_offset[i] = float(values[CAL_ENCODER_OFFSET])
        self._torque_gain[i] = float(values[CAL_TORQUE_GAIN])
        self._torque_cal_offset[i] = float(values[CAL_TORQUE_OFFSET])
        self._temperature_offset[i] = int(values[CAL_TEMP_OFFSET]) / 100.0
        limits = [float(values[key]) for key in LIMITS]
        self._limits[i] = limits
        # drive._on_marm_reference: position in [min, max], |velocity|, |torque| <= max
        self._ref_low[i] = (limits[0], -limits[2], -limits[3])
        self._ref_high[i] = (limits[1], limits[2], limits[3])
        self._ref_offset[i, 0] = self._encoder_offset[i]
        self._rated_Nm[i] = node._rated_torque_Nm()
        self._brake_release[i] = node._brake_release
        started = node._release_started_s
        self._release_started[i] = math.nan if started is None else started
        self._failure_reported[i] = node._brake_failure_reported
        self._fault_bits[i] = node._fault_bits
        self._rejected[i] = node._rejected
        self._accepted[i] = node._accepted
        self._rpdo_ok[i] = self._default_rpdo(node)
        tpdos = node.pdo.tpdos
        self._tpdo_ok[i] = (
            len(tpdos) == 1 and tpdos[0].cob_id == 0x180 + node.node_id
            and tpdos[0].keys == DEFAULT_TPDO_KEYS and tpdos[0].trans_type <= 1
            and tpdos[0].codec.format == DEFAULT_TPDO_FORMAT)
        self._generation[i] = node._rpdo_generation
        self._stale[i] = False
        self._control_per_node[i] = True
        self._refs = None

    def _default_rpdo(self, node: DriveSlave) -> bool:
        """The node's RPDO at 0x200 + id is the default one, and its references take the
        hook path only (no validator, no EDS limits)."""
        if not node.skip_unchanged_rpdo_fields or node.nmt_state is not NmtState.OPERATIONAL:
            return False
        rpdos = node.pdo.rpdos
        pdo = rpdos.get(0x200 + node.node_id)
        if (pdo is None or len(rpdos) != 1 or pdo.keys != DEFAULT_RPDO_KEYS
                or pdo.codec.format != DEFAULT_RPDO_FORMAT or not pdo.synchronous):
            return False
        plan = node._rpdo_plans.get(pdo.cob_id)
        if plan is None or plan.pdo is not pdo:
            plan = node._rpdo_plan(pdo)
        return all(field[2] == _HOOKED and field[6] for field in plan.fields[3:6])

    # ------------------------------------------------------------------ RPDO
    def apply_rpdos(self) -> None:
        """Every drive writes the RPDO data received before this SYNC to its objects."""
        valid = self._valid()
        fast: list[int] = []
        datas: list[bytes] = []
        operational = NmtState.OPERATIONAL
        cobs, last_key, rpdo_ok = self._cob, self._last_key, self._rpdo_ok
        data_generation = self._data_generation
        for i, node in enumerate(self.drives):
            if node.nmt_state is not operational:
                continue
            pdo = node.pdo
            pending = pdo._pending
            if not pending:
                continue
            key = last_key[i]
            if (valid[i] and rpdo_ok[i] and key is not None and len(pending) == 1
                    and data_generation[i] == node._rpdo_generation):
                data = pending.get(cobs[i])
                # the same as the last one but for the references (bytes 4-15)
                if (data is not None and len(data) == 48 and data.startswith(key[0])
                        and data.endswith(key[1])):
                    pdo._pending = {}
                    fast.append(i)
                    datas.append(data)
                    continue
            self._apply_per_node(i, node)
        if fast:
            self._apply_references(fast, datas)

    def _apply_per_node(self, i: int, node: DriveSlave) -> None:
        self.per_node_phases += 1
        self._write_back(i)
        cob = self._cob[i]
        applied = None
        for pdo, data in node.pdo.take_pending():
            generation = node._rpdo_generation
            node._apply_rpdo(pdo, data)
            if pdo.cob_id == cob:
                moved = node._rpdo_generation != generation
                applied = None if moved else bytes(data)
        self._last_data[i] = applied
        self._last_key[i] = (applied[_HEAD], applied[_TAIL]) \
            if applied is not None and len(applied) == 48 else None
        self._data_generation[i] = node._rpdo_generation
        self._plan_invalidated[i] = False
        self._stale[i] = True

    def _apply_references(self, fast: list[int], datas: list[bytes]) -> None:
        """The drives ``fast`` got an RPDO that differs from their last one only in the
        references: drive._on_marm_reference for the three, on arrays."""
        self.fast_phases += len(fast)
        self._refs = None
        frames = np.frombuffer(b"".join(datas), dtype=_RPDO_DTYPE)
        refs = frames["references"].astype(np.float64)
        every = len(fast) == self._n  # the usual case: no gather / scatter
        idx = slice(None) if every else np.array(fast, dtype=np.intp)
        # the position reference is checked without the encoder offset (x - 0.0 == x)
        number = refs - self._ref_offset[idx]
        ok = np.isfinite(number) & (self._ref_low[idx] <= number) & (
            number <= self._ref_high[idx])
        self._accepted[idx] = np.where(ok, number, self._accepted[idx])
        rejected = self._rejected[idx]
        rejected0 = (rejected[:, 0] & ~_REF_BITS) | (~ok) @ _REF_BIT_VALUES
        self._rejected[idx, 0] = rejected0
        source = np.where(self._marm[idx], rejected0, rejected[:, 1])
        self._ints[6, idx] = (self._fault_bits[idx] & ~_REF_BITS) | source  # 0x2005
        self._raw_refs[idx] = refs
        last_data, applied, unchanged = self._last_data, self._applied_count, \
            self._unchanged_count
        unwritten = self._unwritten_references
        for i, data in zip(fast, datas, strict=True):
            applied[i] += 1
            if data == last_data[i]:
                unchanged[i] += 1
            last_data[i] = data
            unwritten[i] = True
            if not self._plan_invalidated[i]:
                # the node's plan remembers an older frame: its next use writes all
                plan = self.drives[i]._rpdo_plans.get(self._cob[i])
                if plan is not None:
                    plan.generation = -1
                self._plan_invalidated[i] = True

    # ------------------------------------------------------------------ control
    def _references(self) -> np.ndarray:
        """What each drive makes of its references (read only: shared by the control and
        the measurement of a cycle until a snapshot or an RPDO changes its inputs)."""
        refs = self._refs
        if refs is not None:
            return refs
        marm = self._marm
        refs = np.where(marm[:, None], self._accepted, self._fixed_refs)
        # only where it applies: x + 0.0 would turn a -0.0 feedback into 0.0
        refs[:, 2] = np.where(marm, self._accepted[:, 2] + self._torque_offset, refs[:, 2])
        refs.flags.writeable = False
        self._refs = refs
        return refs

    def control(self) -> None:
        """Every drive hands its demand to the physics (before a physics step)."""
        valid = self._valid()
        per_node = self._control_per_node
        if valid is self._all_valid and True not in per_node:
            slow = self._all_fast
        else:
            slow = [not ok or again for ok, again in zip(valid, per_node, strict=True)]
        sent = self._sent_refs
        if True in slow:
            for i, node in enumerate(self.drives):
                if not slow[i]:
                    continue
                self._write_back(i)
                if self._bank_sent[i]:
                    node._control_key = None  # the physics has our references, not its
                    self._bank_sent[i] = False
                before = (node._rpdo_generation, node._fault_bits, node._release_started_s)
                node.control()
                self.per_node_phases += 1
                per_node[i] = False
                sent[i] = math.nan
                if (node._rpdo_generation, node._fault_bits, node._release_started_s) \
                        != before:
                    self._stale[i] = True
            send = self._enabled & ~np.array(slow)
        else:
            send = self._enabled
        self.fast_phases += slow.count(False)
        refs = self._references()
        # only what changed (np.logical_or.reduce: faster than .any(axis=1) here)
        send = send & np.logical_or.reduce(refs != sent, axis=1)
        sending = send.tolist()
        if True not in sending:  # (faster than .any() on 18 elements)
            return
        if self._all_joints and False not in sending:  # the usual cycle: every joint
            self.physics.set_references(self.physics.all_joint_indices,
                                        refs[:, 0], refs[:, 1], refs[:, 2])
            sent[:] = refs
            self._bank_sent[:] = True
            return
        new = refs[send]
        self.physics.set_references(self._joints[send], new[:, 0], new[:, 1], new[:, 2])
        sent[send] = new
        self._bank_sent[send] = True

    # ------------------------------------------------------------------ measure
    def measure(self) -> None:
        """Every drive reads the joint back and checks for faults (after a step)."""
        valid = self._valid()
        physics = self.physics
        arrays = physics.measurement_arrays()
        encoder_fault = physics.encoder_faults
        if not self._all_joints:
            arrays = tuple(a[self._joints] for a in arrays)
            encoder_fault = encoder_fault[self._joints]
        link_q, motor_q, link_v, motor_v, tau, current, t_motor, t_board, brake = arrays
        offset = self._encoder_offset
        limits = self._limits
        # the objects' values, one row per object (_FLOAT_KEYS then _INT_KEYS)
        floats, ints, scaled = self._floats, self._ints, self._scaled
        position = np.add(link_q, offset, out=floats[0])
        np.add(motor_q, offset, out=floats[1])
        floats[2] = link_v
        floats[3] = motor_v
        torque = np.multiply(self._torque_gain, tau, out=floats[4])
        torque += self._torque_cal_offset
        floats[5] = current
        motor_temperature = np.add(t_motor, self._temperature_offset, out=floats[6])
        floats[7] = t_board
        refs = self._references()
        np.add(refs[:, 0], offset, out=floats[8])
        floats[9] = refs[:, 1]
        floats[10] = refs[:, 2]
        np.multiply(position, self._c_micro, out=scaled[0])
        np.multiply(link_v, self._c_micro, out=scaled[1])
        np.divide(torque, self._rated_Nm, out=scaled[2])
        scaled[2] *= self._c_permille
        # drive._clamp_int: rounded half to even like round(), clamped, 0 if not finite
        clamped = np.minimum(np.maximum(scaled, self._int_low), self._int_high)
        np.rint(clamped, out=clamped)
        np.copyto(clamped, 0.0, where=~np.isfinite(scaled))  # (cheaper than np.where)
        ints[0:3] = clamped
        ints[3] = brake
        # fault bits (drive.measure and drive._check_brake)
        old = self._fault_bits
        out_of_limits = ~((limits[:, 0] <= link_q) & (link_q <= limits[:, 1]))
        warm = motor_temperature > limits[:, 5]
        pending = self._brake_release & (brake != self._c_released)  # a release not there yet
        late = None
        if True in pending.tolist():
            # NaN start (none): never overdue
            overdue = (physics.time_s - self._release_started) > self._brake_limit
            late = pending & overdue
            hardware = pending & (late | ((old & FB_HARDWARE) != 0))
        else:
            hardware = pending
        bits = ((old & self._c_keep) | out_of_limits * self._c_out_of_limits
                | warm * self._c_temperature_warning | hardware * self._c_hardware)
        faulted = self._faulted
        event = None
        if True in encoder_fault.tolist():
            event = encoder_fault & (~faulted | ((bits & FB_LINK_ENCODER) == 0))
        too_hot = motor_temperature > limits[:, 6]
        if True in too_hot.tolist():
            hot = too_hot & (~faulted | ((bits & FB_TEMPERATURE_ERROR) == 0))
            event = hot if event is None else event | hot
        if late is not None and True in late.tolist():
            unreported = late & ~self._failure_reported
            event = unreported if event is None else event | unreported
        published = (bits & self._c_not_ref_bits) | np.where(self._marm, self._rejected[:, 0],
                                                   self._rejected[:, 1])
        # drive._target_reached, on the measured (offset in, offset out) position
        position_ok = np.abs(refs[:, 0] - (position - offset)) < self._c_position_window
        velocity_ok = np.abs(refs[:, 1] - link_v) < self._c_velocity_window
        reached = self._enabled & (self._no_position_window | position_ok) & (
            self._no_velocity_window | velocity_ok)
        ints[6] = published
        ints[7] = (self._state_bits
                   | ((published & self._c_temperature_warning) >> self._c_warning_shift)
                   | reached * self._c_target_reached
                   | ((published & self._c_limit_bits) != self._c_zero) * self._c_internal_limit)
        self._fault_bits = bits
        previous = self._unwritten_measurements
        self._unwritten_measurements = [True] * self._n
        if valid is self._all_valid and event is None and True not in self._stale:
            self.fast_phases += self._n  # the usual cycle: nothing per node, no snapshot
            return
        slow = [not ok for ok in valid]
        if event is not None:
            slow = [a or b for a, b in zip(slow, event.tolist(), strict=True)]
        drives = self.drives
        for i, per_node in enumerate(slow):
            if per_node:
                # its own measure() writes every measured object; the fault bits it
                # starts from are those of the last (fast) measurement
                self._unwritten_measurements[i] = False
                self._write_back(i)
                if previous[i]:
                    drives[i]._fault_bits = int(old[i])
                drives[i].measure()
                self.per_node_phases += 1
                self._stale[i] = True
        self.fast_phases += slow.count(False)
        for i, ok in enumerate(valid):
            if not ok or self._stale[i]:
                self._take_snapshot(i)

    # ------------------------------------------------------------------ TPDO
    def sample_tpdos(self) -> dict[int, list[can.Message]]:
        """The TPDO frames of every OPERATIONAL drive at this SYNC, by node id: the
        default TPDO1 from the arrays, any other mapping per node."""
        out: dict[int, list[can.Message]] = {}
        fast: list[int] = []
        for i, node in enumerate(self.drives):
            if node.nmt_state is not NmtState.OPERATIONAL:
                continue
            if self._tpdo_ok[i] and self._unwritten_measurements[i] and not node.silent:
                fast.append(i)
            else:
                self._write_back(i)
                out[node.node_id] = node.sample_tpdos()
        if not fast:
            return out
        floats, ints = self._floats, self._ints
        statusword, modes_display, control_mode_actual, measurements, fault_bits, \
            brake_status, feedback, error_register = self._tpdo_fields
        statusword[...] = ints[7]
        modes_display[...] = ints[5]
        control_mode_actual[...] = ints[4]
        measurements[...] = floats[0:8].T
        fault_bits[...] = ints[6]
        brake_status[...] = ints[3]
        feedback[...] = floats[8:11].T
        drives = self.drives
        error_register[...] = [d.store.values[ERROR_REGISTER] for d in drives]
        frames = self._tpdo.tobytes()
        messages, counts = self._tpdo_messages, self._tpdo_count
        for i in fast:
            msg = messages[i]
            msg.data = frames[64 * i:64 * i + 64]  # type: ignore[assignment]  # bytes
            counts[i] += 1
            out[drives[i].node_id] = [msg]
        return out
