"""The bus-load estimate of a topology (``marmctl status``)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from marmctl.config import load_robot_config
from marmctl.master.bus_load import classical_frame_bits, estimate_bus_load, fd_frame_bits
from marmctl.od.dictionary import load_eds

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "marm.yaml"


def test_frame_bits_with_worst_case_stuffing() -> None:
    # the textbook worst case of an 11-bit-id frame: 135 bits with 8 bytes, 55 with none
    assert classical_frame_bits(8) == 135
    assert classical_frame_bits(0) == 55
    nominal, data = fd_frame_bits(64)
    assert nominal == 34  # arbitration (with its stuff bits) + the fixed tail
    assert data > 8 * 64  # the payload alone is 512 bits at the data rate
    assert fd_frame_bits(9) == fd_frame_bits(12)  # padded to the FD length


def test_the_full_marm_at_500_hz_does_not_fit_a_1_mbit_classical_bus() -> None:
    config = load_robot_config(CONFIG)
    eds = {n.node_id: load_eds(n.eds_path) for n in config.nodes}
    classical = replace(config, bus=replace(config.bus, fd=False))
    load = estimate_bus_load(classical, eds, 0.002)
    # SYNC + drives 7 TPDO + 5 RPDO frames (52 / 37 bytes), FT6 4, IMU 6, power board 4
    assert load.frames_per_cycle == 1 + 18 * (7 + 5) + 3 * 4 + 6 + 4
    assert load.frames_per_s == pytest.approx(239 * 500 + 23 * 10)
    assert load.bitrate == 1_000_000
    assert load.load > 10 and not load.fits
    # one drive alone at 100 Hz fits easily
    one = replace(classical, nodes=classical.nodes[:1])
    small = estimate_bus_load(one, eds, 0.01)
    assert small.frames_per_cycle == 1 + 7 + 5 and small.fits
    # CAN FD: one frame per PDO, fewer bits at the nominal rate, still over at 500 Hz
    fd = estimate_bus_load(config, eds, 0.002)
    assert fd.frames_per_cycle == 1 + 23 + 18
    assert fd.load < load.load and not fd.fits
    assert fd.as_dict()["data_bitrate"] == 5_000_000


def test_bad_period_is_refused() -> None:
    config = load_robot_config(CONFIG)
    with pytest.raises(ValueError, match="period_s must be > 0"):
        estimate_bus_load(config, {}, 0.0)
