"""The CLI tests' shared server process ends with them."""

from __future__ import annotations

from pathlib import Path

import pytest
from cli_fixtures import stop_shared_server_process

HERE = Path(__file__).resolve().parent


def pytest_runtest_teardown(item: pytest.Item, nextitem: pytest.Item | None) -> None:
    """After the last CLI test (the next test is elsewhere, or none), stop the shared
    ``marmctl server --sim``: the rest of the suite must not share the machine with its
    simulated robot (a quarter of a core, all the time)."""
    if nextitem is None or HERE not in Path(nextitem.path).resolve().parents:
        stop_shared_server_process()
