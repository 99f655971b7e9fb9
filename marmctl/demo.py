"""``make demo``: the whole chain on the built-in simulator, end to end, in about a minute.

1. the server with its simulator (``marmctl server --sim --port 0``, a subprocess: the
   link process, and the realtime process with the CANopen master, the safety checks
   and the 23 emulated CANopen nodes on its bus, in lockstep with the master's SYNC);
2. it waits until the server listens;
3. through the client API: the GMV test procedure (paper figure 11) and a short
   trajectory (homing, one round trip) at 500 Hz with live progress, then both reports;
4. everything it started is stopped (SIGINT: the server's safe stop) and waited for --
   no process is left behind, also on Ctrl-C or an error.

Why ``--sim`` and not the simulator in a process of its own (``marmctl sim`` on a marmsim
bus, as the HIL tests run it): on a 2-core machine that set-up used the whole machine at
500 Hz (emulator 74 %, realtime process 53 %, client 43 %, link 24 % of a core), and the
demo's client, the emulator or the master's heartbeat went short in turn. With the
emulator in the realtime process the demo passed 3 of 3 runs with no retry
(docs/performance.md).

The demo server uses a comm-break threshold of 50 ms instead of 10 ms: the demo runs
realtime loops in three Python processes on whatever machine it is given, often a busy
laptop or CI runner; a scheduling hiccup there must not end the demo. A longer hold-up
still stops the robot, as it must; the demo then says so and runs that use case again
(up to 3 times). Everything else is the default.
"""

from __future__ import annotations

import contextlib
import dataclasses
import re
import signal
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

from rich.console import Console
from rich.rule import Rule

from marmctl.control.supervisor import ChildFailed, ChildProcess
from marmctl.errors import MarmError, MissingExtraError
from marmctl.extras import require_simulator

__all__ = ["DEMO_COMM_BREAK_MS", "DEMO_PERIOD_S", "ServerProcess", "demo_trajectory_config",
           "main"]

#: The demo server's comm-break threshold (see the module docstring).
DEMO_COMM_BREAK_MS = 50.0
#: the demo's exit status when this machine held up every attempt of a job (a rate or
#: comm-break trip of the client's own making, each time): EX_TEMPFAIL, "try again"
EXIT_MACHINE_TOO_BUSY = 75
#: The demo's reference period: 2 ms, the paper's top rate (500 Hz) at the band's edge.
#: The rate check judges a window's mean only when its least-squares period agrees
#: (docs/safety.md), so a loop's catch-up after a hiccup does not trip it.
DEMO_PERIOD_S = 0.002
_LISTENING = re.compile(r"listening on udp://([^:\s]+):(\d+)")


class ServerProcess:
    """``marmctl server`` as a child process
    (:class:`~marmctl.control.supervisor.ChildProcess`); :attr:`address` once it listens.

    :param args: the server's options (``--bus ...``).
    :param startup_timeout_s: how long to wait for its "listening" line.
    """

    def __init__(self, args: list[str], startup_timeout_s: float = 30.0) -> None:
        self.args = args
        self.startup_timeout_s = startup_timeout_s
        self.address: tuple[str, int] | None = None
        cmd = [sys.executable, "-c", "import sys; from marmctl.cli import main; "
               "sys.exit(main())", "server", *self.args]
        # SIGINT: the server's safe stop
        self._child = ChildProcess(cmd, stderr="stdout", stop_signal=signal.SIGINT)

    @property
    def log(self) -> list[str]:
        """Everything the server printed so far (stdout and stderr)."""
        return list(self._child.log)

    def start(self) -> ServerProcess:
        """Start it and wait until it listens.

        :raises MarmError: it exited or stayed silent (it is stopped then).
        """
        self._child.start()
        try:
            match = self._child.wait_for_line(_LISTENING, self.startup_timeout_s,
                                              "the server")
        except ChildFailed as exc:
            if exc.exited:
                raise MarmError("the server exited: " + " | ".join(self.log[-5:])) \
                    from None
            raise MarmError(f"the server did not start within "
                            f"{self.startup_timeout_s:g} s") from None
        self.address = (match.group(1), int(match.group(2)))
        return self

    @property
    def pid(self) -> int | None:
        """The child's process id."""
        return self._child.pid

    def stop(self, timeout_s: float = 10.0) -> None:
        """SIGINT (the server's safe stop), then SIGTERM / SIGKILL if needed; reap it."""
        self._child.stop(timeout_s)


def demo_trajectory_config(homing_s: float = 3.0, trajectory_s: float = 2.5,
                           repeat: int = 1) -> object:
    """``configs/trajectory.yaml`` shortened for the demo (a few seconds), at
    :data:`DEMO_PERIOD_S`.

    :raises ConfigError: the configuration is invalid.
    """
    from marmctl.apps.usecase_config import load_trajectory_config

    cfg = load_trajectory_config()
    return dataclasses.replace(cfg, homing_time_s=homing_s, trajectory_time_s=trajectory_s,
                               repeat_trj=repeat, period_ms=DEMO_PERIOD_S * 1e3)


@contextlib.contextmanager
def _stack(err: Console) -> Iterator[ServerProcess]:
    """The server with its simulator, stopped (and reaped) whatever happens."""
    server: ServerProcess | None = None
    try:
        err.print(f"[bold]1/4 starting the server with its simulator[/] (marmctl server "
                  f"--sim: 23 emulated CANopen nodes on the realtime process's bus, "
                  f"comm-break {DEMO_COMM_BREAK_MS:g} ms) ...")
        server = ServerProcess(["--sim", "--port", "0", "--comm-break-ms",
                                f"{DEMO_COMM_BREAK_MS:g}"]).start()
        assert server.address is not None
        err.print(f"[bold]2/4 the server listens[/] on udp://{server.address[0]}:"
                  f"{server.address[1]}")
        yield server
    finally:
        err.print("[bold]4/4 stopping everything the demo started[/] ...")
        if server is not None:
            server.stop()


def main(argv: list[str] | None = None) -> int:
    """Run the demo; returns the exit status (0: both the GMV procedure and the
    trajectory passed)."""
    from marmctl.apps.gmv import GmvConfig, run_gmv
    from marmctl.apps.trajectory_job import run_trajectory
    from marmctl.cli.context import CliContext
    from marmctl.cli.run import JobProgressDisplay
    from marmctl.client import MarmClient
    from marmctl.control.jobs import connect_realtime
    from marmctl.testing import scheduling_stall

    err = Console(stderr=True)
    out = Console()
    try:
        require_simulator("the demo")
    except MissingExtraError as exc:
        err.print(f"demo: {exc}")
        return 1
    started = time.monotonic()
    obj = CliContext(out=out, err=err)
    ok = False
    held_up: list[str] = []  #: the jobs this machine held up on every attempt, and why
    try:
        with _stack(err) as server:
            assert server.address is not None
            err.print("[bold]3/4 the use cases, through the client API[/]")
            address = server.address

            def job(name: str, run: Callable[[MarmClient, Any], Any]) -> Any:
                """One use case on a connection of its own, again (up to 3 times) while
                this machine held the demo up long enough for the server to stop it."""
                for attempt in (1, 2, 3):
                    with MarmClient(*address, client_name="marmctl demo") as client:
                        connect_realtime(client, DEMO_PERIOD_S)
                        with JobProgressDisplay(obj, name) as display:
                            report = run(client, display)
                    why = None if report.ok else scheduling_stall(
                        report, 0.9 * DEMO_COMM_BREAK_MS / 1e3)
                    if why is not None and attempt == 3:
                        held_up.append(f"the {name}: {why}")
                    if why is None or attempt == 3:
                        return report
                    err.print(f"[yellow]this machine held the demo up ({why}); the server "
                              f"stopped the robot, as it must; the {name} once more[/]")
                raise AssertionError("unreachable")

            err.print(Rule("GMV test procedure (figure 11)"))
            gmv_cfg = GmvConfig(torque_duration_s=1.5, ramp_time_s=0.75,
                                period_s=DEMO_PERIOD_S)
            gmv = job("gmv", lambda c, d: run_gmv(c, gmv_cfg, progress=d))
            out.print(gmv.render())
            err.print(Rule("trajectory generator (figure 10 config, shortened)"))
            cfg = demo_trajectory_config()
            traj = job("trajectory", lambda c, d: run_trajectory(
                c, cfg, progress=d))  # type: ignore[arg-type]
            out.print(traj.render())
            ok = gmv.ok and traj.ok
    except KeyboardInterrupt:
        err.print("[yellow]demo interrupted; everything it started is stopped[/]")
        return 130
    except MarmError as exc:
        err.print(f"[red]demo failed:[/] {exc}")
        return 1
    verdict = "[green]PASSED[/]" if ok else "[red]FAILED[/]"
    err.print(f"demo {verdict} in {time.monotonic() - started:.1f} s; everything it started "
              "is stopped")
    if not ok and held_up:
        err.print(f"[yellow]this machine held up every attempt of {'; '.join(held_up)}: "
                  f"the server stopped the robot each time, as it must. Try the demo "
                  f"again on a quieter machine (exit status {EXIT_MACHINE_TOO_BUSY}).[/]")
        return EXIT_MACHINE_TOO_BUSY
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
