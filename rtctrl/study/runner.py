"""Run a study: plan, serve what the cache has, execute the rest, pair each run with its twin.

:func:`run_study` is ``rtctrl study`` without the argument parsing. The distinct
configurations (disturbed runs and twins; one twin serves every seed) are looked up in the
run cache by :func:`rtctrl.study.plan.run_key`; the missing ones run through
:func:`rtctrl.study.engine.execute_all` and are cached as soon as each returns. Before any
run, the designs are loaded or solved once here (so that the workers find them in the
design cache) and each disturbance's normalised shaping filter and mean anisotropy are
computed (``disturbances.json``). With a :class:`Grid`, ``mpc_tuned`` is first calibrated on
seeds disjoint from the evaluation seeds, and the Pareto grid of the MPC kinds runs with the
study (:mod:`rtctrl.study.grid`). Not RT.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Sequence, TextIO

from rtctrl import assembly
from rtctrl.study import analysis
from rtctrl.study.engine import execute_all
from rtctrl.study.grid import apply_tuning, choose, pareto_plan, point_label, tuning_plan
from rtctrl.study.plan import RunSpec, make_plan, run_key
from rtctrl.study.runs import RunCache, RunData, execute

if TYPE_CHECKING:
    from rtctrl.config import Config


@dataclass
class StudyResult:
    """A study's rows (one per run, see :func:`rtctrl.study.outputs.write_runs`), the disturbances'
    filters and mean anisotropies, and how its simulations (runs and twins) ran: ``executed``,
    served ``from_cache``, ``failed``, the engine's ``mode`` and ``workers``, wall time (s) of the
    execution."""

    rows: list[dict[str, Any]]
    disturbances: dict[str, dict[str, Any]]
    kinds: tuple[str, ...]
    seeds: tuple[int, ...]
    executed: int = 0
    from_cache: int = 0
    failed: int = 0
    mode: str = "none"
    workers: int = 0
    wall: float = 0.0
    pareto: list[dict[str, Any]] = field(default_factory=list)
    tuning: dict[str, dict[str, Any]] = field(default_factory=dict)
    grid: Grid | None = None


def describe_disturbance(cfg: Config) -> dict[str, Any]:
    """The normalised shaping filter (A, B, C, D) of ``cfg.disturbance``, its power and mean anisotropy
    (Riccati / Kalman-DARE route, :func:`rtctrl.aniso.level.filter_mean_anisotropy`), the design level
    ``design_a`` the runs use (``design.a`` resolved: ``auto`` follows the disturbance) and the section."""
    from rtctrl.aniso.level import filter_mean_anisotropy

    g = assembly.disturbance_filter(cfg)
    return {"model": cfg.disturbance.model, "mean_anisotropy": filter_mean_anisotropy(g),
            "design_a": assembly.resolved(cfg).design.level, "power": g.power(), "filter": g.to_dict(),
            "section": dataclasses.asdict(cfg.disturbance)}


def _row(spec: RunSpec, run: Any, twin: Any, period: float, w_e: float, w_u: float) -> dict[str, Any]:
    row: dict[str, Any] = {"kind": spec.kind, "disturbance": spec.disturbance, "seed": spec.seed}
    errors = [f"{what}: {type(r).__name__}: {r}" for what, r in (("run", run), ("twin", twin))
              if isinstance(r, BaseException)]
    if run is None or twin is None:
        errors.append("not run")
    ok = not errors
    row.update({"status": "ok" if ok else "failed", "error": "; ".join(errors),
                "reason": run.reason if isinstance(run, RunData) else "",
                "twin_reason": twin.reason if isinstance(twin, RunData) else "",
                "cached": bool(ok and run.cached and twin.cached),
                "wall_s": run.wall if isinstance(run, RunData) else math.nan})
    metrics = analysis.run_metrics(run, twin, period, w_e, w_u) if ok else {c: math.nan for c in analysis.COLUMNS}
    row.update(metrics)
    return row


@dataclass(frozen=True)
class Grid:
    """The options of a Pareto study and of the tuning (:mod:`rtctrl.study.grid`): the q_u and q_du
    grids, whether to run the Pareto grid (``pareto``, fronts of ``objectives`` = (tracking, effort))
    and to tune ``mpc_tuned`` (``tune``: on ``tune_seeds`` calibration seeds, minimising ``tune_metric``)."""

    q_u: tuple[float, ...] = (3.0e-4, 1.0e-3, 3.0e-3)
    q_du: tuple[float, ...] = (0.0, 2.0e-4, 1.0e-3)
    pareto: bool = False
    objectives: tuple[str, str] = ("e_norm_rms", "u_rms")
    tune: bool = False
    tune_seeds: int = 3
    tune_metric: str = "z_rms"


class _Executor:
    """Runs specs (a run and its twin each) through the cache and the engine, counting over its calls."""

    def __init__(self, cfg: Config, cache_dir: str | Path, fn: Callable[[Config], RunData],
                 engine: dict[str, Any]) -> None:
        self.cache = RunCache(cache_dir)
        self.fn, self.engine = fn, engine
        self.period, self.w_e, self.w_u = float(cfg.loop.period), float(cfg.design.w_e), float(cfg.design.w_u)
        self.executed = self.from_cache = self.failed = self.workers = 0
        self.wall = 0.0
        self.mode = "none"

    def rows(self, plan: Sequence[RunSpec]) -> list[dict[str, Any]]:
        """One row per spec of ``plan`` (:func:`_row`; a grid point adds point, q_u, q_du)."""
        configs: dict[str, Config] = {}
        labels: dict[str, str] = {}
        for s in plan:
            for c, label in ((s.cfg, s.label), (s.twin, s.label.rsplit("/", 1)[0] + "/twin")):
                key = run_key(c)
                configs.setdefault(key, c)
                labels.setdefault(key, label)
        results: dict[str, Any] = {}
        for key in configs:
            hit = self.cache.get(key)
            if hit is not None:
                results[key] = hit
        todo = {k: c for k, c in configs.items() if k not in results}

        def on_result(key: str, result: Any) -> None:
            results[key] = result
            if isinstance(result, RunData):
                self.cache.put(key, result)

        t0 = time.perf_counter()
        how = execute_all(self.fn, todo, on_result, labels=labels, **self.engine)
        self.wall += time.perf_counter() - t0
        if how["mode"] != "none":
            self.mode, self.workers = how["mode"], how["workers"]
        failed = sum(1 for k in todo if not isinstance(results.get(k), RunData))
        self.executed += len(todo) - failed
        self.failed += failed
        self.from_cache += len(configs) - len(todo)
        out = []
        for s in plan:
            row = _row(s, results.get(run_key(s.cfg)), results.get(run_key(s.twin)), self.period, self.w_e,
                       self.w_u)
            if s.point is not None:
                row.update({"point": point_label(s.point), "q_u": s.point[0], "q_du": s.point[1]})
            out.append(row)
        return out


def run_study(cfg: Config, kinds: Sequence[str], disturbances: Sequence[str], seeds: int, cache_dir: str | Path, *,
              workers: int | None = None, scheduler: str | None = None, progress: bool | None = None,
              stream: TextIO | None = None, fn: Callable[[Config], RunData] = execute,
              grid: Grid | None = None) -> StudyResult:
    """Every (kind, disturbance, seed) of ``cfg`` (taken as given) with its twin; see the module docstring.

    ``workers`` / ``scheduler`` / ``progress`` as in :func:`rtctrl.study.engine.execute_all`;
    ``fn`` runs one configuration (default :func:`rtctrl.study.runs.execute`). ``grid``: with
    ``tune``, first ``mpc_tuned`` is calibrated (:func:`rtctrl.study.grid.tuning_plan` on the
    calibration seeds, one engine call) and its evaluation runs use the chosen weights; with
    ``pareto``, the grid points of the MPC kinds run with the study (one engine call).
    """
    grid = grid or Grid()
    plan = make_plan(cfg, kinds, disturbances, seeds)
    first = {s.disturbance: s.cfg for s in plan if s.kind == plan[0].kind and s.seed == plan[0].seed}
    for c in first.values():
        assembly.load_design(c)                      # solve once here, the workers then load it
    described = {name: describe_disturbance(c) for name, c in first.items()}
    ex = _Executor(cfg, cache_dir, fn, {"workers": workers, "scheduler": scheduler, "progress": progress,
                                        "stream": stream})
    tuning: dict[str, dict[str, Any]] = {}
    if grid.tune:
        calibration = ex.rows(tuning_plan(cfg, disturbances, grid.q_u, seeds, grid.tune_seeds))
        tuning = choose(calibration, grid.tune_metric)
        for entry in tuning.values():
            entry["q_yr"] = list(cfg.controller.tuned.q_yr)
            entry["evaluation_seeds"] = [cfg.disturbance.seed + i for i in range(seeds)]
        plan = apply_tuning(plan, tuning)
    extra = pareto_plan(cfg, kinds, disturbances, seeds, grid.q_u, grid.q_du) if grid.pareto else []
    rows = ex.rows(list(plan) + extra)
    return StudyResult(rows=rows[:len(plan)], disturbances=described, kinds=tuple(kinds),
                       seeds=tuple(sorted({s.seed for s in plan})), executed=ex.executed,
                       from_cache=ex.from_cache, failed=ex.failed, mode=ex.mode, workers=ex.workers, wall=ex.wall,
                       pareto=rows[len(plan):], tuning=tuning, grid=grid)
