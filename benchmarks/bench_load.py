"""The daemon under 0, 1 and 2 CPU hogs (and SCHED_FIFO where permitted), beside cyclictest.

Each case runs ``rtctrl run --config config/default.yaml --duration 7`` as a real subprocess
(default configuration: skip overrun, command-age rule, anytime fallback; recording and
telemetry off) while ``cyclictest`` measures the machine's wake-up latency at the same
interval, and ``N`` busy-loop processes load the two cores. Printed side by side per case:
exit code, misses, skipped deadlines, fallbacks, stalls, command-age maximum, tracking RMS,
lateness p99.9 of the loop and of cyclictest.

    python benchmarks/bench_load.py              # 0, 1, 2 hogs, SCHED_OTHER (+ SCHED_FIFO if root) ~1.5 min
    python benchmarks/bench_load.py --hogs 2     # one load level
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_loop import cyclictest_cmd, hist_percentile, parse_histfile  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
HOG = "while True: pass"


def case(hogs: int, fifo: bool, seconds: float, tmp: Path) -> dict:
    summary = tmp / f"s{hogs}{int(fifo)}.json"
    hist = tmp / f"ct{hogs}{int(fifo)}.hist"
    cmd = [sys.executable, "-m", "rtctrl", "run", "--config", str(ROOT / "config" / "default.yaml"),
           "--duration", str(seconds), "--summary-json", str(summary),
           "--set", "recording.enabled=false", "--set", "telemetry.enabled=false",
           "--set", f"loop.realtime.sched_fifo={'true' if fifo else 'false'}"]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    load = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(hogs)]
    try:
        ct = None
        if shutil.which("cyclictest"):
            ct = subprocess.Popen(cyclictest_cmd(0.002, int((seconds + 3) / 0.002), 100_000, hist, fifo),
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
        if ct is not None:
            ct.terminate()
            ct.wait()
    finally:
        for p in load:
            p.kill()
            p.wait()
    out = {"hogs": hogs, "fifo": fifo, "exit": proc.returncode, "stderr": proc.stderr.strip().splitlines()[-1:]}
    if summary.exists():
        s = json.loads(summary.read_text())
        st = s["stats"]
        out.update(reason=s["reason"], cycles=s["cycles"], misses=st["misses"], skipped=st["skipped"],
                   fallbacks=st["fallbacks"], stalls=s["stalls"], age_max=st["command_age_max"],
                   rms=s["tracking_rms"], p999=st["lateness_p999"])
    if ct is not None and hist.exists():
        counts, overflow, vmax = parse_histfile(hist)
        if counts.size:
            out["ct_p999"] = hist_percentile(counts, overflow, vmax, 99.9)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hogs", type=int, action="append", help="load level(s) (default 0, 1, 2)")
    ap.add_argument("--seconds", type=float, default=7.0)
    args = ap.parse_args()
    levels = args.hogs or [0, 1, 2]
    fifo_ok = os.geteuid() == 0
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for fifo in ([False, True] if fifo_ok else [False]):
            for hogs in levels:
                print(f"running: {hogs} hog(s), {'SCHED_FIFO' if fifo else 'SCHED_OTHER'} ...", flush=True)
                rows.append(case(hogs, fifo, args.seconds, Path(tmp)))
    ms = lambda x: f"{x * 1e3:.2f}" if isinstance(x, float) else "-"  # noqa: E731
    print(f"\n{args.seconds:g} s daemon runs, default config, 2 ms; load average now "
          f"{open('/proc/loadavg').read().split()[:3]}")
    print(f"{'hogs':>4} {'sched':>11} {'exit':>4} {'cycles':>6} {'misses':>6} {'skipped':>7} {'fallbacks':>9} "
          f"{'stalls':>6} {'age max ms':>10} {'RMS mm':>7} {'p99.9 ms':>8} {'cyclictest p99.9 ms':>19}")
    for r in rows:
        print(f"{r['hogs']:>4} {'SCHED_FIFO' if r['fifo'] else 'SCHED_OTHER':>11} {r['exit']:>4} "
              f"{r.get('cycles', '-'):>6} {r.get('misses', '-'):>6} {r.get('skipped', '-'):>7} "
              f"{r.get('fallbacks', '-'):>9} {r.get('stalls', '-'):>6} {ms(r.get('age_max')):>10} "
              f"{ms(r.get('rms')):>7} {ms(r.get('p999')):>8} {ms(r.get('ct_p999')):>19}")
        if r["exit"] != 0:
            print(f"     {r['stderr']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
