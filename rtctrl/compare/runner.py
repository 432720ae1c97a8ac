"""Run every controller on the same plant, trajectory and disturbance; write table and figures.

Each controller runs through :func:`rtctrl.assembly.simulate` (the one offline
path: :func:`rtctrl.loop.runner.run`, the daemon's loop code, read -> update -> write,
on a :class:`~rtctrl.loop.clock.SimulatedClock` with the ``sim`` drive backend
stepping the nonlinear plant). :func:`run_controller` is also ``rtctrl simulate``.
All runs share:

* the nonlinear plant with the model mismatch :data:`MISMATCH` (unless the caller
  keeps the configured ``plant`` section),
* the configured 'S' reference (``trajectory``),
* the seeded disturbance with its artificial increase (``disturbance``; the same
  seed, hence the same sequence, for every controller),
* one offline design (:func:`rtctrl.assembly.load_design`, cached).

Only ``controller.kind`` differs between the runs. The true tool positions are
taken from the plant (a simulation knows them), so the errors in the table are
true tracking errors p - r, not the noisy measurements y - r.
Not RT (offline tool).
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Sequence, TextIO

import numpy as np

from rtctrl import assembly
from rtctrl.metrics import disturbance_window, tracking_metrics
from rtctrl.outfiles import write_text
from rtctrl.progress import ProgressBar

if TYPE_CHECKING:
    from rtctrl.aniso.robot_design import RobotDesigns
    from rtctrl.config import Config
    from rtctrl.protocols import Controller
    from sim_hw.plant import Plant

#: Controller kinds in the order of the paper's figures: Fig. 2 (H2, H-inf, H_a),
#: Fig. 3 (MPC), Fig. 4 (tuned MPC), MPC + H_a attenuation (eq. 30), Fig. 5 (proposed).
KINDS: tuple[str, ...] = ("h2", "hinf", "ha", "mpc", "mpc_tuned", "mpc_ha_attenuation",
                          "mpc_ha_reference")

#: The comparison's plant mismatch (``plant`` keys): the true robot is 10 % heavier,
#: has 10 % more inertia, 20 % more viscous friction and 0.01 N m Coulomb friction per
#: drive that the model does not know (spec robot.md §5.1 suggests 5-10 % mass errors
#: and 0.01-0.02 N m Coulomb friction).
MISMATCH: dict[str, float] = {"mass_factor": 1.1, "inertia_factor": 1.1, "friction_factor": 1.2,
                              "coulomb_friction": 0.01}


@dataclass
class RunOutput:
    """One controller's run: records (K,) CYCLE_DTYPE, true positions (K, 2) m, metrics."""

    kind: str
    records: np.ndarray
    position: np.ndarray
    metrics: dict[str, float]
    reason: str
    safety_text: str
    wall: float


class RunsProgress(ProgressBar):
    """A progress bar over ``total`` cycles of several runs (``compare``), the current run's name
    beside it; drawn only on a terminal (:mod:`rtctrl.progress`)."""

    def __init__(self, total: int, stream: TextIO | None = None, show: bool | None = None) -> None:
        super().__init__(max(1, int(total)), stream, desc="compare", unit="cycle", show=show)
        self.done = 0

    def start(self, label: str) -> None:
        """Begin the next run (its name is shown next to the bar)."""
        self.label(label)

    def callback(self, base: int) -> Callable[[int, int], None]:
        """A ``progress(k, n)`` for :func:`rtctrl.loop.runner.run` whose cycle 0 is ``base`` overall."""
        return lambda k, n: self.to(base + k + 1)

    def finish_run(self, cycles: int) -> None:
        """Count one finished run of ``cycles`` cycles."""
        self.done += cycles
        self.to(self.done)


def with_mismatch(cfg: Config, mismatch: dict[str, float] | None = MISMATCH) -> Config:
    """``cfg`` with the ``plant`` keys of ``mismatch`` replaced (None: unchanged)."""
    if not mismatch:
        return cfg
    changes: dict[str, Any] = dict(mismatch)  # plant keys of their own types (float, int)
    return dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant, **changes))


def with_controller(cfg: Config, **changes: Any) -> Config:
    """``cfg`` with the ``controller`` keys of ``changes`` replaced."""
    return dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, **changes))


def with_kind(cfg: Config, kind: str) -> Config:
    """``cfg`` with ``controller.kind = kind``."""
    return with_controller(cfg, kind=kind)


class _TruthSink:
    """Record sink keeping the plant's true tool position and time at each cycle's measurement.

    The plant's ``encoder_angles_into`` (what the drives and ``encoder_angles`` read through) is
    wrapped (on this plant instance only) to remember the true position and plant time whenever
    the drives sample the encoders; the record pushed after that read gets them. So record k pairs y_k
    with the true position at the same instant, whatever the plant's step count,
    and the metric phases follow the plant's (the disturbance's) time. Offline only.
    """

    dropped = 0

    def __init__(self, capacity: int) -> None:
        self.buf = np.empty((capacity, 2))
        self.t = np.empty(capacity)
        self.n = 0
        self._last = (math.nan, math.nan)
        self._last_t = math.nan

    def attach(self, plant: Plant) -> Plant:
        """Wrap ``plant.encoder_angles_into`` to note the true position at each read; returns the plant."""
        sample = plant.encoder_angles_into

        def encoder_angles_into(out: np.ndarray) -> None:
            self._last = plant.position                 # floats: no array per read
            self._last_t = plant.t
            sample(out)

        # an instance-level wrapper of the bound method: the drives built on this plant call it
        plant.encoder_angles_into = encoder_angles_into  # type: ignore[method-assign]
        return plant

    def push(self, rec: np.void) -> None:
        n = self.n
        if n < self.buf.shape[0]:
            self.buf[n, 0], self.buf[n, 1] = self._last   # two item stores: cheaper than a row from a tuple
            self.t[n] = self._last_t
            self.n = n + 1
        else:
            self.dropped += 1

    def push_event(self, t: float, kind: str, text: str, data: dict | None = None) -> None:
        pass

    def close(self) -> None:
        pass


def run_controller(cfg: Config, design: RobotDesigns | None = None, *, duration: float | None = None,
                   progress: Callable[[int, int], None] | None = None,
                   controller: Controller | None = None) -> RunOutput:
    """Run ``cfg.controller.kind`` once on the simulated plant through the daemon's loop.

    ``cfg`` is used as given (apply :func:`with_mismatch` / :func:`with_kind` before);
    ``design`` the robot design (loaded when None and the kind needs one);
    ``controller`` the controller to run (built from ``cfg`` and ``design`` when None,
    e.g. a timing proxy in a benchmark). The run is :func:`rtctrl.assembly.simulate`
    (``duration`` s, default :func:`rtctrl.assembly.run_length`), its plant
    observed by a :class:`_TruthSink`; the metrics use the true positions, the phases
    the plant's time.
    """
    if controller is None:
        controller = assembly.build_controller(cfg, design)
    truth = _TruthSink(assembly.run_cycles(cfg, duration))
    wall0 = time.perf_counter()
    res = assembly.simulate(cfg, controller, progress, duration=duration, sinks=[truth],
                            plant_hook=truth.attach)
    wall = time.perf_counter() - wall0
    records = np.array(res.records)
    position = truth.buf[: truth.n].copy()
    metrics = tracking_metrics(records, cfg.loop.period, disturbance_window(cfg.disturbance),
                               position=position, t=truth.t[: truth.n])
    return RunOutput(cfg.controller.kind, records, position, metrics, res.reason, res.safety_text, wall)


def _run_plan(plan: Sequence[tuple[str, Config]], design: RobotDesigns, duration: float | None,
              progress: bool, stream: TextIO | None) -> list[RunOutput]:
    """Run each (label, cfg) of ``plan`` with one progress bar over all of them (with ``progress``; on a
    terminal)."""
    total = sum(assembly.run_cycles(c, duration) for _, c in plan)
    outs = []
    with RunsProgress(total, stream, show=None if progress else False) as bar:
        for label, c in plan:
            bar.start(label)
            out = run_controller(c, design, duration=duration, progress=bar.callback(bar.done) if progress else None)
            bar.finish_run(len(out.records))
            outs.append(out)
    return outs


def run_comparison(cfg: Config, kinds: Sequence[str] = KINDS, *, design: RobotDesigns | None = None,
                   duration: float | None = None, progress: bool = True,
                   stream: TextIO | None = None) -> list[RunOutput]:
    """Run every kind on ``cfg`` (taken as given: same plant, reference, disturbance).

    The design (when None: :func:`rtctrl.assembly.load_design` of ``cfg``, cached) is
    shared by every run. With ``progress`` a bar over all runs is drawn on ``stream`` (stderr).
    """
    plan = [(kind, with_kind(cfg, kind)) for kind in kinds]
    design = assembly.load_design(cfg) if design is None else design
    return _run_plan(plan, design, duration, progress, stream)


#: Default sweeps of :func:`tradeoff`: the MPC's torque weight, the proposed law's Q_dU.
TRADEOFF_Q_U: tuple[float, ...] = (3e-4, 1e-3, 3e-3, 1e-2)
TRADEOFF_Q_DU: tuple[float, ...] = (0.0, 3e-4, 1e-3, 3e-3, 1e-2)


def tradeoff(cfg: Config, design: RobotDesigns | None = None, *, q_u: Sequence[float] = TRADEOFF_Q_U,
             q_du: Sequence[float] = TRADEOFF_Q_DU, duration: float | None = None,
             progress: bool = True, stream: TextIO | None = None) -> list[dict[str, Any]]:
    """Weight sweeps on the comparison's plant and disturbance, for the trade-off figure.

    Conventional MPC (``mpc``) with ``controller.q_u`` = each value of ``q_u`` (all four
    drives), and the proposed law (``mpc_ha_reference``) with ``controller.q_du`` = each
    value of ``q_du`` at the configured q_u; ``design`` as in :func:`run_comparison`.
    Returns one dict per run: kind, param, value, reason and the run's metrics.
    """
    points = [("mpc", "q_u", float(v)) for v in q_u] + [("mpc_ha_reference", "q_du", float(v)) for v in q_du]
    plan = []
    for kind, param, value in points:
        c = with_kind(cfg, kind)
        plan.append((f"{kind} {param}={value:g}", with_controller(c, **{param: (value,) * 4})))
    design = assembly.load_design(cfg) if design is None else design
    outs = _run_plan(plan, design, duration, progress, stream)
    return [{"kind": kind, "param": param, "value": value, "reason": out.reason, **out.metrics}
            for (kind, param, value), out in zip(points, outs)]


def write_outputs(out_dir: Path, cfg: Config, runs: Sequence[RunOutput], *,
                  sweep: Sequence[dict[str, Any]] | None = None,
                  extra_info: dict[str, Any] | None = None, dpi: float | None = None) -> list[Path]:
    """Write the table (metrics.csv, metrics.md), the figures and run_info.json into ``out_dir``.

    Figures: ``run_<kind>.png`` per controller (paper Figs. 2-5), ``workspace.png``
    (Fig. 6), ``disturbance.png`` (Fig. 7), ``summary.png`` (bars); with ``sweep``
    (from :func:`tradeoff`) also ``tradeoff.csv`` and ``tradeoff.png``, at ``dpi`` (default
    :data:`rtctrl.compare.figures.DPI`). Returns the paths.
    """
    from rtctrl.compare import figures, table
    from rtctrl.model.disturbance import DisturbanceGenerator

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    res = figures.DPI if dpi is None else dpi
    period = cfg.loop.period
    window = disturbance_window(cfg.disturbance)
    rows = {r.kind: r.metrics for r in runs}
    written = [out_dir / "metrics.csv", out_dir / "metrics.md"]
    table.write_csv(written[0], rows)
    write_text(written[1], table.markdown(rows))
    u_lim = max(float(np.max(np.abs(r.records["u"]))) for r in runs) * 1.05 or None
    for r in runs:
        m = r.metrics
        title = (f"{r.kind}: RMS error x {m['e_rms_x_all']:.3g} mm, y {m['e_rms_y_all']:.3g} mm; "
                 f"RMS torque {m['u_rms_all']:.3g} Nm, RMS increment {m['du_rms_all']:.3g} Nm")
        path = out_dir / f"run_{r.kind}.png"
        figures.plot_run(path, r.kind, r.records, period, window, position=r.position,
                         torque_limit=u_lim, title=title, dpi=res)
        written.append(path)
    ref = runs[0].records["r"]
    path = out_dir / "workspace.png"
    figures.plot_workspace(path, assembly.Assembly(cfg).robot, ref, {r.kind: r.position for r in runs}, dpi=res)
    written.append(path)
    n = len(runs[0].records)
    w = DisturbanceGenerator(cfg.disturbance, period).all(n)
    path = out_dir / "disturbance.png"
    figures.plot_disturbance(path, w, period, window, sigma_a=cfg.disturbance.sigma_a,
                             sigma_y=cfg.disturbance.sigma_y, dpi=res)
    written.append(path)
    path = out_dir / "summary.png"
    figures.plot_summary(path, rows, dpi=res)
    written.append(path)
    if sweep:
        path = out_dir / "tradeoff.csv"
        table.write_sweep_csv(path, sweep)
        written.append(path)
        path = out_dir / "tradeoff.png"
        figures.plot_tradeoff(path, rows, sweep, dpi=res)
        written.append(path)
    info = {
        "kinds": [r.kind for r in runs],
        "runs": {r.kind: {"reason": r.reason, "safety": r.safety_text, "cycles": len(r.records),
                          "wall_s": round(r.wall, 3)} for r in runs},
        "controller": dataclasses.asdict(cfg.controller),
        "design": dataclasses.asdict(cfg.design),
        "resolved": {"design.a": assembly.resolved(cfg).design.a,            # what `auto` became
                     "controller.estimator": assembly.resolved(cfg).controller.estimator},
        "plant": dataclasses.asdict(cfg.plant),
        "disturbance": dataclasses.asdict(cfg.disturbance),
        "trajectory": dataclasses.asdict(cfg.trajectory),
        "period": period,
        **(extra_info or {}),
    }
    path = out_dir / "run_info.json"
    write_text(path, json.dumps(info, indent=1, default=str))
    written.append(path)
    return written
