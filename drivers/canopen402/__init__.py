"""CiA 402 (cyclic synchronous torque) master over python-can; see :mod:`drivers.canopen402.master`.

``CiA402DriveSet`` is imported on first use, so that the light submodules
(:mod:`.bus`, :mod:`.protocol`, :mod:`.state402`) can be used without python-can / canopen.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from rtctrl.lazy import lazy_exports

if TYPE_CHECKING:  # what mypy and IDEs see; the same names as _EXPORTS
    from drivers.canopen402.master import CiA402DriveSet as CiA402DriveSet

#: public name -> submodule that defines it (imported on first access)
_EXPORTS = {"CiA402DriveSet": "master"}
__all__ = sorted(_EXPORTS)

if not TYPE_CHECKING:
    __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
