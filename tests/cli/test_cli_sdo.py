"""``marmctl sdo info|read|write`` through click's runner against an in-process simulated
MARM: names as in the EDS, values typed by the EDS, checks before sending, aborts."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from cli_fixtures import in_process_server, ready_port, run_cli

pytestmark = pytest.mark.timeout(60)


@pytest.fixture(scope="module")
def sim_server() -> Iterator[Any]:
    with in_process_server() as srv:
        yield srv


@pytest.fixture
def port(sim_server: Any) -> int:
    return ready_port(sim_server)


def test_read_by_name_any_case_and_by_index(port: int) -> None:
    r = run_cli(port, "--json", "sdo", "read", "11", "statusword", "0x2011:2",
                "Identity object.Vendor-ID", "0x1008", "calibration.ENCODER_OFFSET_RAD")
    assert r.code == 0, r.err
    docs = r.json()
    assert [d["name"] for d in docs] == [
        "Statusword", "calibration.torque_sensor_gain", "Identity object.Vendor-ID",
        "Manufacturer device name", "calibration.encoder_offset_rad"]
    assert [d["address"] for d in docs] == ["0x6041", "0x2011:2", "0x1018:1", "0x1008",
                                            "0x2011:1"]
    assert docs[0]["type"] == "UNSIGNED16" and isinstance(docs[0]["value"], int)
    assert docs[1]["value"] == pytest.approx(1.0)
    assert docs[2]["value"] == 0x4D41524D
    assert docs[3]["value"] == "MARM joint drive"
    assert all(d["node_id"] == 11 for d in docs)


def test_read_table(port: int) -> None:
    r = run_cli(port, "sdo", "read", "16", "Identity object.Vendor-ID", "led")
    assert r.code == 0, r.err
    assert "1296126541 (0x4D41524D)" in r.out
    assert "Identity object.Vendor-ID" in r.out and "0x1018:1" in r.out


def test_write_parses_values_by_data_type_and_reads_back(port: int) -> None:
    r = run_cli(port, "--json", "sdo", "write", "12",
                "user_data.int8_value", "-0x10",
                "user_data.uint32_value", "0xDEADBEEF",
                "user_data.real32_value", "1.25",
                "user_data.bool_value", "on",
                "user_data.string_value", "hello marm",
                "user_data.octets_value", "01 02 ff")
    assert r.code == 0, r.err
    assert [d["value"] for d in r.json()] == [-16, 0xDEADBEEF, 1.25, True, "hello marm",
                                              "0102ff"]
    r = run_cli(port, "--json", "sdo", "read", "12", "user_data.int8_value",
                "user_data.uint32_value", "user_data.real32_value", "user_data.bool_value",
                "user_data.string_value", "user_data.octets_value")
    assert r.code == 0, r.err
    assert [d["value"] for d in r.json()] == [-16, 0xDEADBEEF, 1.25, True, "hello marm",
                                              "0102ff"]
    r = run_cli(port, "sdo", "write", "12", "user_data.int8_value", "0",
                "user_data.bool_value", "false")
    assert r.code == 0, r.err
    assert "node 12: written" in r.out


def test_info_table_filter_and_values(port: int) -> None:
    r = run_cli(port, "sdo", "info", "11", "--filter", "CALIBRATION")
    assert r.code == 0, r.err
    assert "calibration.torque_sensor_gain" in r.out and "0.5..2" in r.out
    assert "Statusword" not in r.out
    r = run_cli(port, "--json", "sdo", "info", "11", "--filter", "0x2011", "--values")
    assert r.code == 0, r.err
    doc = r.json()
    assert doc["node_id"] == 11
    objs = {o["name"]: o for o in doc["objects"]}
    gain = objs["calibration.torque_sensor_gain"]
    assert (gain["index"], gain["sub"], gain["address"]) == (0x2011, 2, "0x2011:2")
    assert (gain["type"], gain["access"], gain["low"], gain["high"]) == \
        ("REAL32", "rw", 0.5, 2.0)
    assert gain["default"] == pytest.approx(1.0) and gain["value"] == pytest.approx(1.0)
    assert all(o["address"].startswith("0x2011") for o in doc["objects"])


def test_info_of_the_whole_dictionary(port: int) -> None:
    r = run_cli(port, "--json", "sdo", "info", "41")
    assert r.code == 0, r.err
    names = [o["name"] for o in r.json()["objects"]]
    assert "Statusword" not in names and "Identity object.Product code" in names
    assert len(names) > 20


# --- error paths -------------------------------------------------------------------


def test_unknown_node_is_a_usage_error(port: int) -> None:
    for args in (["read", "19", "Statusword"], ["write", "99", "led", "1"],
                 ["info", "200"]):
        r = run_cli(port, "sdo", *args)
        assert r.code == 2, r.err
        assert "Invalid value for 'NODE': unknown node" in r.err
        assert "nodes are 11-17, 21-27, 31-37, 40, 41" in r.err


def test_unknown_object_names_close_matches(port: int) -> None:
    r = run_cli(port, "sdo", "read", "11", "Statusward")
    assert r.code == 2  # refused before sending: usage
    assert r.err.strip() == ("marmctl: node 11: no object 'Statusward' in marm_drive.eds; "
                             "did you mean 'Statusword'? (list them: marmctl sdo info 11)")
    r = run_cli(port, "sdo", "read", "40", "0x2011:2")
    assert r.code == 2 and "no object 0x2011:2 in marm_imu.eds" in r.err
    r = run_cli(port, "sdo", "read", "11", "calibration")
    assert r.code == 2 and "is the ARRAY/RECORD 0x2011" in r.err


def test_read_only_write_is_refused_before_sending(port: int) -> None:
    r = run_cli(port, "sdo", "write", "11", "Statusword", "0x27")
    assert r.code == 2  # refused before sending: usage
    assert r.err.strip() == ("marmctl: node 11: Statusword (0x6041, UNSIGNED16, ro) is "
                             "read-only per marm_drive.eds; write refused; nothing was "
                             "written")


def test_out_of_range_value_quotes_the_eds_range(port: int) -> None:
    r = run_cli(port, "sdo", "write", "11", "calibration.torque_sensor_gain", "3.0")
    assert r.code == 2  # refused before sending: usage
    assert r.err.strip() == ("marmctl: node 11: calibration.torque_sensor_gain (0x2011:2, "
                             "REAL32, rw) must be within 0.5..2.0 per marm_drive.eds; got "
                             "'3.0'; nothing was written")
    r = run_cli(port, "sdo", "write", "11", "user_data.uint8_value", "256")
    assert r.code == 2 and "must fit UNSIGNED8 (0..255)" in r.err
    r = run_cli(port, "sdo", "write", "11", "user_data.int16_value", "1.5")
    assert r.code == 2 and "expects an integer" in r.err
    r = run_cli(port, "sdo", "write", "11", "user_data.bool_value", "maybe")
    assert r.code == 2 and "expects a boolean" in r.err


def test_a_refusal_writes_nothing(port: int) -> None:
    r = run_cli(port, "sdo", "write", "13", "user_data.int32_value", "7",
                "calibration.torque_sensor_gain", "9")
    assert r.code == 2  # refused before sending: usage
    r = run_cli(port, "--json", "sdo", "read", "13", "user_data.int32_value")
    assert r.json()[0]["value"] == 0


def test_sdo_abort_prints_code_and_cia_meaning(port: int) -> None:
    # the EDS allows -1..10; the drive supports -1, 8, 9, 10 and aborts the rest
    r = run_cli(port, "sdo", "write", "11", "Modes of operation", "5")
    assert r.code == 5
    assert r.err.strip() == ("marmctl: node 11: Modes of operation (0x6060): SDO abort "
                             "0x06090030 Value range of parameter exceeded (only for write "
                             "access)")


def test_odd_number_of_write_arguments_is_a_usage_error(port: int) -> None:
    r = run_cli(port, "sdo", "write", "11", "led")
    assert r.code == 2 and "'led' has no value" in r.err


def test_process_data_object_is_refused_by_the_server(port: int) -> None:
    r = run_cli(port, "sdo", "write", "11", "Controlword", "6")
    assert r.code == 4
    assert "process data (RPDO)" in r.err and "Traceback" not in r.err


# --- sdo drift: EDS default vs DCF vs live ----------------------------------------------

DRIFT_NODE = "13"


def drift_rows(result: Any) -> dict[str, dict[str, Any]]:
    return {o["address"]: o for o in result.json()["objects"]}


def test_drift_since_the_last_dump_after_a_write(port: int, tmp_path: Path) -> None:
    dumped = run_cli(port, "sdo", "dump", DRIFT_NODE, "-o", str(tmp_path))
    assert dumped.code == 0, dumped.err
    assert (tmp_path / f"node_{DRIFT_NODE}.dcf").is_file()
    same = run_cli(port, "--json", "sdo", "drift", DRIFT_NODE, "--dumps", str(tmp_path))
    assert same.code == 0, same.out + same.err
    doc = same.json()
    assert doc["differs"] == 0 and doc["dcf"] == str(tmp_path / f"node_{DRIFT_NODE}.dcf")
    # process data differs from the EDS and is shown, never counted
    statusword = drift_rows(same)["0x6041:0"]
    assert statusword["counted"] is False and "PDO-mapped" in statusword["why"]

    wrote = run_cli(port, "sdo", "write", DRIFT_NODE, "calibration.torque_sensor_gain", "1.25")
    assert wrote.code == 0, wrote.err
    try:
        after = run_cli(port, "--json", "sdo", "drift", DRIFT_NODE, "--dumps", str(tmp_path))
        assert after.code == 1
        assert after.json()["differs"] == 1
        gain = drift_rows(after)["0x2011:2"]
        assert (gain["default"], gain["dcf"], gain["live"]) == (1.0, 1.0, 1.25)
        assert gain["differs"] == ["live≠dcf", "live≠eds"] and gain["counted"]
        assert gain["why"] == "stored by 0x1010: survives a reset"
        dcf = tmp_path / f"node_{DRIFT_NODE}.dcf"
        table = run_cli(port, "sdo", "drift", DRIFT_NODE, "--dcf", str(dcf))
        assert table.code == 1
        assert "calibration.torque_sensor_gain" in table.out and "live≠dcf" in table.out
        assert "1 difference(s) that matter" in table.err
        quiet = run_cli(port, "sdo", "drift", DRIFT_NODE, "--dcf", str(dcf), "-q")
        assert quiet.code == 1 and "difference(s) that matter" not in quiet.err  # -q: data only
    finally:
        assert run_cli(port, "sdo", "write", DRIFT_NODE, "calibration.torque_sensor_gain",
                       "1.0").code == 0


def test_drift_without_a_dcf_compares_with_the_eds(port: int, tmp_path: Path) -> None:
    r = run_cli(port, "--json", "sdo", "drift", DRIFT_NODE, "--dumps", str(tmp_path))
    assert r.json()["dcf"] is None
    found = drift_rows(r)
    # the drive's per-joint torque limit is not the EDS default: that is drift from the EDS
    limit = found["0x2010:4"]
    assert limit["differs"] == ["live≠eds"] and limit["counted"]
    assert r.code == 1
    # the master configures the cycle period: rw, not stored
    assert found["0x1006:0"]["why"] == "rw, not stored: lost at the next reset"
