"""Stored parameters of the emulated nodes (CiA 301 0x1010 store / 0x1011 restore).

Each node's stored parameters live in ``<state_dir>/node_<id>.json``. A store writes a
temporary file in the same directory, fsyncs it, renames it over the old file and fsyncs
the directory: a kill -9 at any point leaves either the old or the new file, never a torn
one. Restore defaults deletes the file (and fsyncs the directory); the defaults come back
when the node next loads its parameters, i.e. at its next NMT reset node (CiA behaviour).

Without a state directory the parameters are kept in memory: they survive an NMT reset
node but not a restart of the emulator.

File format (version 1)::

    {"format": "marm-node-parameters", "version": 1, "node_id": 11,
     "parameters": [{"index": "0x2011", "subindex": 2,
                     "name": "calibration.torque_sensor_gain", "value": 1.25}, ...]}

``value`` is a JSON number, boolean or string; OCTET_STRING/DOMAIN values are
``{"hex": "0a1b"}``.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from .od_store import Key, Value

FORMAT = "marm-node-parameters"
VERSION = 1


class StorageError(OSError):
    """A parameter file cannot be written or is unreadable."""


def _encode_value(value: Value) -> Any:
    if isinstance(value, (bytes, bytearray)):
        return {"hex": bytes(value).hex()}
    return value


def _decode_value(value: Any) -> Value:
    if isinstance(value, dict) and "hex" in value:
        return bytes.fromhex(str(value["hex"]))
    if isinstance(value, (bool, int, float, str)):
        return value
    raise StorageError(f"unsupported stored value {value!r}")


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class ParameterStorage:
    """Where the nodes of an emulator keep their stored parameters.

    :param state_dir: directory of the ``node_<id>.json`` files (created if missing);
        ``None`` keeps them in memory.
    """

    def __init__(self, state_dir: Path | None) -> None:
        self.state_dir = Path(state_dir) if state_dir is not None else None
        self._memory: dict[int, dict[Key, Value]] = {}
        self._lock = threading.Lock()
        if self.state_dir is not None:
            self.state_dir.mkdir(parents=True, exist_ok=True)
            # temporary files of a store interrupted by a crash: never renamed, useless
            for stale in self.state_dir.glob(".node_*.json.*.tmp"):
                with contextlib.suppress(OSError):
                    stale.unlink()

    def path(self, node_id: int) -> Path | None:
        """The file of ``node_id`` (``None`` in memory mode)."""
        if self.state_dir is None:
            return None
        return self.state_dir / f"node_{node_id}.json"

    def save(
        self,
        node_id: int,
        parameters: Mapping[Key, Value],
        names: Mapping[Key, str] | None = None,
    ) -> None:
        """Persist ``parameters`` of ``node_id`` atomically.

        :raises StorageError: if the file cannot be written (the old one is kept).
        """
        with self._lock:
            path = self.path(node_id)
            if path is None:
                self._memory[node_id] = dict(parameters)
                return
            document = {
                "format": FORMAT,
                "version": VERSION,
                "node_id": node_id,
                "parameters": [
                    {
                        "index": f"0x{index:04X}",
                        "subindex": subindex,
                        "name": (names or {}).get((index, subindex), ""),
                        "value": _encode_value(value),
                    }
                    for (index, subindex), value in sorted(parameters.items())
                ],
            }
            data = json.dumps(document, indent=1).encode()
            directory = path.parent
            try:
                fd, tmp_name = tempfile.mkstemp(
                    prefix=f".{path.name}.", suffix=".tmp", dir=directory
                )
                try:
                    with os.fdopen(fd, "wb") as handle:
                        handle.write(data)
                        handle.flush()
                        os.fsync(handle.fileno())
                    os.replace(tmp_name, path)
                except BaseException:
                    with contextlib.suppress(OSError):
                        os.unlink(tmp_name)
                    raise
                _fsync_dir(directory)
            except OSError as exc:
                raise StorageError(f"cannot store parameters of node {node_id}: {exc}") from exc

    def load(self, node_id: int) -> dict[Key, Value] | None:
        """The stored parameters of ``node_id``, or ``None`` if nothing is stored.

        :raises StorageError: if the file exists but is not a valid parameter file.
        """
        with self._lock:
            path = self.path(node_id)
            if path is None:
                stored = self._memory.get(node_id)
                return dict(stored) if stored is not None else None
            try:
                text = path.read_text()
            except FileNotFoundError:
                return None
            except OSError as exc:
                raise StorageError(f"cannot read {path}: {exc}") from exc
        try:
            document = json.loads(text)
            if document.get("format") != FORMAT or int(document.get("version", 0)) != VERSION:
                raise StorageError(f"{path}: not a version {VERSION} {FORMAT} file")
            return {
                (int(item["index"], 16), int(item["subindex"])): _decode_value(item["value"])
                for item in document["parameters"]
            }
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise StorageError(f"{path}: malformed parameter file: {exc}") from exc

    def clear(self, node_id: int) -> None:
        """Forget the stored parameters of ``node_id`` (restore defaults).

        :raises StorageError: if the file exists and cannot be removed.
        """
        with self._lock:
            path = self.path(node_id)
            if path is None:
                self._memory.pop(node_id, None)
                return
            try:
                path.unlink()
            except FileNotFoundError:
                return
            except OSError as exc:
                raise StorageError(f"cannot remove {path}: {exc}") from exc
            _fsync_dir(path.parent)
