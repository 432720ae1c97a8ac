"""Benchmark of the robot model: one model update per control cycle, and offline simulation speed.

Prints, side by side:
* one model update = A_c, B_c evaluation + ZOH discretisation, median / p99 per call in us:
  the RT path ``sdc_discrete_into`` (scalar model terms + structured closed-form ZOH),
  the reference path (``sdc_continuous`` + scipy.linalg.expm of the 8x8 block matrix),
  Euler, and the pieces (model terms, dynamics, FK, reference window); with the largest
  difference between the structured ZOH and expm over the sampled states;
* offline simulation (``rtctrl simulate``; here :func:`rtctrl.compare.runner.run_controller`
  over :func:`rtctrl.assembly.simulate`: the daemon's loop on a simulated clock, sim drives,
  nonlinear plant, true-position sink) at the 2 ms period, 7 s simulated, as a multiple of real
  time (simulated / elapsed, and simulated / CPU time), for the computed-torque placeholder and
  for the default controller, beside the targets (30x, 20x); with ``--baseline REV`` (default
  7ee36cb, the revision before issue 12's simulation work; ``--baseline none`` skips it) the same
  runs on REV's tree (``git archive``, benchmarks/baseline.py) in fresh interpreters
  (benchmarks/sim_probe.py), alternating the trees round by round, with the ratio after/before
  of the medians and the largest difference between the two trees' trajectories (both trees
  run the work tree's resolved values of the settings whose defaults changed: :data:`SAME_SETTINGS`).
BLAS is pinned to one thread (threadpoolctl), as in the real-time process.

    python benchmarks/bench_model.py [--quick | --full] [--baseline REV|none] [--rounds N] [--simulation]
"""
from __future__ import annotations

import argparse
import gc
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rtctrl import config  # noqa: E402
from rtctrl.assembly import build_controller  # noqa: E402
from rtctrl.compare.runner import run_controller  # noqa: E402
from rtctrl.model import Robot  # noqa: E402
from rtctrl.model.trajectory import Reference  # noqa: E402

import baseline  # noqa: E402  (benchmarks/baseline.py, beside this file)

#: (label, controller.kind, target x real time) of the simulation figures
SIM_KINDS = (("computed torque", "computed_torque", 30.0), ("default controller (mpc_ha_reference)",
                                                            "mpc_ha_reference", 20.0))
SIM_PROBE = Path(__file__).resolve().parent / "sim_probe.py"
#: settings whose defaults changed after 7ee36cb (eae56eb: a coloured disturbance, the design level
#: and the estimator ``auto``): the before/after runs pass the work tree's resolved values to both
#: trees, so that both simulate the same disturbance and controller (else the trajectory check
#: compares two configurations); the default solver changed too (riccati, was cholesky: the same
#: optimum to round-off), so the default controller differs by ~1e-13
SAME_SETTINGS = ("disturbance.alpha", "disturbance.alpha_a", "disturbance.alpha_y", "design.a",
                 "controller.estimator")


def _time(fn, args_list, repeat):
    """Per-call durations (us) of fn(*args) cycling over args_list."""
    n = len(args_list)
    out = np.empty(repeat)
    clock = time.perf_counter_ns
    for i in range(repeat):
        a = args_list[i % n]
        t0 = clock()
        fn(*a)
        out[i] = clock() - t0
    return out / 1e3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--quick", action="store_true", help="fewer samples (default)")
    g.add_argument("--full", action="store_true", help="more samples")
    ap.add_argument("--baseline", default="7ee36cb",
                    help="revision to compare the simulation with (default 7ee36cb; 'none' skips it)")
    ap.add_argument("--rounds", type=int, default=None, help="simulation rounds (default 3, --full 5)")
    ap.add_argument("--simulation", action="store_true", help="only the simulation figures")
    args = ap.parse_args()
    if args.simulation:
        simulation(args.rounds or (5 if args.full else 3), None if args.baseline == "none" else args.baseline)
        return 0
    repeat = 100_000 if args.full else 20_000

    robot, ref = Robot(), Reference()
    Ts = 0.002
    # states along the S run (positions and velocities of the reference)
    ts = np.linspace(0.0, ref.t_end, 997)
    states = [np.r_[ref.sample(t)[0], ref.sample(t)[1]] for t in ts]
    A, B = np.empty((4, 4)), np.empty((4, 4))
    theta = [(robot.ik(x[:2]),) for x in states]
    win = np.empty((20, 2))

    # accuracy of the structured ZOH against expm over the same states
    dev = max(max(np.abs(a - b).max() / np.abs(b).max() for a, b in
                  zip(robot.sdc_discrete(x, Ts), robot.sdc_discrete(x, Ts, method="expm"))) for x in states)

    cases = [
        ("model update, RT path: sdc_discrete_into (terms + structured ZOH)",
         lambda x: robot.sdc_discrete_into(x, Ts, A, B), [(x,) for x in states]),
        ("model update, reference: sdc_continuous + scipy expm (8x8)",
         lambda x: robot.sdc_discrete(x, Ts, method="expm"), [(x,) for x in states]),
        ("model update, Euler: sdc_discrete(method='euler')",
         lambda x: robot.sdc_discrete(x, Ts, method="euler"), [(x,) for x in states]),
        ("  piece: model terms M, D, G (scalar)", lambda x: robot.terms(x[0], x[1], x[2], x[3]),
         [(x,) for x in states]),
        ("  piece: dynamics(x, u)", lambda x: robot.dynamics(x, np.zeros(4)), [(x,) for x in states]),
        ("  piece: fk(theta) (LS + 3 Gauss-Newton)", robot.fk, theta),
        ("  piece: reference window_into(k, N=20)", lambda k: ref.window_into(k, 20, Ts, win),
         [(k,) for k in range(0, 3500, 7)]),
    ]
    print(f"model benchmark: BLAS threads pinned to 1, {repeat} calls per case, Ts = {Ts * 1e3:g} ms")
    print(f"{'case':68s} {'median us':>10s} {'p99 us':>9s} {'max us':>9s}")
    with threadpool_limits(1):
        gc.collect()
        gc.disable()
        try:
            for name, fn, arglist in cases:
                _time(fn, arglist, min(repeat, 2000))          # warm-up
                d = _time(fn, arglist, repeat)
                print(f"{name:68s} {np.median(d):10.1f} {np.percentile(d, 99):9.1f} {d.max():9.1f}")
        finally:
            gc.enable()
        print(f"structured ZOH vs expm: max relative difference {dev:.2e} over {len(states)} states on the S")
        print("target: model update p99 <= 100 us")
    print()
    simulation(args.rounds or (5 if args.full else 3), None if args.baseline == "none" else args.baseline)
    return 0


def _same_settings() -> list[str]:
    """``key=value`` overrides of :data:`SAME_SETTINGS`: the work tree's default values, resolved."""
    from rtctrl.assembly import resolved

    cfg = resolved(config.load(None, []))
    out = []
    for key in SAME_SETTINGS:
        section, name = key.split(".")
        value = getattr(getattr(cfg, section), name)
        out.append(f"{key}={json.dumps(list(value) if isinstance(value, tuple) else value)}")
    return out


def _probe(tree: Path, kind: str, out: Path, settings: list[str]) -> dict:
    """One timed simulation of ``kind`` on ``tree`` in a fresh interpreter (benchmarks/sim_probe.py)."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONSTARTUP", "PYTHONHOME")}
    env.update(baseline.BLAS_ENV, PYTHONPATH=str(tree), PYTHONDONTWRITEBYTECODE="1")
    subprocess.run([sys.executable, str(SIM_PROBE), "--kind", kind, "--out", str(out), "--root", str(tree),
                    *(f"--set={s}" for s in settings)], env=env, cwd=str(tree), check=True, stdout=subprocess.DEVNULL)
    with np.load(out) as d:
        res = {"meta": json.loads(str(d["meta"])), "records": d["records"], "position": d["position"]}
    out.unlink()
    return res


def _largest_difference(a: dict, b: dict) -> float:
    """Largest absolute difference between two runs' true positions and numeric record fields
    other than the timing ones (inf when the runs differ in length)."""
    ra, rb = a["records"], b["records"]
    if len(ra) != len(rb) or a["position"].shape != b["position"].shape:
        return float("inf")
    worst = float(np.max(np.abs(a["position"] - b["position"]), initial=0.0))
    for name in ("theta", "y", "xhat", "r", "u_r", "u_a", "u", "sqrt_j", "command_age"):
        worst = max(worst, float(np.max(np.abs(ra[name] - rb[name]), initial=0.0)))
    return worst


def _loop_alone() -> tuple[float, float]:
    """(wall, CPU) x real time of the offline loop of the default run (7 s, the simulated clock, the
    offline gc policy as :func:`rtctrl.assembly.simulate` sets it) with nothing to do in it."""
    import dataclasses

    import probe  # noqa: E402  (benchmarks/probe.py: the zero-cost stand-ins of the loop benchmarks)

    from rtctrl.assembly import Assembly
    from rtctrl.loop.clock import SimulatedClock
    from rtctrl.loop.sinks import ArraySink

    cfg = config.load(None, [])
    cfg = dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, realtime=type(cfg.loop.realtime)(), gc="default"))
    parts = Assembly(cfg)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    res = parts.run(clock=SimulatedClock(), drives=probe.NullDrives(), controller=probe.NullController(parts.n_cycles),
                    sinks=[ArraySink(parts.n_cycles)])
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    return res.cycles * cfg.loop.period / wall, res.cycles * cfg.loop.period / cpu


def simulation(rounds: int, rev: str | None) -> None:
    """The simulation factor of both kinds (work tree, in this process) beside the targets, and with
    ``rev`` the same runs on REV's tree and the work tree in fresh interpreters, alternating."""
    print("offline simulation (rtctrl simulate: the daemon's loop on a simulated clock, sim drives, nonlinear "
          "plant), sine-S, Ts = 2 ms, 7 s simulated; x real time = simulated / elapsed wall (CPU) time, median "
          f"of {rounds} runs; load average {' '.join(f'{x:.2f}' for x in os.getloadavg())} on {os.cpu_count()} CPUs")
    print(f"  {'':40s} {'wall':>8s} {'CPU':>8s} {'target':>7s}")
    with threadpool_limits(1):
        for label, kind, target in SIM_KINDS:
            cfg = config.load(None, [f"controller.kind={kind}"])
            run_controller(cfg, duration=0.1)          # warm-up: imports, design cache, first calls
            speed = []
            for _ in range(rounds):
                controller = build_controller(cfg)
                wall0, cpu0 = time.perf_counter(), time.process_time()
                cycles = len(run_controller(cfg, controller=controller).records)
                wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
                speed.append((cycles * cfg.loop.period / wall, cycles * cfg.loop.period / cpu))
            sp = np.array(speed)
            print(f"  {label:40s} {np.median(sp[:, 0]):7.1f}x {np.median(sp[:, 1]):7.1f}x {target:6.0f}x")
        sp = np.array([_loop_alone() for _ in range(rounds)])
        print(f"  {'the loop alone (the ceiling, see below)':40s} {np.median(sp[:, 0]):7.1f}x "
              f"{np.median(sp[:, 1]):7.1f}x")
    print("  the loop alone: the same loop and records with a zero-cost controller on zero-cost drives "
          "(benchmarks/probe.py's stand-ins): no controller and plant can make a simulation faster")
    if rev is None:
        return
    commit = baseline.resolve(baseline.REPO, rev)
    settings = _same_settings()
    print(f"\nbefore = {rev} ({commit[:12]}, git archive), after = work tree (uncommitted changes included); "
          f"{rounds} rounds, a fresh interpreter per run, the trees alternating (before/after, after/before, ...), "
          "BLAS 1 thread; ratio = after/before of the median speeds; paired = median of the per-round ratios; "
          f"both trees with the work tree's {' '.join(settings)} (defaults changed since 7ee36cb)")
    print(f"  {'':40s} {'before CPU':>10s} {'after CPU':>10s} {'ratio':>6s} {'paired':>7s} {'wall ratio':>10s} "
          f"{'max |diff|':>10s}")
    with baseline.exported(baseline.REPO, commit) as old, tempfile.TemporaryDirectory(prefix="rtctrl-sim-") as tmp:
        trees = {"before": old, "after": baseline.REPO}
        for label, kind, _ in SIM_KINDS:
            got: dict[str, list[dict]] = {"before": [], "after": []}
            for r in range(rounds):
                for which in (("before", "after") if r % 2 == 0 else ("after", "before")):
                    got[which].append(_probe(trees[which], kind, Path(tmp) / f"{which}{r}.npz", settings))

            def factor(run: dict, key: str) -> float:
                return run["meta"]["cycles"] * run["meta"]["period"] / run["meta"][key]

            cpu = {w: np.array([factor(x, "cpu") for x in got[w]]) for w in got}
            wall = {w: np.array([factor(x, "wall") for x in got[w]]) for w in got}
            diff = max(_largest_difference(b, a) for b, a in zip(got["before"], got["after"]))
            print(f"  {label:40s} {np.median(cpu['before']):9.1f}x {np.median(cpu['after']):9.1f}x "
                  f"{np.median(cpu['after']) / np.median(cpu['before']):6.2f} "
                  f"{np.median(cpu['after'] / cpu['before']):7.2f} "
                  f"{np.median(wall['after']) / np.median(wall['before']):10.2f} {diff:10.1e}")
    print(f"  {baseline.loadavg()}")
    print("target: >= 30x real time for computed torque, >= 20x for the default controller (the factor "
          "rtctrl simulate prints: wall time); trajectories equal to the baseline's to 1e-12")


if __name__ == "__main__":
    sys.exit(main())
