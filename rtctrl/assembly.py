"""The composition root: every run is assembled here, once, from the configuration.

The subsystems never see the whole :class:`~rtctrl.config.Config`: each takes its own
section plus explicit values (the period, the robot, the reference). This module is the
one place that reads the configuration as a whole and wires the parts together::

    parts = Assembly(cfg, duration=None)       robot, reference, period, run length
    plant = parts.plant()                       the simulated robot (sim backend, emulated drives)
    drives = parts.drives()                     UNCONFIGURED drive set of drives.backend; with
                                                drives.emulate also the emulated drives on its bus
    design = parts.design()                     the offline H2 / H-inf / H_a designs (cached), or
                                                None for a kind that needs none
    controller = parts.controller(design)       the law of controller.kind
    result = parts.run(clock=..., drives=..., controller=..., sinks=...)   the loop

The daemon (``rtctrl run``), :func:`simulate` (``rtctrl simulate``, ``compare``, the
tests) and the benchmarks all assemble through it. Building is not real-time; nothing
here runs inside a cycle.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Callable, Iterable

import numpy as np

from drivers import open_drives as open_backend
from drivers.base import DriveSet, DriveWiring
from rtctrl.control.factory import Gains, gains_from_design, make_controller, uses_output_feedback
from rtctrl.control.settings import KINDS, ControllerConfig, estimator_for
from rtctrl.loop.clock import SimulatedClock
from rtctrl.loop.runner import CommandPlane, RunResult, StopRequest, run as run_loop
from rtctrl.loop.sinks import ArraySink
from rtctrl.model import Robot
from rtctrl.model.trajectory import Reference
from rtctrl.protocols import Clock, CommandSource, Controller, RecordSink

if TYPE_CHECKING:
    from rtctrl.aniso.robot_design import RobotDesigns
    from rtctrl.config import Config
    from rtctrl.model.disturbance import DisturbanceGenerator, ShapingFilter
    from sim_hw.plant import Plant

#: Disturbance samples prepared beyond the run (activation, overruns).
_MARGIN_STEPS = 1000


def run_length(cfg: Config, duration: float | None = None) -> float:
    """Length of a run in s: ``duration`` when given, else ``loop.duration``, else the end
    of the configured trajectory."""
    if duration is not None:
        return float(duration)
    if cfg.loop.duration is not None:
        return float(cfg.loop.duration)
    return float(Reference(cfg.trajectory).t_end)


def run_cycles(cfg: Config, duration: float | None = None) -> int:
    """Number of cycles of a run: :func:`run_length` / ``loop.period``, at least 1."""
    return max(1, int(round(run_length(cfg, duration) / cfg.loop.period)))


class Assembly:
    """The parts of one run of ``cfg``, built on demand; ``duration`` s overrides the run length.

    ``robot`` and ``reference`` are built once and shared by every part (plant, controller,
    command plane); ``period`` is ``loop.period``; ``length`` s and ``n_cycles`` the run's.
    """

    def __init__(self, cfg: Config, duration: float | None = None) -> None:
        self.cfg = resolved(cfg)                        # design.a / controller.estimator: auto -> values
        self.period = float(cfg.loop.period)
        self.robot = Robot(cfg.robot)
        self.reference = Reference(cfg.trajectory)
        self.length = run_length(cfg, duration)
        self.n_cycles = max(1, int(round(self.length / self.period)))

    # ------------------------------------------------------------------ hardware
    def plant(self) -> Plant:
        """The simulated robot: the model with the ``plant`` mismatch, the disturbance when
        enabled (samples prepared for the whole run: RT-safe sampling), at rest at the
        trajectory's start."""
        from sim_hw.plant import Plant

        cfg = self.cfg
        gen = disturbance_generator(cfg, self.period) if cfg.disturbance.enabled else None
        if gen is not None:
            gen.prepare(int(math.ceil(self.length / self.period)) + _MARGIN_STEPS)
        plant = Plant(self.robot, cfg.plant, self.period, gen)
        plant.reset(self.reference.p0)
        return plant

    def drives(self, plant_factory: Callable[[], Any] | None = None) -> DriveSet:
        """The UNCONFIGURED drive set of ``drives.backend``.

        ``plant_factory()`` builds the simulated plant (default :meth:`plant`) of the sim
        backend, or of the emulated CiA 402 drives that ``drives.emulate`` starts on the
        master's channel (served inline by the master or by their own thread; closed with
        the drive set).
        """
        cfg = self.cfg
        factory = plant_factory or self.plant
        wiring = DriveWiring(period=self.period, torque_limit=cfg.robot.u_max, plant_factory=factory)
        if cfg.drives.backend == "sim" or cfg.drives.emulate == "none":
            return open_backend(cfg.drives, wiring)
        from sim_hw import emulated402

        emu = emulated402.from_config(cfg.drives, factory(), max_torque=cfg.robot.u_max)
        emu.start()                                              # serves SDO / NMT during configure()
        try:
            return open_backend(cfg.drives, DriveWiring(
                period=self.period, torque_limit=cfg.robot.u_max,
                peer=emu if cfg.drives.emulate == "inline" else None, owned=(emu,)))
        except BaseException:
            emu.close()
            raise

    # ------------------------------------------------------------------ control
    def needs_design(self) -> bool:
        """Whether ``controller.kind`` needs the offline design."""
        return KINDS[self.cfg.controller.kind].design

    def design(self, progress: Callable[[str], None] | None = None, *, force: bool = False) -> RobotDesigns | None:
        """The robot designs ``controller`` uses (:func:`design_needs`; from the design cache,
        else solved and stored), or None when ``controller.kind`` needs none. A design the
        controller does not use is not solved, so it cannot stop the run."""
        if not self.needs_design():
            return None
        return load_design(self.cfg, progress, force=force, robot=self.robot,
                           needed=design_needs(self.cfg.controller))

    def controller(self, design: RobotDesigns | None = None, *, gains: Gains | None = None) -> Controller:
        """The controller of ``controller.kind``, its gains from ``gains`` or else from
        ``design`` (loaded when None and the kind needs one). Not RT."""
        cfg = self.cfg
        if gains is None and self.needs_design():
            chosen = design if design is not None else self.design()
            assert chosen is not None                      # needs_design(): design() loads one
            gains = gains_from_design(cfg.controller, chosen)
        return make_controller(cfg.controller, gains, robot=self.robot, reference=self.reference,
                               period=self.period, u_max=cfg.robot.u_max)

    def start_distance(self, theta: np.ndarray) -> float:
        """Distance (m) of the tool at the drive angles ``theta`` from the trajectory's start."""
        return float(np.hypot(*(self.robot.fk(theta) - self.reference.p0)))

    # ------------------------------------------------------------------ the loop
    def run(self, *, clock: Clock, drives: DriveSet, controller: Controller, sinks: Iterable[RecordSink] = (),
            progress: Callable[[int, int], None] | None = None, stop: StopRequest | None = None,
            commands: CommandSource | None = None,
            on_enabled: Callable[[dict[str, Any] | None], None] | None = None) -> RunResult:
        """Run the loop of ``loop`` for this run's length (:func:`rtctrl.loop.runner.run`);
        ``commands`` (the sidecar's mailbox) turns the command plane on; ``on_enabled`` is
        called once the drives are enabled (with the start-up gate's certificate)."""
        plane = (None if commands is None
                 else CommandPlane(commands, self.start_distance, grace=self.cfg.telemetry.sidecar_grace))
        return run_loop(self.cfg.loop, self.n_cycles, clock=clock, drives=drives, controller=controller,
                        sinks=list(sinks), progress=progress, stop=stop, commands=plane, on_enabled=on_enabled)


def load_design(cfg: Config, progress: Callable[[str], None] | None = None, *, force: bool = False,
                robot: Robot | None = None, needed: Iterable[tuple[str, str]] | None = None) -> RobotDesigns:
    """The robot designs ``needed`` ((kind, problem) pairs, None = all) of ``cfg`` (design
    cache, else solved and stored); see :func:`rtctrl.aniso.robot_design.load_or_design`.
    Not RT (may solve SDPs)."""
    from rtctrl.aniso.robot_design import load_or_design, robot_plant

    cfg = resolved(cfg)                                 # the cache keys on the resolved design.a
    plant = robot_plant(robot or Robot(cfg.robot), float(cfg.loop.period), cfg.design, cfg.disturbance)
    return load_or_design(cfg.design, plant, progress, force=force, needed=needed)


def design_needs(settings: ControllerConfig) -> frozenset[tuple[str, str]]:
    """The (kind, problem) designs the controller of ``settings`` reads (what
    :func:`rtctrl.control.factory.gains_from_design` picks): the reference law of its kind
    (``ha`` / ``h2`` / ``hinf``) or of ``ha_design`` (MPC kinds: K_x, K_r and the anytime
    fallback), that design's filter when ``estimator`` is ``design`` or ``auto`` (else the Kalman
    filter, always computed), and its output feedback for ``mpc_ha_attenuation``, ``ha_output_feedback``
    and ``mpc_ha_reference`` with ``ha_law = output_feedback``. Empty for a kind without a design."""
    kind = KINDS[settings.kind]
    if not kind.design:
        return frozenset()
    law = settings.kind if kind.family == "reference_law" else settings.ha_design
    need = {(law, "reference")}
    if settings.estimator != "kalman":                  # design, or auto not resolved yet (a > 0 or not)
        need.add((law, "filter"))
    if uses_output_feedback(settings):
        need.add((law, "output_feedback"))
    return frozenset(need)


def resolved(cfg: Config) -> Config:
    """``cfg`` with its ``auto`` values resolved (``cfg`` itself when it has none). Not RT.

    ``design.a: auto`` -> the mean anisotropy of the disturbance model
    (:func:`rtctrl.aniso.level.resolve_design`; 0.0 for white noise, the H2 member);
    ``controller.estimator: auto`` -> ``design`` at a level a > 0, ``kalman`` at a = 0
    (:func:`rtctrl.control.settings.estimator_for`). Every run resolves here, so the designs, the
    design cache key and the controller see numbers; the configuration shown keeps ``auto``.
    """
    import dataclasses

    from rtctrl.aniso.level import resolve_design

    design = resolve_design(cfg.design, cfg.disturbance)
    estimator = estimator_for(cfg.controller.estimator, design.level)
    if design is cfg.design and estimator == cfg.controller.estimator:
        return cfg
    return dataclasses.replace(cfg, design=design, controller=dataclasses.replace(cfg.controller, estimator=estimator))


#: Raw worst-case filters already computed in this process: (design key, kind, a) -> filter.
_WORST_CASE: dict[tuple[str, str, float], ShapingFilter] = {}


def disturbance_filter(cfg: Config, design: RobotDesigns | None = None) -> ShapingFilter:
    """The normalised shaping filter of ``cfg.disturbance`` (see
    :func:`rtctrl.model.disturbance.shaping_filter`).

    ``worst_case[:KIND]``: the worst-case filter (:func:`rtctrl.aniso.norms.worst_case_filter`)
    at level ``design.a`` of the closed loop w -> z of the KIND output-feedback design
    (from ``design``, else loaded: that design only), computed once per process. Not RT.
    """
    from rtctrl.model.disturbance import ShapingFilter, shaping_filter

    d = cfg.disturbance
    if d.base_model != "worst_case":
        return shaping_filter(d)
    from rtctrl.aniso.norms import worst_case_filter
    from rtctrl.aniso.synthesis import output_feedback_closed_loop

    kind = d.worst_case_kind
    level = resolved(cfg).design.level                        # design.a: auto is refused (circular)
    dz = design
    if dz is None or kind not in dz.output_feedback:          # only the loop it needs
        dz = load_design(cfg, needed={(kind, "output_feedback")})
    key = (dz.key, kind, level)
    if key not in _WORST_CASE:
        of = dz.output_feedback[kind]
        G, _ = worst_case_filter(output_feedback_closed_loop(dz.plant, of.A_c, of.B_c, of.C_c, of.D_c),
                                 level)
        _WORST_CASE[key] = ShapingFilter(*G.arrays())
    return shaping_filter(d, _WORST_CASE[key])


def disturbance_generator(cfg: Config, period: float, design: RobotDesigns | None = None) -> DisturbanceGenerator:
    """The disturbance generator of ``cfg.disturbance`` at ``period`` s (worst case: its filter
    from :func:`disturbance_filter`, ``design`` loaded when None). Not RT."""
    from rtctrl.model.disturbance import DisturbanceGenerator

    d = cfg.disturbance
    shaping = disturbance_filter(cfg, design) if d.enabled and d.base_model == "worst_case" else None
    return DisturbanceGenerator(d, period, shaping=shaping)


def build_plant(cfg: Config, duration: float | None = None) -> Plant:
    """The simulated plant of ``cfg`` for a run of ``duration`` s (see :meth:`Assembly.plant`)."""
    return Assembly(cfg, duration).plant()


def open_drives(cfg: Config, plant_factory: Callable[[], Any] | None = None,
                duration: float | None = None) -> DriveSet:
    """The UNCONFIGURED drive set of ``cfg`` (see :meth:`Assembly.drives`)."""
    return Assembly(cfg, duration).drives(plant_factory)


def build_controller(cfg: Config, design: RobotDesigns | None = None) -> Controller:
    """The controller of ``cfg.controller.kind`` (see :meth:`Assembly.controller`)."""
    return Assembly(cfg).controller(design)


def simulate(cfg: Config, controller: Controller | None = None,
             progress: Callable[[int, int], None] | None = None, *, duration: float | None = None,
             sinks: Iterable[RecordSink] = (), plant_hook: Callable[[Any], Any] | None = None) -> RunResult:
    """Offline run on the simulated clock and the sim drive backend (the daemon's own loop).

    Builds the configured controller when ``controller`` is None and the sim drives
    regardless of ``drives.backend``; ``RunResult.records`` holds every cycle (further
    ``sinks`` get them too). ``duration`` s overrides ``loop.duration`` (the plant
    prepares its disturbance for it); ``plant_hook(plant) -> plant`` may wrap or inspect
    the plant the drives are built on (:func:`rtctrl.compare.runner.run_controller`
    observes the true positions through it). The real-time measures of
    ``loop.realtime`` and the collector policy ``loop.gc`` are not applied offline: a simulated
    clock has no deadline a collection could miss, and the policy's full collection costs ~0.1 s
    per run in a process that holds the designs (a tenth of a 7 s simulation).
    """
    import dataclasses

    sim_cfg = dataclasses.replace(
        cfg,
        drives=dataclasses.replace(cfg.drives, backend="sim", emulate="none"),
        loop=dataclasses.replace(cfg.loop, realtime=type(cfg.loop.realtime)(), gc="default",
                                 duration=run_length(cfg, duration)),
    )
    parts = Assembly(sim_cfg)
    if controller is None:
        controller = parts.controller()
    array = ArraySink(parts.n_cycles)
    factory = None if plant_hook is None else (lambda: plant_hook(parts.plant()))
    drives = parts.drives(factory)
    try:
        return parts.run(clock=SimulatedClock(), drives=drives, controller=controller, sinks=[array, *sinks],
                         progress=progress)
    finally:
        drives.shutdown()
