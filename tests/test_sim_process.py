"""SimProcess: the realtime simulator in its own process (the one launcher the demo, the
benchmarks and the tests share)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from marmctl.sim_process import SimProcess, SimulatorError

CONFIG = Path(__file__).resolve().parent.parent / "configs" / "marm.yaml"


def test_the_simulator_runs_answers_faults_and_leaves_nothing_behind() -> None:
    with SimProcess(CONFIG) as sim:
        pid = sim.pid
        assert pid is not None and sim.bus_spec == f"marmsim:{sim.channel}"
        bus = sim.join(reconnect=False)
        try:
            deadline = time.monotonic() + 5.0
            heard: set[int] = set()
            while time.monotonic() < deadline and len(heard) < 23:
                msg = bus.recv(0.2)
                if msg is not None and 0x701 <= msg.arbitration_id <= 0x77F:
                    heard.add(msg.arbitration_id - 0x700)
            assert len(heard) == 23  # every node's heartbeat on the joined bus
        finally:
            bus.shutdown()
        assert sim.inject("drop_node 12") == "ok drop_node 12"
        with pytest.raises(SimulatorError, match="refused"):
            sim.inject("no_such_fault 1")
        assert sim.cpu_s() > 0.0
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # reaped


def test_a_program_that_cannot_start_is_reported_with_its_stderr() -> None:
    with pytest.raises(SimulatorError, match=r"exited during start-up: .*No module named"):
        SimProcess(module="no_such_module_here", startup_timeout_s=20.0).start()
