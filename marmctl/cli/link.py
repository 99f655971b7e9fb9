"""``marmctl ping`` (round-trip statistics) and ``marmctl status`` (server state, safety
figures, counters)."""

from __future__ import annotations

import datetime
import math
import statistics
import time
from typing import Any

import click

from marmctl.cli.connection import open_client
from marmctl.cli.context import CliContext
from marmctl.cli.output import emit, print_table
from marmctl.cli.robot_config import load_dictionaries, robot_config
from marmctl.errors import CommandTimeout


def _stats_ms(samples_s: list[float]) -> dict[str, float | None]:
    if not samples_s:
        return {"min": None, "avg": None, "p50": None, "p99": None, "max": None,
                "stdev": None}
    ms = sorted(s * 1e3 for s in samples_s)
    p99 = ms[min(len(ms) - 1, math.ceil(0.99 * len(ms)) - 1)]
    return {"min": round(ms[0], 4), "avg": round(statistics.fmean(ms), 4),
            "p50": round(statistics.median(ms), 4), "p99": round(p99, 4),
            "max": round(ms[-1], 4),
            "stdev": round(statistics.pstdev(ms), 4) if len(ms) > 1 else 0.0}


@click.command()
@click.option("-n", "--count", type=click.IntRange(1, 100000), default=5, show_default=True,
              help="How many PINGs.")
@click.option("-i", "--interval", "interval_s", type=click.FloatRange(0.0, 60.0),
              default=0.05, show_default=True, help="Seconds between PINGs.")
@click.pass_obj
def ping(obj: CliContext, count: int, interval_s: float) -> None:
    """PING the server N times and print round-trip statistics (ms).

    A PING that gets no reply after every attempt counts as lost; the command fails
    (exit 3) only when every PING was lost.
    """
    samples: list[float] = []
    lost = 0
    with open_client(obj, describe=False, role="observer") as client:
        for k in range(count):
            try:
                rtt = client.ping()
                samples.append(rtt)
                if obj.verbosity >= 1:
                    obj.progress(f"seq {k + 1}: {rtt * 1e3:.3f} ms")
            except CommandTimeout:
                lost += 1
                obj.progress(f"seq {k + 1}: no reply")
            if k + 1 < count and interval_s > 0:
                time.sleep(interval_s)
    stats = _stats_ms(samples)
    doc: dict[str, Any] = {
        "server": f"{obj.host}:{obj.port}", "sent": count, "received": len(samples),
        "lost": lost, "rtt_ms": stats, "samples_ms": [round(s * 1e3, 4) for s in samples]}

    def render() -> None:
        obj.out.print(f"{obj.host}:{obj.port}: {count} sent, {len(samples)} received, "
                      f"{lost} lost", highlight=False)
        if samples:
            obj.out.print("rtt min/avg/p50/p99/max/stdev = " + "/".join(
                f"{stats[k]:.3f}" for k in ("min", "avg", "p50", "p99", "max", "stdev"))
                + " ms", highlight=False)

    emit(obj, doc, render)
    if not samples:
        from marmctl.protocol.messages import MessageType

        raise CommandTimeout(MessageType.PING, 3 * count, count * obj.timeout_s * 3)


def _safety_record(record: Any, asked_at: float) -> dict[str, Any]:
    """One of the server's last safety events as ``status`` shows it."""
    ev = record.event
    return {"cause": ev.cause.name, "action": ev.action.name, "node_id": ev.node_id,
            "arm": ev.arm, "motor_ids": list(ev.motor_ids),
            "detail": ev.detail, "age_s": round(record.age_s, 3),
            "time": datetime.datetime.fromtimestamp(asked_at - record.age_s).astimezone()
            .isoformat(timespec="milliseconds")}


def _flight_recorder_files(recent: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The flight-recorder files the last safety events name (one per file, oldest
    first): the server writes one on every trip (docs/safety.md)."""
    from marmctl.server.flight_recorder import flight_recorder_file

    files: dict[str, dict[str, Any]] = {}
    for ev in recent:
        name = flight_recorder_file(ev["detail"])
        if name is not None and name not in files:
            files[name] = {"file": name, "cause": ev["cause"], "time": ev["time"],
                           "age_s": ev["age_s"]}
    return list(files.values())


def _status_doc(obj: CliContext, client: Any) -> dict[str, Any]:
    status = client.get_server_status()
    asked_at = time.time()
    recent = [_safety_record(r, asked_at) for r in status.recent_safety_events]
    info = client.server_info
    doc: dict[str, Any] = {
        "server": f"{obj.host}:{obj.port}",
        "server_version": info.server_version if info is not None else None,
        "state": status.state.name,
        "client_state": client.state.name,
        "period_ms": round(status.period_s * 1e3, 4),
        "uptime_s": round(status.uptime_s, 3),
        "cycle": status.cycle,
        "safety": {
            "ref_period_mean_ms": round(status.ref_period_mean_s * 1e3, 4),
            "ref_rate_hz": (round(1.0 / status.ref_period_mean_s, 2)
                            if status.ref_period_mean_s > 0 else None),
            "allowed_period_ms": [2.0, 4.44],
            "ref_window": status.ref_window,
            "rate_violations": status.rate_violations,
            "comm_breaks": status.comm_breaks,
            "comm_gaps_absorbed": status.comm_gaps_absorbed,
            "refs_jump_refused": status.refs_jump_refused,
            "last_event": recent[-1] if recent else None,
            "recent_events": recent,
            "flight_recorder": _flight_recorder_files(recent),
        },
        "counters": {
            "refs_received": status.refs_received,
            "refs_rejected": status.refs_rejected,
            "overruns": status.overruns,
            "decode_errors": status.decode_errors,
            "rx_seq": status.rx_seq,
            "cycle_jitter_p99_ms": round(getattr(status, "cycle_jitter_p99_s", 0.0) * 1e3,
                                         4),
        },
        "client": {
            "rtt_ms": round(client.rtt_s * 1e3, 4) if client.rtt_s is not None else None,
            "send_errors": client.send_errors,
            "receive_drops": client.receive_drops,
        },
        "bus": _bus_load(obj, status.period_s),
    }
    return doc


def _bus_load(obj: CliContext, period_s: float) -> dict[str, Any] | None:
    """The bus load the topology (``--config``) needs at the server's period; None when
    the topology cannot be read here."""
    from marmctl.errors import MarmError
    from marmctl.master.bus_load import estimate_bus_load

    try:
        return estimate_bus_load(robot_config(obj), load_dictionaries(obj),
                                 period_s).as_dict()
    except (MarmError, ValueError, OSError):
        return None


def _bus_text(bus: dict[str, Any] | None) -> str:
    if bus is None:
        return "unknown (the topology cannot be read here)"
    kind = (f"CAN FD {bus['bitrate'] / 1e6:g}/{bus['data_bitrate'] / 1e6:g} Mbit/s"
            if bus["fd"] else f"classical CAN {bus['bitrate'] / 1e6:g} Mbit/s")
    text = (f"{bus['frames_per_s']:.0f} frames/s, {bus['bits_per_s'] / 1e6:.2f} Mbit/s "
            f"(worst-case stuffing) on {kind}: {bus['load_percent']:.0f} %")
    return text + ("" if bus["fits"] else " — does NOT fit")


def _event_text(event: dict[str, Any]) -> str:
    when = event["time"][11:23]  # HH:MM:SS.mmm of the ISO time
    return (f"{event['cause']} ({event['action']}) at {when}, {_age(event['age_s'])} ago: "
            f"{event['detail']}")


def _age(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.1f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


@click.command()
@click.pass_obj
def status(obj: CliContext) -> None:
    """Show the server state, its safety figures (reference rate, window, violations,
    comm breaks, gaps absorbed by the comm-break hold, first references refused for a
    jump), its last safety events (cause, time, detail: the server keeps the last 8,
    whoever was connected), the flight-recorder files of those trips (written on the
    server's machine), its counters, and the bus load the topology (--config) needs at
    the server's period: frames and bits per second (worst-case bit stuffing) against the
    configured bit rate (bus.bitrate, bus.data_bitrate)."""
    with open_client(obj, describe=False, role="observer") as client:
        doc = _status_doc(obj, client)

    def render() -> None:
        from rich.table import Table

        table = Table(title=f"server {doc['server']}", show_header=False)
        table.add_column("what", style="bold")
        table.add_column("value")
        safety, counters = doc["safety"], doc["counters"]
        rate = safety["ref_rate_hz"]
        rows = [
            ("state", doc["state"]),
            ("version", doc["server_version"] or "—"),
            ("period", f"{doc['period_ms']:.2f} ms"),
            ("uptime", f"{doc['uptime_s']:.1f} s"),
            ("cycle", str(doc["cycle"])),
            ("reference period (mean)",
             f"{safety['ref_period_mean_ms']:.3f} ms" + (f" ({rate:.1f} Hz)" if rate else "")
             + " — allowed 2.00-4.44 ms"),
            ("rolling window", f"{safety['ref_window']} samples"),
            ("rate violations", str(safety["rate_violations"])),
            ("comm breaks", str(safety["comm_breaks"])),
            ("comm gaps absorbed (hold)", str(safety["comm_gaps_absorbed"])),
            ("first references refused (jump)", str(safety["refs_jump_refused"])),
            ("last safety event", "none" if safety["last_event"] is None else
             _event_text(safety["last_event"])),
            *((f"  earlier ({k})", _event_text(ev)) for k, ev in enumerate(
                reversed(safety["recent_events"][:-1]), 1)),
            *(("flight recorder", f"{f['file']} ({f['cause']}, {_age(f['age_s'])} ago)")
              for f in reversed(safety["flight_recorder"])),
            ("references received", str(counters["refs_received"])),
            ("references rejected", str(counters["refs_rejected"])),
            ("cycle overruns", str(counters["overruns"])),
            ("cycle jitter p99", f"{counters['cycle_jitter_p99_ms']:.3f} ms"),
            ("decode errors", str(counters["decode_errors"])),
            ("bus load (topology)", _bus_text(doc["bus"])),
        ]
        for k, v in rows:
            table.add_row(k, v)
        print_table(obj, table)

    emit(obj, doc, render)
