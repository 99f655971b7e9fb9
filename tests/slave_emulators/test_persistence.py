"""Store/restore of parameters: the file store (atomic under kill -9) and CiA 0x1010/0x1011
over the bus."""

from __future__ import annotations

import json
import os
import random
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from emulatorkit import ROOT, RawMaster, abort_code, running_emulator

from slave_emulators.persistence import ParameterStorage, StorageError

pytestmark = pytest.mark.timeout(60)

SAVE = 0x65766173
LOAD = 0x64616F6C
GAIN = (0x2011, 2)


def test_storage_round_trip(tmp_path: Path) -> None:
    storage = ParameterStorage(tmp_path / "state")
    assert storage.load(11) is None
    params = {(0x2011, 2): 1.25, (0x2030, 12): "text", (0x2030, 13): b"\x00\xff", (0x2030, 1): True}
    storage.save(11, params, {(0x2011, 2): "calibration.torque_sensor_gain"})
    assert storage.load(11) == params
    document = json.loads((tmp_path / "state" / "node_11.json").read_text())
    assert document["format"] == "marm-node-parameters" and document["node_id"] == 11
    assert document["parameters"][0]["name"] == "calibration.torque_sensor_gain"
    storage.clear(11)
    assert storage.load(11) is None
    storage.clear(11)  # clearing twice is fine
    (tmp_path / "state" / "node_12.json").write_text("{not json")
    with pytest.raises(StorageError):
        storage.load(12)


def test_memory_storage_survives_until_the_process_ends() -> None:
    storage = ParameterStorage(None)
    storage.save(11, {GAIN: 1.5})
    assert storage.load(11) == {GAIN: 1.5}
    storage.clear(11)
    assert storage.load(11) is None


_WRITER = """
import sys
from pathlib import Path
sys.path.insert(0, {root!r})
from slave_emulators.persistence import ParameterStorage
storage = ParameterStorage(Path({state!r}))
n = 0
print("started", flush=True)
while True:
    n += 1
    storage.save(11, {{(0x2030, s): n for s in range(1, 400)}})
"""


def test_kill_9_during_store_leaves_old_or_new_file(tmp_path: Path) -> None:
    state = tmp_path / "state"
    storage = ParameterStorage(state)
    storage.save(11, {(0x2030, s): 0 for s in range(1, 400)})
    script = _WRITER.format(root=str(ROOT), state=str(state))
    rng = random.Random(7)
    seen = set()
    for _ in range(8):
        writer = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
        assert writer.stdout is not None and writer.stdout.readline().strip() == "started"
        time.sleep(rng.uniform(0.01, 0.08))
        os.kill(writer.pid, signal.SIGKILL)
        writer.wait(5)
        loaded = ParameterStorage(state).load(11)  # also removes stale temporary files
        assert loaded is not None and len(loaded) == 399
        values = set(loaded.values())
        assert len(values) == 1, "a torn file mixes two stores"
        seen |= values
        assert not list(state.glob(".node_*.tmp"))
    assert len(seen) > 1  # the stores did happen


def _sdo_write_u32(raw: RawMaster, node: int, key: tuple[int, int], value: int) -> int | None:
    response = raw.sdo(node, struct.pack("<BHBI", 0x23, key[0], key[1], value))
    assert response is not None
    return abort_code(response)


def _sdo_write_f32(raw: RawMaster, node: int, key: tuple[int, int], value: float) -> int | None:
    response = raw.sdo(node, struct.pack("<BHBf", 0x23, key[0], key[1], value))
    assert response is not None
    return abort_code(response)


def _sdo_read_f32(raw: RawMaster, node: int, key: tuple[int, int]) -> float:
    response = raw.sdo(node, struct.pack("<BHB", 0x40, *key))
    assert response is not None and abort_code(response) is None
    return float(struct.unpack_from("<f", response, 4)[0])


def _sdo_read_u32(raw: RawMaster, node: int, key: tuple[int, int]) -> int:
    response = raw.sdo(node, struct.pack("<BHB", 0x40, *key))
    assert response is not None and abort_code(response) is None
    return int(struct.unpack_from("<I", response, 4)[0])


def test_store_restart_restore_defaults(tmp_path: Path) -> None:
    state = tmp_path / "state"
    with running_emulator(state_dir=state) as (_, raw, _):
        raw.wait_count(0x70D, 1)
        assert _sdo_write_f32(raw, 13, GAIN, 1.25) is None
        assert _sdo_write_f32(raw, 13, (0x2010, 7), 90.0) is None
        assert _sdo_write_u32(raw, 13, (0x1010, 1), 0x12345678) == 0x08000020  # no signature
        assert _sdo_write_u32(raw, 13, (0x1010, 1), SAVE) is None
        assert _sdo_read_u32(raw, 13, (0x1010, 1)) == 1  # reads 1: stores on command
        assert (state / "node_13.json").exists()
        assert not (state / "node_14.json").exists()
    # a new emulator on the same state directory (a power cycle)
    with running_emulator(state_dir=state) as (emulator, raw, _):
        raw.wait_count(0x70D, 1)
        assert _sdo_read_f32(raw, 13, GAIN) == 1.25
        assert _sdo_read_f32(raw, 13, (0x2010, 7)) == 90.0
        assert _sdo_read_f32(raw, 14, GAIN) == 1.0
        # the joint limits commissioned from the URDF are the factory values
        low, high = emulator.physics.position_limits(13)
        assert _sdo_read_f32(raw, 13, (0x2010, 1)) == pytest.approx(low)
        assert _sdo_read_f32(raw, 13, (0x2010, 2)) == pytest.approx(high)
        # restore defaults: effective at the next reset node, not before
        assert _sdo_write_u32(raw, 13, (0x1011, 1), LOAD) is None
        assert _sdo_read_f32(raw, 13, GAIN) == 1.25
        assert not (state / "node_13.json").exists()
        raw.clear()
        raw.nmt(0x81, 13)
        raw.wait_count(0x70D, 1)
        assert _sdo_read_f32(raw, 13, GAIN) == 1.0
        assert _sdo_read_f32(raw, 13, (0x2010, 7)) == 85.0
        assert _sdo_read_f32(raw, 13, (0x2010, 1)) == pytest.approx(low)


def test_stored_parameters_survive_reset_node_without_state_dir() -> None:
    with running_emulator() as (_, raw, _):
        raw.wait_count(0x70B, 1)
        assert _sdo_write_f32(raw, 11, GAIN, 0.75) is None
        raw.clear()
        raw.nmt(0x81, 11)
        raw.wait_count(0x70B, 1)
        assert _sdo_read_f32(raw, 11, GAIN) == 1.0  # not stored: default back
        assert _sdo_write_f32(raw, 11, GAIN, 0.75) is None
        assert _sdo_write_f32(raw, 11, (0x2010, 2), 1.5) is None
        assert _sdo_write_u32(raw, 11, (0x1010, 1), SAVE) is None
        for controlword in (0x06, 0x07, 0x0F):  # a reset node while operation is enabled
            response = raw.sdo(11, struct.pack("<BHBH", 0x2B, 0x6040, 0, controlword))
            assert abort_code(response) is None
        raw.clear()
        raw.nmt(0x81, 11)
        raw.wait_count(0x70B, 1)
        assert _sdo_read_f32(raw, 11, GAIN) == 0.75
        assert _sdo_read_f32(raw, 11, (0x2010, 2)) == 1.5
        response = raw.sdo(11, struct.pack("<BHB", 0x40, 0x6041, 0))
        assert response is not None and response[4] & 0x4F == 0x40  # SWITCH ON DISABLED
