"""The optional parts: ``pip install marmctl`` is the client, CLI and server for real
hardware; ``[sim]``, ``[gui]`` and ``[plot]`` add the rest, and a feature whose extra is
missing says which one to install, in one line, with nothing done.

A missing package is made by ``sys.modules[name] = None`` (Python then refuses to import
it, as when it is not installed).
"""

from __future__ import annotations

import importlib.metadata
import re
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from marmctl.apps.model import RobotModel
from marmctl.errors import MissingExtraError
from marmctl.extras import require

ROOT = Path(__file__).resolve().parents[1]
URDF = ROOT / "configs" / "urdf" / "marm.urdf"


def test_each_heavy_dependency_comes_with_its_extra() -> None:
    requires = importlib.metadata.requires("marmctl") or []
    base = {re.split(r"[<>=;\[ ]", r, maxsplit=1)[0].lower() for r in requires
            if "extra ==" not in r}
    by_extra: dict[str, set[str]] = {}
    for r in requires:
        m = re.search(r'extra == "([^"]+)"', r)
        if m:
            by_extra.setdefault(m.group(1), set()).add(
                re.split(r"[<>=;\[ ]", r, maxsplit=1)[0].lower())
    assert {"python-can", "canopen", "msgpack", "numpy", "click", "rich"} <= base
    assert not base & {"pin", "textual", "matplotlib"}, base
    assert by_extra["sim"] == {"pin"}
    assert by_extra["gui"] == {"textual"}
    assert by_extra["plot"] == {"matplotlib"}


def test_the_robot_model_without_pinocchio_names_the_sim_extra(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pinocchio", None)
    with pytest.raises(MissingExtraError) as exc:
        RobotModel.from_urdf(URDF)
    assert str(exc.value) == ("the robot model (gravity compensation, GMV) needs pinocchio, "
                              "which is not installed: pip install 'marmctl[sim]'")
    assert exc.value.extra == "sim"


def test_a_plot_without_matplotlib_names_the_plot_extra(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    sys.path.insert(0, str(ROOT / "tests" / "recording"))
    try:
        from recording_synth import example_recording
    finally:
        sys.path.remove(str(ROOT / "tests" / "recording"))
    from marmctl.recording.plots import plot_recording
    from marmctl.recording.reader import load_recording

    path = tmp_path / "run.mcap"
    example_recording(path, duration_s=0.5)
    recording = load_recording(path)
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(MissingExtraError, match=r"pip install 'marmctl\[plot\]'"):
        plot_recording(recording, out=tmp_path / "run.png")
    assert not (tmp_path / "run.png").exists()


def test_marmctl_gui_without_textual_says_so_in_one_line(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from marmctl.cli import main

    monkeypatch.setitem(sys.modules, "textual", None)
    runner = CliRunner()
    with runner.isolation() as (out, err, _):
        code = main(["--port", "9", "gui"])  # nothing listens: it must not get that far
    lines = err.getvalue().decode().strip().splitlines()
    assert code == 1
    assert lines == ["marmctl: marmctl gui needs textual, which is not installed: "
                     "pip install 'marmctl[gui]'"], lines
    assert out.getvalue() == b""


def test_a_broken_package_is_not_reported_as_a_missing_extra(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """A package that is installed but cannot import a dependency of its own raises that
    error, not the extra's message (which would send the user to reinstall in vain)."""
    (tmp_path / "textual").mkdir()
    (tmp_path / "textual" / "__init__.py").write_text("import a_dependency_not_there\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "textual", raising=False)
    with pytest.raises(ModuleNotFoundError) as exc:
        require("textual", "marmctl gui")
    assert exc.value.name == "a_dependency_not_there"


@pytest.mark.parametrize("argv", [["server", "--sim", "--port", "0"], ["sim", "--port", "0"]],
                         ids=["server --sim", "sim"])
def test_the_simulator_without_pinocchio_says_so_in_one_line(
        monkeypatch: pytest.MonkeyPatch, argv: list[str]) -> None:
    from marmctl.cli import main

    monkeypatch.setitem(sys.modules, "pinocchio", None)
    runner = CliRunner()
    with runner.isolation() as (_out, err, _):
        code = main(argv)
    lines = err.getvalue().decode().strip().splitlines()
    assert code == 1
    assert len(lines) == 1 and lines[0].endswith(
        "needs pinocchio, which is not installed: pip install 'marmctl[sim]'"), lines
    assert f"marmctl {argv[0]}" in lines[0]
