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
    # (what the kernel dropped, the receive buffer full in a stall, never reached it)
    assert attack.counters.get("not_controller", 0) \
        + attack.counters.get("socket_overflow", 0) >= 7500, attack.counters


def _kernel_drops(port: int) -> int | None:
    """The ``drops`` column of ``/proc/net/udp`` for the socket bound to ``port``."""
    with open("/proc/net/udp") as table:
        for line in table.readlines()[1:]:
            fields = line.split()
            if int(fields[1].split(":")[1], 16) == port:
                return int(fields[-1])
    return None


@pytest.mark.skipif(not Path("/proc/net/udp").exists(), reason="Linux only")
def test_datagrams_the_kernel_dropped_are_counted_as_socket_overflow() -> None:
    """A burst into a receive buffer too small for it: what the kernel dropped (Linux
    SO_RXQ_OVFL) is in the session's counters as ``socket_overflow``, as many as
    ``/proc/net/udp`` says, so that a flood's report accounts for every datagram."""
    import socket

    from marmctl.config import load_robot_config
    from marmctl.protocol.codec import RejectCategory
    from marmctl.server.core import MarmServer
    from marmctl.testing import wait_until

    with MarmServer(load_robot_config(), sim=True, port=0) as srv:
        assert srv._sock is not None
        srv._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)  # a few datagrams
        host, port = srv.address
        counts = srv.session.stats.counts
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for _ in range(5000):  # junk the gate lets through (no key): not_msgpack
                tx.sendto(b"\x00" * 512, (host, port))
            drops = _kernel_drops(port)
            assert drops is not None and drops > 0, "the burst fitted the buffer"

            def counted() -> bool:  # an admitted datagram carries the count so far
                tx.sendto(b"\x00", (host, port))
                return counts[RejectCategory.SOCKET_OVERFLOW] == _kernel_drops(port)

            wait_until(counted, 5.0, "socket_overflow equal to the kernel's drops")
        assert counts[RejectCategory.SOCKET_OVERFLOW] >= drops
        assert counts[RejectCategory.NOT_MSGPACK] + counts[RejectCategory.SOCKET_OVERFLOW] \
            >= 5000
