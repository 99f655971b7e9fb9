"""``marmctl run``: the paper's use cases as jobs (section 4, figures 9 and 10).

* ``marmctl run trajectory [--config F]`` -- the joint-space trajectory generator:
  homing, then homing <-> trajectory ``repeat_trj`` times; reports the tracking error per
  joint (max and RMS) and the reference-stream figures.
* ``marmctl run gravity-comp [--config F] [--duration S]`` -- gravity compensation:
  stiffness and damping ramped to zero while the gravity torques are sent, until the
  duration ends or Ctrl-C, then the gains ramp back and the robot is stopped.

Both connect to the server named by their configuration's ``network`` section unless
``--host`` / ``--port`` (or ``MARM_HOST`` / ``MARM_PORT``) are given. Live progress on
stderr, the report on stdout (``--json`` for JSON). Exit codes: 0 the job passed, 1 it
did not (a bound exceeded, a step failed), 3 timeout, 4 NACK, 6 safety stop, 130
interrupted (after the safe stop).
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import click

from marmctl.cli.connection import open_client
from marmctl.cli.context import CliContext
from marmctl.cli.output import emit, print_table
from marmctl.cli.robot_config import robot_config

__all__ = ["JobProgressDisplay", "run"]


class JobProgressDisplay:
    """Live progress of a job on stderr: a rich progress bar on a terminal, one line per
    phase otherwise (logs, CI, ``make demo`` piped); nothing with ``-q``.

    Use it as the ``progress`` callback of the jobs (a :class:`JobProgress` each call).
    """

    def __init__(self, obj: CliContext, title: str) -> None:
        self.obj = obj
        self.title = title
        self._progress: Any = None
        self._task: Any = None
        self._phase = ""
        self.enabled = obj.verbosity >= 0
        self.live = self.enabled and obj.err.is_terminal

    def __enter__(self) -> JobProgressDisplay:
        if self.live:
            from rich.progress import (
                BarColumn,
                Progress,
                TaskProgressColumn,
                TextColumn,
                TimeElapsedColumn,
            )

            self._progress = Progress(
                TextColumn("[bold]{task.description}"), BarColumn(), TaskProgressColumn(),
                TimeElapsedColumn(), TextColumn("{task.fields[info]}"),
                console=self.obj.err, transient=False)
            self._progress.__enter__()
            self._task = self._progress.add_task(self.title, total=None, info="")
        return self

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.__exit__(None, None, None)
            self._progress = None

    def __call__(self, p: Any) -> None:
        """One :class:`~marmctl.control.progress.JobProgress`."""
        if not self.enabled:
            return
        info = "  ".join(_figure(k, v) for k, v in p.values.items())
        if self._progress is not None:
            self._progress.update(self._task, description=f"{self.title}: {p.phase}",
                                  total=p.total_s, completed=p.t_s, info=info)
        elif p.phase != self._phase:
            total = f"/{p.total_s:.1f}" if p.total_s else ""
            self.obj.err.print(f"  {self.title}: {p.phase} (t = {p.t_s:.1f}{total} s) "
                               f"{info}", highlight=False)
        self._phase = p.phase

    def note(self, message: str) -> None:
        """A line above the bar (or on its own)."""
        if not self.enabled:
            return
        if self._progress is not None:
            self._progress.console.print(message, highlight=False)
        else:
            self.obj.err.print(message, highlight=False)


def _figure(key: str, value: float) -> str:
    if key.endswith("_rad"):
        return f"{key[:-4]} {value * 1e3:.1f} mrad"
    if key.endswith("_hz"):
        return f"{key[:-3]} {value:.0f} Hz"
    return f"{key} {value:.3g}"


def network_context(obj: CliContext, network: Any) -> CliContext:
    """The CLI context with the use-case file's ``network`` (hostname, port, timeout)
    unless ``--host`` / ``--port`` / ``--timeout`` (or their ``MARM_*`` variables) were
    given."""
    ctx = click.get_current_context(silent=True)
    root = ctx.find_root() if ctx is not None else None
    changes: dict[str, Any] = {}

    def given(name: str) -> bool:
        if root is None:
            return False
        source = root.get_parameter_source(name)
        return source not in (None, click.core.ParameterSource.DEFAULT)

    if not given("host"):
        changes["host"] = network.hostname
    if not given("port"):
        changes["port"] = network.port
    if not given("timeout_s"):
        changes["timeout_s"] = network.timeout_s
    return dataclasses.replace(obj, **changes)


@contextlib.contextmanager
def job_session(obj: CliContext) -> Iterator[Any]:
    """``open_client`` (the shared CLI session: keys, shell, safe stop on the way out)
    with the receive thread realtime, without describing the bus (the job does)."""
    from marmctl.control.realtime import realtime_scope

    with realtime_scope(), open_client(obj, describe=False) as client:
        yield client


def exit_for(exception: BaseException | None, ok: bool, interrupted: bool) -> None:
    """Leave with the documented exit code of a job's outcome.

    :raises SystemExit: unless the job passed (``click`` would swallow its own ``Exit``
        under ``standalone_mode=False``; the CLI's runner maps SystemExit to the code).
    """
    from marmctl.cli.errors import exit_code_for
    from marmctl.cli.exit_codes import ExitCode

    if interrupted:
        raise SystemExit(int(ExitCode.INTERRUPTED))
    if exception is not None:
        raise SystemExit(int(exit_code_for(exception)))
    if not ok:
        raise SystemExit(int(ExitCode.ERROR))


@click.group("run")
def run() -> None:
    """Run the paper's use cases as jobs: trajectory generator, gravity compensation."""


@run.command("trajectory")
@click.option("--config", "config_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Trajectory configuration (default configs/trajectory.yaml).")
@click.option("--repeat", type=click.IntRange(0), help="Override repeat_trj.")
@click.option("--bound", "bound_rad", type=click.FloatRange(0.0, min_open=True),
              help="Fail (exit 1) when a joint's max tracking error exceeds this (rad).")
@click.pass_obj
def trajectory(obj: CliContext, config_path: Path | None, repeat: int | None,
               bound_rad: float | None) -> None:
    """Homing, then homing <-> trajectory repeat_trj times (quintic moves), streamed at
    UDP_period_ms; report the tracking error per joint and the reference rate.

    Brakes are released before and engaged after, the configured LEDs are on while
    moving, the motors are stopped at the end. Ctrl-C ends the motion where it is
    (LAST_REF), then stops safely.
    """
    from marmctl.apps.trajectory_job import run_trajectory
    from marmctl.apps.usecase_config import load_trajectory_config
    from marmctl.control.jobs import interrupt_event

    cfg = load_trajectory_config(config_path, robot_config(obj))
    if repeat is not None:
        cfg = dataclasses.replace(cfg, repeat_trj=repeat)
    target = network_context(obj, cfg.network)
    obj.progress(f"trajectory: {len(cfg.joint_ids)} joints, {cfg.control_mode.name.lower()} "
                 f"mode, {cfg.period_ms:g} ms, {cfg.repeat_trj} round trip(s); server "
                 f"{target.host}:{target.port}")
    with job_session(target) as client, interrupt_event() as stop, \
            JobProgressDisplay(obj, "trajectory") as display:
        report = run_trajectory(client, cfg, progress=display, stop_event=stop)
    document = report.to_dict()
    bound_ok = True
    if bound_rad is not None and report.tracking:
        worst = max(report.max_error_rad.values(), default=0.0)
        bound_ok = worst <= bound_rad
        document["bound_rad"] = bound_rad
        document["within_bound"] = bound_ok
    emit(obj, document, lambda: print_table(obj, report.render()))
    if not bound_ok:
        obj.err.print(f"[red]tracking error above the bound {bound_rad} rad[/]")
    exit_for(report.exception, report.ok and bound_ok, report.interrupted)


@run.command("gravity-comp")
@click.option("--config", "config_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Gravity-compensation configuration (default configs/gravity_comp.yaml).")
@click.option("--duration", "duration_s", type=click.FloatRange(0.0, min_open=True),
              help="Seconds at zero gains (default: duration_sec of the file; null = until "
                   "Ctrl-C).")
@click.option("--no-gravity", is_flag=True,
              help="Send zero torque instead of the gravity torque (the arm FALLS: a test "
                   "that the compensation is real; use on the simulator).")
@click.pass_obj
def gravity_comp(obj: CliContext, config_path: Path | None, duration_s: float | None,
                 no_gravity: bool) -> None:
    """Impedance mode, brakes released, stiffness and damping ramped smoothly to zero
    while the gravity torques (pinocchio, URDF, measured positions) are sent every period.

    At the end of the duration or on Ctrl-C the gains ramp back, the impedance controller
    holds the position, the brakes engage and the motors stop. Reports each joint's
    drift at zero gains.
    """
    from marmctl.apps.gravity_job import run_gravity_comp
    from marmctl.apps.usecase_config import load_gravity_config
    from marmctl.control.jobs import interrupt_event

    cfg = load_gravity_config(config_path, robot_config(obj))
    target = network_context(obj, cfg.network)
    duration = cfg.duration_s if duration_s is None else duration_s
    obj.progress(f"gravity compensation: {len(cfg.joints)} joints, {cfg.period_ms:g} ms, "
                 f"ramp {cfg.ramp_time_s:g} s, "
                 + (f"{duration:g} s at zero gains" if duration is not None
                    else "until Ctrl-C") + f"; server {target.host}:{target.port}")
    if no_gravity:
        obj.err.print("[yellow]--no-gravity: zero torque at zero gains: the arm will fall[/]")
    with job_session(target) as client, interrupt_event() as stop, \
            JobProgressDisplay(obj, "gravity-comp") as display:
        report = run_gravity_comp(client, cfg, duration, stop, gravity=not no_gravity,
                                  progress=display)
    emit(obj, report.to_dict(), lambda: print_table(obj, report.render()))
    exit_for(report.exception, report.ok, False)
