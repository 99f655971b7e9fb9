"""What the marmctl commands share: the connection, the robot configuration, the EDS
dictionaries, the safe stop and the rendering helpers.

A one-shot command (``marmctl slaves``) opens its own session with :func:`open_client`:
connect with the global ``--timeout`` (3 attempts), the key from ``--key-file`` /
``MARM_KEY_FILE`` / ``MARM_KEY`` when one is configured, GET_SLAVES_DESCRIPTION when the
command needs telemetry, and DISCONNECT at the end. Because the server stops the motors
when the controlling client disconnects (safety), a one-shot command that starts motors
runs its whole sequence inside that one session; on the way out — normally, on an error
or on Ctrl-C — :func:`safe_stop` ends any motion (LAST_REF), engages the brakes and stops
the motors before disconnecting.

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
:class:`NoTelemetry` (exit 3).
"""

from __future__ import annotations

import contextlib
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from marmctl.cli.context import CliContext
from marmctl.cli.gating import confirm_real_robot
from marmctl.errors import CommandRejected, CommandTimeout, IllegalTransition, MarmError
from marmctl.od.tables import SDO_PROTOCOL_TIMED_OUT

if TYPE_CHECKING:
    from rich.console import RenderableType
    from rich.progress import Progress

    from marmctl.client import MarmClient
    from marmctl.config import RobotConfig
    from marmctl.od.dictionary import EdsDictionary
    from marmctl.protocol.codec import Authenticator
    from marmctl.protocol.messages import MotorStatusRecord, SdoKey, SdoResult

__all__ = [
    "SHARED_CLIENT_KEY",
    "SHELL_CONFIRMED_KEY",
    "NoTelemetry",
    "ServerUnreachable",
    "SessionError",
    "WrongState",
    "defer_sigint",
    "dictionary_for",
    "emit",
    "format_value",
    "in_shell",
    "load_dictionaries",
    "make_progress",
    "open_client",
    "print_table",
    "require_alive",
    "robot_config",
    "robot_config_at",
    "safe_stop",
    "sdo_read",
    "shared_client",
    "stale_after_s",
    "telemetry_age_s",
    "wait_for_motors",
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
        from marmctl.protocol.messages import MessageType

        super().__init__(MessageType.CONNECT, attempts, waited_s)
        self.host = host
        self.port = port
        key = (" (and does it use the same key? a server drops datagrams whose "
               "signature it cannot verify)") if signed else ""
        self.args = (f"no reply from the server at {host}:{port} after {attempts} "
                     f"attempt{'s' if attempts != 1 else ''} — is 'marmctl server' "
                     f"running?{key}",)


class NoTelemetry(CommandTimeout):
    """Telemetry the command needs did not arrive in time (exit 3)."""

    def __init__(self, message: str, waited_s: float) -> None:
        from marmctl.protocol.messages import MessageType

        super().__init__(MessageType.MOTOR_STATUS, 1, waited_s)
        self.args = (message,)


class WrongState(CommandRejected):
    """A command that the session's state does not allow (checked before sending: the
    client's state table); exit 4 like the server's WRONG_STATE NACK."""

    def __init__(self, message: str, command: int, state: object,
                 allowed: Iterable[object]) -> None:
        from marmctl.protocol.messages import Status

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


def _command_path() -> str:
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
    from marmctl.errors import NotAliveError
    from marmctl.protocol.messages import MessageType
    from marmctl.protocol.states import ClientState

    event = getattr(exc.event, "name", str(exc.event))
    state = getattr(exc.state, "name", str(exc.state))
    what = what or _command_path()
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


# --- configuration and dictionaries -----------------------------------------------------

_configs: dict[str, RobotConfig] = {}
_config_lock = threading.Lock()


def robot_config_at(path: Path | str | None) -> RobotConfig:
    """The robot configuration at ``path`` (None: ``MARM_CONFIG`` or the packaged one),
    loaded once per process.

    :raises ConfigError: the file is missing or invalid.
    """
    import os

    from marmctl.config import DEFAULT_CONFIG_PATH, ENV_CONFIG, load_robot_config

    resolved = Path(path) if path is not None else Path(
        os.environ.get(ENV_CONFIG) or DEFAULT_CONFIG_PATH)
    key = str(resolved.resolve())
    with _config_lock:
        found = _configs.get(key)
        if found is None:
            found = _configs[key] = load_robot_config(resolved)
        return found


def robot_config(obj: CliContext) -> RobotConfig:
    """The robot configuration named by the global ``--config`` (cached).

    :raises ConfigError: the file is missing or invalid.
    """
    return robot_config_at(obj.config_path)


def load_dictionaries(obj: CliContext) -> dict[int, EdsDictionary]:
    """The EDS dictionary of every configured node, ``{node id: dictionary}`` (each file
    parsed once per process).

    :raises ConfigError: the configuration is invalid.
    :raises MarmError: an EDS file cannot be read or parsed.
    """
    config = robot_config(obj)
    return {n.node_id: _load(n.eds_path) for n in config.nodes}


def dictionary_for(obj: CliContext, node_id: int) -> EdsDictionary:
    """The EDS dictionary of one configured node.

    :raises click.BadParameter: the node is not configured.
    :raises MarmError: the EDS cannot be read.
    """
    config = robot_config(obj)
    try:
        node = config.node(node_id)
    except KeyError:
        from marmctl.cli.ids import format_ids

        raise click.BadParameter(
            f"unknown node {node_id}; nodes are "
            f"{format_ids(n.node_id for n in config.nodes)}") from None
    return _load(node.eds_path)


def _load(path: Path) -> EdsDictionary:
    from marmctl.od.dictionary import load_eds

    try:
        return load_eds(path)
    except (OSError, ValueError) as exc:
        raise MarmError(f"cannot read the EDS {path}: {exc}") from exc


# --- the session -----------------------------------------------------------------------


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


class _StderrHandler(logging.Handler):
    """Log records to the *current* ``sys.stderr`` (click's test runner swaps it)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            sys.stderr.write(self.format(record) + "\n")
        except Exception:  # never let logging break a command
            self.handleError(record)


_log_handler: _StderrHandler | None = None


def _configure_logging(obj: CliContext) -> None:
    """Client log lines on stderr: errors only by default, -v info, -vv debug."""
    global _log_handler
    logger = logging.getLogger("marmctl.client")
    if _log_handler is None:
        _log_handler = _StderrHandler()
        _log_handler.setFormatter(logging.Formatter("marmctl: [%(levelname)s] %(message)s"))
        logger.addHandler(_log_handler)
    level = (logging.ERROR if obj.verbosity <= 0 else logging.INFO if obj.verbosity == 1
             else logging.DEBUG)
    _log_handler.setLevel(level)
    if obj.verbosity >= 1:
        logger.setLevel(level)


def _authenticator(obj: CliContext) -> Authenticator | None:
    """An HMAC authenticator when a key is configured (``--key-file``, MARM_KEY)."""
    try:
        from marmctl.protocol.auth import HmacAuthenticator, load_key
    except ImportError:  # no authentication support in this build
        return None
    key = load_key(obj.key_file)
    return HmacAuthenticator(key) if key is not None else None


def _client_name() -> str:
    return f"marmctl {_command_path()}"[:60]


def _connect(obj: CliContext, role: str, name: str) -> MarmClient:
    from marmctl.client import MarmClient
    from marmctl.motion_limits import MotionLimits
    from marmctl.protocol.messages import Status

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
            return _connect(obj, "controller", name)  # an older server: no observers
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
    from marmctl.protocol.states import ClientState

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
    _configure_logging(obj)
    client = _connect(obj, role, _client_name())
    try:  # a command that moves a real robot or writes to it asks first (--yes)
        confirm_real_robot(obj, client.server_info, _command_path())
    except BaseException:
        client.stop_client()  # nothing was sent but CONNECT
        raise
    try:
        if describe:
            with _spinner(obj, "describing the bus"):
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
    from marmctl.cli.gating import gated_action

    path = _command_path()
    info = client.server_info
    ctx = click.get_current_context(silent=True)
    confirmed: list[Any] = [] if ctx is None else ctx.meta.get(SHELL_CONFIRMED_KEY, [])
    if gated_action(path) is None or any(c is info for c in confirmed):
        return
    confirm_real_robot(obj, info, path)
    confirmed.append(info)


@contextlib.contextmanager
def defer_sigint() -> Iterator[None]:
    """Ignore Ctrl-C, SIGTERM and SIGHUP while a safe stop runs (only the main thread
    gets signals): the stop itself must not be interrupted."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    from marmctl.cli.signals import TERMINATING_SIGNALS

    pressed: list[int] = []

    def remember(signum: int, frame: object) -> None:
        pressed.append(signum)

    previous: dict[signal.Signals, Any] = {}
    try:
        for sig in (signal.SIGINT, *TERMINATING_SIGNALS):
            previous[sig] = signal.signal(sig, remember)
    except ValueError:  # not in the main interpreter
        pass
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def safe_stop(client: MarmClient, obj: CliContext, *, stop_motors: bool,
              hold: Mapping[int, float] | None = None, why: str = "stopping safely"
              ) -> list[str]:
    """End a motion safely: LAST_REF (holding ``hold`` or the measured positions), engage
    the brakes of every started motor (unless the server acknowledged them all engaged
    since the last release: :attr:`MarmClient.brakes_maybe_released`) and, if
    ``stop_motors``, stop them.

    Ctrl-C is ignored meanwhile. Failures are reported on stderr, never raised (the
    server's own recovery still runs on disconnect and comm break).

    :returns: what was done (``["references stopped", "brakes engaged (16)"]``).
    """
    from marmctl.cli.ids import format_ids
    from marmctl.protocol.messages import RefFlag
    from marmctl.protocol.states import ClientState

    started = sorted(client.started_motors)
    done: list[str] = []
    if not started or not client.running:
        return done
    with defer_sigint():
        state = client.state
        if state == ClientState.MOTORS_CONTROLLED:
            refs: dict[int, float] = {}
            for i in started:
                if hold is not None and i in hold:
                    refs[i] = float(hold[i])
                    continue
                status = client.motor(i)
                if status is not None:
                    refs[i] = float(status.link_position_rad)
            try:
                if refs:
                    client.feed_motors(refs, RefFlag.LAST_REF)
                    done.append("references stopped")
            except MarmError as exc:
                _warn(obj, f"stopping the references failed: {exc}")
        # from acknowledged state, never from telemetry: a sample can predate a release
        free = sorted(client.brakes_maybe_released.intersection(started))
        if free and client.state in (ClientState.MOTORS_STARTED,
                                     ClientState.MOTORS_CONTROLLED,
                                     ClientState.MOTORS_STOPPED):
            try:
                client.engage_brakes(started)
                done.append(f"brakes engaged ({format_ids(started)})")
            except MarmError as exc:
                _warn(obj, f"engaging the brakes failed: {exc}")
        if stop_motors and client.state in (ClientState.MOTORS_STARTED,
                                            ClientState.MOTORS_CONTROLLED):
            try:
                client.stop_motors()
                done.append("motors stopped")
            except MarmError as exc:
                _warn(obj, f"stopping the motors failed: {exc}")
    if done:
        obj.progress(f"{why}: " + ", ".join(done))
    return done


def _warn(obj: CliContext, message: str) -> None:
    obj.err.print(f"marmctl: {message}", highlight=False, markup=False)


#: telemetry older than this many periods (and 0.1 s) is shown as stale, with its age
STALE_PERIODS = 10


def stale_after_s(client: MarmClient) -> float:
    """The age above which telemetry is stale: :data:`STALE_PERIODS` periods, 0.1 s at
    least (the streams come every period; a loaded client may lag a few)."""
    return max(0.1, STALE_PERIODS * client.period_s)


def telemetry_age_s(client: MarmClient) -> float | None:
    """How old the latest motor telemetry is (s), None when there is none."""
    latest = client.motor_status()
    return None if latest is None else max(0.0, time.monotonic() - latest.received_at_s)


#: how long ``record`` and ``monitor`` wait for the first telemetry before saying so
FIRST_TELEMETRY_WAIT_S = 1.0


def warn_if_no_telemetry(obj: CliContext, client: MarmClient, command: str) -> bool:
    """Say on stderr that no motor telemetry arrived (the server state and what to
    check), instead of a command finishing silently with nothing; True if it warned."""
    if client.motor_status() is not None:
        return False
    status = client.server_status()
    state = status.state.name if status is not None else "unknown (no server status)"
    _warn(obj, f"{command}: no telemetry arrived within {FIRST_TELEMETRY_WAIT_S:g} s "
               f"(server state {state}): the cyclic exchange may be stopped or no node "
               "answers (see `marmctl status` and `marmctl slaves`); a server older than "
               "this client streams telemetry only to a controller that described the "
               "slaves")
    return True


def require_alive(client: MarmClient) -> None:
    """Refuse to show data when the server is not answering: whatever telemetry the
    client still holds is history, not the robot's state.

    :raises NotAliveError: the client is NOT_ALIVE (no server status for 1.5 s).
    """
    from marmctl.errors import NotAliveError
    from marmctl.protocol.states import ClientState

    if client.state == ClientState.NOT_ALIVE:
        age = telemetry_age_s(client)
        last = "" if age is None else f"; its last motor data is {age:.1f} s old"
        raise NotAliveError(f"{_command_path()}: the server is not answering (no status "
                            f"for 1.5 s{last}); check that 'marmctl server' runs, then "
                            "`reconnect` in the shell")


def wait_for_motors(client: MarmClient, ids: Iterable[int], timeout_s: float = 2.0
                    ) -> dict[int, MotorStatusRecord]:
    """The latest status of every motor in ``ids``, waiting for telemetry if needed.

    :raises NotAliveError: the server is not answering (no status for 1.5 s): whatever
        telemetry the client still holds is history, not the robot's state.
    :raises NoTelemetry: some motor reported nothing within ``timeout_s``.
    """
    wanted = list(ids)
    end = time.monotonic() + timeout_s
    while True:
        require_alive(client)
        found = {i: s for i in wanted if (s := client.motor(i)) is not None}
        if len(found) == len(wanted):
            return found
        if time.monotonic() >= end:
            from marmctl.cli.ids import format_ids

            missing = [i for i in wanted if i not in found]
            why = ("is the node on the bus? see `marmctl slaves`" if found or
                   client.role.name != "OBSERVER" else
                   "another client controls the robot and the server streams telemetry "
                   "only once it has described the slaves (`slaves` in its session)")
            raise NoTelemetry(f"no motor status from {format_ids(missing)} within "
                              f"{timeout_s:.1f} s ({why})", timeout_s)
        time.sleep(0.01)


#: CiA 301 "SDO protocol timed out": the one abort worth a retry of an (idempotent) read
SDO_TIMEOUT_ABORT = SDO_PROTOCOL_TIMED_OUT


def sdo_read(client: MarmClient, keys: Sequence[SdoKey], *, retries: int = 1
             ) -> tuple[SdoResult, ...]:
    """``client.sdo_read_many(keys)``, retried when a device timed out (abort
    0x05040000): a read is idempotent, and a late response of an earlier transfer on a
    busy bus makes the next one fail once. Every other abort is raised at once.

    :raises SdoAbortError: a device aborted (or still timed out after the retries).
    """
    from marmctl.errors import SdoAbortError

    for attempt in range(retries + 1):
        try:
            return client.sdo_read_many(keys)
        except SdoAbortError as exc:
            if exc.code != SDO_TIMEOUT_ABORT or attempt == retries:
                raise
    raise AssertionError("unreachable")


# --- rendering ----------------------------------------------------------------------------


def emit(obj: CliContext, document: Any, render: Callable[[], None]) -> None:
    """Write a command's result to stdout: JSON with ``--json``, else ``render()``."""
    if obj.json:
        from marmctl.cli.output import dump_json

        click.echo(dump_json(document))
    else:
        render()


def print_table(obj: CliContext, renderable: RenderableType) -> None:
    """Print a rich table on stdout; off a terminal, at its natural width (no wrapping
    at 80 columns, so that pipes and logs keep one row per line)."""
    console = obj.out
    if console.is_terminal:
        console.print(renderable)
        return
    from rich.console import Console
    from rich.measure import Measurement

    width = Measurement.get(console, console.options.update(width=4000), renderable).maximum
    Console(file=console.file, width=max(40, min(width, 4000)), soft_wrap=True,
            no_color=console.no_color).print(renderable)


def _progress_enabled(obj: CliContext) -> bool:
    return obj.verbosity >= 0 and obj.err.is_terminal


def make_progress(obj: CliContext) -> Progress:
    """A transient rich progress bar on stderr (off with ``-q`` or off a terminal)."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeRemainingColumn,
    )

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeRemainingColumn(), console=obj.err, transient=True,
                    disable=not _progress_enabled(obj))


@contextlib.contextmanager
def _spinner(obj: CliContext, message: str) -> Iterator[None]:
    if not _progress_enabled(obj):
        yield
        return
    with obj.err.status(message):
        yield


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
