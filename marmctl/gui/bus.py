"""The Bus page: the slaves, and an SDO browser by EDS name.

Top: one row per node, as ``marmctl slaves`` shows it (id, name, class, EDS, identity,
NMT state and data age inferred from the telemetry, faults from the telemetry); nodes
of the configuration that are not on the bus are listed as ABSENT.

Below: pick a node and ``Load`` its object dictionary (SDO_INFO: the server's EDS names,
types, access, limits and defaults; the filter narrows it). A row (Enter or a click)
puts its name in the object field; ``Read`` reads the object by that name (or any
``0xINDEX[:SUB]``), ``Write`` writes the typed value after checking it against the
dictionary (access, type, EDS limits). The server's answer — value, SDO abort code and
CiA text, NACK — is shown under the fields and in the message area.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, cast

from rich.text import Text
from textual.app import ComposeResult
from textual.containers import Horizontal
from textual.widget import Widget
from textual.widgets import Button, DataTable, Input, Label, Select, Static

from marmctl.control.sdo import format_value
from marmctl.control.telemetry import FRESH_S, node_faults, telemetry_rows
from marmctl.od.values import limits_text

if TYPE_CHECKING:
    from marmctl.control.telemetry import Snapshot
    from marmctl.gui.app import MarmGui
    from marmctl.protocol.messages import SdoInfoReply, SdoObjectInfo, SdoResult

__all__ = ["BusPage"]

_SLAVE_COLUMNS = ("id", "name", "class", "EDS", "vendor", "product", "rev", "serial",
                  "NMT", "age", "faults")
_OBJECT_COLUMNS = ("address", "name", "type", "access", "limits", "default", "value")


def _address(info: SdoObjectInfo) -> str:
    """``0x2011:2`` for a sub-object (a dotted name), ``0x6041`` for a plain one."""
    contained = info.sub != 0 or "." in info.name
    return f"0x{info.index:04X}:{info.sub}" if contained else f"0x{info.index:04X}"


def _limits(info: SdoObjectInfo) -> str:
    return limits_text(info.low, info.high, lambda v: format_value(v, info.data_type))


class BusPage(Widget):
    """The Bus page (see the module docstring)."""

    DEFAULT_CSS = """
    BusPage { height: 1fr; layout: vertical; }
    BusPage #slaves { height: 1fr; max-height: 25; }
    BusPage .row { height: 1; margin: 0 0 1 0; }
    BusPage #sdo-node { width: 34; }
    BusPage #sdo-load { margin: 0 1; }
    BusPage #sdo-filter { width: 1fr; }
    BusPage #sdo-object { width: 1fr; }
    BusPage #sdo-value { width: 24; margin: 0 1; }
    BusPage .row > Button { margin: 0 1 0 0; }
    BusPage #sdo-objects { height: 1fr; min-height: 5; }
    BusPage #sdo-result { height: auto; padding: 0 1; }
    BusPage .title { text-style: bold; padding: 0 1; }
    """

    def __init__(self) -> None:
        super().__init__()
        self.dictionary: SdoInfoReply | None = None
        self.last_result: SdoResult | None = None

    def compose(self) -> ComposeResult:
        """Slaves table, SDO browser."""
        yield Label("Slaves", classes="title", id="slaves-title")
        yield DataTable(id="slaves", cursor_type="row", zebra_stripes=True)
        yield Label("SDO browser (Enter on an object puts its name below)", classes="title")
        with Horizontal(classes="row"):
            yield Select[int]([], id="sdo-node", prompt="node", allow_blank=True,
                              compact=True)
            yield Button("Load", id="sdo-load", variant="primary", compact=True)
            yield Input(placeholder="filter (name or address)", id="sdo-filter",
                        compact=True)
        yield DataTable(id="sdo-objects", cursor_type="row", zebra_stripes=True)
        with Horizontal(classes="row"):
            yield Input(placeholder="object: EDS name or 0xINDEX[:SUB]", id="sdo-object",
                        compact=True)
            yield Input(placeholder="value to write", id="sdo-value", compact=True)
            yield Button("Read", id="sdo-read", variant="success", compact=True)
            yield Button("Write", id="sdo-write", variant="warning", compact=True)
        yield Static("", id="sdo-result")

    def on_mount(self) -> None:
        """Columns, the node list."""
        slaves = self.query_one("#slaves", DataTable)
        for col in _SLAVE_COLUMNS:
            slaves.add_column(col, key=col)
        objects = self.query_one("#sdo-objects", DataTable)
        for col in _OBJECT_COLUMNS:
            objects.add_column(col, key=col)
        model = self._gui.model
        desc = model.client.slaves
        nodes = [(f"{s.node_id} {s.name}", s.node_id) for s in desc.slaves] if desc else \
            [(f"{i} {model.names.get(i, '')}", i) for i in model.drives]
        select = self.query_one("#sdo-node", Select)
        select.set_options(nodes)
        if nodes:
            select.value = nodes[0][1]

    @property
    def _gui(self) -> MarmGui:
        return cast("MarmGui", self.app)

    # -- slaves -----------------------------------------------------------------------

    def refresh_from(self, snap: Snapshot) -> None:
        """Redraw the slaves table (NMT state, ages and faults move)."""
        gui = self._gui
        client = gui.model.client
        desc = client.slaves
        found = {s.node_id: s for s in desc.slaves} if desc else {}
        configured = gui.configured or {i: (s.name, s.device_class, "")
                                        for i, s in found.items()}
        telemetry = telemetry_rows(client)
        now = time.monotonic()
        table = self.query_one("#slaves", DataTable)
        keys = {str(k.value) for k in table.rows}
        ids = sorted(set(configured) | set(found))
        for nid in ids:
            s = found.get(nid)
            name, klass, eds = configured.get(nid, (s.name if s else "",
                                                    s.device_class if s else "", ""))
            tel = telemetry.get(nid)
            age = None if tel is None else now - tel[2]
            faults = node_faults(tel[0], tel[1]) if tel is not None else []
            if s is None and desc is not None:
                nmt = Text("ABSENT", style="bold red")
            elif age is not None and age <= FRESH_S:
                nmt = Text("OPERATIONAL", style="green")
            else:
                nmt = Text("UNKNOWN", style="yellow")
            row = (str(nid), name, klass, eds,
                   *(("—",) * 4 if s is None else
                     (f"0x{s.vendor_id:08X}", f"0x{s.product_code:08X}",
                      f"0x{s.revision:08X}", str(s.serial_number))),
                   nmt, "—" if age is None else f"{age * 1e3:.0f} ms",
                   Text(", ".join(faults), style="bold white on red") if faults else
                   Text("none", style="dim"))
            key = str(nid)
            if key not in keys:
                table.add_row(*row, key=key)
            else:
                for col, cell in zip(_SLAVE_COLUMNS[8:], row[8:], strict=True):
                    table.update_cell(key, col, cell)
        title = f"Slaves: {len(found)} of {len(ids)} nodes on the bus" if desc is not None \
            else "Slaves: as configured (an observer gets no bus description; NMT state " \
                 "from the telemetry)"
        self.query_one("#slaves-title", Label).update(title)

    # -- SDO --------------------------------------------------------------------------

    @property
    def node(self) -> int | None:
        """The node picked for the SDO browser."""
        value = self.query_one("#sdo-node", Select).value
        return value if isinstance(value, int) else None

    def on_button_pressed(self, event: Button.Pressed) -> None:
        """Load, Read, Write."""
        bid = event.button.id or ""
        if bid not in ("sdo-load", "sdo-read", "sdo-write"):
            return
        gui = self._gui
        model = gui.model
        node = self.node
        if node is None:
            self._fail("pick a node first")
            return
        if bid == "sdo-load":
            gui.act(f"SDO info of node {node}", lambda: model.sdo_info(node),
                    then=self.show_dictionary, fail=self._fail,
                    describe=lambda r: f"node {node}: {len(r.objects)} objects")
            return
        obj = self.query_one("#sdo-object", Input).value.strip()
        if bid == "sdo-read":
            gui.act(f"SDO read node {node}", lambda: model.read_sdo(node, obj),
                    then=self.show_read, fail=self._fail,
                    describe=lambda r: f"node {node} {self._describe(r)}")
        else:
            text = self.query_one("#sdo-value", Input).value
            info = self.find(obj) if self.dictionary is not None and \
                self.dictionary.node_id == node else None
            gui.act(f"SDO write node {node}", lambda: model.write_sdo(node, obj, text, info),
                    then=self.show_read, fail=self._fail,
                    describe=lambda r: f"node {node} written: {self._describe(r)}")

    def find(self, obj: str) -> SdoObjectInfo | None:
        """The loaded dictionary's entry of a name or address (case-insensitive)."""
        if self.dictionary is None:
            return None
        low = obj.strip().lower()
        for info in self.dictionary.objects:
            if low in (info.name.lower(), _address(info).lower()):
                return info
        return None

    def _describe(self, result: SdoResult) -> str:
        info = self.find(result.obj)
        kind = info.data_type if info is not None else ""
        addr = _address(info) if info is not None else \
            f"0x{result.index:04X}:{result.sub}" if result.sub else f"0x{result.index:04X}"
        return f"{result.obj} ({addr}) = {format_value(result.value, kind)}"

    def _fail(self, text: str) -> None:
        self.query_one("#sdo-result", Static).update(Text(text, style="bold red"))

    def show_read(self, result: SdoResult) -> None:
        """Show a read or written value (and put it in the dictionary's table)."""
        self.last_result = result
        self.query_one("#sdo-result", Static).update(Text(self._describe(result),
                                                          style="green"))
        info = self.find(result.obj)
        if info is None and result.index:
            info = self.find(f"0x{result.index:04X}:{result.sub}" if result.sub else
                             f"0x{result.index:04X}")
        if info is not None and self.dictionary is not None and \
                self.dictionary.node_id == self.node:
            table = self.query_one("#sdo-objects", DataTable)
            key = _address(info)
            if key in {str(k.value) for k in table.rows}:
                table.update_cell(key, "value", format_value(result.value, info.data_type))

    def show_dictionary(self, reply: SdoInfoReply) -> None:
        """Fill the objects table."""
        self.dictionary = reply
        self._fill_objects()

    def _fill_objects(self) -> None:
        table = self.query_one("#sdo-objects", DataTable)
        table.clear()
        if self.dictionary is None:
            return
        text = self.query_one("#sdo-filter", Input).value.strip().lower()
        for info in self.dictionary.objects:
            addr = _address(info)
            if text and text not in info.name.lower() and text not in addr.lower():
                continue
            table.add_row(addr, info.name, info.data_type, info.access, _limits(info),
                          format_value(info.default, info.data_type), "", key=addr)

    def on_input_changed(self, event: Input.Changed) -> None:
        """The filter narrows the dictionary."""
        if event.input.id == "sdo-filter":
            self._fill_objects()

    def on_data_table_row_selected(self, event: DataTable.RowSelected) -> None:
        """A dictionary row: its name into the object field."""
        if event.data_table.id != "sdo-objects" or self.dictionary is None:
            return
        info = self.find(str(event.row_key.value))
        if info is not None:
            self.query_one("#sdo-object", Input).value = info.name

    def select_node(self, node: int) -> None:
        """Pick the SDO browser's node (scripts, tests)."""
        self.query_one("#sdo-node", Select).value = node

