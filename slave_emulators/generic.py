"""A CANopen device emulated from its EDS alone (the topology's ``generic`` class).

What any CiA 301 slave does, with nothing of a MARM device: the object dictionary with
the EDS defaults and access rights (``$NODEID`` resolved, CompactSubObj arrays in full),
SDO expedited and segmented transfers with the CiA abort codes, NMT, boot-up and the
producer heartbeat at its 0x1017, 0x1010/0x1011 store and restore when the EDS has them,
and its TPDOs on SYNC as the EDS maps them. A vendor's drive or sensor can stand next to
the emulated MARM nodes, or on a bus of its own, with its EDS as the only description.
"""

from __future__ import annotations

from .slave import Slave

__all__ = ["GenericSlave"]


class GenericSlave(Slave):
    """A node of class ``generic``: the :class:`Slave` base behaviour, no application."""

    device_class = "generic"
