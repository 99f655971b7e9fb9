"""The emulator's cyclic fast paths change nothing a master can observe.

* RPDO fields whose bytes did not change are skipped (``Slave.skip_unchanged_rpdo_fields``)
  and the drives' cyclic work runs on arrays (``EmulatedRobot.vectorised_drives``,
  :mod:`slave_emulators.drive_bank`): a long random scenario (RPDOs, SDO writes, NMT,
  injected faults) gives bit-identical frames and objects with and without either.
* In realtime mode a master at the physics rate drives the physics steps from the SYNC.
"""

from __future__ import annotations

import math
import random
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path

import can
import pytest
import yaml
from emulatorkit import CONFIG, TPDO_DRIVE, RawMaster, abort_code, drive_rpdo, running_emulator

from slave_emulators.emulated_robot import build_physics
from slave_emulators.od_store import SdoAbort
from slave_emulators.slave import _raw_format
from slave_emulators.topology import load_topology

pytestmark = pytest.mark.timeout(120)

POSITION, VELOCITY, IMPEDANCE, TORQUE, CURRENT = 0x3B, 0x71, 0xD4, 0xCC, 0xDD
DRIVES = (11, 12, 16, 21, 34)
POWER_TPDO = 0x1A9  # the last TPDO of every SYNC (nodes answer in id order)


@dataclass
class _DriveOutputs:
    controlword: int = 0x06
    mode: int = POSITION
    brake: int = 1
    refs: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    gains: list[float] = field(default_factory=lambda: [200.0, 0.0, 10.0, 0.0, 0.0])
    led: int = 0

    def frame(self) -> bytes:
        return drive_rpdo(
            self.controlword,
            self.mode,
            self.brake,
            (self.refs[0], self.refs[1], self.refs[2]),
            (self.gains[0], self.gains[1], self.gains[2], self.gains[3], self.gains[4]),
            self.led,
        )


Action = tuple[str, tuple[object, ...]]


def _scenario(seed: int, cycles: int) -> list[tuple[dict[int, bytes], list[Action]]]:
    """Per cycle: the RPDOs sent before its SYNC, and what happens after it."""
    rng = random.Random(seed)
    heat = random.Random(seed + 1)
    outputs = {node: _DriveOutputs() for node in DRIVES}
    plan: list[tuple[dict[int, bytes], list[Action]]] = []
    special = (math.nan, math.inf, -math.inf, 1e30, -0.0, 0.0)
    for cycle in range(cycles):
        rpdos: dict[int, bytes] = {}
        for node, out in outputs.items():
            if cycle < 3:
                out.controlword = (0x06, 0x07, 0x0F)[cycle]
            elif rng.random() < 0.04:
                out.controlword = rng.choice((0x00, 0x02, 0x06, 0x07, 0x0F, 0x80, 0x86, 0x8F))
            if rng.random() < 0.03:
                out.mode = rng.choice((POSITION, VELOCITY, IMPEDANCE, TORQUE, CURRENT, 0, 0x55))
            if rng.random() < 0.04:
                out.brake = rng.choice((0, 1, 2))
            if rng.random() < 0.3:
                kind = rng.randrange(3)
                spread = 200.0 if kind == 2 else 2.5  # Nm: beyond the wrists' limits
                value = rng.choice(special) if rng.random() < 0.1 else rng.uniform(-spread, spread)
                out.refs[kind] = value
            if rng.random() < 0.02:
                out.gains[rng.randrange(5)] = rng.choice((math.nan, 0.0, 50.0, 200.0, 3000.0))
            if rng.random() < 0.02:
                out.led ^= 1
            if rng.random() > 0.05:  # now and then a cycle without this RPDO
                rpdos[0x200 + node] = out.frame()
        actions: list[Action] = []
        if cycle > 3 and rng.random() < 0.12:
            node = rng.choice(DRIVES)
            choice = rng.randrange(12)
            if choice == 0:
                word = rng.choice((0x00, 0x06, 0x0F, 0x80))
                actions.append(("sdo", (node, 0x6040, 0, "H", word)))
            elif choice == 1:
                actions.append(("sdo", (node, 0x2003, 1, "f", rng.uniform(-1.0, 1.0))))
            elif choice == 2:
                actions.append(("sdo", (node, 0x2002, 1, "f", rng.choice((100.0, 200.0)))))
            elif choice == 3:
                actions.append(("sdo", (node, 0x6060, 0, "b", rng.choice((-1, 8, 9, 10)))))
            elif choice == 4:
                actions.append(("sdo", (node, 0x2010, 2, "f", rng.choice((0.3, 1.0, 2.0)))))
            elif choice == 5:
                actions.append(("sdo", (node, 0x2011, 1, "f", rng.choice((0.0, 0.01)))))
            elif choice == 6:
                actions.append(("sdo", (node, 0x60FE, 1, "I", rng.choice((0, 1)))))
            elif choice == 7:
                actions.append(("sdo", (node, 0x2006, 0, "B", rng.choice((1, 2)))))
            elif choice == 8:
                actions.append(("fault", ("encoder_fault", node, rng.random() < 0.5)))
            elif choice == 9:
                actions.append(("fault", ("brake_fails", node, rng.random() < 0.5)))
            elif choice == 10:
                actions.append(("nmt", (rng.choice((0x02, 0x80, 0x01)), node)))
            else:
                actions.append(("nmt", (0x01, node)))
        if cycle > 3 and heat.random() < 0.02:  # its own stream: the rest stays as it was
            delta = heat.choice((0.0, 60.0, 200.0))  # clear, warning, error
            actions.append(("fault", ("over_temperature", heat.choice(DRIVES), delta)))
        plan.append((rpdos, actions))
    return plan


def _sdo_write(raw: RawMaster, node: int, index: int, sub: int, fmt: str, value: object) -> bytes:
    size = struct.calcsize("<" + fmt)
    request = struct.pack("<BHB", 0x23 | ((4 - size) << 2), index, sub)
    request += struct.pack("<" + fmt, value)
    response = raw.sdo(node, request, timeout=2.0)
    assert response is not None
    return response


def _barrier(raw: RawMaster) -> None:
    """Everything sent before has been handled (SDO answers come in order)."""
    assert raw.sdo(41, struct.pack("<BHB", 0x40, 0x1000, 0), timeout=2.0) is not None


def _run(
    plan: list[tuple[dict[int, bytes], list[Action]]], skip: bool, vectorised: bool
) -> tuple[list, dict]:
    with running_emulator() as (emulator, raw, _):
        emulator.vectorised_drives = vectorised
        for node in emulator.nodes.values():
            node.skip_unchanged_rpdo_fields = skip
        raw.wait_count(0x700 + 41, 1)
        raw.nmt(0x01, 0)
        _barrier(raw)
        responses: list[bytes] = []
        for count, (rpdos, actions) in enumerate(plan, start=1):
            for cob, data in rpdos.items():
                raw.send(cob, data, fd=True)
            raw.sync()
            raw.wait_count(POWER_TPDO, count, timeout=10.0)
            for kind, args in actions:
                if kind == "sdo":
                    responses.append(_sdo_write(raw, *args))  # type: ignore[arg-type]
                elif kind == "fault":
                    _barrier(raw)
                    name, node, active = args
                    getattr(emulator.faults, str(name))(node, active)
                else:
                    command, node = args
                    raw.nmt(int(command), int(node))  # type: ignore[call-overload]
        _barrier(raw)

        def wanted(m: can.Message) -> bool:  # TPDOs, EMCYs, SDO answers (not heartbeats)
            return 0x080 < m.arbitration_id < 0x200 or 0x580 < m.arbitration_id < 0x600

        frames = [(m.arbitration_id, bytes(m.data)) for m in raw.frames(wanted)]
        objects = {
            node_id: {
                info.key: node.store.encode(info, node.store.get(info.key))
                for info in node.store
            }
            for node_id, node in emulator.nodes.items()
        }
        applied = sum(node.rpdos_applied for node in emulator.nodes.values())
        unchanged = sum(node.rpdos_unchanged for node in emulator.nodes.values())
        bank = emulator._drive_bank
        phases = (bank.fast_phases, bank.per_node_phases)
    state = {"objects": objects, "applied": applied, "unchanged": unchanged, "phases": phases}
    return frames + [(0, r) for r in responses], state


def test_skipping_unchanged_rpdo_fields_changes_nothing() -> None:
    plan = _scenario(seed=20240601, cycles=400)
    fast, fast_state = _run(plan, skip=True, vectorised=False)
    reference, reference_state = _run(plan, skip=False, vectorised=False)
    assert len(fast) == len(reference) > 400 * 20
    assert fast == reference
    assert fast_state["unchanged"] > 300 and reference_state["unchanged"] == 0
    assert fast_state["applied"] == reference_state["applied"]
    assert fast_state["objects"] == reference_state["objects"]


@pytest.mark.parametrize("seed", [20240601, 7])
def test_drives_on_arrays_change_nothing(seed: int) -> None:
    """The vectorised drives against the node-by-node reference (no skipping either)."""
    plan = _scenario(seed=seed, cycles=400)
    fast, fast_state = _run(plan, skip=True, vectorised=True)
    reference, reference_state = _run(plan, skip=False, vectorised=False)
    assert len(fast) == len(reference) > 400 * 20
    assert fast == reference
    assert fast_state["applied"] == reference_state["applied"]
    assert fast_state["objects"] == reference_state["objects"]
    on_arrays, per_node = fast_state["phases"]
    # most phases ran on the arrays, the scenario's events node by node
    assert on_arrays > 3 * per_node > 0, fast_state["phases"]
    assert reference_state["phases"] == (0, 0)


def test_drives_on_arrays_for_a_subset_of_the_nodes(tmp_path: Path) -> None:
    """An emulator of arm 2's drives and the power board only (a partial set-up): on arrays
    it answers with the same TPDOs as node by node."""
    data = yaml.safe_load(CONFIG.read_text())
    arm2 = (21, 22, 23, 24, 25, 26)
    data["robot"]["urdf"] = str(CONFIG.parent / data["robot"]["urdf"])
    data["nodes"] = [dict(n, eds=str(CONFIG.parent / n["eds"]))
                     for n in data["nodes"] if n["id"] in (*arm2, 41)]
    config = tmp_path / "arm2.yaml"
    config.write_text(yaml.safe_dump(data))
    words = (0x06, 0x07, 0x0F)

    def rpdos(cycle: int) -> dict[int, bytes]:
        return {0x200 + n: drive_rpdo(words[min(cycle, 2)], POSITION, 1,
                                      (0.002 * cycle * (n % 10), 0.0, 0.0)) for n in arm2}

    def run(vectorised: bool) -> list[tuple[int, bytes]]:
        physics = build_physics(load_topology(CONFIG))  # the whole robot moves
        with running_emulator(config=config, physics=physics) as (emulator, raw, _):
            assert sorted(emulator.nodes) == [*arm2, 41]
            emulator.vectorised_drives = vectorised
            raw.wait_count(0x700 + 41, 1)
            raw.nmt(0x01, 0)
            raw.run_cycles(80, rpdos=rpdos, watch=POWER_TPDO)
            if vectorised:
                assert emulator._drive_bank.fast_phases > 2 * 80 * len(arm2)
            return [(m.arbitration_id, bytes(m.data))
                    for m in raw.frames(lambda m: 0x180 < m.arbitration_id < 0x200)]

    fast, reference = run(True), run(False)
    assert len(fast) == len(reference) == 80 * 7
    assert fast == reference


def test_objects_kept_on_arrays_are_what_an_sdo_upload_and_store_get_read() -> None:
    """Between cycles the drives' measured objects and references live in the bank's
    arrays (the TPDO comes from there); an SDO upload and ``store.get`` see them."""
    with running_emulator() as (emulator, raw, _):
        raw.wait_count(0x70C, 1)
        raw.nmt(0x01, 12)
        words = (0x06, 0x07, 0x0F)

        def rpdos(cycle: int) -> dict[int, bytes]:
            ref = 0.001 * cycle
            return {0x20C: drive_rpdo(words[min(cycle, 2)], POSITION, 1, (ref, 0.0, 0.0))}

        raw.run_cycles(40, rpdos=rpdos, watch=0x18C)
        bank = emulator._drive_bank
        assert bank.fast_phases > 3 * 40 and bank._unwritten_measurements[1]
        position = raw.sdo(12, struct.pack("<BHB", 0x40, 0x2004, 1))  # link position
        statusword = raw.sdo(12, struct.pack("<BHB", 0x40, 0x6041, 0))
        node = emulator.nodes[12]
        reference, feedback = node.store.get((0x2003, 1)), node.store.get((0x2009, 1))
        # the next SYNC's TPDO samples the objects as the last cycle left them
        tpdo = TPDO_DRIVE.unpack(raw.run_cycles(1, watch=0x18C)[0])
        assert position is not None and abort_code(position) is None
        assert struct.unpack_from("<f", position, 4)[0] == tpdo[3]
        assert statusword is not None and struct.unpack_from("<H", statusword, 4)[0] == tpdo[0]
        assert tpdo[0] & 0x6F == 0x27  # operation enabled
        assert reference == pytest.approx(0.039, abs=1e-6)
        assert struct.unpack("<f", struct.pack("<f", feedback))[0] == tpdo[13]


def test_sdo_write_between_identical_rpdos_is_overwritten_by_the_next_one() -> None:
    """An RPDO repeating the same bytes still writes them after an SDO write."""
    with running_emulator() as (_, raw, _):
        raw.wait_count(0x70B, 1)
        raw.nmt(0x01, 11)
        frame = drive_rpdo(0x00, POSITION, 0, (0.1, 0.0, 0.0), (321.0, 0.0, 10.0, 0.0, 0.0))
        raw.run_cycles(3, rpdos=lambda c: {0x20B: frame})
        response = _sdo_write(raw, 11, 0x2002, 1, "f", 111.0)
        assert abort_code(response) is None
        request = struct.pack("<BHB", 0x40, 0x2002, 1)
        answer = raw.sdo(11, request)
        assert answer is not None and struct.unpack_from("<f", answer, 4)[0] == 111.0
        raw.run_cycles(1, rpdos=lambda c: {0x20B: frame})
        answer = raw.sdo(11, request)
        assert answer is not None and struct.unpack_from("<f", answer, 4)[0] == 321.0


def test_identical_controlword_after_a_quick_stop_enables_again() -> None:
    """The master keeps sending 0x0F; an SDO quick stop in between; the next identical
    RPDO enables the drive again (transition 16)."""
    with running_emulator() as (_, raw, _):
        raw.wait_count(0x70C, 1)
        raw.nmt(0x01, 12)
        words = (0x06, 0x07, 0x0F, 0x0F, 0x0F)
        frames = raw.run_cycles(
            5, rpdos=lambda c: {0x20C: drive_rpdo(words[c], POSITION, 1)}, watch=0x18C
        )
        assert struct.unpack_from("<H", frames[-1])[0] & 0x6F == 0x27
        assert abort_code(_sdo_write(raw, 12, 0x6040, 0, "H", 0x02)) is None
        answer = raw.sdo(12, struct.pack("<BHB", 0x40, 0x6041, 0))
        assert answer is not None and struct.unpack_from("<H", answer, 4)[0] & 0x6F == 0x07
        frames = raw.run_cycles(
            2, rpdos=lambda c: {0x20C: drive_rpdo(0x0F, POSITION, 1)}, watch=0x18C
        )
        assert struct.unpack_from("<H", frames[-1])[0] & 0x6F == 0x27


def test_raw_format_compares_fields_bit_for_bit() -> None:
    assert _raw_format("<HBBfff5fB11x") == "<HBBIII5IB11x"
    assert _raw_format("<bhiqBHIQ?fd2x") == "<BHIQBHIQBIQ2x"
    raw = struct.Struct(_raw_format("<ff"))
    assert raw.unpack(struct.pack("<ff", 0.0, -0.0)) != raw.unpack(struct.pack("<ff", 0.0, 0.0))
    nan = struct.pack("<f", math.nan)
    assert raw.unpack(nan + nan) == raw.unpack(nan + nan)


def test_rpdo_value_rejected_by_a_validator_is_flagged_every_time_it_changes() -> None:
    with running_emulator() as (emulator, raw, _):
        raw.wait_count(0x70B, 1)
        raw.nmt(0x01, 11)
        bad = drive_rpdo(0x00, 0x55, 0)  # no such control mode
        raw.run_cycles(2, rpdos=lambda c: {0x20B: bad})
        node = emulator.nodes[11]
        assert node.store.get((0x2000, 0)) == 0  # refused, kept
        assert node.store.get((0x2005, 0)) & (1 << 4)  # parameter out of range
        with pytest.raises(SdoAbort):
            node.store.check_range(node.store.info((0x2000, 0)), 0x55)


# ---------------------------------------------------------------------------- realtime


def test_realtime_master_at_the_physics_rate_drives_the_steps() -> None:
    with running_emulator("realtime") as (emulator, raw, _):
        raw.wait_count(0x70B, 1)
        raw.nmt(0x01, 0)
        time.sleep(0.05)
        steps0, driven0, t0 = (
            emulator.counters.physics_steps,
            emulator.counters.sync_steps,
            emulator.physics.time_s,
        )
        wall0 = time.monotonic()
        deadline = time.monotonic()
        for _ in range(250):
            deadline += emulator.period_s
            raw.sync()
            time.sleep(max(0.0, deadline - time.monotonic()))
        raw.wait_for(lambda f: sum(1 for m in f if m.arbitration_id == POWER_TPDO) >= 250, 5)
        steps = emulator.counters.physics_steps - steps0
        driven = emulator.counters.sync_steps - driven0
        simulated = emulator.physics.time_s - t0
        wall = time.monotonic() - wall0
    print(f"{steps} steps ({driven} by the SYNC) in {wall:.3f} s, {simulated:.3f} s simulated")
    # (loose bounds: in one process the master's SYNCs are irregular, it shares the GIL
    # with the emulator, and the machine may be loaded: a SYNC less than 0.75 period after
    # the last step does not step, a step more than 2 periods late loses time)
    assert steps > 0.3 * wall / 0.002
    assert driven > 0.5 * steps  # the SYNC did most steps (the thread only fills gaps)
    assert 0.5 * wall < simulated < 1.1 * wall  # physics time follows the clock


def test_realtime_physics_runs_on_without_a_master() -> None:
    with running_emulator("realtime") as (emulator, _, _):
        time.sleep(0.1)
        steps0, t0 = emulator.counters.physics_steps, emulator.physics.time_s
        time.sleep(0.3)
        assert emulator.counters.physics_steps - steps0 > 0.4 * 0.3 / emulator.period_s
        assert emulator.counters.sync_steps == 0
        assert 0.15 < emulator.physics.time_s - t0 < 0.4


def test_realtime_physics_keeps_its_rate_under_a_slow_master() -> None:
    """SYNC every 3 periods: the physics thread steps in between, ~once per period."""
    with running_emulator("realtime") as (emulator, raw, _):
        raw.wait_count(0x70B, 1)
        raw.nmt(0x01, 0)
        time.sleep(0.05)
        steps0, t0, wall0 = (emulator.counters.physics_steps, emulator.physics.time_s,
                             time.monotonic())
        deadline = time.monotonic()
        for _ in range(80):
            deadline += 3 * emulator.period_s
            raw.sync()
            time.sleep(max(0.0, deadline - time.monotonic()))
        steps = emulator.counters.physics_steps - steps0
        simulated = emulator.physics.time_s - t0
        wall = time.monotonic() - wall0
    print(f"{steps} steps in {wall:.3f} s, {simulated:.3f} s simulated")
    assert steps > 0.4 * wall / emulator.period_s
    assert 0.5 * wall < simulated < 1.1 * wall
