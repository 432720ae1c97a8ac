"""One run of the study (what a worker executes) and the run cache.

:func:`execute` runs one configuration through :func:`rtctrl.compare.runner.run_controller`
(the daemon's loop on the simulated clock, the nonlinear plant, true positions) and keeps
the signals the pairing needs: :class:`RunData`. :class:`RunCache` stores each under its
key (:func:`rtctrl.study.plan.run_key`) as one ``run-<key>.npz`` (arrays and a JSON
header), written atomically; a failed run is never cached. Not RT.
"""
from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from rtctrl.outfiles import output_errors, replace_atomically

if TYPE_CHECKING:
    from rtctrl.config import Config


@dataclass
class RunData:
    """Signals of one run, K cycles: true position p (K, 2) m, reference r (K, 2) m, torques
    u (K, 4) N m, cycle numbers (K,); how it ended (reason, safety text), its wall time (s)
    and whether it came from the cache."""

    p: np.ndarray
    r: np.ndarray
    u: np.ndarray
    cycle: np.ndarray
    reason: str
    safety_text: str
    wall: float
    cached: bool = False


def execute(cfg: Config) -> RunData:
    """Run ``cfg`` once (its ``controller.kind``; the design from the design cache) and keep its
    signals. BLAS is limited to one thread: one run per core is the unit of parallelism."""
    from threadpoolctl import threadpool_limits

    from rtctrl.compare.runner import run_controller

    with threadpool_limits(limits=1, user_api="blas"):
        out = run_controller(cfg)
    rec = out.records
    n = len(out.position)
    return RunData(p=out.position, r=np.array(rec["r"][:n], dtype=float), u=np.array(rec["u"][:n], dtype=float),
                   cycle=np.array(rec["cycle"][:n]), reason=out.reason, safety_text=out.safety_text, wall=out.wall)


class RunCache:
    """Finished runs in ``folder``: ``run-<key>.npz`` each (created on the first store)."""

    _ARRAYS = ("p", "r", "u", "cycle")

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)

    def path(self, key: str) -> Path:
        """File of the run ``key``."""
        return self.folder / f"run-{key}.npz"

    def get(self, key: str) -> RunData | None:
        """The stored run ``key``, or None (missing or unreadable: it is run again)."""
        path = self.path(key)
        if not path.is_file():
            return None
        try:      # whatever is wrong with the entry (truncated, foreign, a field missing, a wrong shape)
            with np.load(path, allow_pickle=False) as z:
                head = json.loads(str(z["header"]))
                arrays = {k: z[k] for k in self._ARRAYS}
            k = len(arrays["cycle"])
            if not all(a.shape == (k, *tail) for a, tail in zip(arrays.values(), ((2,), (2,), (4,), ()))):
                return None
            return RunData(**arrays, reason=str(head["reason"]), safety_text=str(head["safety_text"]),
                           wall=float(head["wall"]), cached=True)
        except (OSError, EOFError, zipfile.BadZipFile, ValueError, KeyError, TypeError, IndexError):
            return None

    def put(self, key: str, run: RunData) -> Path:
        """Store ``run`` under ``key`` (whole or not at all: :func:`rtctrl.outfiles.replace_atomically`);
        :class:`~rtctrl.errors.OutputError` (one line) when the folder cannot take it."""
        head = json.dumps({"reason": run.reason, "safety_text": run.safety_text, "wall": run.wall})
        with output_errors(self.folder):
            self.folder.mkdir(parents=True, exist_ok=True)
            return replace_atomically(self.path(key), lambda fh: np.savez(
                fh, header=np.array(head), **{k: getattr(run, k) for k in self._ARRAYS}))
