"""One emulated CANopen slave: object store + SDO server + NMT + heartbeat + EMCY + PDOs.

Theory of operation
-------------------
A :class:`Slave` owns no thread and no bus. The emulator's receive thread hands it the
frames addressed to it (:meth:`Slave.on_nmt`, :meth:`Slave.on_sdo`, :meth:`Slave.on_rpdo`)
and calls it at every SYNC (:meth:`Slave.sample_tpdos`, then :meth:`Slave.apply_rpdos`);
the emulator's timer thread calls :meth:`Slave.poll` for the heartbeat and the SDO timeout
(it returns the frames, which the emulator sends as one batch).
Outgoing frames go through the ``transmit`` callable the emulator provides. The emulator holds
the shared object lock around every call that reads or writes objects.

NMT follows :mod:`slave_emulators.nmt`. A reset node reloads every object (EDS defaults,
factory values, then the stored parameters) and resets the application; a reset
communication reloads only 0x1000-0x1FFF; both send the boot-up message and enter
PRE-OPERATIONAL. The PDO mappings are compiled at NMT start and whenever their
parameters are rewritten outside OPERATIONAL (where such writes abort with 0x08000022).

On a CAN FD bus (``bus.fd: true``, the default) every PDO is an FD frame, also one that
would fit 8 bytes (CANopen FD). On a classical bus (``fd=False``) every frame is classical,
a PDO maps at most 8 bytes, and the node's factory default mapping is its classical one
(:meth:`Slave.classical_pdo_layout`: by default PDO 1's EDS mapping cut into PDOs 1..n of
8 bytes; the drive has its own, docs/object-dictionary.md).

Every write goes through one path, whatever carries it: the store validates the value,
it is stored, and the write hook of the object (if any) makes it take effect. An SDO
download does it at once; RPDO data is stored on receipt and written at the next SYNC
(transmission types 0-240) or at once (254/255). A value an RPDO carries that the
object refuses is dropped (``on_pdo_value_rejected``), the rest of the PDO is applied.

The cyclic path is cheap because most of an RPDO repeats: each RPDO is compiled once more
into an apply plan (per mapped object: store only, EDS range inline, or the generic check
+ hook path) and remembers the bytes it last applied. A field whose bytes did not change
is skipped when the write would change nothing: the object has no hook, or a hook
registered ``repeatable`` (writing the value again is a no-op unless something happened
since), and nothing happened since the last application. "Something happened" is the
node's RPDO generation, bumped by :meth:`Slave.invalidate_rpdo_cache`: every write that
is not an RPDO's (SDO, internal), NMT state changes, resets, PDO recompilation, and the
device's own events (a drive's state transitions, a controlword it had not seen). An
application during which the generation moved leaves the plan dirty: the next one applies
everything again. The result is the same as applying every field every time.

Subclasses (drive, sensors) add their objects' hooks and validators and override
:meth:`application_reset`, :meth:`control`, :meth:`measure` and :meth:`on_sync`.
"""

from __future__ import annotations

import logging
import re
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import can
from canopen.objectdictionary.datatypes import NUMBER_TYPES

from . import emcy as emcy_codes
from .emcy import EmcyProducer
from .nmt import IllegalTransition, NmtEvent, NmtState, emcy_allowed, sdo_allowed
from .nmt import transition as nmt_transition
from .od_store import AbortCode, Key, ObjectInfo, ObjectStore, SdoAbort, Value, WriteSource
from .pdo import (
    PDO_NOT_VALID,
    RPDO_COMM,
    RPDO_MAP,
    TPDO_COMM,
    TPDO_MAP,
    CompiledPdo,
    PdoEngine,
    classical_split,
    compile_pdo,
    is_pdo_parameter,
    pdo_numbers,
)
from .persistence import ParameterStorage, StorageError
from .sdo_server import SdoServer
from .topology import NodeSpec

LOG = logging.getLogger(__name__)

#: Write hook: makes a stored value take effect; may raise SdoAbort to refuse it (the
#: old value is then put back).
Hook = Callable[[Key, Value, WriteSource], None]
Transmit = Callable[[Sequence[can.Message]], None]

SAVE_SIGNATURE = 0x65766173  # "save"
LOAD_SIGNATURE = 0x64616F6C  # "load"
SERIAL_NUMBER_BASE = 0x4D000000


def _classic(cob_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=cob_id, data=data, is_extended_id=False, check=False)


def _fd_frame(cob_id: int, data: bytes) -> can.Message:
    """A CAN FD frame carrying ``data`` as ``bytes``.

    python-can stores ``bytearray`` data, which ``copy.deepcopy`` (what the ``virtual``
    interface does for every receiver) copies through ``__reduce_ex__``: ~7 µs a frame
    against ~2 µs for immutable ``bytes``. Every bus we send to only reads ``data``.
    """
    msg = can.Message(
        arbitration_id=cob_id, is_extended_id=False, is_fd=True, bitrate_switch=True, check=False
    )
    msg.data = data  # type: ignore[assignment]
    msg.dlc = len(data)
    return msg


def _classical_frame(cob_id: int, data: bytes) -> can.Message:
    """A classical CAN frame carrying ``data`` (at most 8 bytes) as ``bytes`` (see
    :func:`_fd_frame`)."""
    msg = can.Message(arbitration_id=cob_id, is_extended_id=False, check=False)
    msg.data = data  # type: ignore[assignment]
    msg.dlc = len(data)
    return msg


# Field kinds of an RPDO apply plan.
_PLAIN = 0  # store the value
_RANGE = 1  # EDS limits only: checked inline, then stored
_CHECKED = 2  # validators (and maybe a hook): the store's check, then store / Slave.write
_HOOKED = 3  # a hook, nothing to check: Slave.write
_UNSIGNED = {1: "B", 2: "H", 4: "I", 8: "Q"}
_FORMAT_ITEM = re.compile(r"(\d*)([a-zA-Z?])")


def _raw_format(fmt: str) -> str:
    """The layout of ``fmt`` with every field as an unsigned int of its size (bit-exact
    comparison of two frames field by field: -0.0 differs from 0.0, NaN equals itself)."""
    out = [fmt[0]] if fmt[:1] in "<>!=@" else []
    for count, char in _FORMAT_ITEM.findall(fmt):
        if char == "x":
            out.append(count + char)
        else:
            out.append(count + _UNSIGNED[struct.calcsize("<" + char)])
    return "".join(out)


@dataclass
class _RpdoPlan:
    """How to apply one compiled RPDO, and what it applied last."""

    pdo: CompiledPdo
    raw: struct.Struct
    #: Per mapped object: key, info, kind, low, high, hook, skippable.
    fields: tuple[
        tuple[Key, ObjectInfo, int, float | None, float | None, Hook | None, bool], ...
    ]
    #: Every field can be skipped when unchanged (no non-repeatable hook).
    all_skippable: bool
    last_data: bytes = b""
    last_raw: tuple[int, ...] = ()
    #: The node's RPDO generation the last application left valid (-1: dirty).
    generation: int = -1


class Slave:
    """A generic CANopen slave built from an EDS.

    :param spec: node id, class, name and EDS of the node.
    :param lock: the object lock (shared by the emulator's nodes).
    :param transmit: sends frames on the emulator bus.
    :param storage: where stored parameters live.
    :param clock: wall clock (heartbeat, SDO timeout).
    :param sdo_timeout_s: a segmented transfer idle this long is aborted.
    :param fd: the bus is CAN FD; ``False``: classical CAN only (PDOs of at most 8 bytes,
        the classical default mapping).
    """

    device_class = "generic"
    #: Skip the RPDO fields whose bytes did not change when that changes nothing (see
    #: the module notes); ``False`` writes every field every time (the reference the
    #: tests compare the fast path with).
    skip_unchanged_rpdo_fields = True

    def __init__(
        self,
        spec: NodeSpec,
        *,
        lock: threading.RLock,
        transmit: Transmit,
        storage: ParameterStorage,
        clock: Callable[[], float] = time.monotonic,
        sdo_timeout_s: float = 1.0,
        fd: bool = True,
    ) -> None:
        self.spec = spec
        self.fd = fd
        self._pdo_frame = _fd_frame if fd else _classical_frame
        self.node_id = spec.node_id
        self.name = spec.name
        self.store = ObjectStore.from_eds(spec.eds_path, spec.node_id, lock)
        self._transmit = transmit
        self._storage = storage
        self._clock = clock
        self.nmt_state = NmtState.INITIALISING
        #: Dropped from the bus (fault injection): sends nothing, ignores every frame.
        self.silent = False
        self.sdo = SdoServer(self.store, self._commit_sdo, timeout_s=sdo_timeout_s)
        self.pdo = PdoEngine(self.store, fd=fd)
        self.emcy = EmcyProducer(
            self.store, self._send_classic, lambda: emcy_allowed(self.nmt_state)
        )
        self._hooks: dict[Key, Hook] = {}
        self._repeatable: set[Key] = set()
        self._next_heartbeat = 0.0
        self._rpdo_plans: dict[int, _RpdoPlan] = {}
        self._rpdo_generation = 0
        self._tpdo_messages: dict[int, can.Message] = {}
        #: Called when the RPDO COB-IDs may have changed (the emulator re-routes).
        self.on_pdo_config_changed: Callable[[Slave], None] | None = None
        #: Counters.
        self.tpdos_sent = 0
        self.rpdos_applied = 0
        #: RPDOs applied that repeated the last one while nothing had happened (no-ops).
        self.rpdos_unchanged = 0
        self.heartbeats_sent = 0
        self.bootups_sent = 0
        if (0x1018, 4) in self.store:
            self.store.set_factory_default((0x1018, 4), SERIAL_NUMBER_BASE + self.node_id)
        if not fd:
            self._set_classical_pdo_defaults()
        self._install_communication_hooks()

    # ------------------------------------------------------------------ classical CAN
    def classical_pdo_layout(self, *, receive: bool) -> list[list[int]] | None:
        """The mapping entries of PDOs 1..n on a classical CAN bus (``None``: keep the
        EDS defaults). By default: PDO 1's EDS mapping, cut into 8-byte PDOs while the
        EDS has PDO records for them (what does not fit is left out)."""
        numbers = pdo_numbers(self.store, receive=receive)
        if not numbers:
            return None
        mapping = RPDO_MAP if receive else TPDO_MAP
        values = self.store.values
        entries = [int(values[(mapping, sub)])
                   for sub in range(1, int(values[(mapping, 0)]) + 1)]
        if sum(e & 0xFF for e in entries) <= 64:
            return None
        return classical_split(entries, len(numbers))

    def _set_classical_pdo_defaults(self) -> None:
        """Make the classical layout the factory default mapping: PDO n maps layout n
        and is enabled at its EDS COB-ID; the node's further PDOs are disabled."""
        store = self.store
        for receive in (False, True):
            layout = self.classical_pdo_layout(receive=receive)
            if layout is None:
                continue
            comm, mapping = (RPDO_COMM, RPDO_MAP) if receive else (TPDO_COMM, TPDO_MAP)
            for number in pdo_numbers(store, receive=receive):
                entries = layout[number - 1] if number <= len(layout) else []
                cob = int(store.values[(comm + number - 1, 1)])
                store.set_factory_default(
                    (comm + number - 1, 1),
                    cob & ~PDO_NOT_VALID if entries else cob | PDO_NOT_VALID)
                store.set_factory_default((mapping + number - 1, 0), 0)
                for sub, entry in enumerate(entries, start=1):
                    store.set_factory_default((mapping + number - 1, sub), entry)
                store.set_factory_default((mapping + number - 1, 0), len(entries))

    # ------------------------------------------------------------------ hooks
    def add_hook(self, key: Key, hook: Hook, *, repeatable: bool = False) -> None:
        """Make writes of ``key`` take effect through ``hook`` (one hook per object).

        :param repeatable: writing the value the hook saw last, again, changes nothing
            unless :meth:`invalidate_rpdo_cache` was called since (the hook calls it
            itself when it changes state that makes a repeated write act differently).
            An RPDO then skips the object while its bytes do not change.
        """
        self.store.info(key)
        self._hooks[key] = hook
        if repeatable:
            self._repeatable.add(key)
        else:
            self._repeatable.discard(key)
        self._rpdo_plans.clear()

    def invalidate_rpdo_cache(self) -> None:
        """Something changed how writes act (or an object an RPDO maps): the next RPDO
        application writes every field again."""
        self._rpdo_generation += 1

    def _install_communication_hooks(self) -> None:
        store = self.store
        if (0x1010, 1) in store:
            store.add_validator((0x1010, 1), self._signature_validator(SAVE_SIGNATURE))
            self.add_hook((0x1010, 1), self._on_store_command)
        if (0x1011, 1) in store:
            store.add_validator((0x1011, 1), self._signature_validator(LOAD_SIGNATURE))
            self.add_hook((0x1011, 1), self._on_restore_command)
        if (0x1003, 0) in store:
            store.add_validator((0x1003, 0), self._zero_only)
            self.add_hook((0x1003, 0), lambda key, value, source: self.emcy.clear_history())
        if (0x1017, 0) in store:
            self.add_hook((0x1017, 0), self._on_heartbeat_time)
        for info in store:
            if is_pdo_parameter(info.index) and info.writable:
                store.add_validator(info.key, self._pdo_config_validator)
                self.add_hook(info.key, self._on_pdo_parameter)

    @staticmethod
    def _signature_validator(signature: int) -> Callable[[Value], None]:
        def check(value: Value) -> None:
            if value != signature:
                raise SdoAbort(AbortCode.CANNOT_TRANSFER, f"signature 0x{int(value):08X}")

        return check

    @staticmethod
    def _zero_only(value: Value) -> None:
        if value != 0:
            raise SdoAbort(AbortCode.VALUE_RANGE_EXCEEDED, "only 0 clears the error history")

    def _on_store_command(self, key: Key, value: Value, source: WriteSource) -> None:
        self.store.set(key, 1)
        parameters = {k: self.store.get(k) for k in self.store.stored_keys()}
        names = {k: self.store.info(k).qualname for k in parameters}
        try:
            self._storage.save(self.node_id, parameters, names)
        except StorageError as exc:
            raise SdoAbort(AbortCode.CANNOT_TRANSFER, str(exc)) from exc

    def _on_restore_command(self, key: Key, value: Value, source: WriteSource) -> None:
        self.store.set(key, 1)
        try:
            self._storage.clear(self.node_id)
        except StorageError as exc:
            raise SdoAbort(AbortCode.CANNOT_TRANSFER, str(exc)) from exc

    def _on_heartbeat_time(self, key: Key, value: Value, source: WriteSource) -> None:
        self._next_heartbeat = self._clock() + int(value) / 1000.0

    def _pdo_config_validator(self, value: Value) -> None:
        if self.nmt_state is NmtState.OPERATIONAL:
            raise SdoAbort(
                AbortCode.CANNOT_TRANSFER_DEVICE_STATE,
                "PDO parameters can only change outside OPERATIONAL",
            )

    def _on_pdo_parameter(self, key: Key, value: Value, source: WriteSource) -> None:
        index, subindex = key
        is_mapping = RPDO_MAP <= index < RPDO_MAP + 0x200 or TPDO_MAP <= index < TPDO_MAP + 0x200
        if subindex == 0 and is_mapping:
            receive = index < TPDO_MAP
            number = index - (RPDO_MAP if receive else TPDO_MAP) + 1
            # raises SdoAbort: rolled back
            compile_pdo(self.store, number, receive=receive, fd=self.fd)
        self._compile_pdos()

    # ------------------------------------------------------------------ writes
    def _commit_sdo(self, info: ObjectInfo, value: Value) -> None:
        self.write(info.key, value, WriteSource.SDO)

    def write(self, key: Key, value: Value, source: WriteSource = WriteSource.INTERNAL) -> None:
        """Store an already validated value and make it take effect.

        :raises SdoAbort: if the object's hook refuses it (the old value is kept).
        """
        if source is not WriteSource.PDO:
            self.invalidate_rpdo_cache()
        values = self.store.values
        old = values[key]
        values[key] = value
        hook = self._hooks.get(key)
        if hook is not None:
            try:
                hook(key, value, source)
            except SdoAbort:
                values[key] = old
                raise

    def on_pdo_value_rejected(self, key: Key, code: int) -> None:
        """An RPDO carried a value ``key`` refuses (override to flag it)."""
        LOG.debug("node %d: RPDO value for 0x%04X:%d refused (0x%08X)", self.node_id, *key, code)

    # ------------------------------------------------------------------ frames
    def _send_classic(self, cob_id: int, data: bytes) -> None:
        if not self.silent:
            self._transmit((_classic(cob_id, data),))

    def on_nmt(self, command: int) -> None:
        """An NMT command addressed to this node (or to all)."""
        if self.silent:
            return
        try:
            event = NmtEvent(command)
            target = nmt_transition(self.nmt_state, event)
        except (ValueError, IllegalTransition):
            return
        if event is NmtEvent.RESET_NODE:
            self.reset(application=True)
            return
        if event is NmtEvent.RESET_COMMUNICATION:
            self.reset(application=False)
            return
        old, self.nmt_state = self.nmt_state, target
        self.invalidate_rpdo_cache()
        if target is NmtState.OPERATIONAL and old is not NmtState.OPERATIONAL:
            self._compile_pdos()
        elif old is NmtState.OPERATIONAL and target is not NmtState.OPERATIONAL:
            self.pdo.clear()
        if old is not target:
            self.on_nmt_state_changed(old, target)

    def on_nmt_state_changed(self, old: NmtState, new: NmtState) -> None:
        """Hook for the application (override)."""

    def on_sdo(self, data: bytes) -> None:
        """An SDO request (COB-ID 0x600 + id)."""
        if self.silent or not sdo_allowed(self.nmt_state):
            return
        response = self.sdo.handle(data, self._clock())
        if response is not None:
            self._send_classic(0x580 + self.node_id, response)

    def on_rpdo(self, cob_id: int, data: bytes) -> None:
        """An RPDO frame routed to this node."""
        if self.silent or self.nmt_state is not NmtState.OPERATIONAL:  # pdo_allowed
            return
        pdo = self.pdo.receive(cob_id, data)
        if pdo is not None:
            self._apply_rpdo(pdo, data)

    def sample_tpdos(self) -> list[can.Message]:
        """The TPDO frames due at this SYNC (empty unless OPERATIONAL)."""
        if self.silent or self.nmt_state is not NmtState.OPERATIONAL:
            return []
        frames = self.pdo.sample()
        self.tpdos_sent += len(frames)
        messages = self._tpdo_messages
        out = []
        for cob, data in frames:
            # One frame object per TPDO, refilled at every SYNC: the emulator's buses
            # (virtual, marmsim) copy or encode a frame before send() returns.
            msg = messages.get(cob)
            if msg is None:
                msg = messages[cob] = self._pdo_frame(cob, data)
            else:
                msg.data = data  # type: ignore[assignment]  # bytes, see _fd_frame
                msg.dlc = len(data)
            out.append(msg)
        return out

    def apply_rpdos(self) -> None:
        """Write the RPDO data received before this SYNC to the objects."""
        if self.nmt_state is not NmtState.OPERATIONAL:
            return
        for pdo, data in self.pdo.take_pending():
            self._apply_rpdo(pdo, data)

    def _apply_rpdo(self, pdo: CompiledPdo, data: bytes) -> None:
        if len(data) < pdo.length:
            self.emcy.report(emcy_codes.PDO_LENGTH, emcy_codes.COMMUNICATION)
            return
        if len(data) != pdo.frame_length:
            data = bytes(data[: pdo.frame_length]).ljust(pdo.frame_length, b"\x00")
        plan = self._rpdo_plans.get(pdo.cob_id)
        if plan is None or plan.pdo is not pdo:
            plan = self._rpdo_plan(pdo)
        generation = self._rpdo_generation
        valid = plan.generation == generation and self.skip_unchanged_rpdo_fields
        if valid and plan.all_skippable and data == plan.last_data:
            self.rpdos_applied += 1  # nothing changed, nothing happened: a no-op
            self.rpdos_unchanged += 1
            return
        raw = plan.raw.unpack(data)
        unpacked = pdo.codec.unpack(data)
        last = plan.last_raw if valid else None
        store = self.store
        values = store.values
        for i, (key, info, kind, low, high, hook, skippable) in enumerate(plan.fields):
            if last is not None:
                if self._rpdo_generation != generation:
                    last = None  # a hook changed something: write the rest
                elif skippable and raw[i] == last[i]:
                    continue
            value = unpacked[i]
            if kind == _PLAIN:
                values[key] = value
            elif kind == _RANGE:
                number = float(value)
                if number != number:  # NaN with limits
                    self.on_pdo_value_rejected(key, AbortCode.VALUE_RANGE_EXCEEDED)
                elif high is not None and number > high:
                    self.on_pdo_value_rejected(key, AbortCode.VALUE_TOO_HIGH)
                elif low is not None and number < low:
                    self.on_pdo_value_rejected(key, AbortCode.VALUE_TOO_LOW)
                else:
                    values[key] = value
            elif kind == _HOOKED:
                assert hook is not None
                old = values[key]
                values[key] = value
                try:  # what self.write(key, value, WriteSource.PDO) does
                    hook(key, value, WriteSource.PDO)
                except SdoAbort as exc:
                    values[key] = old
                    self.on_pdo_value_rejected(key, exc.code)
            else:
                try:
                    store.check_range(info, value)
                    if hook is None:
                        values[key] = value
                    else:
                        self.write(key, value, WriteSource.PDO)
                except SdoAbort as exc:
                    self.on_pdo_value_rejected(key, exc.code)
        plan.last_data = data
        plan.last_raw = raw
        plan.generation = generation if self._rpdo_generation == generation else -1
        self.rpdos_applied += 1

    def _rpdo_plan(self, pdo: CompiledPdo) -> _RpdoPlan:
        store = self.store
        fields = []
        for key, info in zip(pdo.keys, pdo.infos, strict=True):
            hook = self._hooks.get(key)
            limited = info.low is not None or info.high is not None
            if store.validators(key) or (hook is not None and limited):
                kind = _CHECKED
            elif hook is not None:
                kind = _HOOKED
            elif limited and info.data_type in NUMBER_TYPES:
                kind = _RANGE
            else:
                kind = _PLAIN
            skippable = hook is None or key in self._repeatable
            fields.append((key, info, kind, info.low, info.high, hook, skippable))
        plan = _RpdoPlan(
            pdo=pdo,
            raw=struct.Struct(_raw_format(pdo.codec.format)),
            fields=tuple(fields),
            all_skippable=all(f[6] for f in fields),
        )
        self._rpdo_plans[pdo.cob_id] = plan
        return plan

    def _compile_pdos(self) -> None:
        self.pdo.compile()
        self._rpdo_plans.clear()
        self.invalidate_rpdo_cache()
        if self.on_pdo_config_changed is not None:
            self.on_pdo_config_changed(self)

    # ------------------------------------------------------------------ boot / reset
    def boot(self) -> None:
        """Power on: load every object, start the application, send the boot-up message."""
        self.reset(application=True)

    def reset(self, *, application: bool) -> None:
        """NMT reset node (``application``) or reset communication."""
        self.nmt_state = NmtState.INITIALISING
        self.invalidate_rpdo_cache()
        self.sdo.reset()
        self.pdo.clear()
        store = self.store
        try:
            stored = self._storage.load(self.node_id) or {}
        except StorageError as exc:
            LOG.warning("node %d: ignoring stored parameters: %s", self.node_id, exc)
            stored = {}
        keys = None if application else [i.key for i in store if 0x1000 <= i.index <= 0x1FFF]
        with store.lock:
            store.reset_to_defaults(keys)
            for key, value in stored.items():
                if key in store and store.info(key).stored and (keys is None or key in keys):
                    try:
                        store.check_range(store.info(key), value, device_checks=False)
                    except SdoAbort as exc:
                        LOG.warning("node %d: stored %s refused: %s", self.node_id, key, exc)
                        continue
                    store.set(key, store.normalise(key, value))
            if application:
                self.emcy.active.clear()
                self.application_reset()
            else:
                store.set((0x1001, 0), self.emcy.error_register())
            self.nmt_state = nmt_transition(self.nmt_state, NmtEvent.BOOT_COMPLETE)
            self._compile_pdos()
        if not self.silent:
            self.bootups_sent += 1
        self._send_classic(0x700 + self.node_id, b"\x00")
        self._next_heartbeat = self._clock() + self.heartbeat_period_s

    # ------------------------------------------------------------------ application
    def application_reset(self) -> None:
        """Reset the device application (power-on / NMT reset node); override."""

    def control(self) -> None:
        """Hand the current demands to the physics, before a physics step; override."""

    def measure(self) -> None:
        """Read the physics back into the objects, after a physics step; override."""

    def on_sync(self) -> None:
        """Per-SYNC bookkeeping of the application (counters); override."""

    # ------------------------------------------------------------------ timers
    @property
    def heartbeat_period_s(self) -> float:
        """Producer heartbeat time (0x1017) in seconds (0: disabled)."""
        if (0x1017, 0) not in self.store:
            return 0.0
        return int(self.store.values[(0x1017, 0)]) / 1000.0

    def poll(self, now: float) -> tuple[float, list[can.Message]]:
        """Heartbeat and SDO timeout housekeeping.

        :return: when this node wants to be polled next, and the frames to send now (the
            heartbeat if due, an SDO abort if a transfer timed out).
        """
        if self.silent:
            return now + 0.05, []
        frames = []
        abort = self.sdo.expire(now)
        if abort is not None:
            frames.append(_classic(0x580 + self.node_id, abort))
        period = self.heartbeat_period_s
        if period <= 0 or self.nmt_state is NmtState.INITIALISING:
            return now + 0.05, frames
        if now >= self._next_heartbeat:
            frames.append(_classic(0x700 + self.node_id, bytes((int(self.nmt_state),))))
            self.heartbeats_sent += 1
            self._next_heartbeat += period
            if self._next_heartbeat <= now:
                self._next_heartbeat = now + period
        wake = self._next_heartbeat
        if self.sdo.busy:
            wake = min(wake, now + 0.05)
        return wake, frames

    def resume(self) -> None:
        """Come back on the bus after :attr:`silent` (heartbeat restarts at once)."""
        self.silent = False
        self._next_heartbeat = self._clock()
