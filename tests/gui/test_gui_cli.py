"""``marmctl gui`` from the command line: its help, a clear error without a server, and a
whole session through ``marmctl.cli.main`` (the app headless, driven by an auto-pilot):
global options apply, and quitting while a joint moves stops it safely."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from click.testing import CliRunner
from gui_kit import JOINT, click, controller, free_udp_port, start_server, wait_for

from marmctl.protocol.messages import BrakeStatus, Cia402State
from marmctl.protocol.states import ClientState

pytestmark = pytest.mark.timeout(300)


def run_cli(*args: str) -> tuple[int, str, str]:
    """``marmctl ARGS`` in this process, exit codes as the console script gives them."""
    from marmctl.cli import main

    runner = CliRunner()
    with runner.isolation() as (out, err, _):
        code = main(list(args))
    return int(code), out.getvalue().decode(), err.getvalue().decode()


@pytest.fixture(scope="module")
def sim() -> Iterator[Any]:
    srv = start_server()
    try:
        yield srv
    finally:
        srv.close()


def test_help_describes_the_pages() -> None:
    code, out, _ = run_cli("gui", "--help")
    assert code == 0
    for text in ("Motor Reference", "Motor Measured Data", "Bus", "--period-ms",
                 "--observer", "LAST_REF", "Ctrl+Q"):
        assert text in out, text
    code, out, _ = run_cli("--help")
    assert code == 0 and "gui" in out


def test_no_server_is_one_clear_line() -> None:
    """The CLI's one line: the address and the hint (as `ping` says it), both roles."""
    port = str(free_udp_port())
    _, _, cli_line = run_cli("--port", port, "--timeout", "0.05", "ping")
    assert f"127.0.0.1:{port}" in cli_line and "is 'marmctl server' running?" in cli_line
    for role in ([], ["--observer"]):
        code, out, err = run_cli("--port", port, "--timeout", "0.05", "gui", *role)
        assert out == ""
        assert code == 3, err
        assert err == cli_line and "Traceback" not in err


def test_a_session_from_the_command_line_ends_safely(sim: Any,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    from textual.app import App
    from textual.widgets import Input, SelectionList

    from marmctl.gui.app import MarmGui

    port = int(sim.address[1])
    seen: dict[str, Any] = {}

    async def auto_pilot(pilot: Any) -> None:
        from gui_kit import until

        app = pilot.app
        try:
            await until(pilot, lambda: app.messages, what="the app ready")  # first layout
            client = app.model.client
            seen["period_s"] = client.period_s
            seen["configured"] = len(app.configured)
            app.query_one("#joints", SelectionList).select(JOINT)
            await click(pilot, "#start")
            await until(pilot, lambda: app.query_one(f"#row-{JOINT}"), what="row")
            await click(pilot, "#release")
            await until(pilot, lambda: client.motor(JOINT).brake_status
                        == BrakeStatus.RELEASED, what="released")
            q0 = client.motor(JOINT).link_position_rad
            app.query_one("#speed", Input).value = "0.1"
            app.query_one(f"#target-{JOINT}", Input).value = f"{q0 + 0.3:.4f}"
            await click(pilot, f"#send-{JOINT}")
            await until(pilot, lambda: abs(client.motor(JOINT).link_position_rad - q0)
                        > 0.02, what="moving")
            seen["state"] = client.state  # still moving when the user quits
            seen["errors"] = app.errors()
        except BaseException as exc:
            seen["failure"] = exc
        finally:
            await pilot.press("ctrl+q")

    def headless_run(self: MarmGui, **_: Any) -> None:
        App.run(self, headless=True, size=(200, 60), auto_pilot=auto_pilot)

    monkeypatch.setattr(MarmGui, "run", headless_run)
    code, _, err = run_cli("--port", str(port), "--timeout", "2", "gui", "--period-ms", "3.5")
    assert "failure" not in seen, seen.get("failure")
    assert code == 0, err
    assert "Traceback" not in err
    assert seen["period_s"] == pytest.approx(0.0035)
    assert seen["configured"] == 23  # the topology of --config (the default one)
    assert seen["state"] == ClientState.MOTORS_CONTROLLED
    assert seen["errors"] == []
    # on the way out: references stopped by the GUI, brakes engaged, motors stopped
    assert "gui: references stopped (LAST_REF): 16 holds" in err, err
    assert "brakes engaged (16)" in err and "motors stopped" in err, err

    client = controller(port)  # the robot is free again, and safe
    try:
        wait_for(lambda: (m := client.motor(JOINT)) is not None
                 and m.brake_status == BrakeStatus.ENGAGED
                 and m.cia402_state != Cia402State.OPERATION_ENABLED)
        assert client.last_safety_event is None
    finally:
        client.stop_client()
