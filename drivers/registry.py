"""The drive backends by name (light module: imports nothing).

A backend is imported only when chosen (a lazy registry, like python-can's
``interface=``): :func:`drivers.backend_class` imports the one named;
:mod:`drivers.settings` takes its ``backend`` choices from here.
"""
from __future__ import annotations

#: backend name -> "module:class"; the class implements ``DriveSet.open(settings, wiring)``.
BACKENDS: dict[str, str] = {
    "sim": "sim_hw.sim_drive:SimDriveSet",
    "canopen402": "drivers.canopen402.master:CiA402DriveSet",
}

__all__ = ["BACKENDS"]
