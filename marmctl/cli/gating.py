"""Real-robot gating: commands that move the robot or write to a device ask first.

The server says in its CONNECT reply whether its bus is the simulator
(``ConnectReply.simulator``). Against a real robot, the commands of
:data:`GATED_COMMANDS` ask for confirmation on a terminal and, off a terminal (scripts,
CI), need ``--yes`` (or ``MARM_YES=1``); otherwise they stop before they send anything
that moves or writes. Read-only commands never ask. Every gated path goes through
:func:`confirm_real_robot`: :func:`marmctl.cli.connection.open_client` calls it for each
command, ``procedure run`` before its run.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from types import MappingProxyType

import click

from marmctl.cli.context import CliContext
from marmctl.errors import MarmError
from marmctl.protocol.messages import ConnectReply

__all__ = ["GATED_COMMANDS", "NotConfirmed", "confirm_real_robot", "gated_action"]

#: Command paths (or groups, ending in a space) that move the robot or write to a
#: device -> what they do, for the question.
GATED_COMMANDS: Mapping[str, str] = MappingProxyType({
    "motors start": "start motors",
    "move": "move joints",
    "brakes release": "release brakes",
    "run ": "run a use case that moves the robot",
    "procedure run": "run a procedure that moves the robot and writes to its devices",
    "sdo write": "write to a device's object dictionary",
    "sdo load": "load a DCF into devices",
    "sdo rollback": "restore device parameters from a journal",
})


class NotConfirmed(MarmError):
    """A command that would move a real robot or write to it was not confirmed."""


def gated_action(command_path: str) -> str | None:
    """What ``command_path`` (``"motors start"``) does to the robot, or None when it is
    read-only (never asks)."""
    for path, action in GATED_COMMANDS.items():
        if command_path == path or (path.endswith(" ") and command_path.startswith(path)):
            return action
    return None


def confirm_real_robot(obj: CliContext, info: ConnectReply | None, command_path: str,
                       *, interactive: bool | None = None) -> None:
    """Ask before ``command_path`` moves or writes to a real robot (see the module
    docstring). Nothing happens for a read-only command, the simulator or ``--yes``.

    :param info: the server's CONNECT reply (None: not connected yet: treated as real).
    :param interactive: ask on the terminal (default: stdin and stderr are terminals).
    :raises NotConfirmed: declined, or no terminal and no ``--yes`` / ``MARM_YES=1``.
    """
    action = gated_action(command_path)
    if action is None or (info is not None and info.simulator) or obj.yes:
        return
    server = (f"the server at {obj.host}:{obj.port}"
              + (f" ({info.server_version})" if info is not None else ""))
    what = f"{server} runs a real robot (not the simulator); `marmctl {command_path}` " \
           f"will {action}"
    if interactive is None:
        interactive = sys.stdin.isatty() and sys.stderr.isatty()
    if not interactive:
        raise NotConfirmed(f"refused: {what}. Confirm on a terminal, or pass --yes "
                           "(MARM_YES=1) to run it unattended")
    if not click.confirm(f"{what}. Continue?", default=False, err=True):
        raise NotConfirmed(f"not confirmed: `marmctl {command_path}` did nothing")
