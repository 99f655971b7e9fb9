"""``marmctl record`` and ``marmctl plot`` (the commands are invoked directly: the lead
registers them in the root group), with a fake client and against the real server."""

from __future__ import annotations

import io
import json
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, ClassVar

import pytest
import recording_synth as synth
from click.testing import CliRunner
from rich.console import Console

from marmctl.cli.context import CliContext
from marmctl.cli.plot import plot
from marmctl.cli.record import record
from marmctl.errors import CommandRejected
from marmctl.protocol.messages import MessageType, Status
from marmctl.protocol.session import SafetyEventReceived, StatusReceived, TelemetryReceived
from marmctl.recording.reader import load_recording

pytestmark = pytest.mark.timeout(60)

ROOT = Path(__file__).resolve().parents[2]


def context(**kwargs: Any) -> tuple[CliContext, io.StringIO]:
    """A CLI context whose progress/errors console writes into a buffer."""
    buf = io.StringIO()
    return CliContext(err=Console(file=buf), **kwargs), buf


class FakeClient:
    """Streams synthetic telemetry to its handlers at 500 Hz once connected."""

    instances: ClassVar[list[FakeClient]] = []
    refuse_observers: ClassVar[bool] = False
    #: stream the server status only (a server that sends this client no telemetry)
    no_telemetry: ClassVar[bool] = False

    def __init__(self, host: str, port: int, **kwargs: Any) -> None:
        self.kwargs = kwargs
        self.latest: dict[Any, Any] = {}
        self.handlers: dict[Any, list[Any]] = defaultdict(list)
        self.sent: list[Any] = []
        self.calls: list[str] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        FakeClient.instances.append(self)

    def register_handler(self, key: Any, cb: Any) -> None:
        self.handlers[key].append(cb)

    def unregister_handler(self, key: Any, cb: Any) -> bool:
        self.handlers[key].remove(cb)
        return True

    def connect(self) -> None:
        self.calls.append("connect")
        if self.refuse_observers and self.kwargs["role"] == "observer":
            raise CommandRejected(MessageType.CONNECT, Status.NOT_ALLOWED, "no observers")
        self._thread = threading.Thread(target=self._stream, daemon=True)
        self._thread.start()

    def retrieve_slave_info(self) -> None:
        self.calls.append("retrieve_slave_info")

    def motor_status(self) -> Any:
        return self.latest.get(MessageType.MOTOR_STATUS)

    def server_status(self) -> Any:
        return self.latest.get(MessageType.SERVER_STATUS)

    def stop_client(self) -> None:
        self.calls.append("stop_client")
        self._stop.set()
        if self._thread is not None:
            self._thread.join()

    def _stream(self) -> None:
        start = time.monotonic()
        for s in synth.stream(30.0, codec=False):
            if self._stop.is_set():
                return
            key = type(s.body).MSG_TYPE
            if self.no_telemetry and key not in (MessageType.SERVER_STATUS,
                                                 MessageType.SAFETY_EVENT):
                continue
            self.latest[key] = s.body
            if key == MessageType.SERVER_STATUS:
                ev: Any = StatusReceived(s.body, s.seq, s.timestamp_s)
            elif key == MessageType.SAFETY_EVENT:
                ev = SafetyEventReceived(s.body, s.seq, s.timestamp_s)
            else:
                ev = TelemetryReceived(s.body, s.seq, s.timestamp_s)
            for cb in list(self.handlers.get(key, ())):
                cb(ev)
                self.sent.append(s)
            delay = start + s.cycle * synth.PERIOD_S - time.monotonic()
            if delay > 0:
                time.sleep(delay)


@pytest.fixture
def fake_client(monkeypatch: pytest.MonkeyPatch) -> type[FakeClient]:
    FakeClient.instances = []
    FakeClient.refuse_observers = False
    FakeClient.no_telemetry = False
    monkeypatch.setattr("marmctl.client.MarmClient", FakeClient)
    return FakeClient


def test_record_for_a_duration_writes_what_the_client_received(
        tmp_path: Path, fake_client: type[FakeClient]) -> None:
    out = tmp_path / "run.mcap"
    r = CliRunner().invoke(record, ["-o", str(out), "--duration", "0.6"],
                           obj=CliContext(json=True))
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    assert summary["output"] == str(out) and summary["role"] == "observer"
    (client,) = fake_client.instances
    assert client.calls == ["connect", "stop_client"]  # an observer does not describe slaves
    assert client.kwargs["role"] == "observer" and client.kwargs["period_s"] == 0.002
    assert not any(client.handlers.values())  # detached
    recording = load_recording(out)
    assert recording.complete
    sent_motor = [s.body for s in client.sent if s.body.MSG_TYPE == MessageType.MOTOR_STATUS]
    ms = recording.motor_status
    assert len(ms) == len(sent_motor) == summary["written"]["motor_status"] > 100
    assert [ms.body(i) for i in range(len(ms))] == sent_motor
    assert recording.metadata["marmctl"]["role"] == "observer"


def test_record_as_controller_to_csv_and_refuse_to_overwrite(
        tmp_path: Path, fake_client: type[FakeClient]) -> None:
    out = tmp_path / "run.csv"
    r = CliRunner().invoke(record, ["-o", str(out), "--duration", "0.3", "--role",
                                    "controller"], obj=CliContext())
    assert r.exit_code == 0, r.output
    assert "motor_status" in r.stdout and "written" in r.stdout
    assert fake_client.instances[0].calls == ["connect", "retrieve_slave_info", "stop_client"]
    assert len(load_recording(out).motor_status) > 50
    r = CliRunner().invoke(record, ["-o", str(out), "--duration", "0.1"], obj=CliContext())
    assert r.exit_code == 2 and "--force" in r.output
    r = CliRunner().invoke(record, ["-o", str(tmp_path / "x.json")], obj=CliContext())
    assert r.exit_code == 2 and ".mcap or .csv" in r.output


def test_record_says_so_when_no_telemetry_arrives(
        tmp_path: Path, fake_client: type[FakeClient]) -> None:
    out = tmp_path / "run.mcap"
    obj, err = context(json=True)
    r = CliRunner().invoke(record, ["-o", str(out), "--duration", "1.3"], obj=obj)
    assert r.exit_code == 0, r.output
    assert "no telemetry" not in err.getvalue()  # the usual stream: no warning
    fake_client.no_telemetry = True
    obj, err = context(json=True)
    r = CliRunner().invoke(record, ["-o", str(out), "--duration", "1.3", "--force"],
                           obj=obj)
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["written"]["motor_status"] == 0
    warning = err.getvalue()
    assert "record: no telemetry arrived within 1 s" in warning
    assert "server state" in warning and "marmctl status" in warning


def test_an_observer_refused_by_the_server_leaves_no_file(
        tmp_path: Path, fake_client: type[FakeClient]) -> None:
    fake_client.refuse_observers = True
    out = tmp_path / "run.mcap"
    obj, err = context()
    r = CliRunner().invoke(record, ["-o", str(out), "--duration", "0.1"], obj=obj)
    assert isinstance(r.exception, CommandRejected)
    assert "--role controller" in err.getvalue()
    assert not out.exists()


def test_plot_writes_a_png(tmp_path: Path) -> None:
    rec = tmp_path / "run.mcap"
    synth.example_recording(rec, duration_s=1.0)
    out = tmp_path / "fig.png"
    r = CliRunner().invoke(plot, [str(rec), "--joints", "11,12", "-o", str(out)],
                           obj=CliContext())
    assert r.exit_code == 0, r.output
    assert r.stdout.strip() == str(out) and out.stat().st_size > 10_000
    obj, err = context(json=True)
    r = CliRunner().invoke(plot, [str(rec), "--show"], obj=obj,
                           env={"DISPLAY": "", "WAYLAND_DISPLAY": ""})
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["output"] == str(tmp_path / "run.png") and doc["shown"] is False
    assert "no display" in err.getvalue()
    for bad in ("11,x", "0", ""):
        r = CliRunner().invoke(plot, [str(rec), "--joints", bad], obj=CliContext())
        assert r.exit_code == 2, bad


# --- against the real server on the emulated MARM -------------------------------------------

core = pytest.importorskip("marmctl.server.core")


@pytest.fixture
def server() -> Any:
    from marmctl.config import load_robot_config

    srv = core.MarmServer(load_robot_config(ROOT / "configs" / "marm.yaml"), sim=True,
                          port=0, switch_interval_s=0.0005, comm_break_threshold_s=0.05)
    with srv:
        yield srv


@pytest.fixture
def server_elsewhere() -> Any:
    """``MarmServer(sim=True)`` in a child process: in this process its link, realtime core
    and emulator shared one interpreter lock with the client and the recorder, and the
    link skipped telemetry cycles (576 MOTOR_STATUS for 755 cycles in a timing run)."""
    from marmctl.testing import SimServerProcess

    with SimServerProcess(switch_interval_s=0.0005, comm_break_threshold_s=0.05) as srv:
        yield srv


def test_recording_the_real_server_matches_what_the_client_saw(
        tmp_path: Path, server_elsewhere: Any) -> None:
    from marmctl.client import MarmClient
    from marmctl.recording.writer import TelemetryRecorder

    path = tmp_path / "server.mcap"
    seen: list[Any] = []
    with MarmClient(*server_elsewhere.address, period_s=0.002, timeout_s=3.0) as client:
        rec = TelemetryRecorder(path)
        rec.attach(client)
        client.register_handler(MessageType.MOTOR_STATUS, lambda ev: seen.append(ev.body))
        client.connect()
        for attempt in range(3):  # the server's SDO reads can time out on a loaded machine
            try:
                client.retrieve_slave_info()
                break
            except CommandRejected as exc:
                if exc.status != Status.TIMEOUT or attempt == 2:
                    raise
        time.sleep(2.0)
        rec.detach(client)
        stats = rec.close()
        kernel_drops = client.receive_drops
    assert stats.total_dropped == 0
    # the client's socket lost nothing (its buffer holds about a second of telemetry)
    assert kernel_drops in (0, None), f"{kernel_drops} datagrams dropped by the kernel"
    recording = load_recording(path)
    ms = recording.motor_status
    # exactly what the client received, in order (the handler that fills ``seen`` was
    # registered after the recorder's and stays registered a little longer)
    assert len(ms) == stats.written["motor_status"] > 300
    assert [ms.body(i) for i in range(len(ms))] == seen[:len(ms)]
    assert (ms.log_time_ns[1:] > ms.log_time_ns[:-1]).all()
    assert (ms.cycle[1:] > ms.cycle[:-1]).all()
    assert ms.device_ids() == sorted(a * 10 + j for a in (1, 2, 3) for j in range(1, 7))
    # one sample per server cycle, unless a loaded machine makes the server skip some
    span = int(ms.cycle[-1] - ms.cycle[0] + 1)
    assert len(ms) >= 0.9 * span
    for name in ("ft6", "imu", "power"):
        assert abs(len(recording.streams[name]) - len(ms)) <= 2
    # the server's status every 0.1 s of the recording; a starved server process sends
    # a late one and skips the missed ones (on the shared machine: 9 in 2.3 s once)
    recorded_s = float(ms.log_time_ns[-1] - ms.log_time_ns[0]) / 1e9
    assert len(recording.server_status) >= max(2, int(0.3 * recorded_s / 0.1)), recorded_s
