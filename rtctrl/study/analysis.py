"""The study's numbers: per-run metrics, disturbance-induced metrics, t-intervals, paired differences.

Per run (K cycles, true positions p, reference r, torques u; the twin's p0, u0 of the same
configuration without the disturbance):

* the metrics of :func:`rtctrl.metrics.tracking_metrics` over the whole run (``<metric>``,
  phase ``all``): tracking error, effort, smoothness;
* the disturbance-induced metrics ``d_<metric>``: the same definitions applied to
  δp = p − p0 (in place of p − r) and δu = u − u0, i.e. what the disturbance adds to the
  twin's motion (the reference lag, common to both, cancels);
* the design criterion ``z_rms`` = sqrt(mean_k |z_k|^2), z = [W_e (p − r); W_u u] (the
  design's ``w_e``, ``w_u``; in mm), and its induced part ``dz_rms`` from (δp, δu): the
  empirical RMS of the closed loop w -> z that the H2 / H_a designs minimise.

Intervals: Student t, 95 %: mean ± t_{0.975, n-1} s / sqrt(n) (NaN for n < 2).
Paired: per seed d_s = metric(kind B, s) − metric(kind A, s) on the seeds both ran; B beats A
on a metric (lower is better) when the interval of d lies below 0.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from rtctrl.metrics import METRICS, tracking_metrics
from rtctrl.record import CYCLE_DTYPE
from rtctrl.study.runs import RunData

_MM = 1e3
#: Metric columns of a run, in order: criterion, run metrics, induced metrics.
COLUMNS: tuple[str, ...] = (("z_rms", "dz_rms") + tuple(name for name, _, _ in METRICS)
                            + tuple(f"d_{name}" for name, _, _ in METRICS))
#: The metrics the report's verdicts use, with their meaning (lower is better for all).
CLAIM_METRICS: tuple[tuple[str, str], ...] = (
    ("dz_rms", "disturbance-induced RMS of z (design criterion)"),
    ("d_e_norm_rms", "disturbance-induced RMS tracking error ‖δp‖"),
    ("d_du_rms", "disturbance-induced RMS torque increment (chattering)"),
    ("d_u_rms", "disturbance-induced RMS torque"),
    ("e_norm_rms", "RMS tracking error (whole run)"),
    ("du_rms", "RMS torque increment (whole run)"),
)


def _records(r: np.ndarray, u: np.ndarray, cycle: np.ndarray) -> np.ndarray:
    rec = np.zeros(len(cycle), dtype=CYCLE_DTYPE)
    rec["cycle"], rec["r"], rec["u"] = cycle, r, u
    return rec


def z_rms(e: np.ndarray, u: np.ndarray, w_e: float, w_u: float) -> float:
    """sqrt(mean_k |[W_e e_k; W_u u_k]|^2) in mm, e (K, 2) m, u (K, 4) N m."""
    return float(np.sqrt(np.mean(np.sum((w_e * e) ** 2, axis=1) + np.sum((w_u * u) ** 2, axis=1))) * _MM)


def run_metrics(run: RunData, twin: RunData, period: float, w_e: float, w_u: float) -> dict[str, float]:
    """The :data:`COLUMNS` of one disturbed ``run`` and its undisturbed ``twin`` (compared on their
    common cycles when one stopped early)."""
    out: dict[str, float] = {}
    m = tracking_metrics(_records(run.r, run.u, run.cycle), period, None, position=run.p)
    n = min(len(run.cycle), len(twin.cycle))
    dp, du = run.p[:n] - twin.p[:n], run.u[:n] - twin.u[:n]
    # the induced metrics: tracking_metrics of e = p - r with r := p0 and u := u - u0
    d = tracking_metrics(_records(twin.p[:n], du, run.cycle[:n]), period, None, position=run.p[:n])
    out["z_rms"] = z_rms(run.p - run.r, run.u, w_e, w_u)
    out["dz_rms"] = z_rms(dp, du, w_e, w_u)
    for name, _, _ in METRICS:
        out[name] = m[f"{name}_all"]
        out[f"d_{name}"] = d[f"{name}_all"]
    return out


def t_interval(values: Sequence[float], level: float = 0.95) -> tuple[int, float, float, float]:
    """(n, mean, low, high) of the Student-t interval of the finite ``values``."""
    from scipy import stats

    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    n = int(x.size)
    if n == 0:
        return 0, math.nan, math.nan, math.nan
    mean = float(x.mean())
    if n < 2:
        return n, mean, math.nan, math.nan
    half = float(stats.t.ppf(0.5 + level / 2, n - 1) * x.std(ddof=1) / math.sqrt(n))
    return n, mean, mean - half, mean + half


def summarise(rows: Sequence[dict[str, Any]], columns: Sequence[str] = COLUMNS,
              by: Sequence[str] = ("kind", "disturbance")) -> list[dict[str, Any]]:
    """Per group of equal ``by`` values (default: kind, disturbance), in first-seen order: the ``by``
    values, n and mean / low / high of each column (``<col>_mean``, ``<col>_low``, ``<col>_high``)
    over the successful runs."""
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault(tuple(row[k] for k in by), []).append(row)
    out = []
    for key, grp in groups.items():
        ok = [r for r in grp if not r.get("error")]
        entry: dict[str, Any] = {**dict(zip(by, key)), "n": len(ok), "failed": len(grp) - len(ok)}
        for col in columns:
            _, mean, lo, hi = t_interval([r[col] for r in ok])
            entry[f"{col}_mean"], entry[f"{col}_low"], entry[f"{col}_high"] = mean, lo, hi
        out.append(entry)
    return out


def paired(rows: Sequence[dict[str, Any]], disturbance: str, base: str, other: str,
           metric: str) -> dict[str, Any]:
    """Paired difference ``other`` − ``base`` of ``metric`` under ``disturbance`` over the seeds both
    ran: n, mean, low, high and the verdict ``better`` (interval < 0), ``worse`` (> 0) or
    ``inconclusive``."""
    by = {(r["kind"], r["seed"]): r for r in rows if r["disturbance"] == disturbance and not r.get("error")}
    seeds = sorted({s for k, s in by if k == base} & {s for k, s in by if k == other})
    diffs = [by[(other, s)][metric] - by[(base, s)][metric] for s in seeds]
    n, mean, lo, hi = t_interval(diffs)
    verdict = "better" if hi < 0 else "worse" if lo > 0 else "inconclusive"
    return {"n": n, "mean": mean, "low": lo, "high": hi, "verdict": verdict, "seeds": seeds}
