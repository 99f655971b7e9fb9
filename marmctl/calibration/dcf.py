"""Writing a node's CiA 306 DCF atomically (the format lives in :mod:`marmctl.od.dcf`).

:func:`write_dcf` renders the file with :func:`marmctl.od.dcf.render_dcf` and writes it
write-then-rename (:mod:`marmctl.calibration._fsio`): after a crash the target is the old
file or the complete new one. The reading side is re-exported here for the calibration
commands.
"""

from __future__ import annotations

import datetime as dt
import hashlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from marmctl.calibration._fsio import write_atomic
from marmctl.errors import DcfError
from marmctl.od.dcf import DcfWriteResult, Key, read_dcf, real32_text, render_dcf
from marmctl.od.dictionary import EdsDictionary

# read_dcf, real32_text and render_dcf: re-exported for the CLI's calibration commands
__all__ = ["DcfError", "DcfWriteResult", "read_dcf", "real32_text", "render_dcf", "write_dcf"]


def write_dcf(
    path: str | Path,
    dictionary: EdsDictionary,
    node_id: int,
    values: Mapping[Key, Any],
    *,
    node_name: str = "",
    baudrate_kbit: int | None = None,
    network_name: str = "",
    unread: Mapping[Key, str] | None = None,
    created_by: str = "marmctl",
    now: dt.datetime | None = None,
) -> DcfWriteResult:
    """Write the DCF of one node: the EDS of ``dictionary`` plus ``ParameterValue`` from
    ``values`` and ``[DeviceComissioning]``; atomically (write-then-rename).

    :param path: the ``.dcf`` file to (over)write.
    :param dictionary: the node's EDS (its file is copied section by section).
    :param node_id: ``NodeID`` (1..127).
    :param values: ``{(index, sub): value}`` read from the node; keys the EDS does not
        have are ignored.
    :param node_name: ``NodeName`` (the configuration's name, ``arm1_joint1``).
    :param baudrate_kbit: ``Baudrate``; default the highest ``BaudRate_N=1`` of the EDS.
    :param network_name: ``NetworkName`` (the robot's name).
    :param unread: ``{(index, sub): why}`` of entries that could not be read (listed in
        the header comment).
    :param created_by: ``ModifiedBy`` of ``[FileInfo]``.
    :param now: the modification time (default: now, local time).
    :raises DcfError: ``node_id`` outside 1..127, or a value does not fit its data type.
    :raises OSError: the file cannot be written (an old file is kept whole).
    """
    target = Path(path)
    text, written, omitted = render_dcf(
        dictionary, node_id, values, file_name=target.name, node_name=node_name,
        baudrate_kbit=baudrate_kbit, network_name=network_name, unread=unread,
        created_by=created_by, now=now)
    data = text.encode("utf-8")
    write_atomic(target, data)
    return DcfWriteResult(target, hashlib.sha256(data).hexdigest(), written, omitted)
