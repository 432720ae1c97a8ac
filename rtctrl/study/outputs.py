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
* ``study_paired.png``  paired differences mpc_ha_reference − mpc (% of mpc's mean) with intervals;
* with ``--pareto``: ``pareto.csv`` (per kind x disturbance x grid point: point, q_u, q_du, n, failed,
  ``front_kind``, ``front_all`` and ``<col>_mean/_low/_high``) and ``study_pareto.png`` (the points
  and each kind's front per disturbance);
* with ``--tune``: ``tuning.csv`` (per disturbance x q_u of the calibration: n, failed, mean /
  low / high of the tuning metric, chosen) and ``tuned.json`` (per disturbance: the chosen
  ``q_u``, ``q_yr``, the metric and its interval, calibration and evaluation seeds, the grid).

Figures use the Agg canvas (no pyplot state). Not RT.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from rtctrl.metrics import METRICS
from rtctrl.outfiles import save_figure, write_csv, write_text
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
    write_csv(path, list(RUN_FIELDS) + list(COLUMNS), ([_cell(r[k]) for k in RUN_FIELDS + COLUMNS] for r in rows))


def write_summary(path: Path, summary: Sequence[dict[str, Any]]) -> None:
    """``summary.csv`` (see the module docstring)."""
    keys = ["kind", "disturbance", "n", "failed"] + [f"{c}_{s}" for c in COLUMNS for s in ("mean", "low", "high")]
    write_csv(path, keys, ([_cell(r[k]) for k in keys] for r in summary))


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
                                    f"power {d['power']:.4g} (shaping filter of order {d['filter']['n']}); "
                                    f"designs at a = {d['design_a']:.4g}.", ""]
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
    return "\n".join(lines + _grid_report(res))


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
    save_figure(fig, path)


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
    save_figure(fig, path)


PARETO_FIELDS = ("kind", "disturbance", "point", "q_u", "q_du", "n", "failed", "front_kind", "front_all")


def write_pareto(path: Path, table: Sequence[dict[str, Any]]) -> None:
    """``pareto.csv`` (see the module docstring)."""
    keys = list(PARETO_FIELDS) + [f"{c}_{s}" for c in COLUMNS for s in ("mean", "low", "high")]
    write_csv(path, keys, ([_cell(r[k]) for k in keys] for r in table))


def plot_pareto(path: Path, table: Sequence[dict[str, Any]], x: str, y: str) -> None:
    """Per disturbance: every grid point's means of ``x`` (tracking) and ``y`` (effort) with 95 %
    intervals, each kind's front joined by a line."""
    names = list(dict.fromkeys(t["disturbance"] for t in table))
    kinds = list(dict.fromkeys(t["kind"] for t in table))
    fig = _figure(max(5.0, 4.5 * len(names)), 4.5)
    axes = np.atleast_1d(fig.subplots(1, max(1, len(names))))
    for ax, name in zip(axes, names):
        for i, kind in enumerate(kinds):
            pts = [t for t in table if t["disturbance"] == name and t["kind"] == kind]
            if not pts:
                continue
            xs, ys = (np.array([t[f"{c}_mean"] for t in pts]) for c in (x, y))
            xerr = np.nan_to_num(np.vstack([xs - [t[f"{x}_low"] for t in pts], [t[f"{x}_high"] for t in pts] - xs]))
            yerr = np.nan_to_num(np.vstack([ys - [t[f"{y}_low"] for t in pts], [t[f"{y}_high"] for t in pts] - ys]))
            ax.errorbar(xs, ys, xerr=xerr, yerr=yerr, fmt="o", ms=4, capsize=2, alpha=0.6, color=f"C{i}", label=kind)
            on = sorted((t[f"{x}_mean"], t[f"{y}_mean"]) for t in pts if t["front_kind"])
            if on:
                ax.plot(*zip(*on), "-", color=f"C{i}")
        ax.set_title(name)
        ax.set_xlabel(f"{x} [{_UNITS[x]}]")
        ax.set_ylabel(f"{y} [{_UNITS[y]}]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    save_figure(fig, path)


def write_tuning(csv_path: Path, json_path: Path, tuning: dict[str, dict[str, Any]]) -> None:
    """``tuning.csv`` and ``tuned.json`` (see the module docstring)."""
    write_csv(csv_path, ["disturbance", "q_u", "n", "failed", "metric", "mean", "low", "high", "chosen"],
              ([dist] + [_cell(g[k]) for k in ("q_u", "n", "failed")] + [t["metric"]]
               + [_cell(g[k]) for k in ("mean", "low", "high")] + [g["q_u"] == t["q_u"]]
               for dist, t in tuning.items() for g in t["grid"]))
    write_text(json_path, json.dumps(tuning, indent=1))


def _grid_report(res: StudyResult) -> list[str]:
    lines: list[str] = []
    if res.tuning:
        lines += ["## Tuned MPC (`mpc_tuned`)", "",
                  "Weights calibrated per disturbance on seeds disjoint from the evaluation seeds "
                  "(tuning.csv, tuned.json); the evaluation runs of `mpc_tuned` use them.", "",
                  "| disturbance | chosen q_u (every drive) | q_yr | metric: mean [95 % CI] | calibration seeds |",
                  "|---|---|---|---|---|"]
        for dist, t in res.tuning.items():
            q = "none usable (configured weights kept)" if t["q_u"] is None else f"{t['q_u']:g}"
            lines.append(f"| {dist} | {q} | {', '.join(f'{v:g}' for v in t['q_yr'])} | `{t['metric']}` "
                         f"{_fmt(t['mean'], t['low'], t['high'])} | {', '.join(map(str, t['seeds']))} |")
        lines.append("")
    if res.pareto and res.grid is not None:
        x, y = res.grid.objectives
        lines += ["## Pareto fronts over q_u and q_du", "",
                  f"Objectives `{x}` (tracking) and `{y}` (effort), means over the evaluation seeds; the points "
                  "on the front over every kind (pareto.csv `front_all`):", ""]
        from rtctrl.study.grid import pareto_table

        table = pareto_table(res.pareto, x, y)
        for name in dict.fromkeys(t["disturbance"] for t in table):
            on = [t for t in table if t["disturbance"] == name and t["front_all"]]
            lines.append(f"* {name}: " + "; ".join(f"{t['kind']} {t['point']} ({t[f'{x}_mean']:.4g}, "
                                                  f"{t[f'{y}_mean']:.4g})" for t in on))
        lines.append("")
    return lines


def write_outputs(out_dir: Path, res: StudyResult) -> list[Path]:
    """Write every file of the module docstring into ``out_dir``; returns the paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / n for n in ("runs.csv", "summary.csv", "disturbances.json", "report.md")]
    write_runs(paths[0], res.rows)
    write_summary(paths[1], summarise(res.rows))
    write_text(paths[2], json.dumps(res.disturbances, indent=1))
    write_text(paths[3], report_markdown(res))
    paths.append(out_dir / "study_induced.png")
    plot_induced(paths[-1], res)
    if BASE in res.kinds and PROPOSED in res.kinds:
        paths.append(out_dir / "study_paired.png")
        plot_paired(paths[-1], res)
    if res.pareto and res.grid is not None:
        from rtctrl.study.grid import pareto_table

        table = pareto_table(res.pareto, *res.grid.objectives)
        paths += [out_dir / "pareto.csv", out_dir / "study_pareto.png"]
        write_pareto(paths[-2], table)
        plot_pareto(paths[-1], table, *res.grid.objectives)
    if res.tuning:
        paths += [out_dir / "tuning.csv", out_dir / "tuned.json"]
        write_tuning(paths[-2], paths[-1], res.tuning)
    return paths
