"""Metrics of a recording, recomputed from its cycle messages (deadline statistics, tracking)."""
from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import numpy as np

from rtctrl.errors import RecordingError
from rtctrl.loop.settings import MAX_HIST_BINS
from rtctrl.loop.stats import DEFAULT_BIN_WIDTH, DEFAULT_HIST_MAX, deadline_stats
from rtctrl.metrics import disturbance_window, tracking_metrics
from rtctrl.recording.reader import Recording


_DISTURBANCE_KEYS = ("enabled", "gain", "window_start", "window_end")


def _section(doc: Any, where: str) -> dict[str, Any]:
    if doc is None:
        return {}
    if not isinstance(doc, dict):
        raise RecordingError(f"{where} is not an object ({type(doc).__name__})")
    return doc


def _number(value: Any, where: str, *, positive: bool = False) -> float:
    """A finite JSON number (not a bool) from the recording's metadata, else RecordingError."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or (positive and not value > 0):
        raise RecordingError(f"{where} = {value!r:.40}: not a {'positive ' if positive else ''}finite number")
    return float(value)


def tracking_params(metadata: dict[str, dict[str, Any]], defaults_doc: dict[str, Any]) -> dict[str, Any]:
    """Period and disturbance window of a recording, for :func:`rtctrl.metrics.tracking_metrics`.

    Read from the ``rtctrl.config`` metadata (``loop.period``; ``disturbance.enabled``,
    ``gain``, ``window_start``, ``window_end``); a key absent there is taken from
    ``defaults_doc``, the built-in configuration as a plain dict (``Config().to_dict()``).
    Returns ``period`` (s), ``window`` ((t_a, t_b) s or None, see
    :func:`rtctrl.metrics.disturbance_window`) and ``defaults``: the dotted keys that
    came from the defaults (empty when the recording had them all). Raises
    :class:`RecordingError` for a value of the wrong type (a damaged or foreign file).
    """
    conf = _section(metadata.get("rtctrl.config"), "rtctrl.config metadata")
    loop = _section(conf.get("loop"), "rtctrl.config metadata: loop")
    dist = _section(conf.get("disturbance"), "rtctrl.config metadata: disturbance")
    defaults = [] if "period" in loop else ["loop.period"]
    period = _number(loop.get("period", defaults_doc["loop"]["period"]), "rtctrl.config metadata: loop.period",
                     positive=True)
    defaults += [f"disturbance.{k}" for k in _DISTURBANCE_KEYS if k not in dist]
    values = {k: dist.get(k, defaults_doc["disturbance"][k]) for k in _DISTURBANCE_KEYS}
    if not isinstance(values["enabled"], bool):
        raise RecordingError(f"rtctrl.config metadata: disturbance.enabled = {values['enabled']!r:.40}: "
                             "not a boolean")
    for k in _DISTURBANCE_KEYS[1:]:
        values[k] = _number(values[k], f"rtctrl.config metadata: disturbance.{k}")
    window = disturbance_window(SimpleNamespace(**values))
    return {"period": period, "window": None if window is None else list(window), "defaults": defaults}


def histogram_params(metadata: dict[str, dict[str, Any]]) -> tuple[float, float]:
    """(bin width, upper end) of the lateness histogram the recorder used (defaults when unknown).

    Raises :class:`RecordingError` for values no recorder can have written (not a number,
    ``hist_bin`` > ``hist_max``, more than :data:`rtctrl.loop.settings.MAX_HIST_BINS` bins:
    the histogram is allocated).
    """
    rec = _section(metadata.get("rtctrl.recording"), "rtctrl.recording metadata")
    bin_width = _number(rec.get("hist_bin", DEFAULT_BIN_WIDTH), "rtctrl.recording metadata: hist_bin", positive=True)
    hist_max = _number(rec.get("hist_max", DEFAULT_HIST_MAX), "rtctrl.recording metadata: hist_max", positive=True)
    if hist_max < bin_width or hist_max / bin_width > MAX_HIST_BINS:
        raise RecordingError(f"rtctrl.recording metadata: hist_max / hist_bin = {hist_max:g} / {bin_width:g}: "
                             f"not between 1 and {MAX_HIST_BINS} bins")
    return bin_width, hist_max


def recording_stats(rec: Recording, defaults_doc: dict[str, Any]) -> dict[str, Any]:
    """Deadline statistics (recomputed with the recorder's histogram) and tracking metrics of a recording.

    ``tracking`` is :func:`recording_tracking` (``defaults_doc``: see :func:`tracking_params`);
    ``stored`` the close-time ``rtctrl.deadline_stats`` metadata (None when absent) for
    comparison; ``certificate`` the run's timing certificate (``rtctrl.certificate`` metadata:
    ``t``, ``verdict``, ``data``; None in files written before it or without a start-up gate);
    ``segment`` the file's place in a rotated run (0 = first; None in older files). JSON-ready.
    """
    try:
        bin_width, hist_max = histogram_params(rec.metadata)
        tracking = recording_tracking(rec.cycles, rec.metadata, defaults_doc)
    except RecordingError as exc:
        raise RecordingError(f"{rec.path}: {exc}") from None
    cycles = rec.cycles
    return {
        "file": str(rec.path),
        "messages": dict(rec.counts),
        "first_cycle": int(cycles["cycle"][0]) if len(cycles) else None,
        "last_cycle": int(cycles["cycle"][-1]) if len(cycles) else None,
        "duration": float(cycles["t_deadline"][-1] - cycles["t_deadline"][0]) if len(cycles) else 0.0,
        "deadline": deadline_stats(cycles, bin_width=bin_width, hist_max=hist_max),
        "tracking": tracking,
        "stored": rec.metadata.get("rtctrl.deadline_stats"),
        "certificate": rec.metadata.get("rtctrl.certificate"),
        "segment": _section(rec.metadata.get("rtctrl.recording"), "rtctrl.recording metadata").get("segment"),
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
