"""Suite-wide: keep the garbage collector's full scans to the current module's objects.

Many tests run a realtime server, an emulated MARM and clients inside the pytest process.
A full collection scans every tracked object of the process while holding the
interpreter lock: late in the suite (300 000+ objects) that paused every thread for
200-470 ms, 44 times in one run, and the in-process robot then saw what a stalled
machine shows (a heartbeat missed for 250 ms, a comm break). With the heap of the earlier
modules frozen, the collections during a run took 120 ms at most, outside the GUI tests
(whose modules make several 100 000 objects themselves). ``marmctl server`` freezes its
long-lived heap after start for the same reason.
"""

from __future__ import annotations

import gc
from collections.abc import Iterator

import pytest


@pytest.fixture(autouse=True, scope="module")
def _long_lived_heap_frozen() -> Iterator[None]:
    """Before each module (the previous module's fixtures are gone by then): collect,
    then freeze what survives, the long-lived heap of the modules so far (imports,
    caches, session-scoped fixtures). Frozen objects are still freed by reference
    counting; only a cycle among them is kept until exit."""
    gc.collect()
    gc.freeze()
    yield


@pytest.fixture(autouse=True, scope="session")
def _server_state_in_a_temporary_directory(tmp_path_factory: pytest.TempPathFactory
                                           ) -> Iterator[None]:
    """Every server a test starts (in process or as ``marmctl server``) writes its
    flight-recorder dumps under a temporary state directory, not the user's."""
    import os

    old = os.environ.get("XDG_STATE_HOME")
    os.environ["XDG_STATE_HOME"] = str(tmp_path_factory.mktemp("state"))
    yield
    if old is None:
        os.environ.pop("XDG_STATE_HOME", None)
    else:
        os.environ["XDG_STATE_HOME"] = old
