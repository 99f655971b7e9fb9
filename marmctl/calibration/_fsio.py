"""Crash-safe file writes shared by the DCF writer and the journal.

* :func:`write_atomic`: write-then-rename. The data goes to a temporary file in the same
  directory, is fsynced, renamed over the target and the directory is fsynced: after a
  crash at any point the target is either the old file or the complete new one.
* :func:`fsync_directory`: make a create/rename in a directory durable.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

__all__ = ["fsync_directory", "write_atomic"]


def fsync_directory(directory: Path) -> None:
    """fsync a directory so that a file created or renamed in it survives a crash
    (silently skipped where directories cannot be opened, e.g. on Windows)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        with contextlib.suppress(OSError):
            os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, data: bytes) -> None:
    """Replace ``path`` by ``data`` atomically (temporary file, fsync, rename, fsync dir).

    :raises OSError: the directory is not writable, the disk is full, ... (the old file,
        if any, is untouched and no temporary file is left behind).
    """
    directory = path.parent
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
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
    fsync_directory(directory)
