"""The robot side of every server command, on the CANopen master.

(Long because its commands share one output lock, one stop generation, the per-motor tables.)

Pieces with a seam of their own live next to it: :mod:`~marmctl.server.pdo_layout`,
:mod:`~marmctl.server.joint_limits`, :mod:`~marmctl.server.first_reference`,
:mod:`~marmctl.server.controlled_stop`, :mod:`~marmctl.server.sdo_commands`, and the
CiA 402 walk (:class:`~marmctl.master.cia402.Cia402Walk`).

Theory of operation
-------------------
:class:`RobotBridge` owns the drives' half of the cyclic exchange: it writes the RPDO
:class:`~marmctl.master.cyclic.OutputImage` (controlword, control mode, brake command,
references, gains, LED) and reads the TPDO :class:`~marmctl.master.cyclic.ProcessImage`
(statusword, brake status, measurements). Nothing here talks UDP or knows the session:
the server core calls it and turns its :class:`~marmctl.protocol.session.CommandResult`
into replies.

Two kinds of calls:

* **waiting commands** — start/stop motors, release/engage brakes, SDO, describe — run in
  the server's command worker thread (never in the cyclic thread, never in the UDP
  receive thread). They set outputs and then watch the process images the cyclic loop
  publishes until the drives confirm (statusword OPERATION ENABLED, brake status
  RELEASED/ENGAGED), or until their timeout: then a NACK names every drive that did not
  follow and what it reports. A brake is confirmed only by an image whose SYNC came at
  least :data:`CONFIRM_CYCLES` cycles after the demand was written, so the status of
  before the demand never confirms it.
* **immediate calls** — :meth:`RobotBridge.apply_references`, :meth:`set_gains`,
  :meth:`set_leds`, :meth:`safe_stop` — are short and may run in any thread.

Every write to the output image happens under its lock. :meth:`safe_stop` (the safety
recovery) bumps a *generation* counter under that lock; a waiting command that sees the
generation change stops writing and returns NACK SAFETY_STOP, so a recovery always wins
over a command in progress. :meth:`safe_stop_drives` is the same for one arm's drives
(``safety.scope: arm``): they leave the started set, the other drives keep their outputs,
and references for them are left out of the messages that still name them.

All references of one SET_MOTOR_REFS are written under the output lock, which the cyclic
loop also holds while it packs the RPDOs: they go out on the RPDOs of the same cycle.

References are validated before anything is written (:meth:`apply_references`): known
started motor, the control mode it was started in, finite numbers, the drive's limits
(:class:`~marmctl.server.joint_limits.JointLimitTable`: position within 0x2010:1..2
after the encoder offset 0x2011:1, velocity, torque or current), and gains within the
EDS limits of 0x2002 and the mode's meaning (the clients' shared check,
:class:`~marmctl.motion_limits.MotionLimits`, also in START_MOTORS and SET_GAINS: a
third-party client's negative gain would latch PARAMS_OUT_OF_RANGE in the drive). A
message with one bad record is rejected whole: a partial set of references for a
multi-arm robot is not a safe motion.

No jump after a start (:class:`~marmctl.server.first_reference.FirstReferenceGuard`):
START_MOTORS sets every started drive's position reference to its measured position,
cycle after cycle until the drive is enabled, and the first position reference of each
motor after the start (position and impedance modes) must lie within
``first_ref_max_jump_rad`` of the positions the joint has occupied since then (measured
every cycle by :meth:`RobotBridge.track_measured`; refusals are counted in
:attr:`RobotBridge.refs_jump_refused`).

Controlled stop (the comm-break ladder, :mod:`marmctl.server.safety`):
:meth:`RobotBridge.begin_controlled_stop` samples the started drives into a
:class:`~marmctl.server.controlled_stop.StopPlan`, :meth:`RobotBridge.controlled_stop_step`
writes its ramp once per cycle; a safety stop (generation change) ends the ramp at once.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from marmctl.config import RobotConfig
from marmctl.errors import MasterError, SdoAbortError, SdoError
from marmctl.master.cia402 import Cia402Walk, DriveState, drive_state
from marmctl.master.cyclic import CyclicExchange, ProcessImage
from marmctl.master.discovery import DiscoveryReport
from marmctl.master.master import Master
from marmctl.motion_limits import MotionLimits
from marmctl.protocol.messages import (
    AuxOp,
    BrakeStatus,
    ControlMode,
    FaultBits,
    MotorGains,
    MotorStart,
    NmtState,
    SdoAssignment,
    SdoKey,
    SetMotorRefs,
    SlaveInfo,
    SlavesDescription,
    Status,
    stream_layouts,
)
from marmctl.protocol.session import CommandResult
from marmctl.server.controlled_stop import RAMPED_MODES, StopPlan, stop_motor
from marmctl.server.first_reference import FirstReferenceGuard
from marmctl.server.joint_limits import JointLimits, JointLimitTable
from marmctl.server.pdo_layout import RpdoLayout, TpdoLayout, rpdo_layout, tpdo_layout
from marmctl.server.sdo_commands import SdoCommands

__all__ = [
    "BRAKE_ENGAGE",
    "BRAKE_RELEASE",
    "CONFIRM_CYCLES",
    "JointLimits",
    "RobotBridge",
    "StopPlan",
]

#: 0x2006 brake_command values
BRAKE_RELEASE = 1
BRAKE_ENGAGE = 2
#: controlwords the bridge writes besides the CiA 402 walk
CW_DISABLE_VOLTAGE = 0x0000
CW_DISABLE_OPERATION = 0x0007
#: CiA 402 fault reset: a rising edge of controlword bit 7 (from disable voltage)
CW_FAULT_RESET = 0x0080
#: bits a fault reset does not clear and need not: warnings (the drive still runs)
_WARNING_BITS = int(FaultBits.TEMPERATURE_WARNING)
#: an image confirms a demand only if its SYNC is this many cycles after the write
#: (the RPDO goes out at the end of the cycle in progress, the drive applies it at the
#: next SYNC, the TPDO of the SYNC after that shows the effect)
CONFIRM_CYCLES = 3

#: modes whose first reference after a start is checked against the measured position
_POSITION_MODES = frozenset({ControlMode.POSITION, ControlMode.IMPEDANCE})


class _Aborted(Exception):
    """A safety stop happened while a command waited (internal)."""


def _names(ids: Iterable[int]) -> str:
    return ", ".join(str(i) for i in ids)


class RobotBridge:
    """Commands and references for the drives of the cyclic exchange.

    :param master: the CANopen master (SDO, EMCY, discovery).
    :param cyclic: the master's cyclic exchange (its outputs and images).
    :param config: the robot configuration.
    :param present: node ids found on the bus (the others are refused as not on the bus).
    :param brake_timeout_s: how long a brake command waits for the brake status.
    :param stop_timeout_s: how long STOP_MOTORS waits for the drives to leave OPERATION
        ENABLED.
    :param start_timeout_s: START_MOTORS waits this long plus ``start_timeout_per_10_s``
        per (started) 10 motors for OPERATION ENABLED.
    :param start_timeout_per_10_s: see ``start_timeout_s``.
    :param first_ref_max_jump_rad: the first position reference of a motor after
        START_MOTORS may be at most this far from its measured position (0: no check).
    :raises MasterError: a configured drive lacks a mandatory object in its PDOs.
    """

    def __init__(self, master: Master, cyclic: CyclicExchange, config: RobotConfig,
                 present: Iterable[int], *, brake_timeout_s: float = 1.0,
                 stop_timeout_s: float = 1.0, start_timeout_s: float = 1.0,
                 start_timeout_per_10_s: float = 1.0,
                 first_ref_max_jump_rad: float = 0.0) -> None:
        self.master = master
        #: the check of each motor's first position reference after a start
        self._guard = FirstReferenceGuard(first_ref_max_jump_rad)
        self.cyclic = cyclic
        self.config = config
        self.present = frozenset(present)
        self.brake_timeout_s = brake_timeout_s
        self.stop_timeout_s = stop_timeout_s
        self.start_timeout_s = start_timeout_s
        self.start_timeout_per_10_s = start_timeout_per_10_s
        outputs = cyclic.outputs
        slots = {n: i for i, n in enumerate(cyclic.node_ids)}
        self.drive_ids: tuple[int, ...] = tuple(
            n for n in config.drive_ids
            if n in self.present and n in outputs.codecs and n in slots)
        self._rp: dict[int, RpdoLayout] = {}
        self._tp: dict[int, TpdoLayout] = {}
        for n in self.drive_ids:
            self._rp[n] = rpdo_layout(outputs, n)
            self._tp[n] = tpdo_layout(cyclic, n, slots[n])
        self._led_ids = tuple(n for n in self.drive_ids if self._rp[n].led is not None)
        #: gains no RPDO carries (classical CAN: gain 5), and what SDO last wrote there
        self._sdo_gain_mask = np.zeros((128, 5), dtype=bool)
        for n in self.drive_ids:
            self._sdo_gain_mask[n] = [pos is None for pos in self._rp[n].gains]
        self._sdo_gains = np.full((128, 5), np.nan)
        #: the 5 gain positions of the drives whose RPDOs carry all of them
        self._all_gains: dict[int, tuple[int, ...]] = {
            n: tuple(g for g in self._rp[n].gains if g is not None) for n in self.drive_ids
            if None not in self._rp[n].gains}
        # per-motor state, indexed by node id (numpy arrays for the reference hot path)
        self._started_mode = np.zeros(128, dtype=np.int16)  # 0: not started
        #: the drives' reference limits (0x2010, 0x2011:1), read by SDO
        self._limits = JointLimitTable()
        self._known = np.zeros(128, dtype=bool)
        for n in self.drive_ids:
            self._known[n] = True
        self.limits: dict[int, JointLimits] = self._limits.limits
        #: the gains' EDS limits and meaning (the clients' check, without the URDF)
        self.motion_limits = MotionLimits.from_robot(config, urdf=False)
        self._started: tuple[int, ...] = ()
        #: the drives this server holds in OPERATION ENABLED: a START_MOTORS confirmed
        #: them there and no write since took them out (a tuple: the cyclic thread reads
        #: it without the output lock)
        self._held_enabled: tuple[int, ...] = ()
        #: motors a per-arm safety stop took out of the started set, and why
        self._stopped_why: dict[int, str] = {}
        self._gen = 0
        #: the first image cycle that shows the effect of the last write that changed the
        #: drives' state (controlword, brake): no command decides on an older image
        self._settled_from = 0
        #: drives a write took out of OPERATION ENABLED that no image has shown out of it
        #: yet, with the image cycle of that write (output lock held): a drive that answers
        #: late still shows the old state, which no START_MOTORS may take for its own
        self._disable_unseen: dict[int, int] = {}
        self._sdo_lock = threading.Lock()
        self._sdo = SdoCommands(master, config, outputs.codecs, self._sdo_lock,
                                self.invalidate_limits)

    # --- state --------------------------------------------------------------------

    @property
    def started(self) -> tuple[int, ...]:
        """The motors of the last successful START_MOTORS (in request order)."""
        return self._started

    @property
    def generation(self) -> int:
        """Bumped by every :meth:`safe_stop`."""
        return self._gen

    def started_mode(self, motor_id: int) -> ControlMode:
        """The control mode a motor was started in (IDLE: not started)."""
        return ControlMode(int(self._started_mode[motor_id]))

    def _image(self, timeout_s: float = 1.0) -> ProcessImage:
        image = self.cyclic.image
        if image is None:
            image = self.cyclic.wait_image(0, timeout_s)
        return image

    def statusword(self, image: ProcessImage, node_id: int) -> int:
        """A drive's statusword in an image."""
        tp = self._tp[node_id]
        return int(image.values[tp.slot][tp.statusword])

    def brake_status(self, image: ProcessImage, node_id: int) -> BrakeStatus:
        """A drive's brake status in an image (UNKNOWN if its TPDO does not map it)."""
        tp = self._tp[node_id]
        if tp.brake_status is None:
            return BrakeStatus.UNKNOWN
        value = int(image.values[tp.slot][tp.brake_status])
        return BrakeStatus(value) if value in (0, 1, 2, 3) else BrakeStatus.ERROR

    def describe_drive(self, image: ProcessImage, node_id: int) -> str:
        """``"23 quick stop active (fault bits ...)"``: a drive's state in an image."""
        tp = self._tp[node_id]
        row = image.values[tp.slot]
        state = drive_state(int(row[tp.statusword]))
        text = f"{node_id} {state.value if state else 'undefined state'}"
        if tp.fault_bits is not None and int(row[tp.fault_bits]):
            bits = FaultBits(int(row[tp.fault_bits]))
            names = "|".join(b.name or "" for b in FaultBits if b in bits)
            text += f" (fault bits 0x{int(bits):04X} {names})"
        if node_id in image.missing:
            text += " (no TPDO this cycle)"
        return text

    def faulted(self, image: ProcessImage, node_ids: Iterable[int]) -> list[int]:
        """The drives among ``node_ids`` whose statusword shows FAULT or FAULT REACTION
        ACTIVE (cheap: for the cyclic thread)."""
        out = []
        values = image.values
        for n in node_ids:
            tp = self._tp.get(n)
            if tp is not None and int(values[tp.slot][tp.statusword]) & 0x4F in (0x08, 0x0F):
                out.append(n)
        return out

    def left_operation_enabled(self, image: ProcessImage) -> list[int]:
        """The drives this server holds in OPERATION ENABLED whose statusword shows a
        state a drive only enters by itself: QUICK STOP ACTIVE, SWITCH ON DISABLED or NOT
        READY TO SWITCH ON (its 0x6007 reaction to a master it lost, its own quick stop;
        a fault is :meth:`faulted`'s). SWITCHED ON and READY TO SWITCH ON are not: a drive
        gets there only by a controlword, the echo of an older command of this server
        that reached it late (after a safe stop, on a loaded machine; the next RPDOs
        enable it again). Images older than the last state write are not judged (cheap:
        for the cyclic thread)."""
        held = self._held_enabled
        if not held or image.cycle < self._settled_from:
            return []
        out = []
        values = image.values
        for n in held:
            tp = self._tp.get(n)
            if tp is None:
                continue
            word = int(values[tp.slot][tp.statusword])
            if word & 0x6F == 0x07 or word & 0x4F in (0x40, 0x00):
                out.append(n)
        return out

    def _release_held(self, ids: Iterable[int]) -> None:
        """A write takes these drives out of OPERATION ENABLED (output lock held)."""
        gone = set(ids)
        self._held_enabled = tuple(n for n in self._held_enabled if n not in gone)

    # --- validation helpers ---------------------------------------------------------

    def _unknown(self, ids: Iterable[int]) -> list[int]:
        return [i for i in ids if i not in self._rp]

    def _not_on_bus_reason(self, ids: Sequence[int]) -> str:
        configured = set(self.config.drive_ids)
        parts = []
        for i in ids:
            if i not in configured:
                parts.append(f"{i} is not a configured drive")
            else:
                parts.append(f"{i} is not on the bus")
        return "; ".join(parts)

    def _motor_set(self, ids: Sequence[int]) -> tuple[list[int], CommandResult | None]:
        """``ids`` or (empty) every started motor; a NACK when some are not started."""
        wanted = list(ids) if ids else list(self._started)
        if not wanted:
            return [], CommandResult.nack(Status.WRONG_STATE, "no motor is started")
        unknown = self._unknown(wanted)
        if unknown:
            return [], CommandResult.nack(Status.UNKNOWN_MOTOR,
                                          f"motor {self._not_on_bus_reason(unknown)}")
        not_started = [i for i in wanted if i not in self._started]
        stopped = [i for i in not_started if i in self._stopped_why]
        if stopped:
            text = (f"motor(s) {_names(stopped)} stopped by {self._stopped_why[stopped[0]]}"
                    ": stop the motors and start them again to use them")
            return [], CommandResult.nack(Status.SAFETY_STOP, text[:512])
        if not_started:
            return [], CommandResult.nack(
                Status.UNKNOWN_MOTOR, f"motor(s) {_names(not_started)} not started "
                                      f"(started: {_names(self._started) or 'none'})")
        return wanted, None

    # --- limits -------------------------------------------------------------------

    def read_limits(self, node_ids: Iterable[int] | None = None) -> None:
        """Read the joint limits 0x2010:1..5 and the encoder offset 0x2011:1 of the
        drives (default: all) by SDO (:meth:`JointLimitTable.read
        <marmctl.server.joint_limits.JointLimitTable.read>`).

        :raises SdoError: a read failed (the cache of that drive stays invalid).
        """
        ids = list(self.drive_ids if node_ids is None else node_ids)
        self._limits.read(self.master, ids, self._sdo_lock)

    def invalidate_limits(self, node_id: int) -> None:
        """Forget a drive's cached limits (re-read before its next start)."""
        self.limits.pop(node_id, None)

    # --- describe -----------------------------------------------------------------

    def describe(self) -> CommandResult:
        """GET_SLAVES_DESCRIPTION: discovery of the configured nodes (identity) and a
        fresh read of the drives' limits. Nodes that do not answer are left out."""
        try:
            report: DiscoveryReport = self.master.discover(scan_unconfigured=False,
                                                           timeout_s=0.3,
                                                           probe_window_s=0.0)
        except MasterError as exc:
            return CommandResult.nack(Status.INTERNAL, f"discovery failed: {exc}")
        found = {f.node_id: f for f in report.found}
        order = {n.node_id: i for i, n in enumerate(self.config.nodes)}
        now = time.monotonic()
        slaves = []
        for node in self.config.nodes:
            f = found.get(node.node_id)
            if f is None:
                continue
            ident = f.identity
            nmt, age = self._heartbeat_of(node.node_id, now)
            slaves.append(SlaveInfo(node.node_id, node.device_class.value, node.name,
                                    order[node.node_id], ident.vendor_id or 0,
                                    ident.product_code or 0, ident.revision or 0,
                                    ident.serial or 0, nmt, age))
        try:
            self.read_limits([n for n in self.drive_ids if n in found])
        except SdoError as exc:
            return CommandResult.nack(Status.SDO_ABORT if isinstance(exc, SdoAbortError)
                                      else Status.TIMEOUT, f"reading joint limits: {exc}")
        return CommandResult.ok(SlavesDescription(tuple(slaves), stream_layouts()))

    # --- start / stop -------------------------------------------------------------

    def _heartbeat_of(self, node_id: int, now: float) -> tuple[NmtState, float | None]:
        """The NMT state of the node's latest heartbeat and its age (UNKNOWN, None: none
        heard)."""
        heartbeat = self.master.heartbeat
        state = heartbeat.state(node_id)
        seen = heartbeat.last_seen(node_id)
        age = None if seen is None else max(0.0, now - seen)
        return (NmtState.UNKNOWN if state is None else NmtState(int(state))), age

    def start_timeout(self, count: int) -> float:
        """The OPERATION ENABLED wait for ``count`` motors."""
        return self.start_timeout_s + self.start_timeout_per_10_s * count / 10.0

    def check_start(self, motors: Sequence[MotorStart]) -> CommandResult | None:
        """Refusals of a START_MOTORS that need no bus traffic (None: fine)."""
        ids = [m.motor_id for m in motors]
        if len(set(ids)) != len(ids):
            dup = sorted({i for i in ids if ids.count(i) > 1})
            return CommandResult.nack(Status.BAD_REQUEST, f"motor(s) {_names(dup)} listed "
                                                          "more than once")
        unknown = self._unknown(ids)
        if unknown:
            return CommandResult.nack(Status.UNKNOWN_MOTOR,
                                      f"motor {self._not_on_bus_reason(unknown)}")
        for m in motors:
            if not all(math.isfinite(g) for g in m.gains):
                return CommandResult.nack(Status.OUT_OF_RANGE,
                                          f"motor {m.motor_id}: gains must be finite")
        problems = [p for m in motors for p in self.motion_limits.gain_problems(
            m.motor_id, m.control_mode, m.gains)]
        if problems:
            return CommandResult.nack(Status.OUT_OF_RANGE, "; ".join(problems))
        return None

    def start_motors(self, motors: Sequence[MotorStart]) -> CommandResult:
        """START_MOTORS: control mode and gains in the outputs, brakes kept engaged,
        position reference = the measured position (refreshed every cycle until the
        drive is enabled), then the CiA 402 walk until every listed drive reports
        OPERATION ENABLED (see :meth:`start_timeout`). On a timeout the listed drives
        are brought back to SWITCH ON DISABLED. IDLE is the paper's GUI start: enabled,
        no torque, brake engaged, telemetry flowing."""
        refusal = self.check_start(motors)
        if refusal is not None:
            return refusal
        gen = self._gen
        ids = [m.motor_id for m in motors]
        stale = [n for n in ids if n not in self.limits]
        try:
            self.read_limits(stale)
        except SdoError as exc:
            return CommandResult.nack(Status.SDO_ABORT if isinstance(exc, SdoAbortError)
                                      else Status.TIMEOUT, f"reading joint limits: {exc}")
        try:
            image = self._image()
        except MasterError as exc:
            return CommandResult.nack(Status.INTERNAL, f"no process image: {exc}")
        refusal = self._write_sdo_gains(motors)
        if refusal is not None:
            return refusal
        outputs = self.cyclic.outputs
        rows = outputs.rows()
        with outputs.lock:
            if gen != self._gen:
                return self._aborted("START_MOTORS")
            for m in motors:
                rp, tp = self._rp[m.motor_id], self._tp[m.motor_id]
                row = rows[m.motor_id]
                row[rp.control_mode] = int(m.control_mode)
                for k, pos in rp.mapped_gains:
                    row[pos] = float(m.gains[k])
                row[rp.brake] = BRAKE_ENGAGE
                measured = 0.0
                if tp.link_position is not None:
                    measured = float(image.values[tp.slot][tp.link_position])
                row[rp.position] = measured
                self._guard.hold(m.motor_id,
                                 measured if tp.link_position is not None else math.nan)
                row[rp.velocity] = 0.0
                row[rp.torque] = 0.0
        timeout = self.start_timeout(len(ids))
        try:
            ok, image = self._walk(ids, DriveState.OPERATION_ENABLED, timeout, gen,
                                   track_position=True)
        except _Aborted:
            return self._aborted("START_MOTORS")
        if not ok:
            bad = [n for n in ids
                   if drive_state(self.statusword(image, n)) is not DriveState.OPERATION_ENABLED]
            late = [n for n in ids if n in self._disable_unseen and n not in bad]
            self._disable(ids, gen, CW_DISABLE_VOLTAGE)
            return CommandResult.nack(
                Status.TIMEOUT, f"drive(s) did not reach operation enabled within "
                                f"{timeout:.1f} s: "
                                + "; ".join([self.describe_drive(image, n) for n in bad]
                                            + [f"{n} never showed the last disable (its "
                                               "status is older than that command)"
                                               for n in late]))
        with outputs.lock:
            if gen != self._gen:
                return self._aborted("START_MOTORS")
            self._started_mode[:] = 0
            for m in motors:
                self._started_mode[m.motor_id] = int(m.control_mode)
            self._guard.arm(m.motor_id for m in motors if m.control_mode in _POSITION_MODES)
            self._limits.use_modes(self._started_mode)
            self._started = tuple(ids)
            self._held_enabled = tuple(ids)
            self._stopped_why.clear()
        return CommandResult.ok()

    def _walk(self, ids: Sequence[int], target: DriveState, timeout_s: float,
              gen: int, *, track_position: bool = False) -> tuple[bool, ProcessImage]:
        """The CiA 402 walk of the listed drives towards ``target``
        (:class:`~marmctl.master.cia402.Cia402Walk`), one step every new image, until
        they are all there or the timeout.

        ``track_position``: until a drive reaches ``target``, its position reference
        follows its measured position in every image (a joint still coasting while its
        brake engages after a trip is held where it is when it is enabled, not where it
        was when START_MOTORS began)."""
        outputs = self.cyclic.outputs
        rows = outputs.rows()
        walk = Cia402Walk(outputs, self.cyclic.tpdo_codecs, ids, target)
        unseen = self._disable_unseen
        first_look = True

        def step(image: ProcessImage) -> bool:
            nonlocal first_look
            with outputs.lock:
                if gen != self._gen:
                    raise _Aborted
                late = self._late_answers(image, ids, first_look) if unseen else ()
                first_look = False
                pending = walk.step(image)
                for n in late:
                    # the walk took the stale OPERATION ENABLED for its target and wrote
                    # the holding controlword; the disable goes out again until an image
                    # shows it (late answers that arrive in a burst are folded into one
                    # image: the one that showed the disable may never be seen)
                    rows[n][self._rp[n].controlword] = CW_DISABLE_OPERATION
                    if n not in pending:
                        pending.append(n)
                if track_position:
                    for n in pending:
                        tp = self._tp[n]
                        if tp.link_position is not None and n not in image.missing:
                            measured = float(image.values[tp.slot][tp.link_position])
                            rows[n][self._rp[n].position] = measured
                            self._guard.hold(n, measured)
            return not pending

        return self._wait(step, timeout_s, gen)

    def _late_answers(self, image: ProcessImage, ids: Sequence[int], first_look: bool
                      ) -> list[int]:
        """The drives among ``ids`` that ``image`` shows in OPERATION ENABLED while a
        disable written since has not been seen yet: their image is older than the
        write's effect (output lock held). A drive seen out of OPERATION ENABLED is
        settled; so is one whose disable may never have gone out (written less than two
        cycles before the walk's first image: the walk's own controlword replaces it)."""
        unseen = self._disable_unseen
        late = []
        for n in ids:
            written = unseen.get(n)
            if written is None:
                continue
            if drive_state(self.statusword(image, n)) is not DriveState.OPERATION_ENABLED \
                    or (first_look and image.cycle < written + 2):
                del unseen[n]
            else:
                late.append(n)
        return late

    def _wait(self, predicate: Callable[[ProcessImage], bool], timeout_s: float, gen: int,
              min_cycles: int = 0) -> tuple[bool, ProcessImage]:
        """Call ``predicate`` on every new process image until it is true (True) or the
        timeout (False); images of fewer than ``min_cycles`` cycles after the call are
        not shown to it, nor images that may predate the last write that changed the
        drives' state (a START_MOTORS right after a safety stop saw its drives still
        OPERATION ENABLED and was done before they had even disabled).

        :raises _Aborted: a safety stop happened meanwhile.
        """
        deadline = time.monotonic() + timeout_s
        image = self._image()
        first = max(image.cycle + min_cycles, self._settled_from)
        after = image.cycle
        if image.cycle >= first and predicate(image):
            return True, image
        while True:
            if gen != self._gen:
                raise _Aborted
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False, image
            try:
                image = self.cyclic.wait_image(after, min(remaining, 0.2))
            except MasterError:
                continue
            after = image.cycle
            if image.cycle >= first and predicate(image):
                if gen != self._gen:
                    raise _Aborted
                return True, image

    def _aborted(self, what: str) -> CommandResult:
        return CommandResult.nack(Status.SAFETY_STOP,
                                  f"{what} interrupted by a safety stop")

    def _disable(self, ids: Iterable[int], gen: int | None, controlword: int) -> None:
        """Idle control mode, brake engaged and ``controlword`` for ``ids``."""
        ids = list(ids)
        outputs = self.cyclic.outputs
        rows = outputs.rows()
        with outputs.lock:
            if gen is not None and gen != self._gen:
                return
            self._note_state_write()
            self._release_held(ids)
            self._note_disable(ids)
            for n in ids:
                rp = self._rp[n]
                row = rows[n]
                row[rp.control_mode] = int(ControlMode.IDLE)
                row[rp.brake] = BRAKE_ENGAGE
                row[rp.controlword] = controlword

    def check_stop(self, ids: Sequence[int]) -> tuple[list[int], CommandResult | None]:
        """The motors STOP_MOTORS acts on, or its refusal. A subset of the started motors
        is refused: the state machine has no 'some motors stopped' state."""
        wanted, refusal = self._motor_set(ids)
        if refusal is not None:
            return wanted, refusal
        rest = [n for n in self._started if n not in wanted]
        if rest:
            return wanted, CommandResult.nack(
                Status.OUT_OF_RANGE, f"stopping only some motors would leave motor(s) "
                                     f"{_names(rest)} running in MOTORS_STOPPED; stop every "
                                     "started motor (an empty list does)")
        return wanted, None

    def stop_motors(self, ids: Sequence[int]) -> CommandResult:
        """STOP_MOTORS: control mode idle, brake engaged, disable operation, then wait
        until no listed drive is OPERATION ENABLED."""
        wanted, refusal = self.check_stop(ids)
        if refusal is not None:
            return refusal
        gen = self._gen
        self._disable(wanted, gen, CW_DISABLE_OPERATION)

        def stopped(image: ProcessImage) -> bool:
            return all(drive_state(self.statusword(image, n)) is not
                       DriveState.OPERATION_ENABLED for n in wanted)

        try:
            ok, image = self._wait(stopped, self.stop_timeout_s, gen)
        except _Aborted:
            return self._aborted("STOP_MOTORS")
        if not ok:
            bad = [n for n in wanted if drive_state(self.statusword(image, n))
                   is DriveState.OPERATION_ENABLED]
            return CommandResult.nack(
                Status.TIMEOUT, f"drive(s) still operation enabled after "
                                f"{self.stop_timeout_s:.1f} s: {_names(bad)}")
        return CommandResult.ok()

    def safe_stop(self) -> list[int]:
        """The safety recovery's outputs, for the NEXT RPDOs: every drive to idle control
        mode with its brake engaged; started drives get disable operation, the others
        disable voltage. Interrupts any waiting command. Any thread, non-blocking.

        :return: the drives that were started.
        """
        outputs = self.cyclic.outputs
        started = set(self._started)
        with outputs.lock:
            self._gen += 1
            self._write_safe_outputs(self.drive_ids, started)
        return sorted(started)

    def _note_state_write(self) -> None:
        """A write that changes the drives' state went into the output rows: images
        before :data:`CONFIRM_CYCLES` from now may still show the state before it."""
        image = self.cyclic.image
        if image is not None:
            self._settled_from = max(self._settled_from, image.cycle + CONFIRM_CYCLES)

    def _note_disable(self, ids: Iterable[int]) -> None:
        """A write takes these drives out of OPERATION ENABLED (output lock held): until
        an image shows it, their OPERATION ENABLED is an old answer."""
        image = self.cyclic.image
        cycle = image.cycle if image is not None else 0
        for n in ids:
            self._disable_unseen[n] = cycle

    def _write_safe_outputs(self, ids: Iterable[int], started: set[int]) -> None:
        """Idle control mode, brake engaged, disable operation for the ``started`` drives
        and disable voltage for the others, in the output rows (output lock held)."""
        ids = list(ids)
        self._note_state_write()
        self._release_held(ids)
        self._note_disable(ids)
        rows = self.cyclic.outputs.rows()
        for n in ids:
            rp = self._rp[n]
            row = rows[n]
            row[rp.control_mode] = int(ControlMode.IDLE)
            row[rp.brake] = BRAKE_ENGAGE
            row[rp.controlword] = (CW_DISABLE_OPERATION if n in started
                                   else CW_DISABLE_VOLTAGE)

    def safe_stop_drives(self, drive_ids: Iterable[int], why: str) -> list[int]:
        """The safety recovery of some drives only (``safety.scope: arm``), for the NEXT
        RPDOs: as :meth:`safe_stop` for these drives, the others keep their outputs. They
        leave the started set: a reference or command naming one is refused, saying
        ``why``, until motors are started again. Interrupts any waiting command (it may
        wait for one of them). Any thread, non-blocking.

        :return: the drives among them that were started.
        """
        outputs = self.cyclic.outputs
        ids = [n for n in drive_ids if n in self._rp]
        with outputs.lock:
            self._gen += 1
            started = [n for n in self._started if n in ids]
            self._write_safe_outputs(ids, set(started))
            for n in ids:
                self._started_mode[n] = 0
                self._guard.disarm(n)
            for n in started:
                self._stopped_why[n] = why
            self._started = tuple(n for n in self._started if n not in started)
        return sorted(started)

    def all_idle(self) -> None:
        """Every drive to disable voltage, idle mode, brake engaged (start-up state)."""
        self._disable(self.drive_ids, None, CW_DISABLE_VOLTAGE)

    # --- brakes -------------------------------------------------------------------

    def set_brakes(self, ids: Sequence[int], release: bool) -> CommandResult:
        """RELEASE_BRAKES / ENGAGE_BRAKES: set the demand (0x2006) and wait until every
        listed brake status confirms it. A release that is not confirmed in time is
        taken back (brakes engaged again) and NACKed TIMEOUT with each drive's status."""
        wanted, refusal = self._motor_set(ids)
        if refusal is not None:
            return refusal
        gen = self._gen
        demand, expected = ((BRAKE_RELEASE, BrakeStatus.RELEASED) if release
                            else (BRAKE_ENGAGE, BrakeStatus.ENGAGED))
        what = "release" if release else "engage"
        outputs = self.cyclic.outputs
        rows = outputs.rows()
        with outputs.lock:
            if gen != self._gen:
                return self._aborted(f"brake {what}")
            for n in wanted:
                rows[n][self._rp[n].brake] = demand

        def confirmed(image: ProcessImage) -> bool:
            return all(self.brake_status(image, n) is expected for n in wanted)

        try:
            ok, image = self._wait(confirmed, self.brake_timeout_s, gen,
                                   min_cycles=CONFIRM_CYCLES)
        except _Aborted:
            return self._aborted(f"brake {what}")
        if ok:
            return CommandResult.ok()
        bad = [n for n in wanted if self.brake_status(image, n) is not expected]
        if release:
            with outputs.lock:
                if gen == self._gen:
                    for n in wanted:
                        rows[n][self._rp[n].brake] = BRAKE_ENGAGE
        details = "; ".join(f"{n} {self.brake_status(image, n).name}" for n in bad)
        return CommandResult.nack(
            Status.TIMEOUT, f"brake {what} not confirmed within {self.brake_timeout_s:.1f} s "
                            f"by drive(s): {details}"
                            + ("; brakes engaged again" if release else ""))

    # --- fault reset -----------------------------------------------------------------

    def reset_faults(self, ids: Sequence[int]) -> CommandResult:
        """RESET_FAULTS: a CiA 402 fault reset of drives that are not running (empty:
        every drive). Controlword 0x80 (a rising edge of bit 7 after disable voltage)
        until every listed drive shows neither FAULT (nor FAULT REACTION ACTIVE) nor a
        fault bit other than warnings for :data:`CONFIRM_CYCLES` images in a row, then
        disable voltage again. A drive whose cause is still there faults again: NACK
        TIMEOUT naming it and its fault bits."""
        wanted = list(ids) if ids else list(self.drive_ids)
        unknown = self._unknown(wanted)
        if unknown:
            return CommandResult.nack(Status.UNKNOWN_MOTOR,
                                      f"motor {self._not_on_bus_reason(unknown)}")
        try:
            running = [n for n in self.operation_enabled(self._image()) if n in wanted]
        except MasterError as exc:
            return CommandResult.nack(Status.INTERNAL, f"no process image: {exc}")
        if running:
            return CommandResult.nack(Status.WRONG_STATE,
                                      f"motor(s) {_names(running)} are operation enabled: "
                                      "stop them first (a fault reset never runs under a "
                                      "controller)")
        gen = self._gen
        # the edge needs a 0 the drive has seen first: a reset right after another one
        # (0x80 then 0x00 in the same cycle) would be no edge, and reset nothing
        self._disable(wanted, gen, CW_DISABLE_VOLTAGE)
        try:
            self._wait(lambda image: True, self.stop_timeout_s, gen,
                       min_cycles=CONFIRM_CYCLES - 1)
        except _Aborted:
            return self._aborted("RESET_FAULTS")
        self._disable(wanted, gen, CW_FAULT_RESET)
        clean_images = [0]

        def clean(image: ProcessImage) -> bool:
            values = image.values
            for n in wanted:
                tp = self._tp[n]
                row = values[tp.slot]
                if int(row[tp.statusword]) & 0x4F in (0x08, 0x0F) or (
                        tp.fault_bits is not None
                        and int(row[tp.fault_bits]) & ~_WARNING_BITS):
                    clean_images[0] = 0
                    return False
            clean_images[0] += 1
            return clean_images[0] >= CONFIRM_CYCLES

        try:
            ok, image = self._wait(clean, self.stop_timeout_s, gen, min_cycles=CONFIRM_CYCLES)
        except _Aborted:
            return self._aborted("RESET_FAULTS")
        finally:
            self._disable(wanted, gen, CW_DISABLE_VOLTAGE)
        if ok:
            return CommandResult.ok()
        return CommandResult.nack(
            Status.TIMEOUT, f"fault(s) still present after a fault reset and "
                            f"{self.stop_timeout_s:.1f} s (the cause is still there): "
                            + "; ".join(self.describe_drive(image, n) for n in wanted
                                        if self.faulted(image, [n])
                                        or self._fault_bits(image, n) & ~_WARNING_BITS))

    def _fault_bits(self, image: ProcessImage, node_id: int) -> int:
        tp = self._tp[node_id]
        return 0 if tp.fault_bits is None else int(image.values[tp.slot][tp.fault_bits])

    # --- gains, LEDs ----------------------------------------------------------------

    @property
    def gains_by_sdo(self) -> bool:
        """Some drive's RPDOs leave a gain out (classical CAN): SET_GAINS then writes it by
        SDO, which waits for the bus (run it in the worker thread)."""
        return bool(self._sdo_gain_mask.any())

    def set_gains(self, motors: Sequence[MotorGains]) -> CommandResult:
        """SET_GAINS: new gains for started motors (the next RPDO carries them; a gain no
        RPDO carries is written by SDO first, see :attr:`gains_by_sdo`)."""
        wanted, refusal = self._motor_set([m.motor_id for m in motors])
        if refusal is not None:
            return refusal
        if len(set(wanted)) != len(wanted):
            return CommandResult.nack(Status.BAD_REQUEST, "a motor is listed more than once")
        for m in motors:
            if not all(math.isfinite(g) for g in m.gains):
                return CommandResult.nack(Status.OUT_OF_RANGE,
                                          f"motor {m.motor_id}: gains must be finite")
        problems = [p for m in motors for p in self.motion_limits.gain_problems(
            m.motor_id, self.started_mode(m.motor_id), m.gains)]
        if problems:
            return CommandResult.nack(Status.OUT_OF_RANGE, "; ".join(problems))
        refusal = self._write_sdo_gains(motors)
        if refusal is not None:
            return refusal
        outputs = self.cyclic.outputs
        rows = outputs.rows()
        with outputs.lock:
            for m in motors:
                row = rows[m.motor_id]
                for k, pos in self._rp[m.motor_id].mapped_gains:
                    row[pos] = float(m.gains[k])
        return CommandResult.ok()

    def _write_sdo_gains(self, motors: Sequence[MotorGains | MotorStart]
                         ) -> CommandResult | None:
        """Write the gains no RPDO carries (0x2002:k) over SDO where they change
        (worker thread). None: done; else the NACK."""
        for m in motors:
            n = m.motor_id
            for k in np.flatnonzero(self._sdo_gain_mask[n]):
                gain = float(m.gains[k])
                if self._sdo_gains[n, k] == gain:
                    continue
                try:
                    self.master.sdo_write(n, (0x2002, int(k) + 1), gain)
                except SdoError as exc:
                    return CommandResult.nack(
                        Status.SDO_ABORT if isinstance(exc, SdoAbortError) else Status.TIMEOUT,
                        f"motor {n}: writing gain {k + 1} (0x2002:{k + 1}, not in the "
                        f"RPDOs) by SDO: {exc}")
                self._sdo_gains[n, k] = gain
        return None

    def set_leds(self, node_ids: Sequence[int], on: bool) -> CommandResult:
        """SET_LEDS: the 0x2008 led of drives (empty: every drive)."""
        wanted = list(node_ids) if node_ids else list(self._led_ids)
        bad = [n for n in wanted if n not in self._led_ids]
        if bad:
            return CommandResult.nack(Status.UNKNOWN_MOTOR,
                                      f"node(s) {_names(bad)} have no LED on the bus "
                                      f"(LEDs: drives {_names(self._led_ids)})")
        outputs = self.cyclic.outputs
        rows = outputs.rows()
        with outputs.lock:
            for n in wanted:
                pos = self._rp[n].led
                if pos is not None:
                    rows[n][pos] = 1 if on else 0
        return CommandResult.ok()

    # --- references -----------------------------------------------------------------

    def apply_references(self, refs: SetMotorRefs) -> str | None:
        """Validate a reference message and store it for the next RPDOs.

        Records of motors a per-arm safety stop stopped (:meth:`safe_stop_drives`) are
        left out, the others applied: a message sent before the client heard of the stop
        still drives the arms that run on.

        :return: None when applied, else why the whole message was rejected (nothing of
            it is applied).
        """
        rec = refs.records
        if self._stopped_why:
            keep = ~np.isin(rec["motor_id"], list(self._stopped_why))
            if not keep.all():
                if not keep.any():
                    first = int(rec["motor_id"][0])
                    return (f"motor {first} was stopped by {self._stopped_why[first]}: stop "
                            "the motors and start them again to use it")[:512]
                rec = rec[keep]
        ids = rec["motor_id"].astype(np.intp)
        if not self._known[ids].all():
            bad = [int(i) for i in ids if not self._known[i]]
            return f"motor {self._not_on_bus_reason(bad)}"
        started = self._started_mode[ids]
        modes = rec["control_mode"].astype(np.int16)
        if not (modes == started).all():
            i = int(np.flatnonzero(modes != started)[0])
            if started[i] == 0:
                return f"motor {int(ids[i])} is not started"
            return (f"motor {int(ids[i])}: reference for control mode "
                    f"{_mode_name(int(modes[i]))}, started in {_mode_name(int(started[i]))}")
        pos = rec["position_ref_rad"].astype(np.float64)
        vel = rec["velocity_ref_rad_s"].astype(np.float64)
        tor = rec["torque_ref_Nm"].astype(np.float64)
        gains = rec["gains"]
        if not (np.isfinite(pos).all() and np.isfinite(vel).all() and np.isfinite(tor).all()
                and np.isfinite(gains).all()):
            return "NaN or infinite reference or gain"
        bad_gains = self.motion_limits.record_gain_problems(ids, modes, gains)
        if bad_gains:
            return "; ".join(bad_gains)
        sdo_only = self._sdo_gain_mask[ids]
        if sdo_only.any():
            # compared as the float32 the drive holds (0x2002 is REAL32)
            changed = sdo_only & (gains.astype(np.float32)
                                  != self._sdo_gains[ids].astype(np.float32))
            if changed.any():
                i, k = (int(v) for v in np.argwhere(changed)[0])
                return (f"motor {int(ids[i])}: gain {k + 1} is {float(gains[i, k]):g}, but "
                        f"the drive has {float(self._sdo_gains[ids[i], k]):g} and no RPDO "
                        "carries it on this bus (classical CAN): change it with SET_GAINS")
        problem = self._limits.check(ids, started, pos, vel, tor)
        if problem is not None:
            return problem
        problem = self._guard.check(ids, pos)
        if problem is not None:
            return problem
        self._store(ids.tolist(), pos.tolist(), vel.tolist(), tor.tolist(), gains.tolist(),
                    rec["aux_op"])
        return None

    @property
    def first_ref_max_jump_rad(self) -> float:
        """How far a motor's first position reference after a start may lie from where
        its joint has been since (0: no check)."""
        return self._guard.max_jump_rad

    @property
    def refs_jump_refused(self) -> int:
        """First references refused for starting too far from the measured position."""
        return self._guard.refused

    @property
    def awaiting_first_refs(self) -> bool:
        """Some started motor's first position reference is still to come."""
        return self._guard.awaiting

    def track_measured(self, image: ProcessImage) -> None:
        """Widen each waiting motor's range of measured positions (cyclic thread, every
        cycle while :attr:`awaiting_first_refs`)."""
        guard = self._guard
        armed, lo, hi = guard.armed, guard.seen_lo, guard.seen_hi
        values = image.values
        for n in self._started:
            if not armed[n]:
                continue
            tp = self._tp[n]
            if tp.link_position is None or n in image.missing:
                continue
            q = float(values[tp.slot][tp.link_position])
            if q < lo[n]:
                lo[n] = q
            elif q > hi[n]:
                hi[n] = q

    # --- controlled stop (comm-break ladder) -------------------------------------------

    def begin_controlled_stop(self, image: ProcessImage, now: float,
                              duration_s: float) -> StopPlan:
        """Sample the started drives' measured position and velocity for a controlled
        stop of ``duration_s`` from ``now``; :meth:`controlled_stop_step` applies it."""
        motors = []
        for n in self._started:
            mode = int(self._started_mode[n])
            tp = self._tp[n]
            if mode not in RAMPED_MODES or tp.link_position is None:
                continue
            row = image.values[tp.slot]
            v0 = float(row[tp.link_velocity]) if tp.link_velocity is not None else 0.0
            motors.append(stop_motor(n, mode, float(row[tp.link_position]), v0,
                                     float(self._limits.vel_max[n]),
                                     self._limits.position_bounds(n)))
        return StopPlan(now, duration_s, self._gen, motors)

    def controlled_stop_step(self, plan: StopPlan, now: float) -> bool:
        """Write this cycle's references of a controlled stop (next RPDOs).

        :return: False once a safety stop ended the plan (nothing written).
        """
        if plan.generation != self._gen:
            return False
        scale, refs = plan.references(now)
        outputs = self.cyclic.outputs
        rows = outputs.rows()
        with outputs.lock:
            if plan.generation != self._gen:
                return False
            for n, velocity, position in refs:
                rp = self._rp[n]
                row = rows[n]
                row[rp.velocity] = velocity
                if position is not None:
                    row[rp.position] = position
        plan.steps += 1
        plan.done = scale == 0.0
        return True

    # --- references, stored -------------------------------------------------------------

    def _store(self, ids: list[int], pos: list[float], vel: list[float], tor: list[float],
               gains: list[list[float]], aux: npt.NDArray[Any]) -> None:
        outputs = self.cyclic.outputs
        rows = outputs.rows()
        rp_of = self._rp
        all_gains = self._all_gains
        any_aux = bool(aux.any())
        with outputs.lock:
            for i, n in enumerate(ids):
                rp = rp_of[n]
                row = rows[n]
                row[rp.position] = pos[i]
                row[rp.velocity] = vel[i]
                row[rp.torque] = tor[i]
                g = gains[i]
                p = all_gains.get(n)
                if p is not None:
                    row[p[0]], row[p[1]], row[p[2]], row[p[3]], row[p[4]] = g[0], g[1], \
                        g[2], g[3], g[4]
                else:
                    for k, at in rp.mapped_gains:
                        row[at] = g[k]
            if any_aux:
                for i, n in enumerate(ids):
                    op = int(aux[i])
                    rp = rp_of[n]
                    if op == AuxOp.BRAKE_RELEASE:
                        rows[n][rp.brake] = BRAKE_RELEASE
                    elif op == AuxOp.BRAKE_ENGAGE:
                        rows[n][rp.brake] = BRAKE_ENGAGE
                    elif op in (AuxOp.LED_ON, AuxOp.LED_OFF) and rp.led is not None:
                        rows[n][rp.led] = 1 if op == AuxOp.LED_ON else 0

    # --- SDO ----------------------------------------------------------------------

    def sdo_read(self, items: Sequence[SdoKey]) -> CommandResult:
        """SDO_READ (:meth:`SdoCommands.read <marmctl.server.sdo_commands.SdoCommands.read>`)."""
        return self._sdo.read(items)

    def sdo_write(self, items: Sequence[SdoAssignment]) -> CommandResult:
        """SDO_WRITE (:meth:`SdoCommands.write
        <marmctl.server.sdo_commands.SdoCommands.write>`)."""
        return self._sdo.write(items)

    def sdo_info(self, node_id: int) -> CommandResult:
        """SDO_INFO: a node's object dictionary from its EDS."""
        return self._sdo.info(node_id)

    # --- helpers for the core -------------------------------------------------------

    def operation_enabled(self, image: ProcessImage) -> list[int]:
        """Drives whose statusword says OPERATION ENABLED."""
        return [n for n in self.drive_ids
                if drive_state(self.statusword(image, n)) is DriveState.OPERATION_ENABLED]


def _mode_name(value: int) -> str:
    try:
        return ControlMode(value).name
    except ValueError:
        return f"0x{value:02X}"
