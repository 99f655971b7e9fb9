"""Telemetry and CAN trace recording, and plots of recordings.

* :class:`TelemetryRecorder` writes the telemetry streams (motor status, FT6, IMU, power,
  server status, safety events) to MCAP (JSON with a JSON Schema per channel: Foxglove
  and the ``mcap`` library open it) or to one long-format CSV file; it never blocks the
  caller (a full queue drops and counts).
* :class:`CanTraceRecorder` writes the fieldbus frames in a python-can log format
  (``.blf``, ``.asc``, ``.log``) from a separate writer process.
* :func:`load_recording` reads a recording back (also a truncated one);
  :func:`plot_recording` draws position/reference tracking, torques, temperatures and the
  reference period with its rolling mean (the paper's figure 7).

``docs/recording.md`` describes the file layouts. Names are resolved on first use, so
importing this package does not import numpy, mcap or matplotlib.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from marmctl.errors import MarmError


class RecordingError(MarmError):
    """A recording cannot be written or read: an unknown format, a file that is not a
    recording, a writer (thread or process) that failed.

    (For the lead: to be drawn in the :mod:`marmctl.errors` tree as ``MarmError`` ->
    ``RecordingError``; it can move there unchanged.)
    """


if TYPE_CHECKING:
    from marmctl.recording.can_trace import CanTraceRecorder, CanTraceStats, read_can_trace
    from marmctl.recording.plots import plot_recording
    from marmctl.recording.reader import EventStream, Recording, RecordStream, load_recording
    from marmctl.recording.writer import (
        STREAMS,
        RecorderStats,
        TelemetryRecorder,
        wall_clock_ns,
    )

__all__ = [
    "STREAMS",
    "CanTraceRecorder",
    "CanTraceStats",
    "EventStream",
    "RecordStream",
    "RecorderStats",
    "Recording",
    "RecordingError",
    "TelemetryRecorder",
    "load_recording",
    "plot_recording",
    "read_can_trace",
    "wall_clock_ns",
]

_WHERE = {
    "CanTraceRecorder": "can_trace",
    "CanTraceStats": "can_trace",
    "read_can_trace": "can_trace",
    "plot_recording": "plots",
    "EventStream": "reader",
    "RecordStream": "reader",
    "Recording": "reader",
    "load_recording": "reader",
    "STREAMS": "writer",
    "RecorderStats": "writer",
    "TelemetryRecorder": "writer",
    "wall_clock_ns": "writer",
}


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
