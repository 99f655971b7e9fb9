"""Node-id arguments of the marmctl commands: parsing, validation and shell completion.

The one id grammar of every command (documented once for users: the root ``--help`` and
README.md). ``IDS`` names a set of nodes:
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

import re
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any, Literal

import click
from click.shell_completion import CompletionItem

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

#: The name of the nodes outside the arms (IMU, power board).
BASE = "base"


Kind = Literal["drive", "node"]
_RANGE_RE = re.compile(r"^(\d+)\s*-\s*(\d+)$")
_ARM_RE = re.compile(r"^arm(\d+)$", re.IGNORECASE)


def format_ids(ids: Iterable[int]) -> str:
    """``11-16, 21, 23`` for a set of ids (runs of 3 or more as ranges)."""
    values = sorted(set(ids))
    parts: list[str] = []
    i = 0
    while i < len(values):
        j = i
        while j + 1 < len(values) and values[j + 1] == values[j] + 1:
            j += 1
        if j - i >= 2:
            parts.append(f"{values[i]}-{values[j]}")
        else:
            parts.extend(str(v) for v in values[i:j + 1])
        i = j + 1
    return ", ".join(parts) or "none"


def _candidates(config: RobotConfig, kind: Kind) -> list[int]:
    if kind == "drive":
        return list(config.drive_ids)
    return [n.node_id for n in config.nodes]


def _what(kind: Kind) -> str:
    return "drives" if kind == "drive" else "nodes"


def arms_of(config: RobotConfig) -> dict[int, list[int]]:
    """The topology's arms: ``{arm number: its node ids}`` for every tens-digit group of
    node ids that holds a joint drive (``{1: (11, .., 17), 2: .., 3: ..}``)."""
    with_drives = {config.arm_of(i) for i in config.drive_ids}
    arms: dict[int, list[int]] = {}
    for n in config.nodes:
        arm = config.arm_of(n.node_id)
        if arm in with_drives:
            arms.setdefault(arm, []).append(n.node_id)
    return {a: sorted(ids) for a, ids in sorted(arms.items())}


def base_of(config: RobotConfig) -> list[int]:
    """The ``base`` nodes: every node that is in no arm (IMU, power board)."""
    in_arms = {i for ids in arms_of(config).values() for i in ids}
    return sorted(n.node_id for n in config.nodes if n.node_id not in in_arms)


def _groups(config: RobotConfig, kind: Kind) -> list[tuple[str, list[int]]]:
    """The group words (``arm1`` .. ``base``) that hold nodes of the wanted class, with
    those nodes."""
    wanted = set(_candidates(config, kind))
    groups = [(f"arm{a}", members) for a, members in arms_of(config).items()]
    groups.append((BASE, base_of(config)))
    out = [(word, [i for i in members if i in wanted]) for word, members in groups]
    return [(word, members) for word, members in out if members]


def _groups_hint(config: RobotConfig, kind: Kind) -> str:
    """``arm1, arm2, arm3, base, all``: the group words that hold nodes of the class."""
    return ", ".join([*(word for word, _ in _groups(config, kind)), "all"])


def _group_members(config: RobotConfig, item: str, kind: Kind) -> list[int] | None:
    """The nodes of the wanted class in the group ``item`` (``armN``/``base``), ``None``
    when ``item`` is no group word.

    :raises ValueError: no such arm, or the group has no node of the wanted class.
    """
    wanted = set(_candidates(config, kind))
    arms = arms_of(config)
    low = item.lower()
    arm = _ARM_RE.match(item)
    if arm:
        number = int(arm.group(1))
        if number not in arms:
            base = base_of(config)
            hint = (f"; the nodes outside the arms ({format_ids(base)}) are "
                    f"'{BASE}'" if base else "")
            raise ValueError(f"{item!r} is not an arm; arms are "
                             + ", ".join(f"arm{a}" for a in arms) + hint)
        members = arms[number]
    elif low == BASE:
        members = base_of(config)
    else:
        return None
    chosen = [i for i in members if i in wanted]
    if not chosen:
        classes = sorted({config.node(i).device_class.value for i in members})
        raise ValueError(f"{item!r} ({format_ids(members)}: {'/'.join(classes) or 'none'})"
                         f" has no {_what(kind)}; {_what(kind)} are "
                         f"{format_ids(wanted)} (also {_groups_hint(config, kind)})")
    return chosen


def parse_ids(text: str, config: RobotConfig, kind: Kind = "drive") -> tuple[int, ...]:
    """Parse an ``IDS`` string (see the module docstring) into sorted, unique node ids.

    :param kind: ``"drive"``: only joint drives are accepted (``arm1``/``all`` mean the
        drives); ``"node"``: every configured node.
    :raises ValueError: an item does not parse, or names ids that do not exist or are not
        of the wanted class; the message names them and lists what exists.
    """
    wanted = _candidates(config, kind)
    wanted_set = set(wanted)
    configured = {n.node_id: n for n in config.nodes}
    by_name = {n.name.lower(): n.node_id for n in config.nodes}
    out: set[int] = set()
    unknown: list[int] = []
    wrong_class: list[int] = []
    items = [item.strip() for item in text.split(",")]
    if not any(items):
        raise ValueError(f"no ids given; {_what(kind)} are {format_ids(wanted)} "
                         f"(also {_groups_hint(config, kind)})")
    for item in items:
        if not item:
            continue
        low = item.lower()
        if low == "all":
            out.update(wanted)
            continue
        members = _group_members(config, item, kind)
        if members is not None:
            out.update(members)
            continue
        if low in by_name:
            ids = [by_name[low]]
        else:
            rng = _RANGE_RE.match(item)
            try:
                if rng:
                    first, last = int(rng.group(1)), int(rng.group(2))
                    if first > last:
                        raise ValueError(f"range {item!r} runs backwards (write "
                                         f"{last}-{first})")
                    ids = list(range(first, last + 1))
                else:
                    ids = [int(item, 0)]
            except ValueError as exc:
                if "backwards" in str(exc):
                    raise
                raise ValueError(f"{item!r} is not a node id, a range (11-16), an arm "
                                 f"(arm1), '{BASE}', 'all' or a node name") from None
        for i in ids:
            if i in wanted_set:
                out.add(i)
            elif i in configured:
                wrong_class.append(i)
            else:
                unknown.append(i)
    problems: list[str] = []
    if unknown:
        problems.append(f"unknown node id(s) {format_ids(unknown)}")
    if wrong_class:
        classes = sorted({configured[i].device_class.value for i in wrong_class})
        problems.append(f"node(s) {format_ids(wrong_class)} "
                        f"{'is' if len(wrong_class) == 1 else 'are'} "
                        f"{'/'.join(classes)}, not a drive")
    if problems:
        raise ValueError("; ".join(problems) + f"; {_what(kind)} are {format_ids(wanted)} "
                         f"(also {_groups_hint(config, kind)})")
    return tuple(sorted(out))


def _several(config: RobotConfig, text: str) -> list[int] | None:
    """The nodes of a group word (``armN``, ``base``, ``all``, a list or a range) given
    where one node is wanted; ``None`` when ``text`` is not one."""
    try:
        ids = parse_ids(text, config, "node")
    except ValueError:
        return None
    return list(ids) if len(ids) > 1 else None


def _config_for(ctx: click.Context | None) -> RobotConfig:
    """The robot configuration of a command's context (``--config`` of the root)."""
    from marmctl.cli.context import CliContext
    from marmctl.cli.session import robot_config_at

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
        ids = _candidates(config, self.kind)
        names = {n.node_id: n.name for n in config.nodes}
        words: list[tuple[str, str]] = []
        if not sep:
            words.append(("all", f"every {self.kind}"))
        words.extend((word, format_ids(members)) for word, members in _groups(config,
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
        group = _several(config, text)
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
