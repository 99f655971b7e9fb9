"""Read a telemetry recording (MCAP or CSV) back into numpy arrays.

An MCAP file is read linearly with the mcap library's :class:`~mcap.stream_reader.StreamReader`
(the same path as its non-seeking reader), so a file without its summary section — the
recorder was killed, the disk filled up — is read up to its last complete chunk;
:attr:`Recording.complete` tells whether the footer was reached. A CSV file is read up to
its last complete row.

Record streams (motor status, FT6, IMU, power) become one record array of the protocol's
dtype holding every row of every sample, plus per-sample arrays (log time, cycle, seq,
server time) and ``offsets`` (sample ``i`` is ``records[offsets[i]:offsets[i + 1]]``).
Server status and safety events become lists of the protocol dataclasses with the same
per-sample arrays.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from marmctl.recording import RecordingError
from marmctl.recording.writer import CSV_COMMON, PHASE_TOPIC, STREAMS, StreamSpec, stream_spec

__all__ = ["EventStream", "RecordStream", "Recording", "load_recording"]

I64 = npt.NDArray[np.int64]
F64 = npt.NDArray[np.float64]


@dataclass
class RecordStream:
    """One record stream (``motor_status``, ``ft6``, ``imu``, ``power``)."""

    spec: StreamSpec
    log_time_ns: I64  #: per sample: the receive time, ns since the epoch
    cycle: I64  #: per sample: the server's cycle counter
    seq: I64  #: per sample: the envelope sequence number
    server_time_s: F64  #: per sample: the envelope timestamp (NaN if not recorded)
    records: npt.NDArray[np.void]  #: every row of every sample, of ``spec.dtype``
    offsets: I64  #: sample i is ``records[offsets[i]:offsets[i + 1]]``

    def __len__(self) -> int:
        return len(self.log_time_ns)

    def sample(self, i: int) -> npt.NDArray[np.void]:
        """The records of sample ``i``."""
        return self.records[self.offsets[i]:self.offsets[i + 1]]

    def body(self, i: int) -> Any:
        """Sample ``i`` as its protocol body (``MotorStatus(cycle, records)`` ...)."""
        return self.spec.body_type(int(self.cycle[i]), self.sample(i))

    def device_ids(self) -> list[int]:
        """The device ids (``motor_id`` / ``node_id``) present, sorted."""
        assert self.spec.id_field is not None
        return sorted(int(x) for x in np.unique(self.records[self.spec.id_field]))

    def series(self, name: str, device_id: int) -> tuple[I64, npt.NDArray[Any]]:
        """``(log_time_ns, values)`` of one field of one device, over the samples that
        carry that device.

        :raises KeyError: ``name`` is not a field of the stream's dtype.
        """
        assert self.spec.id_field is not None and self.spec.dtype is not None
        if name not in (self.spec.dtype.names or ()):
            raise KeyError(f"{self.spec.name} has no field {name!r}")
        rows = np.flatnonzero(self.records[self.spec.id_field] == device_id)
        sample_of_row = np.searchsorted(self.offsets, rows, side="right") - 1
        return self.log_time_ns[sample_of_row], self.records[name][rows]

    def between(self, start_ns: int, end_ns: int) -> RecordStream:
        """The samples logged in ``start_ns..end_ns`` (inclusive)."""
        a = int(np.searchsorted(self.log_time_ns, start_ns, side="left"))
        b = int(np.searchsorted(self.log_time_ns, end_ns, side="right"))
        lo, hi = int(self.offsets[a]), int(self.offsets[b])
        return RecordStream(self.spec, self.log_time_ns[a:b], self.cycle[a:b],
                            self.seq[a:b], self.server_time_s[a:b], self.records[lo:hi],
                            self.offsets[a:b + 1] - lo)


@dataclass
class EventStream:
    """A stream of dataclass bodies (``server_status``, ``safety_events``)."""

    spec: StreamSpec
    log_time_ns: I64
    seq: I64
    server_time_s: F64
    bodies: list[Any]  #: :class:`ServerStatus` / :class:`SafetyEvent` objects

    def __len__(self) -> int:
        return len(self.bodies)

    def column(self, name: str) -> npt.NDArray[Any]:
        """One field of every body as an array (enums as ints).

        :raises AttributeError: the bodies have no such field.
        """
        return np.array([getattr(b, name) for b in self.bodies])

    def between(self, start_ns: int, end_ns: int) -> EventStream:
        """The messages logged in ``start_ns..end_ns`` (inclusive)."""
        a = int(np.searchsorted(self.log_time_ns, start_ns, side="left"))
        b = int(np.searchsorted(self.log_time_ns, end_ns, side="right"))
        return EventStream(self.spec, self.log_time_ns[a:b], self.seq[a:b],
                           self.server_time_s[a:b], self.bodies[a:b])


@dataclass
class Recording:
    """A telemetry recording read back."""

    path: Path
    fmt: str  #: ``mcap`` or ``csv``
    streams: dict[str, RecordStream | EventStream]  #: every recorded stream by short name
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)  #: MCAP metadata
    complete: bool = True  #: False: the file ends early (crash); read up to the damage
    problem: str | None = None  #: why reading stopped early
    skipped: int = 0  #: messages that could not be decoded (or of unknown topics)
    #: procedure phases (``/marm/procedure``): dicts of ProcedurePhase + ``log_time_ns``
    phases: list[dict[str, Any]] = field(default_factory=list)

    def steps(self) -> list[dict[str, Any]]:
        """Each procedure step of the recording with its time range: ``{step, name,
        kind, status, line, start_ns, end_ns}`` (``end_ns`` None: it never ended)."""
        out: dict[int, dict[str, Any]] = {}
        for ph in self.phases:
            entry = out.setdefault(int(ph["step"]), {
                "step": int(ph["step"]), "name": ph["name"], "kind": ph["kind"],
                "line": ph.get("line", 0), "stop_procedure": ph.get("stop_procedure", False),
                "status": "", "start_ns": None, "end_ns": None})
            if ph["phase"] == "start":
                entry["start_ns"] = int(ph["log_time_ns"])
            else:
                entry["end_ns"] = int(ph["log_time_ns"])
                entry["status"] = ph.get("status", "")
        return [out[k] for k in sorted(out)]

    def step(self, name: str) -> Recording:
        """The part of the recording during the step named (or numbered) ``name``.

        :raises RecordingError: no such step (the message lists the steps).
        """
        start, end = self.step_range(name)
        return dataclasses.replace(
            self, streams={k: v.between(start, end) for k, v in self.streams.items()},
            phases=[p for p in self.phases if start <= int(p["log_time_ns"]) <= end])

    def step_range(self, name: str) -> tuple[int, int]:
        """``(start_ns, end_ns)`` of the step named (or numbered) ``name``.

        :raises RecordingError: no such step in the recording (the message lists them).
        """
        steps = self.steps()
        for s in steps:
            if name in (s["name"], str(s["step"])) and s["start_ns"] is not None:
                end = s["end_ns"]
                if end is None:
                    last = [int(x.log_time_ns[-1]) for x in self.streams.values() if len(x)]
                    end = max(last, default=s["start_ns"])
                return int(s["start_ns"]), int(end)
        known = ", ".join(f"{s['step']} {s['name']!r}" for s in steps) or "none (not a " \
            "procedure recording)"
        raise RecordingError(f"{self.path}: no step {name!r} (steps: {known})")

    def _records(self, name: str) -> RecordStream:
        s = self.streams[name]
        assert isinstance(s, RecordStream)
        return s

    def _events(self, name: str) -> EventStream:
        s = self.streams[name]
        assert isinstance(s, EventStream)
        return s

    @property
    def motor_status(self) -> RecordStream:
        """The MOTOR_STATUS samples."""
        return self._records("motor_status")

    @property
    def ft6(self) -> RecordStream:
        """The FT6_STATUS samples."""
        return self._records("ft6")

    @property
    def imu(self) -> RecordStream:
        """The IMU_STATUS samples."""
        return self._records("imu")

    @property
    def power(self) -> RecordStream:
        """The POWER_STATUS samples."""
        return self._records("power")

    @property
    def server_status(self) -> EventStream:
        """The SERVER_STATUS messages."""
        return self._events("server_status")

    @property
    def safety_events(self) -> EventStream:
        """The SAFETY_EVENT messages."""
        return self._events("safety_events")

    @property
    def stats(self) -> dict[str, Any] | None:
        """The recorder's statistics (written/dropped per stream), if it closed cleanly."""
        meta = self.metadata.get("marmctl.stats")
        if meta is None:
            return None
        return {k: json.loads(v) for k, v in meta.items()}

    @property
    def start_ns(self) -> int | None:
        """The earliest log time of any stream (None: empty)."""
        firsts = [int(s.log_time_ns[0]) for s in self.streams.values() if len(s)]
        return min(firsts) if firsts else None

    def describe(self) -> dict[str, Any]:
        """Sample counts, time span and mean rate per stream (JSON-ready)."""
        out: dict[str, Any] = {"path": str(self.path), "format": self.fmt,
                               "complete": self.complete, "streams": {}}
        for name, s in self.streams.items():
            n = len(s)
            span = (float(s.log_time_ns[-1] - s.log_time_ns[0]) * 1e-9) if n > 1 else 0.0
            out["streams"][name] = {"samples": n, "span_s": span,
                                    "rate_hz": (n - 1) / span if span > 0 else None}
        if self.problem:
            out["problem"] = self.problem
        return out


# --- builders ---------------------------------------------------------------------------


class _RecordAcc:
    """Accumulates one record stream, column-wise."""

    def __init__(self, spec: StreamSpec) -> None:
        self.spec = spec
        self.log_time: list[int] = []
        self.cycle: list[int] = []
        self.seq: list[int] = []
        self.server_time: list[float] = []
        self.counts: list[int] = []
        self.cols: dict[str, list[Any]] = {c.name: [] for c in spec.columns}

    def add(self, log_time_ns: int, cycle: int, seq: int, server_time_s: float | None,
            values: dict[str, list[Any]], n: int) -> None:
        for name, col in self.cols.items():
            v = values[name]
            if len(v) != n:
                raise ValueError(f"{name}: {len(v)} values for {n} devices")
            col.extend(v)
        self.log_time.append(log_time_ns)
        self.cycle.append(cycle)
        self.seq.append(seq)
        self.server_time.append(math.nan if server_time_s is None else server_time_s)
        self.counts.append(n)

    def build(self) -> RecordStream:
        """The stream as arrays (numbers, JSON ``null`` = NaN, or CSV text).

        :raises RecordingError: a value that is not a number.
        """
        spec = self.spec
        assert spec.dtype is not None
        total = sum(self.counts)
        rec = np.zeros(total, dtype=spec.dtype)
        for c in spec.columns:
            raw = self.cols[c.name]
            try:
                vals: npt.NDArray[Any] = np.array(raw, dtype=np.float64 if c.is_float
                                                  else np.int64)  # None -> NaN
            except (ValueError, TypeError) as exc:
                raise RecordingError(f"{spec.name}.{c.name}: not a number: {exc}") from exc
            if c.index is None:
                rec[c.field] = vals
            else:
                rec[c.field][:, c.index] = vals
        offsets = np.zeros(len(self.counts) + 1, dtype=np.int64)
        np.cumsum(self.counts, out=offsets[1:])
        return RecordStream(spec, np.array(self.log_time, dtype=np.int64),
                            np.array(self.cycle, dtype=np.int64),
                            np.array(self.seq, dtype=np.int64),
                            np.array(self.server_time, dtype=np.float64), rec, offsets)


class _EventAcc:
    def __init__(self, spec: StreamSpec) -> None:
        self.spec = spec
        self.log_time: list[int] = []
        self.seq: list[int] = []
        self.server_time: list[float] = []
        self.bodies: list[Any] = []

    def add(self, log_time_ns: int, seq: int, server_time_s: float | None,
            values: dict[str, Any]) -> None:
        kwargs: dict[str, Any] = {}
        for sf in self.spec.scalars:
            v = values[sf.name]
            if sf.kind == "enum":
                assert sf.enum is not None
                v = sf.enum(int(v))
            elif sf.kind == "int":
                v = int(v)
            elif sf.kind == "float":
                v = math.nan if v is None or v == "" else float(v)
            elif sf.kind == "bool":
                v = v in (True, "True", "true", "1")
            elif sf.kind == "map":
                v = json.loads(v) if isinstance(v, str) else dict(v)
                v = {str(k): (math.nan if x is None else float(x)) for k, x in v.items()}
            elif sf.kind == "ids":
                v = tuple(int(x) for x in (v.split() if isinstance(v, str) else v))
            else:
                v = str(v)
            kwargs[sf.name] = v
        self.bodies.append(self.spec.body_type(**kwargs))
        self.log_time.append(log_time_ns)
        self.seq.append(seq)
        self.server_time.append(math.nan if server_time_s is None else server_time_s)

    def build(self) -> EventStream:
        return EventStream(self.spec, np.array(self.log_time, dtype=np.int64),
                           np.array(self.seq, dtype=np.int64),
                           np.array(self.server_time, dtype=np.float64), self.bodies)


def _accumulators() -> dict[str, _RecordAcc | _EventAcc]:
    return {s.name: (_RecordAcc(s) if s.is_records else _EventAcc(s)) for s in STREAMS}


# --- MCAP -------------------------------------------------------------------------------


_PHASES = "\0procedure"  # the channel of the phases (never a stream name)


def _load_mcap(path: Path) -> Recording:
    from mcap.exceptions import InvalidMagic
    from mcap.records import Channel, Footer, Message, Metadata
    from mcap.stream_reader import StreamReader

    accs = _accumulators()
    channels: dict[int, str | None] = {}
    metadata: dict[str, dict[str, str]] = {}
    phases: list[dict[str, Any]] = []
    complete = False
    problem = None
    skipped = 0
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False, validate_crcs=True).records:
                if isinstance(record, Message):
                    name = channels.get(record.channel_id)
                    if name == _PHASES:
                        try:
                            phases.append({**json.loads(record.data),
                                           "log_time_ns": record.log_time})
                        except ValueError:
                            skipped += 1
                        continue
                    if name is None:
                        skipped += 1
                        continue
                    try:
                        _add_json(accs[name], record.log_time, record.data)
                    except (ValueError, KeyError, TypeError):
                        skipped += 1
                elif isinstance(record, Channel):
                    if record.topic == PHASE_TOPIC:
                        channels[record.id] = _PHASES
                        continue
                    try:
                        channels[record.id] = stream_spec(record.topic).name
                    except ValueError:
                        channels[record.id] = None
                elif isinstance(record, Metadata):
                    metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    complete = True
        except InvalidMagic as exc:
            raise RecordingError(f"{path}: not an MCAP file ({exc})") from exc
        except Exception as exc:  # a truncated or damaged tail: keep what was read
            problem = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    if problem is None and not complete:
        problem = "no footer (the recorder did not close the file)"
    return Recording(path, "mcap", {n: a.build() for n, a in accs.items()}, metadata,
                     complete and problem is None, problem, skipped, phases)


def _add_json(acc: _RecordAcc | _EventAcc, log_time_ns: int, data: bytes) -> None:
    doc = json.loads(data)
    if isinstance(acc, _RecordAcc):
        id_col = acc.spec.columns[0].name
        acc.add(log_time_ns, int(doc["cycle"]), int(doc.get("seq", 0)),
                doc.get("server_time_s"), doc, len(doc[id_col]))
    else:
        acc.add(log_time_ns, int(doc.get("seq", 0)), doc.get("server_time_s"), doc)


# --- CSV --------------------------------------------------------------------------------


def _load_csv(path: Path) -> Recording:
    accs = _accumulators()
    complete = True
    problem = None
    skipped = 0
    with open(path, newline="", encoding="utf-8") as f:
        text = f.read()
    if text and not text.endswith("\n"):  # a partial last line (crash): drop it
        text = text[: text.rfind("\n") + 1]
        complete = False
        problem = "the last row is incomplete"
    reader = csv.reader(io.StringIO(text))  # (a quoted field may hold a newline)
    header = next(reader, None)
    if header is None or tuple(header[: len(CSV_COMMON)]) != CSV_COMMON:
        raise RecordingError(f"{path}: not a marmctl CSV recording (the header must start "
                             f"with {','.join(CSV_COMMON)})")
    col = {name: i for i, name in enumerate(header)}
    ncols = len(header)
    pending: tuple[str, str] | None = None  # (stream, msg_index) of the sample being built
    rows: list[list[str]] = []

    def flush_sample() -> None:
        nonlocal skipped
        if not rows:
            return
        acc = accs[rows[0][1]]
        assert isinstance(acc, _RecordAcc)
        first = rows[0]
        devices = [r for r in rows if r[col["device_id"]] != ""]
        values = {c.name: [r[col[c.name if i else "device_id"]] for r in devices]
                  for i, c in enumerate(acc.spec.columns)}
        try:  # the values stay text here: numpy converts whole columns in build()
            acc.add(int(first[0]), int(first[col["cycle"]]), int(first[col["seq"]]),
                    _float_or_none(first[col["server_time_s"]]), values, len(devices))
        except (ValueError, KeyError):
            skipped += 1
        rows.clear()

    for line_no, row in enumerate(reader, start=2):
        if len(row) != ncols:
            problem = f"line {line_no}: {len(row)} fields, the header has {ncols}"
            complete = False
            break
        stream = row[1]
        if stream not in accs:
            skipped += 1
            continue
        acc = accs[stream]
        if isinstance(acc, _RecordAcc):
            key = (stream, row[2])
            if key != pending:
                flush_sample()
                pending = key
            rows.append(row)
            continue
        flush_sample()
        pending = None
        try:
            values = {sf.name: row[col["device_id" if sf.name == "node_id" else sf.name]]
                      for sf in acc.spec.scalars}
            acc.add(int(row[0]), int(row[col["seq"]]), _float_or_none(row[col["server_time_s"]]),
                    values)
        except (ValueError, KeyError, TypeError):
            skipped += 1
    flush_sample()
    return Recording(path, "csv", {n: a.build() for n, a in accs.items()}, {}, complete,
                     problem, skipped)


def _float_or_none(text: str) -> float | None:
    return None if text == "" else float(text)


# --- entry point --------------------------------------------------------------------------


def load_recording(path: Path | str) -> Recording:
    """Read a recording written by :class:`~marmctl.recording.writer.TelemetryRecorder`.

    :param path: a ``.mcap`` or ``.csv`` file.
    :returns: every stream (empty streams included); for a truncated file what could be
        read, with :attr:`Recording.complete` False and :attr:`Recording.problem` set.
    :raises RecordingError: an unknown suffix, or not a recording at all.
    :raises OSError: the file cannot be read.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".mcap":
        return _load_mcap(p)
    if suffix == ".csv":
        return _load_csv(p)
    raise RecordingError(f"{p}: a recording is a .mcap or .csv file, got {suffix!r}")
