"""``marmctl record``: record every telemetry stream and safety event to MCAP or CSV."""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path
from types import FrameType
from typing import Any

import click

from marmctl.cli.context import CliContext
from marmctl.cli.exit_codes import ExitCode
from marmctl.cli.output import dump_json
from marmctl.cli.telemetry import warn_if_no_telemetry
from marmctl.control.telemetry import FIRST_TELEMETRY_WAIT_S


@click.command()
@click.option("-o", "--output", "output", required=True,
              type=click.Path(dir_okay=False, path_type=Path),
              help="The recording: .mcap (JSON + JSON Schema per stream) or .csv.")
@click.option("--duration", "duration_s", type=click.FloatRange(0.0, min_open=True),
              metavar="S", help="Stop after S seconds (default: until Ctrl-C).")
@click.option("--role", type=click.Choice(["observer", "controller"]), default="observer",
              show_default=True,
              help="Connect as an observer (streams only; needs a server that accepts "
                   "observers) or as the controller (takes the robot: nobody else can "
                   "command it while recording).")
@click.option("--period-ms", type=click.FloatRange(2.0, 4.44), default=2.0,
              show_default=True, help="The telemetry period asked for in CONNECT.")
@click.option("--queue-size", type=click.IntRange(1), default=8192, show_default=True,
              help="Samples buffered before new ones are dropped (a slow disk).")
@click.option("--force", is_flag=True, help="Overwrite an existing file.")
@click.pass_obj
def record(obj: CliContext, output: Path, duration_s: float | None, role: str,
           period_ms: float, queue_size: int, force: bool) -> None:
    """Record the telemetry streams (motor status, FT6, IMU, power, server status) and
    the safety events, with receive timestamps, until Ctrl-C or --duration.
    An observer gets the telemetry of an idle robot too (at most every 20 ms while
    nobody has described the slaves); when none arrives within a second, stderr says so.

    The recorder never slows down the client: if the disk cannot keep up, samples are
    dropped and counted (the summary shows them). The file is closed properly on Ctrl-C
    and SIGTERM; after a crash it is readable up to its last flush (0.5 s). Data (the
    summary) goes to stdout, progress to stderr. Exit code 0; 130 when --duration was
    given and Ctrl-C cut the recording short (the file is still complete).
    """
    from marmctl import client as client_module
    from marmctl.errors import CommandRejected
    from marmctl.protocol.messages import Status
    from marmctl.recording.writer import STREAMS, TelemetryRecorder

    if output.suffix.lower() not in (".mcap", ".csv"):
        raise click.BadParameter("the file must end in .mcap or .csv", param_hint="--output")
    if output.exists() and not force:
        raise click.BadParameter(f"{output} exists (use --force to overwrite)",
                                 param_hint="--output")
    obj = obj if obj is not None else CliContext()
    stop = threading.Event()
    interrupted = False

    def on_signal(signum: int, frame: FrameType | None) -> None:
        nonlocal interrupted
        interrupted = True
        stop.set()

    client = client_module.MarmClient(obj.host, obj.port, role=role,
                                      period_s=period_ms / 1e3, timeout_s=obj.timeout_s,
                                      client_name="marmctl-record")
    recorder = TelemetryRecorder(output, queue_size=queue_size, metadata={
        "server": f"{obj.host}:{obj.port}", "role": role, "period_s": repr(period_ms / 1e3),
        "recorder": "marmctl record"})
    recorder.attach(client)
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT,
                                                                   signal.SIGTERM)}
    started = time.monotonic()
    connected = False
    try:
        try:
            try:
                client.connect()
            except CommandRejected as exc:
                if role == "observer" and exc.status == Status.NOT_ALLOWED:
                    obj.progress("hint: this server does not accept observers; "
                                 "--role controller records as the controlling client")
                raise
            connected = True
            if role == "controller":
                client.retrieve_slave_info()  # starts the telemetry streams
            obj.progress(f"recording {obj.host}:{obj.port} to {output} as {role}"
                         + (f" for {duration_s:g} s" if duration_s else " (Ctrl-C stops)"))
            started = time.monotonic()  # the recording starts now that the streams flow
            deadline = None if duration_s is None else started + duration_s
            next_note = started + 1.0
            telemetry_checked = False
            while not stop.is_set():
                now = time.monotonic()
                if not telemetry_checked and (
                        now - started >= FIRST_TELEMETRY_WAIT_S
                        or (deadline is not None and now >= deadline)):
                    telemetry_checked = True
                    warn_if_no_telemetry(obj, client, "record")
                if deadline is not None and now >= deadline:
                    break
                wait = 0.1 if deadline is None else min(0.1, max(0.0, deadline - now))
                stop.wait(wait)
                if obj.verbosity > 0 and time.monotonic() >= next_note:
                    st = recorder.stats()
                    obj.progress(f"  {time.monotonic() - started:6.1f} s: "
                                 f"{st.total_written} written, {st.total_dropped} dropped")
                    next_note += 1.0
            elapsed = time.monotonic() - started
        finally:
            recorder.detach(client)
            try:
                client.stop_client()
            finally:
                stats = recorder.close()
                if not connected:  # nothing was recorded: leave no empty file behind
                    output.unlink(missing_ok=True)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    summary = {"output": str(output), "format": recorder.fmt, "role": role,
               "duration_s": round(elapsed, 3), **stats.as_dict()}
    if obj.json:
        click.echo(dump_json(summary))
    else:
        for spec in STREAMS:
            name = spec.name
            line = f"{name:14s} {stats.written[name]:8d} written"
            if stats.dropped[name]:
                line += f", {stats.dropped[name]} dropped"
            click.echo(line)
        click.echo(f"{output}: {stats.total_written} samples in {elapsed:.1f} s"
                   + (f", {stats.total_dropped} dropped" if stats.total_dropped else ""))
    if interrupted and duration_s is not None:
        raise SystemExit(int(ExitCode.INTERRUPTED))
