"""A flood must not cost the controller the robot: the server phases of ``make fuzz``
(fuzz/fuzz_server.py --target server) at a reduced count, end to end.

A real keyed ``MarmServer(sim=True)`` on 127.0.0.1, a MarmClient in another process
holding a joint at 250 Hz, and a third process flooding at 5000 datagrams/s: 2500 each of
unsigned, wrongly signed, replayed and foreign-session datagrams, then 3000 of the
hostile corpus. Every phase must hold: no safety event (a trip fails the phase), the
motion still controlled, ping answered, every expected reject class counted."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.timeout(360)


def test_the_server_phases_of_make_fuzz_hold_at_a_reduced_count() -> None:
    """Run twice at most: on this shared 2-core machine the legitimate client's own
    process is sometimes starved (its 250 Hz stream falls below the band even without a
    flood: seen in the full ``make fuzz`` baseline at load average 5-10); a failure that
    comes back in the second run is the server's."""
    sys.path.insert(0, str(ROOT / "fuzz"))  # the spawned flooder and client import it
    try:
        import fuzz_server

        for _attempt in range(2):
            results = fuzz_server.run_server(3000, 3, 5000.0, 2500)
            if len(results) == 3 and all(r.ok for r in results):
                break
    finally:
        sys.path.remove(str(ROOT / "fuzz"))
    assert len(results) == 3, [r.as_dict() for r in results]
    for r in results:
        assert r.ok, (r.name, r.failures, r.missing, r.counters, r.extra)
    attack = results[1]
    assert attack.sent == 10000
    # the gate dropped the wrongly signed and the replayed captures before any HMAC
    assert attack.counters.get("not_controller", 0) >= 7500, attack.counters
