"""Deadline statistics of a run: counts, misses, lateness percentiles, histogram.

One summary code path serves every consumer: the loop's live statistics
(:class:`DeadlineStats` fed one record per cycle, RT-safe), the recorder's
statistics written at close, and a recomputation from recorded messages
(:func:`deadline_stats` on an array of :data:`~rtctrl.record.CYCLE_DTYPE`
records). Both produce the same dict:

``cycles``, ``misses``, ``skipped`` (deadlines skipped by the overrun policy),
``miss_rate`` (misses / cycles), ``max_consecutive_misses``, ``fallbacks`` (cycles in
which the certified static law replaced the MPC), ``command_age_max`` (s, the oldest
torque command the drives held at a write),
``lateness_p50``, ``lateness_p90``, ``lateness_p99``, ``lateness_p999``,
``lateness_max``, ``lateness_mean``, ``compute_p50``, ``compute_p99``,
``compute_max``, ``total_p50``, ``total_p99``, ``total_max`` (all seconds),
``percentiles`` ("exact" or "histogram") and ``histogram`` = {``bin_width`` (s),
``counts`` (list, bin i = [i*w, (i+1)*w) of lateness), ``overflow`` (count of
lateness >= len(counts)*w)}.

Percentiles are exact (linear interpolation, numpy's default) while the
values are kept; a bounded live accumulator that has run past its buffer (a
daemon run longer than planned, e.g. with the command plane) reports the
percentiles of log-spaced histograms instead: the upper edge of the bin holding
the quantile, at most :data:`LOG_RATIO` - 1 (1 %) high and never above the exact
``max``, for lateness, compute and total alike, whatever their size.
"""
from __future__ import annotations

from typing import Any

import math

import numpy as np

from rtctrl.errors import ConfigError
from rtctrl.record import SolverStatus

#: Log-spaced histograms (percentiles past the exact buffer): bin i holds durations in
#: [LOG_MIN * LOG_RATIO**i, LOG_MIN * LOG_RATIO**(i+1)); below LOG_MIN in bin 0.
LOG_MIN = 1e-7
LOG_RATIO = 1.01
_LOG_BINS = int(math.ceil(math.log(1e3 / LOG_MIN) / math.log(LOG_RATIO)))   # up to 1000 s
_LOG_SCALE = 1.0 / math.log(LOG_RATIO)
_FALLBACK = int(SolverStatus.FALLBACK)

#: Default histogram: 10 us bins up to 5 ms (lateness beyond goes to ``overflow``).
DEFAULT_BIN_WIDTH = 10e-6
DEFAULT_HIST_MAX = 5e-3

_QUANTILES = (("p50", 50.0), ("p90", 90.0), ("p99", 99.0), ("p999", 99.9))


class DeadlineStats:
    """Running deadline statistics, one :meth:`add` per cycle.

    ``keep`` chooses how many cycles keep their exact lateness / compute /
    total durations for exact percentiles: an int preallocates that many
    (RT-safe: :meth:`add` never allocates; beyond it only the histogram, the
    counters and the maxima are updated), ``None`` keeps everything in a
    growing buffer (off the real-time path only, e.g. in the recorder).
    """

    def __init__(self, bin_width: float = DEFAULT_BIN_WIDTH, hist_max: float = DEFAULT_HIST_MAX,
                 keep: int | None = 0) -> None:
        if not bin_width > 0 or not hist_max >= bin_width:
            raise ConfigError("loop.hist_bin", f"need 0 < hist_bin <= hist_max, got {bin_width!r}, {hist_max!r}")
        self.bin_width = float(bin_width)
        self.nbins = int(round(hist_max / bin_width))
        self.counts = np.zeros(self.nbins, dtype=np.int64)
        self.overflow = 0
        self._grow = keep is None
        cap = 1024 if keep is None else int(keep)
        self._kept = np.zeros((cap, 3), dtype=np.float64)  # lateness, d_compute, d_total
        self._log = np.zeros((3, _LOG_BINS), dtype=np.int64)   # the same three, log-spaced
        self.cycles = 0
        self.misses = 0
        self.skipped = 0
        self.consecutive_misses = 0
        self.max_consecutive_misses = 0
        self.lateness_max = 0.0
        self.lateness_sum = 0.0
        self.compute_max = 0.0
        self.total_max = 0.0
        self.fallbacks = 0
        self.command_age_max = 0.0

    def add(self, lateness: float, d_compute: float, d_total: float, missed: bool, skipped: int,
            fallback: bool = False, command_age: float = 0.0) -> None:
        """Account one cycle (seconds). RT-safe when ``keep`` is an int."""
        n = self.cycles
        if n < self._kept.shape[0]:
            row = self._kept[n]
            row[0] = lateness
            row[1] = d_compute
            row[2] = d_total
        elif self._grow:
            self._kept = np.concatenate([self._kept, np.zeros_like(self._kept)])
            self._kept[n] = (lateness, d_compute, d_total)
        self.cycles = n + 1
        log = self._log
        log[0, _log_bin(lateness)] += 1
        log[1, _log_bin(d_compute)] += 1
        log[2, _log_bin(d_total)] += 1
        if fallback:
            self.fallbacks += 1
        if command_age > self.command_age_max:
            self.command_age_max = command_age
        i = int(lateness / self.bin_width) if lateness > 0.0 else 0
        if i < self.nbins:
            self.counts[i] += 1
        else:
            self.overflow += 1
        self.lateness_sum += lateness
        if lateness > self.lateness_max:
            self.lateness_max = lateness
        if d_compute > self.compute_max:
            self.compute_max = d_compute
        if d_total > self.total_max:
            self.total_max = d_total
        self.skipped += skipped
        if missed:
            self.misses += 1
            self.consecutive_misses += 1
            if self.consecutive_misses > self.max_consecutive_misses:
                self.max_consecutive_misses = self.consecutive_misses
        else:
            self.consecutive_misses = 0

    def add_record(self, rec: np.void) -> None:
        """Account one :data:`CYCLE_DTYPE` record."""
        self.add(float(rec["lateness"]), float(rec["d_compute"]), float(rec["d_total"]),
                 bool(rec["missed"]), int(rec["skipped"]), int(rec["solver_status"]) == _FALLBACK,
                 float(rec["command_age"]))

    def add_records(self, records: np.ndarray) -> None:
        """Account an array of records in order (not RT: loops in Python)."""
        for rec in records:
            self.add_record(rec)

    def summary(self) -> dict[str, Any]:
        """The statistics dict described in the module docstring (not RT: allocates)."""
        n = self.cycles
        out: dict[str, Any] = {  # JSON-ready: plain ints, floats, lists, None
            "cycles": n,
            "misses": self.misses,
            "skipped": self.skipped,
            "miss_rate": self.misses / n if n else 0.0,
            "max_consecutive_misses": self.max_consecutive_misses,
            "fallbacks": self.fallbacks,
            "command_age_max": self.command_age_max,
        }
        exact = n <= self._kept.shape[0]
        kept = self._kept[:n]
        for name, column, vmax in (("lateness", 0, self.lateness_max), ("compute", 1, self.compute_max),
                                   ("total", 2, self.total_max)):
            for label, q in _QUANTILES:
                if name != "lateness" and label in ("p90", "p999"):
                    continue
                if n == 0:
                    value = 0.0
                elif exact:
                    value = float(np.percentile(kept[:, column], q))
                else:
                    value = self._log_percentile(column, q, vmax)
                out[f"{name}_{label}"] = value
            out[f"{name}_max"] = vmax
        out["lateness_mean"] = self.lateness_sum / n if n else 0.0
        out["percentiles"] = "exact" if exact else "histogram"
        out["histogram"] = {"bin_width": self.bin_width, "counts": self.counts.tolist(),
                            "overflow": self.overflow}
        return out

    def _log_percentile(self, column: int, q: float, vmax: float) -> float:
        cum = np.cumsum(self._log[column])
        i = int(np.searchsorted(cum, q / 100.0 * self.cycles, side="left"))
        return min(LOG_MIN * LOG_RATIO ** (i + 1), vmax)


def _log_bin(value: float) -> int:
    """Index of the log-spaced bin of a duration (s). RT-safe."""
    if value <= LOG_MIN:
        return 0
    i = int(math.log(value / LOG_MIN) * _LOG_SCALE)
    return i if i < _LOG_BINS else _LOG_BINS - 1


def deadline_stats(records: np.ndarray, *, bin_width: float = DEFAULT_BIN_WIDTH,
                   hist_max: float = DEFAULT_HIST_MAX) -> dict[str, Any]:
    """Deadline statistics of an array of cycle records (exact percentiles).

    ``records``: structured array with at least the fields lateness,
    d_compute, d_total, missed, skipped of :data:`CYCLE_DTYPE`, in cycle order.
    Pass the loop's ``bin_width`` / ``hist_max`` (``cfg.loop.hist_bin``,
    ``cfg.loop.hist_max``) to reproduce its histogram.
    """
    stats = DeadlineStats(bin_width, hist_max, keep=len(records))
    stats.add_records(records)
    return stats.summary()
