"""Metrics of a recording, recomputed from its cycle messages (deadline statistics, tracking)."""
from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import numpy as np

from rtctrl.loop.stats import DEFAULT_BIN_WIDTH, DEFAULT_HIST_MAX, deadline_stats
from rtctrl.metrics import disturbance_window, tracking_metrics
from rtctrl.recording.reader import Recording


_DISTURBANCE_KEYS = ("enabled", "gain", "window_start", "window_end")


def tracking_params(metadata: dict[str, dict[str, Any]], defaults_doc: dict[str, Any]) -> dict[str, Any]:
    """Period and disturbance window of a recording, for :func:`rtctrl.metrics.tracking_metrics`.

    Read from the ``rtctrl.config`` metadata (``loop.period``; ``disturbance.enabled``,
    ``gain``, ``window_start``, ``window_end``); a key absent there is taken from
    ``defaults_doc``, the built-in configuration as a plain dict (``Config().to_dict()``).
    Returns ``period`` (s), ``window`` ((t_a, t_b) s or None, see
    :func:`rtctrl.metrics.disturbance_window`) and ``defaults``: the dotted keys that
    came from the defaults (empty when the recording had them all).
    """
    conf = metadata.get("rtctrl.config") or {}
    loop, dist = conf.get("loop") or {}, conf.get("disturbance") or {}
    defaults = [] if "period" in loop else ["loop.period"]
    period = float(loop.get("period", defaults_doc["loop"]["period"]))
    defaults += [f"disturbance.{k}" for k in _DISTURBANCE_KEYS if k not in dist]
    d = SimpleNamespace(**{k: dist.get(k, defaults_doc["disturbance"][k]) for k in _DISTURBANCE_KEYS})
    window = disturbance_window(d)
    return {"period": period, "window": None if window is None else list(window), "defaults": defaults}


def histogram_params(metadata: dict[str, dict[str, Any]]) -> tuple[float, float]:
    """(bin width, upper end) of the lateness histogram the recorder used (defaults when unknown)."""
    rec = metadata.get("rtctrl.recording", {})
    return float(rec.get("hist_bin", DEFAULT_BIN_WIDTH)), float(rec.get("hist_max", DEFAULT_HIST_MAX))


def recording_stats(rec: Recording, defaults_doc: dict[str, Any]) -> dict[str, Any]:
    """Deadline statistics (recomputed with the recorder's histogram) and tracking metrics of a recording.

    ``tracking`` is :func:`recording_tracking` (``defaults_doc``: see :func:`tracking_params`);
    ``stored`` the close-time ``rtctrl.deadline_stats`` metadata (None when absent) for
    comparison. JSON-ready.
    """
    bin_width, hist_max = histogram_params(rec.metadata)
    cycles = rec.cycles
    return {
        "file": str(rec.path),
        "messages": dict(rec.counts),
        "first_cycle": int(cycles["cycle"][0]) if len(cycles) else None,
        "last_cycle": int(cycles["cycle"][-1]) if len(cycles) else None,
        "duration": float(cycles["t_deadline"][-1] - cycles["t_deadline"][0]) if len(cycles) else 0.0,
        "deadline": deadline_stats(cycles, bin_width=bin_width, hist_max=hist_max),
        "tracking": recording_tracking(cycles, rec.metadata, defaults_doc),
        "stored": rec.metadata.get("rtctrl.deadline_stats"),
    }


def recording_tracking(cycles: np.ndarray, metadata: dict[str, dict[str, Any]],
                       defaults_doc: dict[str, Any]) -> dict[str, Any]:
    """:func:`tracking_params` plus ``metrics``: :func:`rtctrl.metrics.tracking_metrics` of the
    recorded cycles (the measured error y - r: a recording has no true position) with that
    period and window, empty phases as None (JSON null); ``metrics`` None without cycles.
    """
    out = tracking_params(metadata, defaults_doc)
    out["metrics"] = None
    if len(cycles):
        window = None if out["window"] is None else tuple(out["window"])
        m = tracking_metrics(cycles, out["period"], window)
        out["metrics"] = {k: (None if math.isnan(v) else v) for k, v in m.items()}
    return out
