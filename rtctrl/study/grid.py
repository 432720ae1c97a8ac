"""Weight grids of the study: Pareto fronts over q_u and q_du, and the calibration of ``mpc_tuned``.

**Grid points.** A point (q_u, q_du) sets every drive's diagonal of the square-root weights,
``controller.q_u = (q_u,) * 4`` and ``controller.q_du = (q_du,) * 4`` (``q_yr`` stays): only
the ratios of the weights matter, J = ‖Q_yr (Ŷ − R)‖² + ‖Q_u U‖² + ‖Q_ΔU (U − U_Ha)‖² scaled by
c² has the same optimum. The kinds with a grid (:data:`GRID_KINDS`): ``mpc`` and
``mpc_ha_attenuation`` over q_u (they have no Q_ΔU: q_du is NaN), ``mpc_ha_reference`` over
q_u × q_du. ``mpc_tuned`` is ``mpc`` with other weights (the grid of ``mpc`` covers it) and the
static laws have no weights: they get no grid.

**Pareto front.** Of the points of a kind under a disturbance (each the mean over the seeds of
two metrics, both lower-better: by default tracking ``e_norm_rms`` and effort ``u_rms``), the
non-dominated ones: no other point is at most as large in both and smaller in one
(:func:`front`). ``front_kind`` marks the front of each kind, ``front_all`` the front over
every kind's points under that disturbance.

**Tuning ``mpc_tuned``.** For each q of the q_u grid, ``controller.tuned.q_u = (q,) * 4``
(``tuned.q_yr`` stays) runs under each disturbance of the study on the *calibration seeds*
``disturbance.seed + N .. + N + M − 1`` (N evaluation seeds ``disturbance.seed + 0 .. N − 1``,
M calibration seeds: disjoint by construction). Per disturbance the point of the lowest mean
of the tuning metric (default ``z_rms``: the RMS of the designs' z = [W_e (p − r); W_u u] over
the run) over the calibration seeds, among the points whose every calibration run succeeded,
is chosen (:func:`choose`; ties: the first of the grid), and the evaluation runs of
``mpc_tuned`` under that disturbance use it (:func:`apply_tuning`). Offline, not RT.
"""
from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Any, Sequence

from rtctrl.errors import ConfigError
from rtctrl.study.analysis import summarise, t_interval
from rtctrl.study.plan import RunSpec, make_plan, twin_of

if TYPE_CHECKING:
    from rtctrl.config import Config

#: Kinds with a weight grid -> the weights their grid spans.
GRID_KINDS: dict[str, tuple[str, ...]] = {"mpc": ("q_u",), "mpc_ha_attenuation": ("q_u",),
                                          "mpc_ha_reference": ("q_u", "q_du")}
#: The kind ``--tune`` calibrates.
TUNED = "mpc_tuned"


def points(kind: str, q_u: Sequence[float], q_du: Sequence[float]) -> list[tuple[float, float]]:
    """The grid points (q_u, q_du) of ``kind`` (q_du NaN where it has none); [] for a kind without a grid."""
    spans = GRID_KINDS.get(kind, ())
    if not spans:
        return []
    return [(u, du) for u in q_u for du in (q_du if "q_du" in spans else (math.nan,))]


def point_label(point: tuple[float, float]) -> str:
    """``q_u=0.001,q_du=0.0002`` (``q_u=0.001`` when q_du is NaN)."""
    u, du = point
    return f"q_u={u:g}" + ("" if math.isnan(du) else f",q_du={du:g}")


def with_weights(cfg: Config, point: tuple[float, float]) -> Config:
    """``cfg`` with ``controller.q_u = (q_u,) * 4`` and, unless q_du is NaN, ``controller.q_du = (q_du,) * 4``."""
    u, du = point
    changes: dict[str, Any] = {"q_u": (float(u),) * 4}
    if not math.isnan(du):
        changes["q_du"] = (float(du),) * 4
    return dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, **changes))


def with_tuned(cfg: Config, q_u: float) -> Config:
    """``cfg`` with ``controller.tuned.q_u = (q_u,) * 4``."""
    c = cfg.controller
    return dataclasses.replace(cfg, controller=dataclasses.replace(
        c, tuned=dataclasses.replace(c.tuned, q_u=(float(q_u),) * 4)))


def check_grid(values: Sequence[float], option: str, allow_zero: bool) -> tuple[float, ...]:
    """The grid ``values`` as floats, each finite and > 0 (>= 0 with ``allow_zero``), at least one;
    :class:`ConfigError` naming ``option``."""
    out = tuple(float(v) for v in values)
    if not out:
        raise ConfigError(option, "needs at least one value")
    for v in out:
        if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
            raise ConfigError(option, f"values must be {'>= 0' if allow_zero else '> 0'} and finite, got {v:g}")
    return out


def pareto_plan(cfg: Config, kinds: Sequence[str], disturbances: Sequence[str], seeds: int,
                q_u: Sequence[float], q_du: Sequence[float]) -> list[RunSpec]:
    """Every grid point of every kind of :data:`GRID_KINDS` among ``kinds``, each a study cell over
    ``disturbances`` x the evaluation seeds (:func:`rtctrl.study.plan.make_plan`)."""
    out = []
    for kind in kinds:
        for pt in points(kind, q_u, q_du):
            out += [dataclasses.replace(s, point=pt) for s in make_plan(with_weights(cfg, pt), [kind], disturbances,
                                                                        seeds)]
    return out


def calibration_seeds(cfg: Config, evaluation: int, calibration: int) -> tuple[int, ...]:
    """The calibration seeds: ``disturbance.seed + evaluation + 0 .. calibration − 1`` (after the
    evaluation seeds ``disturbance.seed + 0 .. evaluation − 1``: disjoint)."""
    return tuple(cfg.disturbance.seed + evaluation + i for i in range(calibration))


def tuning_plan(cfg: Config, disturbances: Sequence[str], q_u: Sequence[float], evaluation: int,
                calibration: int) -> list[RunSpec]:
    """``mpc_tuned`` at each q of ``q_u`` under each disturbance on the :func:`calibration_seeds`."""
    if calibration < 1:
        raise ConfigError("--tune-seeds", f"must be >= 1, got {calibration}")
    out = []
    for q in q_u:
        out += [dataclasses.replace(s, point=(q, math.nan))
                for s in make_plan(with_tuned(cfg, q), [TUNED], disturbances, calibration, offset=evaluation)]
    return out


def choose(rows: Sequence[dict[str, Any]], metric: str) -> dict[str, dict[str, Any]]:
    """Per disturbance of the calibration ``rows`` (of :func:`tuning_plan`, with ``q_u`` and ``seed``):
    ``q_u`` the chosen point (lowest mean ``metric`` among the points whose runs all succeeded; the
    first on a tie), ``metric``, its ``mean`` / ``low`` / ``high``, the ``seeds`` and the ``grid`` (every
    point: q_u, n, failed, mean, low, high). A disturbance without a usable point gets ``q_u`` None."""
    out: dict[str, dict[str, Any]] = {}
    for dist in dict.fromkeys(r["disturbance"] for r in rows):
        mine = [r for r in rows if r["disturbance"] == dist]
        grid = []
        for q in dict.fromkeys(r["q_u"] for r in mine):
            at = [r for r in mine if r["q_u"] == q]
            ok = [r[metric] for r in at if not r.get("error")]
            n, mean, lo, hi = t_interval(ok)
            grid.append({"q_u": q, "n": n, "failed": len(at) - len(ok), "mean": mean, "low": lo, "high": hi})
        usable = [g for g in grid if g["failed"] == 0 and g["n"] > 0 and math.isfinite(g["mean"])]
        best = min(usable, key=lambda g: g["mean"]) if usable else None
        out[dist] = {"q_u": None if best is None else best["q_u"], "metric": metric,
                     "mean": math.nan if best is None else best["mean"],
                     "low": math.nan if best is None else best["low"],
                     "high": math.nan if best is None else best["high"],
                     "seeds": sorted({r["seed"] for r in mine}), "grid": grid}
    return out


def apply_tuning(plan: Sequence[RunSpec], chosen: dict[str, dict[str, Any]]) -> list[RunSpec]:
    """``plan`` with each ``mpc_tuned`` run (and its twin) at the weights chosen for its disturbance
    (runs of a disturbance without a chosen point keep the configured ``controller.tuned``)."""
    out = []
    for s in plan:
        q = chosen.get(s.disturbance, {}).get("q_u") if s.kind == TUNED else None
        if q is not None:
            c = with_tuned(s.cfg, q)
            s = dataclasses.replace(s, cfg=c, twin=twin_of(c))
        out.append(s)
    return out


def front(xs: Sequence[float], ys: Sequence[float]) -> list[bool]:
    """Which points (x_i, y_i) are non-dominated (both lower-better; a NaN point is never on the front)."""
    pts = list(zip(xs, ys))
    ok = [math.isfinite(x) and math.isfinite(y) for x, y in pts]
    return [ok[i] and not any(ok[j] and j != i and pts[j][0] <= pts[i][0] and pts[j][1] <= pts[i][1]
                              and pts[j] != pts[i] for j in range(len(pts)))
            for i in range(len(pts))]


def pareto_table(rows: Sequence[dict[str, Any]], x: str, y: str) -> list[dict[str, Any]]:
    """Per (kind, disturbance, grid point) of the Pareto ``rows``: :func:`rtctrl.study.analysis.summarise`
    of every column, ``q_u``, ``q_du``, and ``front_kind`` / ``front_all`` on the means of ``x`` and ``y``."""
    table = summarise(rows, by=("kind", "disturbance", "point"))
    first = {(r["kind"], r["disturbance"], r["point"]): r for r in reversed(rows)}
    for t in table:
        src = first[(t["kind"], t["disturbance"], t["point"])]
        t["q_u"], t["q_du"] = src["q_u"], src["q_du"]
    for scope, keys in (("front_kind", ("kind", "disturbance")), ("front_all", ("disturbance",))):
        groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
        for t in table:
            groups.setdefault(tuple(t[k] for k in keys), []).append(t)
        for grp in groups.values():
            for t, on in zip(grp, front([g[f"{x}_mean"] for g in grp], [g[f"{y}_mean"] for g in grp])):
                t[scope] = on
    return table
