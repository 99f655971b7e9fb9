"""One emulated CANopen slave: object store + SDO server + NMT + heartbeat + EMCY + PDOs.

Theory of operation
-------------------
A :class:`Slave` owns no thread and no bus. The bench's receive thread hands it the
frames addressed to it (:meth:`Slave.on_nmt`, :meth:`Slave.on_sdo`, :meth:`Slave.on_rpdo`)
and calls it at every SYNC (:meth:`Slave.sample_tpdos`, then :meth:`Slave.apply_rpdos`);
the bench's timer thread calls :meth:`Slave.poll` for the heartbeat and the SDO timeout
(it returns the frames, which the bench sends as one batch).
Outgoing frames go through the ``transmit`` callable the bench provides. The bench holds
the shared object lock around every call that reads or writes objects.

NMT follows :mod:`slave_emulators.nmt`. A reset node reloads every object (EDS defaults,
factory values, then the stored parameters) and resets the application; a reset
communication reloads only 0x1000-0x1FFF; both send the boot-up message and enter
PRE-OPERATIONAL. The PDO mappings are compiled at NMT start and whenever their
parameters are rewritten outside OPERATIONAL (where such writes abort with 0x08000022).

Every write goes through one path, whatever carries it: the store validates the value,
it is stored, and the write hook of the object (if any) makes it take effect. An SDO
download does it at once; RPDO data is stored on receipt and written at the next SYNC
(transmission types 0-240) or at once (254/255). A value an RPDO carries that the
object refuses is dropped (``on_pdo_value_rejected``), the rest of the PDO is applied.

Subclasses (drive, sensors) add their objects' hooks and validators and override
:meth:`application_reset`, :meth:`control`, :meth:`measure` and :meth:`on_sync`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence

import can

from . import emcy as emcy_codes
from .emcy import EmcyProducer
from .nmt import IllegalTransition, NmtEvent, NmtState, emcy_allowed, pdo_allowed, sdo_allowed
from .nmt import transition as nmt_transition
from .od_store import AbortCode, Key, ObjectInfo, ObjectStore, SdoAbort, Value, WriteSource
from .pdo import RPDO_MAP, TPDO_MAP, CompiledPdo, PdoEngine, compile_pdo, is_pdo_parameter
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


class Slave:
    """A generic CANopen slave built from an EDS.

    :param spec: node id, class, name and EDS of the node.
    :param lock: the object lock (shared by the bench's nodes).
    :param transmit: sends frames on the bench bus.
    :param storage: where stored parameters live.
    :param clock: wall clock (heartbeat, SDO timeout).
    :param sdo_timeout_s: a segmented transfer idle this long is aborted.
    """

    device_class = "generic"

    def __init__(
        self,
        spec: NodeSpec,
        *,
        lock: threading.RLock,
        transmit: Transmit,
        storage: ParameterStorage,
        clock: Callable[[], float] = time.monotonic,
        sdo_timeout_s: float = 1.0,
    ) -> None:
        self.spec = spec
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
        self.pdo = PdoEngine(self.store)
        self.emcy = EmcyProducer(
            self.store, self._send_classic, lambda: emcy_allowed(self.nmt_state)
        )
        self._hooks: dict[Key, Hook] = {}
        self._next_heartbeat = 0.0
        self._rpdo_checked: dict[int, tuple[bool, ...]] = {}
        self._rpdo_hooks: dict[int, tuple[Hook | None, ...]] = {}
        #: Called when the RPDO COB-IDs may have changed (the bench re-routes).
        self.on_pdo_config_changed: Callable[[Slave], None] | None = None
        #: Counters.
        self.tpdos_sent = 0
        self.rpdos_applied = 0
        self.heartbeats_sent = 0
        self.bootups_sent = 0
        if (0x1018, 4) in self.store:
            self.store.set_factory_default((0x1018, 4), SERIAL_NUMBER_BASE + self.node_id)
        self._install_communication_hooks()

    # ------------------------------------------------------------------ hooks
    def add_hook(self, key: Key, hook: Hook) -> None:
        """Make writes of ``key`` take effect through ``hook`` (one hook per object)."""
        self.store.info(key)
        self._hooks[key] = hook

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
            compile_pdo(self.store, number, receive=receive)  # raises SdoAbort: rolled back
        self._compile_pdos()

    # ------------------------------------------------------------------ writes
    def _commit_sdo(self, info: ObjectInfo, value: Value) -> None:
        self.write(info.key, value, WriteSource.SDO)

    def write(self, key: Key, value: Value, source: WriteSource = WriteSource.INTERNAL) -> None:
        """Store an already validated value and make it take effect.

        :raises SdoAbort: if the object's hook refuses it (the old value is kept).
        """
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
        if self.silent or not pdo_allowed(self.nmt_state):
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
        return [
            can.Message(
                arbitration_id=cob,
                data=data,
                is_extended_id=False,
                is_fd=True,
                bitrate_switch=True,
                check=False,
            )
            for cob, data in frames
        ]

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
        unpacked = pdo.codec.unpack(data)
        checked = self._rpdo_checked.get(pdo.cob_id)
        hooks = self._rpdo_hooks.get(pdo.cob_id)
        if checked is None or hooks is None:
            checked, hooks = self._rpdo_plan(pdo)
        store = self.store
        values = store.values
        for key, info, value, check, hook in zip(
            pdo.keys, pdo.infos, unpacked, checked, hooks, strict=True
        ):
            if check:
                try:
                    store.check_range(info, value)
                except SdoAbort as exc:
                    self.on_pdo_value_rejected(key, exc.code)
                    continue
            if hook is None:
                values[key] = value
            else:
                try:
                    self.write(key, value, WriteSource.PDO)
                except SdoAbort as exc:
                    self.on_pdo_value_rejected(key, exc.code)
        self.rpdos_applied += 1

    def _rpdo_plan(self, pdo: CompiledPdo) -> tuple[tuple[bool, ...], tuple[Hook | None, ...]]:
        checked = tuple(
            info.low is not None or info.high is not None or bool(self.store.validators(info.key))
            for info in pdo.infos
        )
        hooks = tuple(self._hooks.get(key) for key in pdo.keys)
        self._rpdo_checked[pdo.cob_id] = checked
        self._rpdo_hooks[pdo.cob_id] = hooks
        return checked, hooks

    def _compile_pdos(self) -> None:
        self.pdo.compile()
        self._rpdo_checked.clear()
        self._rpdo_hooks.clear()
        if self.on_pdo_config_changed is not None:
            self.on_pdo_config_changed(self)

    # ------------------------------------------------------------------ boot / reset
    def boot(self) -> None:
        """Power on: load every object, start the application, send the boot-up message."""
        self.reset(application=True)

    def reset(self, *, application: bool) -> None:
        """NMT reset node (``application``) or reset communication."""
        self.nmt_state = NmtState.INITIALISING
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
        return int(self.store.get((0x1017, 0))) / 1000.0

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
