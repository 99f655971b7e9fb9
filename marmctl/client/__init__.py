"""The MARM client: :class:`MarmClient`, the Python API a high-level application calls.

See ``docs/client.md`` for a guide and a complete example (the paper's figure 6).
"""

from marmctl.client.client import DEFAULT_GAINS, MarmClient, SdoObject
from marmctl.client.rate import Rate
from marmctl.client.streams import Handler, HandlerKey, Telemetry

__all__ = ["DEFAULT_GAINS", "Handler", "HandlerKey", "MarmClient", "Rate", "SdoObject",
           "Telemetry"]
