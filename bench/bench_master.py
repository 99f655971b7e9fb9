"""Benchmark of the CANopen master's cyclic path (prints figures, never asserts).

Realtime, with the emulated robot in its own process
(``python -m slave_emulators --config configs/marm.yaml --port P``) joined over the
``marmsim`` bus:

* discovery time of the 23 nodes;
* a bare deadline-sleep loop at the same period (``time.sleep(deadline - now)``), its
  SYNC-period jitter: the floor this machine gives any Python loop;
* the full 23-node cyclic exchange at 500 Hz for ``MARM_BENCH_SECONDS`` (default 30) s:
  missed cycles (skipped slots + cycles with a TPDO missing), master CPU % of one core
  (the whole master process, ``time.process_time``; and the loop thread alone,
  ``time.thread_time``), SYNC period jitter p50/p99/max;
* the maximum sustained rate (at most 1 % of the cycles of a ``MARM_BENCH_RATE_SECONDS``
  s run missed: the path keeps up; and, next to it, with 0 missed) of our path and of
  the naive baseline: the same load through canopen's PDO variable API
  (``node.tpdo[1][name].raw`` for every mapped variable, ``node.rpdo[1][name].raw = v``
  and ``transmit()``), on its own canopen Network with canopen's Notifier.

* a diagnostic 10 s run that reads the emulator's own send timestamps of its TPDOs, so that
  TPDOs late because of the emulator are told from TPDOs late because of the master, and
  splits its missed cycles: in a stall of the machine itself
  (:class:`bench.bench_machine.StallWatch`, a canary per CPU above all our threads), else
  the master's (slots skipped) or the nodes' (TPDOs late) (``diagnostic.missed_*``,
  ``machine.stalls``, ``machine.stall_max_ms``);
* the two maximum-rate searches again against a *lean responder* (``--responder``: a hub
  plus one participant answering each SYNC with 23 canned TPDOs), i.e. the capacity of
  each master path when the nodes are not the bottleneck.

Lockstep, in process on a ``marmlocal`` bus (python-can virtual's semantics, cheaper
frames): the realtime factor (simulated time = cycles × 0x1006 over wall time).

The master process tries SCHED_FIFO before opening its bus (its threads inherit it, the
cyclic thread runs above them), as a deployed master would; the emulator process is started
as is. The bare loop runs in a thread scheduled like the cyclic thread.

Figures go into ``results`` (``master.*``, ``bare.*``, ``baseline.*``, ``ours.*``,
``lockstep.*``, ``discovery.*``, and ``bench.tpdo_*``: the emulator's send times, under
the emulator's former name, kept so that the figures stay comparable across runs).
"""

from __future__ import annotations

import bisect
import contextlib
import dataclasses
import itertools
import os
import sys
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

from bench import write_results
from bench.bench_machine import StallWatch, attribute_misses
from marmctl.sim_process import SimProcess

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "configs" / "marm.yaml"
PERIOD_S = 0.002
SECONDS = float(os.environ.get("MARM_BENCH_SECONDS", "30"))
RATE_SECONDS = float(os.environ.get("MARM_BENCH_RATE_SECONDS", "3"))
BARE_SECONDS = float(os.environ.get("MARM_BENCH_BARE_SECONDS", "10"))
LOCKSTEP_CYCLES = int(os.environ.get("MARM_BENCH_LOCKSTEP_CYCLES", "2000"))
OUR_RATES = (500, 750, 1000, 1250, 1500, 1750, 2000, 2500, 3000)
BASELINE_RATES = (100, 150, 200, 250, 300, 350, 400, 450, 500, 600, 750)
LEAN_RATES = (500, 750, 1000, 1250, 1500, 1750, 2000, 2500, 3000, 4000)


def _percentiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {"p50": 0.0, "p99": 0.0, "max": 0.0}
    ordered = sorted(values)

    def pct(p: float) -> float:
        return ordered[min(len(ordered) - 1, round(p * (len(ordered) - 1)))]

    return {"p50": pct(0.5), "p99": pct(0.99), "max": ordered[-1]}


def bare_loop(period_s: float, seconds: float, fifo_priority: int = 50) -> list[float]:
    """A loop that only sleeps to absolute deadlines, in its own thread scheduled like the
    cyclic thread (SCHED_FIFO tried at the same priority); returns its SYNC-equivalent
    times (perf_counter, s)."""
    times: list[float] = []

    def loop() -> None:
        from marmctl.master import try_realtime_scheduling

        try_realtime_scheduling(fifo_priority)
        perf = time.perf_counter
        deadline = perf() + period_s
        end = deadline + seconds
        while deadline < end:
            delay = deadline - perf()
            if delay > 0:
                time.sleep(delay)
            times.append(perf())
            deadline += period_s

    thread = threading.Thread(target=loop, name="bare-deadline-loop")
    thread.start()
    thread.join()
    return times


# --- ours --------------------------------------------------------------------------


def _drive_hook(drive_ids: tuple[int, ...]) -> Callable[[Any, Any], None]:
    """A per-cycle hook with the shape of the server's: read every drive's statusword and
    position, write a reference (the load of a real controller, tiny)."""

    def hook(image: Any, outputs: Any) -> None:
        rows = outputs.rows()
        for node_id in drive_ids:
            values = image.row(node_id)
            row = rows[node_id]
            row[3] = values[3]  # position_ref_rad <- link_position_rad (hold still)

    return hook


def run_ours(master: Any, rate_hz: float, seconds: float, warmup_s: float = 0.5,
             setup_sdo: bool = True) -> dict[str, Any]:
    """Run our cyclic exchange at ``rate_hz`` for ``seconds``; return its figures.

    :param setup_sdo: write 0x1006 and prime the outputs over SDO (not with the lean
        responder, which answers no SDO).
    """
    period = 1.0 / rate_hz
    cyclic = master.setup_cyclic(period_s=period, prime_outputs=setup_sdo,
                                 write_cycle_period=setup_sdo)
    cyclic.add_hook(_drive_hook(master.config.drive_ids))
    cyclic.start()
    try:
        time.sleep(warmup_s)
        cyclic.reset_stats()
        cpu0, wall0 = time.process_time(), time.monotonic()
        time.sleep(seconds)
        cpu1, wall1 = time.process_time(), time.monotonic()
        stats = cyclic.stats
        jitter = cyclic.sync_jitter_us()
        cycle_us = _percentiles([t * 1e6 for t in stats.cycle_times])
        figures = {
            "rate_hz": rate_hz,
            "cycles": stats.cycles,
            "missed_cycles": stats.missed_cycles + stats.incomplete_cycles,
            "skipped_slots": stats.missed_cycles,
            "incomplete_cycles": stats.incomplete_cycles,
            "missing_tpdos": stats.missing_tpdos,
            "send_errors": stats.send_errors,
            "cpu_pct": 100.0 * (cpu1 - cpu0) / (wall1 - wall0),
            "loop_thread_cpu_pct": 100.0 * stats.thread_cpu_s / max(stats.wall_s, 1e-9),
            "sync_jitter_p50_us": jitter["p50"],
            "sync_jitter_p99_us": jitter["p99"],
            "sync_jitter_max_us": jitter["max"],
            "cycle_time_p50_us": cycle_us["p50"],
            "cycle_time_p99_us": cycle_us["p99"],
            "sched_fifo": stats.sched_fifo,
        }
    finally:
        cyclic.stop()
    return figures


def bench_sdo_while_cyclic(master: Any, seconds: float) -> dict[str, float]:
    """Expedited SDO reads back to back while the cyclic exchange runs at 500 Hz (as
    ``marmctl sdo dump`` does): the time per read, and the SYNC jitter meanwhile. The
    realtime loop dispatches SDO answers as they come while one is awaited, so a read is
    not bound to one per cycle."""
    cyclic = master.setup_cyclic(period_s=PERIOD_S, prime_outputs=False)
    nodes = list(master.config.drive_ids)
    cyclic.start()
    try:
        time.sleep(0.3)
        cyclic.reset_stats()
        reads = 0
        t0 = time.monotonic()
        end = t0 + seconds
        while time.monotonic() < end:
            master.sdo_read(nodes[reads % len(nodes)], "Statusword")
            reads += 1
        elapsed = time.monotonic() - t0
        jitter = cyclic.sync_jitter_us()
        skipped = cyclic.stats.missed_cycles
    finally:
        cyclic.stop()
    return {"master.sdo_read_ms": elapsed / max(reads, 1) * 1e3,
            "master.sdo_reads_per_cycle": reads / (seconds / PERIOD_S),
            "master.sdo_sync_jitter_p99_us": jitter["p99"],
            "master.sdo_skipped_slots": float(skipped)}


def emulator_response(master: Any, seconds: float) -> dict[str, float]:
    """Diagnostic run at 500 Hz: when did the nodes send their TPDOs after our SYNC, and
    which missed cycles fell in a stall of the machine?

    Frame timestamps on the marmsim bus are the sender's ``time.time()`` (same machine),
    so the slaves' response time is measured on their side of the link: it tells late
    TPDOs caused by the slaves from late TPDOs caused by the master. The canaries of the
    :class:`~bench.bench_machine.StallWatch` wake a thousand times a second above every
    thread of ours, so they run here and not in the headline run, whose jitter they
    would raise.
    """
    cyclic = master.setup_cyclic(period_s=PERIOD_S, prime_outputs=False)
    last_cob = cyclic.tpdo_codecs[cyclic.node_ids[-1]].cob_id
    stamps: list[float] = []

    def tap(msg: can.Message) -> None:
        if msg.arbitration_id == last_cob:
            stamps.append(msg.timestamp)

    offset = time.time() - time.perf_counter()
    master.network.add_tap(tap)
    with StallWatch() as watch:
        cyclic.start()
        try:
            time.sleep(seconds)
        finally:
            cyclic.stop()
            master.network.remove_tap(tap)
    split = attribute_misses(watch, cyclic.stats.missed_at, PERIOD_S)
    syncs = sorted(t + offset for t in cyclic.stats.sync_times)
    # pair each TPDO with the latest SYNC sent before it
    response = []
    for stamp in stamps:
        i = bisect.bisect_right(syncs, stamp) - 1
        if i >= 0:
            response.append((stamp - syncs[i]) * 1e6)
    pct = _percentiles(response)
    deadline_us = cyclic.tpdo_deadline * PERIOD_S * 1e6
    stats = cyclic.stats
    return {"bench.tpdo_response_p50_us": pct["p50"], "bench.tpdo_response_p99_us": pct["p99"],
            "bench.tpdo_response_max_us": pct["max"],
            "bench.tpdo_sent_after_deadline": float(sum(1 for r in response
                                                        if r > deadline_us)),
            "bench.tpdo_cycles": float(len(response)),
            "diagnostic.incomplete_cycles": float(stats.incomplete_cycles),
            "diagnostic.missed_cycles": float(stats.missed_cycles + stats.incomplete_cycles),
            "diagnostic.missed_in_machine_stalls": float(split["machine"]),
            "diagnostic.missed_master_late": float(split["master"]),
            "diagnostic.missed_nodes_late": float(split["nodes"]),
            "machine.stalls": float(len(watch.stalls)),
            "machine.stall_max_ms": watch.longest_ms()}


#: a run sustains its rate when at most this share of its cycles is missed: the VM's own
#: stalls (10 ms now and then, whatever runs) cost every path the same share at a given
#: rate, while a path that cannot keep up misses a share that grows with the rate
SUSTAINED_MISSED_SHARE = 0.01


@dataclasses.dataclass
class RateSearch:
    """The outcome of :func:`max_rate` (rates in Hz; 0.0: not even the first rate)."""

    #: the highest rate every run up to which sustained (<= 1 % of its cycles missed) in
    #: one of the attempts: the path keeps up
    sustained: float
    #: the same with 0 missed cycles: on a shared VM, as much the time between two of its
    #: stalls as the path's own capacity
    strict: float
    #: the highest rate at which the master itself never skipped a slot
    master_only: float


def max_rate(run: Callable[[float], dict[str, Any]], rates: tuple[int, ...],
             attempts: int = 3) -> RateSearch:
    """Search the maximum sustained rate over ``rates`` (ascending), trying each rate up
    to ``attempts`` times (the machines are shared and noisy). The search stops at the
    first rate no run sustained and the master skipped slots at.
    """
    found = {"sustained": 0.0, "strict": 0.0, "master_only": 0.0}
    chain = dict.fromkeys(found, True)
    for rate in rates:
        ok = dict.fromkeys(found, False)
        for _attempt in range(attempts):
            figures = run(rate)
            cycles, missed = figures["cycles"], figures["missed_cycles"]
            share = missed / cycles if cycles else 1.0
            print(f"     {rate:5d} Hz: {missed} missed of {cycles} cycles ({share:.2%}; "
                  f"{figures.get('skipped_slots', 0)} slots skipped), CPU "
                  f"{figures['cpu_pct']:.0f}%", flush=True)
            if cycles > 0:
                ok["sustained"] = ok["sustained"] or share <= SUSTAINED_MISSED_SHARE
                ok["strict"] = ok["strict"] or missed == 0
                ok["master_only"] = ok["master_only"] or figures.get("skipped_slots", 0) == 0
            if ok["strict"]:
                break
        for key in found:
            chain[key] = chain[key] and ok[key]
            if chain[key]:
                found[key] = float(rate)
        if not chain["sustained"] and not chain["master_only"]:
            break
    return RateSearch(found["sustained"], found["strict"], found["master_only"])


# --- the naive baseline: canopen's PDO variable API ---------------------------------


def run_baseline(bus: can.BusABC, config: Any, rate_hz: float, seconds: float,
                 network: Any) -> dict[str, Any]:
    """The same load through canopen's PDO variable API at ``rate_hz``."""
    nodes = network.marm_nodes
    tpdo_maps = [n.tpdo[1] for n in nodes]
    rpdo_maps = [n.rpdo[1] for n in nodes if n.id in config.drive_ids]
    expected = len(tpdo_maps)
    state = {"count": 0}
    all_in = threading.Event()
    lock = threading.Lock()

    def on_tpdo(_map: Any) -> None:
        with lock:
            state["count"] += 1
            if state["count"] >= expected:
                all_in.set()

    for tpdo in tpdo_maps:
        tpdo.callbacks = [on_tpdo]
    period = 1.0 / rate_hz
    missed = incomplete = cycles = 0
    sync_times: list[float] = []
    perf = time.perf_counter
    cpu0, wall0 = time.process_time(), time.monotonic()
    deadline = perf() + period
    end = deadline + seconds
    while deadline < end:
        delay = deadline - perf()
        if delay > 0:
            time.sleep(delay)
        with lock:
            state["count"] = 0
            all_in.clear()
        sync_times.append(perf())
        network.sync.transmit()
        if not all_in.wait(max(0.0, deadline + 0.75 * period - perf())):
            incomplete += 1
        # the variable API: every mapped variable decoded, every output encoded
        image = [[var.raw for var in tpdo] for tpdo in tpdo_maps]
        for rpdo, values in zip(rpdo_maps, image, strict=False):
            for var in rpdo:
                if var.name == "position_ref_rad" and var.index == 0x2003:
                    var.raw = values[3]
                else:
                    var.raw = var.raw
            rpdo.transmit()
        cycles += 1
        deadline += period
        late = perf() - deadline
        if late > period:
            skipped = int(late // period)
            missed += skipped
            deadline += skipped * period
    cpu1, wall1 = time.process_time(), time.monotonic()
    jitter = [abs(b - a - period) * 1e6 for a, b in itertools.pairwise(sync_times)]
    pct = _percentiles(jitter)
    return {
        "rate_hz": rate_hz, "cycles": cycles, "missed_cycles": missed + incomplete,
        "skipped_slots": missed, "incomplete_cycles": incomplete,
        "cpu_pct": 100.0 * (cpu1 - cpu0) / (wall1 - wall0),
        "sync_jitter_p99_us": pct["p99"],
    }


def make_baseline_network(bus: can.BusABC, config: Any) -> Any:
    """A plain canopen Network (canopen's Notifier) with FD sends, one RemoteNode per
    configured node with its full EDS, PDOs read from the EDS."""
    import logging

    import canopen

    # canopen logs "Max size of PDO exceeded" for every FD PDO it builds (it counts bits)
    logging.getLogger("canopen.pdo.base").setLevel(logging.ERROR)

    class FdNetwork(canopen.Network):
        marm_nodes: list[Any]

        def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
            size = len(data)
            if size > 8:
                from marmctl.master.pdo import fd_length

                data = bytes(data) + bytes(fd_length(size) - size)
            msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False,
                              is_fd=True, bitrate_switch=True)
            assert self.bus is not None
            with self.send_lock:
                self.bus.send(msg, timeout=0.05)

    network = FdNetwork(bus)
    nodes = []
    for node_config in config.nodes:
        od = canopen.import_od(str(node_config.eds_path), node_config.node_id)
        node = canopen.RemoteNode(node_config.node_id, od)
        network.add_node(node)
        node.tpdo.read(from_od=True)
        node.rpdo.read(from_od=True)
        nodes.append(node)
    network.connect()
    network.marm_nodes = nodes
    return network


# --- a lean responder: the master's capacity without the emulator's cost ----------------


def canned_tpdos(config: Any) -> list[can.Message]:
    """The 23 TPDOs of the MARM with their EDS-default contents (one SYNC's answer)."""
    from marmctl.master.od import load_eds
    from marmctl.master.pdo import PdoDirection, compile_default_pdo

    frames = []
    for node in config.nodes:
        codec = compile_default_pdo(load_eds(node.eds_path), node.node_id, PdoDirection.TPDO)
        assert codec is not None
        frames.append(can.Message(arbitration_id=codec.cob_id,
                                  data=codec.pack(*codec.defaults()), is_extended_id=False,
                                  is_fd=True, bitrate_switch=True))
    return frames


@contextlib.contextmanager
def inprocess_responder(config: Any) -> Any:
    """The lean responder in this process on a ``marmlocal`` channel, answering in the
    sender's thread (``attach_receiver``): no transport latency at all, so a maximum rate
    is the master path's own capacity. Yields the channel name."""
    channel = f"bench-lean-{uuid.uuid4().hex[:8]}"
    bus = can.Bus(interface="marmlocal", channel=channel, fd=True)
    frames = canned_tpdos(config)
    sync = config.bus.sync_cob_id
    send_batch = bus.send_batch  # type: ignore[attr-defined]

    def answer(msg: can.Message) -> None:
        if msg.arbitration_id == sync:
            send_batch(frames)

    bus.attach_receiver(answer)  # type: ignore[attr-defined]
    try:
        yield channel
    finally:
        bus.shutdown()


def responder_capacity(config: Any, interface: str, channel: str,
                       open_bus: Callable[[], can.BusABC]) -> tuple[RateSearch, RateSearch]:
    """The maximum-rate searches of our path and of the baseline against a lean
    responder on ``interface``/``channel`` (each on a fresh bus from ``open_bus``)."""
    from marmctl.master import Master

    responder_config = dataclasses.replace(
        config, bus=dataclasses.replace(config.bus, interface=interface, channel=channel))
    bus = open_bus()
    try:
        with Master(responder_config, bus) as master:
            ours = max_rate(
                lambda r: run_ours(master, r, RATE_SECONDS, setup_sdo=False), LEAN_RATES)
    finally:
        bus.shutdown()
    return ours, baseline_max_rate(config, open_bus)


def baseline_max_rate(config: Any, open_bus: Callable[[], can.BusABC]) -> RateSearch:
    """The baseline's maximum-rate search on its own canopen Network over a fresh bus
    from ``open_bus``."""
    bus = open_bus()
    try:
        network = make_baseline_network(bus, config)
        try:
            return max_rate(
                lambda r: run_baseline(bus, config, r, RATE_SECONDS, network),
                BASELINE_RATES)
        finally:
            network.disconnect()
    finally:
        with contextlib.suppress(Exception):
            bus.shutdown()


def record_comparison(results: dict[str, Any], suffix: str, what: str, ours: RateSearch,
                      baseline: RateSearch) -> None:
    """``ours.max_rate{suffix}_hz``, ``baseline.max_rate{suffix}_hz`` (sustained),
    their ``_strict`` (0 missed) and ``_master_only`` variants, ``ours.vs_baseline{suffix}``
    (sustained) and ``ours.vs_baseline{suffix}_strict``; one line printed."""
    for name, search in (("ours", ours), ("baseline", baseline)):
        results[f"{name}.max_rate{suffix}_hz"] = search.sustained
        results[f"{name}.max_rate{suffix}_strict_hz"] = search.strict
        results[f"{name}.max_rate{suffix}_master_only_hz"] = search.master_only
    for key, a, b in (("", ours.sustained, baseline.sustained),
                      ("_strict", ours.strict, baseline.strict)):
        results[f"ours.vs_baseline{suffix}{key}"] = a / b if b else float("inf")
    print(f"   {what}, max sustained rate (<= {SUSTAINED_MISSED_SHARE:.0%} of cycles "
          f"missed): ours {ours.sustained:.0f} Hz, baseline {baseline.sustained:.0f} Hz "
          f"({results[f'ours.vs_baseline{suffix}']:.1f}×); with 0 missed: ours "
          f"{ours.strict:.0f} Hz, baseline {baseline.strict:.0f} Hz "
          f"({results[f'ours.vs_baseline{suffix}_strict']:.1f}×); master never skipping a "
          f"slot: ours {ours.master_only:.0f} Hz, baseline {baseline.master_only:.0f} Hz",
          flush=True)


def responder_main() -> None:
    """``python -m bench.bench_master --responder``: a marmsim hub plus one participant that
    answers every SYNC with the 23 TPDOs of the MARM (EDS-default contents, one batch) and
    ignores everything else. Not an emulator: a load generator whose own cost is small, to
    measure how fast each master path can go when the nodes are not the bottleneck."""
    from marmctl.config import load_robot_config
    from slave_emulators.marmsim import Hub

    config = load_robot_config(CONFIG)
    frames = canned_tpdos(config)
    hub = Hub(host="127.0.0.1", port=0)
    hub.start()
    bus = hub.local_bus()
    print(f"marmsim ready: interface=marmsim channel={hub.address} fd=True", flush=True)
    stop = threading.Event()

    def wait_for_eof() -> None:  # the parent closes stdin (or exits): stop
        sys.stdin.read()
        stop.set()

    threading.Thread(target=wait_for_eof, daemon=True).start()
    sync = config.bus.sync_cob_id
    send_batch = bus.send_batch
    try:
        while not stop.is_set():
            msg = bus.recv(0.1)
            if msg is not None and msg.arbitration_id == sync:
                send_batch(frames)
    finally:
        bus.shutdown()
        hub.stop()


# --- lockstep ------------------------------------------------------------------------


def lockstep_factor(config: Any, cycles: int) -> dict[str, float]:
    """Realtime factor of the in-process lockstep emulator + master on a marmlocal bus."""
    from marmctl.master import Master
    from slave_emulators.emulated_robot import EmulatedRobot

    channel = f"bench-lockstep-{uuid.uuid4().hex[:8]}"
    emulator_bus = can.Bus(interface="marmlocal", channel=channel, fd=True)
    master_bus = can.Bus(interface="marmlocal", channel=channel, fd=True)
    try:
        with EmulatedRobot(CONFIG, emulator_bus, mode="lockstep"), \
                Master(config, master_bus) as master:
            master.discover(scan_unconfigured=False)
            cyclic = master.setup_cyclic(period_s=PERIOD_S)
            master.start_operational()
            cyclic.run_lockstep(50)
            cyclic.reset_stats()
            t0 = time.perf_counter()
            cyclic.run_lockstep(cycles)
            wall = time.perf_counter() - t0
            stats = cyclic.stats
            return {
                "realtime_factor": cycles * PERIOD_S / wall,
                "cycles": float(cycles),
                "cycle_wall_us": wall / cycles * 1e6,
                "incomplete_cycles": float(stats.incomplete_cycles),
            }
    finally:
        master_bus.shutdown()
        emulator_bus.shutdown()


# --- main ----------------------------------------------------------------------------


def run(results: dict[str, Any]) -> None:
    """Run the master benchmark and add its figures to ``results``."""
    from marmctl.config import load_robot_config
    from marmctl.master import Master, try_realtime_scheduling

    config = load_robot_config(CONFIG)
    # The master process as it would be deployed: SCHED_FIFO (if permitted) before the bus
    # is opened, so that the bus's and the master's threads inherit it; the cyclic thread
    # runs above them. The emulator process is started as is.
    results["master.process_fifo"] = try_realtime_scheduling(10)
    with SimProcess(CONFIG) as emulator:
        rt_config = dataclasses.replace(
            config, bus=dataclasses.replace(config.bus, interface="marmsim",
                                            channel=emulator.channel))
        print(f"   realtime: emulator in its own process, marmsim {emulator.channel}", flush=True)
        bus = emulator.join(reconnect=False)
        try:
            with Master(rt_config, bus) as master:
                time.sleep(0.3)
                t0 = time.perf_counter()
                report = master.discover()
                disc = time.perf_counter() - t0
                results["discovery.elapsed_ms"] = disc * 1e3
                results["discovery.found"] = len(report.found)
                print(f"   discovery: {len(report.found)} found, ok={report.ok}, "
                      f"{disc * 1e3:.0f} ms", flush=True)
                master.start_operational()

                # the bare loop runs right before and right after our run (half each)
                bare_before = bare_loop(PERIOD_S, BARE_SECONDS / 2)
                figures = run_ours(master, 1 / PERIOD_S, SECONDS)
                bare_after = bare_loop(PERIOD_S, BARE_SECONDS / 2)
                dev = [abs(b - a - PERIOD_S) * 1e6 for t in (bare_before, bare_after)
                       for a, b in itertools.pairwise(t)]
                bare = _percentiles(dev)
                results["bare.sync_jitter_p50_us"] = bare["p50"]
                results["bare.sync_jitter_p99_us"] = bare["p99"]
                results["bare.sync_jitter_max_us"] = bare["max"]
                results["bare.seconds"] = BARE_SECONDS
                print(f"   bare deadline-sleep loop {1 / PERIOD_S:.0f} Hz, {BARE_SECONDS:g} s "
                      f"(before + after): jitter p50 {bare['p50']:.0f} µs, p99 "
                      f"{bare['p99']:.0f} µs, max {bare['max']:.0f} µs", flush=True)
                for key in ("cycles", "missed_cycles", "cpu_pct", "loop_thread_cpu_pct",
                            "sync_jitter_p50_us", "sync_jitter_p99_us",
                            "sync_jitter_max_us", "cycle_time_p50_us", "cycle_time_p99_us",
                            "incomplete_cycles", "skipped_slots", "missing_tpdos"):
                    results[f"master.{key}"] = figures[key]
                results["master.rate_hz"] = 1 / PERIOD_S
                results["master.seconds"] = SECONDS
                results["master.sched_fifo"] = figures["sched_fifo"]
                ratio = figures["sync_jitter_p99_us"] / max(bare["p99"], 1e-9)
                results["master.jitter_vs_bare"] = ratio
                print(f"   ours, 23 nodes at {1 / PERIOD_S:.0f} Hz for {SECONDS:g} s: "
                      f"{figures['missed_cycles']} missed of {figures['cycles']} cycles, "
                      f"master CPU {figures['cpu_pct']:.1f}% of one core (loop thread "
                      f"{figures['loop_thread_cpu_pct']:.1f}%), SYNC jitter p50 "
                      f"{figures['sync_jitter_p50_us']:.0f} µs p99 "
                      f"{figures['sync_jitter_p99_us']:.0f} µs max "
                      f"{figures['sync_jitter_max_us']:.0f} µs ({ratio:.2f}× bare p99), "
                      f"cycle p99 {figures['cycle_time_p99_us']:.0f} µs", flush=True)

                resp = emulator_response(master, 10.0)
                results.update(resp)
                print(f"   diagnostic, 10 s at 500 Hz: the emulator sends its last TPDO "
                      f"p50 {resp['bench.tpdo_response_p50_us']:.0f} µs, p99 "
                      f"{resp['bench.tpdo_response_p99_us']:.0f} µs, max "
                      f"{resp['bench.tpdo_response_max_us']:.0f} µs after our SYNC (its own "
                      f"timestamps); {resp['bench.tpdo_sent_after_deadline']:.0f} of "
                      f"{resp['bench.tpdo_cycles']:.0f} sent after the TPDO deadline; "
                      f"{resp['diagnostic.incomplete_cycles']:.0f} incomplete cycles",
                      flush=True)
                print(f"   and of its {resp['diagnostic.missed_cycles']:.0f} missed cycles, "
                      f"{resp['diagnostic.missed_in_machine_stalls']:.0f} fell in a stall of "
                      f"the machine (a canary per CPU at SCHED_FIFO 60 woke > 0.5 ms late "
                      f"{resp['machine.stalls']:.0f} times, the longest "
                      f"{resp['machine.stall_max_ms']:.1f} ms); outside them, the master "
                      f"skipped {resp['diagnostic.missed_master_late']:.0f} slots and the "
                      f"nodes' TPDOs were late in {resp['diagnostic.missed_nodes_late']:.0f} "
                      "cycles", flush=True)

                sdo = bench_sdo_while_cyclic(master, 10.0)
                results.update(sdo)
                print(f"   SDO reads back to back while cycling at 500 Hz, 10 s: "
                      f"{sdo['master.sdo_read_ms']:.2f} ms per read "
                      f"({sdo['master.sdo_reads_per_cycle']:.1f} per cycle; one per cycle "
                      f"before 2026-12-24), SYNC jitter p99 "
                      f"{sdo['master.sdo_sync_jitter_p99_us']:.0f} µs, skipped slots "
                      f"{sdo['master.sdo_skipped_slots']:.0f}", flush=True)

                print("   ours, maximum sustained rate:", flush=True)
                ours = max_rate(lambda r: run_ours(master, r, RATE_SECONDS), OUR_RATES)
                master.setup_cyclic(period_s=PERIOD_S)  # leave the nodes at 0x1006 = 2 ms
        finally:
            bus.shutdown()

        print("   baseline (canopen PDO variable API), maximum sustained rate:", flush=True)
        baseline = baseline_max_rate(config, lambda: emulator.join(reconnect=False))
        record_comparison(results, "", "emulated MARM", ours, baseline)

    print("   the same two searches against a lean responder (23 canned TPDOs per SYNC, "
          "in its own process): the masters' own capacity", flush=True)
    with SimProcess(CONFIG, module="bench.bench_master", extra_args=["--responder"]) as lean:
        lean_ours, lean_base = responder_capacity(
            config, "marmsim", lean.channel, lambda: lean.join(reconnect=False))
    record_comparison(results, "_lean", "lean responder", lean_ours, lean_base)

    print("   and against the lean responder in this process (marmlocal, answering in the "
          "sender's thread: no transport latency)", flush=True)
    with inprocess_responder(config) as channel:
        local_ours, local_base = responder_capacity(
            config, "marmlocal", channel,
            lambda: can.Bus(interface="marmlocal", channel=channel, fd=True))
    record_comparison(results, "_inprocess", "in-process lean responder", local_ours,
                      local_base)

    # lockstep in this process: back to normal scheduling (the in-process emulator's threads
    # would inherit FIFO, which only adds scheduling overhead to a run-as-fast-as-possible)
    with contextlib.suppress(AttributeError, OSError, PermissionError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))

    lock = lockstep_factor(config, LOCKSTEP_CYCLES)
    results["lockstep.realtime_factor"] = lock["realtime_factor"]
    results["lockstep.cycle_wall_us"] = lock["cycle_wall_us"]
    results["lockstep.incomplete_cycles"] = lock["incomplete_cycles"]
    print(f"   lockstep: {LOCKSTEP_CYCLES} cycles, {lock['cycle_wall_us']:.0f} µs wall per "
          f"2 ms cycle: {lock['realtime_factor']:.1f}× faster than real time", flush=True)


def main() -> None:
    """``python -m bench.bench_master``: run and print; write .bench/results.json.
    (``--responder``: run the lean responder, see :func:`responder_main`.)"""
    import json

    if "--responder" in sys.argv[1:]:
        responder_main()
        return

    results: dict[str, Any] = {}
    run(results)
    write_results(results)
    print(json.dumps(results, indent=2, sort_keys=True))


if __name__ == "__main__":
    main()
