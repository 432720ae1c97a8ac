"""The fast offline simulation path against the paths it replaced (issue 12, item 4).

:class:`sim_hw.plant.Plant` integrates each period with one compiled call
(:func:`rtctrl.model.dynamics.rk4_zoh`: fused model stages) and evaluates the sensor geometry
once per step; :class:`plant_reference.ReferencePlant` (tests/plant_reference.py) is the
previous implementation (``terms`` + ``acceleration`` per RK4 stage in Python, IK and drive
Jacobian per sensor read), kept as the reference. The closed-loop runs through the daemon's
loop (:func:`rtctrl.assembly.simulate`) on both must give the same trajectories to 1e-12 (they
are bitwise equal by construction: same operations in the same order). The whole run (loop,
statistics, drives, plant) is also compared with the revision before the issue-12 simulation
work (:data:`BASELINE`, its tree exported with ``git archive`` and run in a fresh interpreter), and
the default controller's with the revision before its per-cycle pieces were compiled
(:data:`BASELINE_CYCLE`).
No timing is asserted here (benchmarks/bench_model.py).
"""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from rtctrl import assembly, config
from rtctrl.compare.runner import with_mismatch
from rtctrl.errors import ModelError
from rtctrl.model import Robot
from rtctrl.model.dynamics import rk4_zoh, terms_kernel
from plant_reference import ReferencePlant, python_terms
from sim_hw.plant import Plant

REPO = Path(__file__).resolve().parents[1]
#: the revision before issue 12's simulation work (loop statistics, supervisor, sinks, compiled plant)
BASELINE = "7ee36cb"
#: the revision before the per-cycle pieces were compiled (FK, ZOH, estimator, plan keeping, plant noise)
BASELINE_CYCLE = "fc90e2c"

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


def test_integrator_is_the_python_rk4_of_terms_and_acceleration_bitwise():
    """The compiled period (and the same function interpreted) against the reference plant's RK4
    of ``terms`` + ``acceleration`` in Python, on random states, torques and disturbance
    accelerations, with and without Coulomb friction, 1-3 substeps, near zero joint rates (the
    Coulomb series branch) too: the same floats."""
    rng = np.random.default_rng(7)
    for f_c in (0.0, 0.02):
        cfg = config.load(None, [f"robot.f_c={f_c}", "plant.coulomb_friction=0.0"])
        robot = Robot(cfg.robot)
        for substeps in (1, 2, 3):
            plant_cfg = dataclasses.replace(cfg.plant, substeps=substeps)
            fast = Plant(robot, plant_cfg, 0.002)
            # with a disturbance: the reference plant then forms f_ext = M(p) (sx, sy) (set per trial)
            ref = ReferencePlant(robot, plant_cfg, 0.002, assembly.disturbance_generator(cfg, 0.002))
            step = fast.true.integrator()
            legs, c = fast.true._kernel_legs, fast.true._kernel_c
            for trial in range(100):
                p = rng.uniform(-0.06, 0.06, 2)
                v = rng.uniform(-0.5, 0.5, 2) if trial % 10 else np.array([1e-9, -1e-9])
                u = rng.uniform(-1.0, 1.0, 4)
                sx, sy = rng.normal(0.0, 0.1, 2) if trial % 3 else (0.0, 0.0)
                ref.reset(p, v)
                ref._w_a = (float(sx), float(sy))          # the period's sigma_a w_a
                ref.step(u)
                x = np.r_[p, v]
                theta, G = np.empty(4), np.empty((4, 2))
                assert step(x, np.clip(u, -fast.u_limit, fast.u_limit), float(sx), float(sy), substeps,
                            0.002 / substeps, theta, G)
                assert x.tolist() == ref.state.tolist(), (f_c, substeps, trial)
                theta_ref, G_ref = np.empty(4), np.empty((4, 2))   # the sensors at the new state
                fast.true.sensors_into(float(x[0]), float(x[1]), theta_ref, G_ref)
                assert theta.tolist() == theta_ref.tolist() and G.tolist() == G_ref.tolist()
                xi, theta_i, G_i = np.r_[p, v], np.empty(4), np.empty((4, 2))   # the kernel's source as Python
                assert rk4_zoh(xi, np.clip(u, -fast.u_limit, fast.u_limit), float(sx), float(sy), substeps,
                               0.002 / substeps, legs, c, np.zeros(2), theta_i, G_i) == 0
                assert xi.tolist() == x.tolist() and theta_i.tolist() == theta.tolist() and G_i.tolist() == G.tolist()


def test_terms_are_the_python_terms_bitwise():
    """The compiled model terms (and the kernel interpreted) against the Python code they replaced,
    on random states, with and without Coulomb friction, near zero joint rates too; the same error
    for an unreachable pose."""
    rng = np.random.default_rng(5)
    for f_c in (0.0, 0.02):
        robot = Robot(dataclasses.replace(config.default().robot, f_c=f_c))
        for trial in range(300):
            px, py = rng.uniform(-0.06, 0.06, 2)
            vx, vy = rng.uniform(-0.5, 0.5, 2) if trial % 10 else (1e-9, -1e-9)
            want = python_terms(robot, px, py, vx, vy)
            assert robot.terms(px, py, vx, vy) == want
            raw = terms_kernel(float(px), float(py), float(vx), float(vy), robot._kernel_legs, robot._kernel_c)
            assert raw[0] == 0.0 and raw[1:8] == want[:7] and raw[8:] == want[7]
        with pytest.raises(ModelError):
            robot.terms(1.0, 0.0, 0.0, 0.0)


def test_integrator_raises_where_a_stage_leaves_the_workspace():
    """A period whose stages leave the reachable workspace raises the model's error and leaves
    the state as it was."""
    plant = assembly.build_plant(_cfg())
    x = np.array([0.0, 0.0, 1000.0, 0.0])          # 2 m in one 2 ms period: far out of reach
    before = x.copy()
    with pytest.raises(ModelError):
        plant.true.integrator()(x, np.zeros(4), 0.0, 0.0, 1, 0.002, np.empty(4), np.empty((4, 2)))
    np.testing.assert_array_equal(x, before)


#: the baseline's run, in a fresh interpreter on its tree: records, true positions, summary
_BASELINE_RUN = """
import json, sys
import numpy as np
sys.meta_path[:] = [f for f in sys.meta_path if not str(getattr(f, "__module__", "")).startswith("__editable__")]
from rtctrl import assembly, config
from rtctrl.compare.runner import with_mismatch
overrides, out = json.loads(sys.argv[1]), sys.argv[2]
cfg = with_mismatch(config.load(None, overrides))
truth = []
def hook(plant):
    step = plant.step
    def observed(u):
        step(u)
        truth.append(plant.state)
    plant.step = observed
    return plant
res = assembly.simulate(cfg, plant_hook=hook)
s = res.summary()
np.savez(out, records=res.records, truth=np.array(truth), summary=json.dumps(
    {k: s[k] for k in ("reason", "cycles", "last_cycle", "stats", "tracking_rms", "tracking_max", "stalls")}))
"""


@pytest.mark.parametrize("baseline, extra", [
    (BASELINE, ["controller.kind=computed_torque",
                "disturbance.alpha_a=[]"]),                    # the baseline's default disturbance (white)
    (BASELINE_CYCLE, ["loop.duration=1.2"]),                   # the default controller, past 2 noise windows
], ids=["computed_torque", "default"])
def test_whole_run_equals_the_baseline_revision(baseline, extra):
    """The whole offline run, with Coulomb friction, mass mismatch, the disturbance and encoder noise:
    every record field (loop timing on the simulated clock included), the true trajectory and the
    run's statistics equal those of the baseline's tree to 1e-12. Computed torque against
    :data:`BASELINE` (in fact bitwise); the default controller against :data:`BASELINE_CYCLE` (its
    estimator's sums are not BLAS's: 1e-13)."""
    try:
        commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--verify", f"{baseline}^{{commit}}"],
                                check=True, capture_output=True, text=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        pytest.skip(f"revision {baseline} not in this checkout (a shallow clone)")
    overrides = ["trajectory.t_start=0.1", "trajectory.duration=1.0", "trajectory.t_end=1.3", "loop.duration=0.8",
                 "plant.encoder_noise=1e-5", "plant.substeps=2", *extra]
    with tempfile.TemporaryDirectory(prefix="rtctrl-baseline-") as tmp:
        tree = Path(tmp) / "tree"
        tree.mkdir()
        archive = subprocess.run(["git", "-C", str(REPO), "archive", "--format=tar", commit], check=True,
                                 capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
        env.update(PYTHONPATH=str(tree), PYTHONDONTWRITEBYTECODE="1")
        out = Path(tmp) / "baseline.npz"
        subprocess.run([sys.executable, "-c", _BASELINE_RUN, json.dumps(overrides), str(out)], env=env, cwd=tmp,
                       check=True, timeout=600)
        with np.load(out) as d:
            old, old_truth, old_summary = d["records"], d["truth"], json.loads(str(d["summary"]))
    cfg = with_mismatch(config.load(None, overrides))
    new, new_truth = _run(cfg, reference=False)
    res = assembly.simulate(cfg)
    assert len(new) == len(old) == assembly.run_cycles(cfg) and new_truth.shape == old_truth.shape
    assert np.abs(new_truth[:, :2] - new_truth[0, :2]).max() > 1e-3          # the robot moved
    np.testing.assert_allclose(new_truth, old_truth, rtol=0, atol=1e-12)
    for name in old.dtype.names:
        np.testing.assert_allclose(new[name].astype(float), old[name].astype(float), rtol=0, atol=1e-12,
                                   err_msg=name)
    summary = res.summary()
    for key, value in old_summary.items():              # tracking figures from the records: 1e-12 too
        assert summary[key] == (pytest.approx(value, rel=0, abs=1e-12) if isinstance(value, float) else value), key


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
        theta, G = plant._geometry()                 # the integrator's (after a step) as the model's
        np.testing.assert_array_equal(theta, robot.ik(p))
        np.testing.assert_array_equal(G, robot.drive_jacobian(p))
        noise = a - robot.ik(p) - robot.drive_jacobian(p) @ (plant.disturbance.cfg.sigma_y * w[2:4])
        assert 0 < np.abs(noise).max() < 1e-3                     # only the encoder noise is left
        np.testing.assert_array_equal(plant.drive_velocities(), robot.drive_jacobian(p) @ v)
        plant.step(np.full(4, 0.2))
