"""The control layer: what every front-end (CLI, GUI, use cases, procedures, the pytest
plugin) does with a :class:`~marmctl.client.MarmClient` between "connected" and
"stopped", written once.

Each concern has one module: the reference stream and its catch-up policy
(:mod:`~marmctl.control.stream`), the job template (:mod:`~marmctl.control.jobs`), the
realtime tuning of a streaming process (:mod:`~marmctl.control.realtime`), the child
process supervisor (:mod:`~marmctl.control.supervisor`), ... Import from the modules;
this package imports nothing, so importing one module stays cheap.
"""
