"""``marmctl shell``: an interactive session that keeps one connection.

Each line is split like a POSIX shell (:mod:`shlex`) and dispatched to the same click
commands as ``marmctl`` — without the ``marmctl`` prefix — sharing the shell's connected
:class:`~marmctl.client.MarmClient` (:data:`~marmctl.cli.connection.SHARED_CLIENT_KEY`), so
``motors start 16 --mode position`` followed by ``brakes release 16`` and ``move 16 --by
0.2 --time 2`` works: the motors keep running between commands. A line may start with
``--json`` for JSON output of that command.

The prompt shows the server state as the session knows it, by the name errors and
documents give it (``marm[SLAVES_DESCRIBED]> ``, ``marm[MOTORS_STARTED]> ``;
``NOT_ALIVE`` when the server is silent). Data is never shown as live when it is not:
``motors status`` marks telemetry older than ten periods (0.1 s at least) as stale with
its age, and in ``NOT_ALIVE`` it says that the server is not answering (exit 3) instead
of printing the last tables. History lives in ``~/.marmctl_history`` (or
``--history-file`` / ``MARM_HISTORY``); Tab completes commands, options, node ids and
EDS object names (click's completion, the same as for bash). Safety events that arrive
between commands are printed before the next prompt.

Ctrl-C during a command interrupts it safely: the references stop (LAST_REF), the brakes
of the started motors are engaged, the motors stay started, and the prompt comes back.
Ctrl-C at the prompt clears the line; Ctrl-D, ``exit`` or ``quit`` leave the shell, which
then engages the brakes, stops the motors and disconnects. When stdin is not a terminal
the shell reads commands line by line without a prompt (a script), and its exit status
is that of the last command. SIGTERM or SIGHUP (the terminal closed) leave the shell the
same safe way (exit status 128 + the signal number).

Against a real robot (the server's CONNECT reply says it is not the simulator) the first
command that moves it or writes to a device asks for confirmation, once per connection
(``reconnect`` asks again); off a terminal it is refused (exit 1) unless ``--yes`` /
``MARM_YES=1`` was given (:mod:`marmctl.cli.gating`).
"""

from __future__ import annotations

import collections
import contextlib
import os
import shlex
import sys
import traceback
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from marmctl.cli.connection import SHARED_CLIENT_KEY, SHELL_CONFIRMED_KEY, open_client, safe_stop
from marmctl.cli.context import CliContext
from marmctl.cli.errors import exit_code_for
from marmctl.cli.exit_codes import ExitCode
from marmctl.cli.signals import Terminated, terminate_like_ctrl_c
from marmctl.errors import MarmError

if TYPE_CHECKING:
    from marmctl.client import MarmClient

#: Commands that make no sense inside the shell.
NOT_IN_SHELL = frozenset({"shell", "server", "sim", "chaos", "gui"})
BUILTINS = ("help", "exit", "quit", "reconnect")
DEFAULT_HISTORY = Path("~/.marmctl_history")


class Shell:
    """The read-dispatch loop of ``marmctl shell`` over one shared client.

    :param root: the ``marmctl`` group whose commands the lines run.
    :param obj: the global options (its ``json`` flag is toggled per line).
    :param client: the connected client every command shares.
    :param history_file: readline history (interactive sessions only).
    """

    def __init__(self, root: click.Group, obj: CliContext, client: MarmClient,
                 history_file: Path | None) -> None:
        self.root = root
        self.obj = obj
        self.client = client
        self.history_file = history_file
        self.interactive = sys.stdin.isatty()
        self.last_code = 0
        self._events: collections.deque[str] = collections.deque(maxlen=50)
        self._matches: list[str] = []
        self._readline: Any = None
        #: connections whose real robot the user confirmed (the first moving command asks)
        self._confirmed: list[Any] = []

    # -- the loop ---------------------------------------------------------------------

    def prompt(self) -> str:
        """``marm[STATE]> `` with the server state as this session knows it (the state's
        name, as errors and documents give it)."""
        return f"marm[{self.client.state.name}]> "

    def run(self) -> int:
        """Read and run lines until EOF, ``exit`` or ``quit``; returns the last status.

        :raises Terminated: SIGTERM or SIGHUP (the caller stops safely and exits).
        """
        from marmctl.protocol.messages import MessageType

        with terminate_like_ctrl_c():
            self.client.register_handler(MessageType.SAFETY_EVENT, self._on_safety)
            if self.interactive:
                self._setup_readline()
                self.obj.progress("marmctl shell: commands without the 'marmctl' prefix; "
                                  "'help' lists them, Tab completes, Ctrl-D leaves")
            self._warn_real_robot()
            try:
                while True:
                    self._flush_events()
                    try:
                        line = self._read()
                    except Terminated:
                        raise
                    except KeyboardInterrupt:  # at the prompt: a fresh line
                        click.echo("", err=True)
                        continue
                    except EOFError:
                        if self.interactive:
                            click.echo("", err=True)
                        break
                    if line is None:
                        break
                    text = line.strip()
                    if not text or text.startswith("#"):
                        continue
                    try:
                        tokens = shlex.split(text)
                    except ValueError as exc:
                        click.echo(f"marmctl: cannot parse the line: {exc}", err=True)
                        self.last_code = 2
                        continue
                    if tokens[0] in ("exit", "quit"):
                        break
                    self.last_code = self.execute(tokens)
            finally:
                self.client.unregister_handler(MessageType.SAFETY_EVENT, self._on_safety)
                self._save_history()
        return self.last_code

    def _warn_real_robot(self) -> None:
        info = self.client.server_info
        if info is not None and not info.simulator and not self.obj.yes:
            self.obj.progress(f"marmctl shell: {info.server_version} runs a real robot (not "
                              "the simulator): the first command that moves it or writes "
                              "to its devices asks first (--yes / MARM_YES=1: never)")

    def _read(self) -> str | None:
        if self.interactive:
            return input(self.prompt())
        line = sys.stdin.readline()
        return line if line else None

    # -- one line -------------------------------------------------------------------

    def execute(self, tokens: list[str]) -> int:
        """Run one command line (already split); returns its exit status."""
        json_line = False
        while tokens and tokens[0] == "--json":
            json_line = True
            tokens = tokens[1:]
        if not tokens:
            return ExitCode.USAGE
        name = tokens[0]
        if name == "help":
            return self._help(tokens[1:])
        if name == "reconnect":
            return self._reconnect()
        if name in NOT_IN_SHELL:
            click.echo(f"marmctl: '{name}' is not available inside the shell", err=True)
            return ExitCode.USAGE
        saved_json = self.obj.json
        self.obj.json = saved_json or json_line
        ctx = click.Context(self.root, info_name="marmctl", obj=self.obj)
        ctx.meta[SHARED_CLIENT_KEY] = self.client
        ctx.meta[SHELL_CONFIRMED_KEY] = self._confirmed
        try:
            with ctx:
                cmd_name, cmd, args = self.root.resolve_command(ctx, tokens)
                if cmd is None or cmd_name is None:
                    raise click.UsageError(f"no such command {name!r}", ctx)
                with cmd.make_context(cmd_name, args, parent=ctx) as sub:
                    cmd.invoke(sub)
            return ExitCode.OK
        except click.exceptions.Exit as exc:
            return exc.exit_code
        except click.ClickException as exc:
            exc.show()
            return exc.exit_code
        except Terminated:  # leave the shell (the caller stops safely)
            raise
        except (KeyboardInterrupt, click.exceptions.Abort):
            self._interrupted()
            return ExitCode.INTERRUPTED
        except MarmError as exc:
            if self.obj.debug:
                traceback.print_exc()
            click.echo(f"marmctl: {exc}", err=True)
            return exit_code_for(exc)
        except OSError as exc:
            if self.obj.debug:
                traceback.print_exc()
            click.echo(f"marmctl: {exc.strerror or exc}", err=True)
            return ExitCode.ERROR
        except SystemExit as exc:
            return int(exc.code) if isinstance(exc.code, int) else ExitCode.ERROR
        except Exception as exc:  # a bug in a command: report it, keep the session
            traceback.print_exc()
            click.echo(f"marmctl: internal error: {exc!r}", err=True)
            return ExitCode.ERROR
        finally:
            self.obj.json = saved_json
            sys.stdout.flush()

    def _interrupted(self) -> None:
        """After Ctrl-C in a command: stop references and engage the brakes (motors stay
        started), unless the command already did."""
        from marmctl.protocol.states import ClientState

        client = self.client
        free = client.brakes_maybe_released.intersection(client.started_motors)
        if client.state == ClientState.MOTORS_CONTROLLED or free:
            safe_stop(client, self.obj, stop_motors=False, why="interrupted")
        click.echo("marmctl: interrupted", err=True)

    def _help(self, words: list[str]) -> int:
        if words:
            return self.execute([*words, "--help"])
        ctx = click.Context(self.root, info_name="marmctl", obj=self.obj)
        lines = []
        for name in self.root.list_commands(ctx):
            if name in NOT_IN_SHELL:
                continue
            cmd = self.root.get_command(ctx, name)
            if cmd is not None and not cmd.hidden:
                lines.append(f"  {name:<10} {cmd.get_short_help_str(68)}")
        click.echo("commands (as in marmctl, without the prefix; 'help CMD' for details):")
        click.echo("\n".join(lines))
        click.echo("  help       this list; exit, quit or Ctrl-D: leave (motors stopped "
                   "safely)\n  reconnect  connect again (after the server restarted)\n"
                   "  --json CMD run CMD with JSON output")
        return 0

    def _reconnect(self) -> int:
        client = self.client
        try:
            safe_stop(client, self.obj, stop_motors=True, why="reconnect")
            client.stop_client()
            client.connect(takeover=self.obj.takeover)
            client.retrieve_slave_info()
        except MarmError as exc:
            click.echo(f"marmctl: reconnect failed: {exc}", err=True)
            return exit_code_for(exc)
        self.obj.progress("reconnected")
        return 0

    # -- safety events -------------------------------------------------------------------

    def _on_safety(self, event: Any) -> None:
        ev = event.event
        self._events.append(f"safety event {ev.cause.name} ({ev.action.name}): {ev.detail}")

    def _flush_events(self) -> None:
        while self._events:
            click.echo(f"marmctl: {self._events.popleft()}", err=True)

    # -- readline --------------------------------------------------------------------

    def _setup_readline(self) -> None:
        try:
            import readline
        except ImportError:  # no readline on this platform: plain input()
            return
        self._readline = readline
        readline.set_completer_delims(" \t\n")
        readline.set_completer(self.complete)
        if "libedit" in (readline.__doc__ or ""):
            readline.parse_and_bind("bind ^I rl_complete")
        else:
            readline.parse_and_bind("tab: complete")
        readline.set_history_length(1000)
        if self.history_file is not None and self.history_file.is_file():
            with contextlib.suppress(OSError):
                readline.read_history_file(str(self.history_file))

    def _save_history(self) -> None:
        if self._readline is None or self.history_file is None:
            return
        try:
            self._readline.write_history_file(str(self.history_file))
        except OSError as exc:
            click.echo(f"marmctl: cannot write the history {self.history_file}: "
                       f"{exc.strerror or exc}", err=True)

    def completions(self, line: str) -> list[str]:
        """What Tab offers at the end of ``line`` (commands, options, ids, objects)."""
        from click.shell_completion import ShellComplete

        try:
            words = shlex.split(line)
        except ValueError:
            words = line.split()
        incomplete = words.pop() if line and not line[-1].isspace() and words else ""
        while words and words[0] == "--json":
            words = words[1:]
        if not words:
            ctx = click.Context(self.root, info_name="marmctl", obj=self.obj)
            names = [n for n in self.root.list_commands(ctx) if n not in NOT_IN_SHELL]
            return sorted(n for n in (*names, *BUILTINS) if n.startswith(incomplete))
        if words[0] == "help":
            words = words[1:]
            if not words:
                return self.completions(incomplete)
        comp = ShellComplete(self.root, {"obj": self.obj}, "marmctl", "_MARMCTL_COMPLETE")
        try:
            items = comp.get_completions(words, incomplete)
        except Exception:  # completion must never break the prompt
            return []
        return [i.value for i in items if i.type == "plain"]

    def complete(self, text: str, state: int) -> str | None:
        """The readline completer."""
        if state == 0:
            rl = self._readline
            line = rl.get_line_buffer()[:rl.get_endidx()] if rl is not None else text
            self._matches = [m for m in self.completions(line) if m.startswith(text)]
        return self._matches[state] if state < len(self._matches) else None


@click.command()
@click.option("--history-file", type=click.Path(dir_okay=False, path_type=Path),
              envvar="MARM_HISTORY", default=None,
              help="Where the history is kept (default ~/.marmctl_history) "
                   "[env MARM_HISTORY].")
@click.pass_context
def shell(ctx: click.Context, history_file: Path | None) -> None:
    """An interactive session on one connection: the marmctl commands without the
    prefix (motors started by one keep running for the next), history, Tab completion
    and a prompt with the server state (marm[MOTORS_STARTED]>).

    Ctrl-C during a command stops the references and engages the brakes, and the prompt
    comes back; Ctrl-D or exit leaves (brakes engaged, motors stopped, disconnected).
    """
    obj = ctx.find_object(CliContext)
    if obj is None:
        obj = CliContext()
    if history_file is None:
        history_file = DEFAULT_HISTORY
    history = Path(os.path.expanduser(str(history_file)))
    root = ctx.find_root().command
    assert isinstance(root, click.Group)
    try:
        with open_client(obj, describe=True) as client:
            code = Shell(root, obj, client, history).run()
    except Terminated as exc:
        click.echo(f"marmctl: shell {exc}", err=True)
        raise SystemExit(128 + exc.signum) from None
    if code:
        raise SystemExit(code)
