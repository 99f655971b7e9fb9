"""What a procedure report measures besides its checks: the robot under test and the
link quality of each motion step.

* :func:`robot_identity` -- the report's opening section: the server's version and
  whether it runs the simulator (CONNECT reply), every node's 0x1018 identity (the
  slaves description), SHA-256 of the EDS files of the robot configuration and of the
  DCF files named by the caller, marmctl's version.
* :func:`link_quality` -- the reference stream of one motion step as the safety checks
  see it: the rolling-mean period's min/max (the server's window), the period p99,
  references sent and lost (the server's own counters before and after the step), the
  longest gap and its margin to the comm-break threshold.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from marmctl import __version__
from marmctl.client import MarmClient
from marmctl.config import RobotConfig
from marmctl.procedures.report import Measurement
from marmctl.protocol.messages import PERIOD_MAX_S, PERIOD_MIN_S, ServerStatus

__all__ = ["file_sha256", "link_quality", "robot_identity"]


def file_sha256(path: Path) -> str:
    """The SHA-256 of a file, hex (``"unreadable: ..."`` when it cannot be read)."""
    digest = hashlib.sha256()
    try:
        with path.open("rb") as f:
            for block in iter(lambda: f.read(1 << 16), b""):
                digest.update(block)
    except OSError as exc:
        return f"unreadable: {exc.strerror or exc}"
    return digest.hexdigest()


def robot_identity(client: MarmClient, robot: RobotConfig,
                   dcf_paths: Sequence[Path] = ()) -> dict[str, Any]:
    """The robot under test, as far as the client knows it now (the nodes once the
    slaves have been retrieved)."""
    out: dict[str, Any] = {"marmctl_version": __version__}
    info = client.server_info
    if info is not None:
        out["server_version"] = info.server_version
        out["simulator"] = info.simulator
        out["protocol_version"] = info.protocol_version
    desc = client.slaves
    if desc is not None:
        out["nodes"] = [{"node_id": s.node_id, "name": s.name, "device_class": s.device_class,
                         "vendor_id": s.vendor_id, "product_code": s.product_code,
                         "revision": s.revision, "serial_number": s.serial_number}
                        for s in desc.slaves]
        present = {s.node_id for s in desc.slaves}
        eds = sorted({n.eds_path for n in robot.nodes if n.node_id in present})
    else:
        eds = sorted({n.eds_path for n in robot.nodes})
    out["eds_sha256"] = {_shown(p): file_sha256(p) for p in eds}
    out["dcf_sha256"] = {_shown(p): file_sha256(p) for p in dcf_paths}
    return out


def _shown(path: Path) -> str:
    """A path relative to the working directory when it is below it."""
    try:
        return str(path.resolve().relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def link_quality(stats: Any, intervals_p99_s: float, before: ServerStatus | None,
                 after: ServerStatus | None, comm_break_threshold_s: float
                 ) -> tuple[dict[str, Any], list[Measurement]]:
    """The figures of one motion step's reference stream, and their measurements.

    :param stats: the stream's :class:`~marmctl.control.stream.StreamStats`.
    :param before: the server status just before the step (its reference counters).
    :param after: ... and just after it.
    :param comm_break_threshold_s: the comm break trips once a gap exceeds the period
        by this much (the robot configuration's).
    """
    period = float(stats.period_s)
    rolling_min_s = 1.0 / stats.rolling_max_hz if stats.rolling_max_hz > 0 else math.nan
    rolling_max_s = 1.0 / stats.rolling_min_hz if stats.rolling_min_hz > 0 else math.nan
    margin = period + comm_break_threshold_s - float(stats.max_gap_s)
    figures: dict[str, Any] = {
        "rolling_mean_period_min_s": rolling_min_s,
        "rolling_mean_period_max_s": rolling_max_s,
        "period_p99_s": intervals_p99_s,
        "refs_sent": int(stats.sent),
        "longest_gap_s": float(stats.max_gap_s),
        "comm_break_margin_s": margin,
    }
    ms = [Measurement.within("link.rolling_mean_period_min_s", rolling_min_s, "s",
                             PERIOD_MIN_S, PERIOD_MAX_S),
          Measurement.within("link.rolling_mean_period_max_s", rolling_max_s, "s",
                             PERIOD_MIN_S, PERIOD_MAX_S),
          Measurement("link.period_p99_s", intervals_p99_s, "s"),
          Measurement("link.refs_sent", int(stats.sent)),
          Measurement("link.longest_gap_s", float(stats.max_gap_s), "s"),
          Measurement.within("link.comm_break_margin_s", margin, "s", 0.0)]
    if stats.sent < 2:  # a stream of one reference has no period to judge
        ms = [m if m.name in ("link.refs_sent",) else Measurement(m.name, m.value, m.unit)
              for m in ms]
    if before is not None and after is not None:
        received = int(after.refs_received) - int(before.refs_received)
        rejected = int(after.refs_rejected) - int(before.refs_rejected)
        lost = max(0, int(stats.sent) - received - rejected)
        figures.update(refs_received=received, refs_rejected=rejected, refs_lost=lost)
        ms += [Measurement("link.refs_received", received),
               Measurement("link.refs_rejected", rejected),
               Measurement("link.refs_lost", lost)]
    return figures, ms
