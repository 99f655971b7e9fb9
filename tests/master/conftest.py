"""Fixtures of the master tests (helpers in master_helpers.py)."""

from __future__ import annotations

import uuid
from collections.abc import Iterator

import pytest
from master_helpers import CONFIG_PATH, Rig, Sniffer, running_rig
from master_helpers import realtime_emulator as start_realtime_emulator

from marmctl.config import RobotConfig, load_robot_config
from marmctl.sim_process import SimProcess


@pytest.fixture(scope="session")
def config() -> RobotConfig:
    return load_robot_config(CONFIG_PATH)


@pytest.fixture
def channel() -> str:
    return f"master-test-{uuid.uuid4().hex[:10]}"


@pytest.fixture
def rig(config: RobotConfig, channel: str) -> Iterator[Rig]:
    """The lockstep emulator and a master on a fresh virtual channel."""
    with running_rig(CONFIG_PATH, channel) as rig:
        yield rig


@pytest.fixture
def sniffer(channel: str) -> Iterator[Sniffer]:
    s = Sniffer(channel)
    try:
        yield s
    finally:
        s.close()


@pytest.fixture
def realtime_emulator() -> Iterator[SimProcess]:
    emulator = start_realtime_emulator()
    try:
        yield emulator
    finally:
        emulator.stop()
