"""Compiled kernels (ground floor): numba ``njit(cache=True)`` with the project's cache directory.

A kernel is a plain Python function of floats and float64 arrays; :func:`compiled` compiles it
(or loads its machine code from the on-disk cache) once per process, before the first cycle,
and records what that cost. numba is imported only there. Not RT; the compiled function is
(no allocation, GIL released).
"""
from __future__ import annotations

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
    ``calls``: the kernels ``fn`` calls by their global names (leaf kernels, calling no other),
    compiled with it; the Python ``fn`` keeps calling their Python form. They must live in
    ``fn``'s module: numba's cache checks only the source file of the function it caches, so a
    caller in another file could keep running a stale compiled copy of a changed callee.
    A cache folder that cannot be written gives a warning and no caching (numba would otherwise
    compile at every start silently); a damaged cache entry is compiled afresh (numba raises
    there instead of recompiling); either is in :data:`STARTUP` (``cache_problem``).

    Numba decides where a function's cache lives when the function is decorated, from
    ``numba.config.CACHE_DIR``: it is set to :func:`cache_dir` for this decoration only.
    """
    for callee in calls:
        if callee.__module__ != fn.__module__:
            raise ValueError(f"kernel {fn.__name__} calls {callee.__module__}.{callee.__name__}: a kernel may "
                             f"call only kernels of its own module ({fn.__module__})")
    if fn in _COMPILED:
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


def _jit(numba: Any, fn: Callable[..., Any], calls: tuple[Callable[..., Any], ...], cache: bool) -> Any:
    """numba's dispatcher of ``fn``, its ``calls`` seen compiled through a copy of its globals."""
    options = {"cache": cache, "nogil": True, "boundscheck": False, "fastmath": False}
    if calls:
        names = dict(fn.__globals__)
        for callee in calls:
            names[callee.__name__] = numba.njit(**options)(callee)
        view = types.FunctionType(fn.__code__, names, fn.__name__, fn.__defaults__, fn.__closure__)
        view.__qualname__, view.__module__, view.__doc__ = fn.__qualname__, fn.__module__, fn.__doc__
        fn = view
    return numba.njit(**options)(fn)


def _unwritable(folder: Path) -> str:
    """Why ``folder`` cannot hold the cache ('' when it can): made if missing, then a file written."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".probe-"):
            pass
    except OSError as exc:
        return exc.strerror or type(exc).__name__
    return ""
