"""``marmctl sdo dump|diff|load|rollback``: calibration sessions (docs/calibration.md).

The commands are collected in :data:`CALIBRATION_COMMANDS`; the ``sdo`` group adds them.
Data (DCF text, tables, ``--json``) goes to stdout; progress bars and hints to stderr.
Expected failures are marmctl errors, mapped to exit codes by :mod:`marmctl.cli.errors`
(a calibration error is 1, values refused before writing 2, an SDO abort 5, a timeout 3,
Ctrl-C 130; ``diff`` exits 1 when something differs).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import click
from rich.progress import Progress
from rich.table import Table

from marmctl.calibration import dcf as dcf_module
from marmctl.calibration.errors import CalibrationError
from marmctl.calibration.session import (
    DEFAULT_JOURNAL_DIR,
    Change,
    Difference,
    LoadReport,
    NodeDump,
    Restore,
    RollbackReport,
)
from marmctl.calibration.session import diff as diff_session
from marmctl.calibration.session import dump as dump_session
from marmctl.calibration.session import load as load_session
from marmctl.calibration.session import rollback as rollback_session
from marmctl.cli.connection import open_client
from marmctl.cli.context import CliContext
from marmctl.cli.ids import IDS, NODE
from marmctl.cli.output import dump_json, make_progress, print_table
from marmctl.cli.robot_config import load_dictionaries, robot_config
from marmctl.od.dictionary import EdsDictionary

__all__ = ["CALIBRATION_COMMANDS"]

#: The exit status of ``sdo diff`` when something differs (as diff(1)); 0 when nothing.
_DIFFERS = 1


# --- helpers ----------------------------------------------------------------------------


def _progress(obj: CliContext, enabled: bool = True) -> Progress:
    progress = make_progress(obj)
    if obj.json or not enabled:
        progress.disable = True
    return progress


def _show(value: Any, data_type: str = "") -> str:
    if value is None:
        return "—"
    if isinstance(value, bytes):
        return value.hex() or '""'
    if isinstance(value, float):
        if data_type == "REAL32":
            return dcf_module.real32_text(value)
        return repr(value)
    if isinstance(value, str):
        return repr(value) if value == "" or value != value.strip() else value
    return str(value)


def jsonable(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.hex()
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    return value


# --- dump -------------------------------------------------------------------------------


def _dump_to_stdout(obj: CliContext, dictionary: EdsDictionary, node: int, name: str,
                    network: str, result: NodeDump) -> None:
    if obj.json:
        click.echo(dump_json({
            "node": node, "name": name,
            "values": {f"0x{i:04X}:{s}": jsonable(v)
                       for (i, s), v in sorted(result.values.items())},
            "unread": {f"0x{i:04X}:{s}": why for (i, s), why in sorted(result.errors.items())}}))
        return
    text, _, _ = dcf_module.render_dcf(dictionary, node, result.values,
                                       file_name=f"node_{node}.dcf", node_name=name,
                                       network_name=network, unread=result.errors)
    click.echo(text, nl=False)


@click.command("dump")
@click.argument("nodes", metavar="NODE|all", type=IDS)
@click.option("-o", "--output", type=click.Path(path_type=Path),
              help="A .dcf file (one node) or a directory (node_<id>.dcf per node); "
                   "without it, one node's DCF goes to stdout.")
@click.option("--force", is_flag=True, help="Overwrite existing DCF files.")
@click.pass_obj
def dump_command(obj: CliContext, nodes: tuple[int, ...], output: Path | None,
                 force: bool) -> None:
    """Dump nodes into CiA 306 DCF files (the live values).

    NODE is ids, names, ranges, arm1..arm3, 'base' (the IMU and power board) or 'all'.
    Every readable object is read;
    ParameterValue holds the live value of each entry, [DeviceComissioning] the node id,
    name and bit rate. canopen (import_od) and other CANopen tools read the file.
    Files are written atomically (a crash leaves the old file or the new one).
    """
    config = robot_config(obj)
    ids = list(nodes)
    if output is None and len(ids) > 1:
        raise click.BadParameter("several nodes need -o DIRECTORY", param_hint="-o")
    single_file = output is not None and output.suffix.lower() == ".dcf"
    if single_file and len(ids) > 1:
        raise click.BadParameter(f"{output} is one file but {len(ids)} nodes are dumped: "
                                 "give a directory", param_hint="-o")
    targets: dict[int, Path] = {}
    if output is not None:
        for node in ids:
            targets[node] = output if single_file else output / f"node_{node}.dcf"
        existing = [p for p in targets.values() if p.exists()]
        if existing and not force:
            raise click.BadParameter(f"{existing[0]} exists (use --force to overwrite)",
                                     param_hint="-o")
        folder = output.parent if single_file else output
        folder.mkdir(parents=True, exist_ok=True)
    dicts = load_dictionaries(obj)
    rows: list[dict[str, Any]] = []
    failed: list[int] = []
    with open_client(obj, describe=False, role="observer") as client, \
            _progress(obj, len(ids) > 1) as progress:
        task = progress.add_task("dump", total=len(ids))
        for done, node in enumerate(ids):  # each file is written as soon as it is read
            progress.update(task, completed=done, description=f"dump node {node}")
            result = dump_session(client, [node], dicts,
                                  reply_timeout_s=obj.timeout_s)[node]
            name = config.node(node).name
            if not result.ok:
                failed.append(node)
                rows.append({"node": node, "name": name, "file": None, "values": 0,
                             "unread": 0, "sha256": None, "error": result.failed})
                continue
            if output is None:
                _dump_to_stdout(obj, dicts[node], node, name, config.name, result)
                continue
            if result.errors:
                listed = ", ".join(f"0x{i:04X}:{s}" for i, s in sorted(result.errors))
                obj.err.print(f"warning: node {node}: {len(result.errors)} object(s) could "
                              f"not be read and have no ParameterValue: {listed}",
                              highlight=False)
            written = dcf_module.write_dcf(targets[node], dicts[node], node, result.values,
                                           node_name=name, network_name=config.name,
                                           unread=result.errors)
            rows.append({"node": node, "name": name, "file": str(written.path),
                         "values": written.values, "unread": len(result.errors),
                         "sha256": written.sha256, "error": ""})
    if output is not None:
        if obj.json:
            click.echo(dump_json({"files": rows}))
        else:
            table = Table("node", "name", "values", "unread", "error")
            table.add_column("file", overflow="fold")
            for row in rows:
                table.add_row(str(row["node"]), row["name"], str(row["values"]),
                              str(row["unread"]), row["error"], row["file"] or "—")
            print_table(obj, table)
    if failed:
        raise CalibrationError(f"{len(failed)} node(s) could not be read: "
                               + ", ".join(map(str, failed)))


# --- diff -------------------------------------------------------------------------------


def _difference_json(d: Difference) -> dict[str, Any]:
    return {"node": d.node, "object": d.address, "name": d.name, "data_type": d.data_type,
            "access": d.access, "file": jsonable(d.file_value),
            "live": jsonable(d.live_value), "action": d.action, "error": d.error}


@click.command("diff")
@click.argument("node", metavar="NODE", type=NODE)
@click.argument("dcf_file", metavar="FILE.dcf",
                type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--all", "include_readonly", is_flag=True,
              help="Also compare read-only entries (measurements differ all the time).")
@click.option("--include-volatile", is_flag=True,
              help="Show the actions of a load with --include-volatile.")
@click.pass_context
def diff_command(ctx: click.Context, node: int, dcf_file: Path, include_readonly: bool,
                 include_volatile: bool) -> None:
    """Show what differs between FILE.dcf and NODE; exit 0 when nothing differs, 1 when
    something does (as diff(1)).

    The live values are read and compared with the file's ParameterValue entries
    (writable ones; --all adds the read-only ones). The action column says what
    `marmctl sdo load` would do with each entry: load, skip (why), or refused (why: a
    value load would refuse, and with it the whole file).
    """
    obj: CliContext = ctx.obj
    target = node
    dicts = load_dictionaries(obj)
    parsed = dcf_module.read_dcf(dcf_file, dicts[target], node_id=target)
    with open_client(obj, describe=False, role="observer") as client:
        differences = diff_session(client, target, parsed, dictionaries=dicts,
                                   include_readonly=include_readonly,
                                   include_volatile=include_volatile,
                                   reply_timeout_s=obj.timeout_s)
    if obj.json:
        click.echo(dump_json({"node": target, "file": str(dcf_file),
                              "sha256": parsed.sha256,
                              "differences": [_difference_json(d) for d in differences]}))
    elif not differences:
        obj.out.print(f"node {target} matches {dcf_file} ({len(parsed.values)} values)",
                      highlight=False)
    else:
        table = Table("object", "name", "file", "live", "action",
                      title=f"node {target} vs {dcf_file}")
        for d in differences:
            live = _show(d.live_value, d.data_type) if not d.error else f"error: {d.error}"
            table.add_row(d.address, d.name, _show(d.file_value, d.data_type), live,
                          d.action)
        print_table(obj, table)
    if differences:
        ctx.exit(_DIFFERS)


# --- load -------------------------------------------------------------------------------


def _change_json(c: Change) -> dict[str, Any]:
    return {"node": c.node, "object": c.address, "name": c.name, "data_type": c.data_type,
            "old": jsonable(c.old), "new": jsonable(c.new), "status": c.status,
            "read_back": jsonable(c.read_back), "error": c.error, "file": c.file}


def _load_json(report: LoadReport) -> dict[str, Any]:
    return {"status": report.status, "dry_run": report.dry_run,
            "journal": str(report.journal) if report.journal else None,
            "files": [{"path": str(f.path), "sha256": f.sha256, "node": f.node,
                       "values": f.values, "skipped": f.skipped} for f in report.files],
            "changes": [_change_json(c) for c in report.changes],
            "unchanged": report.unchanged, "stored": report.stored,
            "warnings": report.warnings}


@click.command("load")
@click.argument("dcf_files", metavar="FILE.dcf...", nargs=-1, required=True,
                type=click.Path(exists=True, path_type=Path))
@click.option("--node", metavar="NODE", type=NODE,
              help="Write to this node instead of the file's NodeID (one file only).")
@click.option("--dry-run", is_flag=True, help="Show what would be written; write nothing.")
@click.option("--store", is_flag=True,
              help="Store the parameters afterwards (0x1010:1 = 'save').")
@click.option("--journal-dir", type=click.Path(file_okay=False, path_type=Path),
              default=DEFAULT_JOURNAL_DIR, show_default=True,
              help="Where the journal of this load is kept.")
@click.option("--include-volatile", is_flag=True,
              help="Also write writable entries that are not stored parameters.")
@click.pass_obj
def load_command(obj: CliContext, dcf_files: Sequence[Path], node: int | None,
                 dry_run: bool, store: bool, journal_dir: Path,
                 include_volatile: bool) -> None:
    """Load DCF values into the nodes (verified, journaled).

    Writes the stored parameters of FILE.dcf (files or directories of *.dcf) that
    differ from the node's values and verifies each by read-back. Nothing is written
    when any value is refused (type, EDS limits) or the motors are on. The journal
    (old value, new value, time, node, file hash) is fsynced before every write:
    `marmctl sdo rollback JOURNAL` undoes the load, even one that was interrupted
    (Ctrl-C, timeout, abort) or crashed.
    """
    dicts = load_dictionaries(obj)
    journal: list[Path] = []
    done: list[Change] = []
    with open_client(obj, describe=False) as client, _progress(obj) as progress:
        task = progress.add_task("load", total=None)

        def on_journal(path: Path) -> None:
            journal.append(path)
            obj.progress(f"journal: {path}")

        def on_change(change: Change) -> None:
            done.append(change)
            progress.update(task, advance=1,
                            description=f"node {change.node} {change.address}")

        try:
            report = load_session(client, list(dcf_files), node=node, dry_run=dry_run,
                                  store=store, journal_dir=journal_dir,
                                  dictionaries=dicts, include_volatile=include_volatile,
                                  on_journal=on_journal, on_change=on_change,
                                  reply_timeout_s=obj.timeout_s)
        except BaseException:
            if journal:
                obj.err.print(f"marmctl: the load stopped after {len(done)} verified "
                              f"change(s); every value it may have changed is in "
                              f"{journal[0]}\n  undo: marmctl sdo rollback {journal[0]}",
                              highlight=False)
            raise
    _print_load(obj, report)


def _print_load(obj: CliContext, report: LoadReport) -> None:
    if obj.json:
        click.echo(dump_json(_load_json(report)))
        return
    for warning in report.warnings:
        obj.err.print(f"warning: {warning}", highlight=False)
    if report.changes:
        title = "would write (dry run)" if report.dry_run else "written"
        table = Table("node", "object", "name", "old", "new", "status", title=title)
        for c in report.changes:
            table.add_row(str(c.node), c.address, c.name, _show(c.old, c.data_type),
                          _show(c.new, c.data_type), c.status)
        print_table(obj, table)
    verb = "would change" if report.dry_run else "changed"
    obj.out.print(f"{verb} {len(report.changes)} value(s), {report.unchanged} already "
                  f"equal" + (f"; stored node(s) {', '.join(map(str, report.stored))}"
                              if report.stored else "")
                  + (f"; journal {report.journal}" if report.journal else ""),
                  highlight=False)


# --- rollback ---------------------------------------------------------------------------


def _restore_json(r: Restore) -> dict[str, Any]:
    return {"node": r.node, "object": r.address, "name": r.name,
            "restore_to": jsonable(r.target), "before": jsonable(r.before),
            "status": r.status, "read_back": jsonable(r.read_back), "error": r.error}


def _rollback_json(report: RollbackReport) -> dict[str, Any]:
    return {"journal": str(report.journal), "ok": report.ok, "dry_run": report.dry_run,
            "load_finished": report.load_finished,
            "restores": [_restore_json(r) for r in report.restores],
            "stored": report.stored,
            "store_errors": {str(k): v for k, v in report.store_errors.items()},
            "warnings": report.warnings}


@click.command("rollback")
@click.argument("journal_file", metavar="JOURNAL",
                type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--dry-run", is_flag=True, help="Show what would be restored.")
@click.option("--store/--no-store", "store", default=None,
              help="Store the nodes afterwards [default: those the load stored].")
@click.pass_obj
def rollback_command(obj: CliContext, journal_file: Path, dry_run: bool,
                     store: bool | None) -> None:
    """Undo a load: restore the values of its JOURNAL.

    Every value the load may have changed is restored, newest first, and verified.
    Works on the journal of a load that was interrupted or crashed; safe to repeat
    (values already back are left alone).
    """
    dicts = load_dictionaries(obj)
    with open_client(obj, describe=False) as client, _progress(obj) as progress:
        task = progress.add_task("rollback", total=None)

        def on_restore(item: Restore) -> None:
            progress.update(task, advance=1, description=f"node {item.node} {item.address}")

        report = rollback_session(client, journal_file, dry_run=dry_run, store=store,
                                  dictionaries=dicts, on_restore=on_restore,
                                  reply_timeout_s=obj.timeout_s)
    if obj.json:
        click.echo(dump_json(_rollback_json(report)))
    else:
        for warning in report.warnings:
            obj.err.print(f"warning: {warning}", highlight=False)
        if report.restores:
            table = Table("node", "object", "name", "restore to", "found", "status",
                          title="rollback (dry run)" if dry_run else "rollback")
            for r in report.restores:
                status = r.status + (f": {r.error}" if r.error else "")
                table.add_row(str(r.node), r.address, r.name, _show(r.target, r.data_type),
                              _show(r.before, r.data_type), status)
            print_table(obj, table)
        already = sum(1 for r in report.restores if r.status == "already")
        if dry_run:
            planned = [r for r in report.restores if r.status == "planned"]
            nodes = sorted({r.node for r in planned})
            obj.out.print(f"dry run, nothing written: would restore {len(planned)} "
                          f"value(s)" + (f" on node(s) {', '.join(map(str, nodes))}"
                                         if nodes else "")
                          + f", already back {already}, cannot restore "
                          f"{len(report.failed)}", highlight=False)
        else:
            restored = sum(1 for r in report.restores if r.status == "restored")
            obj.out.print(f"restored {restored}, already back {already}, failed "
                          f"{len(report.failed)}"
                          + (f"; stored node(s) {', '.join(map(str, report.stored))}"
                             if report.stored else ""), highlight=False)
    if not report.ok:
        problems = [f"node {r.node} {r.address}: {r.status} {r.error}".strip()
                    for r in report.failed]
        problems += [f"node {n}: store failed: {why}" for n, why in
                     report.store_errors.items()]
        raise CalibrationError("rollback incomplete: " + "; ".join(problems))


#: The calibration commands, for the ``sdo`` group.
CALIBRATION_COMMANDS: list[click.Command] = [dump_command, diff_command, load_command,
                                             rollback_command]
