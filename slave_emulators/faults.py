"""Fault injection on a running emulator (used by tests and the CLI).

Every call takes the emulator lock (and the physics lock), so it lands between two cycles.
What each fault does on the bus:

* :meth:`FaultInjector.drop_node`: the node goes silent (no heartbeat, no PDO, no SDO
  answer, ignores every frame) until :meth:`~FaultInjector.restore_node`.
* :meth:`~FaultInjector.encoder_fault`: the drive's link encoder freezes; the drive sets
  fault bit 8, goes to FAULT and sends EMCY 0x7305.
* :meth:`~FaultInjector.over_temperature`: adds ``delta_degC`` to the motor temperature;
  above 0x2010:6 fault bit 10 (warning), above 0x2010:7 fault bit 11 + FAULT + EMCY 0x4310.
* :meth:`~FaultInjector.brake_fails`: the brake never opens: brake status stays ENGAGED
  after a release, fault bit 3 and EMCY 0x7121 follow.
* :meth:`~FaultInjector.sdo_timeout`: the node never answers SDO requests for that
  object (the master sees an SDO timeout); other objects are served.
* :meth:`~FaultInjector.abort_connection`: the drive reacts once as to a lost master,
  by its 0x6007 option code (3, quick stop, by default): it leaves OPERATION ENABLED
  without a fault while the master is still there.
* :meth:`~FaultInjector.emcy`: the node sends an arbitrary EMCY
  (:meth:`~FaultInjector.clear_emcy`: the "error reset" EMCY).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from . import emcy as codes

if TYPE_CHECKING:
    from .emulated_robot import EmulatedRobot
    from .slave import Slave


class FaultInjector:
    """The faults of one emulator; ``emulator.faults``."""

    def __init__(self, emulator: EmulatedRobot) -> None:
        self._emulator = emulator
        self._encoder: set[int] = set()
        self._temperature: dict[int, float] = {}
        self._brakes: set[int] = set()
        self._dropped: set[int] = set()
        self._sdo: set[tuple[int, int, int | None]] = set()

    def _node(self, node_id: int) -> Slave:
        try:
            return self._emulator.nodes[node_id]
        except KeyError:
            raise KeyError(f"no node {node_id} on the emulator") from None

    def _joint(self, node_id: int) -> int:
        node = self._node(node_id)
        if node.device_class != "drive":
            raise ValueError(f"node {node_id} is a {node.device_class}, not a drive")
        return node_id

    def drop_node(self, node_id: int) -> None:
        """Silence ``node_id`` completely (as if unplugged)."""
        with self._emulator.lock:
            self._node(node_id).silent = True
            self._dropped.add(node_id)

    def restore_node(self, node_id: int) -> None:
        """Bring a dropped node back (its heartbeat resumes at once)."""
        with self._emulator.lock:
            self._node(node_id).resume()
            self._dropped.discard(node_id)

    def encoder_fault(self, node_id: int, active: bool = True) -> None:
        """Freeze (or repair) the link encoder of drive ``node_id``."""
        with self._emulator.lock, self._emulator.physics_lock:
            self._emulator.physics.set_encoder_fault(self._joint(node_id), active)
            (self._encoder.add if active else self._encoder.discard)(node_id)

    def over_temperature(self, node_id: int, delta_degC: float) -> None:
        """Add ``delta_degC`` to the motor temperature of drive ``node_id`` (0 clears)."""
        with self._emulator.lock, self._emulator.physics_lock:
            self._emulator.physics.set_temperature_offset(self._joint(node_id), delta_degC)
            if delta_degC:
                self._temperature[node_id] = delta_degC
            else:
                self._temperature.pop(node_id, None)

    def brake_fails(self, node_id: int, active: bool = True) -> None:
        """Make the brake of drive ``node_id`` fail to release (or work again)."""
        with self._emulator.lock, self._emulator.physics_lock:
            self._emulator.physics.set_brake_fault(self._joint(node_id), active)
            (self._brakes.add if active else self._brakes.discard)(node_id)

    def abort_connection(self, node_id: int) -> None:
        """Make drive ``node_id`` react once by its abort connection option (0x6007)."""
        from .drive import DriveSlave

        emulator = self._emulator
        with emulator.lock, emulator.physics_lock:
            drive = self._node(self._joint(node_id))
            assert isinstance(drive, DriveSlave)
            emulator.write_back(node_id)  # the drive's state from the vectorised bank
            drive.master_lost()

    def sdo_timeout(self, node_id: int, index: int, sub: int | None = None) -> None:
        """Never answer SDO requests for ``index`` (``sub`` ``None``: all subindices)."""
        with self._emulator.lock:
            self._node(node_id).sdo.mute(index, sub)
            self._sdo.add((node_id, index, sub))

    def emcy(
        self, node_id: int, code: int, register: int = codes.GENERIC, manufacturer: bytes = b""
    ) -> None:
        """Make ``node_id`` report error ``code`` (EMCY frame, 0x1001, 0x1003)."""
        with self._emulator.lock:
            self._node(node_id).emcy.report(code, register, manufacturer)

    def clear_emcy(self, node_id: int) -> None:
        """Forget the node's active errors and send the EMCY "error reset" (0x0000)."""
        with self._emulator.lock:
            self._node(node_id).emcy.reset()

    def clear_sdo(self, node_id: int) -> None:
        """Answer every SDO request of ``node_id`` again."""
        with self._emulator.lock:
            self._node(node_id).sdo.unmute_all()
            self._sdo = {t for t in self._sdo if t[0] != node_id}

    def clear_all(self) -> None:
        """Undo every injected fault (latched drive faults still need a fault reset)."""
        with self._emulator.lock:
            for node_id in list(self._dropped):
                self.restore_node(node_id)
            for node_id in list(self._encoder):
                self.encoder_fault(node_id, False)
            for node_id in list(self._temperature):
                self.over_temperature(node_id, 0.0)
            for node_id in list(self._brakes):
                self.brake_fails(node_id, False)
            for node_id, _, _ in self._sdo:
                self._node(node_id).sdo.unmute_all()
            self._sdo.clear()

    def active(self) -> list[str]:
        """Human-readable list of the faults in force."""
        out = [f"node {n} dropped" for n in sorted(self._dropped)]
        out += [f"node {n} encoder fault" for n in sorted(self._encoder)]
        out += [f"node {n} +{d} degC" for n, d in sorted(self._temperature.items())]
        out += [f"node {n} brake fails" for n in sorted(self._brakes)]
        out += [
            f"node {n} SDO timeout on 0x{i:04X}" + ("" if s is None else f":{s}")
            for n, i, s in sorted(self._sdo, key=lambda t: (t[0], t[1], t[2] or -1))
        ]
        return out
