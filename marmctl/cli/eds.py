"""``marmctl eds``: EDS and DCF files offline (no server): ``show`` and ``check``.

``show`` lists the dictionary as the master reads it (CompactSubObj arrays in full,
``$NODEID`` kept as written unless ``--node`` resolves it, a DCF's ``ParameterValue``);
``check`` validates the file with the CiA 306 rules (``--profile cia306``, the default
for files that are not MARM's) or with the project's rules on top (``--profile marm``,
the default for MARM files). Neither prints a traceback for a bad file: ``show`` fails
with one line naming the file, section and key, ``check`` lists the findings (exit 0
without errors, 1 with errors).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from marmctl.cli.context import CliContext
from marmctl.cli.exit_codes import ExitCode
from marmctl.cli.output import emit, print_table
from marmctl.control.sdo import format_value
from marmctl.errors import EdsError

if TYPE_CHECKING:
    from marmctl.od.dictionary import EdsDictionary, ObjectEntry

_FILE = click.Path(exists=True, dir_okay=False, path_type=Path)


@click.group()
def eds() -> None:
    """Show and check EDS/DCF files offline (no server needed)."""


def _json_flag(f: Any) -> Any:
    return click.option("--json", "json_here", is_flag=True,
                        help="Machine-readable JSON on stdout (as the global --json).")(f)


def load_dictionary(path: Path) -> EdsDictionary:
    """The dictionary of a file, or one clear error (never a traceback).

    :raises EdsError: the file is not an EDS/DCF canopen's reader can make sense of.
    """
    from marmctl.od.dictionary import EdsDictionary

    try:
        return EdsDictionary(path)
    except OSError as exc:
        raise EdsError(f"cannot read {path}: {exc.strerror or exc}") from None


def _value(entry: ObjectEntry, text: str | None, node: int | None) -> Any:
    """A value for show: resolved when it can be, else the text as written."""
    if text is None:
        return None
    value = entry.parse_text(text, node)
    return value if value is not None else text.strip() or None


def entry_document(entry: ObjectEntry, node: int | None) -> dict[str, Any]:
    """The JSON form of one entry (``eds show --json``)."""
    low, high = entry.limits_for(node)
    if low is None and entry.low_text:
        low = entry.low_text
    if high is None and entry.high_text:
        high = entry.high_text
    return {"index": entry.index, "subindex": entry.sub, "name": entry.name,
            "data_type": entry.data_type.name, "access": entry.access,
            "pdo_mappable": entry.pdo_mappable,
            "default": _value(entry, entry.default_text, node),
            "value": _value(entry, entry.value_text, node), "low": low, "high": high}


@eds.command()
@click.argument("file", type=_FILE)
@click.option("-f", "--filter", "text", metavar="TEXT",
              help="Only entries whose name or address contains TEXT (case-insensitive).")
@click.option("--node", type=click.IntRange(1, 127), metavar="N",
              help="Resolve $NODEID with node id N (default: the DCF's NodeID, else kept "
                   "as written).")
@_json_flag
@click.pass_obj
def show(obj: CliContext, file: Path, text: str | None, node: int | None,
         json_here: bool) -> None:
    """The dictionary of an EDS or DCF FILE: index, sub, name, type, access, PDO
    mapping, default, DCF value, limits."""
    dictionary = load_dictionary(file)
    if node is None:
        node = _dcf_node(dictionary)
    entries = list(dictionary)
    if text:
        low = text.lower()
        entries = [e for e in entries if low in e.name.lower() or low in e.address.lower()
                   or low in f"0x{e.index:04x}:{e.sub}"]
    docs = [entry_document(e, node) for e in entries]
    for warning in dictionary.warnings:
        click.echo(f"marmctl: warning: {warning}", err=True)
    if json_here:
        obj.json = True
    has_values = any(d["value"] is not None for d in docs)

    def render() -> None:
        from rich.table import Table
        from rich.text import Text

        title = f"{file.name}: {len(docs)} entries" + (f" matching {text!r}" if text else "")
        table = Table(title=title)
        cols = ["index", "sub", "name", "type", "access", "pdo", "default"]
        if has_values:
            cols.append("value")
        cols.append("limits")
        for col in cols:
            table.add_column(col, justify="right" if col == "sub" else "left")
        for e, d in zip(entries, docs, strict=True):
            t = d["data_type"]
            row = [f"0x{e.index:04X}", str(e.sub), e.name, t, e.access,
                   "yes" if e.pdo_mappable else "", _show(d["default"], t)]
            if has_values:
                row.append(_show(d["value"], t))
            row.append(_limits(d["low"], d["high"], t))
            table.add_row(*(Text(c) for c in row))
        print_table(obj, table)

    emit(obj, {"file": str(file), "entries": docs}, render)


def _show(value: Any, data_type: str) -> str:
    return "" if value is None else format_value(value, data_type)


def _limits(low: Any, high: Any, data_type: str) -> str:
    from marmctl.od.values import limits_text

    return limits_text(low, high, lambda v: _show(v, data_type))


def _dcf_node(dictionary: EdsDictionary) -> int | None:
    parser = dictionary.ini.parser
    if not parser.has_section("DeviceComissioning"):
        return None
    text = parser.get("DeviceComissioning", "NodeID", fallback="").strip()
    try:
        node = int(text, 0)
    except ValueError:
        return None
    return node if 1 <= node <= 127 else None


@eds.command()
@click.argument("file", type=_FILE)
@click.option("--profile", type=click.Choice(["cia306", "marm"]),
              help="Rule set: cia306 (CiA 306/301; default for files not MARM's) or marm "
                   "(the project's rules on top; default for MARM files).")
@_json_flag
@click.pass_obj
def check(obj: CliContext, file: Path, profile: str | None, json_here: bool) -> None:
    """Validate an EDS or DCF FILE; each finding with its severity and section.

    Exit 0 without errors (warnings allowed), 1 with errors.
    """
    from marmctl.od.check import Profile, Severity, check_eds, default_profile

    chosen = Profile(profile) if profile else default_profile(file)
    findings = check_eds(file, chosen)
    errors = sum(1 for f in findings if f.severity is Severity.ERROR)
    warnings = len(findings) - errors
    if json_here:
        obj.json = True

    def render() -> None:
        from rich.table import Table
        from rich.text import Text

        if findings:
            table = Table(title=f"{file.name} ({chosen.value}): {errors} error(s), "
                                f"{warnings} warning(s)")
            for col in ("severity", "where", "finding"):
                table.add_column(col)
            for f in findings:
                table.add_row(f.severity.value, Text(f"[{f.section}]" if f.section else ""),
                              Text(f.text))
            print_table(obj, table)
        if obj.verbosity >= 0:  # a summary, like progress: -q drops it
            click.echo(f"{file.name}: {errors} error(s), {warnings} warning(s) "
                       f"(profile {chosen.value})", err=True)

    emit(obj, {"file": str(file), "profile": chosen.value, "errors": errors,
               "warnings": warnings, "findings": [f.as_dict() for f in findings]}, render)
    if errors:
        sys.stdout.flush()
        raise click.exceptions.Exit(int(ExitCode.ERROR))
