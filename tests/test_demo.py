"""``make demo`` (python -m marmctl.demo) on a fresh checkout: simulator and server
started, the GMV procedure and a short trajectory run and reported, everything stopped
-- in under 2 minutes, with no process left behind (checked with ps)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.timeout(150)

ROOT = Path(__file__).resolve().parents[1]


def session_processes(sid: int) -> list[str]:
    """``pid command`` of every live process of session ``sid`` (ps)."""
    ps = subprocess.run(["ps", "-eo", "pid=,sid=,stat=,args="], capture_output=True,
                        text=True, check=True)
    out = []
    for line in ps.stdout.splitlines():
        parts = line.split(None, 3)
        if len(parts) >= 3 and parts[1] == str(sid) and not parts[2].startswith("Z"):
            out.append(f"{parts[0]} {parts[3] if len(parts) > 3 else ''}")
    return out


def test_demo_runs_reports_and_leaves_no_process_behind() -> None:
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "marmctl.demo"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, env={**os.environ, "NO_COLOR": "1"})
    sid = proc.pid  # a new session: its id is the demo's pid
    try:
        out, err = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        os.killpg(sid, 9)
        proc.communicate()
        raise AssertionError("the demo took more than 2 minutes") from None
    elapsed = time.monotonic() - t0
    assert elapsed < 120
    leftovers = session_processes(sid)
    assert leftovers == [], f"processes left behind: {leftovers}"
    assert "starting the simulator" in err and "starting the server" in err
    assert "stopping everything the demo started" in err
    assert "everything it started is stopped" in err
    assert proc.returncode == 0, out[-3000:] + err[-3000:]
    assert "procedure gmv" in out and "trajectory: tracking error per joint" in out
    assert out.count("PASSED") >= 2
