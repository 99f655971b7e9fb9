"""The pytest plugin (marmctl.testing, pytest11 entry point): its option, its fixtures,
and the example test users copy -- run here in a pytest of its own, once against the
plugin's simulated MARM and once against a "real" server given with --marm-target.
This is how ``make test`` runs ``examples/test_marm_example.py``."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import Any

import pytest

from marmctl import ClientState, MarmClient
from marmctl.errors import MarmError
from marmctl.testing import (
    MarmTarget,
    SimServerProcess,
    parse_target,
    references_recorded,
    retry_while_stalled,
    scheduling_stall,
    wait_until_described,
)

pytestmark = pytest.mark.timeout(90)

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "test_marm_example.py"


def run_pytest(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider",
                           "-W", "ignore::pytest.PytestUnraisableExceptionWarning", *args],
                          capture_output=True, text=True, timeout=80, cwd=ROOT,
                          env={**os.environ, "NO_COLOR": "1"})


def test_the_plugin_is_registered_through_the_entry_point() -> None:
    eps = metadata.entry_points(group="pytest11")
    assert any(ep.name == "marmctl" and ep.value == "marmctl.testing.plugin" for ep in eps)


def test_parse_target() -> None:
    assert parse_target("udp://10.0.0.5:54321") == MarmTarget("10.0.0.5", 54321)
    assert parse_target("localhost:1234").address == ("localhost", 1234)
    assert str(MarmTarget("h", 1)) == "udp://h:1"
    for bad in ("tcp://h:1", "udp://h", "udp://h:0", "udp://h:1/x", "udp://:5"):
        with pytest.raises(ValueError, match="--marm-target"):
            parse_target(bad)


def test_the_fixtures_give_a_connected_client(marm_server: Any, marm_client: MarmClient,
                                              marm_emulator: Any) -> None:
    assert marm_client.state == ClientState.SLAVES_DESCRIBED
    assert marm_client.slaves is not None and len(marm_client.slaves.slaves) == 23
    assert marm_client.motor_status() is not None
    assert marm_client.period_s == pytest.approx(0.004)
    assert (marm_client.host, marm_client.port) == marm_server.address
    marm_emulator.faults.brake_fails(12)  # forwarded to the server's process
    marm_emulator.faults.brake_fails(12, False)
    with pytest.raises(RuntimeError, match="no node 99"):
        marm_emulator.faults.brake_fails(99)
    assert marm_server.safety_events == []


def test_the_example_passes_on_the_simulated_marm() -> None:
    done = run_pytest(str(EXAMPLE))
    assert done.returncode == 0, done.stdout + done.stderr
    assert "1 passed" in done.stdout


def test_the_example_passes_against_a_target_server(tmp_path: Path) -> None:
    with SimServerProcess() as server:  # stands in for a real robot's server
        host, port = server.address
        done = run_pytest(str(EXAMPLE), f"--marm-target=udp://{host}:{port}")
        assert done.returncode == 0, done.stdout + done.stderr
        assert "1 passed" in done.stdout
        assert f"marmctl: tests against the real server udp://{host}:{port}" in done.stdout
        # fault injection needs the simulator: skipped against a target
        probe = tmp_path / "test_probe.py"
        probe.write_text("def test_needs_emulator(marm_emulator):\n    pass\n", encoding="utf-8")
        skipped = run_pytest(str(probe), f"--marm-target=udp://{host}:{port}",
                             "--rootdir", str(tmp_path))
        assert "1 skipped" in skipped.stdout, skipped.stdout + skipped.stderr


def test_scheduling_stall_reads_the_senders_own_figures() -> None:
    class Report:
        ok = False
        steps: tuple[Any, ...] = ()

        def __init__(self, details: dict[str, Any]) -> None:
            self.details = details

    assert scheduling_stall(Report({})) is None
    assert scheduling_stall(Report({"stream": {"max_gap_s": 0.01, "within_band": True}})) \
        is None
    assert "held up 90 ms" in (scheduling_stall(Report({"stream": {"max_gap_s": 0.09}}))
                               or "")
    assert "left 225-500 Hz" in (scheduling_stall(Report(
        {"stream": {"max_gap_s": 0.01, "within_band": False, "rolling_min_hz": 210,
                    "rolling_max_hz": 260}})) or "")


def send_refs(gaps_s: list[float]) -> None:
    """feed_motors of a client that is not connected (it refuses each one, after
    :func:`references_recorded` noted it), with these pauses between them."""
    client = MarmClient("127.0.0.1", 9, period_s=0.003)
    for gap in [0.0, *gaps_s]:
        time.sleep(gap)
        with pytest.raises(MarmError):
            client.feed_motors({16: 0.0})


def test_references_recorded_notes_every_feed_of_any_client_while_it_runs() -> None:
    original = MarmClient.feed_motors
    with references_recorded() as sent:
        send_refs([0.003, 0.06])
    send_refs([0.003])  # after the block: not noted
    assert MarmClient.feed_motors is original
    assert len(sent.times) == 3 and sent.period_s == 0.003
    stats = sent.stats()
    assert stats.sent == 3 and stats.max_gap_s >= 0.06
    assert "held up" in (scheduling_stall(stats) or "")


def test_retry_while_stalled_retries_only_a_failure_of_a_stalled_stream() -> None:
    calls: list[str] = []

    def stalls_then_passes() -> str:
        calls.append("try")
        send_refs([0.06] if len(calls) == 1 else [0.003])
        assert len(calls) > 1, "the server stopped the stream"
        return "done"

    with pytest.warns(RuntimeWarning, match=r"attempt 1 failed on a scheduling stall "
                                            r"\(the test process was held up"):
        assert retry_while_stalled(stalls_then_passes) == "done"
    assert len(calls) == 2

    def fails_in_band() -> None:  # a failure of the code under test: no second try
        calls.append("in band")
        send_refs([0.003, 0.003])
        raise AssertionError("the joint missed its target")

    calls.clear()
    with pytest.raises(AssertionError, match="missed its target"):
        retry_while_stalled(fails_in_band)
    assert calls == ["in band"]

    def always_stalls() -> None:
        calls.append("stall")
        send_refs([0.06])
        raise AssertionError("stopped")

    calls.clear()
    with pytest.warns(RuntimeWarning), pytest.raises(pytest.skip.Exception,
                                                     match="in every one of 2 attempts"):
        retry_while_stalled(always_stalls, attempts=2)
    assert calls == ["stall", "stall"]


def test_wait_until_described_counts_the_nodes(marm_server: Any) -> None:
    wait_until_described(marm_server.address, 23)  # the whole robot: returns
    with pytest.raises(TimeoutError, match=r"describes 23 of 24 nodes after 0\.2 s"):
        wait_until_described(marm_server.address, 24, timeout_s=0.2)
    with MarmClient(*marm_server.address, client_name="after the wait") as client:
        client.connect()  # it left the server idle: a new controller gets it
        assert client.state == ClientState.CONNECTED
