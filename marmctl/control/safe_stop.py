"""The one safe stop of every front-end: end the references, engage the brakes, stop the
motors — deciding from acknowledged state, never from possibly stale telemetry.

One sequence (:func:`stop_sequence`) serves two reports:

* :func:`safe_stop` — a command's or the GUI's way out: a short list of what was done
  (``["references stopped", "brakes engaged (16)", "motors stopped"]``); failures go to
  ``warn``, nothing is raised;
* :func:`marmctl.control.stop_procedure.stop_procedure` — a job's or a procedure's end:
  each part a step of the job's :class:`~marmctl.procedures.report.StepLog`, then a
  check in the telemetry that every brake reads ENGAGED and no drive is enabled.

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
from collections.abc import Callable, Iterator, Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from marmctl.control.ids import format_ids
from marmctl.control.signals import defer_sigint
from marmctl.errors import CommandRejected, MarmError, SafetyStop
from marmctl.protocol.messages import RefFlag, SafetyAction
from marmctl.protocol.states import ClientState, ServerState

if TYPE_CHECKING:
    from marmctl.client import MarmClient
    from marmctl.control.steps import StepLog

__all__ = ["brakes_to_engage", "hold_positions", "safe_stop", "stop_sequence"]

Records = npt.NDArray[np.void]
Warn = Callable[[str], None]

_MOTORS_ON = (ClientState.MOTORS_STARTED, ClientState.MOTORS_CONTROLLED)
_BRAKES_STATES = (*_MOTORS_ON, ClientState.MOTORS_STOPPED)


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


def stop_sequence(client: MarmClient, *, hold: Mapping[int, float] | Records | None,
                  stop_motors: bool, log: StepLog | None = None, warn: Warn | None = None
                  ) -> list[str]:
    """The decisions of the module docstring, each part a step of ``log`` (marked
    ``stop_procedure``) when one is given, else its failure told to ``warn``. A
    :class:`MarmError` never escapes; a :class:`KeyboardInterrupt` does.

    :param hold: the references to send again as LAST_REF (None or empty: none).
    :returns: what was done, in a command's words (``["references stopped", ...]``).
    """
    parts = _Parts(log, warn)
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
        return stop_sequence(client, hold=hold_positions(client, hold),
                             stop_motors=stop_motors, warn=warn)
