"""plot_recording: a PNG that exists, has the expected size and is not blank."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import recording_synth as synth
from matplotlib import image as mpimg

from marmctl.recording import RecordingError
from marmctl.recording.plots import plot_recording, rolling_mean
from marmctl.recording.reader import load_recording
from marmctl.recording.writer import TelemetryRecorder

pytestmark = pytest.mark.timeout(60)


@pytest.fixture(scope="module")
def example(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("plots") / "run.mcap"
    synth.example_recording(path, duration_s=4.0)
    return path


def pixels(path: Path) -> np.ndarray:
    img = mpimg.imread(path)  # float RGBA in 0..1
    assert img.ndim == 3 and img.shape[2] in (3, 4)
    return np.asarray(img[:, :, :3])


def test_the_png_has_the_size_and_is_not_blank(example: Path, tmp_path: Path) -> None:
    out = tmp_path / "out.png"
    written = plot_recording(load_recording(example), [11, 12], out)
    assert written == out and out.stat().st_size > 30_000
    rgb = pixels(out)
    assert rgb.shape[:2] == (1200, 1100)  # 11 x 12 inches at 100 dpi
    assert float(rgb.std()) > 0.05  # not one flat colour
    non_white = (rgb < 0.95).any(axis=2).mean()
    assert 0.03 < non_white < 0.8
    # the rolling mean is drawn in red, the band shaded green (bottom panel)
    bottom = rgb[900:, :, :]
    red = (bottom[:, :, 0] > 0.7) & (bottom[:, :, 1] < 0.3) & (bottom[:, :, 2] < 0.3)
    assert red.sum() > 200
    greenish = (bottom[:, :, 1] > bottom[:, :, 0] + 0.03) & (bottom[:, :, 1] > 0.85)
    assert greenish.sum() > 5_000


def test_defaults_a_csv_recording_and_the_png_next_to_it(tmp_path: Path) -> None:
    path = tmp_path / "short.csv"
    with TelemetryRecorder(path, queue_size=100_000) as rec:
        for k, s in enumerate(synth.stream(1.0, codec=False)):
            rec.record(None, s.body, 1_700_000_000_000_000_000 + s.cycle * 2_000_000 + k % 8,
                       seq=s.seq)
    written = plot_recording(load_recording(path))  # first 6 joints, PNG beside the file
    assert written == tmp_path / "short.png"
    assert pixels(written).std() > 0.05


def test_what_cannot_be_plotted_is_refused(example: Path, tmp_path: Path) -> None:
    recording = load_recording(example)
    with pytest.raises(RecordingError, match=r"joint.*99.*not in the recording"):
        plot_recording(recording, [11, 99], tmp_path / "x.png")
    empty = tmp_path / "empty.mcap"
    TelemetryRecorder(empty).close()
    with pytest.raises(RecordingError, match="no motor status"):
        plot_recording(load_recording(empty), None, tmp_path / "y.png")
    assert not (tmp_path / "x.png").exists() and not (tmp_path / "y.png").exists()


def test_show_without_a_display_is_refused(example: Path, monkeypatch: pytest.MonkeyPatch
                                           ) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    with pytest.raises(RecordingError, match="display"):
        plot_recording(load_recording(example), [11], show=True)


def test_rolling_mean_is_trailing_and_averages_what_there_is_at_the_start() -> None:
    rng = np.random.default_rng(1)
    v = rng.uniform(2.0, 4.44, 500)
    r = rolling_mean(v, 100)
    assert r[0] == v[0] and r[49] == pytest.approx(v[:50].mean())
    for k in (99, 100, 250, 499):
        assert r[k] == pytest.approx(v[k - 99:k + 1].mean())
    with pytest.raises(ValueError):
        rolling_mean(v, 0)


def _idle_recording(path: Path, duration_s: float = 1.0) -> None:
    """An observer's recording of an idle robot: telemetry and server status, whose
    reference count never changes and which reports no reference period."""
    from marmctl.protocol.messages import ServerStatus, StatusFigures
    from marmctl.protocol.states import ServerState

    t0_ns = 1_700_000_000_000_000_000
    with TelemetryRecorder(path, queue_size=100_000) as rec:
        seq = 1
        for cycle in range(round(duration_s / synth.PERIOD_S)):
            t = cycle * synth.PERIOD_S
            rec.record(None, synth.motor_status(cycle, t), t0_ns + int(t * 1e9), seq=seq)
            seq += 1
            if cycle % synth.STATUS_EVERY == 0:
                figures = StatusFigures(cycle=cycle, uptime_s=t, ref_period_mean_s=0.0,
                                        ref_window=100, refs_received=7)
                rec.record(None, ServerStatus.make(ServerState.SLAVES_DESCRIBED, 0,
                                                   synth.PERIOD_S, 0, figures),
                           t0_ns + int(t * 1e9), seq=seq)
                seq += 1


def _red_in_period_panel(png: Path) -> int:
    bottom = pixels(png)[900:, :, :]
    return int(((bottom[:, :, 0] > 0.7) & (bottom[:, :, 1] < 0.3)
                & (bottom[:, :, 2] < 0.3)).sum())


def test_the_period_panel_says_no_references_when_none_were_sent(example: Path,
                                                                 tmp_path: Path) -> None:
    from marmctl.recording.plots import references_sent

    idle = tmp_path / "idle.mcap"
    _idle_recording(idle)
    recording = load_recording(idle)
    assert references_sent(recording) is False
    assert references_sent(load_recording(example)) is True
    out = plot_recording(recording, [11], tmp_path / "idle.png")
    assert out is not None
    assert _red_in_period_panel(out) == 0  # no rolling mean of telemetry intervals
    with_refs = plot_recording(load_recording(example), [11], tmp_path / "refs.png")
    assert with_refs is not None and _red_in_period_panel(with_refs) > 200
