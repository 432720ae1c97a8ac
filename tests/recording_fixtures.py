"""Synthetic cycle records and recorded files for the recording tests (real MCAP files, no mocks)."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from rtctrl.record import SAFETY, SOLVER_STATUS, new_records
from rtctrl.recording import Recorder
from rtctrl.recording.settings import RecordingConfig

CONFIG = {"loop": {"period": 0.002, "hist_bin": 1e-5, "hist_max": 5e-3}, "controller": {"kind": "mpc_ha_reference"}}
DESIGN = {"kind": "ha", "gamma": 1.23, "a": 0.4, "K_x": np.arange(16.0).reshape(4, 4), "K_r": [[1.0, 0.0]]}


def synthetic_records(n: int, *, period: float = 0.002, t0: float = 100.0, seed: int = 0,
                      skips: bool = True, skip_rate: float = 0.003) -> np.ndarray:
    """n plausible cycle records: an 'S' reference, a noisy tracking error, torques, jittery timing.

    With ``skips`` a fraction ``skip_rate`` of the cycles skip 1-3 deadlines (cycle index jumps by
    1 + skipped).
    Some ``sqrt_j`` are NaN and one torque is +inf, to exercise the non-finite path.
    """
    rng = np.random.default_rng(seed)
    rec = new_records(n)
    skipped = np.where(rng.random(n) < skip_rate, rng.integers(1, 4, n), 0) if skips else np.zeros(n, int)
    skipped[0] = 0
    cycle = np.cumsum(1 + skipped) - 1
    rec["cycle"] = cycle
    rec["skipped"] = skipped
    rec["t_deadline"] = t0 + cycle * period
    lateness = rng.exponential(25e-6, n)
    lateness[rng.integers(0, n, max(1, n // 400))] = rng.uniform(1e-3, 8e-3)
    rec["lateness"] = lateness
    rec["t_wake"] = rec["t_deadline"] + lateness
    rec["d_read"] = rng.uniform(20e-6, 40e-6, n)
    rec["d_compute"] = rng.uniform(150e-6, 600e-6, n)
    rec["d_write"] = rng.uniform(20e-6, 40e-6, n)
    rec["d_total"] = rec["d_read"] + rec["d_compute"] + rec["d_write"]
    rec["missed"] = lateness + rec["d_total"] > period
    t = rec["t_deadline"] - t0
    r = np.stack([0.05 * np.sin(2 * np.pi * t / 5), 0.08 * np.cos(np.pi * t / 5)], axis=1)
    rec["r"] = r
    rec["y"] = r + 2e-4 * np.sin(3 * t)[:, None] + rng.normal(0, 5e-5, (n, 2))
    rec["xhat"][:, :2] = rec["y"] + rng.normal(0, 1e-5, (n, 2))
    rec["xhat"][:, 2:] = np.stack([0.02 * np.pi * np.cos(2 * np.pi * t / 5), -0.016 * np.pi * np.sin(np.pi * t / 5)],
                                  axis=1)
    rec["u_r"] = np.sin(t[:, None] + np.arange(4)) * 2.0
    rec["u_a"] = rng.normal(0, 0.1, (n, 4))
    rec["u"] = rec["u_r"] + rec["u_a"]
    rec["solver_status"] = rng.choice(sorted(SOLVER_STATUS), n)
    rec["sqrt_j"] = np.where(rng.random(n) < 0.01, np.nan, rng.uniform(0, 3, n))
    rec["u_a"][n // 2, 1] = np.inf
    rec["drive_state"] = 2
    rec["drive_status"] = 0x0237
    rec["theta"] = rng.uniform(-np.pi, np.pi, (n, 4))
    rec["safety"] = 0
    rec["safety"][-1] = max(SAFETY)
    return rec


def record_file(path: Path, records: np.ndarray, *, events: tuple[tuple[float, str, str, Any], ...] = (),
                status: tuple[dict[str, Any], ...] = (), settings: RecordingConfig | None = None,
                run_stats: dict[str, Any] | None = None, close: bool = True) -> Recorder:
    """Write ``records`` (events / status interleaved by time) with a real Recorder; returns it."""
    recorder = Recorder(path, config_doc=CONFIG, design=DESIGN, run_info={"test": True}, settings=settings,
                        time_offset=1.7e9, hist_bin=CONFIG["loop"]["hist_bin"], hist_max=CONFIG["loop"]["hist_max"])
    ev = sorted(events, key=lambda e: e[0])
    st = sorted(status, key=lambda s: s["t"])
    for rec in records:
        while ev and ev[0][0] <= rec["t_deadline"]:
            recorder.write_event(*ev.pop(0))
        while st and st[0]["t"] <= rec["t_deadline"]:
            recorder.write_status(st.pop(0))
        recorder.write_cycle(rec)
    if close:
        recorder.close(run_stats)
    return recorder
