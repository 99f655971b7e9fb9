"""Standalone marmsim hub: ``python -m slave_emulators.marmsim --port 29536``.

Prints ``marmsim hub listening on HOST:PORT`` on stdout once ready (``--port 0`` picks a
free port, the line tells which), runs until Ctrl-C or SIGTERM, then prints the per-peer
counters and the lifetime totals on stderr.

The relay thread runs under SCHED_FIFO when the OS permits it (else at normal priority):
measured on a loaded 2-core machine, a relay at normal priority waits behind other
processes for milliseconds per wake-up (docs/marmsim.md).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys
import threading
from types import FrameType

from .hub import DEFAULT_PORT, Hub

#: SCHED_FIFO priority of the relay thread (the emulator's hub relays at the same).
RELAY_PRIORITY = 30


def _try_fifo(priority: int) -> bool:
    """SCHED_FIFO for this thread and the ones it starts, if permitted."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError):
        return False
    return True


def main(argv: list[str] | None = None) -> int:
    """Run a hub until interrupted; returns the exit code."""
    parser = argparse.ArgumentParser(
        prog="python -m slave_emulators.marmsim",
        description="Run a marmsim CAN hub (python-can interface 'marmsim').",
    )
    parser.add_argument("--host", default="127.0.0.1", help="listen address (default %(default)s)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT,
                        help="TCP port, 0 for any free one (default %(default)s)")
    parser.add_argument("--allow-remote", action="store_true",
                        help="allow a non-loopback --host (the hub has no authentication)")
    parser.add_argument("--max-queue-frames", type=int, default=4096,
                        help="per-peer send queue bound in frames (default %(default)s)")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="-v: joins/leaves, -vv: debug")
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s %(message)s",
                        stream=sys.stderr)
    sys.setswitchinterval(0.0002)  # the main thread must not hold the relay back
    fifo = _try_fifo(RELAY_PRIORITY)  # inherited by the relay thread started below
    try:
        hub = Hub(args.host, args.port, allow_remote=args.allow_remote,
                  max_queue_frames=args.max_queue_frames)
        hub.start()
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, ValueError) else 1
    stop = threading.Event()

    def _on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    if fifo:
        # The main thread only waits for a signal; it gives FIFO back.
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    print(f"marmsim hub listening on {hub.address}", flush=True)
    try:
        # A timed wait keeps the main thread responsive to signals on every platform.
        while not stop.wait(0.5):
            pass
    finally:
        stats = hub.stats()
        totals = hub.totals()
        hub.stop()
        for name, st in stats.items():
            print(f"{name}: received {st.frames_received}, relayed {st.frames_relayed}, "
                  f"dropped {st.frames_dropped}", file=sys.stderr)
        print(f"total over {totals['participants']} participants: received "
              f"{totals['frames_received']}, relayed {totals['frames_relayed']}, "
              f"dropped {totals['frames_dropped']}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
