"""``marmctl gui``: a terminal GUI with the pages of the paper's GUI (figure 12).

:class:`~marmctl.gui.app.MarmGui` (textual) over :class:`~marmctl.gui.model.GuiModel`
(the actions, on one :class:`~marmctl.client.MarmClient`). Importing this package does
not import textual; :mod:`marmctl.gui.app` does.
"""

from __future__ import annotations

__all__: list[str] = []
