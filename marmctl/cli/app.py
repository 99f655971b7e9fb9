"""The root ``marmctl`` command group and its global options.

Each command group lives in its own module under ``marmctl/cli/`` and is attached here.
"""

from __future__ import annotations

from pathlib import Path

import click

from marmctl.cli.chaos import chaos
from marmctl.cli.context import DEFAULT_PORT, CliContext
from marmctl.cli.eds import eds
from marmctl.cli.gui import gui
from marmctl.cli.link import ping, status
from marmctl.cli.monitor import monitor
from marmctl.cli.motion import brakes, leds, motors, move
from marmctl.cli.output_flags import OutputFlagsGroup
from marmctl.cli.plot import plot
from marmctl.cli.procedure import procedure
from marmctl.cli.record import record
from marmctl.cli.run import run
from marmctl.cli.sdo import sdo
from marmctl.cli.server import server
from marmctl.cli.shell import shell
from marmctl.cli.sim import sim
from marmctl.cli.slaves import slaves


@click.group(
    cls=OutputFlagsGroup,
    context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100},
)
@click.option("--host", envvar="MARM_HOST", default="127.0.0.1", show_default=True,
              help="Server address [env MARM_HOST].")
@click.option("--port", envvar="MARM_PORT", type=click.IntRange(1, 65535),
              default=DEFAULT_PORT, show_default=True, help="Server UDP port [env MARM_PORT].")
@click.option("--config", "config_path", envvar="MARM_CONFIG",
              type=click.Path(dir_okay=False, path_type=Path),
              help="Robot topology YAML (default configs/marm.yaml) [env MARM_CONFIG].")
@click.option("--timeout", "timeout_s", envvar="MARM_TIMEOUT", type=click.FloatRange(0.01),
              default=1.0, show_default=True,
              help="Seconds to wait for each reply (3 attempts) [env MARM_TIMEOUT].")
@click.option("--key-file", envvar="MARM_KEY_FILE",
              type=click.Path(dir_okay=False, exists=True, path_type=Path),
              help="Shared-key file for signed datagrams (or MARM_KEY) [env MARM_KEY_FILE].")
@click.option("--takeover", is_flag=True, envvar="MARM_TAKEOVER",
              help="Connect with TAKEOVER: take control from the client that controls the "
                   "robot now (granted only while its motors are not started; it is told "
                   "and disconnected) [env MARM_TAKEOVER].")
@click.option("-y", "--yes", is_flag=True, envvar="MARM_YES",
              help="Do not ask before commands that move a real robot or write to its "
                   "devices (needed off a terminal when the server is not the simulator) "
                   "[env MARM_YES].")
@click.option("-v", "--verbose", count=True, help="More log output (repeatable).")
@click.option("-q", "--quiet", is_flag=True, help="No progress output on stderr.")
@click.option("--json", "json_output", is_flag=True, envvar="MARM_JSON",
              help="Machine-readable JSON on stdout [env MARM_JSON].")
@click.option("--debug", is_flag=True, envvar="MARM_DEBUG",
              help="Show tracebacks for expected failures [env MARM_DEBUG].")
@click.version_option(package_name="marmctl")
@click.pass_context
def cli(
    ctx: click.Context,
    host: str,
    port: int,
    config_path: Path | None,
    timeout_s: float,
    key_file: Path | None,
    takeover: bool,
    yes: bool,
    verbose: int,
    quiet: bool,
    json_output: bool,
    debug: bool,
) -> None:
    """marmctl — drive, test and calibrate the MARM robot (or its simulator).

    Data goes to stdout, progress and errors to stderr. The output flags --json, -q,
    -v and --debug may also follow the subcommand (marmctl status --json).

    \b
    IDS: ids (11,12), ranges (11-16), arms (arm1..arm3: an arm's nodes),
         'base' (the nodes outside the arms: IMU, power board), 'all', node
         names (arm1_joint6), mixed (arm1,21-23); each command keeps the nodes
         of its class (motor commands: drives). NODE: one id or name.

    \b
    Exit codes (every command):
      0    ok
      1    error (configuration, I/O, internal); sdo diff/drift: something
           differs; eds check: errors found; procedure run: a step failed
      2    usage: a bad command line, or a bad value refused before anything
           was sent (ids, EDS names and limits, joint limits, NaN)
      3    timeout: no reply from the server (absent, another key), no
           telemetry
      4    NACK: the server refused the command (state, control, its checks)
           or the robot did not follow in time (drive not enabled, brake not
           confirmed, fault still there)
      5    SDO abort (0x05040000: the node did not answer the SDO)
      6    safety stop
      130  interrupted (after the safe stop)
      143  SIGTERM, 129 SIGHUP (after the same safe stop)
    """
    ctx.obj = CliContext(
        host=host,
        port=port,
        config_path=config_path,
        timeout_s=timeout_s,
        verbosity=-1 if quiet else verbose,
        json=json_output,
        debug=debug,
        key_file=key_file,
        takeover=takeover,
        yes=yes,
    )


cli.add_command(server)
cli.add_command(sim)
cli.add_command(ping)
cli.add_command(status)
cli.add_command(slaves)
cli.add_command(sdo)
cli.add_command(eds)
cli.add_command(motors)
cli.add_command(brakes)
cli.add_command(leds)
cli.add_command(move)
cli.add_command(shell)
cli.add_command(record)
cli.add_command(monitor)
cli.add_command(gui)
cli.add_command(plot)
cli.add_command(chaos)
cli.add_command(run)
cli.add_command(procedure)
