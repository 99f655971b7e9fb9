"""``marmctl sdo``: the object dictionary of a node — ``info``, ``read``, ``write`` (and the
calibration commands ``dump``/``diff``/``load``/``rollback`` of
:mod:`marmctl.cli.sdo_calibration` when present).

Objects are named as in the EDS, case-insensitive (``Statusword``,
``calibration.torque_sensor_gain``, ``Identity object.Vendor-ID``) or by index
(``0x6041``, ``0x2011:2``). Values are parsed by the EDS data type: integers in decimal or
``0x`` hex, floats, booleans (true/false/1/0/on/off), strings, octet strings as hex.
Access and the EDS limits are checked *before* anything is sent; the message quotes the
EDS (``calibration.torque_sensor_gain (0x2011:2, REAL32, rw) must be within 0.5..2.0 per
marm_drive.eds; got '3'``). A device's abort prints its code and CiA text (exit 5).
"""

from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING, Any

import click

from marmctl.cli.connection import open_client
from marmctl.cli.context import CliContext
from marmctl.cli.ids import NODE, complete_object_names, complete_sdo_pairs
from marmctl.cli.output import emit, make_progress, print_table
from marmctl.cli.robot_config import dictionary_for
from marmctl.control.sdo import format_value, read_each, sdo_read
from marmctl.errors import SdoAbortError, SdoValidationError
from marmctl.od.dictionary import parse_address
from marmctl.od.values import limits_text

if TYPE_CHECKING:
    from marmctl.od.dictionary import EdsDictionary, ObjectEntry

_CHUNK = 64  #: objects per SDO_READ request (the protocol's limit)


class _SdoGroup(click.Group):
    """The ``sdo`` group; the calibration commands are imported on first use only (their
    module pulls in the CANopen master: one-shot commands start faster without it)."""

    _calibration_loaded = False

    def _load_calibration(self) -> None:
        if not self._calibration_loaded:
            self._calibration_loaded = True
            for cmd in _calibration_commands():
                self.add_command(cmd)

    def list_commands(self, ctx: click.Context) -> list[str]:
        """Every command, the calibration ones included."""
        self._load_calibration()
        return super().list_commands(ctx)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        """A command by name (importing the calibration commands when needed)."""
        if cmd_name not in self.commands:
            self._load_calibration()
        return super().get_command(ctx, cmd_name)


@click.group(cls=_SdoGroup)
def sdo() -> None:
    """Read, write and list the objects of a node's dictionary (names as in the EDS)."""


def _resolve(eds: EdsDictionary, node: int, name: str, data_type: str | None = None
             ) -> ObjectEntry:
    try:
        return eds.resolve_typed(name, data_type)
    except SdoValidationError as exc:
        hint = (" or give --type for an object the EDS lacks" if data_type is None
                and parse_address(name) is not None else "")
        raise SdoValidationError(f"node {node}: {exc} (list them: marmctl sdo info "
                                 f"{node}{hint})") from None


def _type_option(f: Any) -> Any:
    from marmctl.od.tables import RAW_TYPES

    return click.option(
        "--type", "data_type", type=click.Choice(list(RAW_TYPES)),
        help="Raw access by 0xINDEX:SUB with this type: reaches objects the EDS lacks "
             "(the device answers; writes are not checked against the EDS).")(f)


def _renamed_abort(exc: SdoAbortError, node: int, entry: ObjectEntry | None) -> SdoAbortError:
    context = f"{entry.name} ({entry.address})" if entry is not None else exc.context
    new = SdoAbortError(exc.code, exc.text, exc.node_id if exc.node_id is not None else node,
                        context)
    new.command, new.seq = exc.command, exc.seq
    return new


def _entry_doc(node: int, entry: ObjectEntry, value: Any) -> dict[str, Any]:
    return {"node_id": node, "name": entry.name, "address": entry.address,
            "index": entry.index, "sub": entry.sub, "type": entry.data_type.name,
            "value": value}


@sdo.command()
@click.argument("node", type=NODE)
@click.argument("objects", nargs=-1, required=True, metavar="OBJ...",
                shell_complete=complete_object_names)
@_type_option
@click.pass_obj
def read(obj: CliContext, node: int, objects: tuple[str, ...], data_type: str | None) -> None:
    """Read objects of NODE (EDS names or 0xINDEX[:SUB]); values typed per the EDS, or
    per --type (then also objects the EDS lacks: `sdo read 11 0x5FFE:0 --type u32`)."""
    from marmctl.protocol.messages import SdoKey

    eds = dictionary_for(obj, node)
    entries = [_resolve(eds, node, o, data_type) for o in objects]
    for e in entries:
        try:
            eds.check_read(e)
        except SdoValidationError as exc:
            raise SdoValidationError(f"node {node}: {exc}") from None
    keys = [SdoKey(node, e.address, data_type or "") for e in entries]
    values: list[Any] = []
    with open_client(obj, describe=False, role="observer") as client:
        for start in range(0, len(keys), _CHUNK):
            try:
                results = sdo_read(client, keys[start:start + _CHUNK])
            except SdoAbortError as exc:
                failed = next((e for e in entries[start:start + _CHUNK]
                               if e.address.lower() == str(exc.context).lower()), None)
                raise _renamed_abort(exc, node, failed) from None
            values.extend(r.value for r in results)
    docs = [_entry_doc(node, e, v) for e, v in zip(entries, values, strict=True)]

    def render() -> None:
        from rich.table import Table

        table = Table(title=f"node {node}")
        for col in ("object", "address", "type", "value"):
            table.add_column(col)
        for e, v in zip(entries, values, strict=True):
            table.add_row(e.name, e.address, e.data_type.name,
                          format_value(v, e.data_type.name))
        print_table(obj, table)

    emit(obj, docs, render)


@sdo.command(context_settings={"ignore_unknown_options": True})
@click.argument("node", type=NODE)
@click.argument("pairs", nargs=-1, required=True, metavar="OBJ VALUE [OBJ VALUE]...",
                shell_complete=complete_sdo_pairs)
@_type_option
@click.pass_obj
def write(obj: CliContext, node: int, pairs: tuple[str, ...], data_type: str | None) -> None:
    """Write objects of NODE, in order: OBJ VALUE [OBJ VALUE ...].

    Every value is checked first (access, data type, EDS limits): a refusal writes
    nothing. The device may still abort one write (its code and CiA text are printed;
    the writes before it were done). Allowed while no motors run. Negative values need
    no quoting: `sdo write 12 user_data.int8_value -5`. With --type, an object the EDS
    lacks is written with that type and no EDS checks (said on stderr).
    """
    from marmctl.protocol.messages import SdoAssignment

    if len(pairs) % 2:
        raise click.UsageError(f"give OBJ VALUE pairs; {pairs[-1]!r} has no value")
    eds = dictionary_for(obj, node)
    staged: list[tuple[ObjectEntry, Any]] = []
    for name, text in zip(pairs[::2], pairs[1::2], strict=True):
        entry = _resolve(eds, node, name, data_type)
        try:
            value, _ = eds.check_write(entry, text, node)
        except SdoValidationError as exc:
            raise SdoValidationError(f"node {node}: {exc}; nothing was written") from None
        if isinstance(value, float) and not math.isfinite(value):
            raise SdoValidationError(f"node {node}: {entry.describe()}: {text!r} is not a "
                                     "finite number, and the protocol carries no NaN or "
                                     "infinity; give a number; nothing was written")
        staged.append((entry, value))
    for e, _ in staged:
        if not e.in_eds:
            click.echo(f"marmctl: node {node}: {e.address} is not in {eds.file_name}: "
                       f"written as {e.data_type.name} without EDS checks", err=True)
    with open_client(obj, describe=False) as client:
        try:
            results = client.sdo_write_many(
                [SdoAssignment(node, e.address, v, data_type or "") for e, v in staged])
        except SdoAbortError as exc:
            failed = next((e for e, _ in staged
                           if e.address.lower() == str(exc.context).lower()), None)
            raise _renamed_abort(exc, node, failed) from None
    docs = [_entry_doc(node, e, r.value if r.value is not None else v)
            for (e, v), r in zip(staged, results, strict=False)]

    def render() -> None:
        from rich.table import Table

        table = Table(title=f"node {node}: written")
        for col in ("object", "address", "type", "value"):
            table.add_column(col)
        for d in docs:
            table.add_row(d["name"], d["address"], d["type"], format_value(d["value"],
                                                                           d["type"]))
        print_table(obj, table)

    emit(obj, docs, render)


@sdo.command()
@click.argument("node", type=NODE)
@click.option("-f", "--filter", "text", metavar="TEXT",
              help="Only objects whose name or address contains TEXT (case-insensitive).")
@click.option("--values", is_flag=True, help="Also read the current value of every "
                                             "readable object.")
@click.pass_obj
def info(obj: CliContext, node: int, text: str | None, values: bool) -> None:
    """The object dictionary of NODE: index, sub, name, type, access, limits, default
    (and the current value with --values)."""
    from marmctl.protocol.messages import SdoKey

    with open_client(obj, describe=False, role="observer") as client:
        reply = client.sdo_info(node)
        objects = list(reply.objects)
        if text:
            low = text.lower()
            objects = [o for o in objects
                       if low in o.name.lower() or low in _address(o.index, o.sub, o.name)
                       .lower()]
        current: dict[tuple[int, int], Any] = {}
        if values:
            readable = [o for o in objects if o.access != "wo"]
            with make_progress(obj) as progress:
                task = progress.add_task(f"reading node {node}", total=len(readable))
                keys = [SdoKey(node, f"0x{o.index:04X}:{o.sub}") for o in readable]
                # a request that aborts is read one by one, to keep what can be read
                results = read_each(client, keys, chunk=_CHUNK, fallback=(SdoAbortError,),
                                    on_chunk=lambda n: progress.advance(task, n))
                for o, r in zip(readable, results, strict=True):
                    if isinstance(r, Exception):
                        assert isinstance(r, SdoAbortError)  # the only fallback
                        current[(o.index, o.sub)] = _AbortMark(r.code, r.text)
                    else:
                        current[(o.index, o.sub)] = r.value
    docs: list[dict[str, Any]] = []
    for o in objects:
        d: dict[str, Any] = {
            "index": o.index, "sub": o.sub, "address": _address(o.index, o.sub, o.name),
            "name": o.name, "type": o.data_type, "access": o.access, "low": o.low,
            "high": o.high, "default": o.default, "pdo_mappable": o.pdo_mappable,
            "stored": o.stored}
        if values:
            v = current.get((o.index, o.sub))
            if isinstance(v, _AbortMark):
                d["value"] = None
                d["abort"] = {"code": f"0x{v.code:08X}", "text": v.text}
            else:
                d["value"] = v
        docs.append(d)

    def render() -> None:
        from rich.table import Table

        table = Table(title=f"node {node}: {len(docs)} objects"
                            + (f" matching {text!r}" if text else ""))
        cols = ["index", "sub", "name", "type", "access", "limits", "default"]
        if values:
            cols.append("value")
        for col in cols:
            table.add_column(col, justify="right" if col == "sub" else "left")
        for d in docs:
            lo, hi = d["low"], d["high"]
            limits = limits_text(lo, hi, functools.partial(format_value, data_type=d["type"]))
            row = [f"0x{d['index']:04X}", str(d["sub"]), d["name"], d["type"], d["access"],
                   limits, format_value(d["default"], d["type"])]
            if values:
                row.append(f"abort {d['abort']['code']}" if "abort" in d
                           else format_value(d["value"], d["type"]))
            table.add_row(*row)
        print_table(obj, table)

    emit(obj, {"node_id": node, "objects": docs}, render)


class _AbortMark:
    """A value that could not be read: the abort code and text."""

    def __init__(self, code: int, text: str) -> None:
        self.code = code
        self.text = text


def _address(index: int, sub: int, name: str) -> str:
    return f"0x{index:04X}:{sub}" if "." in name else f"0x{index:04X}"


def _calibration_commands() -> list[click.Command]:
    """The calibration commands (dump/diff/load/rollback) of their own module, if any,
    and ``drift``."""
    import importlib

    from marmctl.cli.sdo_drift import DRIFT_COMMANDS

    name = "marmctl.cli.sdo_calibration"
    try:
        module = importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name != name:
            raise
        return list(DRIFT_COMMANDS)  # not written yet
    return list(getattr(module, "CALIBRATION_COMMANDS", [])) + list(DRIFT_COMMANDS)
