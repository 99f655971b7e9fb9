"""``marmctl eds show|check``: EDS/DCF files offline, JSON and tables, exit codes, no
tracebacks for bad files."""

from __future__ import annotations

from pathlib import Path

from cli_fixtures import ROOT, run_cli

CORPUS = ROOT / "tests" / "od" / "corpus"
ENTRY_KEYS = ["index", "subindex", "name", "data_type", "access", "pdo_mappable", "default",
              "value", "low", "high"]


def test_show_json_has_every_entry_with_its_fields() -> None:
    r = run_cli(None, "eds", "show", str(CORPUS / "profile_ds301.eds"), "--json")
    assert r.code == 0, r.err
    doc = r.json()
    assert doc["file"].endswith("profile_ds301.eds")
    assert all(list(e) == ENTRY_KEYS for e in doc["entries"])
    compact = [e for e in doc["entries"] if e["index"] == 0x2110]
    assert [e["subindex"] for e in compact] == list(range(17))
    assert compact[16] == {"index": 0x2110, "subindex": 16,
                           "name": "Variable Int32.Variable Int32_10", "data_type": "INTEGER32",
                           "access": "rw", "pdo_mappable": False, "default": 0, "value": None,
                           "low": -1000, "high": 1000}
    cob = next(e for e in doc["entries"] if (e["index"], e["subindex"]) == (0x1401, 1))
    assert cob["default"] == "0x300+$NODEID"  # kept as written without a node


def test_show_filter_node_and_dcf_values() -> None:
    r = run_cli(None, "--json", "eds", "show", str(CORPUS / "servo_node.dcf"), "--node", "7",
                "--filter", "cob-id emcy")
    assert r.code == 0, r.err
    [entry] = r.json()["entries"]
    assert (entry["default"], entry["value"], entry["low"], entry["high"]) == (
        0x87, 0x87, 0x87, 0x800000FF + 7)
    table = run_cli(None, "eds", "show", str(CORPUS / "servo_node.dcf"), "--node", "7", "-f",
                    "0x20")
    assert table.code == 0, table.err
    assert "Motor temperature limit" in table.out and "75.5" in table.out
    assert "0..100" in table.out
    assert "unknown DataType 0x0040" in table.err


def test_show_of_a_bad_file_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.eds"
    bad.write_text("not an eds\n")
    r = run_cli(None, "eds", "show", str(bad))
    assert r.code == 1
    assert r.err.strip() == ("marmctl: bad.eds:1: not an EDS/DCF file: text before the "
                             "first [section]: 'not an eds'")
    assert "Traceback" not in r.err + r.out


def test_check_exit_codes_and_profiles(tmp_path: Path) -> None:
    ok = run_cli(None, "--json", "eds", "check", str(CORPUS / "vendor_servo.eds"))
    assert ok.code == 0, ok.err
    doc = ok.json()
    assert (doc["profile"], doc["errors"], doc["warnings"]) == ("cia306", 0, 1)
    assert doc["findings"] == [{"severity": "warning", "file": "vendor_servo.eds",
                                "section": "2001",
                                "text": "unsupported DataType 0x0040 (read as DOMAIN)"}]
    marm = run_cli(None, "eds", "check", str(ROOT / "eds" / "marm_drive.eds"))
    assert marm.code == 0 and "0 error(s), 0 warning(s) (profile marm)" in marm.err
    quiet = run_cli(None, "eds", "check", str(ROOT / "eds" / "marm_drive.eds"), "-q")
    assert quiet.code == 0 and quiet.err == ""  # -q (after the subcommand too): no summary
    strict = run_cli(None, "eds", "check", "--profile", "marm",
                     str(CORPUS / "vendor_servo.eds"))
    assert strict.code == 1
    assert "unsupported DataType 0x0040" in strict.out
    broken = tmp_path / "broken.eds"
    broken.write_text((CORPUS / "profile_ds301.eds").read_text(encoding="utf-8").replace(
        "[1018]\nParameterName=Identity\nObjectType=0x9\nSubNumber=5",
        "[1018]\nParameterName=Identity\nObjectType=0x9\nSubNumber=6"))
    r = run_cli(None, "eds", "check", str(broken), "--json")
    assert r.code == 1
    assert {"severity": "error", "file": "broken.eds", "section": "1018",
            "text": "SubNumber=6 but 5 sub sections"} in r.json()["findings"]


def test_check_never_prints_a_traceback(tmp_path: Path) -> None:
    for name, data in (("bin.eds", b"\x00\xff\xfe garbage"), ("sub0.eds", b"[3010Sub0]\n"),
                       ("empty.eds", b"")):
        path = tmp_path / name
        path.write_bytes(data)
        r = run_cli(None, "eds", "check", str(path))
        assert r.code == 1, (name, r.out, r.err)
        assert "Traceback" not in r.out + r.err
