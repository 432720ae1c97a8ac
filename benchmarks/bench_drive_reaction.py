"""How late the emulated CiA 402 drives quick-stop after their master falls silent (issue 10).

Each trial enables four emulated drives served by their own thread (SCHED_FIFO 20 as root, else
SCHED_OTHER), cycles our master 20 times at the default 2 ms period, then stops sending
(``tests/drive_reaction.py``, the trial the tests use). A drive's deadline is its
``drives.command_timeout`` after the last RPDO it received; it reacts with an EMCY. Printed per
load level (0 and 2 CPU hogs by default): the lateness of every drive's EMCY beyond that deadline
(bus timestamps), median / p90 / p99 / max in ms and in periods, and the share within one period
(the issue's target: "within their timeout plus one period"). The tests only assert the drives
react by themselves, never early, within a generous half timeout: the lateness is this host's
wake-up latency, a property of the machine, measured here.

    python benchmarks/bench_drive_reaction.py               # 30 trials x (0, 2 hogs), ~1 min
    python benchmarks/bench_drive_reaction.py --trials 10 --hogs 0
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from drive_reaction import silent_master_reactions  # noqa: E402

HOG = "while True: pass"


def lateness(trials: int, priority: int) -> tuple[np.ndarray, float, float]:
    """Seconds beyond the deadline of every drive's reaction over ``trials`` trials; timeout, period."""
    late = []
    for i in range(trials):
        cfg, reactions = silent_master_reactions(priority)
        late += [r.delay - cfg.drives.command_timeout for r in reactions]
        print(f"\r  trial {i + 1}/{trials}", end="", flush=True)
    print()
    return np.array(late), cfg.drives.command_timeout, cfg.loop.period


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--hogs", type=int, action="append", help="load level(s) (default 0 and 2)")
    args = ap.parse_args()
    priority = 20 if os.geteuid() == 0 else 0
    rows = []
    for hogs in args.hogs or [0, 2]:
        print(f"{hogs} hog(s), drive thread {'SCHED_FIFO 20' if priority else 'SCHED_OTHER'}:", flush=True)
        load = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(hogs)]
        try:
            late, timeout, period = lateness(args.trials, priority)
        finally:
            for p in load:
                p.kill()
                p.wait()
        rows.append((hogs, late))
    print(f"\nreaction lateness beyond the {timeout * 1e3:.0f} ms timeout, {period * 1e3:g} ms period, "
          f"4 drives per trial; load average now {open('/proc/loadavg').read().split()[:3]}")
    print(f"{'hogs':>4} {'reactions':>9} {'early':>5} {'median ms':>9} {'p90 ms':>7} {'p99 ms':>7} {'max ms':>7} "
          f"{'max periods':>11} {'<= 1 period':>11}")
    for hogs, late in rows:
        p50, p90, p99 = np.percentile(late, [50, 90, 99]) * 1e3
        print(f"{hogs:>4} {late.size:>9} {int(np.sum(late < 0)):>5} {p50:>9.3f} {p90:>7.3f} {p99:>7.3f} "
              f"{late.max() * 1e3:>7.3f} {late.max() / period:>11.2f} {np.mean(late <= period):>10.1%}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
