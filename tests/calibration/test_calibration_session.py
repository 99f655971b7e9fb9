"""Calibration sessions against the real server on the emulated MARM over UDP.

The emulator keeps its stored parameters in a state directory (see calibration_kit), so
"restart the emulator" stops the server and the emulator and starts new ones on the same
directory: only what 0x1010 stored survives.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from calibration_kit import (
    ROOT,
    connected,
    emulated_robot,
    read,
    robot_config,
    set_parameter_value,
)

from marmctl.calibration import (
    CalibrationError,
    Change,
    DcfError,
    dictionaries_for,
    diff,
    dump,
    load,
    read_dcf,
    read_journal,
    rollback,
    write_dcf,
)
from marmctl.client import MarmClient
from marmctl.errors import CommandRejected, SdoAbortError
from marmctl.od.dictionary import EdsDictionary

pytestmark = pytest.mark.timeout(180)

NODE = 11
CONFIG = robot_config()
DICTS: dict[int, EdsDictionary] = dictionaries_for(CONFIG)

#: calibration edits of node 11, in the order a load writes them (index order)
EDITS = {
    "2010sub6": ((0x2010, 6), "65.5"),  # joint_limits.temperature_warning_degC
    "2011sub2": ((0x2011, 2), "1.25"),  # calibration.torque_sensor_gain
    "2011sub3": ((0x2011, 3), "-0.75"),  # calibration.torque_sensor_offset_Nm
    "2011sub4": ((0x2011, 4), "-250"),  # calibration.motor_temperature_offset_cdegC
    "2030sub5": ((0x2030, 5), "-9007199254740993"),  # user_data.int64_value
}


def dump_node(client: MarmClient, path: Path, node: int = NODE) -> Path:
    """Dump a node into a DCF; objects a loaded test machine made time out are dumped
    again (the tests edit them)."""
    values: dict[tuple[int, int], Any] = {}
    for _ in range(3):
        result = dump(client, [node], DICTS)[node]
        assert result.ok, result.failed
        values.update(result.values)
        if all(key in values for key in result.errors):
            break
    missing = [e for e in DICTS[node] if e.readable and (e.index, e.sub) not in values]
    assert not missing, missing
    write_dcf(path, DICTS[node], node, values, node_name=CONFIG.node(node).name,
              network_name=CONFIG.name)
    return path


def differences(client: MarmClient, dcf: Path, **kwargs: Any) -> list[Any]:
    """diff() without the rows of objects that could not be read (an SDO timeout on a
    loaded test machine); those rows say so (``error``), they are never a difference."""
    rows = diff(client, NODE, dcf, dictionaries=DICTS, **kwargs)
    assert all("0x05040000" in d.error for d in rows if d.error), rows
    return [d for d in rows if not d.error]


def edit_all(path: Path) -> None:
    for section, (_, text) in EDITS.items():
        set_parameter_value(path, section, text)


def read_edited(client: MarmClient, node: int = NODE) -> dict[tuple[int, int], Any]:
    return {key: read(client, node, key) for key, _ in EDITS.values()}


@pytest.fixture
def robot(tmp_path: Path) -> Iterator[tuple[Any, Any]]:
    with emulated_robot(tmp_path / "state") as pair:
        yield pair


def test_calibration_round_trip_with_restart_and_rollback(tmp_path: Path) -> None:
    """The issue's demonstration: dump -> edit a calibration value -> diff shows it ->
    load with store -> restart the emulator -> dump shows the new value; rollback
    returns the old value (and a second rollback changes nothing)."""
    state, dcf = tmp_path / "state", tmp_path / "node_11.dcf"
    with emulated_robot(state) as (server, _), connected(server) as client:
        dump_node(client, dcf)
        assert read_dcf(dcf, DICTS[NODE]).values[(0x2011, 2)] == 1.0
        set_parameter_value(dcf, "2011sub2", "1.25")  # torque_sensor_gain

        assert [(d.address, d.file_value, d.live_value, d.action)
                for d in differences(client, dcf)] == [("0x2011:2", 1.25, 1.0, "load")]

        report = load(client, dcf, store=True, journal_dir=tmp_path / "journals",
                      dictionaries=DICTS)
        assert report.status == "completed"
        assert [(c.address, c.old, c.new, c.status) for c in report.changes] == [
            ("0x2011:2", 1.0, 1.25, "verified")]
        assert report.stored == [NODE]
        assert report.journal is not None and report.journal.parent == tmp_path / "journals"
        journal_path = report.journal

    # restart the emulator (and the server): only stored parameters survive
    with emulated_robot(state) as (server, _), connected(server) as client:
        after = dump_node(client, tmp_path / "after_restart.dcf")
        assert read_dcf(after, DICTS[NODE]).values[(0x2011, 2)] == 1.25
        assert differences(client, dcf) == []

        undo = rollback(client, journal_path, dictionaries=DICTS)
        assert undo.ok
        assert [(r.address, r.before, r.target, r.status) for r in undo.restores] == [
            ("0x2011:2", 1.25, 1.0, "restored")]
        assert undo.stored == [NODE]  # the load stored, so the rollback stores too
        assert read(client, NODE, "0x2011:2") == 1.0

        again = rollback(client, journal_path, dictionaries=DICTS)
        assert again.ok and [r.status for r in again.restores] == ["already"]

    with emulated_robot(state) as (server, _), connected(server) as client:
        assert read(client, NODE, "0x2011:2") == 1.0  # the rollback was stored

    journal = read_journal(journal_path)
    assert journal.finished and journal.rollbacks == 2
    assert journal.header is not None
    assert journal.header["files"][0]["sha256"] == read_dcf(dcf).sha256


def test_interrupted_load_by_an_sdo_timeout_is_rolled_back_completely(
        robot: tuple[Any, Any], tmp_path: Path) -> None:
    server, emulator = robot
    dcf = tmp_path / "node_11.dcf"
    with connected(server) as client:
        dump_node(client, dcf)
        before = read_edited(client)
        edit_all(dcf)
        seen: list[Change] = []

        def on_change(change: Change) -> None:
            seen.append(change)
            if len(seen) == 2:  # the node stops answering for the third object
                emulator.faults.sdo_timeout(NODE, 0x2011, 3)

        with pytest.raises(SdoAbortError) as failure:
            load(client, dcf, journal_dir=tmp_path / "j", dictionaries=DICTS,
                 on_change=on_change)
        assert any("marmctl sdo rollback" in note for note in failure.value.__notes__)
        journal = read_journal(next((tmp_path / "j").iterdir()))
        assert journal.end is not None and journal.end["status"] == "failed"
        assert [(i.index, i.sub) for i in journal.intents] == [
            (0x2010, 6), (0x2011, 2), (0x2011, 3)]  # the third write was attempted
        assert [journal.outcomes[s].status for s in (1, 2, 3)] == [
            "verified", "verified", "failed"]
        assert read(client, NODE, "0x2011:2") == 1.25  # half the load is in

        emulator.faults.clear_all()
        undo = rollback(client, journal.path, dictionaries=DICTS)
        assert undo.ok
        assert [(r.address, r.status) for r in undo.restores] == [
            ("0x2011:3", "already"), ("0x2011:2", "restored"), ("0x2010:6", "restored")]
        assert read_edited(client) == before


def test_ctrl_c_during_a_load_is_rolled_back_completely(robot: tuple[Any, Any],
                                                        tmp_path: Path) -> None:
    server, _ = robot
    dcf = tmp_path / "node_11.dcf"
    with connected(server) as client:
        dump_node(client, dcf)
        before = read_edited(client)
        edit_all(dcf)

        def on_change(change: Change) -> None:
            if change.address == "0x2011:3":
                raise KeyboardInterrupt

        with pytest.raises(KeyboardInterrupt):
            load(client, dcf, store=True, journal_dir=tmp_path / "j", dictionaries=DICTS,
                 on_change=on_change)
        journal = read_journal(next((tmp_path / "j").iterdir()))
        assert journal.end is not None and journal.end["status"] == "interrupted"
        assert len(journal.intents) == 3 and journal.stores == []  # never got to store
        assert read_edited(client) != before

        undo = rollback(client, journal.path, dictionaries=DICTS)
        assert undo.ok and [r.status for r in undo.restores] == ["restored"] * 3
        assert undo.stored == []  # the load never stored
        assert read_edited(client) == before


CRASHING_LOAD = textwrap.dedent("""
    import os, sys
    from marmctl import MarmClient
    from marmctl.calibration import load
    host, port, dcf, journal_dir = sys.argv[1:]
    client = MarmClient(host, int(port), timeout_s=2.0)
    client.connect()
    done = []
    def on_change(change):
        done.append(change)
        if len(done) == 2:
            os._exit(17)  # a crash: no exception handler, no end record, no DISCONNECT
    load(client, dcf, journal_dir=journal_dir, on_change=on_change)
""")


def test_a_crash_during_a_load_leaves_a_journal_that_rolls_back(tmp_path: Path) -> None:
    dcf = tmp_path / "node_11.dcf"
    with emulated_robot(tmp_path / "state", idle_timeout_s=1.0) as (server, _):
        with connected(server) as client:
            dump_node(client, dcf)
            before = read_edited(client)
        edit_all(dcf)
        host, port = server.address
        crashed = subprocess.run(
            [sys.executable, "-c", CRASHING_LOAD, host, str(port), str(dcf),
             str(tmp_path / "j")], cwd=ROOT, capture_output=True, text=True, timeout=120,
            env=dict(os.environ, PYTHONPATH=str(ROOT)))
        assert crashed.returncode == 17, crashed.stderr
        journal = read_journal(next((tmp_path / "j").iterdir()))
        assert not journal.finished and len(journal.intents) == 2

        client = _connect_when_free(server.address)  # the dead client's session expires
        try:
            assert read_edited(client) != before
            undo = rollback(client, journal.path, dictionaries=DICTS)
            assert undo.ok and not undo.load_finished
            assert read_edited(client) == before
        finally:
            client.stop_client()


def _connect_when_free(address: tuple[str, int], timeout_s: float = 20.0) -> MarmClient:
    deadline = time.monotonic() + timeout_s
    while True:
        client = MarmClient(*address, timeout_s=2.0)
        try:
            client.connect()
            return client
        except CommandRejected:
            client.stop_client()
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def test_no_write_is_sent_before_its_intent_is_on_disk(robot: tuple[Any, Any],
                                                       tmp_path: Path) -> None:
    server, _ = robot
    dcf = tmp_path / "node_11.dcf"
    with connected(server) as client:
        dump_node(client, dcf)
        edit_all(dcf)
        journal: list[Path] = []
        checked: list[str] = []
        real_write = client.write_sdo

        def checked_write(node: int, values: Any, **kw: Any) -> Any:
            (address,) = values
            intents = read_journal(journal[0]).intents
            if address != "0x1010:1":
                assert intents and intents[-1].address == address
                assert intents[-1].node == node
            checked.append(address)
            return real_write(node, values, **kw)

        client.write_sdo = checked_write  # type: ignore[method-assign]
        report = load(client, dcf, journal_dir=tmp_path / "j", dictionaries=DICTS,
                      store=True, on_journal=journal.append)
        # (a write retried after an SDO timeout shows up twice in a row)
        assert list(dict.fromkeys(checked)) == [c.address for c in report.changes] + [
            "0x1010:1"]
        client.write_sdo = real_write  # type: ignore[method-assign]
        assert rollback(client, journal[0], dictionaries=DICTS).ok


def test_bad_input_writes_nothing(robot: tuple[Any, Any], tmp_path: Path) -> None:
    server, _ = robot
    dcf = tmp_path / "node_11.dcf"
    journals = tmp_path / "j"
    with connected(server) as client:
        dump_node(client, dcf)
        before = read_edited(client)
        edit_all(dcf)
        set_parameter_value(dcf, "2011sub1", "4.0")  # encoder offset outside -pi..pi
        with pytest.raises(CalibrationError, match=r"\[2011sub1\].*must be within"):
            load(client, dcf, journal_dir=journals, dictionaries=DICTS)
        assert read_edited(client) == before and not journals.exists()

        set_parameter_value(dcf, "2011sub1", "0.0")
        with pytest.raises(DcfError, match="product code"):  # a drive file for an FT6
            load(client, dcf, node=17, journal_dir=journals, dictionaries=DICTS)
        with pytest.raises(CalibrationError, match="node 99 is not in the robot"):
            load(client, dcf, node=99, journal_dir=journals, dictionaries=DICTS)
        assert read_edited(client) == before and not journals.exists()


def test_only_stored_parameters_are_loaded_and_dry_run_writes_nothing(
        robot: tuple[Any, Any], tmp_path: Path) -> None:
    server, _ = robot
    dcf = tmp_path / "node_11.dcf"
    with connected(server) as client:
        dump_node(client, dcf)
        set_parameter_value(dcf, "2011sub2", "1.5")  # stored: loaded
        set_parameter_value(dcf, "6007", "1")  # rw, not stored: only with volatile
        set_parameter_value(dcf, "1017", "250")  # heartbeat: the master's
        set_parameter_value(dcf, "2012sub1", "50.0")  # ro gear ratio: never
        set_parameter_value(dcf, "2002sub1", "123.0")  # gains: process data
        with dcf.open("a") as handle:
            handle.write("\n[2FFF]\nParameterName=mystery\nObjectType=0x7\n"
                         "DataType=0x0007\nAccessType=rw\nParameterValue=7\n")

        actions = {d.address: d.action for d in differences(client, dcf,
                                                            include_readonly=True)}
        assert actions["0x2011:2"] == "load"
        assert actions["0x6007:0"].startswith("skip: not a stored parameter")
        assert actions["0x1017:0"].startswith("skip: communication object")
        assert actions["0x2012:1"] == "skip: ro: never written"
        assert actions["0x2002:1"].startswith("skip: process data")
        assert actions["0x2FFF:0"] == "skip: not in marm_drive.eds"

        plan = load(client, dcf, dry_run=True, journal_dir=tmp_path / "j",
                    dictionaries=DICTS)
        assert plan.status == "dry-run" and plan.journal is None
        assert [(c.address, c.status) for c in plan.changes] == [("0x2011:2", "planned")]
        assert any("2FFF" in w for w in plan.warnings)
        assert read(client, NODE, "0x2011:2") == 1.0 and not (tmp_path / "j").exists()

        volatile = load(client, dcf, journal_dir=tmp_path / "j", dictionaries=DICTS,
                        include_volatile=True)
        assert [c.address for c in volatile.changes] == ["0x2011:2", "0x6007:0"]
        assert read(client, NODE, "0x1017") == 100  # never loaded
        assert rollback(client, volatile.journal or Path(), dictionaries=DICTS).ok
        assert read(client, NODE, "0x6007") == 3


def test_a_dcf_without_node_id_loads_with_node(robot: tuple[Any, Any], tmp_path: Path
                                               ) -> None:
    """CiA 306 lets a DCF have no NodeID and empty values: --node names the node from the
    first read on ($NODEID resolves with it); an empty value is skipped with a warning."""
    server, _ = robot
    dcf = tmp_path / "node_11.dcf"
    with connected(server) as client:
        dump_node(client, dcf)
        text = dcf.read_text()
        assert "\nNodeID=11\n" in text
        dcf.write_text(text.replace("\nNodeID=11\n", "\n"))
        set_parameter_value(dcf, "1014", "$NODEID+0x80")
        set_parameter_value(dcf, "2011sub3", "")
        set_parameter_value(dcf, "2011sub2", "1.5")
        with pytest.raises(DcfError, match="no NodeID: give the node"):
            load(client, dcf, dry_run=True, dictionaries=DICTS)
        plan = load(client, dcf, node=NODE, dry_run=True, dictionaries=DICTS)
        assert [(c.node, c.address, c.status) for c in plan.changes] == [
            (NODE, "0x2011:2", "planned")]
        assert "node_11.dcf: [2011sub3] ParameterValue is empty: skipped" in plan.warnings


def test_dump_several_nodes_of_every_class(robot: tuple[Any, Any], tmp_path: Path) -> None:
    server, _ = robot
    nodes = [16, 17, 40, 41]
    with connected(server) as client:
        progress: list[tuple[int, int, int]] = []
        dumps = dump(client, nodes, DICTS,
                     on_node=lambda n, done, total: progress.append((n, done, total)))
    assert progress == [(16, 1, 4), (17, 2, 4), (40, 3, 4), (41, 4, 4)]
    for node in nodes:
        result = dumps[node]
        assert result.ok, result.failed
        readable = [e for e in DICTS[node] if e.readable]
        assert len(result.values) + len(result.errors) == len(readable)
        # only an SDO timeout (a loaded test machine) may leave an object unread
        assert all("0x05040000" in why for why in result.errors.values()), result.errors
        path = write_dcf(tmp_path / f"node_{node}.dcf", DICTS[node], node, result.values,
                         node_name=CONFIG.node(node).name).path
        assert read_dcf(path).node_id == node
    assert dumps[17].values.get((0x1018, 4), 0x4D000011) == 0x4D000011  # serial number


def test_a_node_that_does_not_answer_is_reported(robot: tuple[Any, Any]) -> None:
    server, emulator = robot
    emulator.faults.drop_node(12)
    with contextlib.ExitStack() as stack:
        stack.callback(emulator.faults.restore_node, 12)
        client = stack.enter_context(connected(server))
        dumps = dump(client, [12, 13], DICTS)
    assert not dumps[12].ok and "12" in dumps[12].failed
    assert dumps[13].ok


@pytest.mark.parametrize("state", ["MOTORS_STARTED", "MOTORS_CONTROLLED"])
def test_load_and_rollback_refuse_while_motors_run(state: str, tmp_path: Path) -> None:
    """Checked on the client's state before anything is read, written or journaled
    (the CLI turns IllegalTransition into WrongState, exit 4)."""
    import types

    from marmctl.calibration.journal import JournalWriter
    from marmctl.errors import IllegalTransition
    from marmctl.protocol.states import ClientState

    client: Any = types.SimpleNamespace(state=ClientState[state])  # no I/O possible
    dcf = write_dcf(tmp_path / "node_11.dcf", DICTS[NODE], NODE, {}).path
    with pytest.raises(IllegalTransition, match="SDO_WRITE is not allowed in state"):
        load(client, dcf, journal_dir=tmp_path / "j", dictionaries=DICTS)
    assert not (tmp_path / "j").exists()

    with JournalWriter.create(tmp_path, {"nodes": [NODE]}, "j.jsonl") as writer:
        writer.intent(node=NODE, index=0x2011, sub=2, name="gain", data_type="REAL32",
                      old=1.0, new=1.5)
    with pytest.raises(IllegalTransition, match="SDO_WRITE"):
        rollback(client, tmp_path / "j.jsonl", dictionaries=DICTS)
    assert read_journal(tmp_path / "j.jsonl").rollbacks == 0  # nothing appended


def test_server_lost_in_the_middle_of_a_load(tmp_path: Path) -> None:
    """The server dies between two writes (the client times out); a new server on the
    same emulated robot rolls the half-done load back."""
    import can

    from marmctl.errors import CommandTimeout, NotAliveError
    from marmctl.server.core import MarmServer

    dcf = tmp_path / "node_11.dcf"
    with emulated_robot(tmp_path / "state") as (server, emulator):
        with connected(server, timeout_s=0.5) as client:
            dump_node(client, dcf)
            before = read_edited(client)
            edit_all(dcf)
            seen: list[Change] = []

            def on_change(change: Change) -> None:
                seen.append(change)
                if len(seen) == 2:
                    server.close()

            with pytest.raises((CommandTimeout, NotAliveError)) as failure:
                load(client, dcf, journal_dir=tmp_path / "j", dictionaries=DICTS,
                     on_change=on_change)
            assert any("rollback" in note for note in failure.value.__notes__)
        journal = read_journal(next((tmp_path / "j").iterdir()))
        assert journal.end is not None and journal.end["status"] == "failed"
        assert len(journal.intents) == 3  # the third write never got an answer

        bus = can.Bus(interface="virtual", channel=emulator.bus.channel_id, fd=True)
        try:
            with MarmServer(CONFIG, bus, port=0) as again, connected(again) as client:
                assert read_edited(client) != before
                undo = rollback(client, journal.path, dictionaries=DICTS)
                assert undo.ok and read_edited(client) == before
        finally:
            bus.shutdown()
