"""Exceptions become exit codes here, and only here (house rule 3).

An expected failure prints one line on stderr — what failed, why, what to do — and no
traceback unless ``--debug`` (or ``MARM_DEBUG=1``) was given.

One table for every command (README "Exit codes", the root ``--help``): a bad value
refused *before anything was sent* — a bad id, an unknown EDS name, a value outside the
EDS limits or the joint limits, a NaN — is usage (2), whichever check found it; a value
the server refuses is that NACK (4), and so is a command the session's state does not
allow (refused before sending as the server would: ``WrongState``).
"""

from __future__ import annotations

import os
import sys
import traceback

import click

from marmctl import errors
from marmctl.cli.exit_codes import ExitCode
from marmctl.cli.signals import interruption_message

# Most specific first: the first matching class decides the exit code.
_EXIT_CODES: tuple[tuple[type[BaseException], ExitCode], ...] = (
    (errors.SafetyStop, ExitCode.SAFETY_STOP),
    (errors.SdoAbortError, ExitCode.SDO_ABORT),
    (errors.CommandTimeout, ExitCode.TIMEOUT),
    (errors.NotAliveError, ExitCode.TIMEOUT),
    (errors.CommandRejected, ExitCode.NACK),
    (errors.SdoValidationError, ExitCode.USAGE),  # refused before sending
    (errors.MessageError, ExitCode.USAGE),  # a value the wire cannot carry, not sent
    # a value past a limit, refused before anything was sent: like `move --to 50`
    (errors.MotionRefused, ExitCode.USAGE),
    (errors.MarmError, ExitCode.ERROR),
)

#: What click reads as true in a flag's environment variable (``MARM_DEBUG=1``).
_TRUE_WORDS = frozenset({"1", "true", "t", "yes", "y", "on"})


def debug_requested(argv: list[str], environ: dict[str, str] | None = None) -> bool:
    """``--debug`` anywhere on the command line, or ``MARM_DEBUG`` set true."""
    env = os.environ if environ is None else environ
    return "--debug" in argv or env.get("MARM_DEBUG", "").strip().lower() in _TRUE_WORDS


def exit_code_for(exc: BaseException) -> ExitCode:
    """The documented exit code of an exception raised by a command."""
    for cls, code in _EXIT_CODES:
        if isinstance(exc, cls):
            return code
    return ExitCode.ERROR


def _interrupted(exc: BaseException) -> int:
    """Ctrl-C (130) or SIGTERM/SIGHUP (128 + the signal), after the command's safe stop."""
    signalled = interruption_message(exc)
    message, code = signalled or ("interrupted", int(ExitCode.INTERRUPTED))
    click.echo(f"marmctl: {message}", err=True)
    return code


def run_with_exit_codes(group: click.Group, argv: list[str]) -> int:
    """Run the click group; map expected failures to one stderr line and an exit code."""
    debug = debug_requested(argv)
    try:
        # Without standalone mode click returns the code of ctx.exit(n) instead of
        # raising it.
        returned = group.main(args=argv, prog_name="marmctl", standalone_mode=False)
    except click.exceptions.Abort as exc:
        return _interrupted(exc)
    except click.ClickException as exc:
        exc.show()
        return exc.exit_code
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except KeyboardInterrupt as exc:
        return _interrupted(exc)
    except errors.MarmError as exc:
        if debug:
            traceback.print_exc()
        click.echo(f"marmctl: {exc}", err=True)
        return exit_code_for(exc)
    except OSError as exc:
        if debug:
            traceback.print_exc()
        click.echo(f"marmctl: {exc.strerror or exc}: {exc.filename or ''}".rstrip(": "), err=True)
        return ExitCode.ERROR
    except SystemExit as exc:
        return int(exc.code) if isinstance(exc.code, int) else ExitCode.ERROR
    sys.stdout.flush()
    if isinstance(returned, int) and not isinstance(returned, bool):
        return returned
    return ExitCode.OK
