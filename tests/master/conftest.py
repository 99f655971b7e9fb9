"""Fixtures of the master tests (helpers in master_helpers.py)."""

from __future__ import annotations

import uuid
from collections.abc import Iterator

import can
import pytest
from master_helpers import CONFIG_PATH, Rig, Sniffer
from master_helpers import realtime_bench as start_realtime_bench

from marmctl.config import RobotConfig, load_robot_config
from marmctl.master import Master
from marmctl.sim_process import SimProcess


@pytest.fixture(scope="session")
def config() -> RobotConfig:
    return load_robot_config(CONFIG_PATH)


@pytest.fixture
def channel() -> str:
    return f"master-test-{uuid.uuid4().hex[:10]}"


@pytest.fixture
def rig(config: RobotConfig, channel: str) -> Iterator[Rig]:
    """The lockstep bench and a master on a fresh virtual channel."""
    from slave_emulators.bench import Bench

    bench_bus = can.Bus(interface="virtual", channel=channel, fd=True)
    master_bus = can.Bus(interface="virtual", channel=channel, fd=True)
    bench = Bench(CONFIG_PATH, bench_bus, mode="lockstep")
    bench.start()
    master = Master(config, master_bus, sdo_timeout_s=0.3)
    try:
        yield Rig(bench, master, channel)
    finally:
        master.close()
        bench.stop()
        master_bus.shutdown()
        bench_bus.shutdown()


@pytest.fixture
def sniffer(channel: str) -> Iterator[Sniffer]:
    s = Sniffer(channel)
    try:
        yield s
    finally:
        s.close()


@pytest.fixture
def realtime_bench() -> Iterator[SimProcess]:
    bench = start_realtime_bench()
    try:
        yield bench
    finally:
        bench.stop()
