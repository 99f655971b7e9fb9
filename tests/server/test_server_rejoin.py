"""The simulator restarted under a running server (``marmctl sim`` restarted, the server on
``--bus marmsim:...``): every node comes back unconfigured (PRE-OPERATIONAL, EDS
defaults; its boot-up went out before the server's bus reconnected). The server
configures each one again, says so in its log and in the slave description, and
START_MOTORS works again."""

from __future__ import annotations

import dataclasses
import logging
import re
import time
from collections.abc import Iterator

import pytest
from click.testing import CliRunner
from serverkit import CONFIG_PATH, Driver

from marmctl.config import load_robot_config
from marmctl.errors import CommandRejected
from marmctl.protocol import messages as m
from marmctl.protocol.messages import ControlMode, Status
from marmctl.server.core import MarmServer, bus_config_from_spec
from marmctl.sim_process import SimProcess
from marmctl.testing import wait_until

pytestmark = pytest.mark.timeout(180)

GAINS = (200.0, 0.0, 10.0, 0.0, 0.0)
NODE = 16


@pytest.fixture
def sim_and_server() -> Iterator[tuple[SimProcess, MarmServer]]:
    sim = SimProcess(CONFIG_PATH).start()
    try:
        config = load_robot_config(CONFIG_PATH)
        config = dataclasses.replace(config, bus=bus_config_from_spec(sim.bus_spec,
                                                                      config.bus))
        with MarmServer(config, port=0) as srv:
            yield sim, srv
    finally:
        sim.stop()


def _start_and_stop(d: Driver) -> None:
    d.call(m.StartMotors((m.MotorStart(NODE, ControlMode.POSITION, GAINS),)))
    d.call(m.StopMotors())


def test_a_restarted_simulator_is_configured_again(
        sim_and_server: tuple[SimProcess, MarmServer],
        caplog: pytest.LogCaptureFixture) -> None:
    sim, srv = sim_and_server
    port = int(sim.channel.rsplit(":", 1)[1])
    sim.stop()
    time.sleep(0.5)
    again = SimProcess(CONFIG_PATH, port=port)
    caplog.set_level(logging.WARNING, logger="marmctl.server")
    again.start()
    d = Driver(srv.address, name="after-restart")
    try:
        d.connect(0.004)
        # every node back, re-joined: the description says so
        end = time.monotonic() + 30.0
        while True:
            try:
                desc = d.call(m.GetSlavesDescription()).data
            except CommandRejected as exc:  # the server's bus is still reconnecting
                assert "not connected to hub" in str(exc), exc
                assert time.monotonic() < end, exc
                time.sleep(0.2)
                continue
            notes = {s.node_id: s.rejoin for s in desc.slaves}
            if len(notes) == len(srv.present) and all(
                    n.startswith("re-joined after a reboot") for n in notes.values()):
                break
            assert time.monotonic() < end, f"not re-joined: {notes}"
            time.sleep(0.2)
        # START_MOTORS works again (without the re-join: "did not reach operation
        # enabled": the drives are PRE-OPERATIONAL and ignore the PDOs)
        _start_and_stop(d)
        # `slaves` beside the session shows it too (an observer)
        from marmctl.cli import main

        runner = CliRunner()
        with runner.isolation() as (out, _err, _):
            code = main(["--port", str(srv.address[1]), "--json", "slaves", "--no-sdo"])
        assert code == 0
        import json

        rows = {r["node_id"]: r for r in json.loads(out.getvalue())["slaves"]}
        assert rows[NODE]["rejoin"].startswith("re-joined after a reboot")
        d.call(m.Disconnect())
    finally:
        d.close()
        again.stop()
    logged = caplog.text
    assert f"node {NODE} rebooted (" in logged and "re-joining it (PDO mapping" in logged
    # re-joined once: re-joining one node never knocks the others back (no NMT broadcast).
    # (The safety event of the reboot says "node 16 rebooted (" too, when the boot-up comes
    # after the trip of the lost hub has been reported: count the re-join lines only.)
    assert len(re.findall(rf"node {NODE} rebooted \([^)]*\): it lost its configuration; "
                          "re-joining", logged)) == 1, logged
    assert "re-joined after a reboot: PDO mapping, 0x1006" in logged


def test_start_motors_names_the_node_still_re_joining(
        sim_and_server: tuple[SimProcess, MarmServer]) -> None:
    """While a node is being configured again, START_MOTORS says which and why (the
    re-join record as the worker leaves it before its pass)."""
    from marmctl.server.core import _Rejoin

    _sim, srv = sim_and_server
    d = Driver(srv.address, name="early")
    try:
        d.connect(0.004)
        d.call(m.GetSlavesDescription())
        assert srv.core is not None  # the realtime half in this process
        with srv.core._lock:
            srv.core._rejoin[NODE] = _Rejoin("boot-up message", time.monotonic())
        with pytest.raises(CommandRejected) as refused:
            _start_and_stop(d)
        assert refused.value.status == Status.IN_PROGRESS
        assert f"node {NODE} re-joining after a reboot (boot-up message" in str(
            refused.value)
        # a failed re-join: the refusal says why, and the START asks for another pass,
        # which configures the node (PRE-OPERATIONAL, mappings, 0x1006, NMT START) for real
        with srv.core._lock:
            srv.core._rejoin[NODE].stage = "re-join failed"
            srv.core._rejoin[NODE].problem = "NMT start: no heartbeat"
        with pytest.raises(CommandRejected) as refused:
            _start_and_stop(d)
        assert "re-join failed (boot-up message): NMT start: no heartbeat" in str(
            refused.value) and "(trying again now)" in str(refused.value)
        wait_until(lambda: srv.core._rejoin[NODE].stage == "re-joined", 10.0, "the new pass")
        _start_and_stop(d)
        d.call(m.Disconnect())
    finally:
        d.close()
