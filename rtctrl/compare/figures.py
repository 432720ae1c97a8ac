"""PNG figures of a comparison, analogous to the paper's Figs. 2-7 (matplotlib, Agg backend).

* :func:`plot_run`          errors of both outputs and the four drive torques of one
                            controller (paper Figs. 2-5), disturbance window shaded;
* :func:`plot_workspace`    the 'S' reference and the tool paths in the workspace with the
                            robot's wireframe at a few poses (Fig. 6);
* :func:`plot_disturbance`  the four disturbance channels w_k (Fig. 7);
* :func:`plot_summary`      bar charts of tracking error, torque and smoothness per
                            controller and phase (no counterpart in the paper);
* :func:`plot_tradeoff`     tracking error against torque and smoothness, with weight
                            sweeps of the MPC and of the proposed law (no counterpart).

Figures are drawn on :class:`matplotlib.figure.Figure` with the Agg canvas (no
pyplot state, no display); at the default :data:`DPI` each PNG stays well under 200 kB
(``dpi=`` of every function: ``rtctrl compare --dpi``). Not RT-safe (offline only).
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from rtctrl.metrics import PHASES
from rtctrl.outfiles import save_figure

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.patches import Rectangle

    from rtctrl.model import Robot

#: Default resolution of the PNGs (dots per inch; the sizes are in inches).
DPI = 80
_WINDOW_COLOR = "#f4c7a1"


def _new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _shade(ax: Axes, window: tuple[float, float] | None) -> None:
    if window is not None:
        ax.axvspan(window[0], window[1], color=_WINDOW_COLOR, alpha=0.5, lw=0)


def plot_run(
    path: Path,
    kind: str,
    records: np.ndarray,
    period: float,
    window: tuple[float, float] | None,
    *,
    position: np.ndarray | None = None,
    torque_limit: float | None = None,
    title: str = "",
    dpi: float = DPI,
) -> None:
    """Errors e = p - r of x and y (mm) and torques u1..u4 (N m) over time (s).

    records: (K,) cycle records (fields cycle, y, r, u); position: optional true
    positions (K, 2) m instead of the measured ``y``; torque_limit: common
    +- y-limit of the torque axes (so that controllers compare at a glance).
    """
    t = records["cycle"] * period
    p = records["y"] if position is None else position
    e = (p - records["r"]) * 1e3
    fig = _new_figure(8.0, 6.0)
    axes = fig.subplots(3, 2, sharex=True)
    what = "true" if position is not None else "measured"
    for j, name in enumerate("xy"):
        ax = axes[0, j]
        _shade(ax, window)
        ax.plot(t, e[:, j], lw=0.6, color="C0")
        ax.set_ylabel(f"error {name} [mm]")
        ax.ticklabel_format(axis="y", useOffset=False)
        ax.set_title(f"{what} error of output {name}", fontsize=9)
    for i in range(4):
        ax = axes[1 + i // 2, i % 2]
        _shade(ax, window)
        ax.plot(t, records["u"][:, i], lw=0.6, color="C3")
        ax.set_ylabel(f"drive u{i + 1} [Nm]")
        if torque_limit is not None:
            ax.set_ylim(-torque_limit, torque_limit)
    for ax in axes[2]:
        ax.set_xlabel("t [s]")
    for ax in axes.flat:
        ax.grid(True, lw=0.3)
        ax.tick_params(labelsize=8)
    fig.suptitle(title or kind, fontsize=10)
    save_figure(fig, path, dpi=dpi)


def plot_workspace(
    path: Path,
    robot: Robot,
    reference: np.ndarray,
    paths: Mapping[str, np.ndarray],
    *,
    poses: Sequence[np.ndarray] | None = None,
    dpi: float = DPI,
) -> None:
    """Reference 'S' (n, 2) m, tool paths {kind: (n, 2)} (sampled with the reference) and the
    robot's wireframe; the paths' deviations from the reference are magnified to be visible.

    robot: a :class:`rtctrl.model.Robot` (uses ``anchors``, ``l1``, ``ik``,
    ``params.workspace_half``); poses: tool positions at which to draw the
    wireframe (default: start, middle and end of the reference).
    """
    if poses is None:
        poses = [reference[0], reference[len(reference) // 2], reference[-1]]
    fig = _new_figure(9.0, 4.6)
    ax_all, ax_zoom = fig.subplots(1, 2)
    w = robot.params.workspace_half
    for n, p in enumerate(poses):
        theta = robot.ik(np.asarray(p, dtype=float))
        elbows = robot.anchors + robot.l1 * np.stack([np.cos(theta), np.sin(theta)], axis=-1)
        alpha = 0.35 + 0.65 * (n + 1) / len(poses)
        for a, b in zip(robot.anchors, elbows):
            ax_all.plot([a[0], b[0]], [a[1], b[1]], color="0.2", lw=2.2, alpha=alpha)
            ax_all.plot([b[0], p[0]], [b[1], p[1]], color="0.45", lw=1.2, alpha=alpha)
        ax_all.plot(elbows[:, 0], elbows[:, 1], "o", color="0.3", ms=3, alpha=alpha)
    ax_all.plot(robot.anchors[:, 0], robot.anchors[:, 1], "s", color="k", ms=7, label="drives")
    ax_all.add_patch(_square(w))
    ax_all.plot(reference[:, 0], reference[:, 1], color="C1", lw=1.5, label="reference 'S'")
    ax_all.set_aspect("equal")
    ax_all.set_xlabel("x [m]")
    ax_all.set_ylabel("y [m]")
    ax_all.set_title("wireframe robot model, 'S' trajectory", fontsize=9)
    ax_all.legend(fontsize=7, loc="upper right")
    ax_zoom.plot(reference[:, 0] * 1e3, reference[:, 1] * 1e3, color="k", lw=1.0, ls="--",
                 label="reference")
    gain = _magnification(max(float(np.max(np.linalg.norm(xy - reference, axis=1))) for xy in paths.values()))
    for n, (kind, xy) in enumerate(paths.items()):
        shown = reference + gain * (xy - reference)
        ax_zoom.plot(shown[:, 0] * 1e3, shown[:, 1] * 1e3, lw=0.7, color=f"C{n}", label=kind)
    ax_zoom.set_aspect("equal")
    ax_zoom.set_xlabel("x [mm] (deviation magnified)")
    ax_zoom.set_ylabel("y [mm] (deviation magnified)")
    ax_zoom.set_title(f"tool paths, deviation from the reference magnified x{gain:g}", fontsize=9)
    ax_zoom.legend(fontsize=6, loc="center left", bbox_to_anchor=(1.0, 0.5))
    for ax in (ax_all, ax_zoom):
        ax.grid(True, lw=0.3)
        ax.tick_params(labelsize=8)
    save_figure(fig, path, dpi=dpi)


def _magnification(max_dev: float, shown: float = 0.012) -> float:
    """A round factor 1, 2, 5 x 10^n that shows the largest deviation ``max_dev`` (m) as about ``shown`` m."""
    if not max_dev > 0:
        return 1.0
    raw = max(1.0, shown / max_dev)
    decade = 10.0 ** np.floor(np.log10(raw))
    return float(decade * max(m for m in (1, 2, 5) if m * decade <= raw))


def _square(half: float) -> Rectangle:
    from matplotlib.patches import Rectangle

    return Rectangle((-half, -half), 2 * half, 2 * half, fill=False, ls=":", color="0.5",
                     label="workspace")


def plot_disturbance(path: Path, w: np.ndarray, period: float,
                     window: tuple[float, float] | None, *, sigma_a: float, sigma_y: float,
                     dpi: float = DPI) -> None:
    """The disturbance w (K, 4) = [w_a (2); w_y (2)] (unit variance when calm) over time, in the
    plant's units: the acceleration disturbance sigma_a w_a (m/s^2, the plant's force per unit
    mass) and the position measurement noise sigma_y w_y (shown in mm)."""
    t = np.arange(len(w)) * period
    fig = _new_figure(8.0, 4.6)
    axes = fig.subplots(2, 2, sharex=True, sharey="row")
    scale = (sigma_a, sigma_a, sigma_y * 1e3, sigma_y * 1e3)
    names = ("acceleration x [m/s²]", "acceleration y [m/s²]", "meas. noise x [mm]", "meas. noise y [mm]")
    titles = ("σ_a w_a,x (force / mass)", "σ_a w_a,y (force / mass)", "σ_y w_y,x (position measurement)",
              "σ_y w_y,y (position measurement)")
    for i, ax in enumerate(axes.flat):
        _shade(ax, window)
        ax.plot(t, w[:, i] * scale[i], lw=0.4, color=f"C{i}")
        ax.set_ylabel(names[i], fontsize=8)
        ax.set_title(titles[i], fontsize=8)
        ax.grid(True, lw=0.3)
        ax.tick_params(labelsize=8)
    for ax in axes[1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(f"disturbance (σ_a = {sigma_a:g} m/s², σ_y = {sigma_y * 1e3:g} mm; shaded: artificial increase)",
                 fontsize=10)
    save_figure(fig, path, dpi=dpi)


def plot_summary(path: Path, rows: Mapping[str, Mapping[str, float]], *, dpi: float = DPI) -> None:
    """Bars per controller {kind: metrics} of RMS error, RMS torque and RMS torque increment per phase."""
    kinds = list(rows)
    panels = (("e_norm_rms", "RMS tracking error |e| [mm]"), ("u_rms", "RMS torque [Nm]"),
              ("du_rms", "RMS torque increment [Nm]"))
    phases = [p for p in PHASES if p != "all"]
    fig = _new_figure(9.0, 3.6)
    axes = fig.subplots(1, 3)
    x = np.arange(len(kinds))
    width = 0.8 / len(phases)
    for ax, (metric, label) in zip(axes, panels):
        for n, phase in enumerate(phases):
            vals = [rows[k][f"{metric}_{phase}"] for k in kinds]
            ax.bar(x + (n - (len(phases) - 1) / 2) * width, vals, width, label=phase, color=f"C{n}")
        ax.set_yscale("log")
        ax.set_xticks(x, kinds, rotation=60, ha="right", fontsize=7)
        ax.set_title(label, fontsize=9)
        ax.grid(True, axis="y", lw=0.3)
        ax.tick_params(axis="y", labelsize=8)
    axes[0].legend(fontsize=7)
    save_figure(fig, path, dpi=dpi)


def plot_tradeoff(path: Path, rows: Mapping[str, Mapping[str, float]],
                  sweep: Sequence[Mapping[str, Any]], *, dpi: float = DPI) -> None:
    """RMS error norm |e| (mm) against RMS torque and RMS torque increment (log-log).

    rows: {kind: metrics} of the comparison (one marker each); sweep: dicts with
    kind, param, value and metrics (lines, each point labelled by its weight).
    """
    fig = _new_figure(9.0, 4.0)
    axes = fig.subplots(1, 2)
    for ax, metric, label in zip(axes, ("u_rms_all", "du_rms_all"),
                                 ("RMS torque [Nm]", "RMS torque increment [Nm]")):
        for n, (kind, m) in enumerate(rows.items()):
            ax.plot(m["e_norm_rms_all"], m[metric], "o", ms=7, color=f"C{n}", label=kind, zorder=3)
        for kind, style in (("mpc", "k--"), ("mpc_ha_reference", "k:")):
            pts = [p for p in sweep if p["kind"] == kind]
            if not pts:
                continue
            xs = [p["e_norm_rms_all"] for p in pts]
            ys = [p[metric] for p in pts]
            ax.plot(xs, ys, style, lw=1.0, marker=".", label=f"{kind}, {pts[0]['param']} sweep")
            for x, y, p in zip(xs, ys, pts):
                ax.annotate(f"{p['value']:g}", (x, y), fontsize=6, xytext=(3, 3), textcoords="offset points")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("RMS tracking error |e| [mm]")
        ax.set_ylabel(label)
        ax.grid(True, which="both", lw=0.3)
        ax.tick_params(labelsize=8)
    axes[1].legend(fontsize=6, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.suptitle("trade-off: tracking vs. effort and smoothness (lower left is better)", fontsize=10)
    save_figure(fig, path, dpi=dpi)
