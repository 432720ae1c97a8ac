"""One offline simulation (``rtctrl simulate``'s run) on the source tree on PYTHONPATH, for the
before/after figures of ``benchmarks/bench_model.py``.

Not a benchmark by itself: bench_model runs it in a fresh interpreter per tree, kind and round
(``PYTHONPATH=<tree>``, BLAS pinned to one thread; see ``benchmarks/baseline.py``), alternating
the trees. It builds the controller, warms the path up with a 0.1 s run, then times one
:func:`rtctrl.compare.runner.run_controller` of the configured run (wall: perf_counter, CPU:
process_time) and writes the times, the records and the true positions to ``--out`` (.npz),
so the parent can also check that both trees simulate the same trajectory.

    PYTHONPATH=<tree> python benchmarks/sim_probe.py --kind computed_torque --out F.npz [--root <tree>]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

#: as in benchmarks/probe.py: an editable install's finder would map the packages to ITS checkout
sys.meta_path[:] = [f for f in sys.meta_path if not str(getattr(f, "__module__", "")).startswith("__editable__")]


def _check_root(root: Path) -> None:
    """Every loaded module of the project's packages comes from ``root``."""
    for name, mod in list(sys.modules.items()):
        if name.split(".")[0] in ("rtctrl", "drivers", "sim_hw") and getattr(mod, "__file__", None):
            f = Path(mod.__file__).resolve()
            if root not in f.parents:
                raise RuntimeError(f"sim_probe: {name} was imported from {f}, not from {root}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kind", required=True, help="controller.kind")
    ap.add_argument("--out", type=Path, required=True, help=".npz to write")
    ap.add_argument("--root", type=Path, default=None, help="the tree the packages must come from")
    ap.add_argument("--set", action="append", default=[], help="config override key.path=value (repeatable)")
    args = ap.parse_args()
    from threadpoolctl import threadpool_limits

    from rtctrl import config
    from rtctrl.assembly import build_controller
    from rtctrl.compare.runner import run_controller

    cfg = config.load(None, [f"controller.kind={args.kind}", *args.set])
    with threadpool_limits(1):
        run_controller(cfg, duration=0.1)            # imports, design cache, first calls
        controller = build_controller(cfg)
        wall0, cpu0 = time.perf_counter(), time.process_time()
        out = run_controller(cfg, controller=controller)
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    if args.root is not None:
        _check_root(args.root.resolve())
    meta = {"kind": args.kind, "cycles": len(out.records), "period": cfg.loop.period, "wall": wall, "cpu": cpu,
            "reason": out.reason}
    np.savez(args.out, meta=json.dumps(meta), records=out.records, position=out.position)
    return 0


if __name__ == "__main__":
    sys.exit(main())
