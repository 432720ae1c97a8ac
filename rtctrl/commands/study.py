"""``rtctrl study --out DIR --kinds K1,K2 --disturbances D1,D2 --seeds N``: the paper's claim, tested fairly.

Every (kind, disturbance, seed) runs on the nonlinear plant (with the comparison's model
mismatch unless ``--plant config``) through the daemon's loop, paired with its undisturbed
twin; the runs execute on Dask (a LocalCluster of one worker process per core, ``--workers``
to change, ``--workers 0`` in this process, ``--scheduler tcp://HOST:8786`` for an existing
cluster, see docs/study.md) and are cached under a hash of their configuration in
``--cache`` (default DIR/cache): a repeated study is served from the cache. Writes into DIR
``runs.csv``, ``summary.csv``, ``disturbances.json``, ``report.md`` and figures
(:mod:`rtctrl.study.outputs`). Exit code 1 when a run failed (the others still ran).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from rtctrl.errors import ConfigError

if TYPE_CHECKING:
    from rtctrl.config import Config


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", metavar="DIR", required=True, help="output folder (created if missing)")
    p.add_argument("--kinds", metavar="K1,K2", default="mpc,mpc_ha_reference",
                   help="comma-separated controller kinds (default: mpc,mpc_ha_reference)")
    p.add_argument("--disturbances", metavar="D1,D2", default="white,ar:0.9,worst_case",
                   help="comma-separated disturbance specs: white, ar, ar:ALPHA, ar:ALPHA_A/ALPHA_Y, statespace, "
                        "worst_case, worst_case:KIND (default: white,ar:0.9,worst_case)")
    p.add_argument("--seeds", type=int, default=10, help="number of seeds: disturbance.seed + 0..N-1 (default 10)")
    p.add_argument("--workers", type=int, default=None,
                   help="LocalCluster worker processes (default: one per core; 0 = run in this process)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="an existing Dask scheduler, e.g. tcp://127.0.0.1:8786 (no LocalCluster)")
    p.add_argument("--cache", metavar="DIR", default=None, help="run cache folder (default: OUT/cache)")
    p.add_argument("--plant", choices=("mismatch", "config"), default="mismatch",
                   help="mismatch (default): the comparison's model mismatch; config: the plant section as configured")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (default: one on a terminal)")


def _list(text: str, option: str) -> tuple[str, ...]:
    items = tuple(t.strip() for t in text.split(",") if t.strip())
    if not items:
        raise ConfigError(option, f"needs at least one item, got {text!r}")
    return items


def run(args: argparse.Namespace, cfg: Config) -> int:
    from rtctrl.compare.runner import MISMATCH, with_mismatch
    from rtctrl.control.settings import KINDS
    from rtctrl.study.outputs import write_outputs
    from rtctrl.study.runner import run_study

    kinds = _list(args.kinds, "--kinds")
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        raise ConfigError("--kinds", f"must be a comma-separated list of {', '.join(KINDS)}; got {args.kinds!r}")
    disturbances = _list(args.disturbances, "--disturbances")
    if args.workers is not None and args.workers < 0:
        raise ConfigError("--workers", f"must be >= 0, got {args.workers}")
    if args.workers == 0 and args.scheduler:
        raise ConfigError("--workers", "0 (this process) and --scheduler exclude each other")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError("--out", f"{out} exists and is not a folder")
    scfg = with_mismatch(cfg, MISMATCH if args.plant == "mismatch" else None)
    res = run_study(scfg, kinds, disturbances, args.seeds, args.cache or out / "cache", workers=args.workers,
                    scheduler=args.scheduler, progress=False if args.no_progress else None)
    paths = write_outputs(out, res)
    sims = res.executed + res.from_cache + res.failed
    print(f"study: {len(res.rows)} runs, {sims} simulations with the twins: {res.executed} executed on "
          f"{res.mode} ({res.workers} worker(s), {res.wall:.1f} s), {res.from_cache} from the cache, "
          f"{res.failed} failed")
    for name, d in res.disturbances.items():
        print(f"  {name}: model {d['model']}, mean anisotropy {d['mean_anisotropy']:.4g} nat/step")
    print(f"wrote {len(paths)} files to {out}/: " + ", ".join(p.name for p in paths))
    if res.failed:
        print(f"rtctrl study: {res.failed} run(s) failed; see {out / 'runs.csv'}", file=sys.stderr)
    return 1 if res.failed else 0
