"""The stop procedure of every job (figure 6's end, figure 11's "otherwise"): the one
safe stop of :mod:`marmctl.control.safe_stop`, each part a step of the job's
:class:`~marmctl.procedures.report.StepLog` (marked ``stop_procedure``), then a check
in the telemetry that every brake reads ENGAGED and no drive is OPERATION ENABLED.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

from marmctl.control.motor_state import all_engaged, none_enabled, wait_for
from marmctl.control.safe_stop import Records, stop_sequence
from marmctl.control.steps import StepFailed, StepLog, StepStatus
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
        snap = wait_for(client, lambda s: all_engaged(s, joints) and none_enabled(s, joints),
                        verify_timeout_s)
        if snap is None:
            ok = False
            raise StepFailed("no telemetry to check the brakes and drives")
        ids = list(joints) if joints is not None else sorted(snap.brakes)
        not_engaged = {j: snap.brakes[j].name for j in ids
                       if j in snap.brakes and snap.brakes[j] != BrakeStatus.ENGAGED}
        enabled = [j for j in ids if snap.states.get(j) == Cia402State.OPERATION_ENABLED]
        if not_engaged or enabled:
            ok = False
            raise StepFailed(f"brakes not engaged: {not_engaged or 'none'}; drives still "
                             f"enabled: {enabled or 'none'}",
                             {"brakes": not_engaged, "enabled": enabled})
        st.message = f"{len(ids)} brakes ENGAGED, no drive enabled"
    return ok
