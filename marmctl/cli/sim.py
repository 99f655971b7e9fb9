"""``marmctl sim``: the emulated MARM in realtime, on a simulated CAN bus others can join."""

from __future__ import annotations

from pathlib import Path

import click

from marmctl.cli.context import CliContext


@click.command()
@click.option("--port", "bus_port", type=click.IntRange(0, 65535), default=29536,
              show_default=True, help="TCP port of the marmsim bus hub on 127.0.0.1 (0 = any).")
@click.option("--state-dir", type=click.Path(file_okay=False, path_type=Path),
              help="Where the emulated nodes keep stored parameters (0x1010).")
@click.pass_obj
def sim(obj: CliContext, bus_port: int, state_dir: Path | None) -> None:
    """Start the realtime simulator: 23 emulated CANopen nodes over robot physics.

    It hosts a `marmsim` bus hub on 127.0.0.1 and prints the python-can parameters to
    join it (the server, can.logger, can.viewer or a canopen Network can all join at
    once). Ctrl-C stops it cleanly.
    """
    from slave_emulators.__main__ import main as run_bench

    argv = ["--port", str(bus_port)]
    if obj.config_path is not None:
        argv += ["--config", str(obj.config_path)]
    if state_dir is not None:
        argv += ["--state-dir", str(state_dir)]
    raise SystemExit(run_bench(argv))
