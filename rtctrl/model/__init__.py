"""Robot physics of the 4-RRR over-actuated planar parallel robot (spec robot.md §3).

Public entry point: :class:`Robot` (``Robot()`` uses the default parameters).
Names are imported lazily: the configuration loader imports
:mod:`rtctrl.model.params` and must not pull in scipy.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from rtctrl.lazy import lazy_exports

if TYPE_CHECKING:  # what mypy and IDEs see: the same names as _EXPORTS (tests/test_layering.py checks)
    from rtctrl.model.params import RobotParams as RobotParams
    from rtctrl.model.robot import Robot as Robot

#: public name -> submodule that defines it (imported on first access, see rtctrl.lazy)
_EXPORTS = {"Robot": "robot", "RobotParams": "params"}
__all__ = sorted(_EXPORTS)

if not TYPE_CHECKING:
    __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
