"""Plain-file design cache: ``<dir>/design-<key>.npz`` (arrays) + ``design-<key>.json`` (metadata).

The key is a SHA-256 hex digest computed by the caller from everything the
result depends on. Files are written atomically (temporary file + rename), so
a crash never leaves a half-written pair that looks valid; the JSON repeats the
key and the array names/shapes, and a load checks both. No solver is imported.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from rtctrl.aniso.settings import AUTO
from rtctrl.errors import DesignError
from rtctrl.outfiles import replace_atomically


class CacheError(DesignError):
    """A cache entry is missing, corrupted or does not match the expected key/contents."""


def _unresolved(value: Any, path: str) -> str | None:
    """The dotted path of the first ``auto`` value in ``value`` (a dict / list tree), or None."""
    if value == AUTO:
        return path
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, (list, tuple)) else ()
    for k, v in items:
        found = _unresolved(v, f"{path}.{k}" if path else str(k))
        if found is not None:
            return found
    return None


def digest(parts: dict[str, Any], arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 over a JSON-serialisable dict and the exact bytes (+ shapes) of named arrays.

    Refuses (:class:`CacheError` naming the path) a dict holding an unresolved ``auto`` (e.g.
    ``design.a``): the entry depends on the value it resolves to, which the word does not name.
    """
    where = _unresolved(parts, "")
    if where is not None:
        raise CacheError(f"design cache key: {where} is {AUTO!r}, not resolved; resolve design.a first "
                         "(rtctrl.assembly.resolved / rtctrl.aniso.level.resolve_design)")
    h = hashlib.sha256()
    h.update(json.dumps(parts, sort_keys=True, separators=(",", ":")).encode())
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name], dtype=np.float64)
        h.update(f"|{name}:{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def paths(cache_dir: str | Path, key: str) -> tuple[Path, Path]:
    """(npz path, json path) of the entry ``key`` in ``cache_dir`` (~ expanded)."""
    d = Path(os.path.expanduser(str(cache_dir)))
    stem = f"design-{key[:24]}"
    return d / f"{stem}.npz", d / f"{stem}.json"


def save(cache_dir: str | Path, key: str, arrays: dict[str, np.ndarray], meta: dict) -> Path:
    """Write the entry atomically; returns the npz path. Raises CacheError on I/O failure."""
    npz, js = paths(cache_dir, key)
    meta = dict(meta, key=key, arrays={k: list(np.shape(v)) for k, v in arrays.items()})
    try:
        npz.parent.mkdir(parents=True, exist_ok=True)
        replace_atomically(npz, lambda f: np.savez(f, allow_pickle=True, **arrays))
        replace_atomically(js, lambda f: f.write(json.dumps(meta, indent=1, sort_keys=True).encode()))
    except OSError as exc:
        raise CacheError(f"cannot write the design cache in {npz.parent}: {exc}") from None
    return npz


def load(cache_dir: str | Path, key: str) -> tuple[dict[str, np.ndarray], dict]:
    """Read the entry; raises CacheError naming the reason if it is absent or unusable."""
    npz, js = paths(cache_dir, key)
    if not npz.exists() or not js.exists():
        raise CacheError(f"no cached design {npz.name}")
    try:
        meta = json.loads(js.read_text())
    except (OSError, ValueError) as exc:
        raise CacheError(f"{js} is unreadable: {exc}") from None
    if not isinstance(meta, dict) or meta.get("key") != key:
        raise CacheError(f"{js} belongs to another model/settings (key mismatch)")
    try:
        with np.load(npz, allow_pickle=False) as data:
            arrays = {k: np.array(data[k]) for k in data.files}
    except (OSError, ValueError, EOFError) as exc:
        raise CacheError(f"{npz} is unreadable: {exc}") from None
    want = meta.get("arrays", {})
    for name, shape in want.items():
        if name not in arrays:
            raise CacheError(f"{npz} lacks the array {name!r}")
        if list(arrays[name].shape) != list(shape):
            raise CacheError(f"{npz}: array {name!r} has shape {arrays[name].shape}, expected {tuple(shape)}")
        if not np.all(np.isfinite(arrays[name])):
            raise CacheError(f"{npz}: array {name!r} is not finite")
    return arrays, meta
