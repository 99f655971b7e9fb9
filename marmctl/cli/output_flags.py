"""The global output flags (``--json``, ``-q``, ``-v``, ``--debug``) after a subcommand too.

``marmctl --json status`` and ``marmctl status --json`` mean the same: every command of the
tree gets hidden copies of the root's output flags that set the same fields of the
:class:`~marmctl.cli.context.CliContext`. A command that has an option of the same name
(``procedure run --json``) keeps its own. Groups that add commands lazily (``sdo``) are
covered because the flags are added when a group hands out a command, not at import.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import click

from marmctl.cli.context import CliContext

__all__ = ["OutputFlagsGroup", "add_output_flags"]

_MARK = "_marm_output_flags"


def _context(ctx: click.Context) -> CliContext | None:
    return ctx.find_object(CliContext)


def _set_json(ctx: click.Context, _param: click.Parameter, value: bool) -> None:
    obj = _context(ctx)
    if value and obj is not None:
        obj.json = True


def _set_quiet(ctx: click.Context, _param: click.Parameter, value: bool) -> None:
    obj = _context(ctx)
    if value and obj is not None:
        obj.verbosity = -1


def _add_verbose(ctx: click.Context, _param: click.Parameter, value: int) -> None:
    obj = _context(ctx)
    if value and obj is not None and obj.verbosity >= 0:
        obj.verbosity += value


def _set_debug(ctx: click.Context, _param: click.Parameter, value: bool) -> None:
    obj = _context(ctx)
    if value and obj is not None:
        obj.debug = True


def _flags() -> list[tuple[list[str], dict[str, Any]]]:
    return [
        (["--json"], {"is_flag": True, "callback": _set_json}),
        (["-q", "--quiet"], {"is_flag": True, "callback": _set_quiet}),
        (["-v", "--verbose"], {"count": True, "callback": _add_verbose}),
        (["--debug"], {"is_flag": True, "callback": _set_debug}),
    ]


def add_output_flags(command: click.Command) -> click.Command:
    """Give ``command`` (and, for a group, every command it hands out) the output flags;
    idempotent. Returns ``command``."""
    if getattr(command, _MARK, False):
        return command
    setattr(command, _MARK, True)
    taken = {opt for p in command.params for opt in (*p.opts, *p.secondary_opts)}
    for decls, attrs in _flags():
        if taken.isdisjoint(decls):
            command.params.append(click.Option(decls, expose_value=False, hidden=True,
                                               **attrs))
    if isinstance(command, click.Group):
        _wrap_get_command(command)
    return command


def _wrap_get_command(group: click.Group) -> None:
    """Flag the commands of ``group`` as it hands them out (lazy groups included)."""
    original: Callable[[click.Context, str], click.Command | None] = group.get_command

    def get_command(ctx: click.Context, cmd_name: str) -> click.Command | None:
        found = original(ctx, cmd_name)
        return add_output_flags(found) if found is not None else None

    group.get_command = get_command  # type: ignore[method-assign]


class OutputFlagsGroup(click.Group):
    """The root group: every subcommand it hands out accepts the output flags."""

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        """A command by name, with the output flags added."""
        found = super().get_command(ctx, cmd_name)
        return add_output_flags(found) if found is not None else None
