"""Deadline statistics: checked against plain numpy on the same data."""
from __future__ import annotations

import json

import numpy as np
import pytest

from rtctrl.record import CYCLE_DTYPE, SAFETY, SOLVER_STATUS, SafetyCode, new_records
from rtctrl.loop.stats import DeadlineStats, deadline_stats


def _records(n: int = 5000, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    recs = new_records(n)
    recs["lateness"] = rng.exponential(60e-6, n)
    recs["lateness"][rng.integers(0, n, 7)] = 7e-3          # a few beyond the histogram
    recs["d_compute"] = rng.uniform(100e-6, 400e-6, n)
    recs["d_total"] = recs["d_compute"] + rng.uniform(5e-6, 20e-6, n)
    recs["missed"] = rng.random(n) < 0.05
    recs["missed"][100:109] = True                             # a run of 9
    recs["skipped"] = np.where(rng.random(n) < 0.01, rng.integers(1, 4, n), 0)
    return recs


def _longest_run(mask: np.ndarray) -> int:
    best = cur = 0
    for m in mask:
        cur = cur + 1 if m else 0
        best = max(best, cur)
    return best


def test_exact_statistics_match_numpy():
    recs = _records()
    s = deadline_stats(recs, bin_width=10e-6, hist_max=5e-3)
    lat = recs["lateness"]
    assert s["cycles"] == len(recs)
    assert s["misses"] == int(recs["missed"].sum())
    assert s["skipped"] == int(recs["skipped"].sum())
    assert s["max_consecutive_misses"] == _longest_run(recs["missed"]) >= 9
    assert s["percentiles"] == "exact"
    for key, q in (("p50", 50), ("p90", 90), ("p99", 99), ("p999", 99.9)):
        assert s[f"lateness_{key}"] == pytest.approx(np.percentile(lat, q), rel=1e-12)
    assert s["lateness_max"] == lat.max()
    assert s["lateness_mean"] == pytest.approx(lat.mean(), rel=1e-12)
    assert s["compute_p99"] == pytest.approx(np.percentile(recs["d_compute"], 99), rel=1e-12)
    assert s["total_max"] == recs["d_total"].max()
    # histogram: the same as numpy's over the same edges, the rest in overflow
    edges = np.arange(501) * 10e-6
    counts, _ = np.histogram(lat[lat < edges[-1]], bins=edges)
    assert s["histogram"]["counts"] == counts.tolist()
    assert s["histogram"]["overflow"] == int((lat >= edges[-1]).sum()) == 7
    assert sum(s["histogram"]["counts"]) + s["histogram"]["overflow"] == len(recs)
    json.dumps(s)  # JSON-ready


def test_bounded_live_stats_give_conservative_histogram_percentiles():
    """Past its exact buffer (a run longer than planned) the live statistics still give every
    percentile, from log-spaced histograms: never below the exact value, at most one 1 % bin
    above the next order statistic (whatever the size: lateness far past loop.hist_max too)."""
    from rtctrl.loop.stats import LOG_RATIO

    recs = _records(seed=5)
    recs["lateness"][::50] *= 1000.0                      # stalls far beyond the linear histogram
    exact = deadline_stats(recs)
    live = DeadlineStats(keep=100)          # buffer far too small -> histogram percentiles
    for rec in recs:
        live.add_record(rec)
    s = live.summary()
    assert s["percentiles"] == "histogram"
    for key in ("cycles", "misses", "skipped", "max_consecutive_misses", "lateness_max", "histogram",
                "compute_max", "total_max", "fallbacks", "command_age_max"):
        assert s[key] == exact[key]
    for name, field, keys in (("lateness", "lateness", ("p50", "p90", "p99", "p999")),
                              ("compute", "d_compute", ("p50", "p99")), ("total", "d_total", ("p50", "p99"))):
        for key in keys:
            q = {"p50": 50, "p90": 90, "p99": 99, "p999": 99.9}[key]
            higher = float(np.percentile(recs[field], q, method="higher"))
            assert exact[f"{name}_{key}"] * (1 - 1e-12) <= s[f"{name}_{key}"] <= higher * LOG_RATIO, (name, key)
    assert s["lateness_p99"] < s["lateness_max"]          # the stalls do not swamp the percentile
    json.dumps(s)


def test_growing_stats_equal_the_array_function():
    recs = _records(n=3000, seed=9)
    grow = DeadlineStats(keep=None)
    grow.add_records(recs)
    assert grow.summary() == deadline_stats(recs)


def test_empty_and_dtype():
    s = deadline_stats(new_records(0))
    assert s["cycles"] == 0 and s["lateness_p99"] == 0.0 and s["miss_rate"] == 0.0
    assert CYCLE_DTYPE["y"].shape == (2,) and CYCLE_DTYPE["drive_status"].base == np.uint16
    assert SOLVER_STATUS[0] == "none" and SAFETY[int(SafetyCode.COMMAND_AGE)] == "command_age"
    with pytest.raises(ValueError):
        DeadlineStats(bin_width=0.0)
