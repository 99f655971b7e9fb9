"""``marmctl sim``: the emulated MARM in realtime, on a simulated CAN bus others can join,
or some of its nodes beside real ones on any python-can bus (partial HIL)."""

from __future__ import annotations

from pathlib import Path

import click

from marmctl.cli.context import CliContext
from marmctl.cli.robot_config import robot_config_at
from marmctl.control.ids import format_ids, parse_ids
from marmctl.extras import require_simulator


@click.command()
@click.option("--port", "bus_port", type=click.IntRange(0, 65535), default=29536,
              show_default=True, help="TCP port of the marmsim bus hub on 127.0.0.1 (0 = any).")
@click.option("--bus", "bus_spec", metavar="IFACE:CHANNEL",
              help="Join this python-can bus instead of hosting a hub: marmsim:HOST:PORT "
              "(another `marmctl sim`), socketcan:can0 (beside real drives), ...")
@click.option("--nodes", "node_ids", metavar="IDS",
              help="Emulate only these nodes (e.g. arm2,arm3,40,41); the others are real "
              "or another simulator's. Default: all.")
@click.option("--state-dir", type=click.Path(file_okay=False, path_type=Path),
              help="Where the emulated nodes keep stored parameters (0x1010).")
@click.pass_obj
def sim(obj: CliContext, bus_port: int, bus_spec: str | None, node_ids: str | None,
        state_dir: Path | None) -> None:
    """Start the realtime simulator: 23 emulated CANopen nodes over robot physics.

    It hosts a `marmsim` bus hub on 127.0.0.1 and prints the python-can parameters to
    join it (the server, can.logger, can.viewer or a canopen Network can all join at
    once). Ctrl-C stops it cleanly.

    Partial hardware in the loop: `--nodes IDS` emulates only the named nodes and
    `--bus IFACE:CHANNEL` puts them on any python-can bus, e.g. one real arm on
    socketcan:can0 and the rest emulated beside it:

        marmctl sim --bus socketcan:can0 --nodes arm2,arm3,40,41

    The physics still simulates the whole robot: the joints of the drives not emulated
    here stay where their engaged brakes hold them (a sensor emulated here sees those).
    """
    require_simulator("marmctl sim")
    from slave_emulators.__main__ import main as run_emulator

    ctx = click.get_current_context()
    if bus_spec is not None:
        if ctx.get_parameter_source("bus_port") is not click.core.ParameterSource.DEFAULT:
            raise click.UsageError("--port is the port of a hub of its own; with --bus "
                                   "there is none: give one or the other")
        argv = ["--bus", bus_spec]  # the emulator checks its form (exit 2, a message)
    else:
        argv = ["--port", str(bus_port)]
    if node_ids is not None:
        try:
            ids = parse_ids(node_ids, robot_config_at(obj.config_path), kind="node")
        except ValueError as exc:
            raise click.BadParameter(str(exc), param_hint="--nodes") from None
        argv += ["--nodes", format_ids(ids).replace(" ", "")]
    if obj.config_path is not None:
        argv += ["--config", str(obj.config_path)]
    if state_dir is not None:
        argv += ["--state-dir", str(state_dir)]
    raise SystemExit(run_emulator(argv))
