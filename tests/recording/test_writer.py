"""TelemetryRecorder: MCAP read back with the mcap library, CSV, slow disk, truncation,
kill -9."""

from __future__ import annotations

import csv
import gc
import io
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections import defaultdict
from pathlib import Path
from typing import IO, Any

import numpy as np
import pytest
import recording_synth as synth
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader, breakup_chunk

from marmctl.protocol.messages import MOTOR_STATUS_DTYPE, MotorStatus
from marmctl.protocol.session import SafetyEventReceived, StatusReceived, TelemetryReceived
from marmctl.recording import RecordingError
from marmctl.recording.reader import load_recording
from marmctl.recording.writer import (
    CSV_COLUMNS,
    STREAMS,
    TelemetryRecorder,
    json_schema,
    stream_spec,
)

pytestmark = pytest.mark.timeout(60)

HERE = Path(__file__).resolve().parent
T0_NS = 1_750_000_000_000_000_000


@pytest.fixture(scope="module")
def ten_seconds() -> list[synth.Sample]:
    """10 s of the full MARM at 500 Hz (real protocol bodies; the 1 s tests pass them
    through the codec too)."""
    return list(synth.stream(10.0, codec=False))


def log_times(samples: list[synth.Sample]) -> list[int]:
    """Receive times: 2 ms per cycle, 10 µs between the messages of one cycle."""
    out, cycle, k = [], -1, 0
    for s in samples:
        k = k + 1 if s.cycle == cycle else 0
        cycle = s.cycle
        out.append(T0_NS + s.cycle * 2_000_000 + k * 10_000)
    return out


def record_all(path: Path, samples: list[synth.Sample], **kwargs: Any) -> Any:
    rec = TelemetryRecorder(path, queue_size=len(samples) + 1, **kwargs)
    for s, t in zip(samples, log_times(samples), strict=True):
        assert rec.record(None, s.body, t, seq=s.seq, server_time_s=s.timestamp_s)
    return rec.close()


def by_stream(samples: list[synth.Sample]) -> dict[str, list[synth.Sample]]:
    out: dict[str, list[synth.Sample]] = defaultdict(list)
    for s in samples:
        out[stream_spec(type(s.body)).name].append(s)
    return out


def same_float32(got: list[Any], want: np.ndarray) -> bool:
    a = np.array([math.nan if v is None else v for v in got], dtype=np.float32)
    return bool(np.array_equal(a, want.astype(np.float32), equal_nan=True))


# --- MCAP ---------------------------------------------------------------------------------


def test_ten_seconds_at_500_hz_read_back_with_the_mcap_library(
        tmp_path: Path, ten_seconds: list[synth.Sample]) -> None:
    path = tmp_path / "run.mcap"
    stats = record_all(path, ten_seconds)
    expected = synth.expected_counts(10.0)
    assert dict(stats.written) == expected
    assert stats.total_dropped == 0 and stats.error is None

    sent = by_stream(ten_seconds)
    sent_times: dict[str, list[int]] = defaultdict(list)
    for s, t in zip(ten_seconds, log_times(ten_seconds), strict=True):
        sent_times[stream_spec(type(s.body)).name].append(t)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        topics = {ch.id: ch.topic for ch in summary.channels.values()}
        counts = {topics[cid]: n for cid, n in
                  summary.statistics.channel_message_counts.items()}
        assert counts == {stream_spec(k).topic: v for k, v in expected.items()}
        for schema in summary.schemas.values():
            assert schema.encoding == "jsonschema"
            assert json.loads(schema.data)["type"] == "object"
        assert all(ch.message_encoding == "json" for ch in summary.channels.values())
        got: dict[str, list[tuple[int, int, dict[str, Any]]]] = defaultdict(list)
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            got[stream_spec(channel.topic).name].append(
                (message.log_time, message.sequence, json.loads(message.data)))

    for name, n in expected.items():
        rows = got[name]
        assert len(rows) == n  # exactly: nothing dropped, nothing duplicated
        times = np.array([t for t, _, _ in rows])
        assert np.all(np.diff(times) > 0), name  # monotonic log times
        assert times.tolist() == sent_times[name]  # the receive times given to record()
        assert [seq for _, seq, _ in rows] == [s.seq for s in sent[name]]
        assert [d["seq"] for _, _, d in rows] == [s.seq for s in sent[name]]
        assert [d["server_time_s"] for _, _, d in rows] == [s.timestamp_s for s in sent[name]]
        spec = stream_spec(name)
        if spec.is_records:  # every column, every device, bit for bit (NaN = null)
            assert [d["cycle"] for _, _, d in rows] == [s.body.cycle for s in sent[name]]
            records = np.concatenate([s.body.records for s in sent[name]])
            for col in spec.columns:
                want = records[col.field]
                want = want if col.index is None else want[:, col.index]
                values = [v for _, _, d in rows for v in d[col.name]]
                if col.is_float:
                    assert same_float32(values, want), (name, col.name)
                else:
                    assert values == want.tolist(), (name, col.name)
        else:
            for (_, _, doc), s in zip(rows, sent[name], strict=True):
                for sf in spec.scalars:
                    v = getattr(s.body, sf.name)
                    want = int(v) if sf.kind == "enum" else list(v) if sf.kind == "ids" else v
                    assert doc[sf.name] == want, sf.name

    # the motor without a deflection encoder is NaN -> JSON null
    first_motor = got["motor_status"][0][2]
    assert first_motor["motor_position_rad"][5] is None
    # (marmctl's own reader: test_every_recorded_body_round_trips_exactly)


def test_every_recorded_body_round_trips_exactly(tmp_path: Path) -> None:
    samples = list(synth.stream(1.0))
    for suffix in ("mcap", "csv"):
        path = tmp_path / f"r.{suffix}"
        record_all(path, samples)
        recording = load_recording(path)
        assert recording.complete and recording.skipped == 0 and recording.problem is None
        if suffix == "mcap":
            assert recording.stats is not None
            assert recording.stats["written"] == synth.expected_counts(1.0)
            assert recording.metadata["marmctl"]["format_version"] == "1"
        for name, sent in by_stream(samples).items():
            stream = recording.streams[name]
            got = ([stream.body(i) for i in range(len(stream))] if hasattr(stream, "body")
                   else stream.bodies)
            assert got == [s.body for s in sent], (suffix, name)
            assert stream.seq.tolist() == [s.seq for s in sent]


def test_the_schemas_stay_within_what_foxglove_parses() -> None:
    """Foxglove's JSON Schema parser takes one ``type`` string per property (or a
    ``oneOf`` of number constants), arrays of scalars, nested objects with properties."""
    for spec in STREAMS:
        schema = json_schema(spec)
        assert schema["type"] == "object" and set(schema["required"]) == set(
            schema["properties"])
        for name, prop in schema["properties"].items():
            if "oneOf" in prop:
                assert all(isinstance(alt["const"], int) for alt in prop["oneOf"]), name
                continue
            assert prop["type"] in ("integer", "number", "string", "boolean", "array",
                                    "object"), name
            if prop["type"] == "array":
                assert prop["items"]["type"] in ("integer", "number"), name
            if prop["type"] == "object":
                assert "properties" in prop
    motor = json_schema(stream_spec("motor_status"))["properties"]
    assert "link_position_rad" in motor and "reserved" not in motor
    imu = json_schema(stream_spec("imu"))["properties"]
    assert {"orientation_wxyz_w", "angular_rate_rad_s_z", "acceleration_m_s2_x"} <= set(imu)


# --- CSV ----------------------------------------------------------------------------------


def test_csv_has_one_header_row_and_one_row_per_device_per_sample(tmp_path: Path) -> None:
    samples = list(synth.stream(1.0))
    path = tmp_path / "run.csv"
    stats = record_all(path, samples)
    assert stats.total_dropped == 0
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    assert tuple(header) == CSV_COLUMNS
    assert header[:7] == ["log_time_ns", "stream", "msg_index", "cycle", "seq",
                          "server_time_s", "device_id"]
    assert all(r != header for r in body)  # ONE header row
    assert all(len(r) == len(header) for r in body)
    n = synth.expected_counts(1.0)
    per_stream: dict[str, int] = defaultdict(int)
    for r in body:
        per_stream[r[1]] += 1
    assert per_stream == {"motor_status": 18 * n["motor_status"], "ft6": 3 * n["ft6"],
                          "imu": n["imu"], "power": n["power"],
                          "server_status": n["server_status"],
                          "safety_events": n["safety_events"]}
    col = {name: i for i, name in enumerate(header)}
    first = next(r for r in body if r[1] == "motor_status")
    motor0 = samples[0].body.records[0]
    assert int(first[col["device_id"]]) == motor0["motor_id"] == 11
    assert np.float32(float(first[col["link_position_rad"]])) == motor0["link_position_rad"]
    assert first[col["force_x_N"]] == ""  # another stream's column: empty
    nan_row = next(r for r in body if r[1] == "motor_status" and r[col["device_id"]] == "16")
    assert nan_row[col["motor_position_rad"]] == "nan"
    event = next(r for r in body if r[1] == "safety_events")
    assert '"out of band"' in event[col["detail"]] and event[col["cause"]] == "1"
    assert json.loads(event[col["figures"]])["limit_s"] == 0.00444
    times = [int(r[0]) for r in body]
    assert times == sorted(times)


def test_a_csv_cut_mid_row_reads_up_to_the_last_complete_row(tmp_path: Path) -> None:
    samples = list(synth.stream(0.2))
    path = tmp_path / "run.csv"
    record_all(path, samples)
    data = path.read_bytes()
    cut = tmp_path / "cut.csv"
    # 7 bytes into the row that follows two thirds of the file: always mid-row
    cut.write_bytes(data[: data.index(b"\n", len(data) * 2 // 3) + 8])
    recording = load_recording(cut)
    assert not recording.complete and recording.problem
    ms = recording.motor_status
    assert 0 < len(ms) < synth.expected_counts(0.2)["motor_status"]
    sent = by_stream(samples)["motor_status"]
    assert [ms.body(i) for i in range(len(ms) - 1)] == [s.body for s in sent[:len(ms) - 1]]


# --- never blocking -----------------------------------------------------------------------


class SlowFile(io.RawIOBase):
    """A file whose every write takes ``delay_s`` (a slow disk)."""

    def __init__(self, path: Path, delay_s: float) -> None:
        self._f: IO[bytes] = open(path, "wb")  # noqa: SIM115
        self.delay_s = delay_s

    def writable(self) -> bool:
        return True

    def write(self, b: Any) -> int:
        time.sleep(self.delay_s)
        return self._f.write(bytes(b))

    def tell(self) -> int:
        return self._f.tell()

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        super().close()
        self._f.close()


@pytest.mark.parametrize("suffix", ["mcap", "csv"])
def test_a_slow_disk_costs_samples_never_time(tmp_path: Path, suffix: str) -> None:
    samples = list(synth.stream(0.4, codec=False))
    path = tmp_path / f"slow.{suffix}"
    # every write takes 20 ms; the buffered writer above it passes 8 KiB chunks
    rec = TelemetryRecorder(path, queue_size=100, flush_interval_s=0.05,
                            opener=lambda p: io.BufferedWriter(SlowFile(p, 0.02), 8192))
    times = log_times(samples)
    durations = []
    gc_was = gc.isenabled()
    gc.disable()  # a GC pause is not the recorder's doing
    try:
        for k, s in enumerate(samples):
            t = time.perf_counter()
            rec.record(None, s.body, times[k], seq=s.seq)
            durations.append(time.perf_counter() - t)
            if k % 8 == 7:
                time.sleep(0.0005)  # a producer at a few kHz, like the client's receive thread
    finally:
        if gc_was:
            gc.enable()
    stats = rec.close()
    # A blocking recorder would wait for a 20 ms write; this one only ever waits for the
    # GIL or the OS scheduler (a loaded test machine can deschedule any thread ~1 ms).
    median = float(np.median(durations))
    assert median < 0.001, f"record() median {median * 1e3:.3f} ms"
    # Never as long as one slow write: the producer never waited for the disk.
    assert max(durations) < 0.02, f"record() blocked for {max(durations) * 1e3:.2f} ms"
    assert stats.total_dropped > 0  # the disk could not keep up ...
    assert stats.total_written + stats.total_dropped == len(samples)  # ... and it is counted
    assert stats.max_queue_depth <= 101
    recording = load_recording(path)  # what was written is a valid file
    assert recording.complete
    assert len(recording.motor_status) == stats.written["motor_status"]
    if suffix == "mcap":
        assert recording.stats is not None
        assert recording.stats["dropped"] == dict(stats.dropped)


class FailingFile(io.RawIOBase):
    def __init__(self, path: Path, fail_after: int) -> None:
        self._f: IO[bytes] = open(path, "wb")  # noqa: SIM115
        self.left = fail_after

    def writable(self) -> bool:
        return True

    def write(self, b: Any) -> int:
        if self.left <= 0:
            raise OSError(28, "No space left on device")
        self.left -= len(b)
        return self._f.write(bytes(b))

    def tell(self) -> int:
        return self._f.tell()

    def close(self) -> None:
        super().close()
        self._f.close()


def test_a_failing_disk_stops_the_writer_and_counts_the_rest_as_dropped(
        tmp_path: Path) -> None:
    samples = list(synth.stream(0.5, codec=False))
    rec = TelemetryRecorder(tmp_path / "full.mcap", flush_interval_s=0.01,
                            opener=lambda p: FailingFile(p, 200_000))
    for k, (s, t) in enumerate(zip(samples, log_times(samples), strict=True)):
        rec.record(None, s.body, t, seq=s.seq)
        if k % 200 == 0:
            time.sleep(0.02)
    deadline = time.monotonic() + 5
    while rec.error is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert isinstance(rec.error, OSError)
    assert not rec.record(None, samples[0].body)  # dropped, not raised
    with pytest.raises(RecordingError, match="No space left"):
        rec.close()
    stats = rec.stats()
    assert stats.total_dropped >= 1 and stats.error is not None
    assert stats.total_written + stats.total_dropped + sum(stats.errors.values()) == \
        len(samples) + 1
    assert load_recording(tmp_path / "full.mcap").motor_status is not None


# --- crash safety -------------------------------------------------------------------------


def chunk_ends_and_counts(path: Path) -> list[tuple[int, int]]:
    """(end offset, messages) of every chunk of a complete file, in file order."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None
        out = []
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            f.seek(ci.chunk_start_offset)
            chunk = next(StreamReader(f, skip_magic=True, emit_chunks=True).records)
            n = sum(isinstance(r, Message) for r in breakup_chunk(chunk))  # type: ignore[arg-type]
            out.append((ci.chunk_start_offset + ci.chunk_length, n))
    return out


def test_a_truncated_mcap_is_readable_up_to_its_last_complete_chunk(
        tmp_path: Path) -> None:
    samples = list(synth.stream(1.0, codec=False))
    path = tmp_path / "run.mcap"
    record_all(path, samples, chunk_size=32 * 1024)
    chunks = chunk_ends_and_counts(path)
    assert len(chunks) > 10
    data = path.read_bytes()
    previous = -1
    for fraction in (0.05, 0.37, 0.81, 0.99):
        cut_at = int(len(data) * fraction)
        cut = tmp_path / f"cut{fraction}.mcap"
        cut.write_bytes(data[:cut_at])
        expected = sum(n for end, n in chunks if end <= cut_at)
        # the mcap library's non-seeking reader reads it up to the damage ...
        with open(cut, "rb") as f:
            seen = 0
            with pytest.raises(Exception):  # noqa: B017 - EndOfFile or a short struct
                for _ in NonSeekingReader(f).iter_messages(log_time_order=False):
                    seen += 1
        assert seen == expected, fraction
        # ... and so does load_recording, which says the file is incomplete
        recording = load_recording(cut)
        assert not recording.complete and recording.problem
        total = sum(len(s) for s in recording.streams.values())
        assert total == expected
        assert total > previous
        previous = total
        ms = recording.motor_status
        sent = by_stream(samples)["motor_status"]
        assert [ms.body(i) for i in range(len(ms))] == [s.body for s in sent[:len(ms)]]


KILL_SCRIPT = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, sys.argv[2])
    import recording_synth as synth
    from marmctl.recording.writer import TelemetryRecorder

    rec = TelemetryRecorder(sys.argv[1], flush_interval_s=0.1)
    start = time.monotonic()
    announced = False
    for k, s in enumerate(synth.stream(60.0, codec=False)):
        rec.record(None, s.body, 1_750_000_000_000_000_000 + s.cycle * 2_000_000 + k % 8,
                   seq=s.seq)
        if k % 4 == 3:
            time.sleep(0.002)  # about real time
        if not announced and time.monotonic() - start > 0.6:
            print("recording", flush=True)
            announced = True
""")


def test_kill_9_while_recording_leaves_a_readable_file(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT, str(path), str(HERE)],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "recording"
        time.sleep(0.3)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    recording = load_recording(path)
    assert not recording.complete
    ms = recording.motor_status
    assert len(ms) >= 100  # at least 0.6 s minus one flush interval were on disk
    assert np.all(np.diff(ms.log_time_ns) > 0)
    assert ms.cycle.tolist() == list(range(len(ms)))
    for i in (0, len(ms) // 2, len(ms) - 1):
        assert ms.body(i) == synth.motor_status(i, i * synth.PERIOD_S)
    with open(path, "rb") as f:  # the mcap library agrees
        n = 0
        with pytest.raises(Exception):  # noqa: B017
            for _schema, channel, _msg in NonSeekingReader(f).iter_messages(
                    log_time_order=False):
                n += channel.topic == "/marm/motor_status"
        assert n == len(ms)


# --- API details --------------------------------------------------------------------------


def test_events_from_a_client_handler_are_recorded(tmp_path: Path) -> None:
    class FakeClient:
        def __init__(self) -> None:
            self.handlers: dict[Any, list[Any]] = defaultdict(list)

        def register_handler(self, key: Any, cb: Any) -> None:
            self.handlers[key].append(cb)

        def unregister_handler(self, key: Any, cb: Any) -> bool:
            self.handlers[key].remove(cb)
            return True

    client = FakeClient()
    samples = list(synth.stream(0.1))
    with TelemetryRecorder(tmp_path / "h.mcap") as rec:
        rec.attach(client)
        assert {s.msg_type for s in STREAMS} == set(client.handlers)
        for s in samples:
            spec = stream_spec(type(s.body))
            if spec.name == "server_status":
                ev: Any = StatusReceived(s.body, s.seq, s.timestamp_s)
            elif spec.name == "safety_events":
                ev = SafetyEventReceived(s.body, s.seq, s.timestamp_s)
            else:
                ev = TelemetryReceived(s.body, s.seq, s.timestamp_s)
            for cb in client.handlers[spec.msg_type]:
                cb(ev)
        rec.detach(client)
        assert not any(client.handlers.values())
        with pytest.raises(ValueError, match="not a telemetry event"):
            rec.record_event(object())
    recording = load_recording(tmp_path / "h.mcap")
    assert len(recording.motor_status) == 50 and len(recording.server_status) == 1
    assert recording.motor_status.server_time_s[0] == samples[0].timestamp_s


def test_bad_arguments_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="suffix"):
        TelemetryRecorder(tmp_path / "x.txt")
    with pytest.raises(ValueError, match="queue_size"):
        TelemetryRecorder(tmp_path / "x.mcap", queue_size=0)
    with pytest.raises(RecordingError):
        load_recording(tmp_path / "x.json")
    rec = TelemetryRecorder(tmp_path / "x.csv")
    body = synth.motor_status(0, 0.0)
    with pytest.raises(ValueError, match="cannot record"):
        rec.record("ft6", body)
    with pytest.raises(ValueError, match="cannot record"):
        rec.record(None, object())
    assert rec.record("/marm/motor_status", body) and rec.record("motor_status", body)
    first = rec.close()
    assert rec.close() == first  # idempotent
    assert not rec.record(None, body)  # closed
    assert first.written["motor_status"] == 2
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError, match="not an MCAP"):
        load_recording(tmp_path / "junk.mcap")


def test_a_sample_without_devices_is_kept(tmp_path: Path) -> None:
    empty = MotorStatus(3, np.zeros(0, dtype=MOTOR_STATUS_DTYPE))
    for suffix in ("mcap", "csv"):
        with TelemetryRecorder(tmp_path / f"e.{suffix}") as rec:
            rec.record(None, empty, T0_NS)
            rec.record(None, synth.motor_status(4, 0.008), T0_NS + 1)
        ms = load_recording(tmp_path / f"e.{suffix}").motor_status
        assert len(ms) == 2 and len(ms.sample(0)) == 0 and len(ms.sample(1)) == 18
        assert ms.body(0) == empty
        t, q = ms.series("link_position_rad", 12)
        assert t.tolist() == [T0_NS + 1] and q[0] == ms.sample(1)["link_position_rad"][1]
