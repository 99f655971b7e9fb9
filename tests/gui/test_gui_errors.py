"""``marmctl gui``: refusals, NACKs, SDO timeouts and safety events are messages in the UI
(never a traceback), and an injected fault is highlighted on the Measured Data and Bus
pages. Against a simulated MARM in its own process, with faults injected there."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from gui_kit import JOINT, click, controller, run, said, start_server, until
from rich.text import Text
from textual.widgets import DataTable, Input, SelectionList, Static

from marmctl.gui.app import MarmGui
from marmctl.gui.bus import BusPage
from marmctl.gui.measured import MeasuredPage
from marmctl.gui.model import GuiModel
from marmctl.protocol.messages import BrakeStatus, ControlMode, FaultBits
from marmctl.protocol.states import ClientState

pytestmark = pytest.mark.timeout(300)

FAULTY = 26  #: a drive nobody started: its encoder fails


@pytest.fixture(scope="module")
def sim() -> Iterator[Any]:
    srv = start_server()
    try:
        yield srv
    finally:
        srv.close()


def _styled(cell: Any) -> str:
    assert isinstance(cell, Text), cell
    return str(cell.style)


def test_gui_shows_errors_as_messages_and_highlights_faults(sim: Any) -> None:
    client = controller(int(sim.address[1]))
    faults = sim.emulator.faults

    async def scenario() -> None:
        app = MarmGui(GuiModel(client), refresh_s=0.2)
        async with app.run_test(size=(200, 60)) as pilot:
            # refused before anything is sent
            await click(pilot, "#start")
            await until(pilot, lambda: said(app, "start: pick the joints first", "error"))
            app.query_one("#joints", SelectionList).select(JOINT)
            await click(pilot, "#mode-impedance")
            await until(pilot, lambda: app.query_one("#gain-0", Input).value == "1000")
            assert str(app.query_one("#gain-label-0").render()) == "stiffness"
            app.query_one("#gain-1", Input).value = "abc"
            await click(pilot, "#start")
            await until(pilot, lambda: said(app, "gain 2 (damping): 'abc' is not a number",
                                            "error"))
            assert client.state == ClientState.SLAVES_DESCRIBED  # nothing was started
            app.query_one("#gain-1", Input).value = "10"
            await click(pilot, "#start")
            await until(pilot, lambda: said(app, f"{JOINT} in IMPEDANCE mode", "ok"))
            await until(pilot, lambda: app.query_one(f"#row-{JOINT}"), what="joint row")
            assert client.started_motors[JOINT].control_mode == ControlMode.IMPEDANCE

            # a target for a braked joint
            await click(pilot, f"#send-{JOINT}")
            await until(pilot, lambda: said(app, f"joint {JOINT}: brake ENGAGED; release "
                                                 "it first", "error"))
            # a command the state does not allow (SDO writes wait for the motors to stop)
            await pilot.press("f3")
            bus = app.query_one(BusPage)
            bus.select_node(JOINT)
            app.query_one("#sdo-object", Input).value = "calibration.torque_sensor_gain"
            app.query_one("#sdo-value", Input).value = "1.05"
            await click(pilot, "#sdo-write")
            await until(pilot, lambda: said(app, "SDO_WRITE is not allowed in state "
                                                 "MOTORS_STARTED", "error"))
            assert "not allowed" in str(app.query_one("#sdo-result", Static).render())

            # a drive whose brake does not release: the server's safety stops the robot
            await pilot.press("f1")
            faults.brake_fails(JOINT)
            try:
                await click(pilot, "#release")
                await until(pilot, lambda: said(app, "release brakes:", "error"))
                await until(pilot, lambda: said(app, "safety event EMCY: node 16", "error"))
                await until(pilot, lambda: client.state == ClientState.MOTORS_STOPPED)
                assert any("robot stopped" in e for e in app.errors())
                await until(pilot, lambda: "MOTORS_STOPPED" in str(
                    app.query_one("#status", Static).render()), what="status bar stopped")
            finally:
                faults.brake_fails(JOINT, active=False)
            # nothing moves any more: the stream refuses, with a message
            await click(pilot, f"#send-{JOINT}")
            await until(pilot, lambda: len([e for e in app.errors()
                                            if "release it first" in e]) >= 2)

            # an SDO that times out on the device: the abort code and its text
            faults.sdo_timeout(11, 0x2011)
            try:
                await pilot.press("f3")
                bus.select_node(11)
                app.query_one("#sdo-object", Input).value = "calibration.torque_sensor_gain"
                await click(pilot, "#sdo-read")
                await until(pilot, lambda: said(app, "SDO abort 0x05040000", "error"),
                            timeout_s=60)
                result = app.query_one("#sdo-result", Static).render()
                assert "0x05040000" in str(result)
            finally:
                faults.clear_all()

            # an injected encoder fault: highlighted where the telemetry is shown
            faults.encoder_fault(FAULTY)
            try:
                await pilot.press("f2")
                page = app.query_one(MeasuredPage)
                await until(pilot, lambda: "LINK_ENCODER" in str(page.cell(FAULTY, "faults")),
                            what="fault bits shown")
                cell = page.cell(FAULTY, "faults")
                assert str(cell).startswith(f"0x{int(FaultBits.LINK_ENCODER):04X}")
                assert "on red" in _styled(cell)
                assert "on red" not in _styled(page.cell(11, "faults"))  # others are not
                await until(pilot, lambda: said(app, f"safety event EMCY: node {FAULTY}"),
                            what="the fault's EMCY")
                await pilot.press("f3")
                slaves = app.query_one("#slaves", DataTable)
                await until(pilot, lambda: "LINK_ENCODER" in str(
                    slaves.get_cell(str(FAULTY), "faults")), what="bus page fault")
                assert "on red" in _styled(slaves.get_cell(str(FAULTY), "faults"))
            finally:
                faults.encoder_fault(FAULTY, active=False)

            # every failure above was a message; the app is still running
            assert app.is_running
            m = client.motor(JOINT)
            assert m is not None and m.brake_status == BrakeStatus.ENGAGED
            await pilot.press("ctrl+q")

    try:
        run(scenario())
    finally:
        client.stop_client()
