"""The layers of docs/architecture.md, read from every module's imports.

Each rule names what a package may not import; a broken rule fails with the module and
the import, so the next contributor knows which room a piece of code belongs in. A module
over 800 lines must say in its docstring why it is one piece.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: package -> packages it must never import (prefixes of module names)
FORBIDDEN: dict[str, tuple[str, ...]] = {
    "slave_emulators": ("marmctl",),
    "marmctl.od": ("marmctl.protocol", "marmctl.client", "marmctl.master", "marmctl.server",
                   "marmctl.control", "marmctl.cli", "marmctl.gui"),
    "marmctl.protocol": ("marmctl.client", "marmctl.master", "marmctl.server",
                         "marmctl.control", "marmctl.config", "marmctl.cli", "marmctl.gui",
                         "marmctl.apps", "marmctl.procedures", "marmctl.recording"),
    "marmctl.master": ("marmctl.protocol", "marmctl.client", "marmctl.server",
                       "marmctl.control", "marmctl.cli", "marmctl.gui", "marmctl.apps"),
    "marmctl.client": ("marmctl.server", "marmctl.master", "marmctl.control", "marmctl.cli",
                       "marmctl.gui", "marmctl.apps", "marmctl.procedures",
                       "marmctl.calibration", "marmctl.testing"),
    "marmctl.server": ("marmctl.client", "marmctl.control", "marmctl.cli", "marmctl.gui",
                       "marmctl.apps", "marmctl.procedures", "marmctl.calibration",
                       "marmctl.testing"),
    "marmctl.control": ("marmctl.apps", "marmctl.procedures", "marmctl.calibration",
                        "marmctl.cli", "marmctl.gui", "marmctl.server", "marmctl.testing"),
    "marmctl.apps": ("marmctl.cli", "marmctl.gui", "marmctl.server", "marmctl.testing"),
    "marmctl.procedures": ("marmctl.cli", "marmctl.gui", "marmctl.server",
                           "marmctl.testing"),
    "marmctl.calibration": ("marmctl.cli", "marmctl.gui", "marmctl.server",
                            "marmctl.testing"),
    "marmctl.recording": ("marmctl.cli", "marmctl.gui", "marmctl.server", "marmctl.client",
                          "marmctl.control"),
    "marmctl.gui": ("marmctl.cli",),
}
#: the one module of the CLI that may import the GUI: the command that starts it
CLI_STARTS_GUI = "marmctl.cli.gui"


def _modules() -> Iterator[tuple[str, Path]]:
    for top in ("marmctl", "slave_emulators"):
        for path in sorted((ROOT / top).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            yield name, path


def _imports(path: Path, module: str) -> Iterator[tuple[int, str, list[str]]]:
    """(line, imported module, names) of every absolute or relative import."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name, []
        elif isinstance(node, ast.ImportFrom):
            target = node.module or ""
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                target = ".".join([*base, *([target] if target else [])])
            yield node.lineno, target, [a.name for a in node.names]


def _within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def _top_package(module: str) -> str:
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == "marmctl" and len(parts) > 1 else parts[0]


MODULES = list(_modules())


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_a_layer_imports_nothing_it_must_not(package: str) -> None:
    broken = [f"{path.relative_to(ROOT)}:{line}: imports {target}"
              for module, path in MODULES if _within(module, package)
              for line, target, _ in _imports(path, module)
              for banned in FORBIDDEN[package]
              if _within(target, banned)
              and not (module == CLI_STARTS_GUI and _within(target, "marmctl.gui"))]
    assert broken == [], "\n".join(broken)


def test_the_cli_starts_the_gui_only_from_its_gui_command() -> None:
    broken = [f"{path.relative_to(ROOT)}:{line}: imports {target}"
              for module, path in MODULES
              if _within(module, "marmctl.cli") and module != CLI_STARTS_GUI
              for line, target, _ in _imports(path, module) if _within(target, "marmctl.gui")]
    assert broken == [], "\n".join(broken)


def test_nothing_imports_a_private_name_from_another_package() -> None:
    broken = [f"{path.relative_to(ROOT)}:{line}: {name} from {target}"
              for module, path in MODULES
              for line, target, names in _imports(path, module)
              if target.startswith(("marmctl", "slave_emulators"))
              and _top_package(target) != _top_package(module)
              for name in names if name.startswith("_") and not name.startswith("__")]
    assert broken == [], "\n".join(broken)


def test_the_rules_name_real_packages() -> None:
    """A rule about a package that was renamed away would pass for ever."""
    names = {m for m, _ in MODULES}
    for package, banned in FORBIDDEN.items():
        assert any(_within(m, package) for m in names), package
        for b in banned:
            assert any(_within(m, b) for m in names), (package, b)


#: a module longer than this says at the top of its docstring why it is one piece
LONG_MODULE_LINES = 800


def test_a_long_module_says_why_it_is_one_piece() -> None:
    """Over ``LONG_MODULE_LINES``, the first 5 lines of the module docstring hold a
    ``(Long because ...)`` line, as ``marmctl/client/client.py`` does."""
    broken = []
    for top in ("marmctl", "slave_emulators", "fuzz", "bench"):
        for path in sorted((ROOT / top).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            text = path.read_text(encoding="utf-8")
            lines = len(text.splitlines())
            if lines <= LONG_MODULE_LINES:
                continue
            head = (ast.get_docstring(ast.parse(text)) or "").splitlines()[:5]
            if not any(line.startswith("(Long because") for line in head):
                broken.append(f"{rel}: {lines} lines and no '(Long because ...)' line at the "
                              "top of its docstring: split it or say why it is one piece")
    assert broken == [], "\n".join(broken)
