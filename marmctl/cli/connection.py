"""The connection of a marmctl command: connect, confirm, yield the client, stop safely.

A one-shot command (``marmctl slaves``) opens its own session with :func:`open_client`:
connect with the global ``--timeout`` (3 attempts), the key from ``--key-file`` /
``MARM_KEY_FILE`` / ``MARM_KEY`` when one is configured, GET_SLAVES_DESCRIPTION when the
command needs telemetry, and DISCONNECT at the end. Because the server stops the motors
when the controlling client disconnects (safety), a one-shot command that starts motors
runs its whole sequence inside that one session; on the way out — normally, on an error
or on Ctrl-C — :func:`safe_stop` (:mod:`marmctl.control.safe_stop`) ends any motion
(LAST_REF), engages the brakes and stops the motors before disconnecting.

In ``marmctl shell`` the shell owns one connection and puts it in the click context's
``meta`` (:data:`SHARED_CLIENT_KEY`); :func:`open_client` then yields that client and
neither connects nor disconnects, so motors started by one command keep running for the
next one. Against a real robot the shell's first command that moves it or writes to it
asks (:func:`~marmctl.cli.gating.confirm_real_robot`, ``--yes``), once per connection
(:data:`SHELL_CONFIRMED_KEY`).

Expected failures are :class:`~marmctl.errors.MarmError` subclasses with one clear line;
:mod:`marmctl.cli.errors` turns them into exit codes. This module adds three of them:
:class:`ServerUnreachable` (no reply to CONNECT: exit 3), :class:`WrongState` (a command
not allowed in the session's state: exit 4, like the server's WRONG_STATE NACK) and
:class:`SessionError` (exit 1).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator, Mapping
from typing import TYPE_CHECKING, Any

import click

import marmctl.control.safe_stop as control_stop
from marmctl.cli.context import CliContext
from marmctl.cli.gating import confirm_real_robot, gated_action
from marmctl.cli.logging_setup import configure_logging
from marmctl.cli.output import spinner
from marmctl.control.signals import defer_sigint
from marmctl.errors import (
    CommandRejected,
    CommandTimeout,
    IllegalTransition,
    MarmError,
    NotAliveError,
)
from marmctl.protocol.messages import MessageType, Status
from marmctl.protocol.states import ClientState

if TYPE_CHECKING:
    from marmctl.client import MarmClient
    from marmctl.protocol.codec import Authenticator

__all__ = [
    "SHARED_CLIENT_KEY",
    "SHELL_CONFIRMED_KEY",
    "ServerUnreachable",
    "SessionError",
    "WrongState",
    "command_path",
    "connect",
    "in_shell",
    "open_client",
    "safe_stop",
    "shared_client",
    "warn",
    "wrong_state",
]

#: The key of the shell's shared :class:`MarmClient` in ``click.Context.meta``.
SHARED_CLIENT_KEY = "marmctl.shared_client"
#: The shell's list of connections (their CONNECT reply) whose real robot the user
#: confirmed, in ``click.Context.meta``: the shell asks once per connection.
SHELL_CONFIRMED_KEY = "marmctl.shell_confirmed"


# --- errors ------------------------------------------------------------------------


class SessionError(MarmError):
    """The session could not be set up on the client side (bad host name, ...)."""


class ServerUnreachable(CommandTimeout):
    """No reply to CONNECT after every attempt: no server there (exit 3)."""

    def __init__(self, host: str, port: int, attempts: int, waited_s: float, *,
                 signed: bool = False) -> None:
        super().__init__(MessageType.CONNECT, attempts, waited_s)
        self.host = host
        self.port = port
        key = (" (and does it use the same key? a server drops datagrams whose "
               "signature it cannot verify)") if signed else ""
        self.args = (f"no reply from the server at {host}:{port} after {attempts} "
                     f"attempt{'s' if attempts != 1 else ''} — is 'marmctl server' "
                     f"running?{key}",)


class WrongState(CommandRejected):
    """A command that the session's state does not allow (checked before sending: the
    client's state table); exit 4 like the server's WRONG_STATE NACK."""

    def __init__(self, message: str, command: int, state: object,
                 allowed: Iterable[object]) -> None:
        super().__init__(command, Status.WRONG_STATE, message)
        self.state = state
        self.allowed = tuple(allowed)
        self.args = (message,)


_MOTORS_HINT = ("start the motors first, in the same session: `marmctl shell`, then "
                "`motors start IDS --mode position` (or use `marmctl move`, which runs the "
                "whole sequence)")
_HINTS: dict[str, str] = {
    "RELEASE_BRAKES": _MOTORS_HINT,
    "ENGAGE_BRAKES": _MOTORS_HINT,
    "SET_GAINS": _MOTORS_HINT,
    "REFS_MULTI": _MOTORS_HINT,
    "REFS_LAST": _MOTORS_HINT,
    "STOP_MOTORS": "no motors are started in this session",
    "START_MOTORS": "motors are already running: stop them first (`motors stop`), then "
                    "start every motor you need in one command",
    "SDO_WRITE": "SDO writes are allowed only while no motors run: stop them first "
                 "(`motors stop`)",
    "SET_PERIOD": "the period cannot change while references are streamed",
    "RESET_FAULTS": "a fault reset is refused while motors run: stop them first "
                    "(`motors stop`)",
}


def command_path() -> str:
    """The running command's words after ``marmctl`` (``motors start``)."""
    ctx = click.get_current_context(silent=True)
    if ctx is None:
        return "marmctl"
    words = ctx.command_path.split()
    return " ".join(words[1:]) if len(words) > 1 else ctx.command_path


def wrong_state(exc: IllegalTransition, what: str | None = None) -> MarmError:
    """The CLI error for a command the client's state table refused.

    :returns: :class:`WrongState` (exit 4), or :class:`~marmctl.errors.NotAliveError`
        (exit 3) when the refusal is because the server is not alive.
    """
    event = getattr(exc.event, "name", str(exc.event))
    state = getattr(exc.state, "name", str(exc.state))
    what = what or command_path()
    if exc.state == ClientState.NOT_ALIVE:
        return NotAliveError(f"{what}: the server is not alive (no status for 1.5 s); "
                             "check that 'marmctl server' still runs")
    allowed = ", ".join(getattr(s, "name", str(s)) for s in exc.allowed) or "no state"
    hint = _HINTS.get(event, "")
    if hint is _MOTORS_HINT and in_shell():
        hint = "start the motors first: `motors start IDS --mode position`"
    message = (f"{what}: not allowed in state {state} (allowed in {allowed})"
               + (f"; {hint}" if hint else ""))
    value = int(getattr(exc.event, "value", 0)) & 0xFF
    try:
        command = int(MessageType(value))
    except ValueError:
        command = 0
    return WrongState(message, command, exc.state, exc.allowed)


def shared_client() -> MarmClient | None:
    """The shell's shared client, when running inside ``marmctl shell``."""
    ctx = click.get_current_context(silent=True)
    if ctx is None:
        return None
    client: MarmClient | None = ctx.meta.get(SHARED_CLIENT_KEY)
    return client


def in_shell() -> bool:
    """True inside ``marmctl shell`` (the connection outlives the command)."""
    return shared_client() is not None


def _authenticator(obj: CliContext) -> Authenticator | None:
    """An HMAC authenticator when a key is configured (``--key-file``, MARM_KEY)."""
    try:
        from marmctl.protocol.auth import HmacAuthenticator, load_key
    except ImportError:  # no authentication support in this build
        return None
    key = load_key(obj.key_file)
    return HmacAuthenticator(key) if key is not None else None


def _client_name() -> str:
    return f"marmctl {command_path()}"[:60]


def connect(obj: CliContext, role: str, name: str) -> MarmClient:
    """A connected client (``role`` ``controller`` or ``observer``, named ``name``) with
    the global options; see :func:`open_client` for the errors."""
    from marmctl.client import MarmClient  # lazy: `marmctl --help` starts faster
    from marmctl.motion_limits import MotionLimits

    authenticator = _authenticator(obj)
    client = MarmClient(obj.host, obj.port, timeout_s=obj.timeout_s,
                        authenticator=authenticator, role=role, client_name=name,
                        motion_limits=lambda: MotionLimits.default(obj.config_path))
    try:
        info = client.connect(takeover=obj.takeover and role == "controller")
    except CommandTimeout as exc:
        client.stop_client()
        raise ServerUnreachable(obj.host, obj.port, exc.attempts, exc.waited_s,
                                signed=authenticator is not None) from exc
    except CommandRejected as exc:
        client.stop_client()
        if role == "observer" and exc.status == Status.NOT_ALLOWED:
            return connect(obj, "controller", name)  # an older server: no observers
        if exc.status == Status.BUSY:
            exc.args = (f"{exc}; another client controls the robot: wait until it "
                        "disconnects, run this command in its `marmctl shell`, or take "
                        "control with `marmctl --takeover ...` (its motors must be "
                        "stopped)",)
        raise
    except OSError as exc:
        client.stop_client()
        raise SessionError(f"cannot reach the server at {obj.host}:{obj.port}: "
                           f"{exc.strerror or exc}") from exc
    except BaseException:
        client.stop_client()
        raise
    if obj.verbosity >= 1:
        obj.progress(f"connected to {obj.host}:{obj.port} ({info.server_version or 'server'},"
                     f" session {info.session_id}, period {info.period_s * 1e3:.2f} ms)")
    return client


@contextlib.contextmanager
def open_client(obj: CliContext, *, describe: bool = True,
                role: str = "controller") -> Iterator[MarmClient]:
    """A connected :class:`MarmClient` for one command.

    Outside the shell: connect (global ``--host``/``--port``/``--timeout``, key if
    configured), GET_SLAVES_DESCRIPTION if ``describe`` (the telemetry streams start),
    yield, then — whatever happened — end any motion, engage the brakes and stop the
    motors this session started (:func:`safe_stop`), and disconnect. Inside the shell:
    the shared client, described once; nothing is stopped on the way out.

    :param describe: retrieve the slave description first (needed for telemetry and for
        starting motors).
    :param role: ``"controller"`` or ``"observer"`` (streams, slave description and SDO
        reads: read-only commands work beside another client's control; falls back to
        the controller role with a server that refuses observers; observers get the
        telemetry whether or not anyone described the slaves). A controller connects
        with TAKEOVER when the global ``--takeover`` is given.
    :raises ServerUnreachable: no reply to CONNECT (exit 3).
    :raises WrongState: the body sent a command the session's state does not allow.
    :raises CommandRejected: CONNECT refused (BUSY: another client controls the robot).
    :raises SessionError: the host cannot be resolved or reached.
    """
    shared = shared_client()
    if shared is not None:
        _confirm_in_shell(obj, shared)
        try:
            if describe and shared.slaves is None:
                shared.retrieve_slave_info()
            yield shared
        except IllegalTransition as exc:
            raise wrong_state(exc) from exc
        return
    configure_logging(obj)
    client = connect(obj, role, _client_name())
    try:  # a command that moves a real robot or writes to it asks first (--yes)
        confirm_real_robot(obj, client.server_info, command_path())
    except BaseException:
        client.stop_client()  # nothing was sent but CONNECT
        raise
    try:
        if describe:
            with spinner(obj, "describing the bus"):
                client.retrieve_slave_info()
        try:
            yield client
        except IllegalTransition as exc:
            raise wrong_state(exc) from exc
        if client.state in (ClientState.MOTORS_STARTED, ClientState.MOTORS_CONTROLLED):
            safe_stop(client, obj, stop_motors=True, why="session ends")
    except BaseException:
        safe_stop(client, obj, stop_motors=True, why="stopping safely")
        raise
    finally:
        with defer_sigint():
            client.stop_client()


def _confirm_in_shell(obj: CliContext, client: MarmClient) -> None:
    """Inside the shell: a command that moves a real robot or writes to it asks, the
    first time on this connection (a reconnect asks again).

    :raises NotConfirmed: declined, or no terminal and no ``--yes`` (nothing is sent).
    """
    path = command_path()
    info = client.server_info
    ctx = click.get_current_context(silent=True)
    confirmed: list[Any] = [] if ctx is None else ctx.meta.get(SHELL_CONFIRMED_KEY, [])
    if gated_action(path) is None or any(c is info for c in confirmed):
        return
    confirm_real_robot(obj, info, path)
    confirmed.append(info)


def safe_stop(client: MarmClient, obj: CliContext, *, stop_motors: bool,
              hold: Mapping[int, float] | None = None, why: str = "stopping safely"
              ) -> list[str]:
    """:func:`marmctl.control.safe_stop.safe_stop`, told on stderr: failures as
    ``marmctl: ...`` lines, then ``<why>: references stopped, brakes engaged (16), ...``.

    :returns: what was done (``["references stopped", "brakes engaged (16)"]``).
    """
    done = control_stop.safe_stop(client, stop_motors=stop_motors, hold=hold,
                                   warn=lambda message: warn(obj, message))
    if done:
        obj.progress(f"{why}: " + ", ".join(done))
    return done


def warn(obj: CliContext, message: str) -> None:
    """``marmctl: <message>`` on stderr (no markup)."""
    obj.err.print(f"marmctl: {message}", highlight=False, markup=False)
