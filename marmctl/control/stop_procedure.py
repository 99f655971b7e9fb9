"""The stop procedure of every job: hold, brakes engaged, motors stopped, both checked.

It never raises for an expected failure: each part is a step of the job's
:class:`~marmctl.procedures.report.StepLog` (marked ``stop_procedure``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

from marmctl.control.motor_state import all_engaged, none_enabled, wait_for
from marmctl.errors import CommandRejected, MarmError, SafetyStop
from marmctl.procedures.report import StepFailed, StepLog, StepStatus
from marmctl.protocol.messages import BrakeStatus, Cia402State, RefFlag, SafetyAction
from marmctl.protocol.states import ClientState, ServerState

if TYPE_CHECKING:
    from marmctl.client import MarmClient
    from marmctl.control.refs import Records

__all__ = ["stop_procedure"]

_MOTORS_ON = (ClientState.MOTORS_STARTED, ClientState.MOTORS_CONTROLLED)


def stop_procedure(client: MarmClient, log: StepLog, joints: Sequence[int] | None = None,
                   hold: Records | None = None, *, verify_timeout_s: float = 1.5) -> bool:
    """The stop procedure (figure 6's end, figure 11's "otherwise"): hold, brakes
    engaged, motors stopped; then check both in the telemetry. Never raises for an
    expected failure: each part is a step in ``log`` (marked ``stop_procedure``).

    1. While Motors Controlled: ``hold`` (the last references) once more as LAST_REF,
       so the controllers hold the pose and the comm-break watchdog is disarmed.
    2. ENGAGE_BRAKES (Motors Started / Controlled / Stopped; after a safety stop the
       server has engaged them already: then the telemetry decides).
    3. STOP_MOTORS (unless the server already stopped them).
    4. Verify in the telemetry: every brake ENGAGED, no drive OPERATION ENABLED.

    :param joints: the joints to check (default: every drive in the telemetry).
    :returns: the robot ended stopped with the brakes engaged.
    :raises KeyboardInterrupt: propagated (after the step is logged).
    """
    state = client.state
    if state in (ClientState.IDLE, ClientState.CONNECTED, ClientState.SLAVES_DESCRIBED):
        log.add("stop procedure", "stop", StepStatus.PASSED,
                f"nothing to stop (client {state.name})", stop_procedure=True)
        return True
    safety = client.last_safety_event
    if state == ClientState.MOTORS_CONTROLLED and hold is not None:
        try:
            with log.step("hold the pose (LAST_REF)", "last_ref", stop_procedure=True) as st:
                client.feed_motors(hold, RefFlag.LAST_REF)
                st.message = "last references sent again as LAST_REF"
        except SafetyStop as exc:
            log.steps[-1].status = StepStatus.PASSED
            log.steps[-1].message = f"not needed: the server stopped the robot ({exc.reason})"
        except MarmError:
            pass
    try:
        with log.step("engage brakes", "engage_brakes", stop_procedure=True) as st:
            if client.state in (*_MOTORS_ON, ClientState.MOTORS_STOPPED):
                try:
                    client.engage_brakes()
                    st.message = "ENGAGE_BRAKES acknowledged"
                except MarmError as exc:
                    snap = wait_for(client, lambda s: all_engaged(s, joints), 0.5)
                    if snap is None or not all_engaged(snap, joints):
                        raise
                    st.message = (f"brakes read ENGAGED (the command answered: "
                                  f"{type(exc).__name__}: {exc})")
            else:
                st.message = f"skipped in {client.state.name}"
    except MarmError:
        pass
    try:
        with log.step("stop motors", "stop_motors", stop_procedure=True) as st:
            if client.state in _MOTORS_ON:
                try:
                    client.stop_motors()
                    st.message = "STOP_MOTORS acknowledged"
                except CommandRejected as exc:
                    # the client had not heard yet that the server stopped the robot
                    if exc.server_state != ServerState.MOTORS_STOPPED:
                        raise
                    st.message = "already stopped by the server (its safety recovery)"
            elif client.state == ClientState.MOTORS_STOPPED:
                cause = safety if safety is not None and safety.action == \
                    SafetyAction.RECOVERY else client.last_safety_event
                recovered = cause is not None and cause.action == SafetyAction.RECOVERY
                st.message = "already stopped" + (
                    f" by the server's safety recovery ({cause.cause.name})"
                    if cause is not None and recovered else "")
            else:
                st.message = f"nothing to stop ({client.state.name})"
    except MarmError:
        pass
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


