"""Shared fixtures of the control tests: the centre plant and a small closed-loop simulation.

The gains are :func:`rtctrl.control.factory.classical_gains` (LQR + DC-gain feed-forward +
steady-state Kalman filter on the centre model), independent of the SDP designs of
:mod:`rtctrl.aniso.robot_design`, so that the control code is checked on its own.
"""
from __future__ import annotations

import dataclasses
import functools
import tempfile

import numpy as np
from threadpoolctl import threadpool_limits

import rtctrl.config
from drivers.base import Feedback
from rtctrl.control import factory
from rtctrl.control.factory import Gains, make_controller
from rtctrl.record import new_records
from rtctrl.model import Robot
from rtctrl.model.disturbance import DisturbanceGenerator
from rtctrl.model.trajectory import Reference
from sim_hw.plant import Plant


@functools.lru_cache(maxsize=1)
def real_design():
    """(cfg, the SDP designs of rtctrl.aniso.robot_design) for the default config; solved once
    per test process into a fresh cache directory."""
    from rtctrl.assembly import load_design

    cfg = rtctrl.config.default()
    cfg = dataclasses.replace(cfg, design=dataclasses.replace(
        cfg.design, cache_dir=tempfile.mkdtemp(prefix="rtctrl-control-design-")))
    return cfg, load_design(cfg)


def centre_plant(cfg):
    """The generalised plant of ``cfg`` at the centre at rest."""
    return factory.centre_plant(Robot(cfg.robot), cfg.loop.period, cfg.disturbance)


def classical_gains(cfg, with_attenuation: bool = False) -> Gains:
    """The design-free a = 0 gains of ``cfg``'s centre plant."""
    return factory.classical_gains(centre_plant(cfg), with_attenuation)


def make(cfg, gains: Gains, *, robot=None, reference=None):
    """``make_controller`` with the values of ``cfg`` (robot and reference may be injected)."""
    return make_controller(cfg.controller, gains, robot=robot or Robot(cfg.robot),
                           reference=reference or Reference(cfg.trajectory), period=cfg.loop.period,
                           u_max=cfg.robot.u_max)


#: The default until 17 Dec 2026 (white disturbance, designs at a = 0.5, the Kalman filter), which the
#: control tests' properties (white-noise criteria, stationary error covariances, lags) were derived
#: for; the shipped default (coloured forces, design.a and estimator auto) is tested in
#: test_design_auto.py, test_control_controllers.py (the real design) and the daemon tests.
WHITE_KALMAN = ("disturbance.alpha_a=[]", "design.a=0.5", "controller.estimator=kalman")


def config(**controller):
    """The control tests' configuration (:data:`WHITE_KALMAN`) with ``controller`` keys replaced."""
    cfg = rtctrl.config.load(None, list(WHITE_KALMAN))
    return dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, **controller))


def simulate(cfg, gains: Gains, steps: int, *, disturbance: bool = True, plant_cfg=None, seed: int = 3,
             controller=None):
    """Run the controller on the nonlinear plant for ``steps`` cycles; returns (records, plant states,
    controller). ``controller``: reuse this one (it is reset first) instead of building one from ``gains``.
    BLAS is pinned to one thread as in the loop's process (a multi-threaded BLAS on small matrices is
    slowed down by orders of magnitude when another process holds the second core)."""
    with threadpool_limits(1):
        return _simulate(cfg, gains, steps, disturbance=disturbance, plant_cfg=plant_cfg, seed=seed,
                         controller=controller)


def _simulate(cfg, gains: Gains, steps: int, *, disturbance: bool, plant_cfg, seed: int, controller):
    robot = Robot(cfg.robot) if controller is None else controller.robot
    ref = Reference(cfg.trajectory) if controller is None else controller.reference
    Ts = cfg.loop.period
    dist = DisturbanceGenerator(cfg.disturbance, Ts, seed) if disturbance else None
    plant = Plant(robot, plant_cfg if plant_cfg is not None else cfg.plant, Ts, dist, seed)
    plant.reset(ref.p0)
    ctl = make(cfg, gains, robot=robot, reference=ref) if controller is None else controller
    fb = Feedback(4)
    fb.angle[:] = plant.encoder_angles()
    ctl.reset(fb.angle, 0.0)
    recs = new_records(steps)
    xs = np.zeros((steps, 4))
    for k in range(steps):
        fb.angle[:] = plant.encoder_angles()
        u = ctl.update(k, fb, recs[k])
        xs[k] = plant.state
        plant.step(u)
    return recs, xs, ctl
