"""The chaos proxy (:class:`marmctl.chaos.ChaosProxy`) in its own process, controlled over
stdin, for the lossy-link end-to-end tests and the chaos benchmark.

In its own process the proxy's two threads do not compete for the GIL with the test's
client, its CAN recorder and its reference stream. ``python chaoskit.py --upstream H:P
[--profile NAME] [--profile-down NAME] [--seed N]`` prints ``chaos ready HOST:PORT`` and
then answers one line per command on stdin:

* ``outage SECONDS`` — drop everything both ways from now: ``ok T_START T_LAST_UP``
  (``time.time()`` of the outage start and of the last datagram forwarded upstream);
* ``profile NAME [up|down|both]`` — change the profile: ``ok``;
* ``up_gap T0 T1`` — the longest silence upstream in ``[T0, T1]`` (``time.time()``):
  between two datagrams forwarded then, or from the last one to T1: ``ok GAP N`` with N
  the datagrams forwarded then;
* ``counters`` — ``ok {json}``;
* ``stop`` — exit.
"""

from __future__ import annotations

import argparse
import bisect
import collections
import contextlib
import itertools
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import TracebackType
from typing import Any

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]


def _child(argv: list[str]) -> int:
    from marmctl.chaos import ChaosProxy, profile_named
    from marmctl.chaos.proxy import _Out

    class RecordingProxy(ChaosProxy):
        """Remembers when each datagram was forwarded upstream (``time.time()``)."""

        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            self.up_times: collections.deque[float] = collections.deque(maxlen=200_000)

        def _send(self, direction: str, item: _Out) -> None:
            super()._send(direction, item)
            if direction == "up":
                self.up_times.append(time.time())

    parser = argparse.ArgumentParser()
    parser.add_argument("--upstream", required=True)
    parser.add_argument("--profile", default="clean")
    parser.add_argument("--profile-down")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    host, port = args.upstream.rsplit(":", 1)
    with contextlib.suppress(OSError):  # like the server's receive thread, if permitted
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(35))
    sys.setswitchinterval(0.0005)
    proxy = RecordingProxy((host, int(port)), args.profile,
                           profile_down=args.profile_down, seed=args.seed).start()
    lhost, lport = proxy.address
    print(f"chaos ready {lhost}:{lport}", flush=True)
    try:
        for line in sys.stdin:
            words = line.split()
            if not words:
                continue
            cmd = words[0]
            if cmd == "stop":
                break
            if cmd == "outage":
                last = proxy.up_times[-1] if proxy.up_times else 0.0
                start = time.time()
                proxy.outage(float(words[1]))
                print(f"ok {start!r} {last!r}", flush=True)
            elif cmd == "profile":
                proxy.set_profile(profile_named(words[1]),
                                  words[2] if len(words) > 2 else "both")  # type: ignore[arg-type]
                print("ok", flush=True)
            elif cmd == "up_gap":
                t0, t1 = float(words[1]), float(words[2])
                times = list(proxy.up_times)
                lo, hi = bisect.bisect_left(times, t0), bisect.bisect_right(times, t1)
                window = times[lo:hi]
                # the silence up to t1 counts too: a sender that stopped before t1
                gap = max((b - a for a, b in itertools.pairwise([*window, t1])),
                          default=float("inf")) if window else float("inf")
                print(f"ok {gap!r} {len(window)}", flush=True)
            elif cmd == "counters":
                print("ok " + json.dumps(proxy.counters()), flush=True)
            else:
                print(f"error: unknown command {line.strip()!r}", flush=True)
    finally:
        proxy.stop()
    return 0


class ProxyProcess:
    """A chaos proxy in a child process; :attr:`address` is where clients send to.

    :param upstream: the server's (host, port).
    :param profile: the profile name of both directions (``clean``, ``lossy5``, ...).
    :param profile_down: the server -> client direction, if different.
    :param seed: the proxy's random seed.
    """

    def __init__(self, upstream: tuple[str, int], profile: str = "clean", *,
                 profile_down: str | None = None, seed: int = 0,
                 timeout_s: float = 30.0) -> None:
        cmd = [sys.executable, str(HERE / "chaoskit.py"), "--upstream",
               f"{upstream[0]}:{upstream[1]}", "--profile", profile, "--seed", str(seed)]
        if profile_down is not None:
            cmd += ["--profile-down", profile_down]
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                     text=True, bufsize=1,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self._lock = threading.Lock()
        assert self.proc.stdout is not None
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                break
            if line.startswith("chaos ready "):
                host, port = line.split()[2].rsplit(":", 1)
                self.address = (host, int(port))
                return
        self.close()
        raise AssertionError("the chaos proxy did not start")

    def command(self, line: str) -> list[str]:
        """One command; the words of its ``ok`` answer after ``ok``."""
        assert self.proc.stdin is not None and self.proc.stdout is not None
        with self._lock:
            self.proc.stdin.write(line + "\n")
            self.proc.stdin.flush()
            reply = self.proc.stdout.readline().strip()
        if not reply.startswith("ok"):
            raise AssertionError(f"chaos proxy: {line!r} -> {reply!r}")
        return reply.split()[1:]

    def outage(self, seconds: float) -> tuple[float, float]:
        """Drop everything for ``seconds``: (when it began, the last datagram forwarded
        upstream before), both ``time.time()``."""
        start, last = self.command(f"outage {seconds}")
        return float(start), float(last)

    def up_gap(self, t0: float, t1: float) -> tuple[float, int]:
        """The longest silence upstream in [t0, t1] (between forwarded datagrams, or
        from the last one to t1), and the number forwarded."""
        gap, n = self.command(f"up_gap {t0!r} {t1!r}")
        return float(gap), int(n)

    def counters(self) -> dict[str, Any]:
        words = self.command("counters")
        return dict(json.loads(" ".join(words)))

    def close(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(OSError, ValueError):
                assert self.proc.stdin is not None
                self.proc.stdin.write("stop\n")
                self.proc.stdin.flush()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        for stream in (self.proc.stdin, self.proc.stdout):
            if stream is not None:
                with contextlib.suppress(OSError):
                    stream.close()

    def __enter__(self) -> ProxyProcess:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    raise SystemExit(_child(sys.argv[1:]))
