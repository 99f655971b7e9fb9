"""``marmctl sdo dump|diff|load|rollback`` end to end: the real command line (global
options, the ``sdo`` group, the exit-code mapping) against the server on the emulated
MARM."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from calibration_kit import CONFIG_PATH, connected, emulated_robot, read, set_parameter_value
from click.testing import CliRunner

from marmctl.calibration import read_dcf, read_journal
from marmctl.cli import cli, main
from marmctl.cli.exit_codes import ExitCode

pytestmark = pytest.mark.timeout(180)


def marmctl(port: int, *argv: str) -> list[str]:
    """``marmctl --port PORT --config marm.yaml --timeout 3 ARGV``."""
    return ["--port", str(port), "--config", str(CONFIG_PATH), "--timeout", "3", *argv]


@pytest.fixture
def robot(tmp_path: Path) -> Iterator[Any]:
    with emulated_robot(tmp_path / "state") as (server, emulator):
        yield server, emulator


def run(port: int, capsys: pytest.CaptureFixture[str], *argv: str
        ) -> tuple[int, str, str]:
    """The marmctl command line with its exit-code mapping (as the console script)."""
    code = main(marmctl(port, *argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_round_trip(robot: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
                        ) -> None:
    server, _ = robot
    port = server.address[1]
    dcf = tmp_path / "dumps" / "node_11.dcf"

    code, out, err = run(port, capsys, "sdo", "dump", "arm1_joint1", "-o", str(dcf))
    assert code == ExitCode.OK, err
    assert "arm1_joint1" in out and read_dcf(dcf).node_name == "arm1_joint1"
    code, _, err = run(port, capsys, "sdo", "dump", "11", "-o", str(dcf))
    assert code == ExitCode.USAGE and "--force" in err  # never overwrites silently

    set_parameter_value(dcf, "2011sub2", "1.5")
    code, out, err = run(port, capsys, "--json", "sdo", "diff", "11", str(dcf))
    assert code == 1, err  # differs, as diff(1)
    rows = json.loads(out)["differences"]
    # an object a loaded test machine made time out is a row with "error", not a value
    assert all("0x05040000" in d["error"] for d in rows if d["error"]), out
    assert [(d["object"], d["file"], d["live"], d["action"])
            for d in rows if not d["error"]] == [("0x2011:2", 1.5, 1.0, "load")], out

    code, out, err = run(port, capsys, "sdo", "load", str(dcf), "--dry-run")
    assert code == ExitCode.OK and "would change 1 value" in out, err

    journals = tmp_path / "journals"
    code, out, err = run(port, capsys, "--json", "sdo", "load", str(dcf), "--store",
                         "--journal-dir", str(journals))
    assert code == ExitCode.OK, err
    report = json.loads(out)
    assert report["status"] == "completed" and report["stored"] == [11]
    assert [(c["object"], c["old"], c["new"], c["status"]) for c in report["changes"]] == [
        ("0x2011:2", 1.0, 1.5, "verified")]
    journal = Path(report["journal"])
    assert journal.parent == journals and "journal:" in err

    code, out, err = run(port, capsys, "--json", "sdo", "diff", "11", str(dcf))
    rows = json.loads(out)["differences"]
    assert code == (1 if rows else ExitCode.OK), err  # only rows a timeout left unread
    assert [d for d in rows if not d["error"]] == [], out

    code, out, err = run(port, capsys, "--json", "sdo", "rollback", str(journal))
    assert code == ExitCode.OK, err
    undo = json.loads(out)
    assert undo["ok"] and [r["status"] for r in undo["restores"]] == ["restored"]
    with connected(server) as client:
        assert read(client, 11, "0x2011:2") == 1.0
    assert read_journal(journal).rollbacks == 1

    code, out, err = run(port, capsys, "sdo", "rollback", str(journal))
    assert code == ExitCode.OK and "already back 1" in out, err


def test_cli_dump_all_to_a_directory_and_load_it_back(robot: Any, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    server, _ = robot
    port = server.address[1]
    folder = tmp_path / "robot"
    code, out, err = run(port, capsys, "--json", "sdo", "dump", "16,17,40-41",
                         "-o", str(folder))
    assert code == ExitCode.OK, err
    files = json.loads(out)["files"]
    assert [f["node"] for f in files] == [16, 17, 40, 41]
    assert sorted(p.name for p in folder.iterdir()) == [
        "node_16.dcf", "node_17.dcf", "node_40.dcf", "node_41.dcf"]
    code, out, err = run(port, capsys, "sdo", "load", str(folder), "--journal-dir",
                         str(tmp_path / "j"))
    assert code == ExitCode.OK and "changed 0 value(s)" in out, err


def test_cli_errors_have_exit_codes_and_no_traceback(robot: Any, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]
                                                     ) -> None:
    server, emulator = robot
    port = server.address[1]
    dcf = tmp_path / "node_11.dcf"
    assert run(port, capsys, "sdo", "dump", "11", "-o", str(dcf))[0] == ExitCode.OK

    code, _, err = run(port, capsys, "sdo", "dump", "99", "-o", str(tmp_path / "x"))
    assert code == ExitCode.USAGE and "unknown node id(s) 99" in err

    code, _, err = run(port, capsys, "sdo", "load", str(dcf), "--node", "17")
    assert code == ExitCode.ERROR and "product code" in err and "Traceback" not in err

    set_parameter_value(dcf, "2011sub2", "3.0")  # above the EDS HighLimit 2.0
    code, _, err = run(port, capsys, "sdo", "load", str(dcf))
    assert code == ExitCode.USAGE and "nothing was written" in err  # refused before sending

    set_parameter_value(dcf, "2011sub2", "1.0")
    emulator.faults.sdo_timeout(11, 0x2011, 3)  # the current value cannot be read
    code, _, err = run(port, capsys, "sdo", "load", str(dcf), "--journal-dir",
                       str(tmp_path / "j"))
    assert code == ExitCode.ERROR and "nothing was written" in err, err
    assert not (tmp_path / "j").exists()
    emulator.faults.clear_all()

    # the drive refuses the second write (its own check: position_max below position_min)
    set_parameter_value(dcf, "2010sub1", "-1.0")
    set_parameter_value(dcf, "2010sub2", "-2.0")
    code, _, err = run(port, capsys, "sdo", "load", str(dcf), "--journal-dir",
                       str(tmp_path / "j"))
    assert code == ExitCode.SDO_ABORT, err
    assert "after 1 verified change(s)" in err and "undo: marmctl sdo rollback" in err
    (journal,) = (tmp_path / "j").iterdir()
    with connected(server) as client:
        assert read(client, 11, "0x2010:1") == -1.0
    code, out, err = run(port, capsys, "sdo", "rollback", str(journal))
    assert code == ExitCode.OK and "restored 1, already back 1, failed 0" in out, err
    with connected(server) as client:
        assert read(client, 11, "0x2010:1") == pytest.approx(-2.9)


def test_cli_dump_to_stdout_with_click_runner(robot: Any, tmp_path: Path) -> None:
    server, _ = robot
    port = server.address[1]
    runner = CliRunner()
    result = runner.invoke(cli, marmctl(port, "sdo", "dump", "41"))
    assert result.exit_code == 0, result.output
    dcf = tmp_path / "from_stdout.dcf"
    dcf.write_text(result.stdout)
    parsed = read_dcf(dcf)
    assert parsed.node_id == 41 and parsed.node_name == "power_board"
    assert parsed.values[(0x2302, 1)] == 42.0  # thresholds.undervoltage_V

    result = runner.invoke(cli, marmctl(port, "--json", "sdo", "dump", "41"))
    assert result.exit_code == 0, result.output
    document = json.loads(result.stdout)
    assert document["node"] == 41 and document["values"]["0x2302:1"] == 42.0

    result = runner.invoke(cli, marmctl(port, "sdo", "dump", "all"))
    assert result.exit_code == 2 and "several nodes need -o" in result.output


def test_cli_diff_exit_code_refused_action_and_rollback_messages(
        robot: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """diff: 0 same / 1 differs, `refused` where load would refuse; rollback --dry-run
    says what it would restore and writes nothing; a DCF given as a journal is named."""
    server, _ = robot
    port = server.address[1]
    dcf = tmp_path / "node_11.dcf"
    assert run(port, capsys, "sdo", "dump", "11", "-o", str(dcf))[0] == ExitCode.OK
    code, out, err = run(port, capsys, "--json", "sdo", "diff", "11", str(dcf))
    rows = json.loads(out)["differences"]
    # a value a loaded machine made time out is a row with "error" (and exit 1)
    assert all(d["error"] for d in rows), out
    assert code == (1 if rows else ExitCode.OK), err

    set_parameter_value(dcf, "2011sub2", "3.0")  # above the EDS HighLimit 2.0
    code, out, err = run(port, capsys, "--json", "sdo", "diff", "11", str(dcf))
    assert code == 1, err
    (row,) = [d for d in json.loads(out)["differences"] if not d["error"]]
    assert row["object"] == "0x2011:2" and row["action"].startswith("refused: ")
    assert "0.5..2.0" in row["action"], row
    code, _, err = run(port, capsys, "sdo", "load", str(dcf))  # as the column said
    assert code == ExitCode.USAGE and "nothing was written" in err

    code, _, err = run(port, capsys, "sdo", "rollback", str(dcf))
    assert code == ExitCode.ERROR and "this is a DCF, not a journal" in err, err
    assert "line 1" not in err

    set_parameter_value(dcf, "2011sub2", "1.25")
    journals = tmp_path / "journals"
    code, out, err = run(port, capsys, "--json", "sdo", "load", str(dcf), "--journal-dir",
                         str(journals))
    assert code == ExitCode.OK, err
    journal = json.loads(out)["journal"]
    code, out, err = run(port, capsys, "sdo", "rollback", journal, "--dry-run")
    assert code == ExitCode.OK, err
    assert "would restore 1 value(s) on node(s) 11" in out and "nothing written" in out
    assert "restored 0" not in out
    with connected(server) as client:
        assert read(client, 11, "0x2011:2") == 1.25  # the dry run wrote nothing
