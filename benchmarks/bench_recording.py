"""Recorder cost and file size at 500 Hz, side by side in one run.

Printed:
1. per-record encoding, median / p99 (us): our template encoder
   (``encode_cycle``), ``json.dumps`` of the same dict, and ``orjson`` when it
   is importable (not a dependency; shown for the decision only);
2. ``Recorder.write_cycle`` throughput (messages/s, median / p99 us per call
   including chunk compression) and file size per minute of 500 Hz cycles, for
   zstd / no compression and chunk_time 0.5 s / 0.1 s / 1 s;
3. read-back (``read_recording``) and ``recover`` throughput (messages/s);
4. crash loss: a writer subprocess at 500 Hz SIGKILLed at random moments;
   seconds of cycles lost after ``recover`` (bound: chunk_time).

    python benchmarks/bench_recording.py            # 1 min of cycles per config, 5 kills (~1 min)
    python benchmarks/bench_recording.py --quick    # 10 s of cycles, 2 kills
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from recording_fixtures import synthetic_records  # noqa: E402
from test_recording_recover import CHILD  # noqa: E402

from rtctrl.recording import Recorder, cycle_to_json, encode_cycle, read_recording, recover  # noqa: E402
from rtctrl.recording.codec import CycleDecoder, records_from_json  # noqa: E402
from rtctrl.recording.reader import iter_json_messages  # noqa: E402
from rtctrl.recording.schemas import CYCLE_TOPIC  # noqa: E402
from rtctrl.recording.settings import RecordingConfig  # noqa: E402

RATE = 500.0


def _per_call(fn, items, repeat: int = 5) -> tuple[float, float]:
    """(median, p99) in us of fn(item) over items, best of `repeat` passes per item."""
    times = np.empty((repeat, len(items)))
    clock = time.perf_counter
    for r in range(repeat):
        for i, item in enumerate(items):
            t = clock()
            fn(item)
            times[r, i] = clock() - t
    best = times.min(axis=0) * 1e6
    return float(np.median(best)), float(np.percentile(best, 99))


def bench_encoding(recs: np.ndarray) -> None:
    sample = recs[:5000]
    dicts = [cycle_to_json(r) for r in sample]
    rows = [("encode_cycle (template)", _per_call(encode_cycle, list(sample))),
            ("json.dumps(dict)", _per_call(lambda d: json.dumps(d, separators=(",", ":")).encode(), dicts))]
    try:
        import orjson

        rows.append(("orjson.dumps(dict)", _per_call(orjson.dumps, dicts)))
    except ImportError:
        rows.append(("orjson.dumps(dict)", (float("nan"), float("nan"))))
    print("1. encoding one cycle record                 median us    p99 us")
    for name, (med, p99) in rows:
        print(f"   {name:40s} {med:9.2f} {p99:9.2f}")
    print(f"   message size: {np.mean([len(encode_cycle(r)) for r in sample[:500]]):.0f} B of JSON per cycle")


def bench_writer(recs: np.ndarray, tmp: Path) -> Path:
    minutes = len(recs) / RATE / 60.0
    print(f"\n2. Recorder.write_cycle, {len(recs)} cycles = {minutes * 60:.0f} s at {RATE:.0f} Hz")
    print("   compression chunk_time     msgs/s  median us  p99 us   MB/min   chunks")
    keep = None
    for compression, chunk_time in (("zstd", 0.5), ("zstd", 0.1), ("zstd", 1.0), ("none", 0.5)):
        path = tmp / f"w-{compression}-{chunk_time}.mcap"
        r = Recorder(path, config_doc={}, settings=RecordingConfig(chunk_time=chunk_time, compression=compression))
        times = np.empty(len(recs))
        clock = time.perf_counter
        t_all = clock()
        for i, rec in enumerate(recs):
            t = clock()
            r.write_cycle(rec)
            times[i] = clock() - t
        r.close()
        total = clock() - t_all
        size = path.stat().st_size / 1e6 / minutes
        print(f"   {compression:11s} {chunk_time:10.1f} {len(recs) / total:10.0f} {np.median(times) * 1e6:10.1f} "
              f"{np.percentile(times, 99) * 1e6:7.1f} {size:8.2f} {r.chunks:8d}")
        if compression == "zstd" and chunk_time == 0.5:
            keep = path
    return keep


def _peak(fn) -> tuple[Any, float, int]:
    """(result, seconds, peak traced bytes) of fn()."""
    tracemalloc.start()
    try:
        t = time.perf_counter()
        out = fn()
        dt = time.perf_counter() - t
        return out, dt, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def _all_dicts(path: Path) -> np.ndarray:
    """The cycles the way read_recording made them before CycleDecoder: every message a dict, one
    conversion at the end."""
    return records_from_json([m for _t, _ns, m in iter_json_messages(path, [CYCLE_TOPIC])])


def bench_read(path: Path, tmp: Path) -> None:
    t = time.perf_counter()
    rec = read_recording(path)
    dt_read = time.perf_counter() - t
    n = sum(rec.counts.values())
    t = time.perf_counter()
    recover(path, tmp / "rec.mcap")
    dt_rec = time.perf_counter() - t
    print(f"\n3. read_recording {n / dt_read:10.0f} msgs/s   recover {n / dt_rec:10.0f} msgs/s   ({n} messages)")
    cycles = len(rec.cycles)
    rec, dt_blocks, peak_blocks = _peak(lambda: read_recording(path))
    old, dt_dicts, peak_dicts = _peak(lambda: _all_dicts(path))
    if rec.cycles.tobytes() != old.tobytes():
        raise SystemExit("read_recording's cycles differ from the one-conversion route's")
    print(f"   peak memory of reading the cycles (tracemalloc, {cycles} cycles, bytes per cycle): read_recording "
          f"(CycleDecoder, {CycleDecoder.BLOCK}-message blocks) {peak_blocks / cycles:6.0f} in {dt_blocks:.2f} s; "
          f"every message a dict, one conversion {peak_dicts / cycles:6.0f} in {dt_dicts:.2f} s "
          f"(ratio {peak_blocks / peak_dicts:.2f}); the array itself {rec.cycles.itemsize}")


def bench_kill(kills: int, tmp: Path, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    print(f"\n4. SIGKILL of a 500 Hz writer (chunk_time 0.5 s), {kills} kills at random moments")
    print("   run s  written  kept  lost s")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    losses = []
    for i in range(kills):
        path, progress = tmp / f"k{i}.mcap", tmp / f"k{i}.progress"
        np.full(1, -1, dtype=np.int64).tofile(progress)
        child = subprocess.Popen([sys.executable, "-c", CHILD, str(path), str(progress)], cwd=ROOT, env=env)
        done = np.memmap(progress, dtype=np.int64, mode="r", shape=(1,))
        target = int(rng.uniform(1.5, 4.0) * RATE)
        while done[0] < target and child.poll() is None:
            time.sleep(0.01)
        child.send_signal(signal.SIGKILL)
        child.wait()
        written = int(done[0])
        report = recover(path, tmp / f"k{i}.rec.mcap")
        kept = -1 if report.last_cycle is None else report.last_cycle
        losses.append((written - kept) / RATE)
        print(f"   {written / RATE:5.2f} {written:8d} {kept:5d} {losses[-1]:7.3f}")
    print(f"   max lost {max(losses):.3f} s (bound 0.5 s + one cycle; requirement <= 1 s)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="10 s of cycles and 2 kills")
    args = ap.parse_args()
    seconds, kills = (10.0, 2) if args.quick else (60.0, 5)
    recs = synthetic_records(int(seconds * RATE), seed=1)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        bench_encoding(recs)
        path = bench_writer(recs, tmp)
        bench_read(path, tmp)
        bench_kill(kills, tmp)


if __name__ == "__main__":
    main()
