"""Cost of the comparison's controllers side by side: controller.update() time and whole-cycle time.

For each controller kind, one run of the configured trajectory on the simulated plant
(the comparison's model mismatch) through :func:`rtctrl.compare.runner.run_controller`
(the comparison's own path), with the controller wrapped to time every ``update()`` with
``perf_counter``. Prints per kind:
update median / p99 / max (us), whole simulated cycle (loop + plant + controller) in
us per cycle, and the speed as a multiple of real time; then the time of the figures.
BLAS is pinned to one thread as in the real-time process.

    python benchmarks/bench_compare.py            # full trajectory (7 s, 3500 cycles per kind)
    python benchmarks/bench_compare.py --quick    # 2 s per kind
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rtctrl import config  # noqa: E402
from rtctrl.compare.runner import KINDS, run_controller, with_kind, with_mismatch, write_outputs  # noqa: E402


class _Timed:
    """Proxy controller recording the duration of every update()."""

    def __init__(self, inner, n: int) -> None:
        self.inner = inner
        self.kind = inner.kind
        self.times = np.zeros(n)
        self.i = 0

    def reset(self, theta0, t0) -> None:
        self.inner.reset(theta0, t0)

    def elapse(self, periods: int) -> None:
        self.inner.elapse(periods)

    def update(self, k, fb, rec):
        t0 = time.perf_counter()
        u = self.inner.update(k, fb, rec)
        if self.i < self.times.shape[0]:
            self.times[self.i] = time.perf_counter() - t0
            self.i += 1
        return u


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 s of the trajectory per kind")
    args = ap.parse_args()
    from rtctrl.assembly import build_controller, load_design, run_cycles

    cfg = with_mismatch(config.default())
    duration = 2.0 if args.quick else None
    design = load_design(cfg)
    n = run_cycles(cfg, duration)
    print(f"{n} cycles per kind at Ts = {cfg.loop.period * 1e3:g} ms, BLAS pinned to 1 thread")
    print(f"{'kind':20s} {'update p50':>11s} {'p99':>9s} {'max':>9s} {'cycle':>9s} {'x real time':>12s}")
    runs = []
    with threadpool_limits(1):
        for kind in KINDS:
            c = with_kind(cfg, kind)
            ctl = _Timed(build_controller(c, design), n)
            out = run_controller(c, design, duration=duration, controller=ctl)
            us = ctl.times[: ctl.i] * 1e6
            cycles = len(out.records)
            print(f"{kind:20s} {np.median(us):9.1f}us {np.percentile(us, 99):7.1f}us {us.max():7.1f}us "
                  f"{out.wall / cycles * 1e6:7.1f}us {cycles * cfg.loop.period / out.wall:11.1f}x")
            runs.append(out)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        write_outputs(Path(tmp), cfg, runs)
        print(f"table + {len(runs) + 3} figures: {time.perf_counter() - t0:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
