"""Recording size with the Foxglove scene channel, and the cost of rotation, side by side in one run.

Printed, for ``--seconds`` of synthetic 500 Hz cycles (angles = the model's IK of the path):

1. file size per minute and sidecar CPU per second of cycles (median of ``--rounds``): JSON channels
   only, + ``/rtctrl/log``, + the scene (``/rtctrl/scene`` + ``/rtctrl/tf``) at 10 / 25 / 50 Hz;
2. rotation: the same cycles in one file vs rotated every 10 s: the time of one rotation (finish the
   file + start the next: median / max ms) and the bytes each extra file adds (start metadata, schemas,
   summary section).

    python benchmarks/bench_rotation.py                 # 60 s of cycles, 3 rounds (~1.5 min)
    python benchmarks/bench_rotation.py --seconds 20 --rounds 1
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from recording_fixtures import CONFIG, DESIGN, synthetic_records  # noqa: E402

from rtctrl.model.kinematics import Kinematics  # noqa: E402
from rtctrl.model.trajectory import Reference  # noqa: E402
from rtctrl.recording import Recorder  # noqa: E402
from rtctrl.recording.settings import RecordingConfig  # noqa: E402
from rtctrl.telemetry.scene import SceneFeed, SceneGeometry  # noqa: E402


def _records(seconds: float) -> np.ndarray:
    recs = synthetic_records(int(seconds / 0.002), skips=False)
    recs["theta"] = Kinematics().ik(recs["y"])
    return recs


def _write(path: Path, recs: np.ndarray, settings: RecordingConfig, *, log: bool, scene_rate: float,
           geometry: SceneGeometry) -> tuple[float, Recorder, list[float]]:
    """(CPU seconds, recorder, rotation durations s)."""
    feed = SceneFeed(geometry, scene_rate) if scene_rate > 0 else None
    r = Recorder(path, config_doc=CONFIG, design=DESIGN, settings=settings, time_offset=1.7e9,
                 foxglove_log=log, scene=feed)
    rotations = []
    t0 = time.process_time()
    for i, rec in enumerate(recs):
        before = len(r.files)
        w0 = time.perf_counter()
        if i % 1000 == 0:
            r.write_event(float(rec["t_deadline"]), "state", "running", {"i": i})
        r.write_cycle(rec)
        if len(r.files) != before:
            rotations.append(time.perf_counter() - w0)
    r.close()
    return time.process_time() - t0, r, rotations


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    kin = Kinematics()
    geometry = SceneGeometry(kin, Reference().path_points(), kin.params.workspace_half)
    recs = _records(args.seconds)
    base = RecordingConfig(rotate_bytes=0, rotate_seconds=0, keep_bytes=0)
    variants = [("json only", False, 0.0), ("+ log", True, 0.0), ("+ scene 10 Hz", True, 10.0),
                ("+ scene 25 Hz", True, 25.0), ("+ scene 50 Hz", True, 50.0)]
    rows: dict[str, list[tuple[float, float]]] = {v[0]: [] for v in variants}
    with tempfile.TemporaryDirectory() as tmp:
        for rnd in range(args.rounds):
            for name, log, rate in variants:       # interleaved round by round
                path = Path(tmp) / f"v{rnd}-{len(rows[name])}-{rate:g}.mcap"
                cpu, r, _ = _write(path, recs, base, log=log, scene_rate=rate, geometry=geometry)
                rows[name].append((path.stat().st_size, cpu))
                path.unlink()
        print(f"{args.seconds:g} s of 500 Hz cycles, median of {args.rounds} rounds")
        print(f"{'variant':16s} {'MB/min':>8s} {'CPU s per s':>12s}")
        ref = np.median([b for b, _ in rows["json only"]])
        for name, vals in rows.items():
            size = float(np.median([b for b, _ in vals])) * 60.0 / args.seconds / 1e6
            cpu = float(np.median([c for _, c in vals])) / args.seconds
            print(f"{name:16s} {size:8.2f} {cpu:12.4f}   (x{np.median([b for b, _ in vals]) / ref:.2f} bytes)")
        one = Path(tmp) / "one.mcap"
        _, r1, _ = _write(one, recs, RecordingConfig(rotate_bytes=0, rotate_seconds=0, keep_bytes=0),
                          log=True, scene_rate=25.0, geometry=geometry)
        rot = Path(tmp) / "rot.mcap"
        _, r2, times = _write(rot, recs, RecordingConfig(rotate_bytes=0, rotate_seconds=10.0, keep_bytes=0),
                              log=True, scene_rate=25.0, geometry=geometry)
        total_one = one.stat().st_size
        total_rot = sum(p.stat().st_size for p in r2.files)
        extra = (total_rot - total_one) / max(1, len(r2.files) - 1)
        ms = np.array(times) * 1e3
        print(f"\nrotation every 10 s (scene 25 Hz): {len(r2.files)} files, one rotation {np.median(ms):.1f} ms "
              f"median / {ms.max():.1f} ms max; {extra / 1e3:.1f} kB per extra file "
              f"({total_rot / 1e6:.2f} MB rotated vs {total_one / 1e6:.2f} MB in one file)")


if __name__ == "__main__":
    main()
