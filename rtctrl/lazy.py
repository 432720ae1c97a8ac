"""Lazy package exports (PEP 562) that type checkers can see.

The configuration loader imports every subsystem's ``settings`` module, and so
the subsystem's package ``__init__``; with lazy exports that stays cheap (no
scipy, cvxpy or mcap) while ``from rtctrl.aniso import aniso_norm`` still works.

The convention, one for every package that uses it (``rtctrl.aniso``,
``rtctrl.model``, ``rtctrl.recording``, ``drivers.canopen402``)::

    from __future__ import annotations

    from typing import TYPE_CHECKING

    from rtctrl.lazy import lazy_exports

    if TYPE_CHECKING:  # what mypy and IDEs see; the same names as _EXPORTS
        from rtctrl.model.params import RobotParams as RobotParams
        from rtctrl.model.robot import Robot as Robot

    #: public name -> submodule that defines it (imported on first access)
    _EXPORTS = {"Robot": "robot", "RobotParams": "params"}
    __all__ = sorted(_EXPORTS)

    if not TYPE_CHECKING:
        __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)

* the ``X as X`` form marks an explicit re-export (PEP 484), so strict checkers
  (``no_implicit_reexport``, pyright on a ``py.typed`` package) accept
  ``from rtctrl.model import Robot``;
* ``__getattr__`` is hidden from type checkers, so a misspelt name is an error
  for them instead of a silent ``Any``;
* ``tests/test_layering.py`` checks that ``_EXPORTS`` and the ``TYPE_CHECKING``
  imports name the same objects, that every name resolves, and that
  ``import rtctrl.config`` stays light.

Use it only where import cost demands it (the package is imported by the
configuration loader and its submodules pull in heavy libraries); a package
whose exports are cheap imports them eagerly.
"""
from __future__ import annotations

import importlib
import sys
import types
from typing import Any, Callable


class _LazyPackage(types.ModuleType):
    """A package module whose exports win over same-named submodules.

    Importing ``pkg.sub`` binds the attribute ``pkg.sub`` to the submodule. When
    ``sub`` is also an export of ``pkg`` defined in ``pkg.sub`` itself
    (``rtctrl.recording.recover``, the function, from the module
    ``rtctrl.recording.recover``), that would make ``from pkg import sub``
    return the module or the function depending on what was imported first;
    this class binds the exported object instead, whatever the import order.
    """

    def __setattr__(self, name: str, value: Any) -> None:
        if (isinstance(value, types.ModuleType) and value.__name__ == f"{self.__name__}.{name}"
                and self.__dict__.get("__lazy_exports__", {}).get(name) == name):
            value = getattr(value, name)
        super().__setattr__(name, value)


def lazy_exports(package: str, exports: dict[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package`` whose public ``name`` lives in ``exports[name]``.

    A name is imported from ``package.<exports[name]>`` on first access and then
    cached in the package namespace. Call it from the package's ``__init__``
    after ``_EXPORTS`` is assigned (see the module docstring for the convention).
    """
    module = sys.modules[package]
    if type(module) is types.ModuleType:
        module.__class__ = _LazyPackage
    namespace = module.__dict__
    namespace["__lazy_exports__"] = exports

    def __getattr__(name: str) -> Any:
        sub = exports.get(name)
        if sub is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f"{package}.{sub}"), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(exports))

    return __getattr__, __dir__
