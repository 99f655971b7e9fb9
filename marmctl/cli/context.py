"""The state every marmctl command receives: global options and the two consoles."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console

from marmctl.cli.output import make_consoles

DEFAULT_PORT = 54321


@dataclass
class CliContext:
    """Global options (each also readable from a ``MARM_*`` environment variable)."""

    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    config_path: Path | None = None
    timeout_s: float = 1.0
    verbosity: int = 0
    json: bool = False
    debug: bool = False
    key_file: Path | None = None
    takeover: bool = False  #: connect with TAKEOVER (replace the current controller)
    yes: bool = False  #: do not ask before moving a real robot (``--yes``, MARM_YES=1)
    out: Console = field(default_factory=lambda: make_consoles()[0])
    err: Console = field(default_factory=lambda: make_consoles()[1])

    def progress(self, message: str) -> None:
        """Print a progress line on stderr unless ``-q`` was given."""
        if self.verbosity >= 0:
            self.err.print(message, highlight=False)
