"""Automatic weight search of the tuned MPC (``controller.kind = mpc_tuned``, paper Fig. 4).

The tuned MPC is the conventional MPC (eqs. 23-29) whose weights are chosen by a
search instead of by hand. Criterion, on a calibration run of the whole configured
'S' trajectory with a *different* disturbance (and encoder-noise) seed than the
comparison (``seed + seed_offset``), through the same loop and plant as the
comparison::

    J(q) = e(q)/e_0 + u(q)/u_0 + du(q)/du_0

* e   RMS of the true tracking error norm |p - r| (``e_norm_rms_all``),
* u   RMS torque over the four drives (``u_rms_all``),
* du  RMS torque increment per cycle (``du_rms_all``, the smoothness),

each normalised by the conventional MPC's value (``controller.q_yr``, ``controller.q_u``)
on the same calibration run, so J = 3 for the untuned MPC and the three aims weigh
the same relative change equally.

Search variables (log10): ``q_u`` (one scalar for the four drives) and ``q_yr_y`` (the
y tracking weight; ``q_yr_x`` stays at controller.q_yr[0]). The unconstrained MPC
optimum is invariant to a common scale of all weights, so fixing q_yr_x loses nothing.
Method: a compass (coordinate) search from the conventional weights, steps of
1, 0.5, 0.25 decade, within bounds, each evaluation cached; typically 10-20 runs.

Results are ``controller.tuned.q_yr`` / ``controller.tuned.q_u``: :func:`yaml_snippet`
prints them for config/default.yaml. Not RT (offline tool, runs the plant).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable

from rtctrl import assembly
from rtctrl.compare.runner import run_controller, with_controller, with_kind

if TYPE_CHECKING:
    from rtctrl.aniso.robot_design import RobotDesigns
    from rtctrl.config import Config

#: search bounds of the log10 variables
BOUNDS: dict[str, tuple[float, float]] = {"q_u": (-6.0, 0.0), "q_yr_y": (-2.0, 2.0)}
#: compass step sizes in decades, tried in order
STEPS: tuple[float, ...] = (1.0, 0.5, 0.25)


@dataclass
class TuningResult:
    """Outcome of :func:`tune`: the tuned weights, the criterion and every evaluation."""

    q_yr: tuple[float, float]
    q_u: tuple[float, float, float, float]
    criterion: float
    baseline: dict[str, float]
    best_metrics: dict[str, float]
    evaluations: list[dict[str, Any]] = field(default_factory=list)
    seed: int = 0

    def yaml_snippet(self) -> str:
        """The ``controller.tuned`` block for config/default.yaml."""
        q_yr = ", ".join(_num(v) for v in self.q_yr)
        q_u = ", ".join(_num(v) for v in self.q_u)
        return (f"controller:\n  tuned:\n"
                f"    # found by rtctrl compare --tune (criterion J = {self.criterion:.4f}, "
                f"untuned MPC = 3; calibration seed {self.seed})\n"
                f"    q_yr: [{q_yr}]\n    q_u: [{q_u}]\n")


def _num(v: float) -> str:
    """4 significant digits, always readable as a YAML float (1 -> 1.0)."""
    text = f"{v:.4g}"
    return text if any(c in text for c in ".en") else text + ".0"


def criterion(m: dict[str, float], base: dict[str, float]) -> float:
    """J = e/e_0 + u/u_0 + du/du_0 of metrics ``m`` against the baseline metrics ``base``."""
    return (m["e_norm_rms_all"] / base["e_norm_rms_all"] + m["u_rms_all"] / base["u_rms_all"]
            + m["du_rms_all"] / base["du_rms_all"])


def calibration_config(cfg: Config, seed_offset: int = 1000) -> Config:
    """``cfg`` with the disturbance and plant encoder-noise seeds moved by ``seed_offset``."""
    return dataclasses.replace(
        cfg,
        disturbance=dataclasses.replace(cfg.disturbance, seed=cfg.disturbance.seed + seed_offset),
        plant=dataclasses.replace(cfg.plant, seed=cfg.plant.seed + seed_offset))


def with_tuned(cfg: Config, q_yr: tuple[float, ...], q_u: tuple[float, ...]) -> Config:
    """``cfg`` with the tuned-MPC weights ``controller.tuned.q_yr`` / ``q_u`` replaced."""
    return with_controller(cfg, tuned=dataclasses.replace(cfg.controller.tuned, q_yr=tuple(q_yr), q_u=tuple(q_u)))


def _weights(cfg: Config, z: dict[str, float]) \
        -> tuple[tuple[float, float], tuple[float, float, float, float]]:
    q_yr = (float(cfg.controller.q_yr[0]), 10.0 ** z["q_yr_y"])
    w = 10.0 ** z["q_u"]
    return q_yr, (w, w, w, w)


def tune(cfg: Config, design: RobotDesigns | None = None, *, seed_offset: int = 1000,
         duration: float | None = None, log: Callable[[str], None] | None = None) -> TuningResult:
    """Search the tuned-MPC weights (see the module docstring). ``cfg`` is the comparison's
    configuration (plant mismatch already applied); ``design`` its robot design (when None:
    :func:`rtctrl.assembly.load_design`, cached); ``log`` receives one line per evaluation.
    """
    cal = calibration_config(cfg, seed_offset)
    design = assembly.load_design(cal) if design is None else design
    base = run_controller(with_kind(cal, "mpc"), design, duration=duration).metrics
    cache: dict[tuple[float, float], tuple[float, dict[str, float]]] = {}
    evaluations: list[dict[str, Any]] = []

    def evaluate(z: dict[str, float]) -> float:
        key = (round(z["q_u"], 6), round(z["q_yr_y"], 6))
        if key not in cache:
            q_yr, q_u = _weights(cfg, z)
            out = run_controller(with_kind(with_tuned(cal, q_yr, q_u), "mpc_tuned"), design, duration=duration)
            J = criterion(out.metrics, base) if out.reason == "completed" else math.inf
            cache[key] = (J, out.metrics)
            evaluations.append({"log10_q_u": key[0], "log10_q_yr_y": key[1], "J": J,
                                "e_norm_rms_mm": out.metrics["e_norm_rms_all"], "u_rms": out.metrics["u_rms_all"],
                                "du_rms": out.metrics["du_rms_all"], "reason": out.reason})
            if log is not None:
                log(f"tune: log10 q_u = {key[0]:+.3f}, log10 q_yr_y = {key[1]:+.3f} -> J = {J:.4f} "
                    f"(|e| {out.metrics['e_norm_rms_all']:.4g} mm, u {out.metrics['u_rms_all']:.4g} Nm, "
                    f"du {out.metrics['du_rms_all']:.4g} Nm, {out.reason})")
        return cache[key][0]

    z = {"q_u": math.log10(float(cfg.controller.q_u[0])),
         "q_yr_y": math.log10(float(cfg.controller.q_yr[1]))}
    J = evaluate(z)
    for step in STEPS:
        improved = True
        while improved:
            improved = False
            for name in ("q_u", "q_yr_y"):
                lo, hi = BOUNDS[name]
                for sign in (+1.0, -1.0):
                    trial = dict(z, **{name: min(hi, max(lo, z[name] + sign * step))})
                    if trial[name] == z[name]:
                        continue
                    Jt = evaluate(trial)
                    if Jt < J - 1e-9:
                        z, J, improved = trial, Jt, True
                        break
    q_yr, q_u = _weights(cfg, z)
    best = cache[(round(z["q_u"], 6), round(z["q_yr_y"], 6))][1]
    return TuningResult(q_yr=q_yr, q_u=q_u, criterion=J, baseline=base, best_metrics=best,
                        evaluations=evaluations, seed=cal.disturbance.seed)
