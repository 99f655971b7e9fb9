"""``marmctl gui`` end to end: the pilot drives the Motor Reference page against a simulated
MARM over real UDP (server in its own process); the emulated drives' telemetry says what
the robot did. The joint starts in position mode, its brake releases, a typed target and the
slider move it smoothly from where it is, the Measured Data page shows it moving, the
references stop (LAST_REF), the brake engages and the controller stops."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from typing import Any

import pytest
from gui_kit import JOINT, Recorder, click, controller, run, said, start_server, until
from textual.widgets import DataTable, Input, SelectionList

from marmctl.gui.app import MarmGui
from marmctl.gui.measured import MeasuredPage
from marmctl.gui.model import GuiModel
from marmctl.gui.widgets import Slider, Trace
from marmctl.protocol.messages import BrakeStatus, Cia402State, ControlMode
from marmctl.protocol.states import ClientState, ServerState

pytestmark = pytest.mark.timeout(300)

MOVE_RAD = 0.25


@pytest.fixture(scope="module")
def sim() -> Iterator[Any]:
    srv = start_server()
    try:
        yield srv
    finally:
        srv.close()


def test_gui_starts_moves_brakes_and_stops_a_joint(sim: Any) -> None:
    port = int(sim.address[1])
    # One client in this process: the GUI's. (A second one, an observer, doubles the
    # telemetry this process decodes; on a loaded machine its receive thread then keeps
    # the client's lock so busy that the reference stream stalls.)
    client = controller(port)
    rec = Recorder(client)

    def pos() -> float:
        m = client.motor(JOINT)
        assert m is not None
        return float(m.link_position_rad)

    async def scenario() -> None:
        app = MarmGui(GuiModel(client), refresh_s=0.2)
        async with app.run_test(size=(200, 60)) as pilot:
            # pick the joint, position mode (the default), default gains, Start
            app.query_one("#joints", SelectionList).select(JOINT)
            assert app.query_one("#gain-0", Input).value == "200"
            await click(pilot, "#start")
            await until(pilot, lambda: app.query_one(f"#row-{JOINT}"), what="joint row")
            assert client.state == ClientState.MOTORS_STARTED
            assert said(app, f"controllers started: {JOINT} in POSITION mode", "ok")
            await until(pilot, lambda: (m := client.motor(JOINT)) is not None
                        and m.control_mode == ControlMode.POSITION
                        and m.cia402_state == Cia402State.OPERATION_ENABLED,
                        what="drive enabled in position mode")

            # brakes: the observer and the row show them released
            await click(pilot, "#release")
            await until(pilot, lambda: client.motor(JOINT).brake_status  # type: ignore[union-attr]
                        == BrakeStatus.RELEASED, what="brake released")
            await until(pilot, lambda: "released" in str(
                app.query_one(f"#measured-{JOINT}").render()), what="row shows released")

            # a typed target: the joint goes there, from where it was, without a jump
            q0 = pos()
            target = q0 + MOVE_RAD
            app.query_one(f"#target-{JOINT}", Input).value = f"{target:.4f}"
            rec.start()
            await click(pilot, f"#send-{JOINT}")
            await until(pilot, lambda: abs(pos() - target) < 0.01, what="at the target")
            samples = rec.stop()
            assert client.state == ClientState.MOTORS_CONTROLLED
            assert said(app, f"joint {JOINT} → {target:+.4f} rad", "ok")
            moving = [s for s in samples if abs(s[1] - q0) > 1e-6]
            assert moving, "the drive never saw a new reference"
            refs = [r for _, r, _ in samples]
            # per server cycle: a telemetry sample this (loaded) process did not see
            # widens the step between two it did, a jump does not
            steps = [abs(rb - ra) / max(1, cb - ca)
                     for (ca, ra, _), (cb, rb, _) in itertools.pairwise(samples)]
            assert abs(refs[0] - q0) < 0.01  # the stream began where the joint was
            assert max(steps) < 0.03, max(steps)  # smooth: no jump (the move is 0.25 rad)

            # the slider: ten steps to the right = +0.1 rad
            slider = app.query_one(f"#slider-{JOINT}", Slider)
            slider.focus()
            await pilot.pause()
            for _ in range(10):
                await pilot.press("right")
            await until(pilot, lambda: abs(slider.value - (target + 0.1)) < 1e-6,
                        what="the slider ten steps to the right")
            await until(pilot, lambda: abs(pos() - (target + 0.1)) < 0.01,
                        what="at the slider's target")
            assert float(app.query_one(f"#target-{JOINT}", Input).value) == \
                pytest.approx(target + 0.1, abs=1e-3)

            # slowly back home, watching the Measured Data page while it moves (the page
            # is drawn once first: its first drawing is slow on a loaded machine)
            await pilot.press("f2")
            page = app.query_one(MeasuredPage)
            await until(pilot, lambda: page.cell(JOINT, "pos rad"), what="telemetry row")
            await pilot.press("f1")
            app.query_one("#speed", Input).value = "0.1"
            app.query_one(f"#target-{JOINT}", Input).value = f"{q0:.4f}"
            await click(pilot, f"#send-{JOINT}")
            await pilot.press("f2")
            first = str(page.cell(JOINT, "pos rad"))
            await until(pilot, lambda: str(page.cell(JOINT, "pos rad")) != first,
                        what="a moving position")
            await until(pilot, lambda: abs(float(str(page.cell(JOINT, "vel rad/s")))) > 0.005,
                        what="a velocity on the page")
            assert str(page.cell(JOINT, "CiA 402")) == "OPERATION_ENABLED"
            assert str(page.cell(JOINT, "brake")) == "RELEASED"
            await until(pilot, lambda: abs(pos() - q0) < 0.01, timeout_s=60, what="back home")
            trace = app.query_one(f"#trace-{JOINT}-link_position_rad", Trace)
            await until(pilot, lambda: max(trace.values) - min(trace.values) > 0.2,
                        what="the position plot spans the moves")
            assert JOINT in page.plotted  # started joints are plotted by default
            table = app.query_one("#joint-table", DataTable)  # Enter on a row: its plots
            table.focus()
            table.move_cursor(row=table.get_row_index("11"))
            await pilot.press("enter")
            await until(pilot, lambda: app.query_one("#plots-11"), what="plots of 11")
            assert page.plotted == [JOINT, 11] and not page.auto_plots

            # stop the references (LAST_REF), engage the brake, stop the controller
            await pilot.press("f1")
            await click(pilot, "#stop-refs")
            await until(pilot, lambda: client.state == ClientState.MOTORS_STARTED,
                        what="references stopped")
            await until(pilot, lambda: (st := client.server_status()) is not None
                        and st.state == ServerState.MOTORS_STARTED, what="server started")
            assert said(app, "references stopped (LAST_REF)", "ok")
            await click(pilot, "#engage")
            await until(pilot, lambda: client.motor(JOINT).brake_status  # type: ignore[union-attr]
                        == BrakeStatus.ENGAGED, what="brake engaged")
            await click(pilot, "#stop-motors")
            await until(pilot, lambda: client.state == ClientState.MOTORS_STOPPED,
                        what="controllers stopped")
            await until(pilot, lambda: not app.query(f"#row-{JOINT}"), what="row removed")
            assert said(app, f"controllers stopped: {JOINT}", "ok")
            assert app.errors() == []
            await pilot.press("ctrl+q")

    try:
        run(scenario())
        assert client.last_safety_event is None  # nothing tripped on the way
    finally:
        client.stop_client()
