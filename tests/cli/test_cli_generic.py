"""A ``generic`` device in the topology, end to end: a third-party-style CiA 402 servo
(tests/od/corpus/vendor_servo.eds: UTF-8 with BOM, an unknown data type, $NODEID limits)
next to the emulated MARM nodes. The emulator runs it from its EDS alone; the server
keeps it out of the drive bridge and of the cyclic image; slaves and every sdo command
work on it."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from cli_fixtures import CONFIG, ROOT, ready_port, run_cli, wait_idle

pytestmark = pytest.mark.timeout(180)

SERVO = ROOT / "tests" / "od" / "corpus" / "vendor_servo.eds"
NODE = "50"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    from marmctl.config import load_robot_config
    from marmctl.server.core import MarmServer

    folder = tmp_path_factory.mktemp("generic")
    yaml = CONFIG.read_text().replace("urdf: urdf/", f"urdf: {CONFIG.parent}/urdf/")
    yaml = yaml.replace("eds: ../eds/", f"eds: {ROOT}/eds/")
    yaml = yaml.replace("\nactuators:", f"\n  - {{id: {NODE}, class: generic, name: servo, "
                                        f"eds: {SERVO}}}\n\nactuators:", 1)
    config_path = folder / "marm.yaml"
    config_path.write_text(yaml)
    config = load_robot_config(config_path)
    srv = MarmServer(config, sim=True, port=0, switch_interval_s=0.0005,
                     comm_break_threshold_s=0.25, rolling_window=10_000)
    with srv:
        from marmctl.testing import wait_until_described

        wait_until_described(("127.0.0.1", int(srv.address[1])), 24, 30.0)
        wait_idle(srv)
        srv.test_config_path = config_path
        yield srv


def cli(server: Any, *args: str) -> Any:
    return run_cli(ready_port(server), "--config", str(server.test_config_path), *args)


def test_the_generic_node_is_on_the_bus_but_out_of_the_cyclic_image(server: Any) -> None:
    from marmctl.config import DeviceClass

    assert server.config.node(int(NODE)).device_class is DeviceClass.GENERIC
    assert int(NODE) in server.present
    assert int(NODE) not in server.cyclic.node_ids
    assert int(NODE) not in server.bridge.drive_ids
    assert type(server.emulator.nodes[int(NODE)]).__name__ == "GenericSlave"


def test_slaves_shows_nmt_state_and_heartbeat(server: Any) -> None:
    r = cli(server, "--json", "slaves")
    assert r.code == 0, r.err
    doc = r.json()
    rows = doc if isinstance(doc, list) else next(v for v in doc.values()
                                                  if isinstance(v, list))
    row = next(x for x in rows if x["node_id"] == int(NODE))
    assert (row["device_class"], row["eds"], row["present"]) == ("generic",
                                                               "vendor_servo.eds", True)
    assert (row["vendor_id"], row["product_code"]) == (0xAB, 0x5301)
    # from its heartbeat (200 ms, its own 0x1017), not from telemetry: it has none
    assert (row["nmt_state"], row["nmt_source"], row["age_source"]) == (
        "OPERATIONAL", "server", "heartbeat"), row
    assert row["age_s"] is not None and row["age_s"] < 1.0
    assert row["error_register"] == 0


def test_sdo_info_read_write(server: Any) -> None:
    info = cli(server, "--json", "sdo", "info", NODE, "--filter", "emcy")
    assert info.code == 0, info.err
    [emcy] = info.json()["objects"]
    assert emcy["default"] == 0x80 + int(NODE)
    read = cli(server, "--json", "sdo", "read", NODE, "Quick stop deceleration", "0x1008")
    assert [d["value"] for d in read.json()] == [10000, "Corpus Servo S1"]
    wrote = cli(server, "--json", "sdo", "write", NODE, "0x6085", "20000")
    assert wrote.code == 0, wrote.err
    assert cli(server, "--json", "sdo", "read", NODE, "0x6085").json()[0]["value"] == 20000
    refused = cli(server, "sdo", "write", NODE, "Motor temperature limit", "120")
    assert refused.code == 2 and "within 0.0..100.0" in refused.err  # hex REAL32 limits
    ro = cli(server, "sdo", "write", NODE, "0x6041", "1")
    assert ro.code == 2 and "read-only" in ro.err
    assert cli(server, "sdo", "write", NODE, "0x6085", "10000").code == 0


def test_motion_commands_refuse_it(server: Any) -> None:
    r = cli(server, "motors", "start", NODE, "--mode", "position")
    assert r.code == 2, (r.out, r.err)
    assert "generic, not a drive" in r.err


def test_dump_diff_load_rollback(server: Any, tmp_path: Path) -> None:
    dumped = cli(server, "sdo", "dump", NODE, "-o", str(tmp_path))
    assert dumped.code == 0, dumped.err
    dcf = tmp_path / f"node_{NODE}.dcf"
    text = dcf.read_text()
    assert "\nNodeID=50\n" in text
    text = re.sub(r"(\[6085\]\n(?:[^\[\n][^\n]*\n)*?)ParameterValue=10000",
                  r"\g<1>ParameterValue=15000", text)
    dcf.write_text(text)
    diff = cli(server, "--json", "sdo", "diff", NODE, str(dcf))
    assert any(d["object"] == "0x6085:0" for d in diff.json()["differences"]), diff.out
    loaded = cli(server, "--json", "sdo", "load", str(dcf), "--include-volatile",
                 "--journal-dir", str(tmp_path / "j"))
    assert loaded.code == 0, loaded.err
    assert cli(server, "--json", "sdo", "read", NODE, "0x6085").json()[0]["value"] == 15000
    drift = cli(server, "--json", "sdo", "drift", NODE, "--dumps", str(tmp_path))
    assert drift.code == 0, drift.out  # the DCF is what the node holds now
    journal = loaded.json()["journal"]
    back = cli(server, "sdo", "rollback", journal)
    assert back.code == 0, back.err
    assert cli(server, "--json", "sdo", "read", NODE, "0x6085").json()[0]["value"] == 10000
