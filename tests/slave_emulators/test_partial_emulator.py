"""An emulator that emulates some of the robot's nodes (partial hardware in the loop)."""

from __future__ import annotations

import pytest
from emulatorkit import CONFIG, DriveTpdo, drive_rpdo, running_emulator

from slave_emulators.__main__ import main as emulator_main
from slave_emulators.topology import TopologyError, load_topology, parse_node_ids

ARM2 = (21, 22, 23, 24, 25, 26)
START, TORQUE = 0x01, 0xCC


def test_only_the_selected_nodes_are_on_the_bus_and_the_physics_stays_whole() -> None:
    with running_emulator(nodes=ARM2) as (emulator, raw, _):
        assert sorted(emulator.nodes) == list(ARM2)
        raw.wait_count(0x700 + 26, 1)
        raw.nmt(START, 0)
        # joint 22 (a gravity-loaded shoulder) enabled in torque mode at 0 Nm, released
        words = (0x06, 0x07, 0x0F)
        raw.run_cycles(3, rpdos=lambda c: {0x216: drive_rpdo(words[c], TORQUE, 0)},
                       watch=0x196)
        shoulder1 = emulator.physics.true_position(12)  # arm 1: not emulated here
        frames = raw.run_cycles(200, rpdos=lambda c: {0x216: drive_rpdo(0x0F, TORQUE, 1)},
                                watch=0x196)
        tpdos = [DriveTpdo.decode(f) for f in frames]
        booted = {m.arbitration_id - 0x700 for m in raw.frames()
                  if 0x701 <= m.arbitration_id <= 0x77F}
        assert raw.sdo(12, bytes([0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0]), timeout=0.3) is None
    assert booted == set(ARM2)  # heartbeats of arm 2 only
    assert tpdos[-1].brake_status == 1
    assert abs(tpdos[-1].link_position_rad - tpdos[0].link_position_rad) > 0.05  # it falls
    # the absent drive's joint is simulated too, held where it was by its engaged brake
    assert emulator.physics.true_position(12) == pytest.approx(shoulder1, abs=1e-9)


def test_a_selection_names_nodes_of_the_topology() -> None:
    topology = load_topology(CONFIG)
    assert [n.node_id for n in topology.subset([41, 17]).nodes] == [17, 41]
    with pytest.raises(TopologyError, match=r"no node\(s\) 18, 99 in the topology; it has "
                       r"11-17, 21-27, 31-37, 40, 41"):
        topology.subset([17, 18, 99])
    with pytest.raises(TopologyError, match="no nodes selected"):
        topology.subset([])


def test_node_ids_parse_as_ids_and_ranges() -> None:
    assert parse_node_ids("21-27, 31-37,40,0x29") == (*range(21, 28), *range(31, 38), 40, 41)
    with pytest.raises(ValueError, match="'arm1' is not a node id or a range"):
        parse_node_ids("arm1")
    with pytest.raises(ValueError, match="runs backwards"):
        parse_node_ids("16-11")
    with pytest.raises(ValueError, match="no node ids"):
        parse_node_ids(" , ")


@pytest.mark.parametrize(("argv", "message"), [
    (["--bus", "socketcan"], "write IFACE:CHANNEL"),
    (["--bus", "marmsim:127.0.0.1:1", "--port", "5"], "with --bus there is none"),
    (["--nodes", "eleven"], "'eleven' is not a node id"),
])
def test_the_emulator_refuses_a_bad_command_line(argv: list[str], message: str,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    assert emulator_main(argv) == 2
    assert message in capsys.readouterr().err


def test_the_emulator_says_which_bus_it_could_not_join(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert emulator_main(["--bus", "marmsim:127.0.0.1:1", "--nodes", "11"]) == 1
    assert "cannot start the bus marmsim:127.0.0.1:1" in capsys.readouterr().err
