"""Benchmarks of rtctrl.aniso: robot design time, Clarabel vs SCS, aniso_norm vs system size.

    python benchmarks/bench_aniso.py            # default (~1 min)
    python benchmarks/bench_aniso.py --quick    # fewer repetitions

Prints medians (and max) of wall times. Design times are in-process after the
cvxpy import, whose cost is measured separately in a fresh interpreter.
"""
from __future__ import annotations

import argparse
import math
import statistics
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from rtctrl.assembly import resolved  # noqa: E402


#: SCS needs 13-21 s (default 100000 iterations) on the H∞ problems and still ends
#: "inaccurate"; the cap keeps the benchmark under 2 minutes.
SCS_MAX_ITERS = 5000


def _med(xs):
    return statistics.median(xs), max(xs)


def _plant(cfg):
    """The robot's generalised plant of ``cfg`` (as :func:`rtctrl.assembly.load_design` builds it)."""
    from rtctrl.aniso.robot_design import robot_plant
    from rtctrl.model import Robot

    return robot_plant(Robot(cfg.robot), cfg.loop.period, cfg.design, cfg.disturbance)


def bench_import() -> None:
    ts = []
    for _ in range(3):
        t = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import cvxpy"], check=True)
        t_cvx = time.perf_counter() - t
        t = time.perf_counter()
        subprocess.run([sys.executable, "-c", "pass"], check=True)
        ts.append(t_cvx - (time.perf_counter() - t))
    print(f"import cvxpy (fresh interpreter, minus bare start-up): median {_med(ts)[0]:.2f} s")


def bench_design(reps: int) -> None:
    import rtctrl.config
    from rtctrl.aniso.robot_design import design_all

    cfg = resolved(rtctrl.config.load(REPO / "config" / "default.yaml", ["design.cache=false"]))
    P = _plant(cfg)
    import cvxpy  # noqa: F401  (import outside the timing)
    totals, per = [], {}
    for _ in range(reps):
        d = design_all(cfg.design, P)
        totals.append(d.design_time)
        for r in d.records():
            per.setdefault((r.kind, r.problem), []).append((r.total_time, r.solve_time, r.formulation))
    med, mx = _med(totals)
    print(f"\nrobot default design (3 kinds x reference law + output feedback + estimator), "
          f"{reps} runs: median {med:.2f} s, max {mx:.2f} s  (target <= 3 s)")
    print(f"  {'kind':5} {'problem':16} {'total[s]':>9} {'solver[s]':>9}  formulation")
    for (kind, prob), rows in per.items():
        print(f"  {kind:5} {prob:16} {statistics.median(r[0] for r in rows):9.3f} "
              f"{statistics.median(r[1] for r in rows):9.3f}  {rows[-1][2]}")
    by_problem = {}
    for (kind, prob), rows in per.items():
        by_problem.setdefault(prob, 0.0)
        by_problem[prob] += statistics.median(r[0] for r in rows)
    print("  per problem (sum over kinds): " +
          ", ".join(f"{k} {v:.2f} s" for k, v in by_problem.items()))


def bench_solvers(reps: int) -> None:
    from threadpoolctl import threadpool_limits

    import rtctrl.config
    from rtctrl.aniso import synthesis as syn
    from rtctrl.aniso.classical import kalman

    cfg = resolved(rtctrl.config.load(REPO / "config" / "default.yaml"))     # design.a: auto -> a number
    P = _plant(cfg)
    Ts, a = cfg.loop.period, cfg.design.a
    wgt = 1.0 / np.sqrt(np.diag(kalman(P).Sigma))  # same weighting as the robot design
    Pf = P.replace(C_e=wgt[:, None] * P.C_e)
    cases = [("SF", syn.synthesize_state_feedback, P, "h2"),
             ("OF", syn.synthesize_output_feedback, P, "h2"),
             ("filter", syn.synthesize_filter, Pf, "kalman")]
    print(f"\nClarabel vs SCS on the robot (scaled, delta form, Ts = {Ts:g} s); "
          f"median of {reps}; gap = gamma/achieved - 1")
    print(f"  {'problem':7} {'a':>5} {'solver':9} {'total[s]':>9} {'solver[s]':>9} {'status':19} "
          f"{'gamma':>12} {'achieved':>12} {'gap':>9}")
    for name, fn, plant, sc in cases:
        for lvl in (0.0, a, math.inf):
            kw = {}
            if math.isinf(lvl):
                kw = ({"recondition": True, "recondition_slack": cfg.design.hinf_recondition_slack}
                      if name == "OF" else ({"center": cfg.design.hinf_center_slack} if name == "SF" else {}))
            for solver in ("CLARABEL", "SCS"):
                tt, st, res = [], [], None
                for _ in range(reps):
                    with warnings.catch_warnings(), threadpool_limits(1):
                        warnings.simplefilter("ignore")
                        opts = {"max_iters": SCS_MAX_ITERS} if solver == "SCS" else None
                        res = fn(plant, lvl, solver=solver, scaling=sc, delta=Ts, solver_options=opts,
                                 **kw)
                    tt.append(res.total_time)
                    st.append(res.solve_time)
                g = f"{res.gamma:12.5e}" if res.gamma is not None else f"{'-':>12}"
                ach = f"{res.achieved:12.5e}" if res.achieved is not None else f"{'-':>12}"
                gap = f"{res.relative_gap:9.1e}" if res.relative_gap is not None else f"{'-':>9}"
                lv = "inf" if math.isinf(lvl) else f"{lvl:g}"
                print(f"  {name:7} {lv:>5} {solver:9} {statistics.median(tt):9.3f} "
                      f"{statistics.median(st):9.3f} {res.status:19} {g} {ach} {gap}")


def bench_norm(reps: int) -> None:
    from threadpoolctl import threadpool_limits

    from rtctrl.aniso import StateSpace, aniso_norm, h2_norm, hinf_norm

    print(f"\naniso_norm / hinf_norm / h2_norm time vs size (m = p = n/2, D != 0), median of {reps} [ms]")
    print(f"  {'n':>3} {'a=0.5':>9} {'a=5':>9} {'hinf':>9} {'h2':>9}   (aniso_norm at a=0.5 with "
          f"multi-threaded BLAS: ms)")
    for n in (4, 8, 16):
        r = np.random.default_rng(n)
        A = r.standard_normal((n, n))
        A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
        m = n // 2
        sys_ = StateSpace(A, r.standard_normal((n, m)), r.standard_normal((m, n)),
                          0.3 * r.standard_normal((m, m)))
        row = []
        for f in (lambda: aniso_norm(sys_, 0.5), lambda: aniso_norm(sys_, 5.0),
                  lambda: hinf_norm(sys_), lambda: h2_norm(sys_)):
            ts = []
            for _ in range(reps):
                t = time.perf_counter()
                f()
                ts.append(time.perf_counter() - t)
            row.append(statistics.median(ts) * 1e3)
        # the same call with BLAS threads left alone (the decorator is bypassed)
        raw = aniso_norm.__wrapped__
        with threadpool_limits(limits=None):
            ts = []
            for _ in range(max(1, reps // 2)):
                t = time.perf_counter()
                raw(sys_, 0.5)
                ts.append(time.perf_counter() - t)
        print(f"  {n:3d} {row[0]:9.1f} {row[1]:9.1f} {row[2]:9.2f} {row[3]:9.2f}   "
              f"{statistics.median(ts) * 1e3:9.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = ap.parse_args()
    reps = 1 if args.quick else 3
    bench_import()
    bench_design(reps)
    bench_solvers(1 if args.quick else 2)
    bench_norm(3 if args.quick else 7)


if __name__ == "__main__":
    main()
