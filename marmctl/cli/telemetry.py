"""What a command checks before it shows telemetry: that the server answers, that every
motor it names reported, and it says so on stderr when none came at all."""

from __future__ import annotations

import time
from collections.abc import Iterable
from typing import TYPE_CHECKING

from marmctl.cli.connection import command_path, warn
from marmctl.cli.context import CliContext
from marmctl.control.ids import format_ids
from marmctl.control.telemetry import FIRST_TELEMETRY_WAIT_S, telemetry_age_s
from marmctl.errors import CommandTimeout, NotAliveError
from marmctl.protocol.messages import MessageType
from marmctl.protocol.states import ClientState

if TYPE_CHECKING:
    from marmctl.client import MarmClient
    from marmctl.protocol.messages import MotorStatusRecord

__all__ = ["NoTelemetry", "require_alive", "wait_for_motors", "warn_if_no_telemetry"]


class NoTelemetry(CommandTimeout):
    """Telemetry the command needs did not arrive in time (exit 3)."""

    def __init__(self, message: str, waited_s: float) -> None:
        super().__init__(MessageType.MOTOR_STATUS, 1, waited_s)
        self.args = (message,)


def warn_if_no_telemetry(obj: CliContext, client: MarmClient, command: str) -> bool:
    """Say on stderr that no motor telemetry arrived (the server state and what to
    check), instead of a command finishing silently with nothing; True if it warned."""
    if client.motor_status() is not None:
        return False
    status = client.server_status()
    state = status.state.name if status is not None else "unknown (no server status)"
    warn(obj, f"{command}: no telemetry arrived within {FIRST_TELEMETRY_WAIT_S:g} s "
              f"(server state {state}): the cyclic exchange may be stopped or no node "
              "answers (see `marmctl status` and `marmctl slaves`); a server older than "
              "this client streams telemetry only to a controller that described the "
              "slaves")
    return True


def require_alive(client: MarmClient) -> None:
    """Refuse to show data when the server is not answering: whatever telemetry the
    client still holds is history, not the robot's state.

    :raises NotAliveError: the client is NOT_ALIVE (no server status for 1.5 s).
    """
    if client.state == ClientState.NOT_ALIVE:
        age = telemetry_age_s(client)
        last = "" if age is None else f"; its last motor data is {age:.1f} s old"
        raise NotAliveError(f"{command_path()}: the server is not answering (no status "
                            f"for 1.5 s{last}); check that 'marmctl server' runs, then "
                            "`reconnect` in the shell")


def wait_for_motors(client: MarmClient, ids: Iterable[int], timeout_s: float = 2.0
                    ) -> dict[int, MotorStatusRecord]:
    """The latest status of every motor in ``ids``, waiting for telemetry if needed.

    :raises NotAliveError: the server is not answering (no status for 1.5 s): whatever
        telemetry the client still holds is history, not the robot's state.
    :raises NoTelemetry: some motor reported nothing within ``timeout_s``.
    """
    wanted = list(ids)
    end = time.monotonic() + timeout_s
    while True:
        require_alive(client)
        found = {i: s for i in wanted if (s := client.motor(i)) is not None}
        if len(found) == len(wanted):
            return found
        if time.monotonic() >= end:
            missing = [i for i in wanted if i not in found]
            why = ("is the node on the bus? see `marmctl slaves`" if found or
                   client.role.name != "OBSERVER" else
                   "another client controls the robot and the server streams telemetry "
                   "only once it has described the slaves (`slaves` in its session)")
            raise NoTelemetry(f"no motor status from {format_ids(missing)} within "
                              f"{timeout_s:.1f} s ({why})", timeout_s)
        time.sleep(0.01)
