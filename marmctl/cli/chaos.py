"""``marmctl chaos``: a fault-injection UDP proxy between a client and a server."""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import click

from marmctl.chaos import PROFILES, ChaosProfile, ChaosProxy
from marmctl.cli.context import CliContext
from marmctl.cli.output import dump_json


def _host_port(value: str, param: str, *, port_only_ok: bool) -> tuple[str, int]:
    host, sep, port = value.rpartition(":")
    if not sep:
        if not port_only_ok:
            raise click.BadParameter(f"expected HOST:PORT, got {value!r}", param_hint=param)
        host, port = "127.0.0.1", value
    try:
        number = int(port)
    except ValueError:
        raise click.BadParameter(f"bad port in {value!r}", param_hint=param) from None
    if not 0 <= number <= 65535 or (not port_only_ok and number == 0):
        raise click.BadParameter(f"port out of range in {value!r}", param_hint=param)
    return host or "127.0.0.1", number


_PROB = click.FloatRange(0.0, 1.0)
_MS = click.FloatRange(0.0, 60_000.0)


@click.command()
@click.option("--listen", required=True, metavar="[HOST:]PORT",
              help="Where clients send to (port 0: any free port; host default 127.0.0.1).")
@click.option("--upstream", required=True, metavar="HOST:PORT", help="The server's address.")
@click.option("--profile", "profile_name", type=click.Choice(sorted(PROFILES)),
              default="clean", show_default=True, help="Named fault profile.")
@click.option("--direction", type=click.Choice(["both", "up", "down"]), default="both",
              show_default=True,
              help="Where the profile applies (up: client→server); the other way is clean.")
@click.option("--loss", type=_PROB, help="Random loss probability (overrides the profile).")
@click.option("--burst-enter", type=_PROB, help="Gilbert–Elliott good→bad probability.")
@click.option("--burst-exit", type=_PROB, help="Gilbert–Elliott bad→good probability.")
@click.option("--delay-ms", type=_MS, help="Fixed one-way delay.")
@click.option("--jitter-ms", type=_MS, help="Extra delay: uniform 0..J (or half-normal).")
@click.option("--jitter-dist", type=click.Choice(["uniform", "normal"]),
              help="Jitter distribution.")
@click.option("--duplicate", type=_PROB, help="Duplication probability.")
@click.option("--reorder", type=_PROB, help="Probability of holding a datagram back.")
@click.option("--reorder-ms", type=_MS, help="How long a held-back datagram waits.")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Random seed (same seed, same fates).")
@click.option("--duration-s", type=click.FloatRange(0.0, min_open=True),
              help="Stop after this long (default: run until Ctrl-C).")
@click.option("--report-s", type=click.FloatRange(0.0), default=0.0,
              help="Print the counters on stderr every S seconds (0: only at the end).")
@click.pass_context
def chaos(ctx: click.Context, listen: str, upstream: str, profile_name: str, direction: str,
          loss: float | None, burst_enter: float | None, burst_exit: float | None,
          delay_ms: float | None, jitter_ms: float | None, jitter_dist: str | None,
          duplicate: float | None, reorder: float | None, reorder_ms: float | None,
          seed: int, duration_s: float | None, report_s: float) -> None:
    """Run a UDP proxy that loses, delays, jitters, duplicates and reorders datagrams.

    Point the client at --listen instead of the server; the proxy forwards to
    --upstream and back. Profiles: clean, lossy5 (5 % loss, 1 ms jitter), loss20,
    bursty (Gilbert–Elliott bursts of ~4), wan (5 ms delay, 2 ms jitter); the other
    options override single fields. Ctrl-C stops it and prints the counters per
    direction (stdout; --json for JSON).
    """
    obj = ctx.find_object(CliContext) or CliContext()
    listen_addr = _host_port(listen, "--listen", port_only_ok=True)
    upstream_addr = _host_port(upstream, "--upstream", port_only_ok=False)
    changes: dict[str, Any] = {
        k: v for k, v in {
            "loss": loss, "burst_enter": burst_enter, "burst_exit": burst_exit,
            "delay_s": None if delay_ms is None else delay_ms / 1e3,
            "jitter_s": None if jitter_ms is None else jitter_ms / 1e3,
            "jitter_dist": jitter_dist, "duplicate": duplicate, "reorder": reorder,
            "reorder_s": None if reorder_ms is None else reorder_ms / 1e3,
        }.items() if v is not None}
    try:
        profile = PROFILES[profile_name].with_changes(**changes)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    clean = ChaosProfile()
    up = profile if direction in ("both", "up") else clean
    down = profile if direction in ("both", "down") else clean
    proxy = ChaosProxy(upstream_addr, up, listen=listen_addr, profile_down=down, seed=seed)
    host, port = proxy.address
    obj.progress(f"chaos: {host}:{port} → {upstream_addr[0]}:{upstream_addr[1]}, "
                 f"{profile_name} ({profile.describe()}), direction {direction}; "
                 + ("Ctrl-C stops" if duration_s is None else f"for {duration_s:g} s"))
    started = time.monotonic()
    next_report = started + report_s if report_s > 0 else float("inf")
    end = started + duration_s if duration_s is not None else float("inf")
    proxy.start()
    try:
        while True:
            now = time.monotonic()
            if now >= end:
                break
            if now >= next_report:
                next_report = now + report_s
                obj.progress(_one_line(proxy.counters()))
            time.sleep(max(0.0, min(0.1, end - now, next_report - now)))
    except KeyboardInterrupt:
        obj.progress("chaos: interrupted")
    finally:
        proxy.stop()
    counters = proxy.counters()
    doc = {"listen": f"{host}:{port}", "upstream": f"{upstream_addr[0]}:{upstream_addr[1]}",
           "profile_name": profile_name, "profile": dataclasses.asdict(profile),
           "direction": direction, "seed": seed,
           "seconds": round(time.monotonic() - started, 3), "counters": counters}
    if obj.json:
        click.echo(dump_json(doc))
    else:
        _print_table(obj, counters)


def _one_line(counters: dict[str, object]) -> str:
    parts = []
    for d in ("up", "down"):
        c = counters[d]
        assert isinstance(c, dict)
        parts.append(f"{d}: {c['offered']} in, {c['sent']} out, {c['dropped']} dropped, "
                     f"{c['duplicated']} dup, {c['held_back']} held")
    return "chaos: " + "; ".join(parts)


def _print_table(obj: CliContext, counters: dict[str, object]) -> None:
    from rich.table import Table

    up, down = counters["up"], counters["down"]
    assert isinstance(up, dict) and isinstance(down, dict)
    table = Table(title="chaos proxy counters")
    table.add_column("counter")
    table.add_column("client → server", justify="right")
    table.add_column("server → client", justify="right")
    for key in up:
        table.add_row(key, str(up[key]), str(down[key]))
    obj.out.print(table)
    obj.out.print(f"clients: {counters['clients']}", highlight=False)
