"""The calibration journal: an append-only JSON-lines file that survives a crash anywhere.

Theory of operation
-------------------
A load writes one journal (``<dir>/<UTC time>-node<N>.jsonl``). Every record is one JSON
object on one line, written with a single ``write`` on an ``O_APPEND`` descriptor and
**fsynced before the function returns**; the file's creation is made durable by fsyncing
its directory. The records, in order:

``header``
    ``format``, ``version``, the DCF files (path, SHA-256, node), the nodes, ``store``,
    ``started`` (UTC), the host and user. Written (and fsynced) before any SDO write.
``intent``
    ``seq``, ``node``, ``index``, ``sub``, ``name``, ``data_type``, ``old``, ``new``,
    ``time``. Written and fsynced **before** the write is sent, so every value that may
    have changed on a device has an intent line on disk.
``result``
    ``seq``, ``status`` (``verified``, ``mismatch`` or ``failed``), ``read_back``,
    ``error``, ``time``: after the write (and its read-back).
``store`` / ``store_result``
    before and after ``0x1010:1 = save`` on a node.
``end``
    ``status`` (``completed``, ``failed``, ``interrupted``, ``dry-run``), counts, ``time``.
``rollback_begin`` / ``restore`` / ``rollback_end``
    appended by :func:`marmctl.calibration.session.rollback` (an audit trail; they never
    change what a rollback restores).

Values are JSON numbers, booleans and strings; bytes are ``{"$bytes": "0a1b"}`` and a
non-finite float ``{"$float": "nan"}`` (the file stays strict JSON).

Crash guarantees: a crash can only tear the **last** line (appends are sequential, each
line is complete on disk before the next one starts). :func:`read_journal` ignores a torn
last line; since an intent is on disk before its write starts, the intents read from any
prefix of the file include every write that was attempted, so a rollback from the file
as the crash left it restores every changed value. A line damaged anywhere else is not
something this writer produces: :func:`read_journal` refuses the file (JournalError)
rather than guess. Before appending (a rollback), a torn last line is cut off.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import getpass
import json
import math
import os
import re
import socket
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

from marmctl.calibration._fsio import fsync_directory
from marmctl.calibration.errors import JournalError

__all__ = [
    "FORMAT",
    "VERSION",
    "Intent",
    "Journal",
    "JournalWriter",
    "Outcome",
    "decode_value",
    "encode_value",
    "journal_name",
    "read_journal",
    "utc_now",
]

FORMAT = "marmctl-calibration-journal"
VERSION = 1


def utc_now() -> str:
    """The current UTC time, ISO 8601 with microseconds."""
    return dt.datetime.now(dt.UTC).isoformat(timespec="microseconds")


def encode_value(value: Any) -> Any:
    """A value as strict JSON: bytes ``{"$bytes": hex}``, NaN/inf ``{"$float": "nan"}``."""
    if isinstance(value, (bytes, bytearray, memoryview)):
        return {"$bytes": bytes(value).hex()}
    if isinstance(value, float) and not math.isfinite(value):
        return {"$float": repr(value)}
    return value


def decode_value(value: Any) -> Any:
    """The inverse of :func:`encode_value`.

    :raises ValueError: a tagged object is malformed.
    """
    if isinstance(value, dict):
        if set(value) == {"$bytes"}:
            return bytes.fromhex(str(value["$bytes"]))
        if set(value) == {"$float"}:
            return float(str(value["$float"]))
        raise ValueError(f"unknown value object {value!r}")
    return value


def journal_name(nodes: Iterable[int], when: dt.datetime | None = None) -> str:
    """``20250114T103043.467123Z-node11.jsonl`` (several nodes: ``-nodes11-12-17``; more
    than four: ``-nodes11-41+21``)."""
    ids = sorted(set(nodes))
    stamp = (when or dt.datetime.now(dt.UTC)).strftime("%Y%m%dT%H%M%S.%fZ")
    if len(ids) == 1:
        what = f"node{ids[0]}"
    elif len(ids) <= 4:
        what = "nodes" + "-".join(map(str, ids))
    else:
        what = f"nodes{ids[0]}-{ids[-1]}+{len(ids) - 2}"
    return f"{stamp}-{what}.jsonl"


# --- reading --------------------------------------------------------------------------


@dataclass(frozen=True)
class Intent:
    """A write that a load was about to make (its value may have changed)."""

    seq: int
    node: int
    index: int
    sub: int
    name: str
    data_type: str
    old: Any  #: the value before the write (what rollback restores)
    new: Any  #: the value written
    time: str
    file: str = ""  #: the DCF it came from

    @property
    def address(self) -> str:
        """``0x2011:2``."""
        return f"0x{self.index:04X}:{self.sub}"


@dataclass(frozen=True)
class Outcome:
    """What became of an intent."""

    seq: int
    status: str  #: verified, mismatch or failed
    read_back: Any = None
    error: str = ""
    time: str = ""


@dataclass
class Journal:
    """A journal as read back (possibly of a load that never finished)."""

    path: Path
    header: dict[str, Any] | None = None  #: None: the file was cut before its header
    intents: list[Intent] = field(default_factory=list)  #: in file order
    outcomes: dict[int, Outcome] = field(default_factory=dict)  #: by seq
    stores: list[int] = field(default_factory=list)  #: nodes a store was attempted on
    stored: list[int] = field(default_factory=list)  #: nodes whose store succeeded
    end: dict[str, Any] | None = None  #: the load's end record (None: did not finish)
    rollbacks: int = 0  #: rollback_begin records
    records: list[dict[str, Any]] = field(default_factory=list)  #: every record
    torn_tail: bool = False  #: the last line was incomplete and was ignored

    @property
    def nodes(self) -> list[int]:
        """The nodes the load named (header), or those of the intents."""
        if self.header is not None and isinstance(self.header.get("nodes"), list):
            return [int(n) for n in self.header["nodes"]]
        return sorted({i.node for i in self.intents})

    @property
    def finished(self) -> bool:
        """The load wrote its end record."""
        return self.end is not None

    def to_undo(self) -> list[Intent]:
        """Every intent, newest first: what a rollback restores."""
        return list(reversed(self.intents))


def _record_error(path: Path, line_no: int, text: str) -> JournalError:
    return JournalError(f"{path}: line {line_no}: {text}")


_INI_SECTION = re.compile(rb"\[[A-Za-z0-9][A-Za-z0-9_ ]*\]")


def _looks_like_dcf(data: bytes) -> bool:
    """The file opens as an INI file (a DCF or EDS: ``[FileInfo]``, ``; comment``)."""
    for line in data.lstrip(b"\xef\xbb\xbf").splitlines()[:50]:
        text = line.strip()
        if not text:
            continue
        return text.startswith(b";") or _INI_SECTION.fullmatch(text) is not None
    return False


def read_journal(path: str | Path) -> Journal:
    """Read a journal; a torn last line (crash during its write) is ignored.

    :raises JournalError: not a calibration journal (a DCF or EDS given instead, wrong
        format or version), or a line other than the last is not a valid record.
    :raises OSError: the file cannot be read.
    """
    source = Path(path)
    data = source.read_bytes()
    if _looks_like_dcf(data):
        raise JournalError(f"{source}: this is a DCF, not a journal (a journal is the "
                           "*.jsonl file that `marmctl sdo load` names as it starts: "
                           "'journal: ...'); to write this file's values use "
                           f"`marmctl sdo load {source}`")
    journal = Journal(source)
    lines = data.split(b"\n")
    complete = lines[:-1]
    tail = lines[-1]  # b"" when the file ends with a newline
    parsed: list[tuple[int, dict[str, Any]]] = []
    for number, line in enumerate(complete, start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except (UnicodeDecodeError, ValueError):
            raise _record_error(source, number, "not a JSON record (the journal is damaged "
                                "before its last line)") from None
        if not isinstance(record, dict):
            raise _record_error(source, number, "not a JSON object")
        parsed.append((number, record))
    if tail.strip(b"\x00 \t\r"):
        try:
            record = json.loads(tail)
        except (UnicodeDecodeError, ValueError):
            journal.torn_tail = True
        else:
            if isinstance(record, dict):
                parsed.append((len(lines), record))
            else:
                journal.torn_tail = True
    elif tail:
        journal.torn_tail = True

    for number, record in parsed:
        kind = record.get("type")
        try:
            if kind == "header":
                if record.get("format") != FORMAT:
                    raise _record_error(source, number, f"not a {FORMAT} file")
                if record.get("version") != VERSION:
                    raise _record_error(source, number, f"journal version "
                                        f"{record.get('version')!r}; this marmctl reads "
                                        f"version {VERSION}")
                journal.header = record
            elif journal.header is None:
                raise _record_error(source, number, f"a {kind!r} record before the header "
                                    f"(not a {FORMAT} file?)")
            elif kind == "intent":
                journal.intents.append(Intent(
                    seq=int(record["seq"]), node=int(record["node"]),
                    index=int(record["index"]), sub=int(record["sub"]),
                    name=str(record.get("name", "")),
                    data_type=str(record.get("data_type", "")),
                    old=decode_value(record["old"]), new=decode_value(record["new"]),
                    time=str(record.get("time", "")), file=str(record.get("file", ""))))
            elif kind == "result":
                seq = int(record["seq"])
                journal.outcomes[seq] = Outcome(
                    seq, str(record["status"]), decode_value(record.get("read_back")),
                    str(record.get("error", "")), str(record.get("time", "")))
            elif kind == "store":
                journal.stores.append(int(record["node"]))
            elif kind == "store_result":
                if record.get("status") == "stored":
                    journal.stored.append(int(record["node"]))
            elif kind == "end":
                journal.end = record
            elif kind == "rollback_begin":
                journal.rollbacks += 1
        except (KeyError, TypeError, ValueError) as exc:
            raise _record_error(source, number, f"malformed {kind!r} record: {exc}") from None
        journal.records.append(record)
    if not parsed and data.strip(b"\x00 \t\r\n"):
        journal.torn_tail = True
    return journal


# --- writing --------------------------------------------------------------------------


class JournalWriter:
    """Appends records to a journal, each one fsynced before the call returns.

    Use :meth:`create` for a new journal and :meth:`append_to` for an existing one.

    :raises JournalError: (from the constructors) the file cannot be created or opened.
    """

    def __init__(self, path: Path, fd: int) -> None:
        self.path = path
        self._fd: int | None = fd
        self._seq = 0

    @classmethod
    def create(cls, directory: str | Path, header: Mapping[str, Any],
               name: str) -> JournalWriter:
        """Create ``directory/name`` (never overwriting) and write the header record.

        :raises JournalError: the directory or the file cannot be created (it exists
            already, no permission, disk full).
        """
        folder = Path(directory)
        try:
            folder.mkdir(parents=True, exist_ok=True)
            path = folder / name
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
        except OSError as exc:
            raise JournalError(f"cannot create a journal in {folder}: "
                               f"{exc.strerror or exc}") from exc
        writer = cls(path, fd)
        try:
            writer.write({"type": "header", "format": FORMAT, "version": VERSION,
                          "started": utc_now(), "host": socket.gethostname(),
                          "user": _user(), **header})
        except BaseException:
            writer.close()
            raise
        fsync_directory(folder)  # the new file's directory entry is durable too
        return writer

    @classmethod
    def append_to(cls, path: str | Path) -> JournalWriter:
        """Open an existing journal for appending; a torn last line is cut off first.

        :raises JournalError: the file cannot be opened for writing.
        """
        target = Path(path)
        try:
            fd = os.open(target, os.O_RDWR | os.O_APPEND)
        except OSError as exc:
            raise JournalError(f"cannot append to {target}: {exc.strerror or exc}") from exc
        try:
            size = os.fstat(fd).st_size
            if size:
                keep = _last_newline(fd, size)
                if keep != size:
                    os.ftruncate(fd, keep)
                    os.fsync(fd)
        except OSError as exc:
            os.close(fd)
            raise JournalError(f"cannot repair the torn end of {target}: "
                               f"{exc.strerror or exc}") from exc
        return cls(target, fd)

    def write(self, record: Mapping[str, Any]) -> None:
        """Append one record (one line) and fsync it.

        :raises JournalError: the journal is closed, or the write/fsync failed.
        """
        if self._fd is None:
            raise JournalError(f"{self.path}: the journal is closed")
        line = (json.dumps(dict(record), allow_nan=False, separators=(",", ":"),
                           ensure_ascii=True) + "\n").encode("ascii")
        try:
            view = memoryview(line)
            while view:
                written = os.write(self._fd, view)
                view = view[written:]
            os.fsync(self._fd)
        except OSError as exc:
            raise JournalError(f"cannot write the journal {self.path}: "
                               f"{exc.strerror or exc}") from exc

    def intent(self, *, node: int, index: int, sub: int, name: str, data_type: str,
               old: Any, new: Any, file: str = "") -> int:
        """Record a write about to be made; returns its sequence number.

        :raises JournalError: the record could not be written (then do not write!).
        """
        self._seq += 1
        self.write({"type": "intent", "seq": self._seq, "node": node, "index": index,
                    "sub": sub, "name": name, "data_type": data_type,
                    "old": encode_value(old), "new": encode_value(new), "file": file,
                    "time": utc_now()})
        return self._seq

    def result(self, seq: int, status: str, *, read_back: Any = None,
               error: str = "") -> None:
        """Record the outcome of intent ``seq``.

        :raises JournalError: the record could not be written.
        """
        self.write({"type": "result", "seq": seq, "status": status,
                    "read_back": encode_value(read_back), "error": error,
                    "time": utc_now()})

    def store(self, node: int) -> None:
        """Record a store (0x1010:1) about to be made on ``node``.

        :raises JournalError: the record could not be written.
        """
        self.write({"type": "store", "node": node, "time": utc_now()})

    def store_result(self, node: int, status: str, error: str = "") -> None:
        """Record the outcome of a store (``stored`` or ``failed``).

        :raises JournalError: the record could not be written.
        """
        self.write({"type": "store_result", "node": node, "status": status,
                    "error": error, "time": utc_now()})

    def end(self, status: str, **fields: Any) -> None:
        """Record the end of the load (``completed``, ``failed``, ``interrupted``).

        :raises JournalError: the record could not be written.
        """
        self.write({"type": "end", "status": status, **fields, "time": utc_now()})

    def close(self) -> None:
        """Close the file (idempotent)."""
        fd, self._fd = self._fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> JournalWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def _last_newline(fd: int, size: int) -> int:
    """The length of the file up to and including its last newline (0 if none)."""
    block = 4096
    end = size
    while end > 0:
        start = max(0, end - block)
        chunk = os.pread(fd, end - start, start)
        at = chunk.rfind(b"\n")
        if at >= 0:
            return start + at + 1
        end = start
    return 0


def _user() -> str:
    try:
        return getpass.getuser()
    except Exception:  # no user name on this system (containers)
        return ""
