"""The cheaper per-cycle paths of the offline simulation (issue 12, item 4) against the code they
replaced or an independent route: the plant's windowed encoder noise and disturbance samples
(:meth:`sim_hw.plant.Plant._next_window`), :meth:`DisturbanceGenerator.samples`,
:meth:`Reference.sample_floats`, the computed-torque law and its record views, and the drive set's
clipping in :meth:`drivers.base.DriveSet.write`. Bitwise where the arithmetic is unchanged."""
from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from rtctrl import assembly, config
from rtctrl.control.computed_torque import ComputedTorqueController, computed_torque
from rtctrl.errors import DriveError
from rtctrl.model import Robot
from rtctrl.model.disturbance import _BLOCK, DisturbanceGenerator
from rtctrl.model.trajectory import Reference
from rtctrl.record import CYCLE_DTYPE
from sim_hw.plant import _WINDOW


def _disturbance_cfg(**changes):
    d = config.default().disturbance
    return dataclasses.replace(d, **changes)


@pytest.mark.parametrize("changes", [{}, {"model": "white"}, {"alpha_a": (0.9, 0.3)}, {"enabled": False}])
def test_samples_are_the_single_samples_bitwise(changes):
    """samples(k0, n) over ranges inside one block, across block boundaries and in the gain window
    equals sample(k) row by row (the same products), and all(n) is unchanged."""
    cfg = _disturbance_cfg(**changes)
    one, many = DisturbanceGenerator(cfg, 0.002), DisturbanceGenerator(cfg, 0.002)
    want = np.array([one.sample(k) for k in range(2 * _BLOCK + 100)])
    got = np.concatenate([many.samples(0, 10), many.samples(10, _BLOCK - 5), many.samples(_BLOCK + 5, _BLOCK + 95)])
    assert got.tolist() == want.tolist()
    assert DisturbanceGenerator(cfg, 0.002).all(len(want)).tolist() == want.tolist()
    if cfg.enabled:                      # non-zero, and the gain window inside the range: a real comparison
        assert np.abs(want).min(axis=1).max() > 0 and cfg.window_end / 0.002 < len(want)


def test_plant_sensors_and_force_equal_the_per_step_draws_bitwise():
    """Over more than two windows of steps, with encoder noise, quantisation and the disturbance:
    the encoder angles are the old per-step formula (IK + G sigma_y w_y(k) + a fresh N(0, s^2) draw
    of 4 per step from the seed, quantised), and the external force M(p) sigma_a w_a(k), with w(k)
    from an independent generator of the same seed; a reset restarts both streams."""
    cfg = config.load(None, ["plant.encoder_noise=1e-4", "plant.encoder_counts=131072"])
    plant = assembly.build_plant(cfg)
    s, q = cfg.plant.encoder_noise, 2.0 * np.pi / cfg.plant.encoder_counts
    d = cfg.disturbance
    rng_u = np.random.default_rng(3)
    for run in range(2):
        plant.reset(Reference(cfg.trajectory).p0)
        rng = np.random.default_rng(plant.seed)
        w_gen = DisturbanceGenerator(d, plant.Ts, plant.disturbance.seed)
        for k in range(2 * _WINDOW + 50 if run == 0 else 30):
            p = plant.state[:2]
            w = w_gen.sample(k)
            theta = plant.true.ik(p) + plant.true.drive_jacobian(p) @ (d.sigma_y * w[2:4])
            theta += s * rng.standard_normal(4)
            want = np.rint(theta / q) * q
            assert plant.encoder_angles().tolist() == want.tolist(), (run, k)
            rates = plant.true.drive_jacobian(p) @ plant.state[2:]           # the product numpy's @ makes
            assert plant.drive_velocities().tolist() == rates.tolist() and (k == 0 or np.abs(rates).max() > 0), (run, k)
            mxx, mxy, myy = plant.true.terms(*plant.state.tolist())[:3]
            ax, ay = d.sigma_a * float(w[0]), d.sigma_a * float(w[1])
            assert plant.external_force() == (mxx * ax + mxy * ay, mxy * ax + myy * ay)
            plant.step(rng_u.uniform(-0.05, 0.05, 4))


def test_sample_floats_is_sample_and_the_vectorised_path():
    for kind in ("sine_s", "arcs_s"):
        ref = Reference(dataclasses.replace(config.default().trajectory, kind=kind, center=(0.003, -0.002)))
        t = np.linspace(-0.5, ref.t_end + 0.5, 1001)
        rows = np.array([ref.sample_floats(ti) for ti in t])
        assert all(isinstance(v, float) for v in rows[0].tolist())
        assert rows.tolist() == [np.concatenate(ref.sample(ti)).tolist() for ti in t]
        np.testing.assert_allclose(rows[:, :2], ref.positions(t), rtol=0, atol=1e-15)


def test_computed_torque_is_the_minimum_norm_inverse_of_the_reference_model():
    """u solves G^T u = F = M a_cmd + (C + G^T B_f G) v with the numpy reference path's M, C, B_f,
    G, and lies in range(G) (minimum norm: no internal preload)."""
    robot = Robot(dataclasses.replace(config.default().robot, f_c=0.02))
    rng = np.random.default_rng(11)
    for _ in range(50):
        x = np.r_[rng.uniform(-0.05, 0.05, 2), rng.uniform(-0.3, 0.3, 2)]
        p_d, v_d, a_d = rng.uniform(-0.05, 0.05, 2), rng.uniform(-0.3, 0.3, 2), rng.uniform(-2, 2, 2)
        u = computed_torque(robot, x, p_d, v_d, a_d, 400.0, 40.0)
        p, v = x[:2], x[2:]
        a_cmd = a_d + 40.0 * (v_d - v) + 400.0 * (p_d - p)
        F = robot.mass_matrix(p) @ a_cmd + (robot.coriolis(p, v) + robot.friction_matrix(p, v)) @ v
        G = robot.drive_jacobian(p)
        np.testing.assert_allclose(G.T @ u, F, rtol=1e-11, atol=1e-13)
        lam = np.linalg.lstsq(G, u, rcond=None)[0]
        np.testing.assert_allclose(G @ lam, u, rtol=1e-11, atol=1e-14)


def test_controller_record_views_follow_a_new_record():
    """The record's field views are re-made for another record: a reused record and fresh ones
    get the same fields, and each the cycle's values (u, the estimate, the reference)."""
    cfg = config.load(None, ["controller.kind=computed_torque"])
    parts = assembly.Assembly(cfg)
    plant = parts.plant()
    ctl = parts.controller()
    assert isinstance(ctl, ComputedTorqueController)
    ctl.reset(plant.encoder_angles(), 0.0)
    reused = np.zeros(1, CYCLE_DTYPE)
    fresh = np.zeros(40, CYCLE_DTYPE)
    for k in range(40):
        fb = SimpleNamespace(angle=plant.encoder_angles(), velocity=plant.drive_velocities())
        rec = reused[0] if k % 3 else fresh[k]          # alternate records: the views must follow
        for name in ("u", "u_r", "u_a", "xhat", "y", "r", "sqrt_j", "solver_status"):
            rec[name] = 7                                # stale values the cycle must overwrite
        u = ctl.update(k, fb, rec).copy()
        for name, want in (("u", u), ("u_r", u), ("xhat", ctl._x), ("y", ctl._x[:2]),
                           ("r", np.asarray(parts.reference.sample(k * parts.period)[0]))):
            assert rec[name].tolist() == np.asarray(want).tolist(), (k, name)
        assert not rec["u_a"].any() and rec["sqrt_j"] == 0.0 and rec["solver_status"] == 0
        if k % 3 == 0:
            assert fresh[k]["u"].tolist() == u.tolist()
        plant.step(u)


def test_write_clips_as_np_clip_and_refuses_nan():
    cfg = dataclasses.replace(config.default(), disturbance=dataclasses.replace(config.default().disturbance,
                                                                                 enabled=False))
    cfg = dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant, torque_limit=100.0))  # the plant clips nothing
    drives = assembly.open_drives(cfg)
    drives.configure()
    drives.activate()
    lim = drives.torque_limit
    assert drives.plant.u_limit > 10 * lim
    rng = np.random.default_rng(2)
    cases = [np.array([np.inf, -np.inf, -0.0, 0.0]), np.array([lim, -lim, 2 * lim, -2 * lim])]
    cases += [rng.uniform(-0.02, 0.02, 4) * 10.0 ** rng.integers(0, 3) for _ in range(20)]
    for u in cases:
        drives.write(u)
        got = drives.plant.applied_torque       # the plant's limit is far above: the drive set's clip alone
        want = np.clip(u, -lim, lim)
        assert got.tolist() == want.tolist() and np.signbit(got).tolist() == np.signbit(want).tolist()
        drives.write(np.zeros(4))
    k = drives.plant.k
    with pytest.raises(DriveError, match="non-finite torque"):
        drives.write([0.0, 0.0, np.nan, 1.0])
    assert drives.plant.k == k
    drives.shutdown()



def test_write_refuses_a_wrong_count_and_holds_nothing_after_a_nan():
    """A command of another shape is refused by name (the clip must not broadcast a scalar to every
    drive); after a refused NaN command the held command (what a skipped period applies) is zero,
    not the refused one nor the one before."""
    cfg = dataclasses.replace(config.default(), disturbance=dataclasses.replace(config.default().disturbance,
                                                                                 enabled=False))
    drives = assembly.open_drives(cfg)
    drives.configure()
    drives.activate()
    for wrong in (np.zeros(3), np.zeros((4, 1)), np.float64(0.1)):
        with pytest.raises(DriveError, match=r"needs 4 torques in one dimension, got shape"):
            drives.write(wrong)
    drives.write(np.full(4, 0.1))
    with pytest.raises(DriveError, match="non-finite torque"):
        drives.write(np.array([0.2, np.nan, 0.2, 0.2]))
    drives.elapse(1)
    assert drives.plant.applied_torque.tolist() == [0.0] * 4
    drives.shutdown()


def test_saturate_kernel_is_saturate_bitwise():
    """The compiled cycle's limit, interpreted and compiled, scales as saturate does, including where a
    NaN stands first or later and for infinite entries."""
    from rtctrl.control.torque_limits import saturate, saturate_kernel
    from rtctrl.jit import compiled

    kernel = compiled(saturate_kernel, np.zeros(4), 1.0)

    rng = np.random.default_rng(5)
    cases = [rng.uniform(-3, 3, 4) for _ in range(200)] + [np.array([0.5, -0.5, 0.2, 0.0]), np.zeros(4)]
    for pos in range(4):
        u = rng.uniform(-3, 3, 4)
        u[pos] = np.nan
        cases.append(u)
    cases += [np.array([np.inf, 0.5, -0.2, 0.0]), np.array([0.1, -np.inf, 0.2, 0.3])]
    for u in cases:
        a, b, c = u.copy(), u.copy(), u.copy()
        with np.errstate(invalid="ignore"):              # an infinite peak: s = 0, and inf * 0 is NaN
            saturate(a, 1.0)
            saturate_kernel(b, 1.0)
        kernel(c, 1.0)
        assert np.array_equal(a, b, equal_nan=True) and np.array_equal(a, c, equal_nan=True), u


def _ct_closed_loop(cfg, ctl, steps):
    """Records of ``steps`` cycles of ``ctl`` on the disturbed, noisy plant (angles and rates read)."""
    from drivers.base import Feedback
    from rtctrl.model.disturbance import DisturbanceGenerator
    from rtctrl.record import new_records
    from sim_hw.plant import Plant

    Ts = cfg.loop.period
    plant = Plant(ctl.robot, cfg.plant, Ts, DisturbanceGenerator(cfg.disturbance, Ts, 3), 3)
    plant.reset(ctl.reference.p0)
    fb = Feedback(4)
    plant.encoder_angles_into(fb.angle)
    ctl.reset(fb.angle, 0.0)
    recs = new_records(steps)
    for k in range(steps):
        plant.encoder_angles_into(fb.angle)
        plant.drive_velocities_into(fb.velocity)
        plant.step(ctl.update(k, fb, recs[k]))
    return recs, plant.state


def test_the_compiled_computed_torque_cycle_gives_the_pieces_floats_bitwise():
    """ct_cycle calls the pieces' kernels in their order: a closed-loop run of the disturbed S with encoder
    noise and u_max 0.03 N m (so the limit scales some cycles) gives bitwise the records and the final
    state of the same controller with the compiled cycle switched off (the pieces only)."""
    cfg = config.load(None, ["controller.kind=computed_torque", "robot.u_max=0.03", "plant.encoder_noise=1e-5"])
    fused, pieces = assembly.build_controller(cfg), assembly.build_controller(cfg)
    assert fused._cycle is not None
    pieces._cycle = None
    (a, xa), (b, xb) = _ct_closed_loop(cfg, fused, 1500), _ct_closed_loop(cfg, pieces, 1500)
    limited = np.abs(a["u"]).max(axis=1) >= 0.03 * (1 - 1e-12)
    assert 0 < limited.sum() < len(a)                 # the limit acted in some cycles, not all: a real comparison
    for name in ("y", "xhat", "r", "u_r", "u_a", "u", "solver_status", "sqrt_j"):
        assert a[name].tobytes() == b[name].tobytes(), name          # bytes: -0.0 and NaN told apart
    assert xa.tobytes() == xb.tobytes()


def test_the_compiled_computed_torque_cycle_raises_the_detailed_error_of_a_singular_pose():
    """Elbows on one line (all four at (+-a, 0)): the compiled cycle stops and the pieces raise FK's error."""
    from drivers.base import Feedback
    from rtctrl.errors import SingularPoseError

    cfg = config.load(None, ["controller.kind=computed_torque"])
    ctl = assembly.build_controller(cfg)
    assert ctl._cycle is not None
    ctl.reset(ctl.robot.ik(ctl.reference.p0), 0.0)
    legs = ctl.robot.kernel_arrays()[0]
    fb = Feedback(4)
    fb.angle[:] = np.where(legs[:, 1] > 0, -np.pi / 2, np.pi / 2)    # B_i = A_i + l1 e(theta_i) on the x axis
    u = ctl._u.copy()
    with pytest.raises(SingularPoseError, match="elbows on one line"):
        ctl.update(0, fb, None)
    assert ctl._u.tolist() == u.tolist()


def test_an_offline_run_leaves_the_garbage_collector_alone():
    """loop.gc (here disable: collect, freeze, disable) is a daemon measure: an offline run keeps the
    automatic collection on and freezes nothing (the daemon's side: tests/test_loop_runner.py)."""
    import gc

    cfg = config.load(None, ["controller.kind=computed_torque", "loop.gc=disable"])
    ctl = assembly.build_controller(cfg)
    update, seen = ctl.update, []

    def observed(k, fb, rec):
        seen.append((gc.isenabled(), gc.get_freeze_count()))
        return update(k, fb, rec)

    ctl.update = observed
    assert gc.isenabled()
    frozen = gc.get_freeze_count()
    assembly.simulate(cfg, ctl, duration=0.1)
    assert len(seen) >= 50 and set(seen) == {(True, frozen)}


def test_the_offline_statistics_accounted_at_once_are_the_records_statistics():
    """On the simulated clock the loop accounts all noted cycles at each flush (no deadline to keep):
    its statistics are those of its records (the same summary, exact percentiles included). An
    invariance check (the accounting does not depend on the chunks: tests/test_loop_stats.py);
    what it guards is that no noted cycle is lost or counted twice at the larger flushes."""
    from rtctrl.loop.stats import deadline_stats

    cfg = config.load(None, ["controller.kind=computed_torque"])
    res = assembly.simulate(cfg, duration=1.5)
    assert res.cycles == len(res.records) == 750              # several flushes (from 256 noted cycles)
    assert res.stats == deadline_stats(res.records, bin_width=cfg.loop.hist_bin, hist_max=cfg.loop.hist_max)
