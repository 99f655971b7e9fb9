"""The one safe stop of every front-end: end the references, engage the brakes, stop the
motors — deciding from acknowledged state, never from possibly stale telemetry.

One sequence (:func:`_stop_sequence`) serves two reports:

* :func:`safe_stop` — a command's or the GUI's way out: a short list of what was done
  (``["references stopped", "brakes engaged (16)", "motors stopped"]``); failures go to
  ``warn``, nothing is raised;
* :func:`stop_procedure` — a job's or a procedure's end (figure 6's end, figure 11's
  "otherwise"): each part a step of the job's :class:`~marmctl.procedures.report.StepLog`
  (marked ``stop_procedure``), then a check in the telemetry that every brake reads
  ENGAGED and no drive is enabled.

The decisions, the same for both:

1. While Motors Controlled, the held references once more as LAST_REF (the controllers
   hold the pose, the comm-break watchdog is disarmed).
2. ENGAGE_BRAKES for the started motors when the client may have released a brake
   (:attr:`MarmClient.brakes_maybe_released`: a RELEASE_BRAKES or a reference's
   brake-release aux op was sent, and no ACK of an engage, start or stop, nor a safety
   recovery, came since). A telemetry sample can predate a release: it never decides.
3. STOP_MOTORS (when asked, and unless the server already stopped them).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from marmctl.control.ids import format_ids
from marmctl.control.signals import defer_sigint
from marmctl.errors import CommandRejected, MarmError, SafetyStop
from marmctl.protocol.messages import BrakeStatus, Cia402State, RefFlag, SafetyAction
from marmctl.protocol.states import ClientState, ServerState

if TYPE_CHECKING:
    from marmctl.client import MarmClient
    from marmctl.procedures.report import StepLog

__all__ = ["brakes_to_engage", "hold_positions", "safe_stop", "stop_procedure"]

Records = npt.NDArray[np.void]
Warn = Callable[[str], None]

_MOTORS_ON = (ClientState.MOTORS_STARTED, ClientState.MOTORS_CONTROLLED)
_BRAKES_STATES = (*_MOTORS_ON, ClientState.MOTORS_STOPPED)
_NOTHING_TO_STOP = (ClientState.IDLE, ClientState.CONNECTED, ClientState.SLAVES_DESCRIBED)


def hold_positions(client: MarmClient, hold: Mapping[int, float] | None = None
                   ) -> dict[int, float]:
    """The LAST_REF positions of the started motors: ``hold`` where it has one, else the
    measured position (a motor without telemetry is left out)."""
    refs: dict[int, float] = {}
    for i in sorted(client.started_motors):
        if hold is not None and i in hold:
            refs[i] = float(hold[i])
            continue
        status = client.motor(i)
        if status is not None:
            refs[i] = float(status.link_position_rad)
    return refs


def brakes_to_engage(client: MarmClient) -> list[int]:
    """The started motors to send ENGAGE_BRAKES for: all of them when the brake of any
    may be released (acknowledged state only), none otherwise or when the session's
    state allows no brake command."""
    started = sorted(client.started_motors)
    if client.state not in _BRAKES_STATES:
        return []
    return started if client.brakes_maybe_released.intersection(started) else []


class _Note:
    """What one part of the stop says (a step's message, when there is a log)."""

    message = ""


class _Parts:
    """How the parts of the sequence are reported: steps of a log, or warnings."""

    def __init__(self, log: StepLog | None, warn: Warn | None) -> None:
        self.log = log
        self.warn = warn

    @contextlib.contextmanager
    def part(self, name: str, kind: str, failing: str) -> Iterator[Any]:
        """One part; a :class:`MarmError` inside fails it (a FAILED/ERROR step, or a
        warning ``"<failing> failed: ..."``) and is not raised."""
        if self.log is None:
            try:
                yield _Note()
            except MarmError as exc:
                if self.warn is not None:
                    self.warn(f"{failing} failed: {exc}")
            return
        with contextlib.suppress(MarmError), self.log.step(name, kind,
                                                           stop_procedure=True) as step:
            yield step


def _stop_sequence(client: MarmClient, parts: _Parts,
                   hold: Mapping[int, float] | Records | None, stop_motors: bool,
                   ) -> list[str]:
    """The decisions of the module docstring; what was done, in a command's words."""
    done: list[str] = []
    safety = client.last_safety_event
    if client.state == ClientState.MOTORS_CONTROLLED and hold is not None and len(hold):
        with parts.part("hold the pose (LAST_REF)", "last_ref",
                        "stopping the references") as note:
            try:
                client.feed_motors(hold, RefFlag.LAST_REF)
                note.message = "last references sent again as LAST_REF"
                done.append("references stopped")
            except SafetyStop as exc:
                note.message = f"not needed: the server stopped the robot ({exc.reason})"
    with parts.part("engage brakes", "engage_brakes", "engaging the brakes") as note:
        engage = brakes_to_engage(client)
        if engage:
            client.engage_brakes(engage)
            note.message = "ENGAGE_BRAKES acknowledged"
            done.append(f"brakes engaged ({format_ids(engage)})")
        elif client.state in _BRAKES_STATES:
            note.message = "not needed: the server acknowledged every brake engaged"
        else:
            note.message = f"skipped in {client.state.name}"
    if not stop_motors:
        return done
    with parts.part("stop motors", "stop_motors", "stopping the motors") as note:
        if client.state in _MOTORS_ON:
            try:
                client.stop_motors()
                note.message = "STOP_MOTORS acknowledged"
                done.append("motors stopped")
            except CommandRejected as exc:
                # the client had not heard yet that the server stopped the robot
                if exc.server_state != ServerState.MOTORS_STOPPED:
                    raise
                note.message = "already stopped by the server (its safety recovery)"
        elif client.state == ClientState.MOTORS_STOPPED:
            cause = safety if safety is not None and safety.action == \
                SafetyAction.RECOVERY else client.last_safety_event
            recovered = cause is not None and cause.action == SafetyAction.RECOVERY
            note.message = "already stopped" + (
                f" by the server's safety recovery ({cause.cause.name})"
                if cause is not None and recovered else "")
        else:
            note.message = f"nothing to stop ({client.state.name})"
    return done


def safe_stop(client: MarmClient, *, stop_motors: bool,
              hold: Mapping[int, float] | None = None, warn: Warn | None = None
              ) -> list[str]:
    """End a motion safely: LAST_REF (holding ``hold`` or the measured positions), engage
    the brakes of every started motor (unless the server acknowledged them all engaged
    since the last release: :attr:`MarmClient.brakes_maybe_released`) and, if
    ``stop_motors``, stop them.

    Ctrl-C is ignored meanwhile. Failures go to ``warn``, never raised (the server's own
    recovery still runs on disconnect and comm break).

    :returns: what was done (``["references stopped", "brakes engaged (16)"]``).
    """
    if not client.started_motors or not client.running:
        return []
    with defer_sigint():
        return _stop_sequence(client, _Parts(None, warn), hold_positions(client, hold),
                              stop_motors)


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
    from marmctl.procedures.report import StepFailed, StepStatus

    state = client.state
    if state in _NOTHING_TO_STOP:
        log.add("stop procedure", "stop", StepStatus.PASSED,
                f"nothing to stop (client {state.name})", stop_procedure=True)
        return True
    _stop_sequence(client, _Parts(log, None), hold, stop_motors=True)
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
