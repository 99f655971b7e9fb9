"""Moved to :mod:`marmctl.od` (one object-dictionary layer below master, calibration and
CLI): this module re-exports the names the master's callers used.

``DataType`` is in :mod:`marmctl.od.tables`; ``EdsDictionary``, ``ObjectEntry``,
``ObjectAddress``, ``PdoMapEntry``, ``load_eds`` and ``parse_address`` in
:mod:`marmctl.od.dictionary`; ``to_python``, ``encode`` and ``decode`` in
:mod:`marmctl.od.values`.
"""

from __future__ import annotations

from marmctl.od.dictionary import (
    EdsDictionary,
    ObjectAddress,
    ObjectEntry,
    PdoMapEntry,
    load_eds,
    parse_address,
)
from marmctl.od.tables import DataType
from marmctl.od.values import decode, encode, to_python

__all__ = [
    "DataType",
    "EdsDictionary",
    "ObjectAddress",
    "ObjectEntry",
    "PdoMapEntry",
    "decode",
    "encode",
    "load_eds",
    "parse_address",
    "to_python",
]
