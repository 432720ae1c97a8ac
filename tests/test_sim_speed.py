"""The fast offline simulation path against the path it replaced (issue 12, item 4).

:class:`sim_hw.plant.Plant` integrates with fused model stages
(:meth:`rtctrl.model.dynamics.Dynamics.stage`) and evaluates the sensor geometry once per
step; :class:`plant_reference.ReferencePlant` (tests/plant_reference.py) is the previous implementation (``terms`` +
``acceleration`` per RK4 stage, IK and drive Jacobian per sensor read), kept as the
reference. The closed-loop runs through the daemon's loop (:func:`rtctrl.assembly.simulate`)
on both must give the same trajectories to 1e-12 (they are bitwise equal by construction:
same operations in the same order). No timing is asserted here (benchmarks/bench_model.py).
"""
from __future__ import annotations

import dataclasses
import tempfile

import numpy as np
import pytest

from rtctrl import assembly, config
from rtctrl.compare.runner import with_mismatch
from rtctrl.model import Robot
from plant_reference import ReferencePlant
from sim_hw.plant import Plant

#: record fields compared between the two runs
FIELDS = ("theta", "y", "xhat", "r", "u_r", "u", "sqrt_j")


def _cfg(*overrides: str):
    cfg = with_mismatch(config.load(None, ["trajectory.t_start=0.1", "trajectory.duration=1.0", "trajectory.t_end=1.3",
                                           "loop.duration=0.6", *overrides]))   # Coulomb + mass mismatch on
    return dataclasses.replace(cfg, design=dataclasses.replace(
        cfg.design, cache_dir=tempfile.mkdtemp(prefix="rtctrl-sim-speed-")))


def _run(cfg, reference: bool):
    """(records, true positions after every step) of one offline run on the fast or the reference plant."""
    truth: list[np.ndarray] = []

    def hook(plant: Plant) -> Plant:
        if reference:
            ref = ReferencePlant(plant.model, plant.cfg, plant.Ts, plant.disturbance, plant.seed)
            ref.reset(plant.state[:2])
            plant = ref
        step = plant.step

        def observed(u: np.ndarray) -> None:
            step(u)
            truth.append(plant.state)
        plant.step = observed  # type: ignore[method-assign]
        return plant

    res = assembly.simulate(cfg, plant_hook=hook)
    assert res.reason == "completed"
    return res.records, np.array(truth)


@pytest.mark.parametrize("kind", ["computed_torque", "mpc_ha_reference"])
def test_closed_loop_equals_the_reference_plant(kind):
    cfg = _cfg(f"controller.kind={kind}", "plant.encoder_noise=1e-5", "plant.substeps=2")
    fast, x_fast = _run(cfg, reference=False)
    ref, x_ref = _run(cfg, reference=True)
    assert len(fast) == len(ref) == assembly.run_cycles(cfg) and x_fast.shape == x_ref.shape
    assert np.abs(x_ref[:, :2] - x_ref[0, :2]).max() > 1e-3          # the robot moved: a real comparison
    np.testing.assert_allclose(x_fast, x_ref, rtol=0, atol=1e-12)
    for name in FIELDS:
        np.testing.assert_allclose(fast[name], ref[name], rtol=0, atol=1e-12, err_msg=name)


def test_stage_is_terms_then_acceleration_bitwise():
    """The fused stage against the two calls it replaces, on random states and torques, with
    and without Coulomb friction, force given directly and as M times an acceleration."""
    rng = np.random.default_rng(7)
    for f_c in (0.0, 0.02):
        robot = Robot(dataclasses.replace(config.default().robot, f_c=f_c))
        for _ in range(300):
            px, py = rng.uniform(-0.09, 0.09, 2)
            vx, vy = rng.uniform(-0.5, 0.5, 2)
            u = rng.uniform(-1.0, 1.0, 4)
            sx, sy = rng.normal(0.0, 0.1, 2)
            t = robot.terms(px, py, vx, vy)
            mxx, mxy, myy = t[:3]
            fx, fy = mxx * sx + mxy * sy, mxy * sx + myy * sy
            want = robot.acceleration(px, py, vx, vy, u, fx, fy, t)
            got = robot.stage(float(px), float(py), float(vx), float(vy), *map(float, u), 0.0, 0.0,
                              float(sx), float(sy))
            assert got == (*want, fx, fy)
            # near zero joint rates (the Coulomb series branch)
            assert robot.stage(float(px), float(py), 1e-9, -1e-9, *map(float, u), 0.1, 0.2)[:2] == \
                robot.acceleration(px, py, 1e-9, -1e-9, u, 0.1, 0.2)


def test_sensor_reads_match_the_model_and_repeat():
    """One geometry per step serves every read: the same values as ik / drive_jacobian, and a
    second read of the same step gives the same angles (noise drawn once per step)."""
    cfg = _cfg("plant.encoder_noise=1e-4")
    plant = assembly.build_plant(cfg)
    robot = plant.true
    for _ in range(5):
        p, v = plant.state[:2], plant.state[2:]
        a = plant.encoder_angles()
        np.testing.assert_array_equal(a, plant.encoder_angles())
        w = plant.disturbance.sample(plant.k)
        noise = a - robot.ik(p) - robot.drive_jacobian(p) @ (plant.disturbance.cfg.sigma_y * w[2:4])
        assert 0 < np.abs(noise).max() < 1e-3                     # only the encoder noise is left
        np.testing.assert_array_equal(plant.drive_velocities(), robot.drive_jacobian(p) @ v)
        plant.step(np.full(4, 0.2))
