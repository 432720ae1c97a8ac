"""The drive backends by name (light module: imports only rtctrl.errors).

A backend is imported only when chosen (a lazy registry, like python-can's
``interface=``); :mod:`drivers.settings` takes its ``backend`` choices from here.
"""
from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from rtctrl.errors import ConfigError

if TYPE_CHECKING:
    from drivers.base import DriveSet

#: backend name -> "module:class"; the class implements ``DriveSet.open(settings, wiring)``.
BACKENDS: dict[str, str] = {
    "sim": "sim_hw.sim_drive:SimDriveSet",
    "canopen402": "drivers.canopen402.master:CiA402DriveSet",
}


def backend_class(name: str) -> type[DriveSet]:
    """Import and return the DriveSet class registered as ``name``; :class:`ConfigError`
    (key ``drives.backend``) for an unknown name. Not RT (imports)."""
    try:
        target = BACKENDS[name]
    except KeyError:
        raise ConfigError("drives.backend", f"unknown backend {name!r} (known: {', '.join(BACKENDS)})") from None
    module, _, cls = target.partition(":")
    return getattr(importlib.import_module(module), cls)


__all__ = ["BACKENDS", "backend_class"]
