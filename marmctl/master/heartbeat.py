"""Heartbeat consumer and NMT state tracking (sans I/O: callers pass ``now``).

Theory of operation
-------------------
Every node produces a heartbeat (CAN id 0x700 + node id, one byte: its NMT state) every
``period`` (0x1017 or the bus config). :class:`HeartbeatConsumer` records, per node, the
time and state of the last heartbeat (:meth:`~HeartbeatConsumer.on_heartbeat`) and,
when polled (:meth:`~HeartbeatConsumer.poll`), reports a node *lost* once no heartbeat
came for ``lost_after`` periods (default 2.5, so that a node dropped right after a
heartbeat is reported within 2.5 periods plus the poll interval — under the 3 periods
the master promises). A node that comes back is reported *recovered*. A boot-up (state
byte 0) is reported as such. Events go to subscribers as frozen dataclasses; the master
runs the poller in a thread every ``period / 10``.

State of a watched node: ``UNKNOWN`` (never heard) -> ``ALIVE`` <-> ``LOST``; the
transitions live in :meth:`HeartbeatConsumer.on_heartbeat` and
:meth:`HeartbeatConsumer.poll` only.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum

from marmctl.od.tables import NmtState

__all__ = [
    "BootUp",
    "HeartbeatConsumer",
    "HeartbeatEvent",
    "Liveness",
    "NmtState",
    "NodeLost",
    "NodeRecovered",
    "NodeStateChanged",
]


class Liveness(Enum):
    """Heartbeat view of a node."""

    UNKNOWN = "unknown"  # no heartbeat seen yet
    ALIVE = "alive"
    LOST = "lost"


@dataclass(frozen=True)
class NodeLost:
    """No heartbeat from ``node_id`` since ``last_seen`` (monotonic s) for too long."""

    node_id: int
    last_seen: float
    period: float  #: the expected heartbeat period, s
    detected_at: float


@dataclass(frozen=True)
class NodeRecovered:
    """A lost node sends heartbeats again."""

    node_id: int
    state: NmtState | None
    at: float


@dataclass(frozen=True)
class BootUp:
    """A node sent its boot-up message (heartbeat with state 0)."""

    node_id: int
    at: float


@dataclass(frozen=True)
class NodeStateChanged:
    """The NMT state a node reports in its heartbeat changed."""

    node_id: int
    old: NmtState | None
    new: NmtState | None
    at: float


HeartbeatEvent = NodeLost | NodeRecovered | BootUp | NodeStateChanged


@dataclass
class _Watch:
    period: float
    last_seen: float | None = None
    state: NmtState | None = None
    liveness: Liveness = Liveness.UNKNOWN


class HeartbeatConsumer:
    """Watch the heartbeats of some nodes; report loss, recovery, boot-up, state changes.

    :param lost_after: periods without a heartbeat after which a node is lost (> 1).
    """

    def __init__(self, lost_after: float = 2.5) -> None:
        if lost_after <= 1.0:
            raise ValueError("lost_after must be > 1 period")
        self.lost_after = lost_after
        self._watches: dict[int, _Watch] = {}
        self._seen: dict[int, tuple[float, NmtState | None]] = {}
        self._lock = threading.Lock()
        self._subscribers: list[Callable[[HeartbeatEvent], None]] = []

    # --- configuration --------------------------------------------------------------

    def watch(self, node_id: int, period_s: float, now: float | None = None) -> None:
        """Expect heartbeats from ``node_id`` every ``period_s`` (0 stops watching).

        With ``now`` the watch starts as if a heartbeat had been seen then, so a node
        that never sends one is reported lost too.
        """
        with self._lock:
            if period_s <= 0:
                self._watches.pop(node_id, None)
                return
            watch = self._watches.get(node_id)
            if watch is None:
                watch = self._watches[node_id] = _Watch(period_s)
                seen = self._seen.get(node_id)
                if seen is not None:
                    watch.last_seen, watch.state = seen
                    watch.liveness = Liveness.ALIVE
                elif now is not None:
                    watch.last_seen = now
            watch.period = period_s

    def subscribe(self, callback: Callable[[HeartbeatEvent], None]) -> None:
        """Call ``callback(event)`` for every event (from the thread that polls or feeds)."""
        self._subscribers = [*self._subscribers, callback]

    def unsubscribe(self, callback: Callable[[HeartbeatEvent], None]) -> None:
        """Stop calling ``callback``."""
        self._subscribers = [c for c in self._subscribers if c is not callback]

    # --- inputs ---------------------------------------------------------------------

    def on_heartbeat(self, node_id: int, state_byte: int, now: float) -> list[HeartbeatEvent]:
        """Feed one heartbeat/boot-up frame; returns (and publishes) the events."""
        state = NmtState.from_byte(state_byte)
        events: list[HeartbeatEvent] = []
        with self._lock:
            old = self._seen.get(node_id)
            self._seen[node_id] = (now, state)
            if state is NmtState.INITIALISING:
                events.append(BootUp(node_id, now))
            watch = self._watches.get(node_id)
            if watch is not None:
                previous = watch.state
                watch.last_seen = now
                watch.state = state
                if watch.liveness is Liveness.LOST:
                    events.append(NodeRecovered(node_id, state, now))
                watch.liveness = Liveness.ALIVE
                if previous != state and state is not NmtState.INITIALISING:
                    events.append(NodeStateChanged(node_id, previous, state, now))
            elif (old is None or old[1] != state) and state is not NmtState.INITIALISING:
                events.append(NodeStateChanged(node_id, old[1] if old else None, state, now))
        self._publish(events)
        return events

    def poll(self, now: float) -> list[HeartbeatEvent]:
        """Check the watched nodes; returns (and publishes) the NodeLost events."""
        events: list[HeartbeatEvent] = []
        with self._lock:
            for node_id, watch in self._watches.items():
                if watch.liveness is Liveness.LOST or watch.last_seen is None:
                    continue
                if now - watch.last_seen > self.lost_after * watch.period:
                    watch.liveness = Liveness.LOST
                    events.append(NodeLost(node_id, watch.last_seen, watch.period, now))
        self._publish(events)
        return events

    def _publish(self, events: list[HeartbeatEvent]) -> None:
        for event in events:
            for callback in self._subscribers:
                callback(event)

    # --- queries --------------------------------------------------------------------

    def state(self, node_id: int) -> NmtState | None:
        """The NMT state of the last heartbeat from ``node_id`` (None if never heard)."""
        with self._lock:
            seen = self._seen.get(node_id)
            return seen[1] if seen else None

    def last_seen(self, node_id: int) -> float | None:
        """When the last heartbeat from ``node_id`` arrived (None if never)."""
        with self._lock:
            seen = self._seen.get(node_id)
            return seen[0] if seen else None

    def liveness(self, node_id: int) -> Liveness:
        """UNKNOWN/ALIVE/LOST of a watched node (UNKNOWN if not watched)."""
        with self._lock:
            watch = self._watches.get(node_id)
            return watch.liveness if watch else Liveness.UNKNOWN

    def seen_ids(self) -> list[int]:
        """Every node id a heartbeat or boot-up came from."""
        with self._lock:
            return sorted(self._seen)

    def lost_ids(self) -> list[int]:
        """The watched nodes currently lost."""
        with self._lock:
            return sorted(n for n, w in self._watches.items() if w.liveness is Liveness.LOST)
