"""Node-id arguments of the marmctl commands: click types and shell completion.

The one id grammar of every command (documented once for users: the root ``--help`` and
README.md; parsed without click by :mod:`marmctl.control.ids`). ``IDS`` names a set of
nodes:
comma-separated items, each

* a node id (``11``, ``0x10``) or an inclusive range (``11-16``);
* an arm, ``arm1`` .. ``armN``: the topology's arms are the tens-digit groups of node ids
  that hold joint drives (``arm1`` = nodes 11-17: six drives and the wrist FT6);
* ``base``: every node outside the arms (the IMU and the power board, 40 and 41);
* ``all``: every node;
* a node name from the configuration (``arm1_joint6``, ``power_board``);

each reduced to the nodes of the class the command needs (a motor command wants drives);
items mix freely (``arm1,21-23,36``). ``NODE`` is one node (an id or a name). Both are
checked against the robot configuration (``--config``): an id that does not exist, a
group without a node of the wanted class, or a node of another class is a
:class:`click.BadParameter` naming the ids and what exists.

Completion callbacks (click's ``shell_complete``) offer node ids, arms and ``all`` for
``IDS``/``NODE``, and for an SDO object argument the object names of the chosen node's
EDS (case-insensitive prefix; ``0x`` completes indices).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import click
from click.shell_completion import CompletionItem

from marmctl.cli.context import CliContext
from marmctl.cli.robot_config import robot_config_at
from marmctl.control.ids import (
    BASE,
    Kind,
    arms_of,
    base_of,
    format_ids,
    groups_of,
    node_ids_of,
    parse_ids,
    several_nodes,
)

if TYPE_CHECKING:
    from marmctl.config import RobotConfig

__all__ = [
    "BASE",
    "DRIVE_IDS",
    "IDS",
    "NODE",
    "IdsParamType",
    "NodeParamType",
    "arms_of",
    "base_of",
    "complete_object_names",
    "complete_sdo_pairs",
    "format_ids",
    "parse_ids",
]

def _config_for(ctx: click.Context | None) -> RobotConfig:
    """The robot configuration of a command's context (``--config`` of the root)."""
    obj = ctx.find_object(CliContext) if ctx is not None else None
    if obj is not None:
        return robot_config_at(obj.config_path)
    path = None
    if ctx is not None:
        path = ctx.find_root().params.get("config_path")
    return robot_config_at(path)


def _safe_config(ctx: click.Context | None) -> RobotConfig | None:
    try:
        return _config_for(ctx)
    except Exception:  # completion must never fail loudly
        return None


class IdsParamType(click.ParamType):
    """A click type for ``IDS`` (``11,12``, ``11-16``, ``arm1``, ``all``) -> tuple of ids.

    :param kind: ``"drive"`` (motor commands) or ``"node"`` (any configured node).
    """

    name = "ids"

    def __init__(self, kind: Kind = "drive") -> None:
        self.kind: Kind = kind

    def get_metavar(self, param: click.Parameter, ctx: click.Context | None = None) -> str:
        """``IDS`` in the usage line."""
        return "IDS"

    def convert(self, value: Any, param: click.Parameter | None,
                ctx: click.Context | None) -> tuple[int, ...]:
        """Parse and validate against the configuration (``click.BadParameter``)."""
        if isinstance(value, tuple):
            return value
        if isinstance(value, int) and not isinstance(value, bool):
            value = str(value)
        try:
            return parse_ids(str(value), _config_for(ctx), self.kind)
        except ValueError as exc:
            self.fail(str(exc), param, ctx)

    def shell_complete(self, ctx: click.Context, param: click.Parameter,
                       incomplete: str) -> list[CompletionItem]:
        """Complete the last comma-separated item: ids, ``armN``, ``base``, ``all``."""
        config = _safe_config(ctx)
        if config is None:
            return []
        head, sep, last = incomplete.rpartition(",")
        prefix = head + sep
        ids = node_ids_of(config, self.kind)
        names = {n.node_id: n.name for n in config.nodes}
        words: list[tuple[str, str]] = []
        if not sep:
            words.append(("all", f"every {self.kind}"))
        words.extend((word, format_ids(members)) for word, members in groups_of(config,
                                                                               self.kind))
        words.extend((str(i), names.get(i, "")) for i in ids)
        low = last.lower()
        return [CompletionItem(prefix + w, help=h) for w, h in words if w.startswith(low)]


class NodeParamType(click.ParamType):
    """A click type for one configured ``NODE`` (an id or a node name) -> int."""

    name = "node"

    def get_metavar(self, param: click.Parameter, ctx: click.Context | None = None) -> str:
        """``NODE`` in the usage line."""
        return "NODE"

    def convert(self, value: Any, param: click.Parameter | None,
                ctx: click.Context | None) -> int:
        """Parse and validate against the configuration (``click.BadParameter``)."""
        if isinstance(value, int) and not isinstance(value, bool):
            text = str(value)
        else:
            text = str(value).strip()
        config = _config_for(ctx)
        ids = [n.node_id for n in config.nodes]
        by_name = {n.name.lower(): n.node_id for n in config.nodes}
        if text.lower() in by_name:
            return by_name[text.lower()]
        group = several_nodes(config, text)
        if group is not None:
            self.fail(f"{text!r} names several nodes ({format_ids(group)}); give one NODE: "
                      "an id or a name", param, ctx)
        try:
            node = int(text, 0)
        except ValueError:
            self.fail(f"{text!r} is not a node id or name; nodes are {format_ids(ids)}",
                      param, ctx)
        if node not in ids:
            self.fail(f"unknown node {node}; nodes are {format_ids(ids)}", param, ctx)
        return node

    def shell_complete(self, ctx: click.Context, param: click.Parameter,
                       incomplete: str) -> list[CompletionItem]:
        """Complete node ids (with their names as help)."""
        config = _safe_config(ctx)
        if config is None:
            return []
        return [CompletionItem(str(n.node_id), help=f"{n.name} ({n.device_class.value})")
                for n in config.nodes if str(n.node_id).startswith(incomplete)]


#: ``IDS`` of drives (motor, brake, LED and move commands).
DRIVE_IDS = IdsParamType("drive")
#: ``IDS`` of any configured node.
IDS = IdsParamType("node")
#: One configured node.
NODE = NodeParamType()


def _object_items(ctx: click.Context, incomplete: str) -> list[CompletionItem]:
    node = ctx.params.get("node")
    config = _safe_config(ctx)
    if not isinstance(node, int) or config is None:
        return []
    try:
        from marmctl.od.dictionary import load_eds

        eds = load_eds(config.node(node).eds_path)
    except Exception:
        return []
    low = incomplete.lower()
    items: list[CompletionItem] = []
    if low.startswith("0x"):
        for e in eds:
            if e.address.lower().startswith(low):
                items.append(CompletionItem(e.address, help=e.name))
        return items
    for e in eds:
        if e.name.lower().startswith(low):
            items.append(CompletionItem(e.name, help=f"{e.address} {e.data_type.name} "
                                                     f"{e.access}"))
    return items


def complete_object_names(ctx: click.Context, param: click.Parameter,
                          incomplete: str) -> list[CompletionItem]:
    """``shell_complete`` for SDO object arguments: the EDS names of ``ctx.params['node']``."""
    return _object_items(ctx, incomplete)


def complete_sdo_pairs(ctx: click.Context, param: click.Parameter,
                       incomplete: str) -> list[CompletionItem]:
    """``shell_complete`` for ``OBJ VALUE [OBJ VALUE ...]``: object names at even positions."""
    given: Sequence[str] = ctx.params.get(param.name or "", None) or ()
    if len(given) % 2:
        return []
    return _object_items(ctx, incomplete)
