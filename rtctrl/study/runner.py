"""Run a study: plan, serve what the cache has, execute the rest, pair each run with its twin.

:func:`run_study` is ``rtctrl study`` without the argument parsing. The distinct
configurations (disturbed runs and twins; one twin serves every seed) are looked up in the
run cache by :func:`rtctrl.study.plan.run_key`; the missing ones run through
:func:`rtctrl.study.engine.execute_all` and are cached as soon as each returns. Before any
run, the designs are loaded or solved once here (so that the workers find them in the
design cache) and each disturbance's normalised shaping filter and mean anisotropy are
computed (``disturbances.json``). Not RT.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Sequence, TextIO

from rtctrl import assembly
from rtctrl.study import analysis
from rtctrl.study.engine import execute_all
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


def describe_disturbance(cfg: Config) -> dict[str, Any]:
    """The normalised shaping filter (A, B, C, D) of ``cfg.disturbance``, its power and mean anisotropy
    (Riccati / Kalman-DARE route of :func:`rtctrl.aniso.norms.mean_anisotropy`), and the section."""
    from rtctrl.aniso.norms import mean_anisotropy

    g = assembly.disturbance_filter(cfg)
    # + 0.0: the white filter's -0.0 prints as 0
    return {"model": cfg.disturbance.model, "mean_anisotropy": mean_anisotropy(*g.arrays()) + 0.0,
            "power": g.power(), "filter": g.to_dict(), "section": dataclasses.asdict(cfg.disturbance)}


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


def run_study(cfg: Config, kinds: Sequence[str], disturbances: Sequence[str], seeds: int, cache_dir: str | Path, *,
              workers: int | None = None, scheduler: str | None = None, progress: bool | None = None,
              stream: TextIO | None = None, fn: Callable[[Config], RunData] = execute) -> StudyResult:
    """Every (kind, disturbance, seed) of ``cfg`` (taken as given) with its twin; see the module docstring.

    ``workers`` / ``scheduler`` / ``progress`` as in :func:`rtctrl.study.engine.execute_all`;
    ``fn`` runs one configuration (default :func:`rtctrl.study.runs.execute`).
    """
    plan = make_plan(cfg, kinds, disturbances, seeds)
    cache = RunCache(cache_dir)
    first = {s.disturbance: s.cfg for s in plan if s.kind == plan[0].kind and s.seed == plan[0].seed}
    for c in first.values():
        assembly.load_design(c)                      # solve once here, the workers then load it
    described = {name: describe_disturbance(c) for name, c in first.items()}
    configs: dict[str, Config] = {}
    labels: dict[str, str] = {}
    for s in plan:
        for c, label in ((s.cfg, s.label), (s.twin, f"{s.kind}/{s.disturbance}/twin")):
            key = run_key(c)
            configs.setdefault(key, c)
            labels.setdefault(key, label)
    results: dict[str, Any] = {}
    for key in configs:
        hit = cache.get(key)
        if hit is not None:
            results[key] = hit
    todo = {k: c for k, c in configs.items() if k not in results}

    def on_result(key: str, result: Any) -> None:
        results[key] = result
        if isinstance(result, RunData):
            cache.put(key, result)

    t0 = time.perf_counter()
    how = execute_all(fn, todo, on_result, labels=labels, workers=workers, scheduler=scheduler,
                      progress=progress, stream=stream)
    wall = time.perf_counter() - t0
    rows = [_row(s, results.get(run_key(s.cfg)), results.get(run_key(s.twin)), float(cfg.loop.period),
                 float(cfg.design.w_e), float(cfg.design.w_u)) for s in plan]
    failed = sum(1 for k in todo if not isinstance(results.get(k), RunData))
    return StudyResult(rows=rows, disturbances=described, kinds=tuple(kinds),
                       seeds=tuple(sorted({s.seed for s in plan})), executed=len(todo) - failed,
                       from_cache=len(configs) - len(todo), failed=failed, mode=how["mode"],
                       workers=how["workers"], wall=wall)
