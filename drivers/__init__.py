"""Drive abstraction: lifecycle, feedback, backends chosen by name.

``open_drives(settings, wiring)`` returns an UNCONFIGURED
:class:`drivers.base.DriveSet` of ``settings.backend``; backends are imported
only when chosen (:func:`backend_class`, names in :mod:`drivers.registry`). The composition root
(:mod:`rtctrl.assembly`) builds the wiring (period, torque limit, plant
factory, emulated peers)::

    drives = open_drives(cfg.drives, DriveWiring(period=Ts, torque_limit=u_max, plant_factory=...))
    drives.configure(); drives.activate()
    fb = drives.read(); drives.write(u)      # once per cycle (RT-safe)
    drives.shutdown()
"""
from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from drivers.base import DriveSet, DriveState, DriveWiring, Feedback
from drivers.registry import BACKENDS
from rtctrl.errors import ConfigError

if TYPE_CHECKING:
    from drivers.settings import DrivesConfig


def backend_class(name: str) -> type[DriveSet]:
    """Import and return the DriveSet class registered as ``name``; :class:`ConfigError`
    (key ``drives.backend``) for an unknown name. Not RT (imports)."""
    try:
        target = BACKENDS[name]
    except KeyError:
        raise ConfigError("drives.backend", f"unknown backend {name!r} (known: {', '.join(BACKENDS)})") from None
    module, _, cls = target.partition(":")
    return getattr(importlib.import_module(module), cls)


def open_drives(settings: DrivesConfig, wiring: DriveWiring) -> DriveSet:
    """The UNCONFIGURED drive set of ``settings.backend`` (:class:`ConfigError` for an unknown one). Not RT."""
    return backend_class(settings.backend).open(settings, wiring)


__all__ = ["BACKENDS", "DriveSet", "DriveState", "DriveWiring", "Feedback", "backend_class", "open_drives"]
