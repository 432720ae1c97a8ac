"""The architecture, checked: layering of rtctrl/, drivers/, sim_hw/ and the lazy package exports.

The layering is the one of ``notes/plan.md`` (issue 9), written down once in
:data:`LAYERS` (which modules form a layer) and :data:`ALLOWED` (what a layer may
import). Every ``.py`` module of the three packages is parsed with :mod:`ast`;
every project import is checked, wherever it stands:

* module-level and function-local imports alike (a function-local import is a
  real dependency, only a later one);
* ``import a.b``, ``from a import b`` (``b`` a submodule or a name), relative
  imports resolved against the importing module's package;
* ``importlib.import_module("a.b")`` / ``import_module("a.b")`` / ``__import__``
  called with a string literal (computed names cannot be checked statically).

Decision on ``if TYPE_CHECKING:`` blocks: imports there never run, so they cost
no import time and create no run-time dependency or cycle; they may name any
layer (e.g. the ground-floor :mod:`rtctrl.protocols` names
``drivers.base.Feedback`` in annotations) and are not checked. Their ``else:``
branch runs and is checked. Only the project's own modules are layering edges;
third-party imports are not (the light-config test below covers those that
matter for import cost).

A module's *layer* is looked up in :data:`LAYERS` (the longest matching entry
wins, an entry ``pkg.*`` covers a package and all its submodules); a module that
matches no entry fails :func:`test_every_module_has_a_layer`, so a new
top-level module must be placed in the table. Section modules (``*/settings.py``
and :data:`SECTION_MODULES`) belong to their package's layer as import
*targets* (``rtctrl.loop`` may import ``rtctrl.loop.settings``, not
``rtctrl.control.settings``), but what they themselves import follows the
stricter ``"settings"`` row, so that the configuration loader stays light.
"""
from __future__ import annotations

import ast
import dataclasses
import importlib
import subprocess
import sys
from functools import cache
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ROOTS = ("rtctrl", "drivers", "sim_hw")

# --------------------------------------------------------------------------- the layering table
#: layer -> the modules it consists of: ``"a.b"`` is exactly that module, ``"a.b.*"``
#: the package ``a.b`` and everything below it. The longest matching entry wins.
LAYERS: dict[str, tuple[str, ...]] = {
    "vocabulary": ("rtctrl", "rtctrl.errors", "rtctrl.schema", "rtctrl.record", "rtctrl.command_rules",
                   "rtctrl.protocols", "rtctrl.lazy", "rtctrl.metrics", "rtctrl.budget",
                   "rtctrl.notify",                           # sd_notify: stdlib only
                   "rtctrl.stop_signals",                     # the stop signals, their mask: stdlib only
                   "rtctrl.outfiles",                         # files written whole or not at all: stdlib only
                   "rtctrl.progress",                         # progress bars: tqdm only
                   "rtctrl.jit"),                             # numba kernels: imports numba only
    "model":      ("rtctrl.model.*",),
    "drivers":    ("drivers.*",),
    "sim_hw":     ("sim_hw.*",),
    "aniso":      ("rtctrl.aniso.*",),
    "control":    ("rtctrl.control.*",),
    "loop":       ("rtctrl.loop.*",),
    "recording":  ("rtctrl.recording.*",),
    "telemetry":  ("rtctrl.telemetry.*",),
    "config":     ("rtctrl.config", "rtctrl.configdoc"),      # the loader and its reference generator
    "assembly":   ("rtctrl.assembly",),
    "compare":    ("rtctrl.compare.*",),
    "study":      ("rtctrl.study.*",),
    "commands":   ("rtctrl.commands.*", "rtctrl.cli", "rtctrl.__main__"),
}

#: Configuration section modules besides ``*/settings.py``: light, imported by
#: :mod:`rtctrl.config` at module level (``robot`` is the section of rtctrl.model).
SECTION_MODULES = frozenset({"rtctrl.model.params"})

#: pseudo-target: any section module (``*/settings.py`` or :data:`SECTION_MODULES`)
SETTINGS = "<any settings module>"

_EVERYTHING = frozenset(LAYERS) | {SETTINGS}

#: rule -> what it may import besides its own layer: layer names, exact module names
#: (``"drivers.base"``: that module only), or :data:`SETTINGS`. The rule of a module
#: is its layer, except for section modules, whose rule is ``"settings"``.
ALLOWED: dict[str, frozenset[str]] = {
    "vocabulary": frozenset(),
    "settings":   frozenset({SETTINGS, "rtctrl.schema", "rtctrl.errors", "rtctrl.command_rules",
                             "drivers.registry"}),
    "model":      frozenset({"vocabulary"}),
    "drivers":    frozenset({"vocabulary"}),
    "sim_hw":     frozenset({"vocabulary", "model", "drivers"}),
    "aniso":      frozenset({"vocabulary", "model"}),
    "control":    frozenset({"vocabulary", "model", "aniso"}),
    "loop":       frozenset({"vocabulary", "drivers.base"}),
    "recording":  frozenset({"vocabulary", "loop"}),
    "telemetry":  frozenset({"vocabulary", "loop", "recording"}),
    "config":     frozenset({"vocabulary", SETTINGS, "model", "drivers.canopen402.bus"}),
    "assembly":   _EVERYTHING - {"compare", "study", "commands"},
    "compare":    _EVERYTHING - {"commands"},
    "study":      _EVERYTHING - {"commands"},
    "commands":   _EVERYTHING,
}

#: modules the plan names that are not written yet (the table may name them before they exist)
PLANNED: frozenset[str] = frozenset()

#: never loaded by ``import rtctrl.config`` (the configuration loader must stay light)
HEAVY = ("scipy", "cvxpy", "clarabel", "mcap", "zenoh", "matplotlib", "canopen", "can")


# --------------------------------------------------------------------------- the project's modules
def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


@cache
def project_modules() -> dict[str, Path]:
    """Dotted name -> file of every module of :data:`ROOTS`."""
    return {_module_name(p): p for root in ROOTS for p in sorted((REPO / root).rglob("*.py"))}


def layer_of(module: str) -> str | None:
    """The layer of ``module`` per :data:`LAYERS` (longest matching entry), None when unplaced."""
    best: tuple[int, str] | None = None
    for layer, entries in LAYERS.items():
        for entry in entries:
            if entry.endswith(".*"):
                pkg = entry[:-2]
                hit = module == pkg or module.startswith(pkg + ".")
                length = len(pkg)
            else:
                hit = module == entry
                length = len(entry) + 1          # an exact entry beats the package it is in
            if hit and (best is None or length > best[0]):
                best = (length, layer)
    return None if best is None else best[1]


def is_section(module: str) -> bool:
    return module.rsplit(".", 1)[-1] == "settings" or module in SECTION_MODULES


def rule_of(module: str) -> str | None:
    return "settings" if is_section(module) else layer_of(module)


def permits(rule: str, own_layer: str | None, target: str) -> bool:
    """May a module whose rule is ``rule`` (and layer ``own_layer``) import ``target``?"""
    allowed = ALLOWED[rule]
    if rule == "settings":                      # light: only the listed modules and other sections
        return target in allowed or (SETTINGS in allowed and is_section(target))
    layer = layer_of(target)
    return (layer == own_layer or layer in allowed or target in allowed
            or (SETTINGS in allowed and is_section(target)))


# --------------------------------------------------------------------------- import extraction
@dataclasses.dataclass(frozen=True)
class Edge:
    source: str          # importing module
    path: Path
    line: int
    target: str          # imported project module (the most specific known module)
    local: bool          # inside a function (runs when called)

    def where(self) -> str:
        return f"{self.path.relative_to(REPO)}:{self.line}"


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _package_of(module: str, path: Path) -> str:
    return module if path.name == "__init__.py" else module.rpartition(".")[0]


def _resolve(package: str, level: int, name: str | None) -> str:
    """Absolute name of ``<level dots><name>`` seen from ``package`` (level 0: ``name`` itself)."""
    if level == 0:
        return name or ""
    parts = package.split(".")
    parts = parts[: len(parts) - (level - 1)]
    return ".".join(parts + ([name] if name else []))


def _project_target(name: str) -> str | None:
    """The most specific existing project module that ``name`` denotes (None: not ours)."""
    if name.split(".")[0] not in ROOTS:
        return None
    modules = project_modules()
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


class _ImportVisitor(ast.NodeVisitor):
    def __init__(self, module: str, path: Path):
        self.module, self.path = module, path
        self.depth = 0
        self.edges: list[Edge] = []

    def _add(self, node: ast.stmt | ast.expr, name: str) -> None:
        target = _project_target(name)
        if target is not None and target != self.module:
            self.edges.append(Edge(self.module, self.path, node.lineno, target, self.depth > 0))

    def visit_If(self, node: ast.If) -> None:
        self.visit(node.test)
        if not _is_type_checking(node.test):     # a TYPE_CHECKING body never runs: not checked
            for stmt in node.body:
                self.visit(stmt)
        for stmt in node.orelse:
            self.visit(stmt)

    def _visit_scope(self, node: ast.AST) -> None:
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _visit_scope

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            self._add(node, alias.name)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        base = _resolve(_package_of(self.module, self.path), node.level, node.module)
        for alias in node.names:
            # ``from pkg import sub`` imports the submodule pkg.sub when there is one
            sub = f"{base}.{alias.name}"
            self._add(node, sub if alias.name != "*" and sub in project_modules() else base)

    def visit_Call(self, node: ast.Call) -> None:
        func = node.func
        fname = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else ""
        if fname in ("import_module", "__import__") and node.args:
            arg = node.args[0]
            if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                name, level = arg.value, len(arg.value) - len(arg.value.lstrip("."))
                if level:                       # import_module(".sub", package="a.b")
                    pkg = next((k.value.value for k in node.keywords if k.arg == "package"
                                and isinstance(k.value, ast.Constant)), None)
                    name = _resolve(pkg, level, name[level:] or None) if isinstance(pkg, str) else ""
                if name:
                    self._add(node, name)
        self.generic_visit(node)


@cache
def edges_of(module: str) -> tuple[Edge, ...]:
    path = project_modules()[module]
    visitor = _ImportVisitor(module, path)
    visitor.visit(ast.parse(path.read_text(encoding="utf-8"), filename=str(path)))
    return tuple(visitor.edges)


def violations() -> list[str]:
    out = []
    for module in project_modules():
        rule, layer = rule_of(module), layer_of(module)
        if rule is None:
            continue                              # reported by test_every_module_has_a_layer
        for edge in edges_of(module):
            if not permits(rule, layer, edge.target):
                allowed = ", ".join(sorted(ALLOWED[rule]))
                own = "" if rule == "settings" else f"{layer}, "
                kind = " (function-local)" if edge.local else ""
                out.append(f"{edge.where()} -> {edge.target} [{layer_of(edge.target)}]{kind}: "
                           f"{'settings module' if rule == 'settings' else layer} may import only {own}{allowed}")
    return out


# --------------------------------------------------------------------------- layering tests
def test_every_module_has_a_layer():
    unplaced = [str(p.relative_to(REPO)) for m, p in project_modules().items() if layer_of(m) is None]
    assert not unplaced, "modules without a layer (add them to LAYERS in tests/test_layering.py):\n  " \
        + "\n  ".join(unplaced)


def test_layer_table_is_consistent():
    """Every layer has a rule, and every module the tables name exactly exists (or is planned)."""
    assert set(ALLOWED) == set(LAYERS) | {"settings"}
    known = set(project_modules()) | PLANNED
    exact = [e for entries in LAYERS.values() for e in entries if not e.endswith(".*")]
    exact += [t for targets in ALLOWED.values() for t in targets if t not in set(LAYERS) | {SETTINGS}]
    exact += list(SECTION_MODULES)
    stale = sorted(set(exact) - known)
    assert not stale, f"the layer tables name modules that do not exist: {stale}"
    packages = [e[:-2] for entries in LAYERS.values() for e in entries if e.endswith(".*")]
    assert not sorted(set(packages) - known), "LAYERS names packages that do not exist"


def test_the_documented_ground_floor_is_the_table_s():
    """README's floor picture and docs/development.md's layering table name every ground-floor module
    of LAYERS (and no other module of rtctrl/ as ground floor)."""
    ground = {m.split(".")[-1] for m in LAYERS["vocabulary"] if m != "rtctrl"}
    readme = (REPO / "README.md").read_text()
    picture = readme[readme.index("\n ground ") + 1:]
    picture = picture[:picture.index("```")]
    assert set(re.findall(r"\w+", picture.split(":")[0])) - {"ground"} == ground
    dev = (REPO / "docs" / "development.md").read_text()
    row = next(line for line in dev.splitlines() if line.startswith("| ground floor:"))
    assert set(re.findall(r"`(?:rtctrl/)?(\w+)\.py`", row)) == ground


def test_layering():
    found = violations()
    assert not found, f"{len(found)} imports break the layering (notes/plan.md):\n  " + "\n  ".join(found)


@pytest.mark.parametrize("source, expected", [
    ("from drivers import base\n", {"drivers.base"}),
    ("from rtctrl.model import Robot\n", {"rtctrl.model"}),
    ("import rtctrl.loop.runner as r\n", {"rtctrl.loop.runner"}),
    ("from .. import errors\n", {"rtctrl.errors"}),
    ("from ..model.robot import Robot\n", {"rtctrl.model.robot"}),
    ("def f():\n    from sim_hw.plant import Plant\n", {"sim_hw.plant"}),
    ("import importlib\nimportlib.import_module('sim_hw.sim_drive')\n", {"sim_hw.sim_drive"}),
    ("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import sim_hw.plant\nelse:\n"
     "    import rtctrl.errors\n", {"rtctrl.errors"}),
    ("import importlib\nimportlib.import_module('.faults', package='sim_hw')\n", {"sim_hw.faults"}),
    ("import numpy, yaml\n", set()),
])
def test_import_extraction(source, expected):
    """The checker itself: what counts as an import of which module."""
    path = REPO / "rtctrl" / "loop" / "_probe.py"      # parsed only, never written
    visitor = _ImportVisitor("rtctrl.loop._probe", path)
    visitor.visit(ast.parse(source))
    assert {e.target for e in visitor.edges} == expected


def test_rules_catch_known_bad_edges():
    assert not permits("loop", "loop", "rtctrl.control.base")
    assert not permits("loop", "loop", "drivers.canopen402.master")
    assert permits("loop", "loop", "drivers.base")
    assert permits("loop", "loop", "rtctrl.loop.settings")
    assert not permits("loop", "loop", "rtctrl.control.settings")
    assert not permits("drivers", "drivers", "sim_hw.plant")
    assert not permits("settings", "loop", "rtctrl.model.trajectory")
    assert permits("settings", "drivers", "drivers.registry")
    assert permits("settings", "telemetry", "rtctrl.command_rules")
    assert permits("config", "config", "rtctrl.telemetry.settings")
    assert not permits("config", "config", "rtctrl.telemetry.sidecar")
    assert not permits("compare", "compare", "rtctrl.commands.run")


# --------------------------------------------------------------------------- light configuration
def test_config_import_is_light():
    """``import rtctrl.config`` (in a fresh interpreter) loads none of the heavy dependencies."""
    probe = (f"import sys, rtctrl.config\n"
             f"print(' '.join(m for m in {HEAVY!r} if m in sys.modules))\n")
    run = subprocess.run([sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == [], f"import rtctrl.config loaded: {run.stdout.strip()}"


# --------------------------------------------------------------------------- lazy exports
def _lazy_packages() -> list[str]:
    """Every package whose ``__init__`` builds its exports with :func:`rtctrl.lazy.lazy_exports`."""
    out = []
    for module, path in project_modules().items():
        if path.name == "__init__.py" and "lazy_exports(" in path.read_text(encoding="utf-8"):
            out.append(module)
    return sorted(out)


def _type_checking_imports(package: str) -> dict[str, tuple[str, str | None]]:
    """name -> (submodule relative to ``package``, alias) imported under ``if TYPE_CHECKING:``."""
    path = project_modules()[package]
    names: dict[str, tuple[str, str | None]] = {}
    for node in ast.parse(path.read_text(encoding="utf-8")).body:
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for stmt in ast.walk(node):
                if isinstance(stmt, ast.ImportFrom):
                    module = _resolve(package, stmt.level, stmt.module)
                    for alias in stmt.names:
                        names[alias.asname or alias.name] = (module.removeprefix(package + "."), alias.asname)
    return names


def test_lazy_packages_found():
    assert {"rtctrl.aniso", "rtctrl.model", "rtctrl.recording"} <= set(_lazy_packages())


@pytest.mark.parametrize("package", _lazy_packages())
def test_lazy_exports_match_type_checking_imports(package):
    """The run-time table and the names type checkers see are the same list (they cannot drift)."""
    exports = importlib.import_module(package)._EXPORTS
    seen = _type_checking_imports(package)
    missing = sorted(set(exports) - set(seen))
    extra = sorted(set(seen) - set(exports))
    moved = sorted(n for n in set(exports) & set(seen) if exports[n] != seen[n][0])
    assert not (missing or extra or moved), (
        f"{package}: lazy _EXPORTS vs `if TYPE_CHECKING:` imports differ: not under TYPE_CHECKING {missing}, "
        f"not in _EXPORTS {extra}, different submodule {moved}")
    implicit = sorted(n for n, (_, alias) in seen.items() if alias != n)
    assert not implicit, f"{package}: write `from ... import {implicit[0]} as {implicit[0]}` (explicit re-export)"
    assert sorted(importlib.import_module(package).__all__) == sorted(exports)


_RESOLVE_PROBE = r"""
import importlib, pkgutil, sys
package = sys.argv[1]
pkg = importlib.import_module(package)
# import every submodule first: an export named like its submodule must still be the export
for info in pkgutil.iter_modules(pkg.__path__):
    importlib.import_module(f"{package}.{info.name}")
bad = []
for name, sub in pkg._EXPORTS.items():
    want = getattr(importlib.import_module(f"{package}.{sub}"), name)
    got = getattr(pkg, name, None)
    if got is not want:
        bad.append(f"{name}: {got!r} is not {package}.{sub}.{name}")
    exec(f"from {package} import {name} as value")
    if value is not want:
        bad.append(f"from {package} import {name}: {value!r}")
    if name not in dir(pkg):
        bad.append(f"{name} not in dir()")
try:
    getattr(pkg, "no_such_name")
    bad.append("no AttributeError for an unknown name")
except AttributeError:
    pass
print("\n".join(bad))
"""


@pytest.mark.parametrize("package", _lazy_packages())
def test_lazy_exports_resolve(package):
    """Every exported name resolves to its submodule's object, whatever was imported before (fresh process)."""
    run = subprocess.run([sys.executable, "-c", _RESOLVE_PROBE, package], cwd=REPO, capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert not run.stdout.strip(), f"{package}:\n{run.stdout}"
