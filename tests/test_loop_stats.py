"""Deadline statistics: checked against plain numpy on the same data."""
from __future__ import annotations

import json

import numpy as np
import pytest

from rtctrl.record import CYCLE_DTYPE, SAFETY, SOLVER_STATUS, SafetyCode, new_records
from rtctrl.loop.stats import CHUNK, DeadlineStats, deadline_stats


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


class _SequentialStats:
    """The per-cycle accounting the batched :class:`DeadlineStats` replaced (one Python update per
    cycle), as the independent reference of its counters, sums, maxima and histograms."""

    def __init__(self, bin_width: float, nbins: int) -> None:
        import math

        from rtctrl.loop.stats import LOG_MIN, LOG_RATIO, _LOG_BINS

        self.log = np.zeros((3, _LOG_BINS), dtype=np.int64)
        self.counts = np.zeros(nbins, dtype=np.int64)
        self.w, self.overflow = bin_width, 0
        self.cycles = self.misses = self.skipped = self.run = self.max_run = self.fallbacks = 0
        self.lat_sum = self.lat_max = self.comp_max = self.tot_max = self.age_max = 0.0

        def log_bin(v: float) -> int:
            return 0 if v <= LOG_MIN else min(int(math.log(v / LOG_MIN) / math.log(LOG_RATIO)), _LOG_BINS - 1)
        self.log_bin = log_bin

    def add(self, lat, comp, tot, missed, skipped, fallback, age) -> None:
        self.cycles += 1
        for row, v in enumerate((lat, comp, tot)):
            self.log[row, self.log_bin(v)] += 1
        self.fallbacks += bool(fallback)
        self.age_max = max(self.age_max, age)
        i = int(lat / self.w) if lat > 0.0 else 0
        if i < len(self.counts):
            self.counts[i] += 1
        else:
            self.overflow += 1
        self.lat_sum += lat
        self.lat_max, self.comp_max, self.tot_max = max(self.lat_max, lat), max(self.comp_max, comp), \
            max(self.tot_max, tot)
        self.skipped += skipped
        self.misses += bool(missed)
        self.run = self.run + 1 if missed else 0
        self.max_run = max(self.max_run, self.run)


@pytest.mark.parametrize("keep", [None, 0, 700, 5000])
def test_batched_statistics_equal_cycle_by_cycle_accounting(keep):
    """Noted cycle by cycle (the loop's add), accounted when the list is full and at the end, or in
    bounded chunks at random cycles with a small list (full lists then account one chunk each), or
    given as whole arrays: the counters, the exact sum in cycle order, the maxima, both histograms and the
    longest run of misses (runs across batch boundaries) of the one-by-one accounting."""
    recs = _records(n=3001, seed=11)
    recs["missed"][250:262] = True                     # a run across the first batch boundary
    recs["missed"][760:1030] = True                    # a run longer than a batch
    recs["solver_status"] = np.where(np.random.default_rng(2).random(len(recs)) < 0.1, 5, 1)
    recs["command_age"] = np.random.default_rng(4).exponential(1e-3, len(recs))
    ref = _SequentialStats(10e-6, 500)
    live, whole = DeadlineStats(keep=keep), DeadlineStats(keep=keep)
    chunked = DeadlineStats(keep=keep, batch=100)
    flush_at = np.random.default_rng(6).random(len(recs)) < 0.02          # the loop's idle-time chunks
    for rec, now in zip(recs, flush_at):
        args = (float(rec["lateness"]), float(rec["d_compute"]), float(rec["d_total"]), bool(rec["missed"]),
                int(rec["skipped"]), int(rec["solver_status"]) == 5, float(rec["command_age"]))
        ref.add(*args)
        live.add(*args)
        chunked.add(*args)
        if now:
            chunked.flush(CHUNK)
        assert chunked.pending < 100
    whole.add_records(recs[:1000])
    whole.add_records(recs[1000:])
    for s in (live.summary(), whole.summary(), chunked.summary()):
        assert s["cycles"] == ref.cycles and s["misses"] == ref.misses and s["skipped"] == ref.skipped
        assert s["max_consecutive_misses"] == ref.max_run == 270
        assert s["fallbacks"] == ref.fallbacks > 0 and s["command_age_max"] == ref.age_max
        assert s["lateness_mean"] == ref.lat_sum / ref.cycles                 # the same sum, bit for bit
        assert (s["lateness_max"], s["compute_max"], s["total_max"]) == (ref.lat_max, ref.comp_max, ref.tot_max)
        assert s["histogram"]["counts"] == ref.counts.tolist() and s["histogram"]["overflow"] == ref.overflow
    np.testing.assert_array_equal(live._log, ref.log)
    np.testing.assert_array_equal(whole._log, ref.log)
    np.testing.assert_array_equal(chunked._log, ref.log)
    assert live.summary() == whole.summary() == chunked.summary()
