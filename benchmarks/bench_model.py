"""Benchmark of the robot model: one model update per control cycle, and offline simulation speed.

Prints, side by side:
* one model update = A_c, B_c evaluation + ZOH discretisation, median / p99 per call in us:
  the RT path ``sdc_discrete_into`` (scalar model terms + structured closed-form ZOH),
  the reference path (``sdc_continuous`` + scipy.linalg.expm of the 8x8 block matrix),
  Euler, and the pieces (model terms, dynamics, FK, reference window); with the largest
  difference between the structured ZOH and expm over the sampled states;
* offline simulation (``rtctrl simulate``; here :func:`rtctrl.compare.runner.run_controller`
  over :func:`rtctrl.assembly.simulate`: the daemon's loop on a simulated clock, sim drives,
  nonlinear plant, true-position sink) at the 2 ms period, as a multiple of real time, for the
  computed-torque placeholder and for the default controller, on the plant and on the reference
  plant it replaced (``tests/plant_reference.py``), interleaved in one run.
BLAS is pinned to one thread (threadpoolctl), as in the real-time process.

    python benchmarks/bench_model.py [--quick | --full]
"""
from __future__ import annotations

import argparse
import gc
import sys
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))   # the reference plant

from rtctrl import config  # noqa: E402
from rtctrl.assembly import build_controller  # noqa: E402
from rtctrl.compare.runner import run_controller  # noqa: E402
from rtctrl.model import Robot  # noqa: E402
from rtctrl.model.trajectory import Reference  # noqa: E402
from plant_reference import ReferencePlant  # noqa: E402
from sim_hw.plant import Plant as _FAST_PLANT  # noqa: E402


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
    args = ap.parse_args()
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
        print("offline simulation through the loop runner (simulated clock, sim drives), sine-S, Ts = 2 ms, "
              "7 s simulated; new plant (fused stages, one sensor geometry per step) against the reference "
              "plant it replaced (tests/plant_reference.py), runs interleaved; x real time = simulated / "
              "elapsed (median), paired = median over the back-to-back pairs of new/old speed:")
        print(f"  {'':52s} {'wall old':>9s} {'wall new':>9s} {'CPU old':>8s} {'CPU new':>8s} {'paired CPU':>10s}")
        import sim_hw.plant as plant_module
        rounds = 5 if args.full else 3
        for label, overrides in [("computed torque, no disturbance", ["controller.kind=computed_torque",
                                                                      "disturbance.enabled=false"]),
                                 ("computed torque, disturbance", ["controller.kind=computed_torque"]),
                                 ("default controller (mpc_ha_reference), disturbance", [])]:
            cfg = config.load(None, overrides)
            run_controller(cfg, duration=0.1)          # warm-up: imports, design cache, first calls
            speed: dict[str, list[tuple[float, float]]] = {"old": [], "new": []}
            for _ in range(rounds):
                for which in ("old", "new"):
                    # the assembly builds sim_hw.plant.Plant: the old path swaps the reference in
                    plant_module.Plant = ReferencePlant if which == "old" else _FAST_PLANT
                    try:
                        controller = build_controller(cfg)
                        wall0, cpu0 = time.perf_counter(), time.process_time()
                        cycles = len(run_controller(cfg, controller=controller).records)
                        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
                    finally:
                        plant_module.Plant = _FAST_PLANT
                    speed[which].append((cycles * cfg.loop.period / wall, cycles * cfg.loop.period / cpu))
            old, new = np.array(speed["old"]), np.array(speed["new"])
            print(f"  {label:52s} {np.median(old[:, 0]):8.1f}x {np.median(new[:, 0]):8.1f}x "
                  f"{np.median(old[:, 1]):7.1f}x {np.median(new[:, 1]):7.1f}x {np.median(new[:, 1] / old[:, 1]):10.2f}")
        print("target: >= 30x real time for computed torque, >= 20x for the default controller "
              "(CPU-time figure: what the run costs when it is not waiting for a shared core)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
