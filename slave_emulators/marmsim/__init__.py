"""marmsim: a simulated CAN (FD) bus shared across processes through a small TCP hub.

- :class:`Hub` relays batches of frames between participants (TCP peers and in-process
  :meth:`Hub.local_bus` buses), with bounded per-peer queues so a slow listener only
  loses its own frames.
- :class:`MarmSimBus` is the python-can interface ``marmsim``:
  ``can.Bus(interface="marmsim", channel="127.0.0.1:29536", fd=True)``.
- :mod:`.wire` documents and implements the byte format.

Run a standalone hub with ``python -m slave_emulators.marmsim --port 29536``.
"""

from .bus import MarmSimBus
from .hub import DEFAULT_PORT, Hub, HubLocalBus, PeerStats
from .wire import PROTOCOL_VERSION, WireError

__all__ = [
    "DEFAULT_PORT",
    "PROTOCOL_VERSION",
    "Hub",
    "HubLocalBus",
    "MarmSimBus",
    "PeerStats",
    "WireError",
]
