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


def test_a_stall_of_the_machine_stops_the_robot_and_the_demo_runs_that_job_again() -> None:
    """The demo held up (SIGSTOP) for longer than its comm-break threshold in the middle
    of the trajectory: the server stops the robot, the demo says why and runs the
    trajectory once more, and passes."""
    import signal
    import threading

    proc = subprocess.Popen([sys.executable, "-m", "marmctl.demo"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, env={**os.environ, "NO_COLOR": "1"})
    assert proc.stderr is not None and proc.stdout is not None
    err: list[str] = []
    out: list[str] = []
    reader = threading.Thread(target=lambda: out.append(proc.stdout.read()), daemon=True)
    reader.start()
    try:
        stalled = False
        for line in proc.stderr:
            err.append(line)
            if not stalled and "trajectory: homing" in line:
                time.sleep(0.5)  # well inside the stream
                proc.send_signal(signal.SIGSTOP)
                time.sleep(0.3)  # the demo's threshold is 50 ms
                proc.send_signal(signal.SIGCONT)
                stalled = True
        proc.wait(120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
            proc.wait()
    reader.join(5)
    text = "".join(err)
    assert stalled, text
    assert "safety event COMM_BREAK" in text, text
    assert "the server stopped the robot, as it must; the trajectory once more" in text, text
    assert proc.returncode == 0, text[-3000:]
    assert session_processes(proc.pid) == []
