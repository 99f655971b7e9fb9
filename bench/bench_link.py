"""Benchmark of the client/server link (prints figures, never asserts).

* **ping**: PING round trips against ``marmctl server --sim`` in a subprocess (a
  synchronous client on ClientSession, one request at a time, connected, no telemetry),
  and, in the same run and with the same client loop, against a bare msgpack UDP echo in
  a subprocess: p50/p99. The client loop and the echo run SCHED_FIFO when permitted, as
  the server's receive thread does.
* **ping, emulator elsewhere**: the same pings against the server of the rig below (the
  emulator in its own process), to separate the server from the embedded emulator.
* **comm-break reaction**: the realtime emulator in its own process
  (``python -m slave_emulators``), ``marmctl server --bus marmsim:...`` in another, a
  :class:`~marmctl.testing.bus_recorder.BusRecorder` here on the same marmsim bus and a
  MarmClient. The client streams references at 250 Hz and stops; the figure is the time
  from its last reference to the RPDO that carries ``brake_command`` = engage for every
  drive, as seen on the bus (and, next to it, to the TPDO where every drive's brake
  status reads ENGAGED). ``MARM_BENCH_LINK_TRIALS``
  trials (default 5); the key is the worst.
* **500 Hz end-to-end loop** on the same rig for ``MARM_BENCH_LINK_SECONDS`` (default 30)
  s: a MarmClient feeds the 18 motors at 500 Hz and receives all four telemetry streams;
  server CPU % of one core (``/proc/PID/stat`` of the server process and its children:
  the link and the realtime process, also apart), cycle jitter p99
  (the server status figure ``cycle_jitter_p99_s``, last 8192 cycles), telemetry gaps %
  (MOTOR_STATUS messages missing against one per period of the run).
* **the band's edge**: a MarmClient at 2.0 ms with the default Rate against ``marmctl
  server --sim`` for ``MARM_BENCH_EDGE_SECONDS`` (default 600): ``link.edge_rate_trips``,
  ``link.edge_safety_events`` (target 0), the rolling mean's range.
* **an observer next to the controller**: the same 500 Hz loop for
  ``MARM_BENCH_OBSERVER_SECONDS`` (default 17: more than the server's 8192-cycle jitter
  window) without, then with a read-only MarmClient observer receiving the streams: cycle
  jitter p99, safety events, server CPU and the controller's telemetry gaps side by side.

Keys: ``link.ping_p50_us``, ``link.ping_p99_us``, ``link.bare_echo_p99_us``,
``link.comm_break_reaction_ms``, ``link.server_cpu_pct``, ``link.cycle_jitter_p99_us``,
``link.telemetry_gap_pct``, ``link.observer_cycle_jitter_p99_us`` next to
``link.no_observer_cycle_jitter_p99_us``, ``link.observer_safety_events`` (and a few more
``link.*`` details). Targets (the issue): ping
p99 <= 500 us and <= 2x the bare echo; reaction <= period + threshold + 2 periods; server
<= 50 % of a core; <= 0.1 % telemetry gaps.
"""

from __future__ import annotations

import contextlib
import os
import re
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from marmctl.config import load_robot_config
from marmctl.control.safe_stop import safe_stop
from marmctl.control.supervisor import ChildProcess
from marmctl.master import try_realtime_scheduling
from marmctl.protocol.messages import BrakeStatus
from marmctl.server.robot import BRAKE_ENGAGE
from marmctl.sim_process import SimProcess
from marmctl.testing.bus_recorder import BusRecorder

ROOT = Path(__file__).resolve().parent.parent
CONFIG_PATH = ROOT / "configs" / "marm.yaml"
SECONDS = float(os.environ.get("MARM_BENCH_LINK_SECONDS", "30"))
PINGS = int(os.environ.get("MARM_BENCH_PINGS", "3000"))
TRIALS = int(os.environ.get("MARM_BENCH_LINK_TRIALS", "5"))
#: each of the two stretches of the observer figure (> 8192 cycles at 500 Hz: the server's
#: jitter window then holds that stretch only)
OBSERVER_SECONDS = float(os.environ.get("MARM_BENCH_OBSERVER_SECONDS", "17"))
#: the 500 Hz MarmClient run at the rate band's edge (0: skipped)
EDGE_SECONDS = float(os.environ.get("MARM_BENCH_EDGE_SECONDS", "600"))
IDS = (11, 12, 13, 14, 15, 16, 21, 22, 23, 24, 25, 26, 31, 32, 33, 34, 35, 36)
REACTION_PERIOD_S = 0.004
THRESHOLD_S = 0.010
LOOP_PERIOD_S = 0.002

_ECHO = """
import socket, sys, msgpack
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("127.0.0.1", 0))
print(s.getsockname()[1], flush=True)
while True:
    data, peer = s.recvfrom(65536)
    s.sendto(msgpack.packb(msgpack.unpackb(data)), peer)
"""


def _pct(values: list[float], p: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(p * (len(ordered) - 1)))] if ordered else 0.0


def _own_cpu_s(pid: int) -> float:
    """utime + stime of one process (s; 0 once it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _children(pid: int) -> list[int]:
    """The live children of a process (``marmctl server``: its realtime process)."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                    found.append(int(entry))
        except (OSError, ValueError, IndexError):
            continue
    return found


def _cpu_split_s(pid: int) -> tuple[float, float]:
    """(the process's own CPU s, its children's): ``marmctl server`` is the link process
    and its realtime child."""
    return _own_cpu_s(pid), sum(_own_cpu_s(c) for c in _children(pid))


def _cpu_s(pid: int) -> float:
    """utime + stime of a process and its children (s): both server processes."""
    own, children = _cpu_split_s(pid)
    return own + children


def normal_scheduling() -> None:
    """The calling thread back to SCHED_OTHER (after ``try_realtime_scheduling``)."""
    with contextlib.suppress(AttributeError, OSError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


_LISTENING = re.compile(r"listening on udp://([^:\s]+):(\d+)")


@contextlib.contextmanager
def server_process(*args: str) -> Iterator[tuple[ChildProcess, tuple[str, int]]]:
    """``marmctl server --port 0 ARGS`` in its own process: (process, address)."""
    cmd = [sys.executable, "-c", "import sys; from marmctl.cli import main; sys.exit(main())",
           "server", "--port", "0", *args]
    child = ChildProcess(cmd, stderr="stdout", log_lines=200, cwd=ROOT)
    child.start()
    try:
        match = child.wait_for_line(_LISTENING, 60.0, "marmctl server")
        yield child, (match.group(1), int(match.group(2)))
    finally:
        child.stop(10.0)


# --- ping ------------------------------------------------------------------------------


def _rtts_marmctl(address: tuple[str, int], count: int) -> list[float]:
    from marmctl.protocol.messages import Disconnect, Ping
    from marmctl.protocol.session import ClientSession, CommandFailed, ReplyReceived

    session = ClientSession(client_name="bench-link")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.settimeout(1.0)
    sock.connect(address)

    def call(sent: Any) -> float:
        t0 = time.perf_counter()
        sock.send(sent.data)
        while True:
            data = sock.recv(65536)
            for event in session.receive(data, time.monotonic()):
                if isinstance(event, (ReplyReceived, CommandFailed)) and event.seq == sent.seq:
                    if isinstance(event, CommandFailed):
                        raise RuntimeError(f"{event.cmd.name}: {event.error}")
                    return time.perf_counter() - t0

    try:
        call(session.connect(0.004, time.monotonic()))
        for _ in range(200):  # warm-up
            call(session.request(Ping(), time.monotonic()))
        rtts = [call(session.request(Ping(), time.monotonic())) for _ in range(count)]
        call(session.request(Disconnect(), time.monotonic()))
        return rtts
    finally:
        sock.close()


def _rtts_echo(count: int) -> list[float]:
    def fifo() -> None:  # as the server's receive thread: SCHED_FIFO 40 when permitted
        try_realtime_scheduling(40)

    proc = subprocess.Popen([sys.executable, "-c", _ECHO], stdout=subprocess.PIPE, text=True,
                            preexec_fn=fifo)
    try:
        assert proc.stdout is not None
        port = int(proc.stdout.readline())
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.settimeout(1.0)
        sock.connect(("127.0.0.1", port))
        rtts = []
        for i in range(200 + count):
            payload = msgpack.packb([1, 0x04, i + 1, time.monotonic(), 12345, {}, b""])
            t0 = time.perf_counter()
            sock.send(payload)
            msgpack.unpackb(sock.recv(65536))
            if i >= 200:
                rtts.append(time.perf_counter() - t0)
        sock.close()
        return rtts
    finally:
        proc.terminate()
        proc.wait(5)


def run_ping(results: dict[str, Any]) -> None:
    fifo = try_realtime_scheduling(30)  # the client loop, the same for both measurements
    try:
        with server_process("--sim") as (_proc, address):
            ours = _rtts_marmctl(address, PINGS)
        bare = _rtts_echo(PINGS)
    finally:
        if fifo:
            normal_scheduling()
    figures = {
        "link.ping_p50_us": _pct(ours, 0.5) * 1e6,
        "link.ping_p99_us": _pct(ours, 0.99) * 1e6,
        "link.ping_max_us": max(ours) * 1e6,
        "link.bare_echo_p50_us": _pct(bare, 0.5) * 1e6,
        "link.bare_echo_p99_us": _pct(bare, 0.99) * 1e6,
    }
    results.update(figures)
    ratio = figures["link.ping_p99_us"] / max(figures["link.bare_echo_p99_us"], 1e-9)
    print(f"   ping vs marmctl server --sim ({PINGS} pings): p50 "
          f"{figures['link.ping_p50_us']:.0f} us, p99 {figures['link.ping_p99_us']:.0f} us "
          f"(target <= 500 us and <= 2x bare)")
    print(f"   bare msgpack UDP echo:                p50 "
          f"{figures['link.bare_echo_p50_us']:.0f} us, p99 "
          f"{figures['link.bare_echo_p99_us']:.0f} us  -> ping p99 / bare p99 = {ratio:.2f}")


# --- the marmsim rig -------------------------------------------------------------------


def _feed(client: Any, period_s: float, seconds: float, q0: dict[int, float],
          restart: Any = None) -> float:
    """MULTI_REF at ``period_s`` for ``seconds`` (MarmClient's Rate); the last send time.

    The default Rate (a late loop catches up; the server's rate check judges a window by
    its least-squares period too, so a catch-up burst does not trip it at 2.0 ms). After
    a safety stop, ``restart()`` (if given) starts the motors again and returns the
    measured positions, from which feeding goes on (the server refuses a first reference
    far from them).
    """
    from marmctl.client import Rate
    from marmctl.errors import SafetyStop

    rate = Rate(period_s)
    end = time.monotonic() + seconds
    last = time.time()
    while time.monotonic() < end:
        try:
            client.feed_motors(q0)
        except SafetyStop:
            if restart is None:
                raise
            q0 = restart()
            rate.reset()
            continue
        last = time.time()
        rate.sleep()
    return last


def run_rig(results: dict[str, Any]) -> None:
    from marmctl.client import MarmClient
    from marmctl.errors import SafetyStop
    from marmctl.protocol.messages import ControlMode, MessageType, RefFlag
    from marmctl.protocol.states import ClientState

    with SimProcess(CONFIG_PATH) as emulator, server_process(
            "--bus", emulator.bus_spec) as (proc, (host, port)):
        fifo = try_realtime_scheduling(30)  # the client threads inherit it
        # the same pings against a server whose emulator runs in another process, before
        # the recorder joins: it handles every frame of the bus in this process, and the
        # ping loop waiting for the interpreter lock behind it doubled the p99 (327 ->
        # 627-659 us, measured side by side)
        rtts = _rtts_marmctl((host, port), PINGS)
        results["link.ping_marmsim_p50_us"] = _pct(rtts, 0.5) * 1e6
        results["link.ping_marmsim_p99_us"] = _pct(rtts, 0.99) * 1e6
        print(f"   ping vs marmctl server --bus marmsim (emulator in its own process): "
              f"p50 {results['link.ping_marmsim_p50_us']:.0f} us, p99 "
              f"{results['link.ping_marmsim_p99_us']:.0f} us")
        if fifo:
            normal_scheduling()  # the recorder's thread is not the client's: no FIFO
        recorder = BusRecorder(emulator.join(reconnect=False), load_robot_config(CONFIG_PATH))
        fifo = try_realtime_scheduling(30)
        try:
            client = MarmClient(host, port, period_s=REACTION_PERIOD_S,
                                client_name="bench-link")
            safety: list[Any] = []
            client.register_handler(MessageType.SAFETY_EVENT,
                                    lambda ev: safety.append(ev.event))
            client.connect()
            client.retrieve_slave_info()
            motors = dict.fromkeys(IDS, ControlMode.POSITION)
            # --- comm-break reaction
            commands, engaged = [], []
            for _ in range(TRIALS):
                safety.clear()
                client.start_motors(motors)
                client.release_brakes()
                status = client.motor_status()
                assert status is not None
                q0 = {int(r["motor_id"]): float(r["link_position_rad"])
                      for r in status.records}
                try:
                    last = _feed(client, REACTION_PERIOD_S, 0.4, q0)
                except SafetyStop as exc:  # a stall of this machine, not the measurement
                    print(f"   comm break trial disturbed: {exc}")
                    time.sleep(0.2)
                    continue
                t_cmd = recorder.poll_all("rpdo", lambda f: f.brake == BRAKE_ENGAGE, last, 2.0)
                t_eng = recorder.poll_all("tpdo", lambda f: f.brake_status == BrakeStatus.ENGAGED,
                                          last, 2.0)
                if t_cmd is None or t_eng is None or not safety:
                    print(f"   comm break trial: no reaction seen (events {safety})")
                    continue
                commands.append((t_cmd - last) * 1e3)
                engaged.append((t_eng - last) * 1e3)
                time.sleep(0.2)
            bound = (REACTION_PERIOD_S + THRESHOLD_S + 2 * REACTION_PERIOD_S) * 1e3
            if commands:
                results["link.comm_break_reaction_ms"] = max(commands)
                results["link.comm_break_reaction_p50_ms"] = float(np.median(commands))
                results["link.comm_break_brakes_engaged_ms"] = max(engaged)
                print(f"   comm break at {1 / REACTION_PERIOD_S:.0f} Hz, threshold "
                      f"{THRESHOLD_S * 1e3:.0f} ms, {len(commands)} trials: last reference "
                      f"-> RPDO brake engage on all drives {min(commands):.1f}..."
                      f"{max(commands):.1f} ms (target <= {bound:.1f} ms); -> brake status "
                      f"ENGAGED {min(engaged):.1f}...{max(engaged):.1f} ms (40 ms engage "
                      "time included)")
            # --- the 500 Hz loop
            client.set_period(LOOP_PERIOD_S)
            client.start_motors(motors)
            client.release_brakes()

            def measured() -> dict[int, float]:
                status = client.motor_status()
                assert status is not None
                return {int(r["motor_id"]): float(r["link_position_rad"])
                        for r in status.records}

            home = {"q": measured()}  # where the references hold (again after a restart)
            counts: dict[MessageType, list[int]] = {t: [] for t in (
                MessageType.MOTOR_STATUS, MessageType.FT6_STATUS, MessageType.IMU_STATUS,
                MessageType.POWER_STATUS)}

            def count(ev: Any) -> None:
                counts[ev.body.MSG_TYPE].append(ev.body.cycle)

            for t in counts:
                client.register_handler(t, count)
            restarts: list[float] = []

            def restart() -> dict[int, float]:  # a safety stop (counted): start again
                restarts.append(time.monotonic())
                deadline = time.monotonic() + 2.0  # the next status brings the client to
                while client.state != ClientState.MOTORS_STOPPED:  # MOTORS_STOPPED
                    if time.monotonic() > deadline:
                        raise RuntimeError(f"client state {client.state.name} after a stop")
                    time.sleep(0.01)
                client.start_motors(motors)
                client.release_brakes()
                home["q"] = measured()
                return home["q"]

            _feed(client, LOOP_PERIOD_S, 1.0, home["q"], restart)  # warm-up

            def segment(seconds: float) -> dict[str, float]:
                """Feed for ``seconds``; the figures of that stretch."""
                safety.clear()
                restarts.clear()
                for c in counts.values():
                    c.clear()
                first = client.server_status()
                (link0, rt0), wall0 = _cpu_split_s(proc.pid), time.monotonic()
                _feed(client, LOOP_PERIOD_S, seconds, home["q"], restart)
                (link1, rt1), wall1 = _cpu_split_s(proc.pid), time.monotonic()
                cpu0, cpu1 = link0 + rt0, link1 + rt1
                client.feed_motors(home["q"], RefFlag.LAST_REF)  # no comm break while we look
                time.sleep(0.15)  # the status of the last cycles
                last_status = client.server_status()
                elapsed = wall1 - wall0
                expected = elapsed / LOOP_PERIOD_S
                motor = counts[MessageType.MOTOR_STATUS]
                span = (max(motor) - min(motor) + 1) if motor else 0
                return {
                    "elapsed_s": elapsed,
                    "cpu_pct": 100.0 * (cpu1 - cpu0) / elapsed,
                    "link_cpu_pct": 100.0 * (link1 - link0) / elapsed,
                    "realtime_cpu_pct": 100.0 * (rt1 - rt0) / elapsed,
                    "jitter_p99_us": (last_status.cycle_jitter_p99_s * 1e6 if last_status
                                      else float("nan")),
                    "gap_pct": 100.0 * max(0.0, 1.0 - len(motor) / expected),
                    "lost_pct": (100.0 * max(0.0, 1.0 - len(set(motor)) / span) if span
                                 else 100.0),
                    "overruns": float((last_status.overruns - first.overruns)
                                      if last_status and first else -1),
                    "safety_events": float(len(safety)),
                    "restarts": float(len(restarts)),
                    **{f"rate_{t.name}": len(c) / elapsed for t, c in counts.items()},
                }

            loop = segment(SECONDS)
            results.update({
                "link.server_cpu_pct": loop["cpu_pct"],
                "link.server_cpu_link_pct": loop["link_cpu_pct"],
                "link.server_cpu_realtime_pct": loop["realtime_cpu_pct"],
                "link.cycle_jitter_p99_us": loop["jitter_p99_us"],
                "link.telemetry_gap_pct": loop["gap_pct"],
                "link.telemetry_lost_pct": loop["lost_pct"],
                "link.loop_overruns": loop["overruns"],
                "link.loop_safety_events": loop["safety_events"],
                "link.loop_restarts": loop["restarts"],
            })
            per_stream = ", ".join(f"{t.name} {loop['rate_' + t.name]:.1f}/s" for t in counts)
            print(f"   500 Hz loop, 18 motors, {loop['elapsed_s']:.0f} s (client SCHED_FIFO: "
                  f"{fifo}): server CPU {loop['cpu_pct']:.1f} % of a core (target <= 50 %; "
                  f"link process {loop['link_cpu_pct']:.1f} %, realtime process "
                  f"{loop['realtime_cpu_pct']:.1f} %), "
                  f"cycle jitter p99 {loop['jitter_p99_us']:.0f} us, skipped slots "
                  f"{loop['overruns']:.0f}")
            print(f"   telemetry: {per_stream}; MOTOR_STATUS gaps {loop['gap_pct']:.3f} % of "
                  f"the periods (target <= 0.1 %), lost datagrams {loop['lost_pct']:.3f} %; "
                  f"safety events {[e.cause.name for e in safety]} ({len(restarts)} "
                  "restarts)")
            # --- an observer next to the controller: the same loop without and with it
            # (each stretch longer than the server's 8192-cycle jitter window)
            alone = segment(OBSERVER_SECONDS)
            seen: list[int] = []
            observer = MarmClient(host, port, period_s=LOOP_PERIOD_S, role="observer",
                                  client_name="bench-observer")
            observer.register_handler(MessageType.MOTOR_STATUS,
                                      lambda ev: seen.append(ev.body.cycle))
            try:
                observer.connect()
                observed = segment(OBSERVER_SECONDS)
            finally:
                observer.stop_client()
            results.update({
                "link.observer_cycle_jitter_p99_us": observed["jitter_p99_us"],
                "link.no_observer_cycle_jitter_p99_us": alone["jitter_p99_us"],
                "link.observer_safety_events": observed["safety_events"],
                "link.no_observer_safety_events": alone["safety_events"],
                "link.observer_server_cpu_pct": observed["cpu_pct"],
                "link.observer_telemetry_gap_pct": observed["gap_pct"],
                "link.observer_received_pct": (100.0 * len(seen) * LOOP_PERIOD_S
                                               / observed["elapsed_s"]),
            })
            print(f"   observer next to the controller, {OBSERVER_SECONDS:.0f} s each: cycle "
                  f"jitter p99 {alone['jitter_p99_us']:.0f} us alone -> "
                  f"{observed['jitter_p99_us']:.0f} us with it; safety events "
                  f"{alone['safety_events']:.0f} -> {observed['safety_events']:.0f}; server "
                  f"CPU {alone['cpu_pct']:.1f} -> {observed['cpu_pct']:.1f} %; controller's "
                  f"MOTOR_STATUS gaps {alone['gap_pct']:.3f} -> {observed['gap_pct']:.3f} %; "
                  f"the observer got {results['link.observer_received_pct']:.1f} % of the "
                  "periods")
            # a trip may have stopped the motors already: the one safe stop decides
            safe_stop(client, stop_motors=True, warn=print)
            client.stop_client()
        finally:
            if fifo:
                normal_scheduling()
            recorder.close()


# --- the band's edge: 500 Hz for minutes ----------------------------------------------


def run_edge(results: dict[str, Any]) -> None:
    """A new user's 500 Hz loop (MarmClient, the default Rate) against ``marmctl server
    --sim`` for ``MARM_BENCH_EDGE_SECONDS`` (default 600): safety events by cause, the
    rolling mean's range in the server status, client stalls (restarts after a comm
    break that followed a send gap beyond the allowance)."""
    from marmctl.client import MarmClient, Rate
    from marmctl.errors import SafetyStop
    from marmctl.protocol.messages import ControlMode, MessageType, SafetyCause

    if EDGE_SECONDS <= 0:
        return
    period = 0.002
    events: list[Any] = []
    means: list[float] = []
    fifo = try_realtime_scheduling(30)
    try:
        with server_process("--sim") as (_proc, (host, port)), \
                MarmClient(host, port, period_s=period, client_name="bench-edge") as client:
            client.register_handler(MessageType.SAFETY_EVENT, lambda ev: events.append(ev.event))
            client.register_handler(MessageType.SERVER_STATUS, lambda ev: means.append(
                ev.status.ref_period_mean_s) if ev.status.ref_period_mean_s else None)
            client.connect()
            client.retrieve_slave_info()
            motors = dict.fromkeys(IDS, (ControlMode.POSITION, (200.0, 0.0, 10.0, 0.0, 0.0)))

            def start() -> dict[int, float]:
                client.start_motors(motors)
                client.release_brakes()
                status = client.motor_status()
                assert status is not None
                return {int(r["motor_id"]): float(r["link_position_rad"])
                        for r in status.records}

            q0 = start()
            rate = Rate(period)
            end = time.monotonic() + EDGE_SECONDS
            restarts = 0
            while time.monotonic() < end:
                try:
                    client.feed_motors(q0)
                except SafetyStop:
                    restarts += 1
                    time.sleep(0.2)
                    q0 = start()
                    rate.reset()
                    continue
                rate.sleep()
            safe_stop(client, stop_motors=True, hold=q0, warn=print)
    finally:
        if fifo:
            normal_scheduling()
    rate_trips = sum(1 for e in events if e.cause == SafetyCause.RATE_DEGRADED)
    results.update({
        "link.edge_seconds": EDGE_SECONDS,
        "link.edge_rate_trips": float(rate_trips),
        "link.edge_safety_events": float(len(events)),
        "link.edge_restarts": float(restarts),
        "link.edge_mean_min_ms": min(means) * 1e3 if means else float("nan"),
        "link.edge_mean_max_ms": max(means) * 1e3 if means else float("nan"),
    })
    print(f"   500 Hz MarmClient + Rate for {EDGE_SECONDS:.0f} s: rate trips {rate_trips}, "
          f"safety events {[e.cause.name for e in events]}, restarts {restarts}; rolling "
          f"mean {results['link.edge_mean_min_ms']:.3f}-{results['link.edge_mean_max_ms']:.3f}"
          " ms (target: no safety event)")


def run(results: dict[str, Any]) -> None:
    """Every figure of this module into ``results``."""
    run_ping(results)
    run_rig(results)
    run_edge(results)
