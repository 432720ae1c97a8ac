"""Loop timing at 500 Hz and 1 kHz against cyclictest, side by side in one run.

For each rate the control loop (rtctrl.loop.runner.run on the real clock, sim
drive backend, the configured controller computing every cycle) runs for
``--seconds`` while ``cyclictest`` (Debian rt-tests) measures the machine's
own wake-up latency at the same interval, concurrently. Printed: wake-up
lateness median / p99 / p99.9 / max and deadline misses of the loop; the
same percentiles of cyclictest's histogram and its count of latencies above
(period - the loop's median cycle time), i.e. how often a loop that slept
like cyclictest would have missed.

Targets: loop p99.9 lateness <= cyclictest p99.9; loop deadline misses <=
cyclictest's count above (period - cycle time). The loop runs with
``loop.overrun=skip`` here so that one stall counts as one miss, as one late
wake-up does in cyclictest (catch_up would count every late cycle behind it).

    python benchmarks/bench_loop.py                 # 60 s per rate (about 2.5 min)
    python benchmarks/bench_loop.py --seconds 10    # shorter
    python benchmarks/bench_loop.py --rt            # both SCHED_FIFO 80 + mlockall, loop on CPU 1, cyclictest on 0

Before/after (``--baseline REV``, no cyclictest): the same measurements on REV's tree
(exported to a temporary directory) and on the work tree, in one run, in rounds; per
round a fresh interpreter per tree (benchmarks/probe.py; see benchmarks/baseline.py), the
two taking ``--steps`` short steps of each measurement alternately:

* the loop's own cost: time per cycle on the SimulatedClock with a zero-cost controller,
  (a) on zero-cost drives (the runner alone) and (b) on the sim backend (runner + drive
  layer + plant), ``--cycles`` cycles each; wall time (perf_counter) and the loop thread's
  CPU time (thread_time, which a shared machine's preemption does not inflate; the ~1-3 us
  of the thread_time call itself are in both trees' figures);
* the real clock at 500 Hz (sim backend, the configured controller, overrun skip):
  wake-up lateness median / p99 / p99.9 / max and deadline misses, ``--seconds`` per round.

Printed side by side with the ratio after/before of the pooled medians and p99, and the
median of the after/before ratios of steps taken back to back ("paired")::

    python benchmarks/bench_loop.py --baseline 9b788fb                 # 6 rounds x 5 s real clock (~2 min)
    python benchmarks/bench_loop.py --baseline 9b788fb --seconds 10 --rounds 8
"""
from __future__ import annotations

import argparse
import dataclasses
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rtctrl import config  # noqa: E402
from rtctrl.assembly import Assembly  # noqa: E402
from rtctrl.errors import DesignError  # noqa: E402
from rtctrl.loop.clock import MonotonicClock  # noqa: E402
from rtctrl.loop.sinks import ArraySink  # noqa: E402
from rtctrl.loop.stats import deadline_stats  # noqa: E402


def cyclictest_cmd(period: float, loops: int, hist_us: int, histfile: Path, rt: bool) -> list[str]:
    cmd = ["cyclictest", "-q", "-t1", f"-i{int(round(period * 1e6))}", f"-l{loops}", f"-h{hist_us}",
           f"--histfile={histfile}"]
    if rt:
        cmd += ["-p80", "-m", "-a0"]      # its own CPU: the loop is pinned to CPU 1
    return cmd


def parse_histfile(path: Path) -> tuple[np.ndarray, int, float]:
    """(counts per 1 us bin, overflow count, max latency s) of a cyclictest --histfile."""
    counts = []
    overflow = 0
    vmax = float("nan")
    for line in path.read_text().splitlines():
        if line.startswith("# Histogram Overflows:"):
            overflow = int(line.split(":")[1].split()[0])
        elif line.startswith("# Max Latencies:"):
            vmax = int(line.split(":")[1].split()[0]) * 1e-6
        elif line and not line.startswith("#"):
            counts.append(int(line.split()[1]))
    return np.array(counts, dtype=np.int64), overflow, vmax


def hist_percentile(counts: np.ndarray, overflow: int, vmax: float, q: float) -> float:
    """Quantile q (%) of a 1 us histogram: the upper edge of its bin (s); vmax when in the overflow."""
    cum = np.cumsum(counts)
    total = cum[-1] + overflow
    i = int(np.searchsorted(cum, q / 100.0 * total, side="left"))
    return vmax if i >= len(counts) else (i + 1) * 1e-6


def measure(cfg, period: float, seconds: float, rt: bool) -> dict:
    # skip: one stall = one miss (like one late cyclictest wake-up); the supervisor's miss limit is lifted
    lc = dataclasses.replace(cfg.loop, period=period, max_command_age=1.0, gate_seconds=0.0, duration=seconds,
                             overrun="skip",
                             realtime=dataclasses.replace(cfg.loop.realtime, sched_fifo=rt, mlockall=rt,
                                                          cpu=1 if rt else None))
    c = dataclasses.replace(cfg, loop=lc)
    parts = Assembly(c)
    try:
        controller = parts.controller()
    except DesignError as exc:
        # the offline design may not exist at this period; the loop is still measured, with computed torque
        print(f"  {cfg.controller.kind} unavailable at {period * 1e3:g} ms ({str(exc).splitlines()[0]}); "
              "using computed_torque", flush=True)
        c = dataclasses.replace(c, controller=dataclasses.replace(c.controller, kind="computed_torque"))
        parts = Assembly(c)
        controller = parts.controller()
    n = parts.n_cycles
    sink = ArraySink(n)
    drives = parts.drives()
    hist_us = 100_000  # 1 us bins up to 100 ms: the percentiles of a loaded machine stay resolved
    with tempfile.TemporaryDirectory() as tmp:
        hist = Path(tmp) / "ct.hist"
        ct = subprocess.Popen(cyclictest_cmd(period, n, hist_us, hist, rt), stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
        try:
            res = parts.run(clock=MonotonicClock(lc.spin), drives=drives, controller=controller, sinks=[sink])
        finally:
            drives.shutdown()
        ct.wait(timeout=seconds + 30)
        counts, overflow, ct_max = parse_histfile(hist)
    recs = sink.records
    s = deadline_stats(recs, bin_width=lc.hist_bin, hist_max=lc.hist_max)
    cycle_time = float(np.median(recs["d_total"]))
    threshold_us = int((period - cycle_time) * 1e6)
    above = int(counts[max(threshold_us, 0):].sum()) + overflow   # cycle time >= period: every wake-up
    return {
        "loop": {"controller": controller.kind, "cycles": s["cycles"], "p50": s["lateness_p50"],
                 "p99": s["lateness_p99"],
                 "p999": s["lateness_p999"], "max": s["lateness_max"], "misses": s["misses"],
                 "skipped": s["skipped"], "compute_p50": s["compute_p50"], "compute_p99": s["compute_p99"],
                 "total_p50": cycle_time, "reason": res.reason, "realtime": res.realtime},
        "cyclictest": {"cycles": int(counts.sum()) + overflow,
                       "p50": hist_percentile(counts, overflow, ct_max, 50),
                       "p99": hist_percentile(counts, overflow, ct_max, 99),
                       "p999": hist_percentile(counts, overflow, ct_max, 99.9),
                       "max": ct_max, "above": above, "threshold": threshold_us * 1e-6},
    }


def before_after(args) -> int:
    """``--baseline REV``: the loop's own cost and its real-clock timing, REV vs the work tree."""
    import baseline as bl

    commit = bl.resolve(bl.REPO, args.baseline)
    probe_args = [x for o in args.overrides for x in ("--set", o)] + (["--config", args.config] if args.config else [])
    chunks = max(1, args.steps)
    steps = [(op, amount) for _ in range(chunks)
             for op, amount in (("null", args.cycles // chunks), ("sim", args.cycles // chunks),
                                ("real", args.seconds / chunks))]
    print(bl.header(args.baseline, commit, args.rounds, len(steps)), flush=True)

    def report(r: int, label: str, got: list[dict], meta: dict) -> None:
        late = bl.pooled([{"steps": got}], "real_lateness")
        print(f"round {r + 1} {label:<6} cycle null {np.median(bl.pooled([{'steps': got}], 'cycle_null_us')):6.1f} us "
              f"(CPU {np.median(bl.pooled([{'steps': got}], 'cycle_null_cpu_us')):6.1f}), "
              f"sim {np.median(bl.pooled([{'steps': got}], 'cycle_sim_us')):6.1f} us "
              f"(CPU {np.median(bl.pooled([{'steps': got}], 'cycle_sim_cpu_us')):6.1f}) | real clock "
              f"{meta['controller']}: {len(late)} cycles, lateness p99 {bl.pct(late, 99) * 1e6:7.1f} us, "
              f"p99.9 {bl.pct(late, 99.9) * 1e6:7.1f} us, misses "
              f"{int(bl.pooled([{'steps': got}], 'real_missed').sum())}", flush=True)

    with bl.exported(bl.REPO, commit) as before_tree:
        runs = bl.rounds(args.rounds, {"before": before_tree, "after": bl.REPO}, "loop", probe_args, steps, report)
    B, A = runs["before"], runs["after"]
    meta = A[0]["meta"]
    period = meta["period"]
    skip = 10                                   # first cycles of each step (allocations, caches)
    med = np.median

    print(f"\nloop cycle on the SimulatedClock, zero-cost controller: time per cycle [us], wall (perf_counter) "
          f"and the thread's CPU (thread_time);\n{args.rounds} rounds x {args.cycles} cycles per tree "
          f"({chunks} steps of {args.cycles // chunks}), pooled; paired = median over the back-to-back step "
          f"pairs of after/before of the step medians")
    print(f"{'':38s}{'before':>18s}{'after':>18s}{'after/before':>27s}")
    print(f"{'':38s}" + f"{'median':>9s}{'p99':>9s}" * 3 + f"{'paired':>9s}")
    for key, label in (("cycle_null", "zero-cost drives (the runner alone)"),
                       ("cycle_sim", "sim backend (+ drive layer + plant)")):
        print(label)
        for suffix, clock in (("_us", "wall"), ("_cpu_us", "CPU")):
            b, a = bl.pooled(B, key + suffix, skip), bl.pooled(A, key + suffix, skip)
            pr = bl.paired(B, A, key + suffix, lambda x: float(med(x)), skip)
            print(f"{'  ' + clock:38s}{med(b):9.2f}{bl.pct(b, 99):9.2f}{med(a):9.2f}{bl.pct(a, 99):9.2f}"
                  f"{bl.ratio(med(a), med(b)):>9s}{bl.ratio(bl.pct(a, 99), bl.pct(b, 99)):>9s}"
                  f"{float(med(pr)):9.3f}")

    print(f"\nreal clock, {1 / period:g} Hz, sim backend, {meta['controller']}, overrun skip, spin "
          f"{meta['spin'] * 1e6:.0f} us, {args.rounds} rounds x {args.seconds:g} s per tree ({chunks} steps of "
          f"{args.seconds / chunks:g} s), pooled")
    print(f"{'':36s}{'before':>12s}{'after':>12s}{'after/before':>14s}")
    lb, la = bl.pooled(B, "real_lateness"), bl.pooled(A, "real_lateness")
    rows = [("cycles", len(lb), len(la), "d")]
    for q, label in ((50, "lateness median (us)"), (99, "lateness p99 (us)"), (99.9, "lateness p99.9 (us)")):
        rows.append((label, bl.pct(lb, q) * 1e6, bl.pct(la, q) * 1e6, ".1f"))
    rows.append(("lateness max (us)", lb.max() * 1e6, la.max() * 1e6, ".0f"))
    rows.append(("deadline misses", int(bl.pooled(B, "real_missed").sum()), int(bl.pooled(A, "real_missed").sum()),
                 "d"))
    rows.append(("skipped deadlines", int(bl.pooled(B, "real_skipped").sum()),
                 int(bl.pooled(A, "real_skipped").sum()), "d"))
    for key, label in (("real_d_total", "cycle d_total"), ("real_d_compute", "compute d_compute")):
        b, a = bl.pooled(B, key), bl.pooled(A, key)
        rows.append((f"{label} median (us)", med(b) * 1e6, med(a) * 1e6, ".1f"))
        rows.append((f"{label} p99 (us)", bl.pct(b, 99) * 1e6, bl.pct(a, 99) * 1e6, ".1f"))
    for label, b, a, fmt in rows:
        r = bl.ratio(float(a), float(b)) if fmt != "d" or label == "deadline misses" else ""
        print(f"{label:36s}{b:>12{fmt}}{a:>12{fmt}}{r:>14s}")
    pr = bl.paired(B, A, "real_lateness", lambda x: bl.pct(x, 99))
    pc = bl.paired(B, A, "real_d_compute", lambda x: float(med(x)))
    print(f"paired (median over back-to-back steps of after/before): lateness p99 {float(med(pr)):.3f}, "
          f"d_compute median {float(med(pc)):.3f}")
    for tag, rs in (("before", B), ("after", A)):
        reasons = sorted({x for r in rs for x in r["meta"]["reasons"]})
        notes = sorted({d for r in rs for d in r["meta"]["design"] if not d.startswith("design cache: using")})
        print(f"{tag}: api {rs[0]['meta']['api']}; real-clock runs ended: {', '.join(reasons)}"
              + (f"; {'; '.join(notes)}" if notes else ""))
    print(bl.loadavg())
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=None,
                    help="run length per rate (default 60); with --baseline: real-clock run per tree and round "
                         "(default 5)")
    ap.add_argument("--config", default=None, help="YAML config (default: built-in defaults, sim backend)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="key.path=value")
    ap.add_argument("--rt", action="store_true", help="SCHED_FIFO 80 + mlockall for the loop and cyclictest, "
                    "each on its own CPU (loop 1, cyclictest 0)")
    ap.add_argument("--baseline", metavar="REV", help="compare git revision REV (before) with the work tree "
                    "(after) in one run, interleaved in rounds; no cyclictest")
    ap.add_argument("--rounds", type=int, default=6, help="with --baseline: rounds (default 6)")
    ap.add_argument("--cycles", type=int, default=5000,
                    help="with --baseline: simulated-clock cycles per tree, round and drive set (default 5000)")
    ap.add_argument("--steps", type=int, default=5, help="with --baseline: each round's measurements are taken in "
                    "this many alternating steps per tree (default 5)")
    args = ap.parse_args()
    if args.baseline:
        if args.rt:
            ap.error("--rt is not supported with --baseline (pass --set loop.realtime.*=... instead)")
        args.seconds = 5.0 if args.seconds is None else args.seconds
        return before_after(args)
    args.seconds = 60.0 if args.seconds is None else args.seconds
    if shutil.which("cyclictest") is None:
        print("cyclictest not found (Debian package rt-tests)", file=sys.stderr)
        return 1
    cfg = config.load(args.config, [*args.overrides, "drives.backend=sim"])
    rates = [("500 Hz", 0.002), ("1 kHz", 0.001)]
    results = {}
    for name, period in rates:
        print(f"measuring {name} for {args.seconds:g} s (loop + cyclictest concurrently) ...", flush=True)
        results[name] = measure(cfg, period, args.seconds, args.rt)

    us = lambda x: f"{x * 1e6:9.1f}"  # noqa: E731
    cols = [c for n, _ in rates for c in ((f"{n} loop", results[n]["loop"]),
                                          (f"{n} cyclictest", results[n]["cyclictest"]))]
    mode = "SCHED_FIFO 80 + mlockall, own CPUs" if args.rt else "SCHED_OTHER"
    print(f"\nsim backend, {mode}, spin {cfg.loop.spin * 1e6:.0f} us, overrun skip, {args.seconds:g} s per rate")
    print(f"{'':28s}" + "".join(f"{name:>18s}" for name, _ in cols))
    print(f"{'controller':28s}" + "".join(f"{d.get('controller', ''):>18s}" for _, d in cols))
    print(f"{'cycles':28s}" + "".join(f"{d['cycles']:>18d}" for _, d in cols))
    for key, label in (("p50", "lateness median (us)"), ("p99", "lateness p99 (us)"),
                       ("p999", "lateness p99.9 (us)"), ("max", "lateness max (us)")):
        print(f"{label:28s}" + "".join(f"{us(d[key]):>18s}" for _, d in cols))
    row = []
    for _, d in cols:
        row.append(f"{d['misses']} miss" if "misses" in d else f"{d['above']} > {d['threshold'] * 1e6:.0f}us")
    print(f"{'misses / above T-cycle':28s}" + "".join(f"{x:>18s}" for x in row))
    print(f"{'compute p50 / p99 (us)':28s}" + "".join(
        f"{us(d['compute_p50']).strip() + ' / ' + us(d['compute_p99']).strip():>18s}" if "compute_p50" in d
        else f"{'':>18s}" for _, d in cols))
    print()
    for name, _ in rates:
        lo, ct = results[name]["loop"], results[name]["cyclictest"]
        ok1 = lo["p999"] <= ct["p999"]
        ok2 = lo["misses"] <= ct["above"]
        print(f"{name}: p99.9 {us(lo['p999']).strip()} us vs cyclictest {us(ct['p999']).strip()} us -> "
              f"{'MET' if ok1 else 'NOT MET'}; misses {lo['misses']} vs cyclictest above "
              f"{ct['threshold'] * 1e6:.0f} us {ct['above']} -> {'MET' if ok2 else 'NOT MET'}"
              + (f"; loop ended: {lo['reason']}" if lo["reason"] != "completed" else ""))
        for w in lo["realtime"]["warnings"]:
            print(f"  {w}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
