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

#: Cycles :meth:`DeadlineStats.add` can note before it must account some (4 s at 500 Hz).
DEFAULT_BATCH = 2048
#: The most cycles one bounded accounting step takes (:meth:`DeadlineStats.flush` with a limit, and
#: :meth:`DeadlineStats.add` on a full list): about 0.2-0.4 ms of numpy calls on this VM.
CHUNK = 64

_QUANTILES = (("p50", 50.0), ("p90", 90.0), ("p99", 99.0), ("p999", 99.9))


class DeadlineStats:
    """Running deadline statistics, one :meth:`add` per cycle (or :meth:`add_records` per array).

    ``keep`` chooses how many cycles keep their exact lateness / compute /
    total durations for exact percentiles: an int preallocates that many
    (beyond it only the histograms, the counters and the maxima are updated), ``None``
    keeps everything in a growing buffer (off the real-time path only, e.g. in the recorder).

    :meth:`add` only notes the cycle's seven values (one tuple into a preallocated list of
    ``batch`` places, about 1 us); ``flush(CHUNK)`` (the loop, in a cycle's idle time: at most
    :data:`CHUNK` of the oldest noted cycles, see :attr:`pending`), a full list (one chunk) and
    :meth:`summary` (all) account noted cycles by
    :meth:`_account`, vectorised: the one piece of code that updates the statistics, for
    :meth:`add` and :meth:`add_records` alike, with the results of cycle-by-cycle accounting
    (sums in cycle order, NaN-ignoring maxima, runs of misses across batches). The counters
    (``cycles``, ``misses``, ...) are those of the accounted cycles: read :meth:`summary`.
    """

    def __init__(self, bin_width: float = DEFAULT_BIN_WIDTH, hist_max: float = DEFAULT_HIST_MAX,
                 keep: int | None = 0, batch: int = DEFAULT_BATCH) -> None:
        if not bin_width > 0 or not hist_max >= bin_width:
            raise ConfigError("loop.hist_bin", f"need 0 < hist_bin <= hist_max, got {bin_width!r}, {hist_max!r}")
        if batch < 1:
            raise ValueError(f"DeadlineStats batch must be >= 1, got {batch!r}")
        self.bin_width = float(bin_width)
        self.nbins = int(round(hist_max / bin_width))
        self.counts = np.zeros(self.nbins, dtype=np.int64)
        self.overflow = 0
        self._grow = keep is None
        cap = 1024 if keep is None else int(keep)
        self._kept = np.zeros((cap, 3), dtype=np.float64)  # lateness, d_compute, d_total
        self._log = np.zeros((3, _LOG_BINS), dtype=np.int64)   # the same three, log-spaced
        self._pending: list[tuple] = [()] * int(batch)      # noted, not yet accounted cycles
        self._n_pending = 0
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
        """Note one cycle (seconds). RT-safe: a tuple into the preallocated list; when the list is
        full, also accounts its oldest :data:`CHUNK` cycles (bounded: a few dozen numpy calls on
        64 rows, whatever the batch)."""
        n = self._n_pending
        self._pending[n] = (lateness, d_compute, d_total, missed, skipped, fallback, command_age)
        self._n_pending = n + 1
        if n + 1 == len(self._pending):
            self.flush(CHUNK)

    @property
    def pending(self) -> int:
        """Cycles noted by :meth:`add` and not yet accounted."""
        return self._n_pending

    def flush(self, limit: int | None = None) -> None:
        """Account the oldest noted cycles now, at most ``limit`` of them (None: all, as
        :meth:`summary` does). With a limit it is bounded (``flush(CHUNK)``: about 0.2-0.4 ms), so
        the loop makes it where a cycle leaves time; the rest stays noted, in order."""
        pending = self._n_pending
        n = pending if limit is None else min(limit, pending)
        if n:
            v = np.array(self._pending[:n], dtype=np.float64)
            if n < pending:                                       # keep the newer ones first, in order
                self._pending[:pending - n] = self._pending[n:pending]
            self._n_pending = pending - n
            self._account(v[:, 0], v[:, 1], v[:, 2], v[:, 3] != 0.0, v[:, 4].astype(np.int64), v[:, 5] != 0.0,
                          v[:, 6])

    def add_record(self, rec: np.void) -> None:
        """Note one :data:`CYCLE_DTYPE` record (as :meth:`add`)."""
        self.add(float(rec["lateness"]), float(rec["d_compute"]), float(rec["d_total"]),
                 bool(rec["missed"]), int(rec["skipped"]), int(rec["solver_status"]) == _FALLBACK,
                 float(rec["command_age"]))

    def add_records(self, records: np.ndarray) -> None:
        """Account an array of :data:`CYCLE_DTYPE` records in order, after the noted cycles (vectorised, not RT)."""
        self.flush()
        self._account(np.asarray(records["lateness"], np.float64), np.asarray(records["d_compute"], np.float64),
                      np.asarray(records["d_total"], np.float64), np.asarray(records["missed"], bool),
                      np.asarray(records["skipped"], np.int64), np.asarray(records["solver_status"]) == _FALLBACK,
                      np.asarray(records["command_age"], np.float64))

    def _account(self, lateness: np.ndarray, d_compute: np.ndarray, d_total: np.ndarray, missed: np.ndarray,
                 skipped: np.ndarray, fallback: np.ndarray, command_age: np.ndarray) -> None:
        """Account m cycles in order ((m,) arrays, seconds): what m calls of the old per-cycle update
        did, vectorised (sums in cycle order, maxima ignoring NaN like ``if x > max``)."""
        m = int(lateness.shape[0])
        if m == 0:
            return
        n = self.cycles
        if self._grow and n + m > self._kept.shape[0]:
            cap = self._kept.shape[0]
            while cap < n + m:
                cap *= 2
            grown = np.zeros((cap, 3), dtype=np.float64)
            grown[:n] = self._kept[:n]
            self._kept = grown
        room = max(0, min(m, self._kept.shape[0] - n))
        if room:
            kept = self._kept[n:n + room]
            kept[:, 0] = lateness[:room]
            kept[:, 1] = d_compute[:room]
            kept[:, 2] = d_total[:room]
        self.cycles = n + m
        for row, values in zip(self._log, (lateness, d_compute, d_total)):
            row += np.bincount(_log_bins(values), minlength=_LOG_BINS)
        self.fallbacks += int(np.count_nonzero(fallback))
        self.command_age_max = float(np.fmax.reduce(command_age, initial=self.command_age_max))
        scaled = np.where(lateness > 0.0, lateness, 0.0) / self.bin_width   # bin i = int(lateness / w)
        inside = scaled < self.nbins
        self.counts += np.bincount(scaled[inside].astype(np.int64), minlength=self.nbins)
        self.overflow += m - int(np.count_nonzero(inside))
        total = self.lateness_sum
        for x in lateness.tolist():            # in cycle order, as the sum of the cycles one by one
            total += x
        self.lateness_sum = total
        self.lateness_max = float(np.fmax.reduce(lateness, initial=self.lateness_max))
        self.compute_max = float(np.fmax.reduce(d_compute, initial=self.compute_max))
        self.total_max = float(np.fmax.reduce(d_total, initial=self.total_max))
        self.skipped += int(skipped.sum())
        self.misses += int(np.count_nonzero(missed))
        # the run of misses ending at each cycle: cycles since the last hit (the run before the batch carried)
        idx = np.arange(m)
        last_hit = np.maximum.accumulate(np.where(missed, -1, idx))
        run = idx - last_hit
        run[last_hit < 0] += self.consecutive_misses
        self.consecutive_misses = int(run[-1])
        self.max_consecutive_misses = max(self.max_consecutive_misses, int(run.max()))

    def summary(self) -> dict[str, Any]:
        """The statistics dict described in the module docstring (not RT: accounts the noted
        cycles, allocates)."""
        self.flush()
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


def _log_bins(values: np.ndarray) -> np.ndarray:
    """Index of the log-spaced bin of each duration (s): bin 0 at or below LOG_MIN, the last
    bin for anything beyond (and for NaN, which has no place)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        scaled = np.log(np.maximum(values, LOG_MIN) / LOG_MIN) * _LOG_SCALE
    return np.fmin(scaled, _LOG_BINS - 1).astype(np.int64)   # fmin: NaN -> the last bin; scaled >= 0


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
