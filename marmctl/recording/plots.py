"""Plots of a telemetry recording: tracking, torques, temperatures, reference period.

:func:`plot_recording` draws four panels over a common time axis (seconds from the start
of the recording):

1. **Position tracking** — link position (solid) and the position reference the drive
   accepted (``position_ref_fb_rad``, dashed) of each selected joint.
2. **Torque** — the joint torque sensor (solid) and the torque reference feedback (dotted,
   only when it is not zero throughout).
3. **Temperatures** — motor (solid) and drive board (dashed).
4. **Reference period** (the paper's figure 7) — the period between consecutive motor
   status messages as the recorder received them (thin), its rolling mean over
   ``window`` samples (thick, red), the server's own rolling mean of the reference
   inter-arrival time from SERVER_STATUS (``ref_period_mean_s``, black steps) and the
   allowed band 2.0–4.44 ms (shaded). When the server's status says that no reference
   arrived during the recording (an observer's recording of an idle robot), the panel
   says "no references" instead of plotting the telemetry's own intervals.

Safety events are vertical lines on every panel. Without ``show`` the figure is drawn with
matplotlib's Agg canvas (no display, no pyplot state) and written as PNG.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from marmctl.extras import require
from marmctl.protocol.messages import PERIOD_MAX_S, PERIOD_MIN_S
from marmctl.recording import RecordingError
from marmctl.recording.reader import Recording

__all__ = ["DEFAULT_MAX_JOINTS", "NO_REFERENCES", "interactive_available", "plot_recording",
           "references_sent", "rolling_mean"]

#: Without ``joints``, at most this many joints are drawn (the lowest ids).
DEFAULT_MAX_JOINTS = 6
_NON_INTERACTIVE = {"agg", "cairo", "pdf", "pgf", "ps", "svg", "template"}
#: What the reference-period panel says when the server received no reference.
NO_REFERENCES = ("no references: none were sent during this recording\n(the server's "
                 "reference count did not change)")


def rolling_mean(values: npt.NDArray[np.float64], window: int) -> npt.NDArray[np.float64]:
    """Trailing rolling mean; the first ``window - 1`` entries average what there is.

    :raises ValueError: ``window`` < 1.
    """
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    v = np.asarray(values, dtype=np.float64)
    c = np.concatenate(([0.0], np.cumsum(v)))
    idx = np.arange(1, len(v) + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)


def interactive_available() -> bool:
    """Whether a plot window can be opened (a GUI backend and, on Linux, a display)."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                 or os.environ.get("WAYLAND_DISPLAY")):
        return False
    try:
        import matplotlib.pyplot as plt
    except ImportError:  # the [plot] extra: plot_recording says which one
        return False
    return plt.get_backend().lower() not in _NON_INTERACTIVE


def _choose_joints(available: Sequence[int], joints: Sequence[int] | None) -> list[int]:
    if joints is None:
        return list(available[:DEFAULT_MAX_JOINTS])
    missing = [j for j in joints if j not in available]
    if missing:
        raise RecordingError(f"joint(s) {', '.join(map(str, missing))} not in the "
                             f"recording (it has {', '.join(map(str, available)) or 'none'})")
    return list(dict.fromkeys(joints))


def plot_recording(recording: Recording, joints: Sequence[int] | None = None,
                   out: Path | str | None = None, *, show: bool = False, window: int = 100,
                   title: str | None = None, dpi: int = 100) -> Path | None:
    """Draw a recording (see the module docstring for the panels).

    :param recording: from :func:`~marmctl.recording.reader.load_recording`.
    :param joints: the motor ids to draw (default: the first 6 present).
    :param out: the PNG to write; None: the recording's path with ``.png`` (unless
        ``show``).
    :param show: open an interactive window (blocks until it is closed); with ``out``
        too, the PNG is written first.
    :param window: the rolling-mean window of the period panel (the server's default).
    :param title: the figure title (default: the file name, span and sample counts).
    :param dpi: PNG resolution (the figure is 11 x 12 inches).
    :returns: the PNG written, or None (shown only).
    :raises RecordingError: no motor status to plot, a joint that is not recorded, or
        ``show`` without a display.
    :raises MissingExtraError: matplotlib is not installed (the ``[plot]`` extra).
    :raises OSError: the PNG cannot be written.
    """
    ms = recording.motor_status
    if len(ms) == 0:
        raise RecordingError(f"{recording.path}: no motor status recorded: nothing to plot")
    chosen = _choose_joints(ms.device_ids(), joints)
    require("matplotlib", "plotting a recording")
    if show and not interactive_available():
        raise RecordingError("no interactive display is available (write a PNG with -o)")
    if out is None and not show:
        out = recording.path.with_suffix(".png")

    if show:
        import matplotlib.pyplot as plt

        fig: Any = plt.figure(figsize=(11, 12), dpi=dpi)
    else:
        from matplotlib.figure import Figure

        fig = Figure(figsize=(11, 12), dpi=dpi)
    _draw(fig, recording, chosen, window, title)
    path = None
    if out is not None:
        path = Path(out)
        fig.savefig(path, dpi=dpi, format="png")
    if show:
        plt.show()
        plt.close(fig)
    return path


def references_sent(recording: Recording) -> bool | None:
    """Whether the server received references during the recording: from its
    SERVER_STATUS (``refs_received`` grew, or a reference-period mean was reported);
    ``None`` when the recording holds no server status to tell."""
    ss = recording.server_status
    if len(ss) == 0:
        return None
    received = ss.column("refs_received").astype(np.float64)
    mean_s = ss.column("ref_period_mean_s").astype(np.float64)
    return bool(received.max() > received.min() or (mean_s > 0).any())


def _draw_period(ax: Any, rec: Recording, seconds: Any, window: int) -> None:
    """The reference-period panel; "no references" when none were sent (the intervals
    of the telemetry would be the server's status period, not a reference period)."""
    ms = rec.motor_status
    lo_ms, hi_ms = PERIOD_MIN_S * 1e3, PERIOD_MAX_S * 1e3
    ax.axhspan(lo_ms, hi_ms, color="tab:green", alpha=0.12,
               label=f"allowed {lo_ms:.1f}–{hi_ms:.2f} ms")
    ax.axhline(lo_ms, color="tab:green", lw=0.6)
    ax.axhline(hi_ms, color="tab:green", lw=0.6)
    ax.set_ylabel("period [ms]")
    ax.set_xlabel("time [s]")
    ax.set_title("reference period, its rolling mean and the allowed band (paper fig. 7)",
                 fontsize=9, loc="left")
    peaks = [hi_ms * 1.3]
    if references_sent(rec) is False:
        ax.text(0.5, 0.5, NO_REFERENCES, transform=ax.transAxes, ha="center",
                va="center", fontsize=10, color="dimgray")
        ax.set_ylim(0, max(peaks))
        ax.legend(fontsize=8, loc="upper left")
        return
    if len(ms) > 1:
        x = seconds(ms.log_time_ns[1:])
        d_ms = np.diff(ms.log_time_ns).astype(np.float64) * 1e-6
        ax.plot(x, d_ms, color="tab:blue", lw=0.5, alpha=0.7,
                label="period between motor status messages")
        ax.plot(x, rolling_mean(d_ms, window), color="tab:red", lw=1.6,
                label=f"rolling mean ({window})")
        peaks.append(float(np.percentile(d_ms, 99.5)) * 1.15)
    ss = rec.server_status
    if len(ss):
        mean_s = ss.column("ref_period_mean_s").astype(np.float64)
        has = mean_s > 0
        if has.any():
            ax.step(seconds(ss.log_time_ns[has]), mean_s[has] * 1e3, where="post",
                    color="black", lw=1.0, label="server: rolling mean of the reference period")
    ax.set_ylim(0, max(peaks))
    ax.legend(fontsize=8, loc="upper left")


def _draw(fig: Any, rec: Recording, joints: list[int], window: int,
          title: str | None) -> None:
    ms = rec.motor_status
    t0 = rec.start_ns or int(ms.log_time_ns[0])

    def seconds(t_ns: npt.NDArray[np.int64]) -> npt.NDArray[np.float64]:
        return (t_ns - t0).astype(np.float64) * 1e-9

    axes = fig.subplots(4, 1, sharex=True, gridspec_kw={"height_ratios": [3, 2, 2, 2]})
    ax_pos, ax_tor, ax_temp, ax_per = axes
    colors = [f"C{i % 10}" for i in range(len(joints))]
    for j, color in zip(joints, colors, strict=True):
        t, q = ms.series("link_position_rad", j)
        _, q_ref = ms.series("position_ref_fb_rad", j)
        x = seconds(t)
        ax_pos.plot(x, q, color=color, lw=1.2, label=f"{j}")
        ax_pos.plot(x, q_ref, color=color, lw=1.0, ls="--")
        _, tau = ms.series("torque_Nm", j)
        _, tau_ref = ms.series("torque_ref_fb_Nm", j)
        ax_tor.plot(x, tau, color=color, lw=1.0)
        if np.nanmax(np.abs(tau_ref), initial=0.0) > 0:
            ax_tor.plot(x, tau_ref, color=color, lw=0.8, ls=":")
        _, temp_m = ms.series("motor_temperature_degC", j)
        _, temp_b = ms.series("board_temperature_degC", j)
        ax_temp.plot(x, temp_m, color=color, lw=1.0)
        ax_temp.plot(x, temp_b, color=color, lw=0.8, ls="--")
    ax_pos.set_ylabel("position [rad]")
    ax_pos.set_title("position (solid) and accepted reference (dashed)", fontsize=9,
                     loc="left")
    ax_pos.legend(title="joint", fontsize=8, title_fontsize=8, ncol=min(len(joints), 9),
                  loc="upper right")
    ax_tor.set_ylabel("torque [Nm]")
    ax_tor.set_title("joint torque (dotted: torque reference)", fontsize=9, loc="left")
    ax_temp.set_ylabel("temperature [°C]")
    ax_temp.set_title("motor (solid) and board (dashed) temperature", fontsize=9, loc="left")

    # -- the reference period (figure 7) --
    _draw_period(ax_per, rec, seconds, window)

    ev = rec.safety_events
    for i, body in enumerate(ev.bodies):
        xe = float(seconds(ev.log_time_ns[i:i + 1])[0])
        for ax in axes:
            ax.axvline(xe, color="tab:orange", lw=1.0, ls="-.")
        ax_per.annotate(body.cause.name, (xe, ax_per.get_ylim()[1]), fontsize=7,
                        rotation=90, va="top", ha="right", color="tab:orange")
    for ax in axes:
        ax.grid(True, alpha=0.3)

    if title is None:
        span = (float(ms.log_time_ns[-1] - ms.log_time_ns[0]) * 1e-9) if len(ms) > 1 else 0.0
        title = (f"{rec.path.name}: {span:.1f} s, {len(ms)} motor status samples, "
                 f"joints {', '.join(map(str, joints))}")
        stats = rec.stats
        if stats and sum(stats.get("dropped", {}).values()):
            title += f" ({sum(stats['dropped'].values())} samples dropped)"
        if not rec.complete:
            title += " [incomplete file]"
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
