"""The bus load a topology needs: frames and bits per second against the bit rate.

Theory of operation
-------------------
Per cycle the master sends one SYNC and every node's RPDO data, every node answers with
its TPDO data (the full process data: each node's EDS default PDO 1 mapping); every node
sends a heartbeat per ``heartbeat_period_ms``. On a CAN FD bus a PDO is one frame padded
to its FD length; on a classical bus the same data needs ``ceil(bytes / 8)`` frames (the
classical default layouts leave some objects to SDO to fit in 4 per direction: this is
what carrying all of it costs).

Bits per frame, 11-bit identifiers, worst-case bit stuffing (one stuff bit per 4 bits of
the stuffed fields; what a bus must be dimensioned for):

* classical: 34 + 8n stuffed bits (SOF, id, RTR, IDE, r0, DLC, data, CRC 15) + their
  stuff bits + 13 fixed (CRC delimiter, ACK, EOF, interframe space), all at ``bitrate``;
* CAN FD with bit rate switch: the arbitration phase (17 bits SOF..BRS + 4 stuff bits) and
  the 13 fixed bits at ``bitrate``; the data phase (ESI, DLC, data, stuff count, CRC 17 or
  21 with its fixed stuff bits, and the data field's stuff bits) at ``data_bitrate``.

The load is the fraction of each second the bus is busy; above 1 the topology does not
fit at that rate (frames queue up and the cycle misses its deadline).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from marmctl.config import DeviceClass, RobotConfig
from marmctl.master.pdo import fd_length
from marmctl.od.dictionary import EdsDictionary

__all__ = ["BusLoad", "classical_frame_bits", "estimate_bus_load", "fd_frame_bits"]

_FIXED_TAIL_BITS = 13  # CRC delimiter, ACK slot + delimiter, EOF 7, interframe space 3


def classical_frame_bits(data_bytes: int) -> int:
    """Bits on the wire of a classical base frame with ``data_bytes`` (worst stuffing)."""
    stuffed = 34 + 8 * data_bytes
    return stuffed + (stuffed - 1) // 4 + _FIXED_TAIL_BITS


def fd_frame_bits(data_bytes: int) -> tuple[int, int]:
    """(nominal-rate bits, data-rate bits) of a CAN FD base frame with bit rate switch
    carrying ``data_bytes`` (padded to its FD length; worst stuffing)."""
    length = fd_length(data_bytes)
    arbitration = 17 + 4
    crc = 17 if length <= 16 else 21
    dynamic = 5 + 8 * length  # ESI, DLC, data: dynamically stuffed
    data_phase = dynamic + dynamic // 4 + 4 + crc + math.ceil((4 + crc) / 4)
    return arbitration + _FIXED_TAIL_BITS, data_phase


@dataclass(frozen=True)
class BusLoad:
    """What the topology needs per second at one cycle period."""

    fd: bool
    period_s: float
    frames_per_cycle: int  #: SYNC + TPDO + RPDO frames of one cycle
    frames_per_s: float  #: cyclic frames and heartbeats
    bits_per_s: float  #: all bits on the wire (both phases of an FD frame)
    bitrate: int
    data_bitrate: int
    load: float  #: busy fraction of each second (> 1: does not fit)

    @property
    def fits(self) -> bool:
        """The bus is busy less than the whole time."""
        return self.load < 1.0

    def as_dict(self) -> dict[str, object]:
        """For ``--json``."""
        return {
            "fd": self.fd,
            "period_ms": round(self.period_s * 1e3, 4),
            "frames_per_cycle": self.frames_per_cycle,
            "frames_per_s": round(self.frames_per_s, 1),
            "bits_per_s": round(self.bits_per_s),
            "bitrate": self.bitrate,
            "data_bitrate": self.data_bitrate if self.fd else None,
            "load_percent": round(self.load * 100.0, 1),
            "fits": self.fits,
        }


def _pdo_bytes(eds: EdsDictionary, map_index: int) -> int:
    try:
        mapping = eds.default_pdo_mapping(map_index)
    except ValueError:
        return 0
    return sum(item.bits for item in mapping or ()) // 8


def estimate_bus_load(config: RobotConfig, dictionaries: Mapping[int, EdsDictionary],
                      period_s: float) -> BusLoad:
    """The bus load of ``config``'s nodes (their EDS default PDO 1 data) at ``period_s``.

    :raises ValueError: ``period_s`` is not positive.
    """
    if period_s <= 0:
        raise ValueError(f"period_s must be > 0, got {period_s}")
    bus = config.bus
    cyclic_bytes: list[int] = []
    for node in config.nodes:
        eds = dictionaries.get(node.node_id)
        if eds is None or node.device_class is DeviceClass.GENERIC:
            continue
        cyclic_bytes += [b for b in (_pdo_bytes(eds, 0x1A00), _pdo_bytes(eds, 0x1600)) if b]
    # (data bytes, count) per cycle: SYNC, then the PDO data
    frames: list[int] = [0]
    for size in cyclic_bytes:
        if bus.fd:
            frames.append(size)
        else:
            full, rest = divmod(size, 8)
            frames += [8] * full + ([rest] if rest else [])
    rate = 1.0 / period_s
    heartbeats = (len(config.nodes) * 1000.0 / bus.heartbeat_period_ms
                  if bus.heartbeat_period_ms else 0.0)
    if bus.fd:
        nominal = sum(fd_frame_bits(n)[0] for n in frames)
        data = sum(fd_frame_bits(n)[1] for n in frames)
        busy = (nominal / bus.bitrate + data / bus.data_bitrate) * rate
        bits = (nominal + data) * rate
    else:
        bits = sum(classical_frame_bits(n) for n in frames) * rate
        busy = bits / bus.bitrate
    heartbeat_bits = heartbeats * classical_frame_bits(1)
    return BusLoad(
        fd=bus.fd,
        period_s=period_s,
        frames_per_cycle=len(frames),
        frames_per_s=len(frames) * rate + heartbeats,
        bits_per_s=bits + heartbeat_bits,
        bitrate=bus.bitrate,
        data_bitrate=bus.data_bitrate,
        load=busy + heartbeat_bits / bus.bitrate,
    )
