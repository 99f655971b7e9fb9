"""Helpers for the calibration tests: an in-process emulated MARM whose stored
parameters live in a state directory, so that "restart the emulator" is real.

``MarmServer(sim=True)`` builds its emulator without a state directory (parameters stored
by 0x1010 live in memory and die with the server), so this kit does what ``sim=True``
does — one ``slave_emulators.emulated_robot.EmulatedRobot`` in lockstep mode on a private
virtual channel — with ``state_dir`` set, and hands the server the other end of that channel.
"""

from __future__ import annotations

import contextlib
import re
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can

from marmctl.client import MarmClient
from marmctl.config import RobotConfig, load_robot_config
from marmctl.control.realtime import realtime_scope
from marmctl.server.core import MarmServer
from slave_emulators.emulated_robot import EmulatedRobot

ROOT = Path(__file__).resolve().parents[2]
CONFIG_PATH = ROOT / "configs" / "marm.yaml"


def robot_config() -> RobotConfig:
    return load_robot_config(CONFIG_PATH)


@contextlib.contextmanager
def emulated_robot(state_dir: Path, config: RobotConfig | None = None,
                   idle_timeout_s: float = 120.0) -> Iterator[tuple[MarmServer, EmulatedRobot]]:
    """A started server on an emulated MARM that keeps its stored parameters in
    ``state_dir``; everything is stopped at the end (a restart = a new block)."""
    cfg = config or robot_config()
    channel = f"marmctl-cal-{uuid.uuid4().hex[:12]}"
    emulator_bus = can.Bus(interface="virtual", channel=channel, fd=cfg.bus.fd)
    server_bus = can.Bus(interface="virtual", channel=channel, fd=cfg.bus.fd)
    emulator = EmulatedRobot(cfg.source_path, emulator_bus, mode="lockstep", state_dir=state_dir)
    server: MarmServer | None = None
    try:
        # as MarmServer(sim=True) starts its own: the emulator's threads inherit
        # SCHED_FIFO 30 (when permitted). Under the ordinary policy another process's
        # load preempted them holding this process's interpreter lock, and the server's
        # SDO requests timed out after 0.5 s (beside a 500 Hz test on the other worker).
        with realtime_scope(30):
            emulator.start()
        server = MarmServer(cfg, server_bus, port=0, switch_interval_s=0.0005,
                            comm_break_threshold_s=0.05, idle_timeout_s=idle_timeout_s)
        server.start()
        yield server, emulator
    finally:
        if server is not None:
            server.close()
        emulator.stop()
        for bus in (server_bus, emulator_bus):
            with contextlib.suppress(Exception):
                bus.shutdown()


@contextlib.contextmanager
def connected(server: MarmServer, **kwargs: Any) -> Iterator[MarmClient]:
    """A connected MarmClient (generous timeout: the test machine may be loaded)."""
    kwargs.setdefault("timeout_s", 3.0)
    with MarmClient(*server.address, client_name="pytest-calibration", **kwargs) as client:
        client.connect()
        yield client


def set_parameter_value(path: Path, section: str, text: str) -> None:
    """Edit one ParameterValue of a DCF in place (as a person with an editor would)."""
    content = path.read_text()
    pattern = re.compile(rf"(^\[{re.escape(section)}\]\n(?:(?!\[).*\n)*?)ParameterValue=.*$",
                         re.MULTILINE)
    new, count = pattern.subn(lambda m: f"{m.group(1)}ParameterValue={text}", content)
    assert count == 1, f"no ParameterValue in [{section}]"
    path.write_text(new)


def read(client: MarmClient, node: int, obj: Any, attempts: int = 4) -> Any:
    """``client.read_sdo`` retried on an SDO timeout (a loaded test machine can make the
    emulator miss the master's SDO timeout; the value is what the test is about)."""
    from marmctl.errors import SdoAbortError

    for attempt in range(attempts):
        try:
            return client.read_sdo(node, obj)
        except SdoAbortError as exc:
            if exc.code != 0x05040000 or attempt == attempts - 1:
                raise
            time.sleep(0.2 * (attempt + 1))
    raise AssertionError("unreachable")
