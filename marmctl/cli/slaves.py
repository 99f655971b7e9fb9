"""``marmctl slaves``: the bus discovery as a table (or ``--json``).

Per node: id, name, class, EDS file, vendor/product/revision/serial (0x1018 as the
server's discovery read it), NMT state, the age of its latest data and its faults
(the error register 0x1001, read by SDO, plus the drive fault bits, the FT6 status and
the power-board status from the telemetry). Configured nodes that did not answer the
discovery are listed as ``ABSENT``.

The NMT state and the heartbeat age come from the server's heartbeat consumer
(``SlaveInfo.nmt_state``, ``heartbeat_age_s``; ``"nmt_source": "server"``,
``"age_source": "heartbeat"`` in the JSON). A node the server has heard no heartbeat from
yet (``UNKNOWN``) falls back to the process data: a node whose PDO telemetry is fresh is
``OPERATIONAL``, and the age is that of its latest telemetry sample
(``"age_source": "telemetry"``).
"""

from __future__ import annotations

import time
from typing import Any

import click

from marmctl.cli.connection import open_client
from marmctl.cli.context import CliContext
from marmctl.cli.output import emit, make_progress, print_table
from marmctl.cli.robot_config import robot_config
from marmctl.cli.telemetry import require_alive
from marmctl.control.sdo import sdo_read
from marmctl.control.telemetry import FRESH_S, bit_names, node_faults, telemetry_rows
from marmctl.errors import CommandRejected, CommandTimeout, SdoAbortError
from marmctl.od.tables import ERROR_REGISTER_BITS
from marmctl.protocol.messages import NmtState, SdoKey


@click.command()
@click.option("--no-sdo", is_flag=True,
              help="Do not read the error registers (0x1001) by SDO.")
@click.pass_obj
def slaves(obj: CliContext, no_sdo: bool) -> None:
    """Discover the bus: one row per node (id, class, EDS, identity, NMT state, data age,
    faults). Configured nodes that did not answer are shown as ABSENT; a node that
    rebooted under the server shows whether it is re-joining (the server configures it
    again: PDO mapping, 0x1006, heartbeat, NMT start), re-joined, or why that failed."""
    config = robot_config(obj)
    with open_client(obj, describe=True, role="observer") as client:
        require_alive(client)  # in the shell: the last description is history
        desc = client.slaves
        assert desc is not None
        # the telemetry starts with the description: give every stream a moment
        end = time.monotonic() + 1.0
        while time.monotonic() < end and (client.motor_status() is None
                                          or client.server_status() is None):
            time.sleep(0.01)
        time.sleep(0.05)
        error_registers: dict[int, int | str] = {}
        if not no_sdo:
            with make_progress(obj) as progress:
                task = progress.add_task("reading error registers", total=len(desc.slaves))
                for slave in desc.slaves:
                    nid = slave.node_id
                    try:
                        (result,) = sdo_read(client, [SdoKey(nid, "0x1001")])
                        value = result.value
                        error_registers[nid] = int(value) if isinstance(
                            value, (int, float)) else str(value)
                    except SdoAbortError as exc:
                        error_registers[nid] = f"SDO abort 0x{exc.code:08X}"
                    except (CommandRejected, CommandTimeout) as exc:
                        error_registers[nid] = str(exc)
                    progress.advance(task)
        telemetry = telemetry_rows(client)
        now = time.monotonic()
    rows: list[dict[str, Any]] = []
    found = {s.node_id: s for s in desc.slaves}
    for node in config.nodes:
        s: Any = found.get(node.node_id)
        row: dict[str, Any] = {
            "node_id": node.node_id, "name": node.name,
            "device_class": node.device_class.value, "eds": node.eds_path.name,
            "present": s is not None,
            "vendor_id": s.vendor_id if s else None,
            "product_code": s.product_code if s else None,
            "revision": s.revision if s else None,
            "serial_number": s.serial_number if s else None,
        }
        faults: list[str] = []
        nmt = s.nmt_state if s else None
        hb_age = s.heartbeat_age_s if s else None
        tel = telemetry.get(node.node_id)
        age = round(now - tel[2], 4) if tel is not None else None
        if s is None:
            row.update(nmt_state="ABSENT", nmt_source="discovery", age_s=None,
                       age_source=None)
        elif nmt is not None and nmt != NmtState.UNKNOWN:
            row.update(nmt_state=NmtState(nmt).name, nmt_source="server",
                       age_s=None if hb_age is None else round(hb_age, 4),
                       age_source="heartbeat" if hb_age is not None else None)
        else:
            fresh = age is not None and age <= FRESH_S
            row.update(nmt_state="OPERATIONAL" if fresh else "UNKNOWN",
                       nmt_source="telemetry", age_s=age,
                       age_source="telemetry" if age is not None else None)
        if tel is not None:
            faults += node_faults(tel[0], tel[1])
        reg = error_registers.get(node.node_id)
        if isinstance(reg, int):
            faults += bit_names(reg, ERROR_REGISTER_BITS, "error register")
        elif isinstance(reg, str):
            faults.append(f"0x1001 unreadable: {reg}")
        row["error_register"] = reg if s is not None and not no_sdo else None
        rejoin = getattr(s, "rejoin", "") if s is not None else ""
        row["rejoin"] = rejoin  # the server's word after the node rebooted under it
        if rejoin and not rejoin.startswith("re-joined"):
            faults.append(rejoin)  # not usable until configured again
        row["faults"] = faults
        rows.append(row)

    def render() -> None:
        from rich.table import Table

        present = sum(1 for r in rows if r["present"])
        table = Table(title=f"{config.name}: {present} of {len(rows)} configured nodes "
                            "on the bus")
        for col, justify in (("id", "right"), ("name", "left"), ("class", "left"),
                             ("EDS", "left"), ("vendor", "left"), ("product", "left"),
                             ("rev", "left"), ("NMT", "left"), ("age", "right"),
                             ("faults", "left")):
            table.add_column(col, justify=justify)  # type: ignore[arg-type]
        for r in rows:
            hexed = ["—" if r[k] is None else f"0x{r[k]:08X}"
                     for k in ("vendor_id", "product_code", "revision")]
            age = "—" if r["age_s"] is None else f"{r['age_s'] * 1e3:.0f} ms"
            nmt = r["nmt_state"]
            style = "red" if nmt == "ABSENT" or r["faults"] else None
            if r["rejoin"].startswith("re-joined"):
                nmt += f" ({r['rejoin']})"
            table.add_row(str(r["node_id"]), r["name"], r["device_class"], r["eds"],
                          *hexed, nmt, age, ", ".join(r["faults"]) or "none", style=style)
        print_table(obj, table)
        if any(r["nmt_source"] == "telemetry" for r in rows):
            obj.progress("(NMT state and age from the PDO telemetry where the server has "
                         "heard no heartbeat)")

    emit(obj, {"server": f"{obj.host}:{obj.port}", "slaves": rows}, render)
