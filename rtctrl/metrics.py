"""Tracking, effort and smoothness metrics of a run, from its cycle records.

One function, :func:`tracking_metrics`, serves the comparison
(``rtctrl compare``), the summaries of ``rtctrl simulate`` and ``rtctrl stats``
(:func:`format_table` is their text table; :func:`disturbance_window` gives the
phases of a configuration).
It reads the fields ``cycle``, ``y``, ``r`` and ``u`` of records of
:data:`rtctrl.record.CYCLE_DTYPE` (any structured array with those
fields works). Not RT-safe (allocates; meant for after a run).

Definitions (K records, cycle k at time t_k = k * period unless times are given; e_k = p_k - r_k with
p_k the measured output ``y`` or, when given, the true position):

* ``e_rms_x``, ``e_rms_y``  = sqrt(mean_k e_{k,j}^2)            per output j, in mm
* ``e_max_x``, ``e_max_y``  = max_k |e_{k,j}|                   per output j, in mm
* ``e_norm_rms``            = sqrt(mean_k |e_k|^2)              Euclidean norm |e_k| of both outputs, mm
                              (= sqrt(e_rms_x^2 + e_rms_y^2))
* ``e_norm_max``            = max_k |e_k|                       mm
* ``u_rms``                 = sqrt(mean_{k,i} u_{k,i}^2)         over the four drives, N m
* ``u_max``                 = max_{k,i} |u_{k,i}|                 N m
* ``du_rms``                = sqrt(mean_{k,i} (u_{k,i} - u_{k-1,i})^2)   N m per cycle
* ``tv``                    = sum_{k,i} |u_{k,i} - u_{k-1,i}|    total variation, N m

Each metric is given for the phases ``all``, ``before`` (t < t_a), ``during``
(t_a <= t < t_b, the disturbance increase window) and ``after`` (t >= t_b);
keys are ``f"{metric}_{phase}"``. An increment u_k - u_{k-1} belongs to the
phase of cycle k and needs cycle k-1 in the records. Empty phases give NaN.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

#: (name, unit, description) of each metric, in table order.
METRICS: tuple[tuple[str, str, str], ...] = (
    ("e_rms_x", "mm", "RMS tracking error of output x"),
    ("e_rms_y", "mm", "RMS tracking error of output y"),
    ("e_max_x", "mm", "max |tracking error| of output x"),
    ("e_max_y", "mm", "max |tracking error| of output y"),
    ("e_norm_rms", "mm", "RMS of the tracking error norm |e| (both outputs)"),
    ("e_norm_max", "mm", "max of the tracking error norm |e|"),
    ("u_rms", "Nm", "RMS torque over the four drives"),
    ("u_max", "Nm", "max |torque| over the four drives"),
    ("du_rms", "Nm", "RMS torque increment per cycle over the four drives"),
    ("tv", "Nm", "total variation of the four torques, sum |u_k - u_(k-1)|"),
)

#: Phases relative to the disturbance increase window [t_a, t_b).
PHASES: tuple[str, ...] = ("all", "before", "during", "after")

_MM = 1e3


def metric_keys() -> list[str]:
    """All keys of :func:`tracking_metrics`' result, grouped by phase."""
    return [f"{name}_{phase}" for phase in PHASES for name, _, _ in METRICS]


def disturbance_window(disturbance: Any) -> tuple[float, float] | None:
    """(t_a, t_b) in s of the artificial disturbance increase of a ``disturbance`` section
    (:class:`rtctrl.model.settings.DisturbanceConfig`), or None when there is none
    (disabled, gain 1 or an empty window)."""
    d = disturbance
    if not d.enabled or d.gain == 1.0 or d.window_end <= d.window_start:
        return None
    return (float(d.window_start), float(d.window_end))


def phase_masks(t: np.ndarray, window: tuple[float, float] | None) -> dict[str, np.ndarray]:
    """Boolean masks (K,) of each phase for sample times ``t`` (K,) in s.

    ``window`` None (no disturbance increase) leaves before/during/after empty.
    """
    t = np.asarray(t, dtype=float)
    if window is None:
        empty = np.zeros(t.shape, dtype=bool)
        return {"all": np.ones(t.shape, dtype=bool), "before": empty, "during": empty,
                "after": empty}
    t_a, t_b = window
    return {"all": np.ones(t.shape, dtype=bool), "before": t < t_a,
            "during": (t >= t_a) & (t < t_b), "after": t >= t_b}


def tracking_metrics(
    records: np.ndarray,
    period: float,
    window: tuple[float, float] | None,
    *,
    position: np.ndarray | None = None,
    t: np.ndarray | None = None,
) -> dict[str, float]:
    """Metrics of one run (see the module docstring for the definitions).

    records:  (K,) structured array with fields cycle (int), y (2,), r (2,), u (4,).
    period:   control period Ts in s (t_k = cycle_k * Ts).
    window:   (t_a, t_b) in s of the disturbance increase, or None.
    position: optional (K, 2) true tool positions (m) aligned with the records,
              used instead of the measured ``y`` (a simulation knows the truth;
              ``y`` carries the measurement noise).
    t:        optional (K,) sample times (s) for the phases instead of cycle * period
              (a simulation knows the plant time of each measurement).
    Returns a dict ``{f"{metric}_{phase}": value}`` in the units of :data:`METRICS`.
    """
    if records.ndim != 1 or len(records) == 0:
        raise ValueError("tracking_metrics needs a non-empty 1-D record array")
    p = np.asarray(records["y"] if position is None else position, dtype=float)
    if p.shape != (len(records), 2):
        raise ValueError(f"position must have shape ({len(records)}, 2), got {p.shape}")
    e = (p - records["r"]) * _MM
    u = np.asarray(records["u"], dtype=float)
    cycle = np.asarray(records["cycle"])
    du = np.diff(u, axis=0)
    du_ok = np.diff(cycle) == 1  # an increment needs the previous cycle
    masks = phase_masks(cycle * period if t is None else np.asarray(t, dtype=float), window)
    out: dict[str, float] = {}
    for phase in PHASES:
        m = masks[phase]
        md = m[1:] & du_ok
        em, um, dum = e[m], u[m], du[md]
        norm = np.hypot(em[:, 0], em[:, 1])
        have, have_d = bool(m.any()), bool(md.any())
        vals = {
            "e_rms_x": np.sqrt(np.mean(em[:, 0] ** 2)) if have else np.nan,
            "e_rms_y": np.sqrt(np.mean(em[:, 1] ** 2)) if have else np.nan,
            "e_max_x": np.max(np.abs(em[:, 0])) if have else np.nan,
            "e_max_y": np.max(np.abs(em[:, 1])) if have else np.nan,
            "e_norm_rms": np.sqrt(np.mean(norm ** 2)) if have else np.nan,
            "e_norm_max": np.max(norm) if have else np.nan,
            "u_rms": np.sqrt(np.mean(um ** 2)) if have else np.nan,
            "u_max": np.max(np.abs(um)) if have else np.nan,
            "du_rms": np.sqrt(np.mean(dum ** 2)) if have_d else np.nan,
            "tv": np.sum(np.abs(dum)) if have_d else np.nan,
        }
        for name, _, _ in METRICS:
            out[f"{name}_{phase}"] = float(vals[name])
    return out


def format_table(m: dict[str, float], phases: tuple[str, ...] = PHASES, indent: str = "  ") -> list[str]:
    """Fixed-width text table of a :func:`tracking_metrics` result: two header lines (the
    metric names of :data:`METRICS`, then their units), then one line per phase of
    ``phases`` that has samples (empty phases, NaN, are left out); 5 significant digits."""
    width = max(11, max(len(name) for name, _, _ in METRICS) + 1)
    lines = [indent + f"{'phase':7s}" + "".join(f"{name:>{width}s}" for name, _, _ in METRICS),
             indent + " " * 7 + "".join(f"{f'[{unit}]':>{width}s}" for _, unit, _ in METRICS)]
    for phase in phases:
        if not math.isnan(m[f"e_rms_x_{phase}"]):
            lines.append(indent + f"{phase:7s}" + "".join(f"{m[f'{name}_{phase}']:{width}.5g}"
                                                          for name, _, _ in METRICS))
    return lines
