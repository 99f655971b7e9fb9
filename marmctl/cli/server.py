"""``marmctl server``: the MARM UDP server on the CANopen master (or a whole simulated
robot in one process with ``--sim``)."""

from __future__ import annotations

import dataclasses
import gc
import logging
import signal
import sys
import threading
from pathlib import Path
from types import FrameType

import click

from marmctl.cli.context import CliContext
from marmctl.config import SafetyScope, load_robot_config
from marmctl.extras import require_simulator
from marmctl.protocol.messages import DEFAULT_PORT
from marmctl.scheduling import name_os_thread
from marmctl.server.log_format import configure_server_logging

#: ``sys.setswitchinterval`` of ``marmctl server``: a datagram that arrives while the
#: cyclic thread holds the interpreter lock waits at most about this long. Measured with
#: ``bench/bench_link.py`` on 2 cores: ping p99 ~1.3 ms -> ~0.85 ms (``--sim``) and ~0.7
#: -> ~0.5 ms (emulator elsewhere) from 0.5 ms to 0.1 ms, server CPU and jitter unchanged.
SERVER_SWITCH_INTERVAL_S = 0.0001


def _configure_logging(verbosity: int) -> None:
    level = (logging.ERROR if verbosity < 0 else logging.WARNING if verbosity == 0
             else logging.INFO if verbosity == 1 else logging.DEBUG)
    configure_server_logging(level)


@click.command()
@click.option("--config", "config_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Robot topology YAML (default: the global --config, MARM_CONFIG or "
                   "configs/marm.yaml).")
@click.option("--bind", default="127.0.0.1", show_default=True,
              help="UDP address to listen on (loopback only by default).")
@click.option("--port", type=click.IntRange(0, 65535), default=DEFAULT_PORT,
              show_default=True, help="UDP port (0 = any free port).")
@click.option("--bus", "bus_spec", metavar="INTERFACE[:CHANNEL]",
              help="Fieldbus: virtual[:NAME], marmsim:HOST:PORT (a `marmctl sim`), "
                   "socketcan:can0, pcan:PCAN_USBBUS1, ... (default: the config's bus).")
@click.option("--rolling-window", type=click.IntRange(2, 100000),
              help="Samples of the reference-rate rolling mean [default: the config's "
                   "safety.rolling_window, 100].")
@click.option("--comm-break-ms", type=click.FloatRange(0.1, 10000.0),
              help="Comm break: no reference for the period plus this long [default: "
                   "safety.comm_break_threshold_ms, 10].")
@click.option("--comm-break-hold-periods", type=click.IntRange(0, 100000),
              help="Comm-break ladder, stage 1: hold the last reference up to N periods; "
                   "references resuming within the hold absorb the gap (counted, no trip) "
                   "[default: safety.comm_break_hold_periods, 0 = no hold].")
@click.option("--comm-break-stop-ms", type=click.FloatRange(0.0, 10000.0),
              help="Comm-break ladder, stage 2: bring the drives to rest at their measured "
                   "position over this long (velocity ramped to zero), then brakes + idle "
                   "[default: safety.comm_break_controlled_stop_ms, 0 = none: the paper].")
@click.option("--first-ref-max-jump-rad", type=click.FloatRange(0.0, 10.0),
              help="After START_MOTORS, refuse a first position reference farther than "
                   "this from the measured position [default: "
                   "safety.first_ref_max_jump_rad, 0.1; 0 = no check].")
@click.option("--safety-scope", type=click.Choice(["robot", "arm"]),
              help="What a node lost, an EMCY or a drive fault stops: every arm, or only "
                   "the node's arm (the others keep their controller; base nodes, rate "
                   "and comm-break trips stop the robot) [default: safety.scope, robot].")
@click.option("--status-period-ms", type=click.FloatRange(10.0, 1000.0), default=100.0,
              show_default=True, help="Server status (heartbeat) period.")
@click.option("--client-silence-ms", type=click.FloatRange(0.0, 600000.0), default=1000.0,
              show_default=True,
              help="While motors run, a controller silent this long is lost (safe stop); "
                   "0 disables.")
@click.option("--allow-quit", is_flag=True, help="Accept QUIT_SERVER from the client.")
@click.option("--takeover/--no-takeover", "allow_takeover", default=True, show_default=True,
              help="Grant TAKEOVER: another client may replace the controller while the "
                   "motors are not started (the previous one is told and disconnected; "
                   "every takeover is logged). --no-takeover refuses it (NOT_ALLOWED).")
@click.option("--sim", is_flag=True,
              help="Embed the emulated MARM (lockstep physics, real time): one process is "
                   "a complete robot.")
@click.option("--can-trace", "can_trace", metavar="FILE.blf|.asc|.log",
              type=click.Path(dir_okay=False, writable=True, path_type=Path),
              help="Write every CAN frame the master sends and receives (SYNC, PDOs, SDO, "
                   "NMT, heartbeats, EMCY) to a python-can log, without ever blocking the "
                   "cyclic loop.")
@click.option("--report-real-bus", "report_real_bus", is_flag=True,
              help="Tell clients this is a real robot even on the simulator (CONNECT "
                   "reply; fault injection refused): to test confirmations and refusals.")
@click.option("--flight-recorder-s", "flight_recorder_s", type=click.FloatRange(0.0, 600.0),
              default=None, metavar="S",
              help="Seconds of references, telemetry and bus frames kept in memory and "
                   "written to an MCAP file on every safety trip; 0: off [default: "
                   "$MARM_FLIGHT_RECORDER_S, else safety.flight_recorder_s of the "
                   "config, 10].")
@click.option("--flight-recorder-dir", "flight_recorder_dir",
              type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Where the flight recorder writes [default: safety.flight_recorder_dir "
                   "of the config, else $XDG_STATE_HOME/marmctl/flight-recorder].")
@click.pass_obj
def server(obj: CliContext, config_path: Path | None, bind: str, port: int,
           bus_spec: str | None, rolling_window: int | None, comm_break_ms: float | None,
           comm_break_hold_periods: int | None, comm_break_stop_ms: float | None,
           first_ref_max_jump_rad: float | None, safety_scope: str | None,
           status_period_ms: float,
           client_silence_ms: float, allow_quit: bool, allow_takeover: bool,
           sim: bool, can_trace: Path | None, report_real_bus: bool,
           flight_recorder_s: float | None, flight_recorder_dir: Path | None) -> None:
    """Run the MARM server: UDP + msgpack protocol, CANopen master, safety checks.

    Two processes, as the paper's server: this one (the UDP link, the session, the
    command queue, the telemetry) and the realtime process it starts (the CANopen master,
    the cyclic loop, every safety check; its pid is on the ready line). If the realtime
    process dies, the drives stop by their heartbeat consumers and this command exits 1;
    if this one dies, the realtime process stops the robot as for a comm break and exits.

    The cyclic loop (SYNC -> TPDOs -> safety -> RPDOs -> telemetry) runs at the client's
    period. Safety: a rolling mean of the reference period outside 2.0-4.44 ms (once the
    window is full; with a slack, 1.91-4.53 ms at 100: docs/safety.md), a comm break, a
    lost node or a drive fault engage the brakes, idle the drives and stop the motors;
    nothing resumes by itself (START_MOTORS again). A comm break can first hold the last
    reference and then stop the drives in a controlled way (--comm-break-hold-periods,
    --comm-break-stop-ms; the safety section of the config
    sets the defaults, docs/safety.md has the stages and their timings). Quiet by default; -v logs
    requests and the mean reference period (figure 8 of the paper), -vv every reference.
    Ctrl-C or SIGTERM stops the motors safely and exits. With a shared key (the global
    --key-file, MARM_KEY_FILE or MARM_KEY) every datagram is signed and verified.
    --can-trace keeps the bus traffic for the usual CAN tools (python-can's reader,
    Vector's .blf/.asc, can-utils' .log). The flight recorder writes the last 10 s before
    every safety trip to an MCAP file; the SAFETY_EVENT, the log and `marmctl status`
    name it.
    """
    from marmctl.server.core import MarmServer, bus_config_from_spec

    _configure_logging(obj.verbosity if obj is not None else 0)
    path = config_path or (obj.config_path if obj is not None else None)
    config = load_robot_config(path)
    if sim and bus_spec is not None:
        raise click.UsageError("--sim embeds its own bus; do not combine it with --bus")
    if sim:
        require_simulator("marmctl server --sim")
    if can_trace is not None:
        from marmctl.recording.can_trace import check_trace_path

        try:
            check_trace_path(can_trace)
        except ValueError as exc:
            raise click.BadParameter(str(exc), param_hint="--can-trace") from None
    if bus_spec is not None:
        config = dataclasses.replace(config, bus=bus_config_from_spec(bus_spec, config.bus))
    if safety_scope is not None:
        config = dataclasses.replace(config, safety=dataclasses.replace(
            config.safety, scope=SafetyScope(safety_scope)))
    from marmctl.protocol.auth import HmacAuthenticator, load_key

    key = load_key(obj.key_file if obj is not None else None)  # --key-file / MARM_KEY
    srv = MarmServer(config, bind=bind, port=port, rolling_window=rolling_window,
                     comm_break_threshold_s=None if comm_break_ms is None
                     else comm_break_ms / 1e3,
                     comm_break_hold_periods=comm_break_hold_periods,
                     comm_break_controlled_stop_s=None if comm_break_stop_ms is None
                     else comm_break_stop_ms / 1e3,
                     first_ref_max_jump_rad=first_ref_max_jump_rad, allow_quit=allow_quit,
                     allow_takeover=allow_takeover,
                     sim=sim, status_period_s=status_period_ms / 1e3,
                     client_silence_s=client_silence_ms / 1e3,
                     authenticator=HmacAuthenticator(key) if key is not None else None,
                     switch_interval_s=SERVER_SWITCH_INTERVAL_S, can_trace=can_trace,
                     report_real_bus=report_real_bus, flight_recorder_s=flight_recorder_s,
                     flight_recorder_dir=flight_recorder_dir, realtime_half="process")
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        name_os_thread("marm-server")  # the link process's name in ps and top
        srv.start()
        # the long-lived heap (EDS dictionaries, the model, compiled codecs) leaves the
        # collector's scans: a full collection of it pauses every thread for milliseconds
        gc.freeze()
        host, bound = srv.address
        what = f"sim: {len(srv.present)} nodes" if sim else (
            f"bus {config.bus.interface}:{config.bus.channel}: {len(srv.present)} nodes")
        click.echo(f"marmctl server listening on udp://{host}:{bound} ({what}; realtime "
                   f"process {srv.realtime_pid})", err=True)
        if not srv.policy.is_paper:
            click.echo(f"comm-break ladder: {srv.policy.describe(0.002)} (at 500 Hz)",
                       err=True)
        srv.serve_forever(stop)
    finally:
        srv.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        trace = srv.can_trace_stats
        if trace is not None:
            problem = f"; {trace.error}" if trace.error else ""
            click.echo(f"CAN trace {can_trace}: {trace.written} frames ({trace.received} "
                       f"received, {trace.sent} sent, {trace.dropped} dropped){problem}",
                       err=True)
    if srv.failure is not None:
        click.echo(f"marmctl server: {srv.failure}: the drives stop by their heartbeat "
                   "consumers; exiting", err=True)
        sys.exit(1)
