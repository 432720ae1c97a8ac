"""The study's files: runs.csv, summary.csv, disturbances.json, report.md and two figures.

* ``runs.csv``          one row per run: kind, disturbance, seed, status, error, reason,
                        twin_reason, cached, wall_s, then :data:`rtctrl.study.analysis.COLUMNS`;
* ``summary.csv``       per kind x disturbance: n, failed, and ``<col>_mean/_low/_high`` (95 % t-interval);
* ``disturbances.json`` per disturbance: model, normalised shaping filter (n, A, B, C, D),
                        power, mean anisotropy (nat/step), the disturbance section;
* ``report.md``         per disturbance: its mean anisotropy, each kind's key metrics with
                        intervals, and whether the claim (``mpc_ha_reference`` beats ``mpc``)
                        holds, from the paired differences on the same seeds;
* ``study_induced.png`` disturbance-induced RMS of z and RMS torque increment per kind and disturbance;
* ``study_paired.png``  paired differences mpc_ha_reference − mpc (% of mpc's mean) with intervals.

Figures use the Agg canvas (no pyplot state). Not RT.
"""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from rtctrl.metrics import METRICS
from rtctrl.study.analysis import CLAIM_METRICS, COLUMNS, paired, summarise
from rtctrl.study.runner import StudyResult

#: The claim: the proposed law beats the conventional MPC.
BASE, PROPOSED = "mpc", "mpc_ha_reference"
RUN_FIELDS = ("kind", "disturbance", "seed", "status", "error", "reason", "twin_reason", "cached", "wall_s")
_UNITS = {"z_rms": "mm", "dz_rms": "mm", **{n: u for n, u, _ in METRICS}, **{f"d_{n}": u for n, u, _ in METRICS}}


def _cell(v: Any) -> str:
    return repr(float(v)) if isinstance(v, (float, np.floating)) else str(v)


def write_runs(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    """``runs.csv`` (see the module docstring)."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(list(RUN_FIELDS) + list(COLUMNS))
        for r in rows:
            w.writerow([_cell(r[k]) for k in RUN_FIELDS + COLUMNS])


def write_summary(path: Path, summary: Sequence[dict[str, Any]]) -> None:
    """``summary.csv`` (see the module docstring)."""
    keys = ["kind", "disturbance", "n", "failed"] + [f"{c}_{s}" for c in COLUMNS for s in ("mean", "low", "high")]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(keys)
        for r in summary:
            w.writerow([_cell(r[k]) for k in keys])


def _fmt(mean: float, lo: float, hi: float) -> str:
    if math.isnan(mean):
        return "–"
    return f"{mean:.4g} [{lo:.4g}, {hi:.4g}]" if not math.isnan(lo) else f"{mean:.4g}"


def report_markdown(res: StudyResult) -> str:
    """The text of ``report.md``."""
    summary = {(s["kind"], s["disturbance"]): s for s in summarise(res.rows)}
    claim = BASE in res.kinds and PROPOSED in res.kinds
    lines = ["# Study: does the modified MPC beat the conventional MPC?", "",
             f"Kinds {', '.join(res.kinds)}; seeds {', '.join(map(str, res.seeds))} (the same for every kind: "
             "paired); every run paired with its undisturbed twin. `d_` metrics are what the disturbance adds "
             "(δp = p − p_twin, δu = u − u_twin); `dz_rms` is the induced RMS of z = [W_e δp; W_u δu], the "
             "criterion the H2 / H_a designs minimise. Intervals: 95 % Student t; lower is better everywhere.", ""]
    if res.failed:
        lines += [f"**{res.failed} run(s) failed** (see runs.csv, column error); they are left out.", ""]
    if not claim:
        lines += [f"(The claim needs both `{BASE}` and `{PROPOSED}` among the kinds.)", ""]
    shown = [c for c, _ in CLAIM_METRICS]
    for name, d in res.disturbances.items():
        lines += [f"## {name}", "", f"Model `{d['model']}`, mean anisotropy {d['mean_anisotropy']:.4g} nat/step, "
                                    f"power {d['power']:.4g} (shaping filter of order {d['filter']['n']}).", ""]
        if claim:
            pc = [(c, text, paired(res.rows, name, BASE, PROPOSED, c)) for c, text in CLAIM_METRICS]
            head = pc[0][2]
            verdict = {"better": "**holds**", "worse": "**does not hold** (the modified MPC is worse)",
                       "inconclusive": "is **not shown** (the interval contains 0)"}[head["verdict"]]
            lines += [f"On the design criterion (`dz_rms`, {head['n']} paired seeds) the claim {verdict}.", "",
                      f"| metric | {PROPOSED} − {BASE}: mean [95 % CI] | relative to {BASE} | verdict |",
                      "|---|---|---|---|"]
            for c, text, p in pc:
                base_mean = summary.get((BASE, name), {}).get(f"{c}_mean", math.nan)
                rel = 100.0 * p["mean"] / base_mean if base_mean else math.nan
                lines.append(f"| {text} (`{c}`, {_UNITS[c]}) | {_fmt(p['mean'], p['low'], p['high'])} | "
                             f"{rel:+.1f} % | {p['verdict']} |")
            lines.append("")
        lines += ["| kind | n | " + " | ".join(f"`{c}` [{_UNITS[c]}]" for c in shown) + " |",
                  "|---|---|" + "---|" * len(shown)]
        for kind in res.kinds:
            s = summary.get((kind, name))
            if s is None:
                continue
            lines.append(f"| {kind} | {s['n']} | " + " | ".join(
                _fmt(s[f"{c}_mean"], s[f"{c}_low"], s[f"{c}_high"]) for c in shown) + " |")
        lines.append("")
    return "\n".join(lines)


def _figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=80, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def plot_induced(path: Path, res: StudyResult) -> None:
    """Bars: mean of ``dz_rms`` and ``d_du_rms`` per kind within each disturbance, with 95 % intervals."""
    summary = {(s["kind"], s["disturbance"]): s for s in summarise(res.rows)}
    names = list(res.disturbances)
    fig = _figure(max(6.0, 1.6 * len(names) * max(1, len(res.kinds)) / 2), 5.5)
    axes = fig.subplots(2, 1)
    width = 0.8 / max(1, len(res.kinds))
    for ax, col in zip(axes, ("dz_rms", "d_du_rms")):
        for i, kind in enumerate(res.kinds):
            x = np.arange(len(names)) + (i - (len(res.kinds) - 1) / 2) * width
            mean = np.array([summary.get((kind, n), {}).get(f"{col}_mean", np.nan) for n in names])
            lo = np.array([summary.get((kind, n), {}).get(f"{col}_low", np.nan) for n in names])
            hi = np.array([summary.get((kind, n), {}).get(f"{col}_high", np.nan) for n in names])
            err = np.nan_to_num(np.vstack([mean - lo, hi - mean]))
            ax.bar(x, mean, width, yerr=err, capsize=3, label=kind)
        ax.set_xticks(np.arange(len(names)), names)
        ax.set_ylabel(f"{col} [{_UNITS[col]}]")
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[0].set_title("disturbance-induced RMS of z and torque increment (mean, 95 % CI)")
    fig.savefig(path)


def plot_paired(path: Path, res: StudyResult) -> None:
    """Paired differences mpc_ha_reference − mpc of the claim's metrics, in % of mpc's mean, per disturbance."""
    summary = {(s["kind"], s["disturbance"]): s for s in summarise(res.rows)}
    names = list(res.disturbances)
    metrics = [c for c, _ in CLAIM_METRICS]
    fig = _figure(7.0, 1.0 + 0.9 * len(metrics))
    ax = fig.subplots()
    for j, name in enumerate(names):
        for i, c in enumerate(metrics):
            p = paired(res.rows, name, BASE, PROPOSED, c)
            base = summary.get((BASE, name), {}).get(f"{c}_mean", np.nan)
            y = i + (j - (len(names) - 1) / 2) * 0.8 / max(1, len(names))
            mean, lo, hi = (100.0 * v / base for v in (p["mean"], p["low"], p["high"]))
            err = np.nan_to_num([[mean - lo], [hi - mean]])
            ax.errorbar([mean], [y], xerr=err, fmt="o", capsize=3, color=f"C{j}", label=name if i == 0 else None)
    ax.axvline(0.0, color="k", lw=0.8)
    ax.set_yticks(range(len(metrics)), metrics)
    ax.set_xlabel(f"{PROPOSED} − {BASE} [% of {BASE}'s mean]  (< 0: the claim holds)")
    ax.grid(axis="x", alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(path)


def write_outputs(out_dir: Path, res: StudyResult) -> list[Path]:
    """Write every file of the module docstring into ``out_dir``; returns the paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / n for n in ("runs.csv", "summary.csv", "disturbances.json", "report.md")]
    write_runs(paths[0], res.rows)
    write_summary(paths[1], summarise(res.rows))
    paths[2].write_text(json.dumps(res.disturbances, indent=1))
    paths[3].write_text(report_markdown(res))
    paths.append(out_dir / "study_induced.png")
    plot_induced(paths[-1], res)
    if BASE in res.kinds and PROPOSED in res.kinds:
        paths.append(out_dir / "study_paired.png")
        plot_paired(paths[-1], res)
    return paths
