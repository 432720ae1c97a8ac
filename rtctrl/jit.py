"""Compiled kernels (ground floor): numba ``njit(cache=True)`` with the project's cache directory.

A kernel is a plain Python function of floats and float64 arrays; :func:`compiled` compiles it
(or loads its machine code from the on-disk cache) once per process, before the first cycle,
and records what that cost. numba is imported only there. Not RT; the compiled function is
(no allocation, GIL released).
"""
from __future__ import annotations

import hashlib
import inspect
import os
import pickle
import tempfile
import time
import types
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

#: start-up of each compiled kernel in this process, by the kernel's name: ``import_s`` (s,
#: importing numba), ``load_s`` (s, compile or load from the cache, and the first call),
#: ``cached`` (loaded from the cache), ``cache_dir``; filled by :func:`compiled`
STARTUP: dict[str, dict[str, Any]] = {}
_COMPILED: dict[Callable[..., Any], Callable[..., Any]] = {}


def cache_dir() -> Path:
    """Where numba keeps the compiled kernels: ``NUMBA_CACHE_DIR`` when set, else the service's
    cache directory (systemd ``CacheDirectory=`` exports ``CACHE_DIRECTORY``) or the user's
    (``XDG_CACHE_HOME``, default ~/.cache), subfolder rtctrl/numba; never the installed package
    (site-packages, possibly read-only)."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return Path(os.environ["NUMBA_CACHE_DIR"])
    if os.environ.get("CACHE_DIRECTORY"):                     # systemd: already ends in rtctrl
        return Path(os.environ["CACHE_DIRECTORY"].split(":")[0]) / "numba"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "rtctrl" / "numba"


def compiled(fn: Callable[..., Any], *warm_args: Any, calls: tuple[Callable[..., Any], ...] = ()) -> Callable[..., Any]:
    """``fn`` compiled by numba (``njit(cache=True, nogil=True, fastmath=False)``: IEEE arithmetic
    in the source's order, so the results are those of the Python function), once per process;
    the call ``fn(*warm_args)`` compiles it or loads it from :func:`cache_dir` now. Not RT.
    ``calls``: every kernel ``fn`` reaches by global name, its callees' callees included (one flat
    tuple, from any module, their names distinct), compiled with it; the Python functions keep
    calling each other's Python form. numba's cache checks only the source file of the function
    it caches, so a kernel with ``calls`` is cached in a subfolder named by a digest of the
    sources of every module involved (:func:`_calls_folder`): a changed callee anywhere gets a
    fresh compile, never a stale copy.
    A cache folder that cannot be written gives a warning and no caching (numba would otherwise
    compile at every start silently); a damaged cache entry is compiled afresh (numba raises
    there instead of recompiling); either is in :data:`STARTUP` (``cache_problem``).

    Numba decides where a function's cache lives when the function is decorated, from
    ``numba.config.CACHE_DIR``: it is set for this decoration only.
    """
    names = [callee.__name__ for callee in calls]
    if len(set(names)) != len(names) or fn.__name__ in names:
        raise ValueError(f"kernel {fn.__name__}: the kernels it calls need distinct names, got {names}")
    if fn in _COMPILED:                 # the warm call all the same: these arguments' types made now
        _COMPILED[fn](*warm_args)
        return _COMPILED[fn]
    t0 = time.perf_counter()
    import numba

    t1 = time.perf_counter()
    where = cache_dir()
    problem = _unwritable(where)
    if problem:
        warnings.warn(f"numba cache folder {where} is not usable ({problem}): the compiled kernels are "
                      "compiled again at every start; set NUMBA_CACHE_DIR to a writable folder", RuntimeWarning,
                      stacklevel=2)
    elif calls:
        try:
            where = where / _calls_folder((fn, *calls))
        except OSError as exc:          # no source to digest (a .pyc-only install): no cache, said so
            problem = f"the kernels' sources cannot be read: {exc.strerror or exc}"
            warnings.warn(f"kernel {fn.__name__}: {problem}; it is compiled again at every start",
                          RuntimeWarning, stacklevel=2)
    config: Any = numba.config                                # CACHE_DIR is set at run time (untyped)
    saved = config.CACHE_DIR
    config.CACHE_DIR = str(where)
    try:
        jitted = _jit(numba, fn, calls, cache=not problem)
    finally:
        config.CACHE_DIR = saved
    cache_error = ""
    try:
        jitted(*warm_args)
    except (EOFError, pickle.UnpicklingError, OSError) as exc:  # a damaged cache entry: compile afresh
        cache_error = f"{type(exc).__name__}: {exc}"
        jitted = _jit(numba, fn, calls, cache=False)
        jitted(*warm_args)
    t2 = time.perf_counter()
    STARTUP[fn.__name__] = {"import_s": t1 - t0, "load_s": t2 - t1, "cache_dir": str(where),
                            "cached": bool(jitted.stats.cache_hits), "cache_problem": problem or cache_error}
    _COMPILED[fn] = jitted
    return jitted


def _calls_folder(kernels: tuple[Callable[..., Any], ...]) -> str:
    """``calls-<digest>``: the first 16 hex digits of the SHA-256 of the source files of the
    modules of ``kernels`` (sorted by path, each path and its bytes)."""
    digest = hashlib.sha256()
    for path in sorted({inspect.getfile(k) for k in kernels}):
        digest.update(path.encode())
        digest.update(Path(path).read_bytes())
    return f"calls-{digest.hexdigest()[:16]}"


def _jit(numba: Any, fn: Callable[..., Any], calls: tuple[Callable[..., Any], ...], cache: bool) -> Any:
    """numba's dispatcher of ``fn``; ``fn`` and each of its ``calls`` see the others compiled through a
    copy of their own module's globals (numba resolves the names when it compiles, at the warm call).
    A callee this process has compiled already is linked as it is (its machine code, from its own
    cache): only the rest is compiled afresh."""
    options = {"cache": cache, "nogil": True, "boundscheck": False, "fastmath": False}
    if not calls:
        return numba.njit(**options)(fn)
    bound: dict[str, Any] = {}
    spaces = []
    for kernel in (fn, *calls):
        known = _COMPILED.get(kernel) if kernel is not fn else None
        if known is not None:
            bound[kernel.__name__] = known
            continue
        space = dict(kernel.__globals__)
        view = types.FunctionType(kernel.__code__, space, kernel.__name__, kernel.__defaults__, kernel.__closure__)
        view.__qualname__, view.__module__, view.__doc__ = kernel.__qualname__, kernel.__module__, kernel.__doc__
        bound[kernel.__name__] = numba.njit(**options)(view)
        spaces.append(space)
    python = {k.__name__: k for k in (fn, *calls)}
    for space in spaces:
        for name, d in bound.items():
            if name != fn.__name__:
                if space.get(name, python[name]) is not python[name]:
                    raise ValueError(f"kernel {fn.__name__}: {name} names something else in a module of its "
                                     f"calls ({space.get('__name__')}): rename one of them")
                space[name] = d
    return bound[fn.__name__]


def _unwritable(folder: Path) -> str:
    """Why ``folder`` cannot hold the cache ('' when it can): made if missing, then a file written."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".probe-"):
            pass
    except OSError as exc:
        return exc.strerror or type(exc).__name__
    return ""
