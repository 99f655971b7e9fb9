"""The decision core of the fault-injection proxy: sans-IO, seeded, fake-clock testable.

Theory of operation
-------------------
A :class:`ChaosLink` is one direction of a link. For every datagram offered at time
``now`` (seconds, any monotonic origin — the caller's clock), :meth:`ChaosLink.decide`
returns its :class:`Fate`: when to deliver it and how many copies (0 = dropped). The
steps, in order:

1. **outage** — inside a window opened by :meth:`ChaosLink.outage`, everything is dropped;
2. **burst loss** — a Gilbert–Elliott two-state Markov chain per datagram: in the *good*
   state a datagram is lost with ``burst_loss_good``, in the *bad* state with
   ``burst_loss``; after each datagram the chain moves good → bad with ``burst_enter``
   and bad → good with ``burst_exit`` (mean burst length ``1 / burst_exit``, fraction of
   time bad ``enter / (enter + exit)``);
3. **random loss** — independent, probability ``loss``;
4. **delay + jitter** — ``delay_s`` plus a non-negative jitter: uniform in
   ``[0, jitter_s]`` or half-normal with scale ``jitter_s`` (capped at 4 ``jitter_s``);
   jitter can reorder datagrams closer together than the jitter;
5. **duplication** — probability ``duplicate`` of a second copy (delivered together);
6. **reordering** — with probability ``reorder`` the datagram is held back an extra
   ``reorder_s`` so that the ones after it overtake it.

Every decision draws exactly six numbers from the link's own ``random.Random(seed)``,
whatever happens, so the fate of the n-th datagram depends only on the seed, n and the
time it is offered (outages), never on the outcome of earlier ones.

The link also has a delivery queue (:meth:`submit`, :meth:`pop_due`, :meth:`next_due`)
that the proxy shell (:mod:`marmctl.chaos.proxy`) and fake-link tests share.
"""

from __future__ import annotations

import heapq
import math
import random
from dataclasses import asdict, dataclass, field, fields, replace
from statistics import NormalDist
from typing import Any, Generic, Literal, NamedTuple, TypeVar

__all__ = [
    "PROFILES",
    "ChaosLink",
    "ChaosProfile",
    "Fate",
    "LinkCounters",
    "profile_named",
]

T = TypeVar("T")
_NORMAL = NormalDist()
_JITTER_CAP = 4.0  #: half-normal jitter is capped at this many scales


@dataclass(frozen=True)
class ChaosProfile:
    """What one direction of the link does to datagrams (see the module docstring).

    :raises ValueError: a probability outside 0..1, a negative or non-finite time, or an
        unknown jitter distribution.
    """

    loss: float = 0.0  #: independent loss probability
    burst_enter: float = 0.0  #: Gilbert–Elliott: good -> bad per datagram (0: no bursts)
    burst_exit: float = 1.0  #: Gilbert–Elliott: bad -> good per datagram
    burst_loss: float = 1.0  #: loss probability in the bad state
    burst_loss_good: float = 0.0  #: loss probability in the good state
    delay_s: float = 0.0  #: fixed one-way delay
    jitter_s: float = 0.0  #: extra delay: uniform 0..jitter_s or half-normal scale
    jitter_dist: Literal["uniform", "normal"] = "uniform"
    duplicate: float = 0.0  #: probability of a second copy
    reorder: float = 0.0  #: probability of holding a datagram back
    reorder_s: float = 0.005  #: how long a held-back datagram waits extra

    def __post_init__(self) -> None:
        for name in ("loss", "burst_enter", "burst_exit", "burst_loss", "burst_loss_good",
                     "duplicate", "reorder"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise ValueError(f"{name} must be a probability in 0..1, got {v!r}")
        for name in ("delay_s", "jitter_s", "reorder_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite time >= 0 s, got {v!r}")
        if self.jitter_dist not in ("uniform", "normal"):
            raise ValueError(f"jitter_dist must be 'uniform' or 'normal', got "
                             f"{self.jitter_dist!r}")
        if self.burst_enter > 0 and self.burst_exit == 0:
            raise ValueError("burst_exit must be > 0 when bursts are enabled (or the link "
                             "stays down forever)")

    def with_changes(self, **changes: Any) -> ChaosProfile:
        """A copy with some fields changed (validated).

        :raises ValueError: see the class.
        :raises TypeError: an unknown field.
        """
        return replace(self, **changes)

    @property
    def mean_loss(self) -> float:
        """The long-run fraction of datagrams lost (without outages)."""
        if self.burst_enter > 0:
            bad = self.burst_enter / (self.burst_enter + self.burst_exit)
            burst = bad * self.burst_loss + (1 - bad) * self.burst_loss_good
        else:
            burst = self.burst_loss_good
        return 1 - (1 - burst) * (1 - self.loss)

    def describe(self) -> str:
        """One line: the fields that differ from a clean link."""
        clean = ChaosProfile()
        parts = []
        for f in fields(self):
            v = getattr(self, f.name)
            if v != getattr(clean, f.name):
                parts.append(f"{f.name}={v * 1e3:g} ms" if f.name.endswith("_s")
                             else f"{f.name}={v:g}" if isinstance(v, float)
                             else f"{f.name}={v}")
        return ", ".join(parts) or "clean"


#: The named profiles of ``marmctl chaos --profile`` and the tests.
PROFILES: dict[str, ChaosProfile] = {
    "clean": ChaosProfile(),
    "lossy5": ChaosProfile(loss=0.05, jitter_s=0.001),
    "loss20": ChaosProfile(loss=0.20),
    # mean burst of 4 datagrams, about 3.8 % of the datagrams lost in bursts
    "bursty": ChaosProfile(burst_enter=0.01, burst_exit=0.25),
    "wan": ChaosProfile(delay_s=0.005, jitter_s=0.002),
}


def profile_named(name: str) -> ChaosProfile:
    """The named profile.

    :raises KeyError: no such profile (the message lists the names).
    """
    try:
        return PROFILES[name]
    except KeyError:
        raise KeyError(f"no chaos profile {name!r}; known: {', '.join(PROFILES)}") from None


class Fate(NamedTuple):
    """What happens to one datagram: ``copies`` (0: dropped) delivered at ``deliver_at``."""

    deliver_at: float
    copies: int
    cause: str = ""  #: why it was dropped ("outage", "burst", "loss"), else ""
    held_back: bool = False  #: delayed extra so that later datagrams overtake it

    @property
    def dropped(self) -> bool:
        """No copy is delivered."""
        return self.copies == 0


@dataclass
class LinkCounters:
    """What one direction did (``as_dict`` for JSON)."""

    offered: int = 0  #: datagrams decided on
    delivered: int = 0  #: copies scheduled (duplicates count twice)
    dropped_outage: int = 0
    dropped_burst: int = 0
    dropped_loss: int = 0
    duplicated: int = 0
    held_back: int = 0  #: datagrams held back for reordering
    bad_state: int = 0  #: datagrams that met the Gilbert–Elliott bad state

    @property
    def dropped(self) -> int:
        """All drops."""
        return self.dropped_outage + self.dropped_burst + self.dropped_loss

    def as_dict(self) -> dict[str, int]:
        """The counters (plus ``dropped``) as a dict."""
        return {**asdict(self), "dropped": self.dropped}


@dataclass(order=True)
class _Slot(Generic[T]):
    at: float
    order: int
    item: T = field(compare=False)


class ChaosLink(Generic[T]):
    """One direction of a faulty link (sans-IO): decisions and a delivery queue.

    :param profile: what the link does.
    :param seed: seed of the link's random generator (same seed, same fates).
    """

    def __init__(self, profile: ChaosProfile | None = None, seed: int = 0) -> None:
        self.profile = profile or ChaosProfile()
        self.seed = seed
        self.counters = LinkCounters()
        self._rng = random.Random(seed)
        self._bad = False  #: the Gilbert–Elliott state
        self._outage = (math.inf, -math.inf)  #: [start, end) of the outage window
        self._queue: list[_Slot[T]] = []
        self._order = 0

    @property
    def outage_window(self) -> tuple[float, float]:
        """``[start, end)`` of the current (or last) outage (``(inf, -inf)``: none yet)."""
        return self._outage

    def outage(self, now: float, duration_s: float) -> None:
        """Drop everything offered in ``[now, now + duration_s)``. An outage that overlaps
        the current one extends it; otherwise it replaces it.

        :raises ValueError: a negative or non-finite duration.
        """
        if not (math.isfinite(duration_s) and duration_s >= 0 and math.isfinite(now)):
            raise ValueError("duration_s must be a finite time >= 0")
        start, end = self._outage
        if start <= now <= end:
            self._outage = (start, max(end, now + duration_s))
        else:
            self._outage = (now, now + duration_s)

    def decide(self, now: float) -> Fate:
        """The fate of one datagram offered at ``now`` (counted)."""
        p = self.profile
        rand = self._rng.random
        u_state, u_burst, u_loss, u_jitter, u_dup, u_reorder = (
            rand(), rand(), rand(), rand(), rand(), rand())
        c = self.counters
        c.offered += 1
        bad = self._bad
        if p.burst_enter > 0:
            c.bad_state += bad
            self._bad = (u_state >= p.burst_exit) if bad else (u_state < p.burst_enter)
        else:
            self._bad = bad = False
        if self._outage[0] <= now < self._outage[1]:
            c.dropped_outage += 1
            return Fate(now, 0, "outage")
        if u_burst < (p.burst_loss if bad else p.burst_loss_good):
            c.dropped_burst += 1
            return Fate(now, 0, "burst")
        if u_loss < p.loss:
            c.dropped_loss += 1
            return Fate(now, 0, "loss")
        delay = p.delay_s
        if p.jitter_s > 0:
            if p.jitter_dist == "uniform":
                delay += u_jitter * p.jitter_s
            else:
                z = _NORMAL.inv_cdf(0.5 + 0.5 * u_jitter) if u_jitter > 0 else 0.0
                delay += min(z, _JITTER_CAP) * p.jitter_s
        held = u_reorder < p.reorder
        if held:
            delay += p.reorder_s
            c.held_back += 1
        copies = 2 if u_dup < p.duplicate else 1
        c.duplicated += copies - 1
        c.delivered += copies
        return Fate(now + delay, copies, "", held)

    # -- the delivery queue ------------------------------------------------------------

    def submit(self, item: T, now: float) -> Fate:
        """Decide the fate of ``item`` and queue its copies for delivery."""
        fate = self.decide(now)
        for _ in range(fate.copies):
            self._order += 1
            heapq.heappush(self._queue, _Slot(fate.deliver_at, self._order, item))
        return fate

    def pop_due(self, now: float) -> list[T]:
        """The queued copies due at ``now``, in delivery order."""
        out = []
        q = self._queue
        while q and q[0].at <= now:
            out.append(heapq.heappop(q).item)
        return out

    def next_due(self) -> float | None:
        """When the next queued copy is due (``None``: nothing queued)."""
        return self._queue[0].at if self._queue else None

    def clear(self) -> int:
        """Discard everything queued; returns how many copies were discarded."""
        n = len(self._queue)
        self._queue.clear()
        return n

    def __len__(self) -> int:
        """Copies queued and not yet due."""
        return len(self._queue)
