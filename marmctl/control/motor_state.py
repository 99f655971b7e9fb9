"""The latest MOTOR_STATUS as per-motor mappings, and waiting on it.

:class:`MotorSnapshot` is what the jobs read every period (positions, the drive's
reference feedback, brakes, faults, CiA 402 states, torques by drive id);
:func:`wait_for` polls it until a condition holds.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from marmctl.protocol.messages import BrakeStatus, Cia402State

if TYPE_CHECKING:
    from marmctl.client import MarmClient

__all__ = ["MotorSnapshot", "all_engaged", "none_enabled", "snapshot", "wait_for"]

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class MotorSnapshot:
    """The latest MOTOR_STATUS as per-motor mappings (by drive id)."""

    cycle: int
    positions: dict[int, float]
    ref_feedback: dict[int, float]
    brakes: dict[int, BrakeStatus]
    faults: dict[int, int]
    states: dict[int, Cia402State]
    torques: dict[int, float]

    def vector(self, values: Mapping[int, float], ids: Sequence[int]) -> FloatArray:
        """``values`` as a vector in ``ids`` order.

        :raises KeyError: a joint is not in the telemetry.
        """
        return np.array([values[j] for j in ids], dtype=float)


def snapshot(client: MarmClient) -> MotorSnapshot | None:
    """The latest motor status of the client (None before any telemetry)."""
    t = client.motor_status()
    if t is None:
        return None
    r = t.records
    ids = r["motor_id"].tolist()
    return MotorSnapshot(
        cycle=int(t.cycle),
        positions=dict(zip(ids, r["link_position_rad"].tolist(), strict=True)),
        ref_feedback=dict(zip(ids, r["position_ref_fb_rad"].tolist(), strict=True)),
        brakes={i: BrakeStatus(v) for i, v in zip(ids, r["brake_status"].tolist(),
                                                    strict=True)},
        faults=dict(zip(ids, r["fault_bits"].tolist(), strict=True)),
        states={i: Cia402State(v) if v in Cia402State._value2member_map_
                else Cia402State.UNKNOWN
                for i, v in zip(ids, r["cia402_state"].tolist(), strict=True)},
        torques=dict(zip(ids, r["torque_Nm"].tolist(), strict=True)),
    )


def wait_for(client: MarmClient, condition: Callable[[MotorSnapshot], bool],
             timeout_s: float) -> MotorSnapshot | None:
    """Poll the telemetry until ``condition(snapshot)`` holds; the last snapshot or None.

    :returns: the snapshot that satisfied it, else the last one seen (check it again) or
        None when no telemetry arrived at all.
    """
    deadline = time.monotonic() + timeout_s
    snap = snapshot(client)
    while True:
        if snap is not None and condition(snap):
            return snap
        if time.monotonic() >= deadline:
            return snap
        time.sleep(min(client.period_s, 0.005))
        snap = snapshot(client)



def all_engaged(snap: MotorSnapshot, joints: Sequence[int] | None) -> bool:
    """Every brake of ``joints`` (default: all in the telemetry) reads ENGAGED."""
    ids = joints if joints is not None else list(snap.brakes)
    return all(snap.brakes.get(j) == BrakeStatus.ENGAGED for j in ids)


def none_enabled(snap: MotorSnapshot, joints: Sequence[int] | None) -> bool:
    """No drive of ``joints`` (default: all in the telemetry) is OPERATION ENABLED."""
    ids = joints if joints is not None else list(snap.states)
    return all(snap.states.get(j) != Cia402State.OPERATION_ENABLED for j in ids)
