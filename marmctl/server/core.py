"""The MARM server, as one object: the link half and the realtime half together.

The server is two halves (docs/protocol.md, "The server's two processes"):

* :mod:`marmctl.server.link` — :class:`MarmServer`: the UDP socket, the datagram gate,
  the protocol session, authentication, the command queue and the telemetry streams;
* :mod:`marmctl.server.realtime` — :class:`~marmctl.server.realtime.RealtimeCore`: the
  CANopen master, the cyclic exchange, the process image, the robot bridge, the command
  worker, the flight recorder and every safety reaction;
* between them :mod:`marmctl.server.shared_image` (references, the link's state and the
  telemetry in shared memory, seqlocked numpy records) and :mod:`marmctl.server.ipc`
  (commands, results and safety events through a pipe).

``MarmServer(..., realtime_half="process")`` (``marmctl server``) runs the realtime half in
a process of its own; the default ``"thread"`` keeps it in a thread of the caller's
process behind the same interfaces (tests with python-can's in-process virtual bus).
This module keeps the names that callers import from ``marmctl.server.core``.
"""

from __future__ import annotations

from marmctl.server.link import MarmServer, _clock_offset, bus_config_from_spec, server_version
from marmctl.server.realtime import RealtimeCore, _Rejoin, apply_fault

__all__ = ["MarmServer", "RealtimeCore", "apply_fault", "bus_config_from_spec",
           "server_version"]

_ = (_clock_offset, _Rejoin)  # imported from here by tests
