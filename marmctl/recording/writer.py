"""Telemetry recording: MCAP (JSON + JSON Schema per channel) or long-format CSV.

(Long because one stream layout drives both formats: its encoders and recorder change with it.)

Theory of operation
-------------------
:meth:`TelemetryRecorder.record` is called in the thread that receives the telemetry (the
client's receive thread, through a handler). It only appends ``(stream, body, log time,
seq, server time)`` to a bounded :class:`collections.deque` — no lock, no I/O, no
encoding — and returns at once. When the queue is full the sample is dropped and counted
per stream: a slow disk costs samples, never time in the caller.

One writer thread drains the queue, encodes each body (JSON for MCAP, text rows for CSV)
and writes it. It works in slices of at most ``_SLICE_S`` and then sleeps briefly, so that
it never holds the GIL for long (a CPU-bound thread that keeps the GIL wrecks a cyclic
loop in the same process). Every ``flush_interval_s`` it closes the current MCAP chunk
(``Writer.flush``) or flushes the CSV file, so that after a crash (``kill -9``, power
loss with ``fsync=True``) the file is readable up to the last flush:
:func:`marmctl.recording.reader.load_recording` reads an MCAP file without its summary
section linearly up to the last complete chunk. :meth:`TelemetryRecorder.close` drains the
queue, writes the statistics (as MCAP metadata ``marmctl.stats``) and the MCAP summary.

The bodies are the protocol's message dataclasses (:mod:`marmctl.protocol.messages`):
their record arrays are read-only and shared by every reader of the client, so the queue
holds references, never copies. The layouts (columns, JSON Schemas) are derived from the
record dtypes and dataclass fields, so a field added to the protocol is recorded without
changing this module. ``docs/recording.md`` describes the file layouts.
"""

from __future__ import annotations

import atexit
import contextlib
import csv
import dataclasses
import io
import json
import math
import os
import threading
import time
import typing
import weakref
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from enum import IntEnum, IntFlag
from pathlib import Path
from typing import IO, Any, Literal, Protocol

import numpy as np
import numpy.typing as npt

from marmctl.protocol.messages import (
    FT6_DTYPE,
    IMU_DTYPE,
    MOTOR_REF_DTYPE,
    MOTOR_STATUS_DTYPE,
    POWER_DTYPE,
    Ft6Status,
    ImuStatus,
    MessageType,
    MotorStatus,
    PowerStatus,
    SafetyEvent,
    ServerStatus,
    SetMotorRefs,
)
from marmctl.protocol.session import SafetyEventReceived, StatusReceived, TelemetryReceived
from marmctl.recording import RecordingError

__all__ = [
    "CSV_COLUMNS",
    "FORMAT_VERSION",
    "PHASE_TOPIC",
    "REFS_STREAM",
    "STREAMS",
    "Column",
    "ProcedurePhase",
    "RecorderStats",
    "RecordingError",
    "ScalarField",
    "StreamSpec",
    "TelemetryRecorder",
    "encode_json",
    "json_schema",
    "stream_spec",
    "wall_clock_ns",
]

#: Bumped when the recorded layout changes incompatibly (MCAP metadata ``marmctl``).
FORMAT_VERSION = "1"

RecordingFormat = Literal["mcap", "csv"]


# --- clock --------------------------------------------------------------------------------

_T0_WALL_NS = time.time_ns()
_T0_MONO_NS = time.monotonic_ns()


def wall_clock_ns() -> int:
    """Nanoseconds since the Unix epoch that never go backwards: the wall clock read once
    at import, advanced by the monotonic clock (NTP steps do not reorder a recording)."""
    return _T0_WALL_NS + (time.monotonic_ns() - _T0_MONO_NS)


# --- stream layouts -----------------------------------------------------------------------

_COMPONENTS = {3: "xyz", 4: "wxyz"}
_RESERVED = frozenset({"reserved", "reserved8", "reserved16"})


@dataclass(frozen=True)
class Column:
    """One recorded column of a record stream: a dtype field or one component of a
    vector field (``angular_rate_rad_s_x``)."""

    name: str  #: JSON key and CSV column
    field: str  #: the dtype field it comes from
    index: int | None  #: the component of a vector field, None for a scalar field
    is_float: bool  #: float32 (else an unsigned integer)


@dataclass(frozen=True)
class ScalarField:
    """One field of a non-record stream (ServerStatus, SafetyEvent)."""

    name: str
    kind: Literal["int", "float", "str", "enum", "map", "bool", "ids"]
    enum: type[IntEnum] | None = None


@dataclass(frozen=True)
class StreamSpec:
    """What is recorded for one telemetry stream."""

    name: str  #: short name: ``motor_status``, the CSV ``stream`` value
    topic: str  #: the MCAP topic: ``/marm/motor_status``
    msg_type: MessageType
    body_type: type  #: the protocol dataclass of the body
    schema_name: str  #: the MCAP schema name: ``marm.MotorStatus``
    dtype: np.dtype[np.void] | None = None  #: the record layout (record streams)
    id_field: str | None = None  #: ``motor_id`` / ``node_id`` (record streams)
    columns: tuple[Column, ...] = ()  #: id column first (record streams)
    scalars: tuple[ScalarField, ...] = ()  #: the body fields (other streams)

    @property
    def is_records(self) -> bool:
        """A stream whose body carries a record array (one row per device)."""
        return self.dtype is not None


def _columns(dtype: np.dtype[np.void], id_field: str) -> tuple[Column, ...]:
    assert dtype.names is not None and dtype.fields is not None
    cols = [Column(id_field, id_field, None, False)]
    for name in dtype.names:
        if name == id_field or name in _RESERVED:
            continue
        sub = dtype.fields[name][0]
        is_float = sub.base.kind == "f"
        if sub.shape:
            (k,) = sub.shape
            letters = _COMPONENTS.get(k)
            if name.endswith("_wxyz") and k == 4:
                letters = "wxyz"
            for i in range(k):
                suffix = letters[i] if letters else str(i)
                cols.append(Column(f"{name}_{suffix}", name, i, is_float))
        else:
            cols.append(Column(name, name, None, is_float))
    return tuple(cols)


def _scalars(cls: type) -> tuple[ScalarField, ...]:
    hints = typing.get_type_hints(cls)
    out = []
    for f_ in fields(cls):
        hint = hints[f_.name]
        origin = typing.get_origin(hint) or hint
        if isinstance(origin, type) and issubclass(origin, (IntEnum, IntFlag)):
            out.append(ScalarField(f_.name, "enum", origin))  # type: ignore[arg-type]
        elif origin is bool:
            out.append(ScalarField(f_.name, "bool"))
        elif origin is int:
            out.append(ScalarField(f_.name, "int"))
        elif origin is float:
            out.append(ScalarField(f_.name, "float"))
        elif origin is str:
            out.append(ScalarField(f_.name, "str"))
        elif origin is dict:
            out.append(ScalarField(f_.name, "map"))
        elif origin is tuple and typing.get_args(hint) == (int, Ellipsis):
            out.append(ScalarField(f_.name, "ids"))  # SafetyEvent.motor_ids
        elif origin is tuple and f_.name == "recent_safety_events":
            # only a GET_SERVER_STATUS reply carries the history (the periodic status the
            # recorder hears leaves it empty); every event is on /marm/safety_events
            continue
        else:  # pragma: no cover - a protocol change this module does not know yet
            raise TypeError(f"{cls.__name__}.{f_.name}: cannot record a {hint!r}")
    return tuple(out)


def _record_spec(name: str, msg_type: MessageType, body_type: type, schema: str,
                 dtype: np.dtype[np.void], id_field: str) -> StreamSpec:
    return StreamSpec(name, f"/marm/{name}", msg_type, body_type, schema, dtype, id_field,
                      _columns(dtype, id_field))


#: The recorded streams, in channel order.
STREAMS: tuple[StreamSpec, ...] = (
    _record_spec("motor_status", MessageType.MOTOR_STATUS, MotorStatus, "marm.MotorStatus",
                 MOTOR_STATUS_DTYPE, "motor_id"),
    _record_spec("ft6", MessageType.FT6_STATUS, Ft6Status, "marm.Ft6Status", FT6_DTYPE,
                 "node_id"),
    _record_spec("imu", MessageType.IMU_STATUS, ImuStatus, "marm.ImuStatus", IMU_DTYPE,
                 "node_id"),
    _record_spec("power", MessageType.POWER_STATUS, PowerStatus, "marm.PowerStatus",
                 POWER_DTYPE, "node_id"),
    StreamSpec("server_status", "/marm/server_status", MessageType.SERVER_STATUS,
               ServerStatus, "marm.ServerStatus", scalars=_scalars(ServerStatus)),
    StreamSpec("safety_events", "/marm/safety_events", MessageType.SAFETY_EVENT,
               SafetyEvent, "marm.SafetyEvent", scalars=_scalars(SafetyEvent)),
)

#: The MCAP topic of procedure phases (not a server stream: the runner writes them).
PHASE_TOPIC = "/marm/procedure"
_PHASE_INDEX = len(STREAMS)  #: its queue index, after the streams'


@dataclass(frozen=True)
class ProcedurePhase:
    """One step of a procedure starting or ending (MCAP topic :data:`PHASE_TOPIC`), so
    that a step can be cut out of the recording by time."""

    step: int  #: the 1-based step index of the report
    name: str  #: the step's name
    kind: str  #: the step type (``move_to``)
    phase: Literal["start", "end"]
    status: str = ""  #: at the end: passed, failed, error, skipped
    line: int = 0  #: the step's line in its YAML file (0: none)
    stop_procedure: bool = False  #: a step of the stop procedure


_PHASE_SCHEMA: dict[str, Any] = {
    "type": "object", "title": "marm.ProcedurePhase",
    "description": "a procedure step starting or ending (log time = when)",
    "properties": {"step": {"type": "integer"}, "name": {"type": "string"},
                   "kind": {"type": "string"},
                   "phase": {"type": "string", "enum": ["start", "end"]},
                   "status": {"type": "string"}, "line": {"type": "integer"},
                   "stop_procedure": {"type": "boolean"}},
    "required": ["step", "name", "kind", "phase"],
}

_INDEX_BY_KEY: dict[object, int] = {}
for _i, _s in enumerate(STREAMS):
    for _key in (_s.name, _s.topic, _s.msg_type, _s.body_type):
        _INDEX_BY_KEY[_key] = _i


def stream_spec(key: str | MessageType | type) -> StreamSpec:
    """The spec of a stream by short name, topic, message type or body class.

    :raises ValueError: no recorded stream has that key.
    """
    try:
        return STREAMS[_INDEX_BY_KEY[key]]
    except (KeyError, TypeError):
        names = ", ".join(s.name for s in STREAMS)
        raise ValueError(f"not a recorded stream: {key!r} (streams: {names})") from None


# --- JSON (MCAP) --------------------------------------------------------------------------

_META_PROPS: dict[str, Any] = {
    "cycle": {"type": "integer", "description": "the server's cyclic-loop counter; the "
              "same in every stream of one cycle"},
    "seq": {"type": "integer", "description": "the server's envelope sequence number"},
    "server_time_s": {"type": "number", "description": "the envelope timestamp: the "
                      "server's monotonic clock (arbitrary origin), s"},
}


def json_schema(spec: StreamSpec) -> dict[str, Any]:
    """The JSON Schema of the messages of one MCAP channel.

    Record streams are one flat object per message with one array per column, index i
    of every array being device i (``motor_id[i]``). The schema sticks to what Foxglove's
    JSON Schema parser accepts: one ``type`` per property, arrays of scalars, enums as
    ``oneOf`` of ``const``. Non-finite floats are written as ``null`` (NaN: not
    available); the schema still says ``number`` (Foxglove takes one type per field).
    """
    props: dict[str, Any] = {}
    if spec.is_records:
        props["cycle"] = _META_PROPS["cycle"]
        for col in spec.columns:
            item = {"type": "number"} if col.is_float else {"type": "integer"}
            what = (f"component {col.index} of {col.field}" if col.index is not None
                    else col.field)
            props[col.name] = {
                "type": "array", "items": item,
                "description": f"{what}, one entry per device (same order as "
                               f"{spec.id_field})" + ("; null = NaN" if col.is_float else ""),
            }
    else:
        for sf in spec.scalars:
            props[sf.name] = _scalar_schema(sf)
    props["seq"] = _META_PROPS["seq"]
    props["server_time_s"] = _META_PROPS["server_time_s"]
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": spec.schema_name,
        "description": f"marmctl recording of {spec.msg_type.name} (format {FORMAT_VERSION}); "
                       "see docs/recording.md and docs/protocol.md",
        "type": "object",
        "properties": props,
        "required": list(props),
    }


def _scalar_schema(sf: ScalarField) -> dict[str, Any]:
    if sf.kind == "enum":
        assert sf.enum is not None
        return {"oneOf": [{"title": m.name, "const": int(m.value)} for m in sf.enum],
                "description": f"{sf.enum.__name__}"}
    if sf.kind == "map":
        return {"type": "object", "properties": {},
                "additionalProperties": {"type": "number"},
                "description": "the figures behind the event, SI units in the keys"}
    if sf.kind == "ids":
        return {"type": "array", "items": {"type": "integer"}}
    return {"type": {"int": "integer", "float": "number", "str": "string",
                     "bool": "boolean"}[sf.kind]}


def _num(value: float) -> str:
    """A float as a JSON number (repr: exact), ``null`` when not finite."""
    return repr(float(value)) if math.isfinite(value) else "null"


_NONFINITE_JSON = ((",nan", ",null"), ("[nan", "[null"), (",-inf", ",null"),
                   ("[-inf", "[null"), (",inf", ",null"), ("[inf", "[null"))


class _RecordFormatter:
    """Formats the record array of one stream as JSON or CSV text with one ``%`` format
    operation per message (a template per device count, cached): a Python loop over the
    values would cost several times more. float32 values are written with 9 significant
    digits (``%.9g``), which round-trips every float32 exactly."""

    def __init__(self, spec: StreamSpec) -> None:
        assert spec.dtype is not None and spec.dtype.names is not None
        names = list(spec.dtype.names)
        self.spec = spec
        self._pos = [(names.index(c.field), c.index) for c in spec.columns]
        self._fmts = ["%.9g" if c.is_float else "%d" for c in spec.columns]
        self._json: dict[int, str] = {}
        self._csv: dict[int, str] = {}
        self.csv_pad = ("", "")

    def columns(self, rec: npt.NDArray[Any]) -> list[Any]:
        """The recorded columns as sequences of Python numbers (id column first)."""
        cols = list(zip(*rec.tolist(), strict=True)) if len(rec) else [()] * len(
            rec.dtype.names or ())
        return [cols[p] if i is None else [v[i] for v in cols[p]] for p, i in self._pos]

    def json(self, body: Any, seq: int, server_time_s: float) -> bytes:
        rec = body.records
        n = len(rec)
        tmpl = self._json.get(n)
        if tmpl is None:
            parts = ['{"cycle":%d']
            for col, fmt in zip(self.spec.columns, self._fmts, strict=True):
                parts.append(f',"{col.name}":[' + ",".join([fmt] * n) + "]")
            parts.append(',"seq":%d,"server_time_s":%s}')
            tmpl = self._json[n] = "".join(parts)
        flat: list[Any] = [int(body.cycle)]
        for c in self.columns(rec):
            flat.extend(c)
        flat.append(int(seq))
        flat.append(_num(server_time_s))
        text = tmpl % tuple(flat)
        if "nan" in text or "inf" in text:  # only a non-finite value prints letters
            for old, new in _NONFINITE_JSON:
                text = text.replace(old, new)
        return text.encode()

    def csv(self, common: str, rec: npt.NDArray[Any]) -> str:
        n = len(rec)
        tmpl = self._csv.get(n)
        if tmpl is None:
            before, after = self.csv_pad
            row = "%s" + self._fmts[0] + before + "," + ",".join(self._fmts[1:]) + after + "\n"
            tmpl = self._csv[n] = row * n
        flat: list[Any] = []
        for values in zip(*self.columns(rec), strict=True):
            flat.append(common)
            flat.extend(values)
        return tmpl % tuple(flat)


#: The motor references a server applied (the flight recorder's channel
#: ``/marm/motor_refs``; a client's recording has none). Its bodies carry ``cycle`` (the
#: server cycle the references arrived in) and ``records`` of ``MOTOR_REF_DTYPE``.
REFS_STREAM = _record_spec("motor_refs", MessageType.SET_MOTOR_REFS, SetMotorRefs,
                           "marm.MotorRefs", MOTOR_REF_DTYPE, "motor_id")

_FORMATTERS = {s.name: _RecordFormatter(s) for s in (*STREAMS, REFS_STREAM) if s.is_records}


def encode_json(spec: StreamSpec, body: Any, seq: int, server_time_s: float) -> bytes:
    """One message of a channel as compact JSON text (see :func:`json_schema`).

    :raises ValueError: a value JSON cannot carry (never for valid protocol bodies).
    :raises TypeError: a body that is not of the stream's class.
    """
    if spec.is_records:
        return _FORMATTERS[spec.name].json(body, seq, server_time_s)
    doc: dict[str, Any] = {}
    for sf in spec.scalars:
        v = getattr(body, sf.name)
        if sf.kind in ("enum", "int"):
            v = int(v)
        elif sf.kind == "float":
            v = float(v) if math.isfinite(v) else None
        elif sf.kind == "map":
            v = {str(k): (float(x) if math.isfinite(x) else None) for k, x in v.items()}
        elif sf.kind == "ids":
            v = [int(i) for i in v]
        doc[sf.name] = v
    doc["seq"] = int(seq)
    doc["server_time_s"] = float(server_time_s) if math.isfinite(server_time_s) else None
    return json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()


# --- CSV ------------------------------------------------------------------------------------

#: The first columns of every CSV row.
CSV_COMMON = ("log_time_ns", "stream", "msg_index", "cycle", "seq", "server_time_s",
              "device_id")


def _csv_layout() -> tuple[tuple[str, ...], dict[str, tuple[int, int]], dict[str, list[int]]]:
    """The union header; for record streams (first index, count) of their block; for the
    other streams the column index of each scalar field."""
    header = list(CSV_COMMON)
    blocks: dict[str, tuple[int, int]] = {}
    for spec in STREAMS:
        if spec.is_records:
            own = [c.name for c in spec.columns[1:]]
            clash = set(own) & set(header)
            if clash:  # pragma: no cover - a protocol change that needs a decision here
                raise TypeError(f"CSV column clash in {spec.name}: {sorted(clash)}")
            blocks[spec.name] = (len(header), len(own))
            header += own
    places: dict[str, list[int]] = {}
    for spec in STREAMS:
        if not spec.is_records:
            idx = []
            for sf in spec.scalars:
                name = {"node_id": "device_id"}.get(sf.name, sf.name)
                if name not in header:  # a shared name (``state``, ``cycle``) shares a column
                    header.append(name)
                idx.append(header.index(name))
            places[spec.name] = idx
    return tuple(header), blocks, places


CSV_COLUMNS, _CSV_BLOCKS, _CSV_PLACES = _csv_layout()


class _CsvEncoder:
    """Rows of the long-format CSV (one row per device per sample)."""

    def __init__(self) -> None:
        n = len(CSV_COLUMNS)
        fields_start = len(CSV_COMMON)
        for name, (first, count) in _CSV_BLOCKS.items():
            _FORMATTERS[name].csv_pad = ("," * (first - fields_start),
                                         "," * (n - (first + count)))
        self._empty_fields = "," * (n - fields_start)
        self._buf = io.StringIO()
        self._csv = csv.writer(self._buf, lineterminator="\n")

    @staticmethod
    def header() -> str:
        return ",".join(CSV_COLUMNS) + "\n"

    def rows(self, spec: StreamSpec, body: Any, log_time_ns: int, msg_index: int, seq: int,
             server_time_s: float) -> str:
        st = repr(float(server_time_s))
        if spec.is_records:
            rec = body.records
            common = f"{log_time_ns},{spec.name},{msg_index},{int(body.cycle)},{seq},{st},"
            if len(rec) == 0:  # a sample without devices: one row, no device
                return common + self._empty_fields + "\n"
            return _FORMATTERS[spec.name].csv(common, rec)
        row = [""] * len(CSV_COLUMNS)
        row[0], row[1], row[2], row[4], row[5] = (str(log_time_ns), spec.name, str(msg_index),
                                                  str(seq), st)
        for sf, place in zip(spec.scalars, _CSV_PLACES[spec.name], strict=True):
            v = getattr(body, sf.name)
            if sf.kind in ("enum", "int"):
                row[place] = str(int(v))
            elif sf.kind == "float":
                row[place] = repr(float(v))
            elif sf.kind == "map":
                row[place] = json.dumps({str(k): float(x) for k, x in v.items()},
                                        separators=(",", ":"))
            elif sf.kind == "ids":
                row[place] = " ".join(str(int(i)) for i in v)
            else:
                row[place] = str(v)
        self._buf.seek(0)
        self._buf.truncate()
        self._csv.writerow(row)
        return self._buf.getvalue()


# --- sinks ----------------------------------------------------------------------------------

Opener = Callable[[Path], IO[bytes]]


def _default_opener(path: Path) -> IO[bytes]:
    return open(path, "wb")


class _Sink(Protocol):
    def write(self, index: int, body: Any, log_time_ns: int, msg_index: int, seq: int,
              server_time_s: float) -> int: ...

    def flush(self) -> None: ...

    def close(self, stats: Mapping[str, Any]) -> None: ...


def _fsync(stream: IO[bytes]) -> None:
    with contextlib.suppress(OSError, ValueError, io.UnsupportedOperation):
        os.fsync(stream.fileno())


class _McapSink:
    def __init__(self, stream: IO[bytes], metadata: Mapping[str, str], chunk_size: int,
                 compression: str, fsync: bool) -> None:
        from mcap.writer import CompressionType, Writer

        self._stream = stream
        self._fsync = fsync
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}[compression]
        self._w = Writer(stream, chunk_size=chunk_size, compression=comp)
        self._w.start(profile="", library=f"marmctl-recording {FORMAT_VERSION}")
        self._channels: list[int] = []
        for spec in STREAMS:
            sid = self._w.register_schema(
                name=spec.schema_name, encoding="jsonschema",
                data=json.dumps(json_schema(spec), indent=1).encode())
            self._channels.append(self._w.register_channel(
                topic=spec.topic, message_encoding="json", schema_id=sid,
                metadata={"marmctl.stream": spec.name}))
        sid = self._w.register_schema(name="marm.ProcedurePhase", encoding="jsonschema",
                                      data=json.dumps(_PHASE_SCHEMA, indent=1).encode())
        self._channels.append(self._w.register_channel(
            topic=PHASE_TOPIC, message_encoding="json", schema_id=sid,
            metadata={"marmctl.stream": "procedure"}))
        self._w.add_metadata("marmctl", dict(metadata))
        self.flush()

    def write(self, index: int, body: Any, log_time_ns: int, msg_index: int, seq: int,
              server_time_s: float) -> int:
        if index == _PHASE_INDEX:
            data = json.dumps(dataclasses.asdict(body)).encode()
        else:
            data = encode_json(STREAMS[index], body, seq, server_time_s)
        self._w.add_message(self._channels[index], log_time=log_time_ns, data=data,
                            publish_time=log_time_ns, sequence=seq & 0xFFFF_FFFF)
        return len(data)

    def flush(self) -> None:
        self._w.flush()
        if self._fsync:
            _fsync(self._stream)

    def close(self, stats: Mapping[str, Any]) -> None:
        try:
            self._w.add_metadata("marmctl.stats", {k: json.dumps(v) for k, v in stats.items()})
            self._w.finish()
            self._stream.flush()
            if self._fsync:
                _fsync(self._stream)
        finally:
            self._stream.close()


class _CsvSink:
    def __init__(self, stream: IO[bytes], fsync: bool) -> None:
        self._stream = stream
        self._fsync = fsync
        self._enc = _CsvEncoder()
        stream.write(self._enc.header().encode())
        self.flush()

    def write(self, index: int, body: Any, log_time_ns: int, msg_index: int, seq: int,
              server_time_s: float) -> int:
        if index == _PHASE_INDEX:  # the long CSV layout has no place for them: MCAP only
            return 0
        data = self._enc.rows(STREAMS[index], body, log_time_ns, msg_index, seq,
                              server_time_s).encode()
        self._stream.write(data)
        return len(data)

    def flush(self) -> None:
        self._stream.flush()
        if self._fsync:
            _fsync(self._stream)

    def close(self, stats: Mapping[str, Any]) -> None:
        try:
            self.flush()
        finally:
            self._stream.close()


# --- the recorder ---------------------------------------------------------------------------


@dataclass(frozen=True)
class RecorderStats:
    """What a recorder did, per stream (short names)."""

    written: Mapping[str, int]  #: samples written (encoded and handed to the file)
    dropped: Mapping[str, int]  #: samples dropped: queue full, or after a writer failure
    errors: Mapping[str, int]  #: samples that could not be encoded (skipped)
    max_queue_depth: int  #: the deepest the queue was
    bytes_written: int  #: encoded bytes (before MCAP compression)
    error: str | None = None  #: why the writer stopped, None if it did not fail

    @property
    def total_written(self) -> int:
        """All samples written."""
        return sum(self.written.values())

    @property
    def total_dropped(self) -> int:
        """All samples dropped."""
        return sum(self.dropped.values())

    def as_dict(self) -> dict[str, Any]:
        """Plain data (JSON-ready)."""
        return {"written": dict(self.written), "dropped": dict(self.dropped),
                "errors": dict(self.errors), "max_queue_depth": self.max_queue_depth,
                "bytes_written": self.bytes_written, "error": self.error}


_SLICE_S = 0.0005  #: the writer holds the GIL at most about this long ...
_YIELD_S = 0.0001  #: ... then sleeps this long when more work is queued
_POLL_S = 0.01  #: how often an idle writer looks at the queue

_OPEN: weakref.WeakSet[TelemetryRecorder] = weakref.WeakSet()


@atexit.register
def _close_open_recorders() -> None:  # pragma: no cover - runs at interpreter exit
    for rec in list(_OPEN):
        with contextlib.suppress(Exception):
            rec.close(timeout_s=5.0)


@dataclass
class _Counters:
    written: list[int]
    dropped: list[int]
    errors: list[int]
    bytes_written: int = 0
    max_depth: int = 0
    next_index: list[int] = field(default_factory=list)


class TelemetryRecorder:
    """Record telemetry streams to an MCAP or CSV file without ever blocking the caller.

    Usage with a client (the handlers run in the client's receive thread)::

        with TelemetryRecorder(Path("run.mcap")) as rec:
            rec.attach(client)           # MOTOR/FT6/IMU/POWER/SERVER_STATUS, SAFETY_EVENT
            ...
        print(rec.stats().as_dict())

    :param path: the file to write (created or truncated).
    :param fmt: ``"mcap"`` or ``"csv"``; None: from the suffix (``.mcap``, ``.csv``).
    :param queue_size: samples the queue holds before new ones are dropped (all streams
        together; the default holds about 2.7 s of the full MARM at 500 Hz).
    :param flush_interval_s: how often the file is made readable up to now (an MCAP
        chunk is closed; the CSV buffer is flushed). At most this much (plus the queue)
        is lost in a crash.
    :param chunk_size: MCAP chunk size (uncompressed bytes) before a chunk is closed.
    :param compression: MCAP chunk compression: ``"zstd"``, ``"lz4"`` or ``"none"``.
    :param metadata: extra ``str -> str`` items stored with the recording (MCAP metadata
        ``marmctl``; CSV: ignored).
    :param fsync: also ``fsync`` at every flush (survives power loss; costs I/O).
    :param opener: opens the file (default ``open(path, "wb")``); for tests and pipes.
    :raises ValueError: an unknown format or suffix, a bad parameter.
    :raises OSError: the file cannot be created.
    """

    def __init__(self, path: Path | str, *, fmt: RecordingFormat | None = None,
                 queue_size: int = 8192, flush_interval_s: float = 0.5,
                 chunk_size: int = 1 << 20, compression: str = "zstd",
                 metadata: Mapping[str, str] | None = None, fsync: bool = False,
                 opener: Opener | None = None) -> None:
        self.path = Path(path)
        if fmt is None:
            suffix = self.path.suffix.lower()
            if suffix not in (".mcap", ".csv"):
                raise ValueError(f"{self.path}: the suffix must be .mcap or .csv "
                                 f"(or give fmt), got {suffix!r}")
            fmt = "mcap" if suffix == ".mcap" else "csv"
        if fmt not in ("mcap", "csv"):
            raise ValueError(f"fmt must be 'mcap' or 'csv', got {fmt!r}")
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        if not flush_interval_s > 0:
            raise ValueError(f"flush_interval_s must be > 0, got {flush_interval_s}")
        if compression not in ("zstd", "lz4", "none"):
            raise ValueError(f"compression must be zstd, lz4 or none, got {compression!r}")
        self.fmt: RecordingFormat = fmt
        self.queue_size = queue_size
        self.flush_interval_s = flush_interval_s
        n = len(STREAMS) + 1  # + the procedure phases
        self._c = _Counters([0] * n, [0] * n, [0] * n, next_index=[0] * n)
        self._queue: deque[tuple[int, Any, int, int, float]] = deque()
        self._drop_lock = threading.Lock()
        self._closing = threading.Event()
        self._closed = False
        self._error: BaseException | None = None
        meta = {"format_version": FORMAT_VERSION, "created_ns": str(wall_clock_ns()),
                **(dict(metadata) if metadata else {})}
        stream = (opener or _default_opener)(self.path)
        try:
            self._sink: _Sink = (_McapSink(stream, meta, chunk_size, compression, fsync)
                                 if fmt == "mcap" else _CsvSink(stream, fsync))
        except BaseException:
            stream.close()
            raise
        self._thread = threading.Thread(target=self._run, name="marmctl-recorder",
                                        daemon=True)
        self._thread.start()
        _OPEN.add(self)

    # -- producer side (any thread) ----------------------------------------------------

    def record(self, topic: str | MessageType | None, message_body: Any,
               log_time_ns: int | None = None, *, seq: int = 0,
               server_time_s: float = math.nan) -> bool:
        """Queue one sample; never blocks, never raises for a full queue.

        :param topic: the stream: short name (``motor_status``), topic
            (``/marm/motor_status``), message type, or None (from the body's class).
        :param message_body: the protocol body (:class:`MotorStatus`, :class:`Ft6Status`,
            :class:`ImuStatus`, :class:`PowerStatus`, :class:`ServerStatus`,
            :class:`SafetyEvent`); kept by reference: it must not be mutated afterwards.
        :param log_time_ns: the receive time (ns since the epoch); None: now
            (:func:`wall_clock_ns`).
        :param seq: the envelope sequence number.
        :param server_time_s: the envelope timestamp (server clock).
        :returns: True if queued; False if dropped (queue full, writer failed) or the
            recorder is closed.
        :raises ValueError: an unknown topic, or a body that does not belong to it.
        """
        index = _INDEX_BY_KEY.get(type(message_body))
        if index is None or (topic is not None and _INDEX_BY_KEY.get(topic) != index):
            raise ValueError(f"cannot record a {type(message_body).__name__} as {topic!r}")
        if self._closing.is_set():
            return False
        if log_time_ns is None:
            log_time_ns = wall_clock_ns()
        q = self._queue
        if len(q) >= self.queue_size or self._error is not None:
            with self._drop_lock:
                self._c.dropped[index] += 1
            return False
        q.append((index, message_body, log_time_ns, seq, server_time_s))
        return True

    def record_event(self, event: Any, log_time_ns: int | None = None) -> bool:
        """Queue the body of a client event: ``TelemetryReceived``, ``StatusReceived`` or
        ``SafetyEventReceived`` (what :meth:`MarmClient.register_handler` callbacks get).

        :returns: as :meth:`record`.
        :raises ValueError: an event that carries no recorded body.
        """
        if isinstance(event, TelemetryReceived):
            body: Any = event.body
        elif isinstance(event, StatusReceived):
            body = event.status
        elif isinstance(event, SafetyEventReceived):
            body = event.event
        else:
            raise ValueError(f"not a telemetry event: {event!r}")
        return self.record(None, body, log_time_ns, seq=event.seq,
                           server_time_s=event.timestamp_s)

    def record_phase(self, phase: ProcedurePhase, log_time_ns: int | None = None) -> bool:
        """Queue a procedure phase (MCAP topic :data:`PHASE_TOPIC`; a CSV recording
        leaves it out). Never blocks.

        :returns: as :meth:`record`.
        """
        if self._closing.is_set():
            return False
        q = self._queue
        if len(q) >= self.queue_size or self._error is not None:
            with self._drop_lock:
                self._c.dropped[_PHASE_INDEX] += 1
            return False
        q.append((_PHASE_INDEX, phase, wall_clock_ns() if log_time_ns is None
                  else log_time_ns, 0, math.nan))
        return True

    def attach(self, client: Any) -> None:
        """Register :meth:`record_event` as the client's handler of every recorded stream
        (``client.register_handler(MessageType.X, ...)``)."""
        for spec in STREAMS:
            client.register_handler(spec.msg_type, self.record_event)

    def detach(self, client: Any) -> None:
        """Undo :meth:`attach`."""
        for spec in STREAMS:
            client.unregister_handler(spec.msg_type, self.record_event)

    # -- state -------------------------------------------------------------------------

    @property
    def error(self) -> BaseException | None:
        """Why the writer thread stopped writing (None: it did not fail)."""
        return self._error

    @property
    def queue_depth(self) -> int:
        """Samples waiting to be written."""
        return len(self._queue)

    def stats(self) -> RecorderStats:
        """Counters so far (exact once :meth:`close` returned)."""
        c = self._c
        names = [*(s.name for s in STREAMS), "procedure"]
        # the phases count only in a recording that has them (a procedure run's)
        n = len(names) if c.written[_PHASE_INDEX] or c.dropped[_PHASE_INDEX] \
            or c.errors[_PHASE_INDEX] else len(STREAMS)
        with self._drop_lock:
            dropped = dict(zip(names[:n], c.dropped[:n], strict=True))
        return RecorderStats(dict(zip(names[:n], c.written[:n], strict=True)), dropped,
                             dict(zip(names[:n], c.errors[:n], strict=True)),
                             max(c.max_depth, len(self._queue)), c.bytes_written,
                             None if self._error is None else repr(self._error))

    def close(self, timeout_s: float | None = None) -> RecorderStats:
        """Write what is queued, the statistics and the summary; close the file.

        Safe to call again (returns the same statistics).

        :param timeout_s: how long to wait for the writer (None: as long as it takes).
        :returns: the final statistics.
        :raises RecordingError: the writer failed (the file is readable up to the last
            flush), or did not finish within ``timeout_s``.
        """
        self._closing.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
        if self._thread.is_alive():
            raise RecordingError(f"{self.path}: the writer did not finish within "
                                 f"{timeout_s} s ({len(self._queue)} samples queued)")
        _OPEN.discard(self)
        with self._drop_lock:  # raced in after the writer stopped
            while self._queue:
                self._c.dropped[self._queue.popleft()[0]] += 1
        stats = self.stats()
        if self._error is not None:
            raise RecordingError(f"{self.path}: recording failed: {self._error}") \
                from self._error
        return stats

    def __enter__(self) -> TelemetryRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"TelemetryRecorder({str(self.path)!r}, fmt={self.fmt!r})"

    # -- writer thread -----------------------------------------------------------------

    def _run(self) -> None:
        q = self._queue
        c = self._c
        sink = self._sink
        last_flush = time.monotonic()
        try:
            while True:
                if not q:
                    if self._closing.is_set():
                        break
                    now = time.monotonic()
                    if now - last_flush >= self.flush_interval_s:
                        sink.flush()
                        last_flush = now
                    time.sleep(_POLL_S)
                    continue
                depth = len(q)
                if depth > c.max_depth:
                    c.max_depth = depth
                t_end = time.perf_counter() + _SLICE_S
                while q:
                    index, body, log_time_ns, seq, server_time_s = q.popleft()
                    msg_index = c.next_index[index]
                    c.next_index[index] = msg_index + 1
                    try:
                        c.bytes_written += sink.write(index, body, log_time_ns, msg_index,
                                                      seq, server_time_s)
                    except (ValueError, TypeError, AttributeError, KeyError):
                        c.errors[index] += 1
                    else:
                        c.written[index] += 1
                    if time.perf_counter() >= t_end:
                        break
                now = time.monotonic()
                if now - last_flush >= self.flush_interval_s:
                    sink.flush()
                    last_flush = now
                if q:
                    time.sleep(_YIELD_S)  # let the other threads have the GIL
        except BaseException as exc:  # I/O failure: stop writing, count the rest as dropped
            self._error = exc
            with self._drop_lock:
                while q:
                    c.dropped[q.popleft()[0]] += 1
        finally:
            try:
                sink.close(self.stats().as_dict())
            except BaseException as exc:
                if self._error is None:
                    self._error = exc
            self._closed = True
