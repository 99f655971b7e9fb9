"""``make demo``: the main job, end to end, on the built-in simulator.

It starts the realtime simulator in its own process (23 emulated CANopen nodes on a
marmsim bus), joins the bus as the CANopen master, discovers the nodes and shows them
with their identities, then stops everything it started.
"""

from __future__ import annotations

import sys
import time

import can
from rich.console import Console
from rich.table import Table

from marmctl.config import load_robot_config
from marmctl.errors import MarmError
from marmctl.master import Master
from marmctl.master.discovery import DiscoveryReport
from marmctl.sim_process import SimProcess


def slaves_table(report: DiscoveryReport) -> Table:
    """The discovered nodes as a rich table."""
    table = Table(title=f"{len(report.found)} nodes found in {report.elapsed_s * 1e3:.0f} ms")
    for column in ("id", "name", "class", "EDS", "vendor", "product", "revision", "serial",
                   "NMT"):
        table.add_column(column, justify="right" if column == "id" else "left")
    for node in report.found:
        ident = node.identity
        table.add_row(
            str(node.node_id), node.name, node.device_class, node.eds,
            f"0x{ident.vendor_id or 0:08X}", f"0x{ident.product_code or 0:08X}",
            f"0x{ident.revision or 0:08X}", f"0x{ident.serial or 0:08X}",
            node.nmt_state.name if node.nmt_state is not None else "-",
        )
    return table


def main() -> int:
    """Run the demo; returns the exit status."""
    err = Console(stderr=True)
    out = Console()
    started = time.monotonic()
    config = load_robot_config()
    try:
        err.print("[bold]starting the simulator[/] (23 emulated nodes, realtime, marmsim bus)")
        with SimProcess() as sim:
            err.print(f"simulator ready on {sim.channel}; joining the bus as CANopen master")
            bus = can.Bus(**sim.bus_kwargs)  # type: ignore[arg-type]
            try:
                with Master(config, bus) as master:
                    report = master.discover(listen_s=0.25)
                    out.print(slaves_table(report))
                    for problem in report.problems():
                        err.print(f"[yellow]{problem}[/]")
            finally:
                bus.shutdown()
    except MarmError as exc:
        err.print(f"[red]demo failed:[/] {exc}")
        return 1
    err.print(f"demo done in {time.monotonic() - started:.1f} s; everything it started is stopped")
    return 0 if report.ok else 1


if __name__ == "__main__":
    sys.exit(main())
