"""The stop procedure of every job (figure 6's end, figure 11's "otherwise"): the one
safe stop of :mod:`marmctl.control.safe_stop`, each part a step of the job's
:class:`~marmctl.procedures.report.StepLog` (marked ``stop_procedure``), then a check
in the telemetry that every brake reads ENGAGED and no drive is OPERATION ENABLED.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import TYPE_CHECKING

from marmctl.control.safe_stop import Records, stop_sequence
from marmctl.procedures.report import StepFailed, StepLog, StepStatus
from marmctl.protocol.messages import BrakeStatus, Cia402State
from marmctl.protocol.states import ClientState

if TYPE_CHECKING:
    from marmctl.client import MarmClient

__all__ = ["stop_procedure"]

_NOTHING_TO_STOP = (ClientState.IDLE, ClientState.CONNECTED, ClientState.SLAVES_DESCRIBED)


def stop_procedure(client: MarmClient, log: StepLog, joints: Sequence[int] | None = None,
                   hold: Records | None = None, *, verify_timeout_s: float = 1.5) -> bool:
    """A job's stop (the module docstring): hold, brakes, motors, each a step in ``log``
    (marked ``stop_procedure``); then verify in the telemetry that every brake reads
    ENGAGED and no drive is OPERATION ENABLED. Never raises for an expected failure.

    :param joints: the joints to check (default: every drive in the telemetry).
    :param hold: the last references, sent again as LAST_REF (None: no LAST_REF).
    :returns: the robot ended stopped with the brakes engaged.
    :raises KeyboardInterrupt: propagated (after the step is logged).
    """
    state = client.state
    if state in _NOTHING_TO_STOP:
        log.add("stop procedure", "stop", StepStatus.PASSED,
                f"nothing to stop (client {state.name})", stop_procedure=True)
        return True
    stop_sequence(client, hold=hold, stop_motors=True, log=log)
    ok = True
    with log.step("verify: brakes engaged, motors stopped", "verify",
                  stop_procedure=True) as st:
        seen = _wait_stopped(client, joints, verify_timeout_s)
        if seen is None:
            ok = False
            raise StepFailed("no telemetry to check the brakes and drives")
        brakes, states = seen
        ids = list(joints) if joints is not None else sorted(brakes)
        not_engaged = {j: brakes[j].name for j in ids
                       if j in brakes and brakes[j] != BrakeStatus.ENGAGED}
        enabled = [j for j in ids if states.get(j) == Cia402State.OPERATION_ENABLED]
        if not_engaged or enabled:
            ok = False
            raise StepFailed(f"brakes not engaged: {not_engaged or 'none'}; drives still "
                             f"enabled: {enabled or 'none'}",
                             {"brakes": not_engaged, "enabled": enabled})
        st.message = f"{len(ids)} brakes ENGAGED, no drive enabled"
    return ok


_Seen = tuple[dict[int, BrakeStatus], dict[int, Cia402State]]


def _brakes_and_states(client: MarmClient) -> _Seen | None:
    """The latest telemetry's brake status and CiA 402 state per drive (None: none)."""
    t = client.motor_status()
    if t is None:
        return None
    r = t.records
    ids = r["motor_id"].tolist()
    brakes = {i: BrakeStatus(v) for i, v in zip(ids, r["brake_status"].tolist(), strict=True)}
    states = {i: _cia402(v) for i, v in zip(ids, r["cia402_state"].tolist(), strict=True)}
    return brakes, states


def _cia402(value: int) -> Cia402State:
    try:
        return Cia402State(value)
    except ValueError:
        return Cia402State.UNKNOWN


def _wait_stopped(client: MarmClient, joints: Sequence[int] | None, timeout_s: float
                  ) -> _Seen | None:
    """Poll the telemetry until every brake of ``joints`` reads ENGAGED and none is
    enabled; the last reading (check it again) or None when no telemetry came."""
    deadline = time.monotonic() + timeout_s
    while True:
        seen = _brakes_and_states(client)
        if seen is not None:
            brakes, states = seen
            ids = list(joints) if joints is not None else list(brakes)
            if all(brakes.get(j) == BrakeStatus.ENGAGED for j in ids) and all(
                    states.get(j) != Cia402State.OPERATION_ENABLED for j in ids):
                return seen
        if time.monotonic() >= deadline:
            return seen
        time.sleep(min(client.period_s, 0.005))
