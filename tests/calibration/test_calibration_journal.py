"""The journal survives a crash at any point: cut at every byte, it still reads, and the
rollback set is exactly the intents that reached the disk."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import pytest

from marmctl.calibration.errors import JournalError
from marmctl.calibration.journal import (
    FORMAT,
    JournalWriter,
    decode_value,
    encode_value,
    journal_name,
    read_journal,
)

HEADER = {"files": [{"path": "/x/node_11.dcf", "sha256": "ab" * 32, "node": 11}],
          "nodes": [11, 12], "store": True}
CHANGES: list[tuple[int, int, int, Any, Any]] = [
    (11, 0x2011, 2, 1.0, 1.25),
    (11, 0x2011, 4, 0, -250),
    (12, 0x2030, 12, "", "ünïcode text"),
    (12, 0x2030, 13, b"", b"\x00\xff"),
    (12, 0x2030, 11, float("nan"), 2.5),
]


def write_sample(directory: Path) -> Path:
    """A complete load journal: header, intent + result per change, store, end."""
    with JournalWriter.create(directory, HEADER, journal_name([11, 12])) as writer:
        for node, index, sub, old, new in CHANGES:
            seq = writer.intent(node=node, index=index, sub=sub, name=f"obj{index:X}",
                                data_type="X", old=old, new=new)
            writer.result(seq, "verified", read_back=new)
        writer.store(11)
        writer.store_result(11, "stored")
        writer.end("completed", done=len(CHANGES))
        return writer.path


def same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return bool(type(a) is type(b) and a == b)


def test_a_complete_journal_reads_back(tmp_path: Path) -> None:
    journal = read_journal(write_sample(tmp_path))
    assert journal.header is not None and journal.header["format"] == FORMAT
    assert journal.nodes == [11, 12]
    assert journal.finished and not journal.torn_tail
    assert [(i.node, i.index, i.sub) for i in journal.intents] == [c[:3] for c in CHANGES]
    for intent, change in zip(journal.intents, CHANGES, strict=True):
        assert same(intent.old, change[3]) and same(intent.new, change[4])
    assert [i.seq for i in journal.to_undo()] == [5, 4, 3, 2, 1]  # newest first
    assert all(o.status == "verified" for o in journal.outcomes.values())
    assert journal.stores == [11] and journal.stored == [11]


def test_every_line_is_strict_json(tmp_path: Path) -> None:
    for line in write_sample(tmp_path).read_text().splitlines():
        json.loads(line, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))


def test_cut_at_every_byte_still_reads_with_the_right_rollback_set(tmp_path: Path) -> None:
    data = write_sample(tmp_path / "full").read_bytes()
    # where each record's text ends (before its newline)
    ends, kinds, pos = [], [], 0
    for line in data.split(b"\n")[:-1]:
        pos += len(line)
        ends.append(pos)
        kinds.append(json.loads(line)["type"])
        pos += 1
    cut = tmp_path / "cut.jsonl"
    for size in range(len(data) + 1):
        cut.write_bytes(data[:size])
        journal = read_journal(cut)  # never raises
        complete = [k for k, end in zip(kinds, ends, strict=True) if end <= size]
        assert (journal.header is not None) == ("header" in complete), size
        expected = complete.count("intent")
        assert [i.seq for i in journal.to_undo()] == list(range(expected, 0, -1)), size
        assert journal.finished == ("end" in complete), size
        at_boundary = size == 0 or size in ends or size - 1 in ends
        assert journal.torn_tail == (not at_boundary), size


def test_a_zero_filled_tail_is_a_torn_line(tmp_path: Path) -> None:
    path = write_sample(tmp_path)
    with path.open("ab") as handle:
        handle.write(b"\x00" * 512)  # what some filesystems leave after a crash
    journal = read_journal(path)
    assert journal.torn_tail and journal.finished and len(journal.intents) == 5


def test_damage_before_the_last_line_is_refused(tmp_path: Path) -> None:
    path = write_sample(tmp_path)
    lines = path.read_bytes().split(b"\n")
    lines[2] = lines[2][:10]
    path.write_bytes(b"\n".join(lines))
    with pytest.raises(JournalError, match="line 3"):
        read_journal(path)


def test_other_files_are_not_journals(tmp_path: Path) -> None:
    path = tmp_path / "x.jsonl"
    path.write_text('{"type": "header", "format": "something-else", "version": 1}\n')
    with pytest.raises(JournalError, match="not a marmctl-calibration-journal"):
        read_journal(path)
    path.write_text('{"type": "intent", "seq": 1}\n')
    with pytest.raises(JournalError, match="before the header"):
        read_journal(path)
    path.write_text(f'{{"type": "header", "format": "{FORMAT}", "version": 99}}\n')
    with pytest.raises(JournalError, match="version 99"):
        read_journal(path)


def test_an_empty_or_headless_file_has_nothing_to_undo(tmp_path: Path) -> None:
    path = tmp_path / "x.jsonl"
    path.write_bytes(b"")
    journal = read_journal(path)
    assert journal.header is None and journal.to_undo() == [] and not journal.torn_tail
    path.write_bytes(b'{"type":"hea')
    assert read_journal(path).torn_tail


def test_append_cuts_a_torn_tail_first(tmp_path: Path) -> None:
    path = write_sample(tmp_path)
    with path.open("ab") as handle:
        handle.write(b'{"type":"rollback_be')  # a crash while appending
    with JournalWriter.append_to(path) as writer:
        writer.write({"type": "rollback_begin", "intents": 5, "time": "t"})
    journal = read_journal(path)
    assert not journal.torn_tail and journal.rollbacks == 1 and len(journal.intents) == 5


def test_every_record_is_fsynced(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    synced: list[int] = []
    real_fsync = os.fsync

    def counting_fsync(fd: int) -> None:
        synced.append(os.fstat(fd).st_size)
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", counting_fsync)
    path = write_sample(tmp_path)
    sizes = [i + 1 for i, b in enumerate(path.read_bytes()) if b == ord("\n")]
    # one fsync per record, each after the record's whole line (and the directory once)
    assert [s for s in synced if s in sizes] == sizes


def test_never_overwrites_a_journal(tmp_path: Path) -> None:
    name = journal_name([11])
    JournalWriter.create(tmp_path, HEADER, name).close()
    with pytest.raises(JournalError, match="cannot create"):
        JournalWriter.create(tmp_path, HEADER, name)


def test_journal_names() -> None:
    assert journal_name([11]).endswith("-node11.jsonl")
    assert journal_name([12, 11]).endswith("-nodes11-12.jsonl")
    assert journal_name(range(11, 17)).endswith("-nodes11-16+4.jsonl")


@pytest.mark.parametrize("value", [1, -5, 2**64 - 1, 0.1, True, "", "é", b"\x00\x01",
                                   float("inf"), float("-inf")])
def test_values_round_trip_through_strict_json(value: Any) -> None:
    text = json.dumps(encode_value(value), allow_nan=False)
    assert same(decode_value(json.loads(text)), value)
