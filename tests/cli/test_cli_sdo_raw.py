"""Raw SDO (``sdo read/write --type``): objects outside the EDS reach the device, which
answers (a value, or its abort code with the CiA text and exit 5).

The device here knows more than its EDS says, as real ones do: the emulated robot runs
the project's topology, while the server reads node 11 through an EDS without the
``user_data`` record (0x2030).
"""

from __future__ import annotations

import re
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest
from cli_fixtures import CONFIG, ROOT, ready_port, run_cli, wait_idle, warm_up

pytestmark = pytest.mark.timeout(90)


def _without_user_data(text: str) -> str:
    """marm_drive.eds without 0x2030 (its sections and its ManufacturerObjects line)."""
    text = re.sub(r"\n\[2030(sub[0-9A-F]+)?\]\n(?:[^\[\n][^\n]*\n)*", "\n", text)
    text = text.replace("SupportedObjects=14\n", "SupportedObjects=13\n", 1)
    return text.replace("14=0x2030\n", "", 1)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    from marmctl.config import load_robot_config
    from marmctl.control.realtime import realtime_scope
    from marmctl.server.core import MarmServer
    from slave_emulators.emulated_robot import EmulatedRobot

    folder = tmp_path_factory.mktemp("forgetful")
    eds = folder / "drive_without_user_data.eds"
    eds.write_text(_without_user_data((ROOT / "eds" / "marm_drive.eds").read_text()))
    yaml = CONFIG.read_text().replace("urdf: urdf/", f"urdf: {CONFIG.parent}/urdf/")
    yaml = yaml.replace("eds: ../eds/", f"eds: {ROOT}/eds/")
    yaml = yaml.replace(f"{{id: 11, class: drive, name: arm1_joint1, eds: {ROOT}/eds/"
                        "marm_drive.eds}", f"{{id: 11, class: drive, name: arm1_joint1, "
                        f"eds: {eds}}}")
    config_path = folder / "marm.yaml"
    config_path.write_text(yaml)
    config = load_robot_config(config_path)
    assert config.node(11).eds_path == eds
    channel = f"raw-sdo-{uuid.uuid4().hex[:8]}"
    emulator_bus = can.Bus(interface="marmlocal", channel=channel, fd=True)
    master_bus = can.Bus(interface="marmlocal", channel=channel, fd=True)
    emulator = EmulatedRobot(CONFIG, emulator_bus, mode="lockstep")  # the device: 0x2030 included
    with realtime_scope(30):  # as MarmServer(sim=True) starts its own (calibration_kit)
        emulator.start()
    srv = MarmServer(config, master_bus, port=0, switch_interval_s=0.0005,
                     comm_break_threshold_s=0.25, rolling_window=10_000)
    try:
        with srv:
            warm_up(int(srv.address[1]))
            wait_idle(srv)
            srv.test_config_path = config_path
            yield srv
    finally:
        emulator.stop()
        emulator_bus.shutdown()
        master_bus.shutdown()


@pytest.fixture
def port(server: Any) -> int:
    return ready_port(server)


def cli(port: int, server: Any, *args: str) -> Any:
    """marmctl with the forgetful topology (the CLI checks against the same EDS)."""
    return run_cli(port, "--config", str(server.test_config_path), *args)


def test_without_type_an_object_the_eds_lacks_is_refused_locally(server: Any, port: int
                                                                 ) -> None:
    r = cli(port, server, "sdo", "read", "11", "0x2030:3")
    assert r.code == 2
    assert "no object 0x2030:3 in drive_without_user_data.eds" in r.err
    assert "give --type for an object the EDS lacks" in r.err


def test_read_and_write_outside_the_eds_with_a_type(server: Any, port: int) -> None:
    before = cli(port, server, "--json", "sdo", "read", "11", "0x2030:8", "--type", "u32")
    assert before.code == 0, before.err
    [doc] = before.json()
    assert (doc["address"], doc["type"], doc["value"]) == ("0x2030:8", "UNSIGNED32", 0)
    w = cli(port, server, "--json", "sdo", "write", "11", "0x2030:8", "0xDEADBEEF", "--type",
                "u32")
    assert w.code == 0, w.err
    assert ("node 11: 0x2030:8 is not in drive_without_user_data.eds: written as "
            "UNSIGNED32 without EDS checks") in w.err
    after = cli(port, server, "--json", "sdo", "read", "11", "0x2030:8", "--type", "u32")
    assert after.json()[0]["value"] == 0xDEADBEEF
    # node 12 has the full EDS: the same object by name, another node's, untouched
    other = cli(port, server, "--json", "sdo", "read", "12", "user_data.uint32_value")
    assert other.code == 0 and other.json()[0]["value"] == 0
    # a string and bytes by type
    s = cli(port, server, "--json", "sdo", "read", "11", "0x1008", "--type", "str")
    assert s.json()[0]["value"] == "MARM joint drive"
    h = cli(port, server, "--json", "sdo", "read", "11", "0x1008", "--type", "hex")
    assert h.json()[0]["value"] == b"MARM joint drive".hex()


def test_the_device_aborts_with_its_code_and_text(server: Any, port: int) -> None:
    r = cli(port, server, "sdo", "read", "11", "0x5FFE:0", "--type", "u32")
    assert r.code == 5, (r.out, r.err)
    assert "SDO abort 0x06020000 Object does not exist in the object dictionary" in r.err
    w = cli(port, server, "sdo", "write", "11", "0x2030:6", "300", "--type", "u8")
    assert w.code == 2 and "UNSIGNED8" in w.err  # 300 does not fit: nothing sent
    wrong = cli(port, server, "sdo", "write", "11", "0x2030:2", "1", "--type", "u32")
    assert wrong.code == 5, (wrong.out, wrong.err)  # the device's type is INTEGER8
    assert "SDO abort 0x06070012 Data type does not match, length of service parameter " \
           "too high" in wrong.err
    short = cli(port, server, "sdo", "read", "11", "0x2030:3", "--type", "u32")
    assert short.code == 5  # INTEGER16 on the device: 2 bytes for a u32
    assert "0x06070010" in short.err and "the device sent 2 byte(s)" in short.err


def test_a_type_that_contradicts_the_eds_is_refused(server: Any, port: int) -> None:
    r = cli(port, server, "sdo", "read", "11", "0x6041", "--type", "u8")
    assert r.code == 2
    assert "--type u8 (UNSIGNED8) contradicts it" in r.err


def test_client_api_takes_a_type(server: Any, port: int) -> None:
    from marmctl.client import MarmClient
    from marmctl.errors import MessageError

    with MarmClient("127.0.0.1", port, client_name="raw-sdo") as client:
        client.connect()
        client.write_sdo(11, {"0x2030:4": -7}, data_type="i32")
        assert client.read_sdo(11, "0x2030:4", data_type="i32") == -7
        with pytest.raises(MessageError, match="unknown SDO type 'u7'"):
            client.read_sdo(11, "0x2030:4", data_type="u7")
    wait_idle(server)


def test_dictionary_gives_typed_entries_outside_the_eds(tmp_path: Path) -> None:
    from marmctl.od.dictionary import EdsDictionary
    from marmctl.od.values import decode, encode, to_python

    eds = tmp_path / "d.eds"
    eds.write_text(_without_user_data((ROOT / "eds" / "marm_drive.eds").read_text()))
    dictionary = EdsDictionary(eds)
    assert dictionary.get(0x2030, 1) is None
    entry = dictionary.resolve_typed("0x2030:5", "i32")
    assert (entry.in_eds, entry.address, entry.access) == (False, "0x2030:5", "rw")
    assert decode(entry, encode(entry, to_python(entry, "-7"))) == -7
