"""Zenoh telemetry, command plane and monitor; the shared-memory sidecar that runs them.

Modules (none is imported here: ``rtctrl.config`` imports :mod:`.settings`
and must stay light):

* :mod:`.ring`: the loop <-> sidecar shared-memory channel (SPSC rings);
* :mod:`.sidecar`: :class:`~.sidecar.Sidecar`, the recording + telemetry process;
* :mod:`.session`: zenoh sessions and the keys ``rtctrl/<name>/...``;
* :mod:`.publisher`: telemetry, status, events, liveliness, stats/config queryables;
* :mod:`.commands`: the command plane ``rtctrl/<name>/cmd/<verb>`` (its verbs and state rules
  are in :mod:`rtctrl.command_rules`);
* :mod:`.monitor`: the subscriber model behind ``rtctrl monitor``;
* :mod:`.example_subscriber`: a plain-Python subscriber to copy.
"""

