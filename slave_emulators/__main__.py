"""Run the emulated MARM robot in its own process, on a marmsim hub.

``python -m slave_emulators --config configs/marm.yaml --port N [--state-dir D]`` starts a
marmsim :class:`~slave_emulators.marmsim.Hub` on 127.0.0.1:N (N = 0 picks a free port),
runs a realtime :class:`~slave_emulators.emulated_robot.EmulatedRobot` on the hub's in-process
bus and prints ONE line on stdout, once every node has booted::

    marmsim ready: interface=marmsim channel=127.0.0.1:N fd=True

Other processes join with ``can.Bus(interface="marmsim", channel="127.0.0.1:N", fd=True)``.
Ctrl-C or SIGTERM stops the emulator and the hub cleanly (exit status 0).

Partial hardware in the loop: ``--nodes 21-27,31-37,40,41`` emulates only those nodes of
the topology (the others are real drives, or another emulator process's), and
``--bus IFACE:CHANNEL`` puts them on any python-can bus instead of a hub of their own
(``marmsim:127.0.0.1:29536`` another emulator's hub, ``socketcan:can0`` beside real
drives). Then the ready line names that bus::

    sim ready: interface=IFACE channel=CHANNEL fd=True

Faults can be injected from stdin, one command per line (numbers in any Python base);
each is answered on stdout by ``ok <command>`` or ``error: <why>``::

    drop_node ID | restore_node ID | encoder_fault ID [0|1] | over_temperature ID DELTA
    brake_fails ID [0|1] | sdo_timeout ID INDEX [SUB] | emcy ID CODE | clear_all | stop

``stats`` answers ``stats {json}`` with the emulator counters (SYNC answer time percentiles
in microseconds included).

Scheduling: the process tries SCHED_FIFO before it creates any thread, so that every
thread inherits it -- the hub's relay thread is on the SYNC path, and a thread the OS
preempts while it holds the GIL (or the emulator lock) stalls the SYNC path whatever its
priority. The hub relays at :data:`~slave_emulators.emulated_robot.RECEIVE_PRIORITY`, the emulator
sets its own threads' priorities, the main and stdin threads end up lowest. The GIL
switch interval is shortened (:data:`SWITCH_INTERVAL_S`) so that a thread woken by a
frame takes the GIL from the physics thread within that time (the default 5 ms is more
than two cycles). Without the permission, everything runs as before at normal priority.
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import signal
import sys
import threading
from pathlib import Path
from types import FrameType

import can

from .emulated_robot import RECEIVE_PRIORITY, EmulatedRobot, try_realtime_priority
from .marmsim import Hub
from .os_threads import name_os_thread
from .topology import parse_node_ids

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "marm.yaml"
#: GIL switch interval of the emulator process (Python's default is 5 ms).
SWITCH_INTERVAL_S = 0.0002
#: FIFO priority the main and stdin threads drop to once the others are running.
MAIN_PRIORITY = 1


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m slave_emulators",
        description="Emulated MARM robot (realtime) on a marmsim CAN FD hub.",
        epilog="Fault injection on stdin, one command per line: drop_node ID, restore_node ID, "
        "encoder_fault ID [0|1], over_temperature ID DELTA, brake_fails ID [0|1], "
        "sdo_timeout ID INDEX [SUB], emcy ID CODE, clear_all, stats, stop.",
    )
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="robot topology")
    parser.add_argument("--host", default="127.0.0.1", help="hub address (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=0, help="hub TCP port (0: pick one)")
    parser.add_argument("--state-dir", type=Path, default=None, help="stored parameters")
    parser.add_argument(
        "--bus", default=None, metavar="IFACE:CHANNEL",
        help="join this python-can bus instead of hosting a marmsim hub "
        "(marmsim:127.0.0.1:29536, socketcan:can0, ...)",
    )
    parser.add_argument(
        "--nodes", default=None, metavar="IDS",
        help="emulate only these node ids, e.g. 11-17 or 21-27,31-37,40,41 (default: all)",
    )
    parser.add_argument(
        "--period-ms", type=float, default=2.0, help="physics period in ms (default 2)"
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log to stderr")
    return parser


def execute(emulator: EmulatedRobot, line: str) -> str:
    """Run one fault-injection command line; return the reply line."""
    words = line.split()
    if not words:
        return ""
    name, args = words[0], words[1:]
    faults = emulator.faults
    if name == "stats":
        return "stats " + json.dumps(emulator.stats())
    try:
        numbers = [float(a) if "." in a else int(a, 0) for a in args]
        if name == "clear_all" and not numbers:
            faults.clear_all()
        elif name in ("drop_node", "restore_node") and len(numbers) == 1:
            getattr(faults, name)(int(numbers[0]))
        elif name in ("encoder_fault", "brake_fails") and len(numbers) in (1, 2):
            active = bool(numbers[1]) if len(numbers) == 2 else True
            getattr(faults, name)(int(numbers[0]), active)
        elif name == "over_temperature" and len(numbers) == 2:
            faults.over_temperature(int(numbers[0]), float(numbers[1]))
        elif name == "sdo_timeout" and len(numbers) in (2, 3):
            sub = int(numbers[2]) if len(numbers) == 3 else None
            faults.sdo_timeout(int(numbers[0]), int(numbers[1]), sub)
        elif name == "emcy" and len(numbers) == 2:
            faults.emcy(int(numbers[0]), int(numbers[1]))
        else:
            return f"error: unknown command or wrong arguments: {line.strip()}"
    except (KeyError, ValueError) as exc:
        return f"error: {exc}"
    return f"ok {line.strip()}"


def _read_commands(emulator: EmulatedRobot, stop: threading.Event) -> None:
    for line in sys.stdin:
        if line.strip() == "stop":
            stop.set()
            return
        reply = execute(emulator, line)
        if reply:
            print(reply, flush=True)


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    args = _parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        stream=sys.stderr,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    stop = threading.Event()

    def _on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    try:
        nodes = None if args.nodes is None else parse_node_ids(args.nodes)
        interface, channel = _split_bus(args.bus) if args.bus is not None else ("", "")
        if args.bus is not None and (args.port or args.host != "127.0.0.1"):
            raise ValueError("--host/--port set up a hub of its own; with --bus there is "
                             "none (give one or the other)")
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    name_os_thread("marm-emulator")  # the process's name in ps and top
    # Inherited by the hub's relay thread, or by the joined bus's own threads.
    fifo = try_realtime_priority(RECEIVE_PRIORITY)
    hub: Hub | None = None
    bus: can.BusABC
    try:
        if args.bus is None:
            hub = Hub(host=args.host, port=args.port)
            hub.start()
            bus = hub.local_bus()
            interface, channel = "marmsim", hub.address
        else:
            bus = can.Bus(interface=interface, channel=channel, fd=True)
    except (OSError, ValueError, can.CanError) as exc:
        where = f"the marmsim hub on {args.host}:{args.port}" if args.bus is None \
            else f"the bus {args.bus}"
        print(f"error: cannot start {where}: {exc}", file=sys.stderr)
        return 1
    try:
        emulator = EmulatedRobot(
            args.config,
            bus,
            mode="realtime",
            state_dir=args.state_dir,
            period_s=args.period_ms / 1000.0,
            realtime_priority=True,
            nodes=nodes,
        )
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        bus.shutdown()
        if hub is not None:
            hub.stop()
        return 1
    try:
        emulator.start()
        if fifo:
            try_realtime_priority(MAIN_PRIORITY)  # and the stdin thread started below
        gc.freeze()  # the long-lived heap (model, dictionaries) leaves the GC's scans
        prefix = "marmsim" if hub is not None else "sim"
        print(f"{prefix} ready: interface={interface} channel={channel} fd=True", flush=True)
        threading.Thread(target=_read_commands, args=(emulator, stop), daemon=True).start()
        while not stop.wait(0.5):
            pass
    finally:
        emulator.stop()
        bus.shutdown()
        if hub is not None:
            hub.stop()
    return 0


def _split_bus(spec: str) -> tuple[str, str]:
    """``IFACE:CHANNEL`` -> (interface, channel); the channel may hold more colons.

    :raises ValueError: no interface or no channel.
    """
    interface, sep, channel = spec.partition(":")
    if not interface or not sep or not channel:
        raise ValueError(f"--bus {spec!r}: write IFACE:CHANNEL, e.g. "
                         "marmsim:127.0.0.1:29536 or socketcan:can0")
    return interface, channel


if __name__ == "__main__":
    sys.exit(main())
