"""``rtctrl design``: compute (or load from the cache) the H2 / H-inf / H_a designs and print a table."""
from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rtctrl.config import Config


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--force", action="store_true",
                   help="solve again even if a matching cached design exists (and overwrite it)")
    p.add_argument("--quiet", "-q", action="store_true", help="print only the table")


def run(args: argparse.Namespace, cfg: Config) -> int:
    from rtctrl.assembly import load_design

    def progress(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    designs = load_design(cfg, None if args.quiet else progress, force=args.force)
    x = ", ".join(f"{v:g}" for v in designs.x_op)
    print(f"designs at x* = [{x}], Ts = {designs.Ts:g} s, a = {designs.a:g}, key {designs.key[:16]}")
    print(designs.table())
    if cfg.design.estimated == "state":
        print("filter gamma/achieved: estimation error weighted by 1/(Kalman error std) per state (dimensionless)")
    kf = designs.kalman
    print(f"kalman (a = 0 estimator): |H| = {abs(kf.H).max():.4g}, "
          f"position error std = {kf.Sigma[0, 0] ** 0.5:.3e} m")
    if designs.from_cache:
        print(f"used cache {designs.path} (no solve)")
    elif designs.path:
        print(f"solved in {designs.design_time:.2f} s; stored {designs.path}")
    else:
        print(f"solved in {designs.design_time:.2f} s; not stored (design.cache is false)")
    return 0
