"""Fault injection for the MARM link: a UDP proxy that loses (randomly, in bursts, in
outages), delays, jitters, duplicates and reorders datagrams between client and server.

* :mod:`~marmctl.chaos.link` — the sans-IO, seeded decision core (:class:`ChaosLink`)
  and the profiles (:data:`PROFILES`: ``clean``, ``lossy5``, ``loss20``, ``bursty``,
  ``wan``);
* :mod:`~marmctl.chaos.proxy` — :class:`ChaosProxy`, the socket/thread shell used by the
  tests, ``make bench`` and ``marmctl chaos``.
"""

from marmctl.chaos.link import (
    PROFILES,
    ChaosLink,
    ChaosProfile,
    Fate,
    LinkCounters,
    profile_named,
)
from marmctl.chaos.proxy import ChaosProxy

__all__ = [
    "PROFILES",
    "ChaosLink",
    "ChaosProfile",
    "ChaosProxy",
    "Fate",
    "LinkCounters",
    "profile_named",
]
