"""The fixed-period control loop: clocks, cycle record, statistics, sinks,
scheduler, safety supervisor and the runner (read -> update -> write).

Import the submodules directly (``rtctrl.record``, ``rtctrl.loop.runner``,
...); this package module stays empty so that loading the configuration
(which imports :mod:`rtctrl.loop.settings`) pulls in nothing else.
"""
