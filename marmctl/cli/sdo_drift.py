"""``marmctl sdo drift NODE [--dcf FILE]``: EDS default vs DCF value vs live value.

The DCF is the given file, else the last dump (``node_<N>.dcf`` in ``--dumps DIR``, the
current directory by default: what ``sdo dump N -o DIR`` writes), else none (live vs
EDS). Exit 0 when nothing that matters differs, 1 otherwise (see
:mod:`marmctl.calibration.drift` for what counts).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from marmctl.cli.connection import open_client
from marmctl.cli.context import CliContext
from marmctl.cli.exit_codes import ExitCode
from marmctl.cli.ids import NODE
from marmctl.cli.output import emit, print_table
from marmctl.cli.robot_config import load_dictionaries
from marmctl.cli.sdo_calibration import jsonable
from marmctl.control.sdo import format_value

__all__ = ["DRIFT_COMMANDS"]


@click.command("drift")
@click.argument("node", metavar="NODE", type=NODE)
@click.option("--dcf", "dcf_file", type=click.Path(exists=True, dir_okay=False,
                                                   path_type=Path),
              help="The DCF to compare with (default: the last dump, node_<N>.dcf in "
                   "--dumps).")
@click.option("--dumps", "dumps_dir", type=click.Path(file_okay=False, path_type=Path),
              default=Path("."), show_default=True,
              help="Where the last dump of each node is (node_<N>.dcf).")
@click.option("--all", "show_all", is_flag=True,
              help="List every readable object, not only those that differ.")
@click.option("--json", "json_here", is_flag=True, help="JSON on stdout (as the global "
                                                        "--json).")
@click.pass_obj
def drift_command(obj: CliContext, node: int, dcf_file: Path | None, dumps_dir: Path,
                  show_all: bool, json_here: bool) -> None:
    """EDS default vs DCF value vs live value of every readable object of NODE, what
    differs and why it matters (stored by 0x1010, lost at a reset, PDO-mapped, the
    device's own).

    Exit 0 when nothing that matters differs from the reference (the DCF, else the
    EDS default), 1 otherwise.
    """
    from marmctl.calibration.drift import default_dcf, drift

    if json_here:
        obj.json = True
    path = dcf_file if dcf_file is not None else default_dcf(node, dumps_dir)
    dicts = load_dictionaries(obj)
    with open_client(obj, describe=False, role="observer") as client:
        rows, dcf = drift(client, node, dicts, path, reply_timeout_s=obj.timeout_s)
    counted = [r for r in rows if r.counted]
    shown = rows if show_all else [r for r in rows if r.differs or r.error]
    if dcf is not None:
        for warning in dcf.warnings:
            click.echo(f"marmctl: warning: {warning}", err=True)
    document = {
        "node": node, "dcf": str(path) if path is not None else None,
        "differs": len(counted),
        "objects": [{"index": r.index, "subindex": r.sub, "address": r.address,
                     "name": r.name, "data_type": r.data_type, "access": r.access,
                     "default": jsonable(r.default), "dcf": jsonable(r.dcf),
                     "live": jsonable(r.live), "differs": list(r.differs), "why": r.why,
                     "counted": r.counted, "error": r.error} for r in shown]}

    def render() -> None:
        from rich.table import Table
        from rich.text import Text

        against = f"{path.name}" if path is not None else "no DCF"
        table = Table(title=f"node {node}: EDS vs {against} vs live — {len(counted)} "
                            "difference(s) that matter")
        for col in ("address", "name", "EDS default", "DCF", "live", "differs", "why"):
            table.add_column(col)
        for r in shown:
            live = f"error: {r.error}" if r.error else _cell(r.live, r.data_type)
            mark = ", ".join(r.differs) + ("" if r.counted or not r.differs else
                                           " (not counted)")
            table.add_row(*(Text(c) for c in (r.address, r.name, _cell(r.default, r.data_type),
                                             _cell(r.dcf, r.data_type), live, mark, r.why)))
        print_table(obj, table)
        if obj.verbosity >= 0:  # a summary, like progress: -q drops it
            click.echo(f"node {node}: {len(counted)} difference(s) that matter, compared "
                       f"with {'the DCF ' + str(path) if path is not None else 'the EDS defaults'}",
                       err=True)

    emit(obj, document, render)
    if counted:
        raise click.exceptions.Exit(int(ExitCode.ERROR))


def _cell(value: Any, data_type: str) -> str:
    return "" if value is None else format_value(value, data_type)


DRIFT_COMMANDS: list[click.Command] = [drift_command]
