"""``marmctl ping``, ``status`` and ``slaves`` through click's runner against an
in-process simulated MARM; the server-absent and busy error paths."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from cli_fixtures import (
    CONFIG,
    RATE_WINDOW,
    free_udp_port,
    in_process_server,
    ready_port,
    run_cli,
)

from marmctl.client import MarmClient

pytestmark = pytest.mark.timeout(60)


@pytest.fixture(scope="module")
def sim_server() -> Iterator[Any]:
    with in_process_server() as srv:
        yield srv


@pytest.fixture
def port(sim_server: Any) -> int:
    return ready_port(sim_server)

CONFIGURED = [11, 12, 13, 14, 15, 16, 17, 21, 22, 23, 24, 25, 26, 27,
              31, 32, 33, 34, 35, 36, 37, 40, 41]


def test_ping_prints_rtt_statistics(port: int) -> None:
    r = run_cli(port, "ping", "-n", "3", "-i", "0")
    assert r.code == 0, r.err
    assert f"127.0.0.1:{port}: 3 sent, 3 received, 0 lost" in r.out
    assert "rtt min/avg/p50/p99/max/stdev = " in r.out


def test_ping_json(port: int) -> None:
    r = run_cli(port, "--json", "ping", "-n", "4", "-i", "0")
    assert r.code == 0, r.err
    doc = r.json()
    assert doc["sent"] == 4 and doc["received"] == 4 and doc["lost"] == 0
    assert len(doc["samples_ms"]) == 4
    rtt = doc["rtt_ms"]
    assert 0 < rtt["min"] <= rtt["p50"] <= rtt["max"] < 1000
    assert rtt["min"] <= rtt["avg"] <= rtt["max"]


def test_status_table_and_json(port: int) -> None:
    r = run_cli(port, "status")
    assert r.code == 0, r.err
    # status connects as an observer: with no controller the server is IDLE.
    for label in ("state", "IDLE", "reference period (mean)", "rolling window",
                  "rate violations", "comm breaks", "references received",
                  "decode errors"):
        assert label in r.out
    r = run_cli(port, "--json", "status")
    assert r.code == 0, r.err
    doc = r.json()
    assert doc["state"] == "IDLE"
    assert doc["period_ms"] == pytest.approx(4.0)
    assert doc["safety"]["ref_window"] == RATE_WINDOW
    assert doc["safety"]["allowed_period_ms"] == [2.0, 4.44]
    assert {"refs_received", "refs_rejected", "overruns", "decode_errors"} <= \
        set(doc["counters"])
    assert doc["uptime_s"] > 0 and doc["cycle"] > 0
    # the bus load the topology needs at the server's 4 ms: 42 FD frames a cycle
    bus = doc["bus"]
    assert bus["fd"] is True and bus["frames_per_cycle"] == 42
    assert bus["frames_per_s"] == pytest.approx(42 * 250 + 23 * 10)
    assert bus["bitrate"] == 1_000_000 and bus["fits"] is False
    row = next(ln for ln in run_cli(port, "status").out.splitlines() if "bus load" in ln)
    assert "10730 frames/s" in row and "does NOT fit" in row


def test_slaves_table(port: int) -> None:
    r = run_cli(port, "slaves")
    assert r.code == 0, r.err
    assert "23 of 23 configured nodes on the bus" in r.out
    lines = r.out.splitlines()
    row16 = next(line for line in lines if "arm1_joint6" in line)
    for cell in ("16", "drive", "marm_drive.eds", "0x4D41524D", "0x00010402",
                 "OPERATIONAL", "none"):
        assert cell in row16
    assert any("power_board" in line and "0x00040001" in line for line in lines)


def test_slaves_json(port: int) -> None:
    r = run_cli(port, "--json", "slaves")
    assert r.code == 0, r.err
    rows = r.json()["slaves"]
    assert [s["node_id"] for s in rows] == CONFIGURED
    by_id = {s["node_id"]: s for s in rows}
    assert by_id[17]["device_class"] == "ft6" and by_id[17]["eds"] == "marm_ft6.eds"
    assert by_id[40]["product_code"] == 0x00030009
    assert by_id[16]["serial_number"] == 0x4D000000 + 16
    assert all(s["present"] and s["nmt_state"] == "OPERATIONAL" for s in rows)
    assert all(s["error_register"] == 0 and s["faults"] == [] for s in rows)
    assert all(s["age_s"] is not None and s["age_s"] < 1.0 for s in rows)
    # the state and the age come from the server's heartbeat consumer (not inferred)
    assert all(s["nmt_source"] == "server" and s["age_source"] == "heartbeat" for s in rows)


def test_server_absent_is_one_line_and_exit_3() -> None:
    absent = free_udp_port()
    r = run_cli(absent, "--timeout", "0.1", "ping")
    assert r.code == 3
    assert r.err.strip() == (f"marmctl: no reply from the server at 127.0.0.1:{absent} "
                             "after 3 attempts — is 'marmctl server' running?")
    assert r.out == ""
    for cmd in (["status"], ["slaves"], ["sdo", "read", "11", "Statusword"],
                ["leds", "on", "11"], ["move", "16", "--by", "0.1", "--time", "1"]):
        r = run_cli(absent, "--timeout", "0.05", *cmd)
        assert r.code == 3, (cmd, r.err)
        assert "is 'marmctl server' running?" in r.err and "Traceback" not in r.err


def test_debug_shows_the_traceback() -> None:
    r = run_cli(free_udp_port(), "--timeout", "0.05", "--debug", "ping")
    assert r.code == 3
    assert "Traceback (most recent call last)" in r.err
    assert "ServerUnreachable" in r.err


def test_bad_host_is_an_error_not_a_traceback() -> None:
    r = run_cli(None, "--host", "no-such-host.invalid", "--timeout", "0.1", "ping")
    assert r.code == 1
    assert r.err.startswith("marmctl: cannot reach the server at no-such-host.invalid:")
    assert "Traceback" not in r.err


def test_busy_when_another_client_controls(sim_server: Any, port: int) -> None:
    with MarmClient("127.0.0.1", port, client_name="pytest-holder") as holder:
        holder.connect()
        r = run_cli(port, "leds", "on", "16")  # needs control: refused
        observed = run_cli(port, "--json", "status")  # an observer: allowed
    assert r.code == 4
    assert "BUSY" in r.err and "another client controls the robot" in r.err
    assert observed.code == 0, observed.err
    assert observed.json()["state"] == "CONNECTED"


def test_read_only_commands_work_beside_a_controller(sim_server: Any, port: int) -> None:
    """Another client controls the robot, its motor 16 started: `motors status`, `slaves`,
    `sdo read` and `sdo info --values` connect as observers and answer, and nothing in
    the controller's session moves."""
    from marmctl.protocol.messages import ControlMode

    with MarmClient("127.0.0.1", port, client_name="pytest-holder") as holder:
        holder.connect()
        holder.retrieve_slave_info()
        holder.start_motors({16: ControlMode.POSITION})
        motors = run_cli(port, "--json", "motors", "status", "16")
        read = run_cli(port, "--json", "sdo", "read", "16", "Statusword",
                       "calibration.torque_sensor_gain")
        slaves = run_cli(port, "--json", "slaves")
        info = run_cli(port, "--json", "sdo", "info", "16", "--filter", "gains", "--values")
        dump = run_cli(port, "sdo", "dump", "16")
        refused = run_cli(port, "sdo", "write", "16", "user_data.int8_value", "1")
        assert holder.state.name == "MOTORS_STARTED" and holder.alive
        assert sorted(holder.started_motors) == [16]
        assert sim_server.session.controller is not None
        assert sim_server.session.state.name == "MOTORS_STARTED"
        holder.stop_motors()
    assert motors.code == 0, motors.err
    (status,) = motors.json()
    assert status["motor_id"] == 16  # "started" is about this (observer) session
    assert status["cia402_state"] == "OPERATION_ENABLED"
    assert read.code == 0, read.err
    statusword, gain = read.json()
    assert statusword["value"] & 0x6F == 0x27 and gain["value"] == pytest.approx(1.0)
    assert slaves.code == 0, slaves.err
    assert len([r for r in slaves.json()["slaves"] if r["present"]]) == 23
    assert info.code == 0, info.err
    assert dump.code == 0, dump.err
    assert "[DeviceComissioning]" in dump.out and "NodeID=16" in dump.out
    assert refused.code == 4 and "observer" not in refused.err  # writes need control


def test_env_vars_give_the_global_options(port: int) -> None:
    r = run_cli(None, "ping", "-n", "1", env={"MARM_PORT": str(port), "MARM_JSON": "1"})
    assert r.code == 0, r.err
    assert r.json()["received"] == 1


def test_signed_session_with_a_key_file(tmp_path: Path) -> None:
    from marmctl.config import load_robot_config
    from marmctl.protocol.auth import HmacAuthenticator, generate_key
    from marmctl.server.core import MarmServer

    key = generate_key()
    key_file = tmp_path / "marm.key"
    key_file.write_text(key.hex())
    key_file.chmod(0o600)
    srv = MarmServer(load_robot_config(CONFIG), sim=True, port=0,
                     authenticator=HmacAuthenticator(key))
    with srv:
        signed_port = srv.address[1]
        r = run_cli(signed_port, "--key-file", str(key_file), "--json", "ping", "-n", "2")
        assert r.code == 0, r.err
        assert r.json()["received"] == 2
        r = run_cli(signed_port, "--json", "ping", "-n", "1",
                    env={"MARM_KEY": key.hex(), "MARM_KEY_FILE": None})
        assert r.code == 0, r.err
        r = run_cli(signed_port, "--timeout", "0.1", "ping", env={"MARM_KEY": None,
                                                                  "MARM_KEY_FILE": None})
        assert r.code == 3  # unsigned datagrams are dropped by this server
        other = tmp_path / "other.key"
        other.write_text(generate_key().hex())
        other.chmod(0o600)
        r = run_cli(signed_port, "--timeout", "0.1", "--key-file", str(other), "ping")
        assert r.code == 3 and "does it use the same key?" in r.err


def test_status_shows_the_last_safety_event(sim_server: Any, port: int) -> None:
    """A comm break of another client's session: `status` (an observer beside it) shows
    the server's record of it, with the cause, the time and the detail."""
    from marmctl.protocol.messages import ControlMode, SafetyCause

    with MarmClient("127.0.0.1", port, client_name="tripping") as client:
        client.connect()
        client.retrieve_slave_info()
        client.start_motors({16: ControlMode.POSITION})
        motor = client.motor(16)
        assert motor is not None
        client.feed_motors({16: float(motor.link_position_rad)})  # then silence
        end = time.monotonic() + 5.0
        while (client.last_safety_event is None
               or client.last_safety_event.cause != SafetyCause.COMM_BREAK):
            assert time.monotonic() < end, "no comm break"
            time.sleep(0.01)
        table = run_cli(port, "status")
        doc = run_cli(port, "--json", "status")
    assert table.code == 0, table.err
    row = next(ln for ln in table.out.splitlines() if "last safety event" in ln)
    assert "COMM_BREAK (RECOVERY) at " in row and " s ago: communication break" in row
    last = doc.json()["safety"]["last_event"]
    assert last["cause"] == "COMM_BREAK" and last["action"] == "RECOVERY"
    assert "communication break: no reference for" in last["detail"]
    assert 0 <= last["age_s"] < 10 and last["time"][:4].isdigit()
    assert doc.json()["safety"]["recent_events"][-1] == last
