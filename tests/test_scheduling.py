"""marmctl.scheduling and its twin in slave_emulators: a thread's name in the OS."""

from __future__ import annotations

import sys
import threading

import pytest

from marmctl.scheduling import os_named
from slave_emulators.os_threads import os_named as emulator_os_named

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="thread names in /proc")


@pytest.mark.parametrize("named", [os_named, emulator_os_named])
def test_a_thread_carries_its_name_into_the_os_cut_to_15_bytes(named: object) -> None:
    seen: list[str] = []

    def run() -> None:
        with open(f"/proc/self/task/{threading.get_native_id()}/comm") as f:
            seen.append(f.read().strip())

    for name, expected in (("marm-rt-pipe", "marm-rt-pipe"),
                           ("marm-master-cyclic", "marm-master-cyc")):
        thread = threading.Thread(target=named(run, name), name=name)  # type: ignore[operator]
        thread.start()
        thread.join(5.0)
        assert seen[-1] == expected
