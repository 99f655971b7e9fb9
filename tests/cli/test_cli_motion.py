"""``marmctl motors|brakes|leds|move`` through click's runner against an in-process
simulated MARM: one-shot sequences, safe stops on Ctrl-C and safety stops, error paths."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import pytest
from cli_fixtures import COMM_BREAK_S, in_process_server, ready_port, run_cli, wait_idle

import marmctl.control.stream
from marmctl.protocol.messages import BrakeStatus, Cia402State
from marmctl.protocol.states import ServerState

pytestmark = pytest.mark.timeout(60)


@pytest.fixture(scope="module")
def sim_server() -> Iterator[Any]:
    with in_process_server() as srv:
        yield srv


@pytest.fixture
def port(sim_server: Any) -> int:
    return ready_port(sim_server)


def wait_until(cond: Any, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.02)


def _motor_status(port: int, ids: str) -> list[dict[str, Any]]:
    r = run_cli(port, "--json", "motors", "status", ids)
    assert r.code == 0, r.err
    docs: list[dict[str, Any]] = r.json()
    return docs


def test_motors_start_one_shot_runs_the_whole_sequence(sim_server: Any, port: int) -> None:
    r = run_cli(port, "motors", "start", "16,26", "--mode", "position")
    assert r.code == 0, r.err
    assert "motors started: 16, 26" in r.out and "POSITION" in r.out
    assert "200, 0, 10, 0, 0" in r.out
    assert "one-shot session: disconnecting stops the motors" in r.err
    assert "session ends: motors stopped" in r.err
    wait_idle(sim_server)
    assert sim_server.safety_events == []
    assert all(d["cia402_state"] != Cia402State.OPERATION_ENABLED.name and not d["started"]
               for d in _motor_status(port, "16,26"))


def test_motors_start_json_gains_and_hold(port: int) -> None:
    t0 = time.monotonic()
    r = run_cli(port, "--json", "motors", "start", "arm2", "--mode", "impedance",
                "--gains", "800,8,1,0.5,0.01", "--hold", "0.3")
    assert r.code == 0, r.err
    assert time.monotonic() - t0 >= 0.3
    doc = r.json()
    assert doc["session"] == "one-shot" and doc["hold_s"] == 0.3
    assert [d["motor_id"] for d in doc["started"]] == [21, 22, 23, 24, 25, 26]
    assert all(d["mode"] == "IMPEDANCE" and d["gains"] == [800, 8, 1, 0.5, 0.01]
               for d in doc["started"])


def test_motors_start_bad_gains_and_idle_mode(port: int) -> None:
    r = run_cli(port, "motors", "start", "16", "--mode", "position", "--gains", "1,2,3")
    assert r.code == 2 and "gains are 5 finite numbers" in r.err
    r = run_cli(port, "motors", "start", "16", "--mode", "position", "--gains", "1,2,x,4,5")
    assert r.code == 2 and "gains are 5 numbers" in r.err


def test_motors_start_in_idle_mode(sim_server: Any, port: int) -> None:
    """Issue 14.4: idle was offered and always refused. As the paper's GUI does: the
    drives enabled, no torque, brakes engaged, telemetry flowing."""
    r = run_cli(port, "--json", "motors", "start", "16,26", "--mode", "idle", "--hold", "0.3")
    assert r.code == 0, r.err
    assert [d["mode"] for d in r.json()["started"]] == ["IDLE", "IDLE"]
    wait_idle(sim_server)
    assert sim_server.safety_events == []


def test_motors_stop_without_started_motors(port: int) -> None:
    r = run_cli(port, "motors", "stop")
    assert r.code == 0, r.err
    assert "nothing to stop" in r.out
    r = run_cli(port, "--json", "motors", "stop", "11")
    assert r.code == 0 and r.json() == {"stopped": []}


def test_motors_status_json(port: int) -> None:
    docs = _motor_status(port, "arm1")
    assert [d["motor_id"] for d in docs] == [11, 12, 13, 14, 15, 16]
    assert all(d["brake"] == BrakeStatus.ENGAGED.name and d["faults"] == [] for d in docs)
    r = run_cli(port, "motors", "status", "11")
    assert r.code == 0 and "arm1_joint1" in r.out and "ENGAGED" in r.out


def test_brakes_outside_a_motor_session_is_wrong_state(port: int) -> None:
    r = run_cli(port, "brakes", "release", "11")
    assert r.code == 4
    assert r.err.startswith("marmctl: brakes release: not allowed in state CONNECTED "
                            "(allowed in MOTORS_STARTED, MOTORS_CONTROLLED); start the "
                            "motors first, in the same session: `marmctl shell`")
    r = run_cli(port, "brakes", "engage", "arm1")
    assert r.code == 4 and "not allowed in state CONNECTED" in r.err
    assert "Traceback" not in r.err


def test_leds_on_and_off(port: int) -> None:
    r = run_cli(port, "leds", "on", "arm1")
    assert r.code == 0 and r.out.strip() == "leds on: 11-16"
    time.sleep(0.05)
    r = run_cli(port, "--json", "sdo", "read", "13", "led")
    assert r.json()[0]["value"] == 1
    r = run_cli(port, "--json", "leds", "off", "11-16")
    assert r.code == 0 and r.json() == {"leds": "off", "ids": [11, 12, 13, 14, 15, 16]}
    time.sleep(0.05)
    assert run_cli(port, "--json", "sdo", "read", "13", "led").json()[0]["value"] == 0


def test_move_one_shot(sim_server: Any, port: int) -> None:
    start = _motor_status(port, "16")[0]["position_rad"]
    r = run_cli(port, "--json", "move", "16", "--by", "0.2", "--time", "0.6")
    assert r.code == 0, r.err
    assert "moving 16" in r.err
    doc = r.json()
    assert doc["settled"] and doc["motors_stopped"]
    (joint,) = doc["joints"]
    assert joint["start_rad"] == pytest.approx(start, abs=0.01)
    assert joint["target_rad"] == pytest.approx(start + 0.2, abs=0.01)
    assert abs(joint["error_rad"]) <= 0.02 and joint["settled"]
    assert doc["refs_sent"] > 50  # streamed (at what rate depends on this machine)
    wait_idle(sim_server)
    assert sim_server.safety_events == []
    after = _motor_status(port, "16")[0]
    assert after["brake"] == "ENGAGED" and not after["started"]
    assert after["position_rad"] == pytest.approx(joint["target_rad"], abs=0.02)
    # and back, as a table
    r = run_cli(port, "move", "16", "--to", str(start), "--time", "0.5")
    assert r.code == 0, r.err
    assert "move 16 in 0.5 s" in r.out and "arm1_joint6" in r.out


def test_move_argument_errors(port: int) -> None:
    r = run_cli(port, "move", "16", "--time", "1")
    assert r.code == 2 and "give the target: --to RAD or --by RAD" in r.err
    r = run_cli(port, "move", "16", "--to", "0", "--by", "0", "--time", "1")
    assert r.code == 2
    r = run_cli(port, "move", "16,26", "--to", "0,0,0", "--time", "1")
    assert r.code == 2 and "3 values for 2 joints" in r.err
    r = run_cli(port, "move", "16", "--to", "nan", "--time", "1")
    assert r.code == 2 and "finite" in r.err


def test_move_out_of_range_target_is_refused_before_moving(sim_server: Any,
                                                           port: int) -> None:
    r = run_cli(port, "move", "16", "--to", "50", "--time", "1")
    assert r.code == 2
    assert "target +50.0000 rad of joint 16 is outside its limits" in r.err
    assert "nothing was moved" in r.err
    r = run_cli(port, "move", "16", "--by", "2.0", "--time", "0.05")
    assert r.code == 2
    assert "above its velocity limit 3.000 rad/s (arm1_joint6" in r.err
    assert "use --time 1.25 or more" in r.err
    wait_idle(sim_server)
    assert sim_server.safety_events == []


def test_negative_gains_are_refused_before_anything_is_sent(sim_server: Any,
                                                             port: int) -> None:
    """Issue 14.3: `move --gains -50,0,0,0,0` used to end rc 0 and leave drive 16 with
    PARAMS_OUT_OF_RANGE latched; the shared check refuses it and nothing is sent."""
    before = _motor_status(port, "16")[0]
    r = run_cli(port, "move", "16", "--by", "0.1", "--time", "1", "--gains", "-50,0,0,0,0")
    assert r.code == 2, r.err
    assert "position gain Kp = -50 is below 0, the low limit of EDS 0x2002:1" in r.err
    assert "nothing was sent" in r.err
    r = run_cli(port, "motors", "start", "16", "--mode", "impedance", "--gains",
                "1000,-10,1,0.7,-0.007")
    assert r.code == 2, r.err
    assert "impedance gain damping = -10" in r.err and "impedance gain tau_d = -0.007" \
        in r.err  # every problem, not the first
    wait_idle(sim_server)
    after = _motor_status(port, "16")[0]
    assert not after["started"] and after["faults"] == [] == before["faults"]
    assert after["position_rad"] == pytest.approx(before["position_rad"], abs=1e-3)


class _InterruptingStream(marmctl.control.stream.ReferenceStream):
    """A stream that raises KeyboardInterrupt from its 31st wait (Ctrl-C in the middle of a
    move)."""

    def wait(self) -> None:
        if self.ticks >= 30:  # (not ==: a loop that falls behind skips ticks)
            raise KeyboardInterrupt
        super().wait()


def test_ctrl_c_during_a_one_shot_move_stops_safely(sim_server: Any, port: int,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(marmctl.control.stream, "ReferenceStream", _InterruptingStream)
    r = run_cli(port, "move", "26", "--by", "0.3", "--time", "5")
    assert r.code == 130
    assert "move interrupted: references stopped, brakes engaged (26), motors stopped" \
        in r.err
    assert r.err.strip().endswith("marmctl: interrupted")
    wait_idle(sim_server)
    assert sim_server.safety_events == []  # a clean LAST_REF, not a comm break
    after = _motor_status(port, "26")[0]
    assert after["brake"] == "ENGAGED" and not after["started"]


class _StallingStream(marmctl.control.stream.ReferenceStream):
    """A stream that stalls once, at its 21st wait, for longer than the comm-break
    threshold."""

    stalled = False

    def wait(self) -> None:
        if self.ticks >= 20 and not self.stalled:  # (a loop that falls behind skips ticks)
            self.stalled = True
            time.sleep(COMM_BREAK_S + 0.5)
        super().wait()


def test_a_safety_stop_during_a_move_exits_6(sim_server: Any, port: int,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(marmctl.control.stream, "ReferenceStream", _StallingStream)
    r = run_cli(port, "move", "36", "--by", "0.3", "--time", "3")
    assert r.code == 6, r.err
    assert "safety stop" in r.err and "Traceback" not in r.err
    wait_idle(sim_server)
    assert any(e.cause.name == "COMM_BREAK" for e in sim_server.safety_events)
    assert sim_server.session.state == ServerState.IDLE


def test_motors_reset_clears_a_latched_encoder_fault(sim_server: Any, port: int) -> None:
    """Issue 14.3: a latched drive fault used to need a server restart. `motors reset`
    is a CiA 402 fault reset: refused (exit 4, the drive named) while the cause is
    there, done once the fault bits and the FAULT state are gone."""
    faults = sim_server.emulator.faults
    faults.encoder_fault(16)
    try:
        wait_until(lambda: _motor_status(port, "16")[0]["cia402_state"] == "FAULT", 2.0)
        assert "LINK_ENCODER" in _motor_status(port, "16")[0]["faults"]
        r = run_cli(port, "motors", "reset", "16")
        assert r.code == 4, r.err
        assert "fault(s) still present after a fault reset" in r.err
        assert "16 fault" in r.err and "LINK_ENCODER" in r.err
    finally:
        faults.encoder_fault(16, False)
    time.sleep(0.1)
    latched = _motor_status(port, "16")[0]
    assert latched["cia402_state"] == "FAULT" and "LINK_ENCODER" in latched["faults"]
    r = run_cli(port, "--json", "motors", "reset", "16")
    assert r.code == 0, r.err
    doc = r.json()
    assert doc["reset"] == [16]
    assert doc["motors"] == [{"motor_id": 16, "cia402_state": "SWITCH_ON_DISABLED",
                              "faults": []}]
    after = _motor_status(port, "16")[0]
    assert after["faults"] == [] and after["cia402_state"] != "FAULT"
    # and the drive works again
    r = run_cli(port, "move", "16", "--by", "0.05", "--time", "0.3")
    assert r.code == 0, r.err
    wait_idle(sim_server)
