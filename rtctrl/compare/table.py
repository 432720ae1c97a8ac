"""The comparison's metrics table as CSV (one table) and Markdown (one table per phase).

Rows are controllers named by ``controller.kind``; columns are the metrics of
:mod:`rtctrl.metrics` (``f"{metric}_{phase}"``, units in :data:`rtctrl.metrics.METRICS`).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping, Sequence

from rtctrl.metrics import METRICS, PHASES, metric_keys
from rtctrl.outfiles import write_csv as write_csv_file

_PHASE_TITLES = {
    "all": "whole run",
    "before": "before the disturbance increase",
    "during": "during the disturbance increase",
    "after": "after the disturbance increase",
}


def write_csv(path: Path, rows: Mapping[str, Mapping[str, float]]) -> None:
    """CSV with header ``kind, <metric>_<phase>...`` (units in the header: ``e_rms_x_all [mm]``)."""
    units = {name: unit for name, unit, _ in METRICS}
    keys = metric_keys()
    header = ["kind"] + [f"{k} [{units[k.rsplit('_', 1)[0]]}]" for k in keys]
    write_csv_file(path, header, ([kind] + [repr(float(m[k])) for k in keys] for kind, m in rows.items()))


def write_sweep_csv(path: Path, sweep: Sequence[Mapping[str, Any]]) -> None:
    """CSV of a weight sweep (:func:`rtctrl.compare.runner.tradeoff`): kind, param, value, reason, metrics."""
    keys = ["kind", "param", "value", "reason"] + metric_keys()
    write_csv_file(path, keys, ([row[k] if isinstance(row[k], str) else repr(float(row[k])) for k in keys]
                                for row in sweep))


def _fmt(v: float) -> str:
    if math.isnan(v):
        return "-"
    return f"{v:.3g}" if abs(v) < 1e4 else f"{v:.3e}"


def markdown(rows: Mapping[str, Mapping[str, float]], *, phases: tuple[str, ...] = PHASES,
             best: bool = True) -> str:
    """One Markdown table per phase; with ``best`` the smallest value of each column is bold."""
    out = []
    for phase in phases:
        cols = [(f"{name}_{phase}", f"{name} [{unit}]") for name, unit, _ in METRICS]
        out.append(f"**{_PHASE_TITLES[phase]}**\n")
        out.append("| kind | " + " | ".join(label for _, label in cols) + " |")
        out.append("|---|" + "---:|" * len(cols))
        lows = {key: min(m[key] for m in rows.values()) for key, _ in cols}
        for kind, m in rows.items():
            cells = []
            for key, _ in cols:
                text = _fmt(m[key])
                cells.append(f"**{text}**" if best and len(rows) > 1 and m[key] == lows[key] else text)
            out.append(f"| {kind} | " + " | ".join(cells) + " |")
        out.append("")
    legend = "; ".join(f"{name}: {doc}" for name, _, doc in METRICS)
    out.append(f"Metrics: {legend}. Bold: smallest in the column.")
    return "\n".join(out) + "\n"
