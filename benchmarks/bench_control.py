"""Per-cycle compute of every controller, modified / conventional MPC ratio, OSQP / DAQP on the same MPC.

Run:  python benchmarks/bench_control.py [--quick | --full] [--kalman-gains]

What is timed, all in one process with BLAS pinned to one thread (threadpoolctl):

1. ``controller.update()`` (FK of the four encoders + estimator + model update A(x̂), B(x̂)
   + law + torque limit + record) of every kind at the default period and horizon. Every
   kind runs the S with the disturbance in its own closed loop (own plant); the loops step
   in lockstep, by blocks of 25 cycles per kind in a rotating order, so machine noise hits
   all of them alike while each runs with warm caches (as alone in the real-time process).
2. The ratio modified MPC (mpc_ha_reference) / conventional MPC (mpc), per cycle (paired).
3. The MPC problem of the default controller (the same cost, the box on the first move),
   snapshot every few cycles, solved (a) by our structured Cholesky solve and (b) by OSQP
   (warm-started, matrices updated in place: what a user would do), at OSQP's default
   tolerances and at tight ones; accuracy = max |U − U_ours| / max |U_ours|.
4. ``controller.limits = horizon`` (the box on all N moves): the default kind on the S at a
   tight u_max (TIGHT_U_MAX), update() with and without the QP, and every QP it solved,
   captured in order, solved again by our in-cycle solver (DAQP workspace, warm-started),
   DAQP cold, OSQP (warm) and Clarabel (the reference for the accuracy).

Targets (issue 12): default controller p99 <= 150 µs on a quiet machine; modified /
conventional <= 1.10 (paired); issue 4: ours >= 3x OSQP at equal accuracy. The gains are the
SDP designs (rtctrl.aniso.robot_design) when available, else (or with --kalman-gains) the
classical LQR/Kalman gains.

Before/after (``--baseline REV``): ``controller.update()`` per kind (default: the default
kind mpc_ha_reference, mpc, ha and computed_torque; ``--kinds``) on REV's tree (exported to a
temporary directory) and on the work tree, in one run, in rounds; per round a fresh
interpreter per tree with BLAS pinned to one thread (benchmarks/probe.py; see
benchmarks/baseline.py), the two advancing the S alternately in ``--steps`` steps. Each kind
runs in its own closed loop on the sim backend, the kinds in rotating blocks of 25 cycles
as above; the SDP designs come from each tree's design cache (``--set design.cache_dir=DIR``
points both at DIR). Printed: median / p99 per kind and tree, the ratios after/before of the
pooled medians and p99 and the median of the ratios of back-to-back steps ("paired"), of
the wall time and of the thread's CPU time::

    python benchmarks/bench_control.py --baseline 9b788fb                  # 6 rounds x 7 s of the S (~1.5 min)
    python benchmarks/bench_control.py --baseline 9b788fb --seconds 3 --rounds 8 --kinds mpc_ha_reference mpc
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from threadpoolctl import threadpool_limits  # noqa: E402

import rtctrl.config  # noqa: E402
from drivers.base import Feedback  # noqa: E402
from rtctrl.assembly import build_controller, load_design  # noqa: E402
from rtctrl.control.factory import centre_plant, classical_gains, gains_from_design, make_controller  # noqa: E402
from rtctrl.record import new_records  # noqa: E402
from rtctrl.model import Robot  # noqa: E402
from rtctrl.model.disturbance import DisturbanceGenerator  # noqa: E402
from rtctrl.model.trajectory import Reference  # noqa: E402
from sim_hw.plant import Plant  # noqa: E402

BLOCK = 25          # cycles per kind before switching to the next kind
KINDS = ("mpc_ha_reference", "mpc_ha_reference/qr", "mpc_ha_reference/reduced", "mpc_ha_reference/horizon",
         "mpc_ha_attenuation", "mpc", "mpc/qr", "mpc/reduced", "mpc_tuned", "ha", "h2", "hinf", "computed_torque")
#: name suffix -> controller settings of that variant
VARIANTS = {"": {}, "qr": {"solver": "qr"}, "reduced": {"solver": "reduced"}, "horizon": {"limits": "horizon"}}
TIGHT_U_MAX = 0.04  # N m: the horizon-box benchmark's limit (the S then leaves the box in ~15 % of the cycles)


def with_controller(cfg, **kw):
    return dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, **kw))


def load_gains(cfg, kalman_only: bool):
    """(source text, function kind-config -> controller)."""
    robot, ref = Robot(cfg.robot), Reference(cfg.trajectory)
    design = None
    if not kalman_only:
        try:
            design = load_design(cfg)
        except Exception as exc:  # noqa: BLE001 - report and fall back
            print(f"# SDP design unavailable ({type(exc).__name__}: {exc}); using LQR/Kalman gains")
    source = "SDP designs (rtctrl.aniso.robot_design)" if design is not None else "LQR + Kalman gains"

    def make(c):
        if c.controller.kind == "computed_torque":
            return build_controller(c)
        gains = (gains_from_design(c.controller, design) if design is not None
                 else classical_gains(centre_plant(robot, c.loop.period, c.disturbance), True))
        return make_controller(c.controller, gains, robot=robot, reference=ref, period=c.loop.period,
                               u_max=c.robot.u_max)
    return source, make


def stats(us: np.ndarray) -> tuple[float, float, float]:
    return float(np.median(us)), float(np.percentile(us, 99)), float(us.max())


def run_cycles(cfg, make, steps: int):
    """Every kind in its own closed loop (own plant, same disturbance), advanced in lockstep by
    blocks of BLOCK cycles in a rotating order: machine noise hits all kinds alike, and each
    kind runs with warm caches as it would alone in the real-time process."""
    robot, ref = Robot(cfg.robot), Reference(cfg.trajectory)
    Ts = cfg.loop.period
    loops = {}
    for name in KINDS:
        kind, _, variant = name.partition("/")
        ctl = make(with_controller(cfg, kind=kind, **VARIANTS[variant]))
        plant = Plant(robot, cfg.plant, Ts, DisturbanceGenerator(cfg.disturbance, Ts, 7), 7)
        plant.reset(ref.p0)
        fb = Feedback(4)
        fb.angle[:] = plant.encoder_angles()
        ctl.reset(fb.angle.copy(), 0.0)
        loops[name] = (ctl, plant, fb, new_records(1)[0])
    times = {name: np.zeros(steps) for name in KINDS}
    snaps = []
    names = list(KINDS)
    clock = time.perf_counter_ns
    for b, k0 in enumerate(range(0, steps, BLOCK)):
        order = names[b % len(names):] + names[:b % len(names)]
        for name in order:
            ctl, plant, fb, rec = loops[name]
            for k in range(k0, min(k0 + BLOCK, steps)):
                fb.angle[:] = plant.encoder_angles()
                fb.velocity[:] = plant.drive_velocities()
                t0 = clock()
                u = ctl.update(k, fb, rec)
                times[name][k] = (clock() - t0) * 1e-3
                plant.step(u)
                if name == "mpc_ha_reference" and k % 10 == 5:
                    snaps.append((ctl.estimator.x_filt.copy(), ctl.A.copy(), ctl.B.copy(), ctl.R.copy()))
    ctl, _, fb, _ = loops["mpc_ha_reference"]
    return times, snaps, ctl, fb.angle.copy()


def bench_osqp(cfg, ctl, snaps, u_max):
    """Our structured solves vs OSQP on the same QPs (box on the first move), Cholesky as reference."""
    import osqp
    import scipy.sparse as sp

    from rtctrl.control.controllers import C_POS
    from rtctrl.control.mpc import MpcProblem

    cc = cfg.controller
    law = ctl.problem
    pbs = {s: MpcProblem(C_POS, 4, cc.horizon, cc.q_yr, cc.q_u, cc.q_du, law.K_x, law.K_r, solver=s,
                         keep_hessian=True) for s in ("cholesky", "reduced")}
    pb = pbs["cholesky"]
    nu = pb.nu
    ours = {s: [] for s in pbs}
    Us, Hs = [], []
    for s, p in pbs.items():                                 # one solver at a time: warm caches
        for x, A, B, R in snaps:
            t0 = time.perf_counter_ns()
            p.build(A, B)
            p.solve(x, R)
            ours[s].append((time.perf_counter_ns() - t0) * 1e-3)
    for x, A, B, R in snaps:
        pb.build(A, B)
        U = pb.solve(x, R)[0].copy()
        Us.append(U)
        H, g, _ = pb.qp_data()                               # the same Hessian (ours, not timed for OSQP)
        scale = 1.0 / np.mean(np.diag(H))                    # O(1) data for OSQP's tolerances
        Hs.append((scale * H, scale * g))
        red = pbs["reduced"]
        red.build(A, B)
        assert np.abs(red.solve(x, R)[0] - U).max() <= 1e-9 * np.abs(U).max()
    ours = {s: np.array(t) for s, t in ours.items()}
    P0 = sp.csc_matrix(np.triu(np.ones((nu, nu))))         # dense upper triangle pattern
    cols = np.repeat(np.arange(nu), np.diff(P0.indptr))
    rows = P0.indices
    Aeq = sp.csc_matrix(np.hstack([np.eye(4), np.zeros((4, nu - 4))]))
    lo, hi = -u_max * np.ones(4), u_max * np.ones(4)
    results = {}
    for label, settings in (("OSQP default (eps 1e-3)", {}),
                            ("OSQP tight (eps 1e-10)", {"eps_abs": 1e-10, "eps_rel": 1e-10,
                                                        "max_iter": 100000})):
        solver = osqp.OSQP()
        solver.setup(sp.csc_matrix((Hs[0][0][P0.indices, cols], P0.indices, P0.indptr), shape=(nu, nu)),
                     -Hs[0][1], Aeq, lo, hi, verbose=False, warm_starting=True, **settings)
        t_solve, err, iters = [], [], []
        for (H, g), U in zip(Hs, Us):
            t0 = time.perf_counter_ns()
            solver.update(Px=H[rows, cols], q=-g)
            res = solver.solve()
            t_solve.append((time.perf_counter_ns() - t0) * 1e-3)
            err.append(np.abs(res.x - U).max() / np.abs(U).max())
            iters.append(res.info.iter)
        results[label] = (np.array(t_solve), np.array(err), np.array(iters))
    return ours, results


def tight_loop(cfg, make, steps: int, capture: bool = False):
    """The default kind with limits = horizon at u_max = TIGHT_U_MAX on the disturbed S: update()
    times [µs], and (``capture``: a second, identical run) a copy (H, g, lb, ub) of every QP its
    limiter solved, in order (the warm-start sequence the loop sees)."""
    c = with_controller(cfg, limits="horizon")
    c = dataclasses.replace(c, robot=dataclasses.replace(c.robot, u_max=TIGHT_U_MAX))
    robot, ref = Robot(c.robot), Reference(c.trajectory)
    ctl = make(c)
    qp, qps = ctl.limiter._qp, []
    if capture:
        solve = qp.solve

        def copy_and_solve(H, g, U):
            qps.append((H.copy(), g.copy(), qp.lb.copy(), qp.ub.copy()))
            return solve(H, g, U)
        qp.solve = copy_and_solve
    plant = Plant(robot, c.plant, c.loop.period, DisturbanceGenerator(c.disturbance, c.loop.period, 7), 7)
    plant.reset(ref.p0)
    fb = Feedback(4)
    fb.angle[:] = plant.encoder_angles()
    ctl.reset(fb.angle.copy(), 0.0)
    rec = new_records(1)[0]
    times = np.zeros(steps)
    active = np.zeros(steps, dtype=bool)
    for k in range(steps):
        fb.angle[:] = plant.encoder_angles()
        n = qp.solves
        t0 = time.perf_counter_ns()
        u = ctl.update(k, fb, rec)
        times[k] = (time.perf_counter_ns() - t0) * 1e-3
        active[k] = qp.solves > n
        plant.step(u)
    return times, active, qps


def bench_horizon(qps):
    """The captured horizon-box QPs (min ½UᵀHU − gᵀU, lb <= U <= ub, N·m variables) by: ours (DAQP
    workspace, warm-started along the sequence, as in the cycle), DAQP cold (one-shot daqp.solve),
    OSQP (warm-started, matrices updated in place) and Clarabel (interior point, fresh per QP; tight
    tolerances: the reference). Returns {label: (times µs, max |U − U_ref| N m, iterations)}."""
    import clarabel
    import daqp
    import osqp
    import scipy.sparse as sp

    from rtctrl.control.torque_limits import HorizonBox

    nu = qps[0][0].shape[0]
    P0 = sp.csc_matrix(np.triu(np.ones((nu, nu))))
    cols = np.repeat(np.arange(nu), np.diff(P0.indptr))
    rows = P0.indices
    eye = sp.identity(nu, format="csc")
    # Clarabel and OSQP get H, g scaled to a unit mean diagonal: their tolerances are absolute and
    # this H is ~1e-6 (unscaled, Clarabel at tol 1e-12 leaves KKT residuals of 1e-7, U off by 3e-4 N m)
    qps_s = [(H / np.mean(np.diag(H)), g / np.mean(np.diag(H)), lb, ub) for H, g, lb, ub in qps]
    ref, t_cl, it_cl = [], [], []
    cl_set = clarabel.DefaultSettings()
    cl_set.verbose = False
    cl_set.tol_gap_abs = cl_set.tol_gap_rel = cl_set.tol_feas = 1e-12
    cones = [clarabel.NonnegativeConeT(2 * nu)]
    Acl = sp.vstack([eye, -eye], format="csc")
    for H, g, lb, ub in qps_s:
        t0 = time.perf_counter_ns()
        sol = clarabel.DefaultSolver(sp.csc_matrix(np.triu(H)), -g, Acl, np.concatenate([ub, -lb]), cones,
                                     cl_set).solve()
        t_cl.append((time.perf_counter_ns() - t0) * 1e-3)
        assert str(sol.status) == "Solved", sol.status
        ref.append(np.clip(np.array(sol.x), lb, ub))
        it_cl.append(sol.iterations)
    out = {}

    def record(label, ts, Us, its):
        out[label] = (np.array(ts), max(float(np.abs(U - r).max()) for U, r in zip(Us, ref)), np.array(its))

    qp = HorizonBox(nu, 8 * (nu // 4))
    U = np.empty(nu)
    ts, Us, its = [], [], []
    for H, g, lb, ub in qps:
        qp.lb[:], qp.ub[:] = lb, ub
        t0 = time.perf_counter_ns()
        ok = qp.solve(H, g, U) is not None
        ts.append((time.perf_counter_ns() - t0) * 1e-3)
        assert ok
        Us.append(U.copy())
        its.append(qp.iterations)
    record("ours: DAQP workspace, warm", ts, Us, its)
    ts, Us, its = [], [], []
    A0 = np.zeros((0, nu))
    for H, g, lb, ub in qps:
        t0 = time.perf_counter_ns()
        x, _, flag, info = daqp.solve(H, -g, A0, ub, lb, primal_tol=1e-10)
        ts.append((time.perf_counter_ns() - t0) * 1e-3)
        Us.append(np.array(x))
        its.append(info["iterations"])
    record("DAQP cold (daqp.solve)", ts, Us, its)
    for label, settings in (("OSQP default (eps 1e-3), warm", {}),
                            ("OSQP tight (eps 1e-10), warm", {"eps_abs": 1e-10, "eps_rel": 1e-10,
                                                              "max_iter": 100000, "polish": True})):
        H, g, lb, ub = qps_s[0]
        solver = osqp.OSQP()
        solver.setup(sp.csc_matrix((H[rows, cols], P0.indices, P0.indptr), shape=(nu, nu)), -g, eye, lb, ub,
                     verbose=False, warm_starting=True, **settings)
        ts, Us, its = [], [], []
        for H, g, lb, ub in qps_s:
            t0 = time.perf_counter_ns()
            solver.update(Px=H[rows, cols], q=-g, l=lb, u=ub)
            res = solver.solve()
            ts.append((time.perf_counter_ns() - t0) * 1e-3)
            Us.append(res.x)
            its.append(res.info.iter)
        record(label, ts, Us, its)
    out["Clarabel (reference, tol 1e-12)"] = (np.array(t_cl), 0.0, np.array(it_cl))
    return out


def breakdown(ctl, fb_angle, reps: int = 2000) -> list[tuple[str, float, float]]:
    """Median / p99 [µs] of the parts of the default controller's cycle, on one cycle's data."""
    est, pb = ctl.estimator, ctl.problem
    y = ctl.robot.fk(fb_angle)
    x = est.x_filt.copy()
    saved = (est.x_pred.copy(), est.x_filt.copy(), est.nu.copy(), est.x_nom.copy())
    u = ctl.u.copy()
    parts = {
        "FK (4 encoders -> y)": lambda: ctl.robot.fk(fb_angle),
        "estimator correct + predict": lambda: (est.correct(y), est.predict(ctl.A, ctl.B, u, u)),
        "model update A(x), B(x) (ZOH)": lambda: ctl.robot.sdc_discrete_into(x, ctl.Ts, ctl.A, ctl.B),
        f"build ({pb.solver}: {'nothing, all in solve' if pb.solver == 'riccati' else 'H, factor'})":
            lambda: pb.build(ctl.A, ctl.B),
        f"solve ({pb.solver})": lambda: pb.solve(x, ctl.R),
    }
    out = []
    for name, f in parts.items():
        ts = np.empty(reps)
        for i in range(reps):
            t0 = time.perf_counter_ns()
            f()
            ts[i] = (time.perf_counter_ns() - t0) * 1e-3
        out.append((name, float(np.median(ts)), float(np.percentile(ts, 99))))
    est.x_pred[:], est.x_filt[:], est.nu[:], est.x_nom[:] = saved
    return out


BASELINE_KINDS = ("mpc_ha_reference", "mpc", "ha", "computed_torque")


def before_after(args) -> int:
    """``--baseline REV``: controller.update() per kind, REV vs the work tree (see the module docstring)."""
    import baseline as bl

    commit = bl.resolve(bl.REPO, args.baseline)
    period = rtctrl.config.load(None, args.overrides).loop.period
    chunks = max(1, args.steps)
    per_step = max(BLOCK, int(round(args.seconds / period / chunks)))
    cycles = per_step * chunks
    probe_args = ["--cycles", str(cycles), "--kinds", *args.kinds, *[x for o in args.overrides for x in ("--set", o)]]
    steps = [("control", per_step)] * chunks
    print(bl.header(args.baseline, commit, args.rounds, len(steps)), flush=True)

    def report(r: int, label: str, got: list[dict], meta: dict) -> None:
        print(f"round {r + 1} {label:<6} update median " + ", ".join(
            f"{k} {np.median(bl.pooled([{'steps': got}], f'update_{k}_us')):.1f}" for k in args.kinds) + " us",
            flush=True)

    with bl.exported(bl.REPO, commit) as before_tree:
        runs = bl.rounds(args.rounds, {"before": before_tree, "after": bl.REPO}, "control", probe_args, steps, report)
    B, A = runs["before"], runs["after"]
    skip = 100                                               # warm-up of each round (as above)
    for rs in (B, A):                                        # only the first step of a round warms up
        for r in rs:
            r["steps"][0] = {k: v[skip:] for k, v in r["steps"][0].items()}
    med = np.median
    print(f"\ncontroller.update() [µs], {cycles} cycles per kind and round ({cycles * period:g} s of the S in "
          f"{chunks} steps of {per_step}; first {skip} of a round skipped), {args.rounds} rounds per tree, pooled;\n"
          f"sim backend, kinds in rotating blocks of {BLOCK}; paired = median over the back-to-back step pairs "
          f"of after/before of the step medians")
    print(f"{'kind':22s}{'before':>18s}{'after':>18s}{'after/before':>27s}")
    print(f"{'':22s}" + f"{'median':>9s}{'p99':>9s}" * 3 + f"{'paired':>9s}")
    default = rtctrl.config.default().controller.kind
    for suffix, clock in (("_us", "wall time (perf_counter)"), ("_cpu_us", "thread CPU time (thread_time)")):
        print(clock)
        for kind in args.kinds:
            key = f"update_{kind}{suffix}"
            b, a = bl.pooled(B, key), bl.pooled(A, key)
            pr = bl.paired(B, A, key, lambda x: float(med(x)))
            mark = "  <- default" if kind == default else ""
            print(f"{'  ' + kind:22s}{med(b):9.1f}{bl.pct(b, 99):9.1f}{med(a):9.1f}{bl.pct(a, 99):9.1f}"
                  f"{bl.ratio(med(a), med(b)):>9s}{bl.ratio(bl.pct(a, 99), bl.pct(b, 99)):>9s}"
                  f"{float(med(pr)):9.3f}{mark}")
    for tag, rs in (("before", B), ("after", A)):
        designs = sorted({d for r in rs for d in r["meta"]["design"]})
        print(f"{tag}: api {rs[0]['meta']['api']}; design: {'; '.join(designs) or 'none needed'}")
    if default in args.kinds:
        key = f"update_{default}_us"
        b99, a99 = bl.pct(bl.pooled(B, key), 99), bl.pct(bl.pooled(A, key), 99)
        print(f"\ndefault controller {default}: p99 before {b99:.1f} µs, after {a99:.1f} µs "
              f"(target <= {P99_TARGET_US:g} µs on a quiet machine: {'OK' if a99 <= P99_TARGET_US else 'MISSED'} "
              f"in this run; {bl.loadavg()})")
    print(startup_text())
    print(bl.loadavg())
    return 0


P99_TARGET_US = 150.0   # issue 12: default controller p99 on a quiet machine

_STARTUP_PROBE = """
import json, time
t0 = time.perf_counter()
from rtctrl import config, jit
from rtctrl.assembly import build_controller
t1 = time.perf_counter()
build_controller(config.load(None, []))
t2 = time.perf_counter()
print(json.dumps(dict(kernels=jit.STARTUP, import_rtctrl_s=t1 - t0, controller_s=t2 - t1)))
"""


def startup_cost() -> list[dict]:
    """Start-up of the default controller's compiled kernels in fresh interpreters: a cold numba cache
    (an empty NUMBA_CACHE_DIR: compile), then the same directory warm (load). [{kernels, ...}] x 2."""
    import json
    import os
    import subprocess
    import tempfile

    out = []
    with tempfile.TemporaryDirectory(prefix="rtctrl-numba-") as d:
        env = dict(os.environ, NUMBA_CACHE_DIR=d)
        for _ in ("cold", "warm"):
            res = subprocess.run([sys.executable, "-c", _STARTUP_PROBE], env=env, capture_output=True, text=True,
                                 check=True, cwd=str(Path(__file__).resolve().parents[1]))
            out.append(json.loads(res.stdout.strip().splitlines()[-1]))
    return out


def startup_text() -> str:
    """One paragraph: the kernels' start-up (all of it before the first cycle), cold and warm cache."""
    cold, warm = startup_cost()
    per = ", ".join(f"{name} {st['load_s']:.1f}" for name, st in cold["kernels"].items())
    return ("kernel start-up of the default controller (fresh interpreter, build_controller(), all before the "
            f"first cycle): cold cache (compile) {sum(st['load_s'] for st in cold['kernels'].values()):.1f} s "
            f"({per} s), controller made in {cold['controller_s']:.1f} s; warm cache (load) "
            f"{sum(st['load_s'] for st in warm['kernels'].values()):.2f} s, controller made in "
            f"{warm['controller_s']:.1f} s (all cache hits: {all(st['cached'] for st in warm['kernels'].values())})")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1500 cycles (3 s of the S)")
    ap.add_argument("--full", action="store_true", help="the whole S, 3500 cycles (default)")
    ap.add_argument("--kalman-gains", action="store_true", help="use the LQR/Kalman gains, skip the SDP designs")
    ap.add_argument("--baseline", metavar="REV", help="compare controller.update() of git revision REV (before) "
                    "with the work tree (after) in one run, interleaved in rounds")
    ap.add_argument("--rounds", type=int, default=6, help="with --baseline: rounds (default 6)")
    ap.add_argument("--seconds", type=float, default=7.0,
                    help="with --baseline: seconds of the S per kind and round (default 7 = the whole S)")
    ap.add_argument("--steps", type=int, default=7, help="with --baseline: each round is taken in this many "
                    "alternating steps per tree (default 7: 500 cycles each)")
    ap.add_argument("--kinds", nargs="+", default=list(BASELINE_KINDS), metavar="KIND",
                    help=f"with --baseline: kinds to time (default {' '.join(BASELINE_KINDS)})")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    help="with --baseline: config override key.path=value for both trees (repeatable)")
    args = ap.parse_args()
    if args.baseline:
        return before_after(args)
    steps = 1500 if args.quick else 3500
    threadpool_limits(1)
    cfg = rtctrl.config.default()
    source, make = load_gains(cfg, args.kalman_gains)
    cc = cfg.controller
    print(f"# bench_control: {steps} cycles, Ts = {cfg.loop.period * 1e3:g} ms, N = {cc.horizon}, "
          f"solver = {cc.solver}, estimator = {cc.estimator}/{cc.estimator_form}; gains: {source}; "
          f"BLAS threads pinned to 1")
    times, snaps, ctl, angle = run_cycles(cfg, make, steps)
    skip = 100                                               # warm-up (caches, first allocations)
    print("\nper-cycle compute, controller.update() (FK + estimator + model update + law + limit) [µs]")
    print(f"{'kind':24s} {'median':>8s} {'p99':>8s} {'max':>8s}")
    for name in KINDS:
        med, p99, mx = stats(times[name][skip:])
        mark = "  <- default" if name == cfg.controller.kind else ""
        print(f"{name:24s} {med:8.1f} {p99:8.1f} {mx:8.1f}{mark}")
    mod, conv = times["mpc_ha_reference"][skip:], times["mpc"][skip:]
    ratio = mod / conv
    print(f"\nmodified / conventional MPC: ratio of medians {np.median(mod) / np.median(conv):.3f}, "
          f"median of paired ratios {np.median(ratio):.3f}, ratio of p99 "
          f"{np.percentile(mod, 99) / np.percentile(conv, 99):.3f}   (target <= 1.10)")
    p99 = np.percentile(mod, 99)
    print(f"default controller p99 = {p99:.1f} µs (target <= {P99_TARGET_US:g} µs on a quiet machine): "
          f"{'OK' if p99 <= P99_TARGET_US else 'MISSED'}; {load_text()}")
    print(startup_text())

    print("\nparts of the default controller's cycle [µs] (median, p99)")
    for name, med, p in breakdown(ctl, angle):
        print(f"  {name:34s} {med:8.1f} {p:8.1f}")

    ours, osqp_res = bench_osqp(cfg, ctl, snaps, cfg.robot.u_max)
    print(f"\nsame MPC problem (mpc_ha_reference, {ctl.problem.nu} variables, box on the first move), "
          f"{len(snaps)} snapshots [µs]")
    print(f"{'solver':34s} {'median':>8s} {'p99':>8s} {'max rel err':>12s} {'iters':>6s} {'ours faster':>12s}")
    med_o, p99_o, _ = stats(ours["cholesky"])
    print(f"{'ours (build + Cholesky solve)':34s} {med_o:8.1f} {p99_o:8.1f} {'(reference)':>12s} {'-':>6s} {'':>12s}")
    med_r, p99_r, _ = stats(ours["reduced"])
    print(f"{'ours (build + force-space solve)':34s} {med_r:8.1f} {p99_r:8.1f} {'< 1e-9':>12s} {'-':>6s} {'':>12s}")
    for label, (t, err, it) in osqp_res.items():
        med, p99q, _ = stats(t)
        print(f"{label:34s} {med:8.1f} {p99q:8.1f} {err.max():12.2e} {int(np.median(it)):6d} "
              f"{med / med_o:11.1f}x")
    print("(OSQP times are update + solve only: the Hessian it is given comes from our build, not counted)")

    t_tight, active, _ = tight_loop(cfg, make, steps)
    _, _, qps = tight_loop(cfg, make, steps, capture=True)
    t_on, t_off = t_tight[skip:][active[skip:]], t_tight[skip:][~active[skip:]]
    print(f"\nlimits = horizon, u_max = {TIGHT_U_MAX} N m, default kind, {steps} cycles: the plan left the box in "
          f"{active.sum()} cycles; controller.update() [µs] median / p99: with the QP "
          f"{np.median(t_on):.1f} / {np.percentile(t_on, 99):.1f}, without {np.median(t_off):.1f} / "
          f"{np.percentile(t_off, 99):.1f}")
    res = bench_horizon(qps)
    print(f"the same {len(qps)} horizon-box QPs ({qps[0][0].shape[0]} variables, box on every move) [µs]")
    print(f"{'solver':34s} {'median':>8s} {'p99':>8s} {'max |dU| N m':>13s} {'iters':>6s} {'/ ours':>7s}")
    med_h = float(np.median(res["ours: DAQP workspace, warm"][0]))
    for label, (t, err, it) in res.items():
        print(f"{label:34s} {np.median(t):8.1f} {np.percentile(t, 99):8.1f} {err:13.1e} {int(np.median(it)):6d} "
              f"{np.median(t) / med_h:6.1f}x")
    print("(H and g come from our build in every case; errors against Clarabel at tol 1e-12 on the scaled QP;\n"
          " ours and DAQP cold: unscaled, as in the cycle)")
    print(load_text())
    return 0


def load_text() -> str:
    import os

    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg()) + f" on {os.cpu_count()} CPUs"


if __name__ == "__main__":
    raise SystemExit(main())
