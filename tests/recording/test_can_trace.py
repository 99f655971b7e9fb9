"""CanTraceRecorder: SYNC/PDO traffic (classic and FD 64-byte) in BLF, ASC and LOG, read
back with python-can; a network tap; drops; the writer process survives its parent."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from collections import Counter
from pathlib import Path

import can
import pytest

from marmctl.recording import RecordingError
from marmctl.recording.can_trace import CanTraceRecorder, read_can_trace

pytestmark = pytest.mark.timeout(60)

NODES = (11, 12, 13, 14, 15, 16)
CYCLES = 200


def cycle_frames(cycle: int, t: float) -> list[tuple[can.Message, bool]]:
    """One cycle of the master: SYNC (sent), an FD RPDO per node (sent, 64 bytes), an FD
    TPDO per node (received, 64 bytes), a classic TPDO (received, 8 bytes), a heartbeat."""
    frames = [(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False), False)]
    for n in NODES:
        frames.append((can.Message(arbitration_id=0x200 + n, is_fd=True, bitrate_switch=True,
                                   is_extended_id=False,
                                   data=bytes([cycle & 0xFF, n]) + bytes(62)), False))
    for n in NODES:
        frames.append((can.Message(timestamp=t + 0.0002, arbitration_id=0x180 + n, is_fd=True,
                                   bitrate_switch=True, is_extended_id=False,
                                   data=bytes([n, cycle & 0xFF]) * 32), True))
    frames.append((can.Message(timestamp=t + 0.0003, arbitration_id=0x28B, data=bytes(range(8)),
                               is_extended_id=False), True))
    if cycle % 50 == 0:
        frames.append((can.Message(timestamp=t + 0.0004, arbitration_id=0x70B, data=b"\x05",
                                   is_extended_id=False), True))
    return frames


def feed(rec: CanTraceRecorder) -> list[tuple[can.Message, bool]]:
    """Feed CYCLES cycles; the sent frames are reused and rewritten in place (as the
    cyclic loop does), so the recorder must copy them."""
    fed: list[tuple[can.Message, bool]] = []
    rpdo = {n: can.Message(arbitration_id=0x200 + n, is_fd=True, bitrate_switch=True,
                           is_extended_id=False, data=bytearray(64)) for n in NODES}
    t0 = time.time()
    for c in range(CYCLES):
        t = t0 + c * 0.002
        for msg, rx in cycle_frames(c, t):
            if rx:
                rec.on_frame(msg)
            elif msg.arbitration_id == 0x80:
                rec.on_sent(msg)
            else:
                reused = rpdo[msg.arbitration_id - 0x200]
                reused.data[:] = msg.data
                rec.on_sent(reused)
            fed.append((msg, rx))
    return fed


@pytest.mark.parametrize("writer", ["process", "thread"])
@pytest.mark.parametrize("suffix", [".blf", ".asc", ".log"])
def test_sync_and_pdo_traffic_reads_back_with_python_can(tmp_path: Path, suffix: str,
                                                         writer: str) -> None:
    path = tmp_path / f"trace{suffix}"
    with CanTraceRecorder(path, writer=writer) as rec:  # type: ignore[arg-type]
        fed = feed(rec)
    stats = rec.stats()
    assert stats.dropped == 0 and stats.error is None
    assert stats.written == len(fed) == stats.received + stats.sent
    back = list(can.LogReader(str(path)))  # python-can's own reader
    assert len(back) == len(fed)
    syncs = [m for m in back if m.arbitration_id == 0x80]
    assert len(syncs) == CYCLES and all(m.dlc == 0 and not m.is_rx for m in syncs)
    for (want, rx), got in zip(fed, back, strict=True):
        assert got.arbitration_id == want.arbitration_id
        assert bytes(got.data) == bytes(want.data)  # the data at the time it was sent
        assert got.is_fd == want.is_fd
        assert got.is_rx == rx
        if want.is_fd:
            assert got.bitrate_switch
    rpdos = [m for m in back if 0x200 < m.arbitration_id < 0x280]
    assert len(rpdos) == CYCLES * len(NODES) and all(len(m.data) == 64 for m in rpdos)
    assert [m.data[0] for m in rpdos[::len(NODES)]] == [c & 0xFF for c in range(CYCLES)]
    times = [m.timestamp for m in back]
    assert times[-1] - times[0] == pytest.approx((CYCLES - 1) * 0.002, abs=0.05)


def test_a_master_network_tap_records_what_the_bus_delivers(tmp_path: Path) -> None:
    from marmctl.master.network import MasterNetwork

    channel = f"trace-{os.getpid()}"
    master_bus = can.Bus(interface="virtual", channel=channel)
    slave_bus = can.Bus(interface="virtual", channel=channel)
    network = MasterNetwork(master_bus, fd=True)
    network.start()
    path = tmp_path / "tap.blf"
    try:
        with CanTraceRecorder(path, writer="thread") as rec:
            rec.attach(network)
            for i in range(50):
                network.send_message(0x80, b"")  # SYNC: recorded through add_tx_tap
                slave_bus.send(can.Message(arbitration_id=0x18B, is_fd=True,
                                           is_extended_id=False, data=bytes([i]) * 64))
            deadline = time.monotonic() + 5
            while rec.stats().received < 50 and time.monotonic() < deadline:
                time.sleep(0.01)
            rec.detach(network)
            network.send_message(0x80, b"")  # detached: not recorded
    finally:
        network.disconnect()
        master_bus.shutdown()
        slave_bus.shutdown()
    frames, problem = read_can_trace(path)
    assert problem is None
    tpdos = [m for m in frames if m.arbitration_id == 0x18B]
    assert [m.data[0] for m in tpdos] == list(range(50)) and all(m.is_rx for m in tpdos)
    assert sum(m.arbitration_id == 0x80 and not m.is_rx for m in frames) == 50


def test_a_full_queue_drops_and_counts_without_blocking(tmp_path: Path) -> None:
    rec = CanTraceRecorder(tmp_path / "small.asc", writer="thread", queue_size=10)
    msg = can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False)
    t = time.perf_counter()
    results = [rec.on_frame(msg) for _ in range(5000)]
    elapsed = time.perf_counter() - t
    stats = rec.close()
    assert not all(results) and stats.dropped == results.count(False) > 0
    assert stats.written == results.count(True) == stats.received
    assert elapsed < 0.5  # ~1 µs per call, never waiting for the writer
    frames, _ = read_can_trace(tmp_path / "small.asc")
    assert len(frames) == stats.written


PARENT = textwrap.dedent("""
    import sys, time, can
    from marmctl.recording.can_trace import CanTraceRecorder
    rec = CanTraceRecorder(sys.argv[1], flush_interval_s=0.1)
    for i in range(100):
        rec.on_sent(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        rec.on_frame(can.Message(timestamp=time.time(), arbitration_id=0x18B, is_fd=True,
                                 is_extended_id=False, data=bytes([i]) * 64))
    time.sleep(0.5)  # the writer thread hands the frames to the writer process
    print("fed", flush=True)
    time.sleep(60)
""")


def test_the_trace_is_closed_properly_when_the_server_is_killed(tmp_path: Path) -> None:
    """kill -9 of the process that records: its writer process sees the pipe close, writes
    what it got and closes the BLF (header and all)."""
    path = tmp_path / "killed.blf"
    proc = subprocess.Popen([sys.executable, "-c", PARENT, str(path)], stdout=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "fed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    deadline = time.monotonic() + 10
    frames: list[can.Message] = []
    while time.monotonic() < deadline:  # the orphaned writer finishes on its own
        frames, problem = read_can_trace(path)
        if len(frames) == 200 and problem is None and can.BLFReader(str(path)).object_count:
            break
        time.sleep(0.1)
    assert len(frames) == 200
    assert can.BLFReader(str(path)).object_count == 200  # the header was written: closed
    assert [m.data[0] for m in frames if m.arbitration_id == 0x18B] == list(range(100))


def test_bad_arguments_and_a_writer_that_cannot_start(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"\.blf"):
        CanTraceRecorder(tmp_path / "x.mcap")
    with pytest.raises(ValueError, match="writer"):
        CanTraceRecorder(tmp_path / "x.blf", writer="fork")  # type: ignore[arg-type]
    with pytest.raises(RecordingError, match="did not start"):
        CanTraceRecorder(tmp_path / "no" / "such" / "dir" / "x.blf")
    with pytest.raises(OSError):
        CanTraceRecorder(tmp_path / "no" / "such" / "dir" / "x.blf", writer="thread")


def test_the_real_servers_bus_traffic_in_a_blf_trace(tmp_path: Path) -> None:
    """The emulated MARM behind the real server: a sniffer on its (virtual) bus feeds the
    recorder; the trace read back holds SYNC, the RPDO and TPDO of every drive (FD) and
    the heartbeats."""
    core = pytest.importorskip("marmctl.server.core")
    import threading

    from marmctl.config import load_robot_config

    root = Path(__file__).resolve().parents[2]
    srv = core.MarmServer(load_robot_config(root / "configs" / "marm.yaml"), sim=True,
                          port=0, switch_interval_s=0.0005, comm_break_threshold_s=0.05)
    path = tmp_path / "server.blf"
    with srv:
        sniffer = can.Bus(interface="marmlocal", channel=srv.sim_channel, fd=True)
        rec = CanTraceRecorder(path)
        stop = threading.Event()
        seen: Counter[int] = Counter()

        def sniff() -> None:
            while not stop.is_set():
                msg = sniffer.recv(0.05)
                if msg is not None:
                    seen[msg.arbitration_id] += 1
                    rec.on_frame(msg)

        thread = threading.Thread(target=sniff, daemon=True)
        thread.start()
        time.sleep(1.0)
        stop.set()
        thread.join(5)
        sniffer.shutdown()
        stats = rec.close()
    assert stats.dropped == 0 and stats.written == stats.received
    frames = list(can.LogReader(str(path)))
    assert len(frames) == stats.written
    assert Counter(m.arbitration_id for m in frames) == seen  # every frame the bus carried
    syncs = seen[0x80]
    assert syncs > 50
    drives = [a * 10 + j for a in (1, 2, 3) for j in range(1, 7)]
    for node in drives:
        rpdo = [m for m in frames if m.arbitration_id == 0x200 + node]
        tpdo = [m for m in frames if m.arbitration_id == 0x180 + node]
        # one RPDO per SYNC from the master; a TPDO per SYNC from the (emulated) drive
        # unless a loaded machine makes the emulator miss cycles
        assert abs(len(rpdo) - syncs) <= 2 and len(tpdo) > syncs // 2, node
        assert all(m.is_fd for m in rpdo + tpdo)
        assert any(m.arbitration_id == 0x700 + node for m in frames)  # heartbeat
    times = [m.timestamp for m in frames]
    assert 0.5 < times[-1] - times[0] < 10.0  # about the second recorded (a loaded machine
    # delays the sniffer, not the senders' timestamps)


def test_server_can_trace_option_records_both_directions_from_discovery_on(
        tmp_path: Path) -> None:
    """``MarmServer(can_trace=...)`` (``marmctl server --can-trace``): the master's own
    frames are Tx (SYNC, RPDOs, SDO requests, NMT), the nodes' frames Rx (TPDOs, SDO
    answers, heartbeats, boot-ups), from discovery until close."""
    core = pytest.importorskip("marmctl.server.core")
    from marmctl.config import load_robot_config

    root = Path(__file__).resolve().parents[2]
    path = tmp_path / "server.log"
    srv = core.MarmServer(load_robot_config(root / "configs" / "marm.yaml"), sim=True,
                          port=0, switch_interval_s=0.0005, can_trace=path)
    with srv:
        assert srv.can_trace is not None
        time.sleep(0.5)
    stats = srv.can_trace_stats
    assert stats is not None and stats.error is None and stats.dropped == 0
    frames, problem = read_can_trace(path)
    assert problem is None and len(frames) == stats.written == stats.received + stats.sent
    tx = Counter(m.arbitration_id for m in frames if not m.is_rx)
    rx = Counter(m.arbitration_id for m in frames if m.is_rx)
    drives = [a * 10 + j for a in (1, 2, 3) for j in range(1, 7)]
    assert tx[0x80] > 20 and tx[0x000] >= 1  # SYNCs at the idle period, NMT start
    for node in drives:
        assert tx[0x600 + node] >= 2 and rx[0x580 + node] >= 2, node  # discovery's SDOs
        assert tx[0x200 + node] >= tx[0x80] - 2, node  # an RPDO after every SYNC
        assert rx[0x180 + node] > tx[0x80] // 2, node  # its TPDOs
        assert rx[0x700 + node] >= 1, node  # heartbeats
    assert not any(0x180 < a < 0x200 for a in tx)  # nothing of the nodes' as Tx
    sent_times = [m.timestamp for m in frames if m.arbitration_id == 0x80]
    assert sent_times == sorted(sent_times)


def test_server_refuses_a_can_trace_it_cannot_write(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from marmctl.cli.app import cli

    result = CliRunner().invoke(cli, ["server", "--sim", "--port", "0",
                                       "--can-trace", str(tmp_path / "trace.txt")])
    assert result.exit_code == 2, result.output
    assert "--can-trace" in result.output and ".blf" in result.output
    assert not (tmp_path / "trace.txt").exists()
