"""``rtctrl compare --out DIR``: every controller on the same plant, trajectory and disturbance.

Runs the controllers of :data:`rtctrl.compare.runner.KINDS` (or ``--kinds``) through
the daemon's loop on a simulated clock, on the nonlinear plant with the comparison's
model mismatch (:data:`rtctrl.compare.runner.MISMATCH`; ``--plant config`` keeps the
configured ``plant`` section), the configured 'S' reference and seeded disturbance,
and writes into DIR: ``metrics.csv``, ``metrics.md``, ``run_<kind>.png`` (paper Figs.
2-5), ``workspace.png`` (Fig. 6), ``disturbance.png`` (Fig. 7), ``summary.png`` and
``run_info.json``; ``--tradeoff`` adds weight sweeps (``tradeoff.csv``, ``tradeoff.png``).
``--tune`` first searches the tuned-MPC weights (:mod:`rtctrl.compare.tuning`) on a
calibration run with another seed, uses them and writes ``tuned.yaml``. Exit code 1 when a run ended in a safety stop.
"""
from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING, Any

from rtctrl.errors import ConfigError

if TYPE_CHECKING:
    from rtctrl.config import Config


def add_arguments(p: argparse.ArgumentParser) -> None:
    from rtctrl.commands.options import dpi_value, output_folder

    p.add_argument("--out", metavar="DIR", type=output_folder, required=True, help="output folder (created if missing)")
    p.add_argument("--kinds", metavar="K1,K2", default=None,
                   help="comma-separated controller kinds (default: all seven of the paper)")
    p.add_argument("--duration", type=float, default=None,
                   help="simulated time in s (default: loop.duration, else trajectory.t_end)")
    p.add_argument("--plant", choices=("mismatch", "config"), default="mismatch",
                   help="mismatch (default): the comparison's model mismatch on top of the plant section; "
                        "config: the plant section as configured")
    p.add_argument("--tune", action="store_true",
                   help="search the tuned-MPC weights first (calibration run, other seed) and use them")
    p.add_argument("--tradeoff", action="store_true",
                   help="also sweep the MPC's q_u and the proposed law's q_du: tradeoff.csv, tradeoff.png")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar on stderr (it is drawn only when stderr is a terminal)")
    p.add_argument("--dpi", type=dpi_value, default=None, metavar="N",
                   help="resolution of the PNG figures, dots per inch (default 80)")


def _kinds(text: str | None) -> tuple[str, ...]:
    from rtctrl.compare.runner import KINDS
    from rtctrl.control.settings import KINDS as ALL

    if text is None:
        return KINDS
    kinds = tuple(k.strip() for k in text.split(",") if k.strip())
    bad = [k for k in kinds if k not in ALL]
    if bad or not kinds:
        raise ConfigError("--kinds", f"must be a comma-separated list of {', '.join(ALL)}; got {text!r}")
    return kinds


def run(args: argparse.Namespace, cfg: Config) -> int:
    from rtctrl.assembly import load_design
    from rtctrl.compare.runner import MISMATCH, run_comparison, tradeoff, with_mismatch, write_outputs
    from rtctrl.compare.table import markdown
    from rtctrl.outfiles import output_errors, write_text

    kinds = _kinds(args.kinds)
    out = args.out                     # a folder, or none yet (options.output_folder)
    if args.duration is not None and not args.duration > 0:
        raise ConfigError("--duration", f"must be > 0, got {args.duration:g}")
    ccfg = with_mismatch(cfg, MISMATCH if args.plant == "mismatch" else None)
    design = load_design(ccfg)
    info: dict[str, Any] = {"plant_mode": args.plant}
    if args.tune:
        from rtctrl.compare.tuning import tune, with_tuned

        res = tune(ccfg, design, duration=args.duration,
                   log=None if args.no_progress else (lambda s: print(s, file=sys.stderr)))
        ccfg = with_tuned(ccfg, res.q_yr, res.q_u)
        with output_errors(out):
            out.mkdir(parents=True, exist_ok=True)
            write_text(out / "tuned.yaml", res.yaml_snippet())
        info["tuning"] = {"criterion": res.criterion, "q_yr": res.q_yr, "q_u": res.q_u, "seed": res.seed,
                          "baseline": res.baseline, "evaluations": res.evaluations}
        print(res.yaml_snippet())
    runs = run_comparison(ccfg, kinds, design=design, duration=args.duration, progress=not args.no_progress)
    sweep = tradeoff(ccfg, design, duration=args.duration, progress=not args.no_progress) if args.tradeoff else None
    with output_errors(out):
        paths = write_outputs(out, ccfg, runs, sweep=sweep, extra_info=info, dpi=args.dpi)
    print(markdown({r.kind: r.metrics for r in runs}, phases=("all",)))
    print(f"wrote {len(paths)} files to {out}/: " + ", ".join(p.name for p in paths))
    stopped = [r for r in runs if r.reason == "safety"]
    for r in stopped:
        print(f"rtctrl compare: {r.kind} ended in a safety stop: {r.safety_text}", file=sys.stderr)
    return 1 if stopped else 0
