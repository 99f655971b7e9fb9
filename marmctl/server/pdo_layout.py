"""Where the bridge finds a drive's objects in its PDO rows.

:func:`rpdo_layout` and :func:`tpdo_layout` resolve once, at start-up, the positions of
the drive objects :class:`~marmctl.server.robot.RobotBridge` writes (controlword, control
mode, brake command, references, gains, LED) and reads (statusword, brake status,
measurements, fault bits), so the hot path indexes rows instead of looking names up.
"""

from __future__ import annotations

from dataclasses import dataclass

from marmctl.errors import MarmError, MasterError
from marmctl.master.cyclic import CyclicExchange, OutputImage

__all__ = ["RpdoLayout", "TpdoLayout", "rpdo_layout", "tpdo_layout"]


@dataclass(frozen=True)
class RpdoLayout:
    """Positions of the drive objects in a node's RPDO row."""

    controlword: int
    control_mode: int
    brake: int
    position: int
    velocity: int
    torque: int
    #: the 5 gains' positions; None: not in the RPDOs (a classical CAN bus), set by SDO
    gains: tuple[int | None, ...]
    led: int | None

    @property
    def mapped_gains(self) -> tuple[tuple[int, int], ...]:
        """(gain index 0-4, row position) of the gains the RPDOs carry."""
        return tuple((k, pos) for k, pos in enumerate(self.gains) if pos is not None)


@dataclass(frozen=True)
class TpdoLayout:
    """Slot of a drive in the process image and positions in its TPDO tuple."""

    slot: int
    statusword: int
    brake_status: int | None
    link_position: int | None
    fault_bits: int | None
    link_velocity: int | None = None


def rpdo_layout(outputs: OutputImage, node_id: int) -> RpdoLayout:
    """The positions of a drive's objects in its RPDO row.

    :raises MasterError: the RPDO lacks a mandatory object.
    """
    codec = outputs.codecs[node_id]

    def pos(name: str) -> int:
        try:
            return outputs.field(node_id, name)
        except MarmError as exc:
            raise MasterError(f"drive {node_id}: its RPDO must map {name}: {exc}") from None

    def opt(name: str) -> int | None:
        return codec.names.index(name) if name in codec.names else None

    return RpdoLayout(pos("Controlword"), pos("control_mode"), pos("brake_command"),
                      pos("references.position_ref_rad"),
                      pos("references.velocity_ref_rad_s"), pos("references.torque_ref_Nm"),
                      tuple(opt(f"gains.gain_{k}") for k in range(1, 6)), opt("led"))


def tpdo_layout(cyclic: CyclicExchange, node_id: int, slot: int) -> TpdoLayout:
    """The slot of a drive in the process image and its objects' positions there.

    :raises MasterError: the TPDO does not map the statusword.
    """
    names = cyclic.tpdo_codecs[node_id].names

    def opt(name: str) -> int | None:
        return names.index(name) if name in names else None

    statusword = opt("Statusword")
    if statusword is None:
        raise MasterError(f"drive {node_id}: its TPDO must map the Statusword")
    return TpdoLayout(slot, statusword, opt("brake_status"),
                      opt("measurements.link_position_rad"), opt("fault_bits"),
                      opt("measurements.link_velocity_rad_s"))
