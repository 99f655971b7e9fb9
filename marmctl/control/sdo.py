"""The one SDO retry policy of every front-end (commands, GUI, calibration), and how SDO
values are shown.

Below this layer the client resends a request whose reply datagram was lost (the server
answers a resent request from its reply cache: it runs once), and the server's master
reports a device that did not answer as abort 0x05040000 "SDO protocol timed out". A
timed-out transfer can leave a late response behind that the master takes for the
answer to its next request, and an interrupted segmented transfer can make the device
abort the next one: so an SDO is tried again here, and only here —

* after a device timeout (0x05040000), reads and writes alike (writing the same value
  again is harmless);
* a read, which has no side effect, also after any other abort when the policy says so
  (:attr:`SdoRetry.any_abort`: calibration reads);
* with a pause before each new attempt that grows by :attr:`SdoRetry.growth`.

:data:`COMMAND_READ` is a command's read (one more attempt at once: the user waits);
:data:`PATIENT_READ` / :data:`PATIENT_WRITE` are the calibration's (pauses of 0.1, 0.3,
0.9 s that outlast a stall). :func:`read_each` reads many objects in requests of a few,
and a request that fails object by object, to keep what can be read.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

from marmctl.errors import CommandRejected, SdoAbortError
from marmctl.od.tables import SDO_PROTOCOL_TIMED_OUT

if TYPE_CHECKING:
    from marmctl.client import MarmClient
    from marmctl.protocol.messages import SdoKey, SdoResult

__all__ = [
    "COMMAND_READ",
    "NO_RETRY",
    "PATIENT_READ",
    "PATIENT_WRITE",
    "SDO_TIMEOUT_ABORT",
    "SdoRetry",
    "format_value",
    "read_each",
    "sdo_read",
    "with_retry",
]

#: CiA 301 "SDO protocol timed out": the abort worth another attempt of any SDO
SDO_TIMEOUT_ABORT = SDO_PROTOCOL_TIMED_OUT

_T = TypeVar("_T")


@dataclass(frozen=True)
class SdoRetry:
    """When an SDO call is tried again (see the module docstring).

    :ivar attempts: calls in all (>= 1).
    :ivar pause_s: the pause before the second call; each further one is
        :attr:`growth` times longer.
    :ivar any_abort: retry after any abort, not only a timeout (reads only).
    """

    attempts: int
    pause_s: float = 0.0
    growth: float = 3.0
    any_abort: bool = False

    def retries(self, exc: SdoAbortError, attempt: int) -> bool:
        """Whether the call that failed with ``exc`` at ``attempt`` (0-based) is tried
        again."""
        return attempt < self.attempts - 1 and (self.any_abort
                                                or exc.code == SDO_TIMEOUT_ABORT)

    def pause(self, attempt: int) -> float:
        """The pause after the failed ``attempt`` (0-based)."""
        return self.pause_s * self.growth ** attempt


#: one attempt: the caller has its own way out (:func:`read_each`'s requests)
NO_RETRY = SdoRetry(attempts=1)
#: a command's read: once more at once after a device timeout (the user waits)
COMMAND_READ = SdoRetry(attempts=2)
#: a calibration read: after any abort, pausing 0.1, 0.3, 0.9 s
PATIENT_READ = SdoRetry(attempts=4, pause_s=0.1, any_abort=True)
#: a calibration write: after a device timeout only, pausing 0.1, 0.3, 0.9 s
PATIENT_WRITE = SdoRetry(attempts=4, pause_s=0.1)


def with_retry(call: Callable[[], _T], policy: SdoRetry = COMMAND_READ) -> _T:
    """``call()``, tried again as ``policy`` says when it raises :class:`SdoAbortError`.

    :raises SdoAbortError: the device's answer, or the last attempt's abort.
    """
    for attempt in range(policy.attempts):
        try:
            return call()
        except SdoAbortError as exc:
            if not policy.retries(exc, attempt):
                raise
            if policy.pause_s > 0:
                time.sleep(policy.pause(attempt))
    raise AssertionError("unreachable")  # pragma: no cover


def sdo_read(client: MarmClient, keys: Sequence[SdoKey], *,
             policy: SdoRetry = COMMAND_READ, timeout_s: float | None = None
             ) -> tuple[SdoResult, ...]:
    """``client.sdo_read_many(keys)`` under ``policy`` (default: once more after a device
    timeout; every other abort is raised at once).

    :raises SdoAbortError: a device aborted (or still timed out after the retries).
    """
    return with_retry(lambda: client.sdo_read_many(keys, timeout_s=timeout_s), policy)


def read_each(client: MarmClient, keys: Sequence[SdoKey], *, chunk: int,
              policy: SdoRetry = COMMAND_READ, chunk_policy: SdoRetry = COMMAND_READ,
              pause_s: float = 0.0, timeout_s: Callable[[int], float | None] | None = None,
              on_chunk: Callable[[int], None] | None = None,
              fallback: tuple[type[Exception], ...] = (SdoAbortError, CommandRejected)
              ) -> list[SdoResult | Exception]:
    """Read ``keys`` in requests of ``chunk`` objects (each under ``chunk_policy``); a
    request that fails with one of ``fallback`` (an abort, a refusal) is read again
    object by object (after ``pause_s``; each under ``policy``), so that one bad object
    costs only itself.

    :param timeout_s: the reply timeout of a request of n objects (None: the client's).
    :param on_chunk: called with the number of keys after each request.
    :returns: per key its result, or the ``fallback`` exception it failed with.
    :raises CommandTimeout: the server does not answer.
    """
    wait = timeout_s if timeout_s is not None else (lambda n: None)
    out: list[SdoResult | Exception] = []
    for start in range(0, len(keys), chunk):
        part = keys[start:start + chunk]
        try:
            out.extend(sdo_read(client, part, policy=chunk_policy, timeout_s=wait(len(part))))
        except fallback:
            if pause_s > 0:
                time.sleep(pause_s)
            for key in part:
                try:
                    (result,) = sdo_read(client, [key], policy=policy, timeout_s=wait(1))
                    out.append(result)
                except fallback as exc:
                    out.append(exc)
        if on_chunk is not None:
            on_chunk(len(part))
    return out


def format_value(value: Any, data_type: str = "") -> str:
    """A value as a table shows it: unsigned integers also in hex, REAL32 with 7
    significant digits, bytes as hex, booleans as true/false."""
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        if data_type.startswith("UNSIGNED") and value > 9:
            return f"{value} (0x{value:X})"
        return str(value)
    if isinstance(value, float):
        return f"{value:.7g}" if data_type != "REAL64" else f"{value:.15g}"
    if isinstance(value, (bytes, bytearray)):
        return bytes(value).hex(" ") or "(empty)"
    return str(value)
