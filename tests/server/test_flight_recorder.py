"""The flight recorder: a safety trip writes the seconds before it (references,
telemetry, bus frames) to an MCAP file that the ``mcap`` library reads back; a directory
that cannot be written loses the dump, never the robot."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner
from mcap.reader import make_reader
from serverkit import Driver, hold

from marmctl.config import load_robot_config
from marmctl.protocol import messages as m
from marmctl.protocol.messages import ControlMode, SafetyAction, SafetyCause
from marmctl.recording.reader import load_recording
from marmctl.server.core import MarmServer
from marmctl.server.flight_recorder import (
    _FrameRing,
    _RecordRing,
    flight_recorder_file,
)
from marmctl.testing import wait_until

pytestmark = pytest.mark.timeout(120)

PERIOD = 0.003  # mid-band (2.0-4.44 ms): stalls of this process (and its server) do not trip
NODE = 16
GAINS = (200.0, 0.0, 10.0, 0.0, 0.0)
KEEP_S = 1.5  #: the flight recorder's window in these tests (shorter than the stream)
STREAM_S = 2.0  #: references streamed before the comm break


@pytest.fixture(scope="module")
def dump_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("flight")


@pytest.fixture(scope="module")
def server(dump_dir: Path) -> Iterator[MarmServer]:
    # a threshold a loaded machine cannot trip by accident: the break here is on purpose
    with MarmServer(load_robot_config(), sim=True, port=0, switch_interval_s=0.0005,
                    comm_break_threshold_s=0.1, flight_recorder_s=KEEP_S,
                    flight_recorder_dir=dump_dir) as srv:
        recorder = srv.flight_recorder
        assert recorder is not None
        # a dump holds KEEP_S before its trip: the server runs that long first
        wait_until(lambda: recorder.motors.written > 0 and time.monotonic()
                   - recorder.motors.time_s[0] > KEEP_S + 0.2, 10.0, "KEEP_S of telemetry")
        yield srv


#: the trips a stream ending in silence makes: the comm break, or the rate out of band
#: first when this process (its server is in it) stalled the stream
_TRIPS = (SafetyCause.COMM_BREAK, SafetyCause.RATE_DEGRADED)


def _trip(srv: MarmServer) -> tuple[m.SafetyEvent, list[float]]:
    """Start NODE, stream references for STREAM_S (until a trip), go silent: (the trip's
    event as the server made it, the wall times the references were sent)."""
    wait_until(lambda: srv.session.controller is None, 10.0, "no controller")
    since = len(srv.safety_events)

    def trips() -> list[m.SafetyEvent]:  # the server's own list: a datagram may be lost
        return [ev for ev in srv.safety_events[since:] if ev.cause in _TRIPS]

    d = Driver(srv.address, name="tripping")
    try:
        d.connect(PERIOD)
        d.call(m.GetSlavesDescription())
        d.call(m.StartMotors((m.MotorStart(NODE, ControlMode.POSITION, GAINS),)))
        q0 = {NODE: d.positions()[NODE]}
        sent = d.stream(PERIOD, STREAM_S, hold(q0), {NODE: ControlMode.POSITION},
                        {NODE: GAINS}, stop=lambda: bool(trips()))
        wait_until(lambda: bool(trips()), 5.0, "a COMM_BREAK (or RATE_DEGRADED) trip")
        d.call(m.Disconnect())
    finally:
        d.close()
    return trips()[0], sent


def _messages(path: Path) -> dict[str, list[tuple[int, Any]]]:
    out: dict[str, list[tuple[int, Any]]] = {}
    with path.open("rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            out.setdefault(channel.topic, []).append((message.log_time,
                                                      json.loads(message.data)))
    return out


@pytest.mark.parametrize("fork", [True, False], ids=["forked-writer", "writer-thread"])
def test_a_trip_writes_the_seconds_before_it(server: MarmServer, dump_dir: Path,
                                             fork: bool,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """Both writers: a forked child (where the platform forks) and the paced thread."""
    recorder = server.flight_recorder
    assert recorder is not None
    recorder.fork = fork
    forks: list[int] = []
    real_fork = os.fork

    def counted_fork() -> int:
        pid = real_fork()
        if pid:
            forks.append(pid)
        return pid

    monkeypatch.setattr(os, "fork", counted_fork)
    try:
        _trip_writes_the_seconds_before_it(server, dump_dir)
    finally:
        recorder.fork = True
    assert len(forks) == (1 if fork else 0)


def _trip_writes_the_seconds_before_it(server: MarmServer, dump_dir: Path) -> None:
    ev, sent = _trip(server)
    first_ref, last_ref = sent[0], sent[-1]
    assert ev.action == SafetyAction.RECOVERY
    # the SAFETY_EVENT names the file; the dump is written in the background
    name = flight_recorder_file(ev.detail)
    assert name is not None, ev.detail
    path = Path(name)
    cause = ev.cause.name
    assert path.parent == dump_dir and cause.lower() in path.name
    recorder = server.flight_recorder
    assert recorder is not None and recorder.wait_idle(60.0)
    (dump,) = [d for d in recorder.dumps if d.path == path]
    assert dump.state == "written", dump.error

    msgs = _messages(path)
    trip_ns = int(dump.trip_time * 1e9)
    # telemetry of every motor, from ~KEEP_S before the trip to after it
    motors = msgs["/marm/motor_status"]
    times = np.array([t for t, _ in motors])
    assert (times[1:] >= times[:-1]).all()
    before_s = (trip_ns - times[0]) / 1e9
    assert KEEP_S - 0.2 <= before_s <= KEEP_S + 0.05, before_s
    assert times[-1] > trip_ns  # the reaction is in it too
    assert len(motors) > 0.5 * KEEP_S / PERIOD  # about one per cycle
    ids = motors[-1][1]["motor_id"]
    assert sorted(ids) == sorted(a * 10 + j for a in (1, 2, 3) for j in range(1, 7))
    # the references this controller sent, up to its last one
    refs = msgs["/marm/motor_refs"]
    ref_times = np.array([t for t, _ in refs]) / 1e9
    assert all(r["motor_id"] == [NODE] for _, r in refs)
    assert ref_times[-1] == pytest.approx(last_ref, abs=0.2)
    assert ref_times[0] == pytest.approx(max(first_ref, dump.trip_time - KEEP_S), abs=0.2)
    # every reference sent in the window before the trip (a datagram may be lost)
    in_window = [t for t in sent if dump.trip_time - KEEP_S + 0.05 < t < dump.trip_time - 0.05]
    assert len(refs) >= 0.9 * len(in_window) > 0, (len(refs), len(in_window))
    # the bus: frames both ways (SYNC/RPDOs sent, TPDOs received) before the trip
    batches = [b for _, b in msgs["/marm/can_frames"]]
    rx = [x for b in batches for x in b["rx"]]
    assert any(rx) and not all(rx)
    frame_t = [t for b in batches for t in b["time_s"]]
    assert min(frame_t) <= dump.trip_time - KEEP_S + 0.2 and max(frame_t) > dump.trip_time
    assert all(len(d) <= 128 for b in batches for d in b["data"])
    # the event itself
    (event_msg,) = msgs["/marm/safety_events"]
    assert event_msg[1]["cause"] == int(ev.cause)
    assert name in event_msg[1]["detail"]
    with path.open("rb") as f:
        meta = {r.name: r.metadata for r in make_reader(f).iter_metadata()}
    assert meta["marmctl.flight_recorder"]["cause"] == cause
    assert meta["marmctl"]["simulator"] == "true"
    # the recording reader (and so `marmctl plot`) opens it too
    recording = load_recording(path)
    assert recording.complete and len(recording.motor_status) == len(motors)
    assert recording.skipped == len(refs) + len(batches)

    # `marmctl status` lists it
    from marmctl.cli import main

    with CliRunner().isolation() as (out, _err, _):
        code = main(["--port", str(server.address[1]), "--json", "status"])
    assert code == 0
    doc = json.loads(out.getvalue())
    listed = doc["safety"]["flight_recorder"]
    assert listed and listed[-1]["file"] == name and listed[-1]["cause"] == cause
    with CliRunner().isolation() as (out, _err, _):
        code = main(["--port", str(server.address[1]), "status"])
    assert code == 0 and "flight recorder" in out.getvalue().decode()


def test_a_dump_that_cannot_be_written_is_lost_not_the_robot(
        server: MarmServer, tmp_path: Path) -> None:
    recorder = server.flight_recorder
    assert recorder is not None
    blocker = tmp_path / "not-a-directory"
    blocker.write_text("the dump directory cannot be created here")
    recorder.directory = blocker / "dumps"
    try:
        ev, _ = _trip(server)
        name = flight_recorder_file(ev.detail)
        assert name is not None and ev.action == SafetyAction.RECOVERY
        assert recorder.wait_idle(60.0)
        dump = recorder.dumps[-1]
        assert dump.path == Path(name) and dump.state == "failed"
        assert dump.error is not None and "Error" in dump.error
        assert not Path(name).exists()
    finally:
        recorder.directory = blocker.parent
    _the_robot_goes_on(server)


def test_a_dump_the_forked_writer_cannot_open_is_reported(
        server: MarmServer, dump_dir: Path) -> None:
    """The child's own error comes back through its pipe, and the robot goes on."""
    recorder = server.flight_recorder
    assert recorder is not None and recorder.fork
    opened: list[Path] = []
    original = recorder._file_for

    def a_directory_in_the_way(cause: str, wall: float) -> Path:
        path = original(cause, wall)
        path.mkdir(parents=True)  # open(path, "wb") fails in the child
        opened.append(path)
        return path

    recorder._file_for = a_directory_in_the_way
    try:
        ev, _ = _trip(server)
        assert recorder.wait_idle(60.0)
    finally:
        del recorder._file_for
    dump = recorder.dumps[-1]
    assert [dump.path] == opened and flight_recorder_file(ev.detail) == str(dump.path)
    assert dump.state == "failed"
    assert dump.error is not None and dump.error.startswith("IsADirectoryError"), dump.error
    _the_robot_goes_on(server)


def _the_robot_goes_on(server: MarmServer) -> None:
    # the robot goes on: a controller connects and starts motors again
    d = Driver(server.address, name="after")
    try:
        assert d.connect(PERIOD).ok
        d.call(m.GetSlavesDescription())
        assert d.call(m.StartMotors((m.MotorStart(NODE, ControlMode.POSITION, GAINS),))).ok
        d.call(m.StopMotors((NODE,)))
        d.call(m.Disconnect())
    finally:
        d.close()


def test_the_ring_keeps_the_newest_entries_in_order() -> None:
    ring = _RecordRing(m.MOTOR_STATUS_DTYPE, 10, 2)
    recs = np.zeros(2, m.MOTOR_STATUS_DTYPE)
    for k in range(25):
        recs["motor_id"] = (k, k + 100)
        ring.push(recs, float(k), k)
    snap = ring.snapshot()
    # 10 slots: entries 15..24, less the one a producer could be writing meanwhile
    assert snap.cycle.tolist() == list(range(16, 25))
    assert snap.records["motor_id"][:, 1].tolist() == [k + 100 for k in range(16, 25)]
    assert (snap.counts == 2).all()


def test_the_frame_ring_keeps_a_batch_as_single_frames_in_order() -> None:
    import can

    ring = _FrameRing(8)
    frames = [can.Message(arbitration_id=0x180 + k, data=bytes([k] * (k % 3 + 1)),
                          is_extended_id=False) for k in range(6)]
    ring.push_many(frames[:3], 1)
    ring.on_sent(frames[3])
    ring.on_sent_batch(frames[4:])
    ring.on_received_batch(frames)  # 12 in all: the ring keeps the newest
    assert ring.written == 12
    snap = ring.snapshot()
    # 8 slots: frames 4..11, less the one a producer could be writing meanwhile
    assert snap["arbitration_id"].tolist() == [0x180 + k for k in (5, 0, 1, 2, 3, 4, 5)]
    assert snap["rx"].tolist() == [0, 1, 1, 1, 1, 1, 1]
    assert [bytes(r["data"][:r["length"]]) for r in snap] == [
        bytes(frames[k].data) for k in (5, 0, 1, 2, 3, 4, 5)]
