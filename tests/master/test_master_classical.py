"""The master on a classical-CAN MARM (``bus.fd: false``): several PDOs per node, read
over SDO, joined into one row per node."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from master_helpers import CONFIG_PATH, ROOT, Rig, running_rig


@pytest.fixture
def classical_rig(tmp_path: Path) -> Iterator[Rig]:
    """The lockstep emulator and a master on a classical-CAN topology: neither bus accepts
    a CAN FD frame (marmlocal refuses to send one on a bus opened without fd)."""
    text = CONFIG_PATH.read_text().replace("fd: true", "fd: false")
    text = text.replace("../eds/", f"{ROOT / 'eds'}/").replace(
        "urdf: urdf/", f"urdf: {CONFIG_PATH.parent / 'urdf'}/")
    path = tmp_path / "marm_classic.yaml"
    path.write_text(text)
    with running_rig(path, f"classic-{uuid.uuid4().hex[:10]}", "marmlocal",
                     fd=False) as rig:
        yield rig


def test_cyclic_exchange_with_four_pdos_per_drive(classical_rig: Rig) -> None:
    master = classical_rig.master
    cyclic = master.setup_cyclic()
    tpdo, rpdo = cyclic.tpdo_codecs[12], cyclic.rpdo_codecs[12]
    assert [p.cob_id for p in tpdo.parts] == [0x18C, 0x28C, 0x38C, 0x48C]
    assert [p.cob_id for p in rpdo.parts] == [0x20C, 0x30C, 0x40C, 0x50C]
    assert all(p.frame_length <= 8 and not p.fd for p in (*tpdo.parts, *rpdo.parts))
    assert "gains.gain_5" not in rpdo.names and "gains.gain_4" in rpdo.names
    assert len(cyclic.tpdo_codecs[40].parts) == 6  # the IMU: 44 bytes
    master.start_operational()
    cyclic.outputs.set(12, "gains.gain_4", 7.5)  # RPDO4, the last slice of the row
    cyclic.run_lockstep(20)
    expected = {n: [master.sdo_read(n, (e.index, e.sub))
                    for e in cyclic.tpdo_codecs[n].entries] for n in cyclic.node_ids}
    image = cyclic.step()
    assert image.missing == ()
    for node_id in cyclic.node_ids:
        assert list(image.row(node_id)) == expected[node_id], node_id
    assert image.get(40, "acceleration.z_m_s2") == pytest.approx(9.81, abs=0.01)
    assert master.sdo_read(12, "gains.gain_4") == 7.5
    # a node that falls silent is missing and keeps its values (all of its frames)
    before = image.row(41)
    classical_rig.emulator.faults.drop_node(41)  # type: ignore[attr-defined]
    image = cyclic.step(timeout_s=0.05)
    assert image.missing == (41,)
    assert cyclic.stats.missing_tpdos == 4  # its 4 frames
    assert image.row(41) == before
