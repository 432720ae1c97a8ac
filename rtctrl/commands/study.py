"""``rtctrl study --out DIR --kinds K1,K2 --disturbances D1,D2 --seeds N``: the paper's claim, tested fairly.

Every (kind, disturbance, seed) runs on the nonlinear plant (with the comparison's model
mismatch unless ``--plant config``) through the daemon's loop, paired with its undisturbed
twin; the runs execute on Dask (a LocalCluster of one worker process per core, ``--workers``
to change, ``--workers 0`` in this process, ``--scheduler tcp://HOST:8786`` for an existing
cluster, see docs/study.md) and are cached under a hash of their configuration in
``--cache`` (default DIR/cache): a repeated study is served from the cache. Writes into DIR
``runs.csv``, ``summary.csv``, ``disturbances.json``, ``report.md`` and figures
(:mod:`rtctrl.study.outputs`). ``--pareto`` adds the weight grid of the MPC kinds (Pareto
fronts over q_u and q_du), ``--tune`` first calibrates ``mpc_tuned`` on seeds disjoint from the
evaluation seeds (:mod:`rtctrl.study.grid`). Exit code 1 when a run failed (the others still ran).
"""
from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

from rtctrl.errors import ConfigError

if TYPE_CHECKING:
    from rtctrl.config import Config
    from rtctrl.study.runner import Grid


def add_arguments(p: argparse.ArgumentParser) -> None:
    from rtctrl.commands.options import output_folder

    p.add_argument("--out", metavar="DIR", type=output_folder, required=True, help="output folder (created if missing)")
    p.add_argument("--kinds", metavar="K1,K2", default="mpc,mpc_ha_reference",
                   help="comma-separated controller kinds (default: mpc,mpc_ha_reference)")
    p.add_argument("--disturbances", metavar="D1,D2", default="white,ar:0.9/0,ar:0.9",
                   help="comma-separated disturbance specs: white, ar, ar:ALPHA, ar:ALPHA_A/ALPHA_Y, statespace, "
                        "worst_case, worst_case:KIND (default: white,ar:0.9/0,ar:0.9; worst_case needs a numeric "
                        "design.a, e.g. --set design.a=0.5)")
    p.add_argument("--seeds", type=int, default=10, help="number of seeds: disturbance.seed + 0..N-1 (default 10)")
    p.add_argument("--workers", type=int, default=None,
                   help="LocalCluster worker processes (default: one per core; 0 = run in this process)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="an existing Dask scheduler, e.g. tcp://127.0.0.1:8786 (no LocalCluster)")
    p.add_argument("--cache", metavar="DIR", type=output_folder, default=None,
                   help="run cache folder (default: OUT/cache)")
    p.add_argument("--plant", choices=("mismatch", "config"), default="mismatch",
                   help="mismatch (default): the comparison's model mismatch; config: the plant section as configured")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (default: one on a terminal)")
    p.add_argument("--pareto", action="store_true",
                   help="also run the weight grid of the MPC kinds (mpc, mpc_ha_attenuation: q_u; mpc_ha_reference: "
                        "q_u x q_du), each point over every disturbance and seed: pareto.csv, study_pareto.png")
    p.add_argument("--q-u", metavar="V1,V2", default="3e-4,1e-3,3e-3",
                   help="q_u grid (every drive's square-root torque weight) of --pareto and --tune "
                        "(default 3e-4,1e-3,3e-3)")
    p.add_argument("--q-du", metavar="V1,V2", default="0,2e-4,1e-3",
                   help="q_du grid of --pareto (mpc_ha_reference's weight on u - u_Ha; default 0,2e-4,1e-3)")
    p.add_argument("--pareto-objectives", metavar="TRACK,EFFORT", default="e_norm_rms,u_rms",
                   help="the two metrics of the Pareto fronts, both lower-better (default e_norm_rms,u_rms; "
                        "e.g. d_e_norm_rms,d_u_rms for the disturbance-induced ones)")
    p.add_argument("--tune", action="store_true",
                   help="first calibrate mpc_tuned's q_u over the --q-u grid per disturbance on --tune-seeds "
                        "calibration seeds after the evaluation seeds (disjoint), then evaluate it with the "
                        "chosen weights (mpc_tuned is added to --kinds): tuning.csv, tuned.json")
    p.add_argument("--tune-seeds", type=int, default=3, metavar="M",
                   help="calibration seeds of --tune: disturbance.seed + N .. + N + M - 1 (default 3)")
    p.add_argument("--tune-metric", default="z_rms", metavar="METRIC",
                   help="metric --tune minimises (mean over the calibration seeds; default z_rms)")


def _list(text: str, option: str) -> tuple[str, ...]:
    items = tuple(t.strip() for t in text.split(",") if t.strip())
    if not items:
        raise ConfigError(option, f"needs at least one item, got {text!r}")
    return items


def _numbers(text: str, option: str) -> tuple[float, ...]:
    try:
        return tuple(float(t) for t in _list(text, option))
    except ValueError:
        raise ConfigError(option, f"must be comma-separated numbers, got {text!r}") from None


def _grid(args: argparse.Namespace) -> Grid:
    from rtctrl.study.analysis import COLUMNS
    from rtctrl.study.grid import check_grid
    from rtctrl.study.runner import Grid

    objectives = _list(args.pareto_objectives, "--pareto-objectives")
    for option, names in (("--pareto-objectives", objectives), ("--tune-metric", (args.tune_metric,))):
        bad = [n for n in names if n not in COLUMNS]
        if bad:
            raise ConfigError(option, f"unknown metric {bad[0]!r} (metrics: {', '.join(COLUMNS)})")
    if len(objectives) != 2:
        raise ConfigError("--pareto-objectives", f"needs two metrics TRACK,EFFORT, got {args.pareto_objectives!r}")
    if args.tune_seeds < 1:
        raise ConfigError("--tune-seeds", f"must be >= 1, got {args.tune_seeds}")
    return Grid(q_u=check_grid(_numbers(args.q_u, "--q-u"), "--q-u", False),
                q_du=check_grid(_numbers(args.q_du, "--q-du"), "--q-du", True), pareto=args.pareto,
                objectives=(objectives[0], objectives[1]), tune=args.tune, tune_seeds=args.tune_seeds,
                tune_metric=args.tune_metric)


def run(args: argparse.Namespace, cfg: Config) -> int:
    from rtctrl.compare.runner import MISMATCH, with_mismatch
    from rtctrl.control.settings import KINDS
    from rtctrl.outfiles import output_errors
    from rtctrl.study.outputs import write_outputs
    from rtctrl.study.runner import run_study

    kinds = _list(args.kinds, "--kinds")
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        raise ConfigError("--kinds", f"must be a comma-separated list of {', '.join(KINDS)}; got {args.kinds!r}")
    disturbances = _list(args.disturbances, "--disturbances")
    grid = _grid(args)
    if grid.tune and "mpc_tuned" not in kinds:
        kinds += ("mpc_tuned",)
    if args.workers is not None and args.workers < 0:
        raise ConfigError("--workers", f"must be >= 0, got {args.workers}")
    if args.workers == 0 and args.scheduler:
        raise ConfigError("--workers", "0 (this process) and --scheduler exclude each other")
    out = args.out                     # a folder, or none yet (options.output_folder)
    scfg = with_mismatch(cfg, MISMATCH if args.plant == "mismatch" else None)
    res = run_study(scfg, kinds, disturbances, args.seeds, args.cache or out / "cache", workers=args.workers,
                    scheduler=args.scheduler, progress=False if args.no_progress else None, grid=grid)
    with output_errors(out):
        paths = write_outputs(out, res)
    sims = res.executed + res.from_cache + res.failed
    print(f"study: {len(res.rows)} runs, {sims} simulations with the twins: {res.executed} executed on "
          f"{res.mode} ({res.workers} worker(s), {res.wall:.1f} s), {res.from_cache} from the cache, "
          f"{res.failed} failed")
    for name, d in res.disturbances.items():
        print(f"  {name}: model {d['model']}, mean anisotropy {d['mean_anisotropy']:.4g} nat/step, "
              f"designs at a = {d['design_a']:.4g}")
    for name, t in res.tuning.items():
        q = "none usable" if t["q_u"] is None else f"{t['q_u']:g}"
        print(f"  mpc_tuned under {name}: q_u = {q} ({t['metric']} {t['mean']:.4g} on seeds "
              f"{', '.join(map(str, t['seeds']))})")
    print(f"wrote {len(paths)} files to {out}/: " + ", ".join(p.name for p in paths))
    if res.failed:
        print(f"rtctrl study: {res.failed} run(s) failed; see {out / 'runs.csv'}", file=sys.stderr)
    return 1 if res.failed else 0
