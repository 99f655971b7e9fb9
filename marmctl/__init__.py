"""marmctl: client/server control of the MARM multi-arm robot over UDP + msgpack.

The public API for applications::

    from marmctl import MarmClient, ControlMode, RefFlag, Rate

    with MarmClient("127.0.0.1") as client:
        client.connect()
        client.retrieve_slave_info()
        ...

Everything named in ``__all__`` is importable from here. The names are resolved on first
use (PEP 562), so ``import marmctl`` (and the CLI's start-up) stays cheap and no
submodule import cycle can start here.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from marmctl.client import MarmClient, Rate, Telemetry
    from marmctl.errors import (
        CommandError,
        CommandRejected,
        CommandTimeout,
        ConfigError,
        IllegalTransition,
        MarmError,
        MessageError,
        NotAliveError,
        ProtocolError,
        RemoteProtocolError,
        SafetyStop,
        SdoAbortError,
    )
    from marmctl.protocol.messages import (
        BrakeStatus,
        ControlMode,
        MessageType,
        MotorGains,
        MotorRef,
        MotorStart,
        RefFlag,
        Status,
    )
    from marmctl.protocol.states import ClientState, ServerState

__version__ = "0.1.0"

#: public name -> the module that defines it
_EXPORTS: dict[str, str] = {
    "MarmClient": "marmctl.client",
    "Rate": "marmctl.client",
    "Telemetry": "marmctl.client",
    "BrakeStatus": "marmctl.protocol.messages",
    "ControlMode": "marmctl.protocol.messages",
    "MessageType": "marmctl.protocol.messages",
    "MotorGains": "marmctl.protocol.messages",
    "MotorRef": "marmctl.protocol.messages",
    "MotorStart": "marmctl.protocol.messages",
    "RefFlag": "marmctl.protocol.messages",
    "Status": "marmctl.protocol.messages",
    "ClientState": "marmctl.protocol.states",
    "ServerState": "marmctl.protocol.states",
    "CommandError": "marmctl.errors",
    "CommandRejected": "marmctl.errors",
    "CommandTimeout": "marmctl.errors",
    "ConfigError": "marmctl.errors",
    "IllegalTransition": "marmctl.errors",
    "MarmError": "marmctl.errors",
    "MessageError": "marmctl.errors",
    "NotAliveError": "marmctl.errors",
    "ProtocolError": "marmctl.errors",
    "RemoteProtocolError": "marmctl.errors",
    "SafetyStop": "marmctl.errors",
    "SdoAbortError": "marmctl.errors",
}

__all__ = [
    "BrakeStatus",
    "ClientState",
    "CommandError",
    "CommandRejected",
    "CommandTimeout",
    "ConfigError",
    "ControlMode",
    "IllegalTransition",
    "MarmClient",
    "MarmError",
    "MessageError",
    "MessageType",
    "MotorGains",
    "MotorRef",
    "MotorStart",
    "NotAliveError",
    "ProtocolError",
    "Rate",
    "RefFlag",
    "RemoteProtocolError",
    "SafetyStop",
    "SdoAbortError",
    "ServerState",
    "Status",
    "Telemetry",
    "__version__",
]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'marmctl' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
