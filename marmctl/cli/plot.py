"""``marmctl plot``: draw a recording (tracking, torques, temperatures, reference period)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import click

from marmctl.cli.context import CliContext
from marmctl.cli.ids import DRIVE_IDS
from marmctl.cli.output import dump_json

if TYPE_CHECKING:
    from marmctl.recording.reader import Recording


def _one_step(recording: Recording, path: Path, step: str) -> tuple[Recording, str]:
    """The part of ``recording`` during ``step`` and a title naming it.

    :raises RecordingError: no such step (the message lists the recorded ones).
    """
    part = recording.step(step)
    info = next(s for s in recording.steps() if step in (s["name"], str(s["step"])))
    start, end = recording.step_range(step)
    title = (f"{path.name}: step {info['step']} {info['name']!r} ({info['kind']}"
             + (f", {info['status']}" if info["status"] else "")
             + f"), {(end - start) * 1e-9:.2f} s")
    return part, title


@click.command()
@click.argument("path", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--joints", type=DRIVE_IDS, metavar="IDS",
              help="The joints to draw, e.g. 11,12 or arm2 (default: the first 6 "
                   "recorded).")
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path),
              help="The PNG to write (default: PATH with .png).")
@click.option("--show", is_flag=True,
              help="Open an interactive window (when a display is available; otherwise "
                   "the PNG is written).")
@click.option("--window", type=click.IntRange(1), default=100, show_default=True,
              help="Rolling-mean window of the period panel.")
@click.option("--step", "step", metavar="NAME|N",
              help="Only this step of a procedure recording (`procedure run --record`): "
                   "its name or number in the report.")
@click.pass_obj
def plot(obj: CliContext, path: Path, joints: tuple[int, ...] | None, output: Path | None,
         show: bool, window: int, step: str | None) -> None:
    """Plot a recording (.mcap or .csv): position vs reference, torque, temperatures and
    the reference period with its rolling mean and the 2.0-4.44 ms band (the paper's
    figure 7). Prints the PNG written. --step cuts one step of a procedure recording out
    by its start and end on /marm/procedure."""
    from marmctl.recording.plots import interactive_available, plot_recording
    from marmctl.recording.reader import load_recording

    obj = obj if obj is not None else CliContext()
    recording = load_recording(path)
    if not recording.complete:
        obj.progress(f"warning: {path} is incomplete ({recording.problem}); "
                     "plotting what could be read")
    if show and not interactive_available():
        obj.progress("no display available: writing a PNG instead of opening a window")
        show = False
    title = None
    if step is not None:
        recording, title = _one_step(recording, path, step)
    written = plot_recording(recording, list(joints) if joints else None, output,
                             show=show, window=window, title=title)
    if obj.json:
        click.echo(dump_json({"output": None if written is None else str(written),
                              "shown": show, **recording.describe()}))
    elif written is not None:
        click.echo(str(written))
