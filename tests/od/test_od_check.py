"""CiA 306 validation with the cia306 and marm profiles on the corpus and broken files."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from marmctl.od.check import (
    Profile,
    Severity,
    check_eds,
    default_profile,
    errors_of,
    log_eds_findings,
)

CORPUS = Path(__file__).resolve().parent / "corpus"
EDS_DIR = CORPUS.parent.parent.parent / "eds"


@pytest.mark.parametrize("name", ["profile_ds301.eds", "vendor_servo.eds",
                                  "sensor_latin1.eds", "servo_node.dcf"])
def test_corpus_files_have_no_cia306_error(name: str) -> None:
    assert default_profile(CORPUS / name) is Profile.CIA306
    assert errors_of(check_eds(CORPUS / name)) == []


def test_marm_files_get_the_marm_profile() -> None:
    for path in EDS_DIR.glob("*.eds"):
        assert default_profile(path) is Profile.MARM
        assert check_eds(path) == []


def test_warnings_say_where() -> None:
    servo = [f.message() for f in check_eds(CORPUS / "vendor_servo.eds")]
    assert servo == ["vendor_servo.eds [2001]: unsupported DataType 0x0040 (read as DOMAIN)"]
    sensor = check_eds(CORPUS / "sensor_latin1.eds")
    assert {f.severity for f in sensor} == {Severity.WARNING}
    texts = [f.message() for f in sensor]
    assert any("line 130: [2101] DefaultValue again" in t for t in texts), texts
    assert any("[DeviceInfo]: VendorNumber: empty" in t for t in texts), texts


def test_marm_rules_apply_only_in_the_marm_profile(tmp_path: Path) -> None:
    text = (CORPUS / "profile_ds301.eds").read_text(encoding="utf-8")
    path = tmp_path / "no_default.eds"
    path.write_text(text.replace("DefaultValue=254\nPDOMapping=0\n", "PDOMapping=0x0\n"))
    assert errors_of(check_eds(path)) == []
    marm = [f.message() for f in errors_of(check_eds(path, Profile.MARM))]
    assert "no_default.eds [1400sub2]: no DefaultValue" in marm
    assert not any("PDOMapping" in m for m in marm)  # 0x0 is 0


def test_pdo_mapping_sub0_is_a_count_not_the_highest_sub_index(tmp_path: Path) -> None:
    # 0x1601 has 2 entry sections and maps 0: not a problem in either profile
    path = CORPUS / "profile_ds301.eds"
    assert not any("highest sub-index" in f.text for f in check_eds(path, Profile.MARM))
    text = path.read_text(encoding="utf-8").replace(
        "[1018Sub0]\nParameterName=max sub-index\nObjectType=0x7\nDataType=0x0005\n"
        "AccessType=ro\nDefaultValue=4", "[1018Sub0]\nParameterName=max sub-index\n"
        "ObjectType=0x7\nDataType=0x0005\nAccessType=ro\nDefaultValue=3")
    broken = tmp_path / "record.eds"
    broken.write_text(text)
    found = [f for f in check_eds(broken) if "highest sub-index" in f.text]
    assert [(f.severity, f.section) for f in found] == [(Severity.WARNING, "1018Sub0")]


def test_broken_files_are_findings_not_tracebacks(tmp_path: Path) -> None:
    bom = tmp_path / "bom.eds"
    bom.write_bytes(b"\xef\xbb\xbf" + (CORPUS / "profile_ds301.eds").read_bytes())
    assert errors_of(check_eds(bom)) == []
    junk = tmp_path / "junk.eds"
    junk.write_bytes(b"\x00\x01 not an eds")
    [finding] = check_eds(junk)
    assert finding.severity is Severity.ERROR and "cannot parse" in finding.text
    no_type = tmp_path / "no_type.eds"
    no_type.write_text((CORPUS / "profile_ds301.eds").read_text(encoding="utf-8").replace(
        "[1017]\nParameterName=Producer heartbeat time\nObjectType=0x7\nDataType=0x0006\n",
        "[1017]\nParameterName=Producer heartbeat time\nObjectType=0x7\n"))
    messages = [f.message() for f in errors_of(check_eds(no_type))]
    assert "no_type.eds [1017]: no DataType" in messages
    assert any("cannot be read as CiA 306" in m for m in messages)


def test_the_master_logs_the_findings_once(caplog: pytest.LogCaptureFixture,
                                           tmp_path: Path) -> None:
    path = tmp_path / "servo.eds"
    path.write_bytes((CORPUS / "vendor_servo.eds").read_bytes())
    with caplog.at_level(logging.WARNING, logger="marmctl.od"):
        assert len(log_eds_findings(path)) == 1
        assert log_eds_findings(path) == []  # once per file
    assert [r.getMessage() for r in caplog.records] == [
        "EDS check: servo.eds [2001]: unsupported DataType 0x0040 (read as DOMAIN)"]
