"""Study throughput: simulations per minute in one process, on a LocalCluster, on a dask-CLI cluster.

The same small study (kinds mpc, mpc_ha_reference x disturbances white, ar:0.9 x N seeds,
plus one twin per kind x disturbance; a short S, ``--duration`` s of motion) runs three
times, each with an empty run cache so that every simulation executes:

* ``process``            ``workers = 0``: one after the other in this process;
* ``localcluster_cold``  what ``rtctrl study`` does by default: a LocalCluster of one worker
                         process per core, one thread each, started (and its workers' imports
                         and first runs paid) inside the timed execution;
* ``localcluster``       the same cluster started and warmed (one tiny run per worker) before;
* ``cli``                ``dask scheduler`` + ``dask worker --nworkers <cores> --nthreads 1``
                         started as subprocesses on loopback and warmed before.

Prints per mode: simulations, execution wall time (first submission to last result), runs
per minute, the load average, and the ratio to one process (also warmed first); the metrics
of every mode must agree exactly (same runs). The machine is shared: read the load average.

    python benchmarks/bench_study.py              # 3 seeds, 0.6 s runs
    python benchmarks/bench_study.py --seeds 5 --duration 1.0
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rtctrl import config  # noqa: E402
from rtctrl.compare.runner import with_mismatch  # noqa: E402
from rtctrl.study.analysis import COLUMNS  # noqa: E402
from rtctrl.study.runner import run_study  # noqa: E402
from rtctrl.study.runs import execute  # noqa: E402

KINDS = ("mpc", "mpc_ha_reference")
DISTURBANCES = ("white", "ar:0.9")


def _config(duration: float):
    # a small S whose accelerations match the full run's (amplitudes scale with duration^2)
    s = (duration / 5.0) ** 2
    return with_mismatch(config.load(None, [
        "trajectory.t_start=0.1", f"trajectory.duration={duration}", f"trajectory.t_end={duration + 0.1}",
        f"trajectory.amp_x={0.05 * s}", f"trajectory.amp_y={0.08 * s}",
        f"disturbance.window_start={0.1 + 0.5 * duration}", f"disturbance.window_end={0.1 + 0.7 * duration}"]))


def _warm(client, cfg) -> None:
    """One tiny run on every worker: imports and first-call costs out of the timed study."""
    client.run(execute, cfg)


def _cli_cluster(folder: Path, n: int):
    sched = folder / "scheduler.json"
    procs = [subprocess.Popen(["dask", "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(sched)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    while not sched.exists() or not sched.read_text().strip():
        time.sleep(0.2)
    address = json.loads(sched.read_text())["address"]
    procs.append(subprocess.Popen(["dask", "worker", "--scheduler-file", str(sched), "--nworkers", str(n),
                                   "--nthreads", "1", "--no-dashboard"],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    return address, procs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=0.5, help="s of motion per run (the run is 0.1 s longer)")
    args = ap.parse_args()
    from distributed import Client, LocalCluster

    cores = os.cpu_count() or 1
    cfg = _config(args.duration)
    warm = _config(0.05)
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for mode in ("process", "localcluster_cold", "localcluster", "cli"):
            procs: list[subprocess.Popen] = []
            cluster = None
            kw: dict = {}
            if mode == "process":
                execute(warm)
                kw = {"workers": 0}
            elif mode == "localcluster_cold":
                kw = {"workers": cores}                    # what `rtctrl study` does: start-up included
            else:
                if mode == "localcluster":
                    cluster = LocalCluster(n_workers=cores, threads_per_worker=1, dashboard_address=None,
                                           silence_logs=logging.CRITICAL)
                    address = cluster.scheduler_address
                else:
                    address, procs = _cli_cluster(root, cores)
                with Client(address, timeout=60) as client:
                    client.wait_for_workers(cores, timeout=300)
                    _warm(client, warm)
                kw = {"scheduler": address}
            try:
                res = run_study(cfg, KINDS, DISTURBANCES, args.seeds, root / f"cache-{mode}", progress=False, **kw)
            finally:
                if cluster is not None:
                    cluster.close()
                for p in reversed(procs):
                    p.terminate()
                    p.wait(timeout=60)
            results[mode] = res
            assert res.failed == 0, mode
            n = res.executed
            print(f"{mode:18s} {n:3d} simulations ({res.workers} worker(s)) in {res.wall:7.1f} s: "
                  f"{60.0 * n / res.wall:6.1f} runs/min  (load average {os.getloadavg()[0]:.1f})", flush=True)
    base = 60.0 * results["process"].executed / results["process"].wall
    for mode, res in results.items():
        print(f"  {mode:18s} x{60.0 * res.executed / res.wall / base:.2f} of one process")
    ref = results["process"].rows
    diffs = [(mode, a["kind"], a["disturbance"], a["seed"], c, a[c], b[c]) for mode, res in results.items()
             for a, b in zip(ref, res.rows) for c in COLUMNS if a[c] != b[c]]
    same = not diffs
    print(f"every mode gives the same metrics: {same}")
    for d in diffs[:10]:
        print("  differs:", *d)
    print(f"machine: {cores} cores")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
