"""Realtime emulator: in process on a virtual bus, and in ANOTHER process on a marmsim hub
(``python -m slave_emulators``), driven by an independent canopen master."""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass

import can
import canopen
import pytest
from emulatorkit import CONFIG, NODE_IDS, ROOT, RawMaster, abort_code, running_emulator, walk_402

pytestmark = pytest.mark.timeout(60)


def _write(raw: RawMaster, node: int, index: int, sub: int, fmt: str, value: object) -> None:
    size = struct.calcsize("<" + fmt)
    command = 0x23 | ((4 - size) << 2)
    request = struct.pack("<BHB", command, index, sub) + struct.pack("<" + fmt, value)
    response = raw.sdo(node, request)
    assert response is not None and abort_code(response) is None, (hex(index), response)


def _read(raw: RawMaster, node: int, index: int, sub: int, fmt: str) -> object:
    response = raw.sdo(node, struct.pack("<BHB", 0x40, index, sub))
    assert response is not None and abort_code(response) is None, (hex(index), response)
    return struct.unpack_from("<" + fmt, response, 4)[0]


def test_realtime_boots_all_nodes_and_runs_physics_without_sync() -> None:
    with running_emulator("realtime") as (emulator, raw, _):
        assert raw.wait_for(
            lambda frames: (
                {m.arbitration_id - 0x700 for m in frames if m.data == b"\x00"} >= set(NODE_IDS)
            ),
            timeout=2.0,
        )
        # joint 12 by SDO only: torque mode 0 Nm, enable, release the brake -> it falls
        _write(raw, 12, 0x2000, 0, "B", 0xCC)
        for controlword in (0x06, 0x07, 0x0F):
            _write(raw, 12, 0x6040, 0, "H", controlword)
        _write(raw, 12, 0x2006, 0, "B", 1)
        start = _read(raw, 12, 0x6064, 0, "i")
        t0 = emulator.physics.time_s
        time.sleep(0.5)
        assert emulator.physics.time_s - t0 > 0.3  # physics advances with the wall clock
        assert _read(raw, 12, 0x2007, 0, "B") == 1  # released
        moved = _read(raw, 12, 0x6064, 0, "i")
        assert isinstance(moved, int) and isinstance(start, int)
        assert abs(moved - start) > 50_000  # > 0.05 rad
        assert emulator.counters.syncs == 0
        # heartbeats from every node, by wall clock
        raw.clear()
        time.sleep(0.25)
        assert {m.arbitration_id - 0x700 for m in raw.frames() if m.arbitration_id > 0x700} >= set(
            NODE_IDS
        )


def test_master_loss_quick_stops_the_drive() -> None:
    with running_emulator("realtime") as (_, raw, _):
        raw.wait_count(0x710, 1)
        raw.nmt(0x01, 16)
        _write(raw, 16, 0x2000, 0, "B", 0x3B)
        for controlword in (0x06, 0x07, 0x0F):
            _write(raw, 16, 0x6040, 0, "H", controlword)
        _write(raw, 16, 0x2006, 0, "B", 1)
        for _ in range(50):  # a master that syncs ...
            raw.sync()
            time.sleep(0.004)
        assert _read(raw, 16, 0x6041, 0, "H") & 0x6F == 0x27  # type: ignore[operator]
        time.sleep(0.3)  # ... and then disappears
        statusword = _read(raw, 16, 0x6041, 0, "H")
        assert statusword & 0x6F == 0x07  # type: ignore[operator]  # QUICK STOP ACTIVE
        time.sleep(0.1)
        assert _read(raw, 16, 0x2007, 0, "B") == 2  # brake engaged


def _enable(raw: RawMaster, node: int) -> None:
    """Position mode, then the CiA 402 walk to OPERATION ENABLED, by SDO."""
    _write(raw, node, 0x2000, 0, "B", 0x3B)
    for controlword in (0x06, 0x07, 0x0F):
        _write(raw, node, 0x6040, 0, "H", controlword)


def test_a_lost_master_heartbeat_quick_stops_the_drive_although_sync_goes_on() -> None:
    """The heartbeat consumer 0x1016:1 (master 0x7F, 150 ms): while SYNC keeps coming,
    the master's heartbeat stops; the drive reacts per 0x6007 (quick stop, then the
    brake), and not before its consumer time."""
    with running_emulator("realtime") as (_, raw, _):
        raw.wait_count(0x710, 1)
        raw.nmt(0x01, 16)
        _write(raw, 16, 0x1016, 1, "I", (0x7F << 16) | 150)
        _enable(raw, 16)
        _write(raw, 16, 0x2006, 0, "B", 1)
        for i in range(50):  # a master that syncs and produces its heartbeat
            raw.sync()
            if i % 10 == 0 or i == 49:
                raw.send(0x77F, b"\x05")
                silent_from = time.monotonic()
            time.sleep(0.004)
        assert _read(raw, 16, 0x6041, 0, "H") & 0x6F == 0x27  # type: ignore[operator]
        states = []
        while time.monotonic() - silent_from < 0.6:  # SYNC goes on, no heartbeat
            raw.sync()
            time.sleep(0.004)
            if not states or time.monotonic() - states[-1][0] > 0.02:
                word = int(_read(raw, 16, 0x6041, 0, "H"))  # type: ignore[call-overload]
                states.append((time.monotonic(), word & 0x6F))
        stopped = [t - silent_from for t, w in states if w == 0x07]
        assert stopped, states  # QUICK STOP ACTIVE
        assert stopped[0] > 0.12, stopped[0]  # not before the consumer time (150 ms)
        time.sleep(0.1)
        assert _read(raw, 16, 0x2007, 0, "B") == 2  # brake engaged


def test_an_emulator_behind_its_own_input_does_not_lose_the_master() -> None:
    """The emulator's receive thread is held up 0.4 s (this process starved) while the
    master goes on with SYNC and its heartbeat: the frames wait in the bus queue, and
    the watchdogs (heartbeat consumer 150 ms, SYNC 100 ms) wait for them instead of
    deciding "master lost" on what the emulator has not read yet (a drive has a CPU of
    its own)."""
    with running_emulator("realtime") as (emulator, raw, _):
        raw.wait_count(0x710, 1)
        raw.nmt(0x01, 16)
        _write(raw, 16, 0x1016, 1, "I", (0x7F << 16) | 150)
        _enable(raw, 16)
        _write(raw, 16, 0x2006, 0, "B", 1)

        def master(seconds: float) -> None:
            end = time.monotonic() + seconds
            i = 0
            while time.monotonic() < end:
                raw.sync()
                if i % 10 == 0:
                    raw.send(0x77F, b"\x05")
                i += 1
                time.sleep(0.004)

        master(0.2)
        assert _read(raw, 16, 0x6041, 0, "H") & 0x6F == 0x27  # type: ignore[operator]
        bus = emulator.bus
        receive = bus.recv
        held = threading.Event()
        held.set()

        def held_up_recv(timeout: float | None = None) -> can.Message | None:
            while held.is_set():
                time.sleep(0.005)
            return receive(timeout)

        bus.recv = held_up_recv  # type: ignore[method-assign]
        try:
            master(0.4)  # queued, unread: 100 SYNCs, 10 heartbeats
            assert bus.queue.qsize() > 50  # type: ignore[attr-defined]
            steps = emulator.counters.physics_steps
            held.clear()
            master(0.2)
        finally:
            held.clear()
            bus.recv = receive  # type: ignore[method-assign]
        assert emulator.counters.physics_steps > steps  # the physics went on meanwhile
        assert _read(raw, 16, 0x6041, 0, "H") & 0x6F == 0x27  # type: ignore[operator]
        assert _read(raw, 16, 0x2007, 0, "B") == 1  # brake still released


def test_without_a_heard_producer_the_consumer_watches_nothing() -> None:
    with running_emulator("realtime") as (_, raw, _):
        raw.wait_count(0x710, 1)
        raw.nmt(0x01, 16)
        _write(raw, 16, 0x1016, 1, "I", (0x7F << 16) | 50)
        _enable(raw, 16)
        for _ in range(60):  # SYNC only: no heartbeat of 0x7F ever
            raw.sync()
            time.sleep(0.004)
        assert _read(raw, 16, 0x6041, 0, "H") & 0x6F == 0x27  # type: ignore[operator]


def test_realtime_sync_answer_in_process() -> None:
    with running_emulator("realtime") as (emulator, raw, _):
        raw.wait_count(0x70B, 1)
        raw.nmt(0x01, 0)
        deadline = time.monotonic()
        for _ in range(500):
            deadline += 0.002
            raw.sync()
            time.sleep(max(0.0, deadline - time.monotonic()))
        raw.wait_for(lambda f: sum(1 for m in f if m.arbitration_id == 0x1A9) >= 500, 10)
        stats = emulator.counters.sync_response_percentiles()
    print("realtime in-process SYNC -> 23 TPDOs (virtual bus, master in the same process):", stats)
    assert stats["p50_us"] < 1000


# ---------------------------------------------------------------------------- marmsim process
@dataclass
class EmulatorProcess:
    process: subprocess.Popen[str]
    channel: str
    lines: list[str]
    lock: threading.Lock

    def command(self, line: str, timeout: float = 5.0) -> str:
        """Send a stdin command and wait for its reply line."""
        with self.lock:
            before = len(self.lines)
        assert self.process.stdin is not None
        self.process.stdin.write(line + "\n")
        self.process.stdin.flush()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if len(self.lines) > before:
                    return self.lines[before]
            time.sleep(0.01)
        raise AssertionError(f"no reply to {line!r}")


@pytest.fixture
def emulator_process(tmp_path: object) -> Iterator[EmulatorProcess]:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    process = subprocess.Popen(
        [sys.executable, "-m", "slave_emulators", "--config", str(CONFIG), "--port", "0"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=str(ROOT),
    )
    assert process.stdout is not None
    ready = process.stdout.readline()  # blocks until the ready line (or the process dies)
    if not ready.startswith("marmsim ready:"):
        process.kill()
        errors = process.stderr.read() if process.stderr else ""
        raise AssertionError(f"no ready line: {ready!r} {errors}")
    fields = dict(part.split("=", 1) for part in ready.split(":", 1)[1].split())
    assert fields["interface"] == "marmsim" and fields["fd"] == "True"
    lines: list[str] = []
    lock = threading.Lock()

    def pump() -> None:
        assert process.stdout is not None
        for line in process.stdout:
            with lock:
                lines.append(line.strip())

    threading.Thread(target=pump, daemon=True).start()
    handle = EmulatorProcess(process, fields["channel"], lines, lock)
    try:
        yield handle
    finally:
        process.send_signal(signal.SIGTERM)
        try:
            assert process.wait(10) == 0
        finally:
            if process.poll() is None:
                process.kill()


def test_basenode402_walk_over_marmsim_in_another_process(
        emulator_process: EmulatorProcess) -> None:
    bus = can.Bus(interface="marmsim", channel=emulator_process.channel, fd=True)
    network = canopen.Network(bus)
    network.connect()
    try:
        seen = walk_402(
            network,
            12,
            inject_fault=lambda: _ok(emulator_process.command("encoder_fault 12 1")),
            clear_fault=lambda: _ok(emulator_process.command("encoder_fault 12 0")),
            sync_period_s=0.004,
        )
        node = network[12]
        assert node.sdo.upload(0x1008, 0) == b"MARM joint drive"
        assert node.sdo[0x1018][4].raw == 0x4D00000C
    finally:
        network.disconnect()
    assert seen == [
        "SWITCH ON DISABLED",
        "READY TO SWITCH ON",
        "SWITCHED ON",
        "OPERATION ENABLED",
        "FAULT",
        "OPERATION ENABLED",
        "SWITCH ON DISABLED",
    ]


def _ok(reply: str) -> None:
    assert reply.startswith("ok"), reply


def test_marmsim_emulator_boots_heartbeats_and_answers_sync_at_500_hz(
    emulator_process: EmulatorProcess,
) -> None:
    bus = can.Bus(interface="marmsim", channel=emulator_process.channel, fd=True)
    raw = RawMaster(bus)
    try:
        time.sleep(0.3)
        assert {m.arbitration_id - 0x700 for m in raw.frames() if m.arbitration_id > 0x700} >= set(
            NODE_IDS
        )
        raw.clear()
        raw.nmt(0x81, 0)  # reset node, all: 23 boot-ups
        assert raw.wait_for(
            lambda f: {m.arbitration_id - 0x700 for m in f if m.data == b"\x00"} >= set(NODE_IDS),
            2.0,
        )
        raw.nmt(0x01, 0)
        time.sleep(0.05)
        round_trips = []
        deadline = time.monotonic()
        for _ in range(1000):  # 2 s at 500 Hz
            deadline += 0.002
            count = len(raw.by_cob(0x1A9))
            sent = time.perf_counter()
            raw.sync()

            def answered(frames: list[can.Message], before: int = count) -> bool:
                return sum(1 for m in frames if m.arbitration_id == 0x1A9) > before

            if raw.wait_for(answered, 0.05):
                round_trips.append(time.perf_counter() - sent)
            time.sleep(max(0.0, deadline - time.monotonic()))
        assert len(round_trips) >= 990
        tpdos = {m.arbitration_id for m in raw.frames() if 0x180 < m.arbitration_id < 0x200}
        assert len(tpdos) == 23
        stats = json.loads(emulator_process.command("stats").split(" ", 1)[1])
    finally:
        raw.close()
        bus.shutdown()
    round_trips.sort()
    rtt = {
        "p50_us": round_trips[len(round_trips) // 2] * 1e6,
        "p99_us": round_trips[int(len(round_trips) * 0.99)] * 1e6,
    }
    print(
        "marmsim emulator in its own process:",
        stats["sync_response"],
        "late steps",
        stats["late_steps"],
        "master-side SYNC -> last TPDO round trip:",
        rtt,
    )
    assert stats["tpdos_sent"] >= 1000 * 23
    assert stats["sync_response"]["p50_us"] < 1000
