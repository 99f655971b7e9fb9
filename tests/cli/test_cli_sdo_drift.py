"""``marmctl sdo drift``: EDS default vs DCF vs live on the emulated MARM, after a write."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from cli_fixtures import in_process_server, ready_port, run_cli

pytestmark = pytest.mark.timeout(180)

NODE = "13"


@pytest.fixture(scope="module")
def sim_server() -> Iterator[Any]:
    with in_process_server() as srv:
        yield srv


@pytest.fixture
def port(sim_server: Any) -> int:
    return ready_port(sim_server)


def rows(result: Any) -> dict[str, dict[str, Any]]:
    return {o["address"]: o for o in result.json()["objects"]}


def test_drift_since_the_last_dump_after_a_write(port: int, tmp_path: Path) -> None:
    dumped = run_cli(port, "sdo", "dump", NODE, "-o", str(tmp_path))
    assert dumped.code == 0, dumped.err
    assert (tmp_path / f"node_{NODE}.dcf").is_file()
    same = run_cli(port, "--json", "sdo", "drift", NODE, "--dumps", str(tmp_path))
    assert same.code == 0, same.out + same.err
    doc = same.json()
    assert doc["differs"] == 0 and doc["dcf"] == str(tmp_path / f"node_{NODE}.dcf")
    # process data differs from the EDS and is shown, never counted
    statusword = rows(same)["0x6041:0"]
    assert statusword["counted"] is False and "PDO-mapped" in statusword["why"]

    wrote = run_cli(port, "sdo", "write", NODE, "calibration.torque_sensor_gain", "1.25")
    assert wrote.code == 0, wrote.err
    try:
        after = run_cli(port, "--json", "sdo", "drift", NODE, "--dumps", str(tmp_path))
        assert after.code == 1
        assert after.json()["differs"] == 1
        gain = rows(after)["0x2011:2"]
        assert (gain["default"], gain["dcf"], gain["live"]) == (1.0, 1.0, 1.25)
        assert gain["differs"] == ["live≠dcf", "live≠eds"] and gain["counted"]
        assert gain["why"] == "stored by 0x1010: survives a reset"
        table = run_cli(port, "sdo", "drift", NODE, "--dcf", str(tmp_path / f"node_{NODE}.dcf"))
        assert table.code == 1
        assert "calibration.torque_sensor_gain" in table.out and "live≠dcf" in table.out
        assert "1 difference(s) that matter" in table.err
    finally:
        assert run_cli(port, "sdo", "write", NODE, "calibration.torque_sensor_gain",
                       "1.0").code == 0


def test_drift_without_a_dcf_compares_with_the_eds(port: int, tmp_path: Path) -> None:
    r = run_cli(port, "--json", "sdo", "drift", NODE, "--dumps", str(tmp_path))
    assert r.json()["dcf"] is None
    found = rows(r)
    # the drive's per-joint torque limit is not the EDS default: that is drift from the EDS
    limit = found["0x2010:4"]
    assert limit["differs"] == ["live≠eds"] and limit["counted"]
    assert r.code == 1
    # the master configures the cycle period: rw, not stored
    assert found["0x1006:0"]["why"] == "rw, not stored: lost at the next reset"
