"""The control layer between :class:`~marmctl.client.MarmClient` and every front-end
(CLI, GUI, use cases, procedures, the pytest plugin): what they share, without click,
rich or textual."""
