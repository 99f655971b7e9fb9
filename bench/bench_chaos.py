"""Benchmark of the safety ladder and of lossy links (prints figures, never asserts).

The realtime emulator runs in its own process (:class:`marmctl.sim_process.SimProcess`),
``marmctl server --bus marmsim:...`` in another, the chaos proxy in a third (so that
none of them shares the GIL with the client here); a
:class:`marmctl.testing.bus_recorder.BusRecorder` on the marmsim bus timestamps the
drives' RPDOs and TPDOs (the sender's ``time.time()``, the clock the client's send times
are on).

* **ladder** — a server with the comm-break ladder (hold ``HOLD`` periods, controlled stop
  ``STOP_MS``) at 500 Hz; the client streams a motion with MarmClient and stops. On the
  bus: last reference -> hold end (the first RPDO whose velocity reference is not 0: the
  controlled stop's ramp starts from the measured velocity) -> brake command (RPDO
  brake engage + idle on every drive) -> brakes engaged (every TPDO brake status
  ENGAGED). ``MARM_BENCH_CHAOS_TRIALS`` trials (default 3): medians and worst.
* **paper recovery** — the same with the default policy (brakes + idle at the threshold):
  last reference -> brake command -> brakes engaged.
* **5 % loss + 1 ms jitter** (both ways) at 500 Hz for ``MARM_BENCH_CHAOS_SECONDS``
  (default 10) s against a server with the paper's recovery: trips (safety stops, each
  followed by a restart), references sent, datagrams the proxy dropped, the client's own
  send gaps longer than the comm-break allowance (a stall of this machine).
* **20 % loss** (both ways): ``MARM_BENCH_CHAOS_COMMANDS`` (default 30) SDO writes, each
  with its own value: the attempts each needed (retries), failures, and how many
  downloads of that object the bus carried (one per command: executed once).

Keys ``chaos.*`` in ``.bench/results.json``. Bounded: about 40 s in all.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can

from bench.bench_link import normal_scheduling, server_process
from marmctl.config import load_robot_config
from marmctl.master import try_realtime_scheduling
from marmctl.protocol.messages import BrakeStatus
from marmctl.server.robot import BRAKE_ENGAGE
from marmctl.testing.bus_recorder import BusRecorder, RpdoFrame, TpdoFrame

ROOT = Path(__file__).resolve().parent.parent
CONFIG_PATH = ROOT / "configs" / "marm.yaml"
TRIALS = int(os.environ.get("MARM_BENCH_CHAOS_TRIALS", "3"))
SECONDS = float(os.environ.get("MARM_BENCH_CHAOS_SECONDS", "10"))
COMMANDS = int(os.environ.get("MARM_BENCH_CHAOS_COMMANDS", "30"))
IDS = (11, 12, 13, 14, 15, 16, 21, 22, 23, 24, 25, 26, 31, 32, 33, 34, 35, 36)
MOVING = (11, 21, 31)
PERIOD_S = 0.002
THRESHOLD_S = 0.010
HOLD = 5
STOP_MS = 60.0


def _brake_engage_idle(f: RpdoFrame) -> bool:
    """The recovery's RPDO: brake engage, control mode IDLE."""
    return f.brake == BRAKE_ENGAGE and f.control_mode == 0


def _brake_engaged(f: TpdoFrame) -> bool:
    return f.brake_status == BrakeStatus.ENGAGED

_PROXY = """
import json, os, sys
from marmctl.chaos import ChaosProxy
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(35))
except (AttributeError, OSError):
    pass
sys.setswitchinterval(0.0005)
host, port, profile, seed = sys.argv[1], int(sys.argv[2]), sys.argv[3], int(sys.argv[4])
proxy = ChaosProxy((host, port), profile, seed=seed).start()
print("ready %s:%d" % proxy.address, flush=True)
for line in sys.stdin:
    if line.strip() == "counters":
        print(json.dumps(proxy.counters()), flush=True)
    elif line.strip() == "stop":
        break
proxy.stop()
"""


@contextlib.contextmanager
def _proxy(upstream: tuple[str, int], profile: str, seed: int
           ) -> Iterator[tuple[tuple[str, int], Any]]:
    """The chaos proxy in its own process: its address and a ``counters()`` call."""
    proc = subprocess.Popen([sys.executable, "-c", _PROXY, upstream[0], str(upstream[1]),
                             profile, str(seed)], cwd=ROOT, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, bufsize=1)
    assert proc.stdin is not None and proc.stdout is not None
    try:
        host, port = proc.stdout.readline().split()[1].rsplit(":", 1)

        def counters() -> dict[str, Any]:
            import json

            assert proc.stdin is not None and proc.stdout is not None
            proc.stdin.write("counters\n")
            proc.stdin.flush()
            return dict(json.loads(proc.stdout.readline()))

        yield (host, int(port)), counters
    finally:
        with contextlib.suppress(OSError):
            proc.stdin.write("stop\n")
            proc.stdin.flush()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def _ready(client: Any) -> dict[int, float]:
    from marmctl.protocol.messages import ControlMode

    client.start_motors(dict.fromkeys(IDS, ControlMode.POSITION))
    client.release_brakes()
    deadline = time.monotonic() + 3.0
    while (status := client.motor_status()) is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert status is not None
    return {int(r["motor_id"]): float(r["link_position_rad"]) for r in status.records}


def _wait_stopped(client: Any) -> None:
    from marmctl.protocol.states import ClientState

    deadline = time.monotonic() + 3.0
    while client.state != ClientState.MOTORS_STOPPED and time.monotonic() < deadline:
        time.sleep(0.01)


def _stream(client: Any, q0: dict[int, float], seconds: float,
            on_stop: Any = None) -> list[float]:
    """Feed a swing of the moving joints at the period; on a safety stop call
    ``on_stop()`` (it returns the new start positions) and go on. The send times."""
    import math

    from marmctl.client import Rate
    from marmctl.errors import SafetyStop

    rate = Rate(client.period_s)
    t0 = time.monotonic()
    sent: list[float] = []
    while (t := time.monotonic() - t0) < seconds:
        s = 0.15 * math.sin(2 * math.pi * t)
        try:
            client.feed_motors({i: q + (s if i in MOVING else 0.0) for i, q in q0.items()})
        except SafetyStop:
            if on_stop is None:
                return sent
            q0 = on_stop()
            continue
        sent.append(time.time())
        rate.sleep()
    return sent


def _pct(values: list[float]) -> str:
    return f"{min(values):.1f}..{max(values):.1f} ms (median {statistics.median(values):.1f})"


def run_ladder(sim: Any, recorder: BusRecorder, results: dict[str, Any]) -> None:
    from marmctl.client import MarmClient
    from marmctl.protocol.messages import MessageType, SafetyCause

    hold_end, brake_cmd, engaged = [], [], []
    with server_process("--bus", sim.bus_spec, "--comm-break-hold-periods", str(HOLD),
                        "--comm-break-stop-ms", str(STOP_MS)) as (_proc, (host, port)), \
            MarmClient(host, port, period_s=PERIOD_S, client_name="bench-chaos") as client:
        events: list[Any] = []
        client.register_handler(MessageType.SAFETY_EVENT, lambda ev: events.append(ev.event))
        client.connect()
        client.retrieve_slave_info()
        for _ in range(TRIALS):
            events.clear()
            q0 = _ready(client)
            sent = _stream(client, q0, 1.0)
            last = sent[-1]
            t_stop = recorder.poll_all("rpdo", lambda f: f.velocity_ref != 0.0, last, 2.0,
                                       nodes=MOVING)
            t_cmd = recorder.poll_all("rpdo", _brake_engage_idle, last, 2.0)
            t_eng = recorder.poll_all("tpdo", _brake_engaged,
                                      t_cmd if t_cmd is not None else last, 2.0)
            _wait_stopped(client)
            breaks = [e for e in events if e.cause == SafetyCause.COMM_BREAK]
            gaps = [b - a for a, b in itertools.pairwise(sent)]
            if None in (t_stop, t_cmd, t_eng) or not breaks or \
                    max(gaps, default=0.0) > PERIOD_S + THRESHOLD_S / 2:
                print(f"   ladder trial disturbed (client gap {1e3 * max(gaps, default=0):.1f}"
                      f" ms, events {[e.cause.name for e in events]})")
                continue
            assert t_stop is not None and t_cmd is not None and t_eng is not None
            hold_end.append((t_stop - last) * 1e3)
            brake_cmd.append((t_cmd - last) * 1e3)
            engaged.append((t_eng - last) * 1e3)
    if hold_end:
        stop = [b - a for a, b in zip(hold_end, brake_cmd, strict=True)]
        results.update({
            "chaos.ladder_hold_periods": HOLD, "chaos.ladder_controlled_stop_ms_set": STOP_MS,
            "chaos.ladder_trials": len(hold_end),
            "chaos.ladder_hold_end_ms": statistics.median(hold_end),
            "chaos.ladder_hold_end_max_ms": max(hold_end),
            "chaos.ladder_controlled_stop_ms": statistics.median(stop),
            "chaos.ladder_brake_command_ms": statistics.median(brake_cmd),
            "chaos.ladder_brake_command_max_ms": max(brake_cmd),
            "chaos.ladder_brakes_engaged_ms": statistics.median(engaged),
            "chaos.ladder_brakes_engaged_max_ms": max(engaged),
        })
        target = (PERIOD_S + THRESHOLD_S + HOLD * PERIOD_S) * 1e3
        print(f"   ladder at 500 Hz (hold {HOLD} periods, controlled stop {STOP_MS:.0f} ms), "
              f"{len(hold_end)} trials, after the last reference: hold end {_pct(hold_end)} "
              f"(threshold {target:.1f} ms), brake command {_pct(brake_cmd)}, brakes engaged "
              f"{_pct(engaged)} (40 ms engage time included)")


def run_loss(sim: Any, recorder: BusRecorder, results: dict[str, Any]) -> None:
    from marmctl.client import MarmClient
    from marmctl.errors import MarmError
    from marmctl.protocol.messages import MessageType, RefFlag, SafetyAction, SdoAssignment
    from marmctl.protocol.session import ReplyReceived

    with server_process("--bus", sim.bus_spec) as (_proc, server):
        # --- the paper's recovery (the default policy), clean link
        cmd_ms, eng_ms = [], []
        with MarmClient(*server, period_s=PERIOD_S, client_name="bench-chaos") as client:
            client.connect()
            client.retrieve_slave_info()
            for _ in range(TRIALS):
                q0 = _ready(client)
                sent = _stream(client, q0, 0.5)
                last = sent[-1]
                t_cmd = recorder.poll_all("rpdo", _brake_engage_idle, last, 2.0)
                t_eng = recorder.poll_all("tpdo", _brake_engaged,
                                          t_cmd if t_cmd is not None else last, 2.0)
                _wait_stopped(client)
                gaps = [b - a for a, b in itertools.pairwise(sent)]
                if t_cmd is None or t_eng is None or \
                        max(gaps, default=0.0) > PERIOD_S + THRESHOLD_S / 2:
                    print("   paper recovery trial disturbed")
                    continue
                cmd_ms.append((t_cmd - last) * 1e3)
                eng_ms.append((t_eng - last) * 1e3)
        if cmd_ms:
            results.update({
                "chaos.paper_brake_command_ms": statistics.median(cmd_ms),
                "chaos.paper_brake_command_max_ms": max(cmd_ms),
                "chaos.paper_brakes_engaged_ms": statistics.median(eng_ms),
                "chaos.paper_brakes_engaged_max_ms": max(eng_ms),
            })
            print(f"   paper recovery (default) at 500 Hz, {len(cmd_ms)} trials, after the last "
                  f"reference: brake command {_pct(cmd_ms)} (target <= "
                  f"{(3 * PERIOD_S + THRESHOLD_S) * 1e3:.0f} ms), brakes engaged "
                  f"{_pct(eng_ms)}")
        recorder.pdos = False  # from here on the SDO requests only
        # --- 5 % loss + 1 ms jitter at 500 Hz
        with _proxy(server, "lossy5", 5) as (address, counters), \
                MarmClient(*address, period_s=PERIOD_S, client_name="bench-chaos",
                           timeout_s=0.25, attempts=10, not_alive_after_s=3.0) as client:
            stops: list[Any] = []
            client.register_handler(MessageType.SAFETY_EVENT, lambda ev: stops.append(
                ev.event) if ev.event.action == SafetyAction.RECOVERY else None)
            client.connect()
            client.retrieve_slave_info()
            q0 = _ready(client)

            def restart() -> dict[int, float]:
                _wait_stopped(client)
                return _ready(client)

            before = counters()
            sent = _stream(client, q0, SECONDS, restart)
            after = counters()
            with contextlib.suppress(MarmError):  # (a trip right at the end)
                client.feed_motors(q0, RefFlag.LAST_REF)  # (sent three times)
                time.sleep(0.2)
                client.engage_brakes()
                client.stop_motors()
            gaps = [b - a for a, b in itertools.pairwise(sent)]
            stalls = sum(g > PERIOD_S + THRESHOLD_S for g in gaps)
            up = {k: after["up"][k] - before["up"][k] for k in ("offered", "dropped")}
            down = {k: after["down"][k] - before["down"][k] for k in ("offered", "dropped")}
            results.update({
                "chaos.loss5_seconds": SECONDS, "chaos.loss5_refs_sent": len(sent),
                "chaos.loss5_trips": len(stops),
                "chaos.loss5_trip_causes": sorted({e.cause.name for e in stops}),
                "chaos.loss5_up_dropped_pct": 100.0 * up["dropped"] / max(1, up["offered"]),
                "chaos.loss5_down_dropped_pct": 100.0 * down["dropped"] / max(1,
                                                                              down["offered"]),
                "chaos.loss5_client_stalls": stalls,
            })
            print(f"   5 % loss + 1 ms jitter, 500 Hz, {SECONDS:.0f} s: {len(sent)} references, "
                  f"{results['chaos.loss5_up_dropped_pct']:.1f} % dropped up, "
                  f"{results['chaos.loss5_down_dropped_pct']:.1f} % down; trips {len(stops)} "
                  f"{results['chaos.loss5_trip_causes']}; client send gaps > period + "
                  f"threshold (this machine stalling): {stalls}")
        # --- 20 % loss: commands, retries, executed once
        attempts: list[int] = []
        failed = 0
        with _proxy(server, "loss20", 20) as (address, counters), \
                MarmClient(*address, period_s=0.004, client_name="bench-chaos",
                           timeout_s=0.25, attempts=10, not_alive_after_s=5.0) as client:
            client.register_handler(ReplyReceived, lambda ev: attempts.append(ev.attempts)
                                    if ev.cmd == MessageType.SDO_WRITE else None)
            client.connect()
            t0 = time.time()
            values = [5000 + 3 * k for k in range(COMMANDS)]
            for v in values:
                try:
                    client.sdo_write_many([SdoAssignment(11, "user_data.int32_value", v)])
                except Exception:  # a command that failed after every attempt
                    failed += 1
            time.sleep(0.2)  # the last download reaches the recorder
            seen = recorder.sdo_downloads(11, 0x2030, 4, after=t0)
        retries = sum(a - 1 for a in attempts)
        results.update({
            "chaos.loss20_commands": COMMANDS, "chaos.loss20_failed": failed,
            "chaos.loss20_retries": retries,
            "chaos.loss20_retries_per_command": retries / max(1, len(attempts)),
            "chaos.loss20_max_attempts": max(attempts, default=0),
            "chaos.loss20_executions_on_bus": len(seen),
        })
        print(f"   20 % loss both ways: {COMMANDS} SDO writes, {failed} failed, {retries} "
              f"retries ({results['chaos.loss20_retries_per_command']:.2f} per command, at "
              f"most {results['chaos.loss20_max_attempts']} attempts); downloads on the bus "
              f"{len(seen)} (one per command: none executed twice)")


def run(results: dict[str, Any]) -> None:
    """Every figure of this module into ``results``."""
    from marmctl.sim_process import SimProcess

    with SimProcess() as sim:
        recorder = BusRecorder(can.Bus(**sim.bus_kwargs), load_robot_config(CONFIG_PATH))
        fifo = try_realtime_scheduling(30)  # the client threads inherit it
        switch = sys.getswitchinterval()
        sys.setswitchinterval(0.0005)
        try:
            run_ladder(sim, recorder, results)
            run_loss(sim, recorder, results)
        finally:
            sys.setswitchinterval(switch)
            if fifo:
                normal_scheduling()
            recorder.close()
