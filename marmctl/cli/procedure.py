"""``marmctl procedure``: scripted test procedures and the GMV test procedure.

* ``marmctl procedure run NAME|FILE [--junit F] [--json]`` -- run a procedure: ``gmv``
  (the built-in GMV test procedure, paper figure 11), a name from ``configs/procedures/``
  (``smoke``, ``calibration_check``) or a YAML file. Each step is shown as it ends; the
  report goes to stdout (``--json``: JSON), ``--junit F`` writes a JUnit XML file for
  CI. Any failing step runs the stop procedure (brakes engaged, motors stopped) first.
  Exit code 0 only if every step passed; 1 otherwise; 130 interrupted (after the stop).
* ``marmctl procedure list`` -- the procedures it knows.
* ``marmctl procedure check FILE`` -- validate a file without a robot (file:line errors).

The format is documented in ``docs/procedures.md``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from marmctl.cli.connection import connect
from marmctl.cli.context import CliContext
from marmctl.cli.output import emit, print_table
from marmctl.cli.robot_config import robot_config

__all__ = ["BUILTIN", "PROCEDURES_DIR", "procedure", "resolve"]

#: Where ``procedure run NAME`` looks for ``NAME.yaml``.
PROCEDURES_DIR = Path(__file__).resolve().parents[2] / "configs" / "procedures"
#: Built-in procedures (implemented in Python): name -> description.
BUILTIN = {"gmv": "the GMV test procedure (paper figure 11): impedance, brake release "
                  "without waiting, gravity torques, torque trajectory or stop procedure"}


def resolve(name: str) -> Path | str:
    """``gmv`` (built-in), a file path, or ``configs/procedures/NAME.yaml``.

    :raises click.BadParameter: none of these.
    """
    if name in BUILTIN:
        return name
    path = Path(name)
    if path.is_file():
        return path
    for candidate in (PROCEDURES_DIR / name, PROCEDURES_DIR / f"{name}.yaml"):
        if candidate.is_file():
            return candidate
    known = ", ".join([*BUILTIN, *(p.stem for p in sorted(PROCEDURES_DIR.glob("*.yaml")))])
    raise click.BadParameter(f"no procedure {name!r}: not a file, not a built-in and not "
                             f"in {PROCEDURES_DIR} (known: {known})", param_hint="NAME|FILE")


def _display_path(path: Path) -> str:
    """``configs/procedures/smoke.yaml`` (relative to the working directory if inside)."""
    try:
        return str(path.resolve().relative_to(Path.cwd()))
    except ValueError:
        return str(path)


class _StepPrinter:
    """Each step on stderr as it ends (``-q``: nothing)."""

    def __init__(self, obj: CliContext, display: Any) -> None:
        self.obj = obj
        self.display = display

    def __call__(self, result: Any, finished: bool) -> None:
        if not finished:
            return
        style = {"passed": "green", "failed": "red", "error": "red",
                 "skipped": "yellow"}[result.status.value]
        tag = "(stop) " if result.stop_procedure else ""
        from rich.markup import escape

        self.display.note(f"  [{style}]{result.status.value.upper():7}[/] "
                          f"{result.index:2d} {escape(tag + result.name)} "
                          f"[dim]({result.kind}, {result.duration_s:.2f} s)[/] "
                          f"{escape(result.message)}")


def _client(obj: CliContext) -> Any:
    """A MarmClient for the global --host/--port/--timeout and key (not connected: the
    procedure's ``connect`` step connects)."""
    from marmctl.client import MarmClient

    authenticator = None
    try:
        from marmctl.protocol.auth import HmacAuthenticator, load_key

        key = load_key(obj.key_file)
        authenticator = HmacAuthenticator(key) if key is not None else None
    except ImportError:  # pragma: no cover - no authentication in this build
        pass
    from marmctl.motion_limits import MotionLimits

    return MarmClient(obj.host, obj.port, timeout_s=obj.timeout_s,
                      authenticator=authenticator, client_name="marmctl procedure",
                      motion_limits=lambda: MotionLimits.default(obj.config_path))


def _confirm(obj: CliContext) -> Callable[[Any], None]:
    """Against a real robot, ask first (or need --yes), before the progress display: a
    short observer connection learns from the CONNECT reply whether the server runs the
    simulator. Returns the check the run's own connection repeats (without asking): it
    refuses when the server could not be asked here or answers otherwise there."""
    from marmctl.cli.gating import confirm_real_robot
    from marmctl.errors import MarmError

    asked: Any = None
    if not obj.yes:
        try:
            probe = connect(obj, "observer", "marmctl procedure (probe)")
        except MarmError:
            probe = None  # unreachable: the run's connect step reports it
        if probe is not None:
            try:
                asked = probe.server_info
            finally:
                probe.stop_client()
            confirm_real_robot(obj, asked, "procedure run")

    def again(info: Any) -> None:
        if asked is None or bool(info.simulator) != bool(asked.simulator):
            confirm_real_robot(obj, info, "procedure run", interactive=False)

    return again


@click.group("procedure")
def procedure() -> None:
    """Scripted test procedures (YAML steps + expectations) and the GMV test procedure."""


@procedure.command("run")
@click.argument("name")
@click.option("--junit", "junit_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Write the report as JUnit XML here (one test case per step).")
@click.option("--json", "json_flag", is_flag=True, help="The report as JSON on stdout.")
@click.option("--record", "record_path", metavar="FILE.mcap|.csv",
              type=click.Path(dir_okay=False, path_type=Path),
              help="Record the whole run: telemetry and, in MCAP, each step's start and "
                   "end (topic /marm/procedure; `marmctl plot FILE --step NAME`).")
@click.option("--dcf", "dcf_paths", metavar="FILE", multiple=True,
              type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="A DCF loaded on the robot: its SHA-256 goes into the report's robot "
                   "section (repeatable).")
@click.pass_obj
def run_cmd(obj: CliContext, name: str, junit_path: Path | None, json_flag: bool,
            record_path: Path | None, dcf_paths: tuple[Path, ...]) -> None:
    """Run NAME (gmv, a name in configs/procedures/) or FILE (a procedure YAML).

    The report opens with the robot under test (server version, simulator or real, the
    nodes' 0x1018 identities, EDS/DCF SHA-256, marmctl's version); every check is a
    named measurement (value, unit, limits). Exit code 0 only if every step passed.
    """
    from marmctl.cli.exit_codes import ExitCode
    from marmctl.cli.run import JobProgressDisplay
    from marmctl.control.jobs import interrupt_event

    what = resolve(name)
    if record_path is not None:
        if isinstance(what, str):
            raise click.UsageError("--record is for procedure files (the built-in gmv "
                                   "has no steps to mark); use `marmctl record`")
        if record_path.suffix.lower() not in (".mcap", ".csv"):
            raise click.BadParameter(f"{record_path}: the suffix must be .mcap or .csv",
                                     param_hint="--record")
    robot = robot_config(obj)
    confirm = _confirm(obj)
    client = _client(obj)
    title = what if isinstance(what, str) else what.stem
    report = None
    try:
        with interrupt_event() as stop, JobProgressDisplay(obj, title) as display:
            printer = _StepPrinter(obj, display)
            if isinstance(what, str):
                from marmctl.apps.gmv import GmvConfig, run_gmv

                display.note(f"procedure gmv (built-in): {BUILTIN['gmv']}; server "
                             f"{obj.host}:{obj.port}")
                report = run_gmv(client, GmvConfig(), progress=display, stop_event=stop)
                for step in report.steps:
                    printer(step, True)
            else:
                from marmctl.procedures.runner import run_procedure
                from marmctl.procedures.schema import load_procedure

                proc = load_procedure(what, robot)
                display.note(f"procedure {proc.name} ({what}): {len(proc.steps)} steps; "
                             f"server {obj.host}:{obj.port}")
                report = run_procedure(client, proc, robot=robot, progress=display,
                                       on_step=printer, stop_event=stop,
                                       dcf_paths=dcf_paths, record_path=record_path,
                                       confirm=confirm)
    finally:
        client.stop_client()
    if record_path is not None:
        obj.progress(f"recording written to {record_path}")
    if junit_path is not None:
        junit_path.write_text(report.to_junit_xml(), encoding="utf-8")
        obj.progress(f"JUnit report written to {junit_path}")
    if json_flag and not obj.json:
        click.echo(report.to_json())
    else:
        emit(obj, report.to_dict(), lambda: print_table(obj, report.render()))
    if not report.ok:
        interrupted = report.stop_reason == "interrupted (Ctrl-C)" or any(
            s.message == "interrupted (Ctrl-C)" for s in report.steps)
        raise SystemExit(int(ExitCode.INTERRUPTED if interrupted else ExitCode.ERROR))


@procedure.command("list")
@click.pass_obj
def list_cmd(obj: CliContext) -> None:
    """The procedures `procedure run NAME` knows (built-in and configs/procedures/)."""
    from rich.table import Table

    from marmctl.errors import ConfigError
    from marmctl.procedures.schema import load_procedure

    rows: list[dict[str, Any]] = [
        {"name": n, "source": "built-in", "steps": None, "description": d, "valid": True,
         "shadowed_by": None}
        for n, d in BUILTIN.items()]
    robot = robot_config(obj)
    for path in sorted(PROCEDURES_DIR.glob("*.yaml")):
        # how to run it: the name, unless a built-in has that name (then the path:
        # `procedure run NAME` resolves the built-in first)
        shadowed = path.stem in BUILTIN
        run_as = _display_path(path) if shadowed else path.stem
        row: dict[str, Any] = {"name": run_as, "source": _display_path(path),
                               "shadowed_by": f"built-in {path.stem}" if shadowed else None}
        try:
            proc = load_procedure(path, robot)
            row.update(steps=len(proc.steps), description=proc.description, valid=True)
        except ConfigError as exc:
            row.update(steps=None, description=f"INVALID: {exc}", valid=False)
        rows.append(row)

    def render() -> None:
        table = Table(title="procedures (marmctl procedure run NAME)", title_justify="left")
        for col in ("name", "steps", "description", "source"):
            table.add_column(col)
        for r in rows:
            table.add_row(r["name"], "-" if r["steps"] is None else str(r["steps"]),
                          r["description"], r["source"])
        print_table(obj, table)
        for r in rows:
            if r["shadowed_by"]:
                stem = Path(r["source"]).stem
                obj.out.print(f"`procedure run {stem}` runs the {r['shadowed_by']}; "
                              f"{r['source']} runs by its path", highlight=False)

    emit(obj, rows, render)


@procedure.command("check")
@click.argument("name")
@click.pass_obj
def check_cmd(obj: CliContext, name: str) -> None:
    """Validate a procedure file without a robot: every key, type, id, literal targets
    and gains against the URDF and EDS limits, and the order of the steps. Every error
    is reported, one line each with the file and the line. Exit 0 when valid."""
    from marmctl.procedures.schema import load_procedure

    what = resolve(name)
    if isinstance(what, str):
        emit(obj, {"name": what, "valid": True, "builtin": True},
             lambda: obj.out.print(f"{what}: built-in procedure (nothing to check)"))
        return
    proc = load_procedure(what, robot_config(obj))  # ConfigError -> exit 1, file:line
    doc = {"name": proc.name, "file": str(what), "valid": True, "period_ms": proc.period_ms,
           "steps": [{"index": i + 1, "kind": s.kind, "name": s.name, "line": s.line}
                     for i, s in enumerate(proc.steps)]}
    emit(obj, doc, lambda: obj.out.print(
        f"{what}: OK, procedure {proc.name!r}, {len(proc.steps)} steps at "
        f"{proc.period_ms:g} ms"))
