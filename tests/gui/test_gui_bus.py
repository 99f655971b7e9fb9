"""``marmctl gui``'s Bus page against a simulated MARM: the 23 slaves, and the SDO browser
by EDS name (load, filter, pick, read, write checked against the dictionary)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from gui_kit import click, controller, run, said, start_server, until
from textual.widgets import DataTable, Input, Static

from marmctl.config import load_robot_config
from marmctl.gui.app import MarmGui
from marmctl.gui.bus import BusPage
from marmctl.gui.model import GuiModel

pytestmark = pytest.mark.timeout(300)

NODE = 12
GAIN = "calibration.torque_sensor_gain"


@pytest.fixture(scope="module")
def sim() -> Iterator[Any]:
    srv = start_server()
    try:
        yield srv
    finally:
        srv.close()


def test_bus_page_lists_the_slaves_and_browses_sdo_by_name(sim: Any) -> None:
    client = controller(int(sim.address[1]))
    config = load_robot_config(None)
    configured = {n.node_id: (n.name, n.device_class.value, n.eds_path.name)
                  for n in config.nodes}

    async def scenario() -> None:
        app = MarmGui(GuiModel(client), refresh_s=0.2, configured=configured)
        async with app.run_test(size=(200, 70)) as pilot:
            await pilot.press("f3")
            bus = app.query_one(BusPage)
            slaves = app.query_one("#slaves", DataTable)
            await until(pilot, lambda: slaves.row_count == 23, what="23 slaves")
            assert "23 of 23 nodes" in str(app.query_one("#slaves-title").render())
            assert str(slaves.get_cell("16", "name")) == "arm1_joint6"
            assert str(slaves.get_cell("41", "class")) == "power_board"
            assert str(slaves.get_cell("17", "EDS")).endswith(".eds")
            await until(pilot, lambda: str(slaves.get_cell("40", "NMT")) == "OPERATIONAL")

            # the dictionary of a node, filtered, a row picked by Enter, read by its name
            bus.select_node(NODE)
            await click(pilot, "#sdo-load")
            await until(pilot, lambda: bus.dictionary is not None
                        and bus.dictionary.node_id == NODE, what="dictionary")
            assert said(app, f"node {NODE}: {len(bus.dictionary.objects)} objects", "ok")
            app.query_one("#sdo-filter", Input).value = "statusword"
            objects = app.query_one("#sdo-objects", DataTable)
            await until(pilot, lambda: objects.row_count == 1, what="filtered")
            objects.focus()
            await pilot.press("enter")
            await until(pilot, lambda: app.query_one("#sdo-object", Input).value
                        == "Statusword", what="name picked")
            await click(pilot, "#sdo-read")
            await until(pilot, lambda: bus.last_result is not None, what="read")
            result = bus.last_result
            assert result is not None and result.obj == "Statusword"
            assert isinstance(result.value, int) and result.index == 0x6041
            assert said(app, f"node {NODE} Statusword (0x6041) = ", "ok")
            # the value lands in the dictionary's row too ("608 (0x260)")
            assert str(objects.get_cell("0x6041", "value")).split()[0] == str(result.value)

            # write a calibration value by name, read it back, restore it
            app.query_one("#sdo-filter", Input).value = ""
            app.query_one("#sdo-object", Input).value = GAIN
            bus.last_result = None
            await click(pilot, "#sdo-read")
            await until(pilot, lambda: bus.last_result is not None, what="read gain")
            assert bus.last_result is not None
            original = bus.last_result.value
            assert isinstance(original, float)
            try:
                app.query_one("#sdo-value", Input).value = "1.05"
                await click(pilot, "#sdo-write")
                await until(pilot, lambda: said(app, f"node {NODE} written: {GAIN}", "ok"))
                bus.last_result = None
                await click(pilot, "#sdo-read")
                await until(pilot, lambda: bus.last_result is not None
                            and bus.last_result.value == pytest.approx(1.05, abs=1e-6))

                # out of the EDS limits: refused before sending, nothing written
                app.query_one("#sdo-value", Input).value = "3"
                await click(pilot, "#sdo-write")
                await until(pilot, lambda: said(app, "nothing was written", "error"))
                assert "must be within" in app.errors()[-1]
            finally:
                client.write_sdo(NODE, {GAIN: original})

            # an object the EDS does not have: the server's refusal, in red
            app.query_one("#sdo-object", Input).value = "no_such_object"
            await click(pilot, "#sdo-read")
            await until(pilot, lambda: said(app, "no object 'no_such_object'", "error"))
            assert "no object" in str(app.query_one("#sdo-result", Static).render())
            await pilot.press("ctrl+q")

    try:
        run(scenario())
    finally:
        client.stop_client()
