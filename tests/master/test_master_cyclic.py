"""The cyclic path against the lockstep emulator: CiA 402 walk into a control mode and back,
TPDO values equal SDO reads, PDO mapping written to a node, realtime loop on virtual."""

from __future__ import annotations

import time

import pytest
from master_helpers import Rig

from marmctl.errors import MasterError, PdoError, SdoValidationError
from marmctl.master import Cia402Walk, DriveState

POSITION = 0x3B
RELEASE, ENGAGE = 1, 2


def _walk(cyclic, drives, target: DriveState, max_cycles: int = 40):
    """Step lockstep cycles, each drive's controlword one transition towards target."""
    walk = Cia402Walk(cyclic.outputs, cyclic.tpdo_codecs, drives, target)
    image = cyclic.step()
    seen: dict[int, list[DriveState | None]] = {n: [] for n in drives}
    for _ in range(max_cycles):
        for n, s in walk.states(image).items():
            if not seen[n] or seen[n][-1] is not s:
                seen[n].append(s)
        if not walk.step(image):
            return image, seen
        image = cyclic.step()
    raise AssertionError(f"drives did not reach {target}: {seen}")


def test_cia402_walk_into_position_mode_and_back(rig: Rig) -> None:
    master = rig.master
    drives = master.config.drive_ids
    assert len(drives) == 18
    cyclic = master.setup_cyclic(period_s=0.002)
    master.start_operational()
    image = cyclic.step()
    assert image.missing == ()
    assert sorted(image.node_ids) == sorted(n.node_id for n in master.config.nodes)
    for n in drives:
        position = image.get(n, "measurements.link_position_rad")
        cyclic.outputs.set_many(n, {"control_mode": POSITION, "brake_command": RELEASE,
                                    "references.position_ref_rad": position})
    image, seen = _walk(cyclic, drives, DriveState.OPERATION_ENABLED)
    assert seen[11] == [DriveState.SWITCH_ON_DISABLED, DriveState.READY_TO_SWITCH_ON,
                        DriveState.SWITCHED_ON, DriveState.OPERATION_ENABLED]
    image = cyclic.run_lockstep(
        60, until=lambda im: all(im.get(n, "brake_status") == 1 for n in drives))
    for n in drives:
        assert image.get(n, "control_mode_actual") == POSITION
        assert image.get(n, "brake_status") == 1  # released
        assert image.get(n, "fault_bits") == 0
    # and back: engage the brakes, walk down to switch on disabled
    cyclic.outputs.set_all("brake_command", ENGAGE)
    image, seen = _walk(cyclic, drives, DriveState.SWITCH_ON_DISABLED)
    assert seen[36][-3:] == [DriveState.SWITCHED_ON, DriveState.READY_TO_SWITCH_ON,
                             DriveState.SWITCH_ON_DISABLED]
    image = cyclic.run_lockstep(5)
    for n in drives:
        assert image.get(n, "control_mode_actual") == 0  # idle unless operation enabled
    assert cyclic.stats.incomplete_cycles == 0
    assert cyclic.stats.hook_errors == 0 and cyclic.stats.encode_errors == 0


def test_tpdo_values_match_sdo_reads(rig: Rig) -> None:
    master = rig.master
    cyclic = master.setup_cyclic()
    master.start_operational()
    cyclic.run_lockstep(20)  # the arm sags under gravity: values move every cycle
    # Lockstep: objects change only at a SYNC; the next TPDOs carry what SDO reads now.
    expected = {}
    for node_id in cyclic.node_ids:
        codec = cyclic.tpdo_codecs[node_id]
        expected[node_id] = [master.sdo_read(node_id, (e.index, e.sub)) for e in codec.entries]
    image = cyclic.step()
    for node_id in cyclic.node_ids:
        assert list(image.row(node_id)) == expected[node_id], node_id
    assert image.get(40, "acceleration.z_m_s2") == pytest.approx(9.81, abs=0.01)


def test_hooks_outputs_and_validation(rig: Rig) -> None:
    master = rig.master
    cyclic = master.setup_cyclic()
    master.start_operational()
    seen: list[int] = []

    def hook(image, outputs) -> None:
        seen.append(image.cycle)
        outputs.row(11)[outputs.field(11, "led")] = image.cycle % 2

    cyclic.add_hook(hook)
    cyclic.run_lockstep(3)
    assert seen == [1, 2, 3]
    cyclic.step()
    assert master.sdo_read(11, "led") == 1  # cycle 3's RPDO applied at SYNC 4
    cyclic.remove_hook(hook)
    with pytest.raises(SdoValidationError, match=r"within 0\.\.2"):
        cyclic.outputs.set(11, "brake_command", 3)
    with pytest.raises(PdoError, match="not mapped"):
        cyclic.outputs.set(11, "Statusword", 0)
    with pytest.raises(PdoError, match="no RPDO"):
        cyclic.outputs.set(17, "control_mode", 0)
    assert cyclic.outputs.get(11, "gains.gain_1") == 200.0  # primed from the drive


def test_missing_tpdo_is_counted(rig: Rig) -> None:
    master = rig.master
    cyclic = master.setup_cyclic()
    master.start_operational()
    cyclic.run_lockstep(2)
    rig.emulator.faults.drop_node(41)
    image = cyclic.step(timeout_s=0.05)
    assert image.missing == (41,)
    assert cyclic.stats.missing_tpdos == 1 and cyclic.stats.incomplete_cycles == 1
    assert list(cyclic.stats.missed_at) == [(image.sync_time, 1, False)]  # for diagnosis
    assert image.get(41, "power.battery_voltage_V") == pytest.approx(48.0, abs=1.0)  # kept


def test_pdo_mapping_written_to_the_node(rig: Rig) -> None:
    master = rig.master
    mappings = {15: {"tpdo": ["Statusword", "Position actual value", "fault_bits"],
                     "rpdo": ["Controlword", "led"]}}
    cyclic = master.setup_cyclic(mappings=mappings, configure_nodes=True)
    assert cyclic.tpdo_codecs[15].size == 8 and cyclic.rpdo_codecs[15].size == 3
    assert master.sdo_read(15, "0x1A00:0") == 3
    assert master.sdo_read(15, "0x1A00:2") == 0x60640020
    master.start_operational()
    cyclic.outputs.set(15, "led", 1)
    cyclic.run_lockstep(3)
    image = cyclic.step()
    assert image.missing == ()
    assert image.as_dict(15) == {
        "Statusword": master.sdo_read(15, "Statusword"),
        "Position actual value": master.sdo_read(15, "Position actual value"),
        "fault_bits": 0,
    }
    assert master.sdo_read(15, "led") == 1


def test_realtime_loop_on_virtual_bus(rig: Rig) -> None:
    master = rig.master
    cyclic = master.setup_cyclic(period_s=0.004)
    master.start_operational()
    cyclic.start()
    try:
        with pytest.raises(MasterError, match="running"):
            cyclic.step()
        first = cyclic.wait_image(0, 1.0)
        # a loaded machine slows the loop down (skipped slots), it does not stop it
        deadline = time.monotonic() + 10.0
        while cyclic.stats.cycles < first.cycle + 70 and time.monotonic() < deadline:
            time.sleep(0.05)
        last = cyclic.wait_image(first.cycle, 1.0)
        assert last.cycle > first.cycle + 30
    finally:
        cyclic.stop()
    assert not cyclic.running
    assert cyclic.stats.cycles >= 60
    jitter = cyclic.sync_jitter_us()
    assert jitter["n"] > 50


def test_skipped_slots_are_recorded_with_when(rig: Rig) -> None:
    """A hook that holds the loop up for 5 periods once: the slots it cost are counted
    and recorded with the time the loop noticed (what bench_master attributes)."""
    master = rig.master
    cyclic = master.setup_cyclic(period_s=0.004)
    master.start_operational()
    held: list[float] = []

    def hold_once(image, outputs) -> None:
        if image.cycle == 20 and not held:
            held.append(time.perf_counter())
            time.sleep(0.020)

    cyclic.add_hook(hold_once)
    cyclic.start()
    try:
        deadline = time.monotonic() + 10.0
        while cyclic.stats.cycles < 40 and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        cyclic.stop()
    events = [m for m in cyclic.stats.missed_at if m.skipped and m.t >= held[0]]
    assert events, list(cyclic.stats.missed_at)
    t, slots, _ = events[0]
    assert 0.020 <= t - held[0] < 1.0 and slots >= 3  # 20 ms at 4 ms: 4 slots or so
    assert cyclic.stats.missed_cycles >= slots


def test_tpdos_queued_in_time_count_even_when_the_master_looks_late(config) -> None:
    """On marmlocal the lockstep emulator answers a SYNC before the send returns: with a TPDO
    timeout of 0 the master looks only after its deadline, and must still take the TPDOs
    already queued instead of counting every node as missing. (The same holds for a
    master thread preempted past the TPDO deadline.) Also: the marmlocal lockstep rig
    itself - discovery, NMT, cyclic exchange - works like the virtual one."""
    import uuid

    import can
    from master_helpers import CONFIG_PATH

    from marmctl.master import Master
    from slave_emulators.emulated_robot import EmulatedRobot

    channel = f"master-local-{uuid.uuid4().hex[:8]}"
    emulator_bus = can.Bus(interface="marmlocal", channel=channel, fd=True)
    master_bus = can.Bus(interface="marmlocal", channel=channel, fd=True)
    try:
        with EmulatedRobot(CONFIG_PATH, emulator_bus, mode="lockstep"), \
                Master(config, master_bus, sdo_timeout_s=0.3) as master:
            assert len(master.discover(scan_unconfigured=False).found) == 23
            cyclic = master.setup_cyclic()
            master.start_operational()
            cyclic.run_lockstep(3)
            cyclic.reset_stats()
            image = cyclic.run_lockstep(20, timeout_s=0.0)
            assert image.missing == ()
            assert cyclic.stats.cycles == 20 and cyclic.stats.incomplete_cycles == 0
    finally:
        master_bus.shutdown()
        emulator_bus.shutdown()
