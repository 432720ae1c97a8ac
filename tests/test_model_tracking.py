"""Computed torque: exact inversion, minimum-norm distribution, tracking of the sine-S (spec §4), simulate."""
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.linalg

from rtctrl import cli, config
from rtctrl.compare.runner import run_controller
from rtctrl.control.computed_torque import ComputedTorqueController, computed_torque
from rtctrl.control.torque_limits import saturate
from rtctrl.record import CYCLE_DTYPE
from rtctrl.metrics import METRICS, PHASES, tracking_metrics
from rtctrl.model import Robot, RobotParams
from rtctrl.model.trajectory import Reference
from sim_hw.plant import Plant
from sim_hw.settings import PlantConfig


def test_inversion_and_minimum_norm():
    robot = Robot(RobotParams(f_c=0.01))
    rng = np.random.default_rng(0)
    for _ in range(30):
        x = np.r_[rng.uniform(-0.1, 0.1, 2), rng.uniform(-0.3, 0.3, 2)]
        p_d, v_d, a_d = rng.uniform(-0.1, 0.1, 2), rng.normal(size=2), rng.normal(size=2)
        u = computed_torque(robot, x, p_d, v_d, a_d, 400.0, 40.0)
        a_cmd = a_d + 40.0 * (v_d - x[2:]) + 400.0 * (p_d - x[:2])
        # the model reproduces the commanded acceleration exactly
        assert np.allclose(robot.dynamics(x, u)[2:], a_cmd, rtol=1e-12, atol=1e-12)
        # G^T u = F (reference path) and no internal preload: u is orthogonal to null(G^T)
        G = robot.drive_jacobian(x[:2])
        D = robot.coriolis(x[:2], x[2:]) + robot.friction_matrix(x[:2], x[2:])
        F = robot.mass_matrix(x[:2]) @ a_cmd + D @ x[2:]
        assert np.allclose(G.T @ u, F, rtol=1e-12, atol=1e-14)
        assert np.abs(scipy.linalg.null_space(G.T).T @ u).max() < 1e-13 * np.abs(u).max()


def _cfg(Ts, **extra):
    return config.load(None, [f"loop.period={Ts}"] + [f"{k}={v}" for k, v in extra.items()])


def simulate_computed_torque(cfg, *, feedback="true", kp=400.0, kd=40.0):
    """The spec §4 set-up, independent of the loop runner: the undisturbed plant under computed
    torque with the true state (or the encoders), the reference sampled at t_k = k Ts.
    Returns the max tracking error (m) and the peak torque (N m)."""
    robot, ref, Ts = Robot(cfg.robot), Reference(cfg.trajectory), cfg.loop.period
    plant = Plant(robot, cfg.plant, Ts)
    plant.reset(ref.p0)
    ctl = ComputedTorqueController(robot, ref, Ts, kp, kd)
    ctl.reset(plant.encoder_angles(), 0.0)
    err, peak = 0.0, 0.0
    for k in range(int(round(ref.t_end / Ts))):
        p_d, v_d, a_d = ref.sample(k * Ts)
        if feedback == "true":
            u = computed_torque(robot, plant.state, p_d, v_d, a_d, kp, kd)
            saturate(u, ctl.u_max)
        else:
            u = ctl.update(k, SimpleNamespace(angle=plant.encoder_angles(), velocity=plant.drive_velocities()), None)
        err = max(err, float(np.linalg.norm(plant.state[:2] - p_d)))
        plant.step(u)
        peak = max(peak, float(np.abs(plant.applied_torque).max()))
    return {"err_max": err, "u_peak": peak}


@pytest.mark.parametrize("kind,err_max,u_peak", [("sine_s", 8.5e-6, 0.053), ("arcs_s", 2.1e-5, 0.102)])
def test_tracking_of_the_s_matches_spec(kind, err_max, u_peak):
    r10 = simulate_computed_torque(_cfg(0.01, **{"trajectory.kind": kind}))
    assert r10["err_max"] == pytest.approx(err_max, rel=0.05)        # spec §4 (Ts = 10 ms, true state; 2 digits)
    assert r10["u_peak"] == pytest.approx(u_peak, rel=0.05)
    if kind == "arcs_s":
        return
    r2 = simulate_computed_torque(_cfg(0.002))
    assert r2["err_max"] < r10["err_max"] / 3                        # the ZOH error shrinks with Ts
    assert r2["u_peak"] == pytest.approx(r10["u_peak"], rel=0.02)
    # encoder feedback without noise takes the same path to the same result
    enc = simulate_computed_torque(_cfg(0.002), feedback="encoders")
    assert enc["err_max"] == pytest.approx(r2["err_max"], rel=1e-8)   # FK / LS velocity exact without noise


def test_controller_update_equals_function_and_fills_the_record():
    robot, ref, Ts = Robot(), Reference(), 0.002
    plant = Plant(robot, PlantConfig(), Ts)
    plant.reset(ref.p0)
    ctl = ComputedTorqueController(robot, ref, Ts, 400.0, 40.0)
    ctl.reset(plant.encoder_angles(), 0.0)
    rec = np.zeros(1, dtype=CYCLE_DTYPE)[0]
    for k in range(1000):
        fb = SimpleNamespace(angle=plant.encoder_angles(), velocity=plant.drive_velocities())
        u = ctl.update(k, fb, rec).copy()
        expect = computed_torque(robot, plant.state, *ref.sample(k * Ts), 400.0, 40.0)
        assert np.allclose(u, expect, rtol=1e-9, atol=1e-12)
        plant.step(u)
    assert np.allclose(rec["y"], robot.fk(fb.angle)) and np.array_equal(rec["u"], u)
    assert np.array_equal(rec["r"], ref.sample(999 * Ts)[0]) and not rec["u_a"].any()


def test_controller_limits_torque():
    robot, ref = Robot(RobotParams(u_max=0.01)), Reference()
    ctl = ComputedTorqueController(robot, ref, 0.002)
    theta = robot.ik(ref.p0 + 0.01)                          # 1 cm off: a large correction
    ctl.reset(theta, 0.0)
    u = ctl.update(0, SimpleNamespace(angle=theta, velocity=np.zeros(4)), None)
    assert np.abs(u).max() == pytest.approx(0.01)


def test_simulate_command_runs_the_configured_controller_through_the_loop(capsys):
    code = cli.main(["simulate", "--duration", "0.5", "--set", "trajectory.kind=arcs_s",
                     "--set", "controller.kind=computed_torque"])
    out = capsys.readouterr().out
    assert code == 0
    assert "computed_torque" in out and "arcs_s" in out and "250 cycles" in out and "x real time" in out
    # the printed table is run_controller's metrics of the TRUE error p - r (same run: deterministic)
    cfg = config.load(None, ["trajectory.kind=arcs_s", "controller.kind=computed_torque"])
    ref = run_controller(cfg, duration=0.5)
    rows = {line.split()[0]: [float(v) for v in line.split()[1:]] for line in out.splitlines()
            if line.split()[:1] and line.split()[0] in PHASES}
    assert list(rows) == ["all", "before"]        # the increase window (4, 5) s lies beyond 0.5 s
    for phase, values in rows.items():
        assert values == [float(f"{ref.metrics[f'{name}_{phase}']:.5g}") for name, _, _ in METRICS]
    # and it is not the measured y - r, which the 0.2 mm encoder noise dominates
    measured = tracking_metrics(ref.records, cfg.loop.period, None)
    assert ref.metrics["e_rms_x_all"] < 0.5 * measured["e_rms_x_all"]
