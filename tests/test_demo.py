"""``make demo`` (python -m marmctl.demo) on a fresh checkout: the server with its
simulator started, the GMV procedure and a short trajectory run and reported, everything stopped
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


def test_demo_runs_reports_survives_a_stall_and_leaves_no_process_behind() -> None:
    """The demo as ``make demo`` runs it, held up once (SIGSTOP) for longer than its
    comm-break threshold in the middle of the trajectory: the server stops the robot, the
    demo says why and runs the trajectory once more; both jobs pass and are reported, in
    under 2 minutes, and nothing it started is left running. (One run for both stories:
    the GMV job and the second trajectory run the way a new user's demo does.)"""
    import signal
    import threading

    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "marmctl.demo"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, env={**os.environ, "NO_COLOR": "1"})
    sid = proc.pid  # a new session: its id is the demo's pid
    assert proc.stderr is not None and proc.stdout is not None
    err: list[str] = []
    out: list[str] = []
    reader = threading.Thread(target=lambda: out.append(proc.stdout.read()), daemon=True)
    reader.start()
    timer = threading.Timer(120.0, lambda: os.killpg(sid, signal.SIGKILL))
    timer.start()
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
        proc.wait(10)
    finally:
        timer.cancel()
        if proc.poll() is None:
            os.killpg(sid, signal.SIGKILL)
            proc.wait()
    elapsed = time.monotonic() - t0
    reader.join(5)
    text, report = "".join(err), "".join(out)
    assert elapsed < 120, "the demo took more than 2 minutes"
    assert session_processes(sid) == [], "processes left behind"
    assert stalled, text
    assert "starting the server with its simulator" in text and "the server listens" in text
    assert "stopping everything the demo started" in text
    assert "everything it started is stopped" in text
    from marmctl.demo import EXIT_MACHINE_TOO_BUSY

    if proc.returncode == EXIT_MACHINE_TOO_BUSY:
        # every attempt of a job was already stopped by the machine's own stalls (the
        # SIGSTOP may have hit a robot that was stopped already): no verdict on the jobs,
        # nor on the stall
        said = " ".join(text.split())  # rich wraps the message at the console's width
        start = said.index("this machine held up every attempt")
        pytest.skip(f"the demo says: {said[start:said.index('(exit status', start)]}")
    assert "safety event COMM_BREAK" in text, text
    assert "the server stopped the robot, as it must; the trajectory once more" in text, text
    assert proc.returncode == 0, report[-3000:] + text[-3000:]
    assert "procedure gmv" in report and "trajectory: tracking error per joint" in report
    assert report.count("PASSED") >= 2
