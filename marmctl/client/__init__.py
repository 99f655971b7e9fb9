"""The MARM client: :class:`MarmClient`, the Python API a high-level application calls.

See ``docs/client.md`` for a guide and a complete example (the paper's figure 6).
"""

from marmctl.client.client import (
           DEFAULT_GAINS,
           Handler,
           HandlerKey,
           MarmClient,
           SdoObject,
           Telemetry,
)
from marmctl.client.rate import Rate

__all__ = ["DEFAULT_GAINS", "Handler", "HandlerKey", "MarmClient", "Rate", "SdoObject",
           "Telemetry"]
