"""The node-id grammar of every front-end, without click (the click types and the
shell completion are :mod:`marmctl.cli.ids`).

``IDS`` names a set of nodes: comma-separated items, each

* a node id (``11``, ``0x10``) or an inclusive range (``11-16``);
* an arm, ``arm1`` .. ``armN``: the topology's arms are the tens-digit groups of node ids
  that hold joint drives (``arm1`` = nodes 11-17: six drives and the wrist FT6);
* ``base``: every node outside the arms (the IMU and the power board, 40 and 41);
* ``all``: every node;
* a node name from the configuration (``arm1_joint6``, ``power_board``);

each reduced to the nodes of the class wanted (a motor command wants drives); items mix
freely (``arm1,21-23,36``). :func:`parse_ids` checks them against the robot
configuration: an id that does not exist, a group without a node of the wanted class,
or a node of another class is a :class:`ValueError` naming the ids and what exists.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    from marmctl.config import RobotConfig

__all__ = [
    "BASE",
    "Kind",
    "arms_of",
    "base_of",
    "format_ids",
    "groups_of",
    "node_ids_of",
    "parse_ids",
    "several_nodes",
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


def node_ids_of(config: RobotConfig, kind: Kind) -> list[int]:
    """The configured nodes of a class: the drives, or every node."""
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


def groups_of(config: RobotConfig, kind: Kind) -> list[tuple[str, list[int]]]:
    """The group words (``arm1`` .. ``base``) that hold nodes of the wanted class, with
    those nodes."""
    wanted = set(node_ids_of(config, kind))
    groups = [(f"arm{a}", members) for a, members in arms_of(config).items()]
    groups.append((BASE, base_of(config)))
    out = [(word, [i for i in members if i in wanted]) for word, members in groups]
    return [(word, members) for word, members in out if members]


def _groups_hint(config: RobotConfig, kind: Kind) -> str:
    """``arm1, arm2, arm3, base, all``: the group words that hold nodes of the class."""
    return ", ".join([*(word for word, _ in groups_of(config, kind)), "all"])


def _group_members(config: RobotConfig, item: str, kind: Kind) -> list[int] | None:
    """The nodes of the wanted class in the group ``item`` (``armN``/``base``), ``None``
    when ``item`` is no group word.

    :raises ValueError: no such arm, or the group has no node of the wanted class.
    """
    wanted = set(node_ids_of(config, kind))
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
    wanted = node_ids_of(config, kind)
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


def several_nodes(config: RobotConfig, text: str) -> list[int] | None:
    """The nodes of a group word (``armN``, ``base``, ``all``, a list or a range) given
    where one node is wanted; ``None`` when ``text`` is not one."""
    try:
        ids = parse_ids(text, config, "node")
    except ValueError:
        return None
    return list(ids) if len(ids) > 1 else None
