"""``rtctrl simulate``: the configured controller on the nonlinear plant, offline.

One run of :func:`rtctrl.compare.runner.run_controller` (the comparison's offline
path: the daemon's own loop on a simulated clock with the sim drive backend, the
same read -> update -> write code, no sleeping) on the configured plant, with no
extra mismatch. Prints the tracking metrics of :mod:`rtctrl.metrics` of the TRUE
tracking error p - r (the plant's tool position, not the noisy measurement y),
overall and before / during / after the disturbance increase, and the speed as a
multiple of real time. ``--set controller.kind=computed_torque`` runs the
computed-torque placeholder with minimum-norm torque distribution.
"""
from __future__ import annotations

import argparse
import time

from rtctrl.config import Config


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``rtctrl simulate``."""
    p.add_argument("--duration", type=float, default=None,
                   help="simulated time in s (default: loop.duration, else trajectory.t_end)")


def run(args: argparse.Namespace, cfg: Config) -> int:
    """Run the simulation and print the figures; returns 0 (3 after a safety stop)."""
    from rtctrl.compare.runner import run_controller
    from rtctrl.config import with_value
    from rtctrl.metrics import format_table

    if args.duration is not None:
        cfg = with_value(cfg, "loop.duration", args.duration, "--duration")
    # the plant's modules are imported, the configuration's auto values resolved (the disturbance's
    # mean anisotropy: rtctrl.aniso's import and a Riccati equation, ~15 ms) and the model's compiled
    # kernels (the plant's integrator, the model terms) loaded from numba's cache or compiled, before
    # the timed run: a one-off start-up cost (scipy.signal alone takes 0.5-1.3 s, a cold compile
    # several s), not the speed of the simulation; printed on its own line
    t0 = time.perf_counter()
    import rtctrl.model.disturbance  # noqa: F401
    import sim_hw.plant  # noqa: F401
    from rtctrl.assembly import resolved
    from rtctrl.model import Robot

    cfg = resolved(cfg)
    robot = Robot(cfg.robot)
    robot.integrator()
    robot.terms(0.0, 0.0, 0.0, 0.0)
    startup = time.perf_counter() - t0
    out = run_controller(cfg)    # designs from the cache, or solved now
    Ts = cfg.loop.period
    cycles = len(out.records)
    print(f"simulate: {cfg.controller.kind} on the nonlinear plant, {cfg.trajectory.kind}, Ts = {Ts * 1e3:g} ms, "
          f"{cycles} cycles, disturbance {'on' if cfg.disturbance.enabled else 'off'}: {out.reason}")
    print("\n".join(format_table(out.metrics)))
    print("  (true tracking error p - r of the plant's tool position; torques in N m)")
    print(f"  wall time {out.wall:.2f} s = {cycles * Ts / out.wall:.1f}x real time "
          f"(before it, {startup:.2f} s importing the plant's modules and loading the compiled kernels)")
    if out.reason == "safety":
        print(f"  safety stop: {out.safety_text}")
        return 3
    return 0
