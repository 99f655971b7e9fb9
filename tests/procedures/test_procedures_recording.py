"""Phase-linked recordings: ``procedure run --record run.mcap`` records the whole run
with each step's start and end on ``/marm/procedure`` (and in the report), and
``marmctl plot run.mcap --step NAME`` plots that step alone."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from marmctl import MarmClient
from marmctl.cli import main
from marmctl.procedures.runner import run_procedure
from marmctl.procedures.schema import load_procedure
from marmctl.recording import RecordingError
from marmctl.recording.reader import load_recording
from marmctl.recording.writer import PHASE_TOPIC
from marmctl.testing import retry_on_stall

pytestmark = pytest.mark.timeout(90)

ROOT = Path(__file__).resolve().parents[2]
SMOKE = ROOT / "configs" / "procedures" / "smoke.yaml"
MOVE = "wrist 16 by +0.1 rad"


def test_the_run_recording_marks_every_step(marm_server: Any, tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"

    def job() -> Any:
        with MarmClient(*marm_server.address) as client:
            return run_procedure(client, load_procedure(SMOKE), record_path=out)
    report = retry_on_stall(job)
    assert report.ok, report.to_json()
    assert report.details["recordings"][0]["path"] == str(out)

    # the mcap library itself reads the topic: a start and an end per step
    with out.open("rb") as f:
        phases = [(m.log_time, json.loads(m.data)) for _, ch, m in
                  make_reader(f).iter_messages(topics=[PHASE_TOPIC])]
    ran = [s for s in report.steps if s.start_ns]
    assert len(phases) == 2 * len(ran)
    assert [p["name"] for _, p in phases if p["phase"] == "start"] == [s.name for s in ran]

    rec = load_recording(out)
    steps = {s["step"]: s for s in rec.steps()}
    for step in ran:  # the report and the recording agree on every time range
        marked = steps[step.index]
        assert marked["name"] == step.name
        assert (marked["start_ns"], marked["end_ns"]) == (step.start_ns, step.end_ns)
        assert marked["status"] == step.status.value
        assert step.to_dict()["start_ns"] == step.start_ns
    move = next(s for s in ran if s.name == MOVE)
    part = rec.step(MOVE)
    samples = len(part.motor_status)
    # the move streams ~1 s of telemetry at 4 ms: the cut holds that step, not the run
    assert 0.6 * move.duration_s / 0.004 < samples < 1.2 * move.duration_s / 0.004
    assert samples < len(rec.motor_status) / 2
    t = part.motor_status.log_time_ns
    assert move.start_ns <= int(t[0]) and int(t[-1]) <= move.end_ns
    with pytest.raises(RecordingError, match=r"no step 'nope'.*wrist 16 by"):
        rec.step("nope")

    png = tmp_path / "move.png"
    assert main(["plot", str(out), "--step", MOVE, "-o", str(png), "--joints", "16"]) == 0
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["plot", str(out), "--step", "nope", "-o", str(png)]) == 1


def test_cli_procedure_run_record(marm_server: Any, tmp_path: Path) -> None:
    out = tmp_path / "cli.mcap"
    host, port = marm_server.address
    cmd = [sys.executable, "-c", "import sys; from marmctl.cli import main; sys.exit(main())",
           "--host", host, "--port", str(port), "procedure", "run", str(SMOKE),
           "--record", str(out), "--json"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60,
                          env={**os.environ, "NO_COLOR": "1"})
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    assert doc["robot"]["simulator"] is True
    assert "recording written to" in done.stderr
    names = [s["name"] for s in load_recording(out).steps()]
    assert MOVE in names and names[0] == "connect"
    bad = subprocess.run([*cmd[:-3], "--record", str(tmp_path / "x.txt")],
                         capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2 and "the suffix must be .mcap or .csv" in bad.stderr
