"""The robot configuration and the EDS dictionaries a command works with (the global
``--config``, ``MARM_CONFIG`` or the packaged one), each file read once per process."""

from __future__ import annotations

import os
import threading
from pathlib import Path
from typing import TYPE_CHECKING

import click

from marmctl.cli.context import CliContext
from marmctl.control.ids import format_ids
from marmctl.errors import MarmError

if TYPE_CHECKING:
    from marmctl.config import RobotConfig
    from marmctl.od.dictionary import EdsDictionary

__all__ = ["dictionary_for", "load_dictionaries", "robot_config", "robot_config_at"]

_configs: dict[str, RobotConfig] = {}
_config_lock = threading.Lock()


def robot_config_at(path: Path | str | None) -> RobotConfig:
    """The robot configuration at ``path`` (None: ``MARM_CONFIG`` or the packaged one),
    loaded once per process.

    :raises ConfigError: the file is missing or invalid.
    """
    # lazy: the YAML reader is not needed for `marmctl --help`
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
        raise click.BadParameter(
            f"unknown node {node_id}; nodes are "
            f"{format_ids(n.node_id for n in config.nodes)}") from None
    return _load(node.eds_path)


def _load(path: Path) -> EdsDictionary:
    from marmctl.od.dictionary import load_eds  # lazy: canopen's EDS reader

    try:
        return load_eds(path)
    except (OSError, ValueError) as exc:
        raise MarmError(f"cannot read the EDS {path}: {exc}") from exc
