"""The optional parts of marmctl and the extra that installs each.

``pip install marmctl`` is the client, the CLI and the server for real hardware. The rest
comes with an extra: ``[sim]`` pinocchio, for the simulated MARM (``--sim``, ``marmctl
sim``, the demo, the pytest plugin's simulated robot) and the controller's robot model
(gravity compensation, GMV); ``[gui]`` textual, for ``marmctl gui``; ``[plot]``
matplotlib, for ``marmctl plot``. A feature whose extra is missing says so in one line.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from marmctl.errors import MissingExtraError

__all__ = ["EXTRA_OF", "require", "require_simulator"]

#: the module each extra installs, by extra
EXTRA_OF = {"pinocchio": "sim", "textual": "gui", "matplotlib": "plot"}


def require(module: str, feature: str) -> ModuleType:
    """Import ``module`` (a package one of the extras installs) for ``feature``.

    :raises MissingExtraError: it is not installed; the message names the extra.
    """
    top = module.partition(".")[0]
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        if exc.name is not None and exc.name.partition(".")[0] != top:
            raise  # the package is there but broken: its own error says more
        extra = EXTRA_OF[top]
        raise MissingExtraError(
            f"{feature} needs {top}, which is not installed: pip install "
            f"'marmctl[{extra}]'", extra) from None


def require_simulator(feature: str = "the simulated MARM") -> None:
    """Check that the emulators can run (pinocchio, the ``[sim]`` extra) before anything
    imports ``slave_emulators``.

    :raises MissingExtraError: pinocchio is not installed.
    """
    require("pinocchio", feature)
