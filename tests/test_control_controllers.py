"""Controllers by kind: the cycle's record, the kinds' laws, the factory and the config section."""
from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

import rtctrl.config
from control_fixtures import centre_plant, classical_gains, config, real_design, simulate
from rtctrl.aniso.classical import kalman
from rtctrl.control.computed_torque import ComputedTorqueController
from rtctrl.control.controllers import C_POS
from rtctrl.assembly import build_controller
from rtctrl.control.factory import gains_from_design
from rtctrl.control.mpc import MpcProblem
from rtctrl.control.settings import KINDS
from rtctrl.errors import ConfigError, ControlError
from rtctrl.record import SolverStatus
from rtctrl.model import Robot
from rtctrl.model.trajectory import Reference

STEPS = 1250          # 2.5 s: rest, start of the motion, the S in full swing


@pytest.fixture(scope="module")
def runs():
    out = {}
    for kind in ("mpc_ha_reference", "mpc_ha_attenuation", "mpc", "mpc_tuned", "ha", "h2", "hinf"):
        cfg = config(kind=kind)
        out[kind] = simulate(cfg, classical_gains(cfg, with_attenuation=True), STEPS)
    return out


def test_default_kind_is_the_papers_proposed_controller():
    assert rtctrl.config.default().controller.kind == "mpc_ha_reference"
    assert set(KINDS) == {"mpc_ha_reference", "mpc_ha_attenuation", "mpc", "mpc_tuned", "ha", "h2",
                          "hinf", "ha_output_feedback", "computed_torque"}


@pytest.mark.parametrize("kind", ["mpc_ha_reference", "mpc_ha_attenuation", "mpc", "mpc_tuned"])
def test_mpc_kinds_track_the_s_and_record_their_internals(runs, kind):
    recs, xs, ctl = runs[kind]
    err = np.linalg.norm(xs[:, :2] - recs["r"], axis=1)
    assert np.sqrt(np.mean(err ** 2)) < 1e-3                 # sub-millimetre on the disturbed S
    assert (recs["solver_status"] == SolverStatus.OPTIMAL).all()
    assert (recs["sqrt_j"] > 0).all()
    # r is the reference at the cycle's own time, y the FK of the angles, xhat close to the truth
    cfg = config()
    ref = Reference(cfg.trajectory)
    for k in (0, 400, STEPS - 1):
        np.testing.assert_allclose(recs["r"][k], ref.sample(k * cfg.loop.period)[0], atol=1e-15)
    assert np.abs(recs["y"] - xs[:, :2]).max() < 2e-3        # measurement = truth + noise
    assert np.sqrt(np.mean((recs["xhat"][:, :2] - xs[:, :2]) ** 2)) < 2e-4
    np.testing.assert_allclose(recs["u"], recs["u_r"] + recs["u_a"], atol=1e-15)
    if kind == "mpc_ha_attenuation":
        assert np.abs(recs["u_a"]).max() > 1e-4              # the attenuation acts
    else:
        assert not recs["u_a"].any()


@pytest.mark.parametrize("kind", ["ha", "h2", "hinf"])
def test_reference_laws_apply_u_equals_kx_xhat_plus_kr_r(runs, kind):
    recs, _, ctl = runs[kind]
    g = classical_gains(config(kind=kind))
    expect = recs["xhat"] @ g.K_x.T + recs["r"] @ g.K_r.T
    np.testing.assert_allclose(recs["u"], expect, rtol=1e-12, atol=1e-13)   # K_x x̂ ≈ −K_r r: cancellation
    assert (recs["solver_status"] == SolverStatus.NONE).all()
    assert not recs["sqrt_j"].any()


def test_mpc_tuned_uses_the_tuned_weights():
    cfg = config(kind="mpc_tuned")
    tuned = dataclasses.replace(cfg.controller.tuned, q_yr=(2.0, 0.5), q_u=(1e-2, 2e-3, 1e-2, 2e-3))
    cfg = dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, tuned=tuned))
    recs, _, ctl = simulate(cfg, classical_gains(cfg), 700, disturbance=False)   # moving from 1 s
    pb = ctl.problem
    ref_pb = MpcProblem(C_POS, 4, cfg.controller.horizon, tuned.q_yr, tuned.q_u)
    ref_pb.build(ctl.A, ctl.B)                                # A, B of the last cycle
    x = recs["xhat"][-1]
    R = np.zeros((cfg.controller.horizon + 1, 2))
    Reference(cfg.trajectory).window_into(698, R.shape[0], cfg.loop.period, R)
    np.testing.assert_allclose(pb.solve(x, R)[0], ref_pb.solve(x, R)[0], rtol=1e-12, atol=1e-15)
    conv = simulate(config(kind="mpc"), classical_gains(cfg), 700, disturbance=False)[0]
    assert np.abs(conv["u"] - recs["u"]).max() > 1e-4         # different weights, different torques


def test_qr_riccati_cholesky_and_reduced_controllers_give_the_same_closed_loop():
    out = {}
    for solver in ("qr", "riccati", "cholesky", "reduced"):
        cfg = config(kind="mpc_ha_reference", solver=solver)
        out[solver] = simulate(cfg, classical_gains(cfg), 700)[0]
    for solver in ("riccati", "cholesky", "reduced"):
        np.testing.assert_allclose(out[solver]["u"], out["qr"]["u"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(out[solver]["sqrt_j"], out["qr"]["sqrt_j"], rtol=1e-7)


def test_reset_restarts_from_scratch():
    """The same controller, reset after a run, repeats it exactly (estimator, nominal x*, ξ of (8) cleared)."""
    cfg = config(kind="mpc_ha_attenuation")
    g = classical_gains(cfg, with_attenuation=True)
    a, _, ctl = simulate(cfg, g, 200)
    assert np.abs(ctl.att.xi).max() > 0                  # the run left state behind
    b = simulate(cfg, g, 200, controller=ctl)[0]
    np.testing.assert_array_equal(a["u"], b["u"])
    np.testing.assert_array_equal(a["xhat"], b["xhat"])


def test_attenuation_forms_agree():
    """The nominal x* is shared with the deviation estimator or propagated by the law itself."""
    rms = []
    for form in ("absolute", "deviation"):
        cfg = config(kind="mpc_ha_attenuation", estimator_form=form)
        recs, xs, _ = simulate(cfg, classical_gains(cfg, with_attenuation=True), 800)
        rms.append(np.sqrt(np.mean((xs[:, :2] - recs["r"]) ** 2)))
    assert rms[0] == pytest.approx(rms[1], rel=0.03)


def _design(cfg, missing=()):
    """A design shaped like rtctrl.aniso.robot_design's result, from the classical gains."""
    g = classical_gains(cfg, with_attenuation=True)
    gp = centre_plant(cfg)
    law = SimpleNamespace(K_x=g.K_x, K_r=g.K_r)
    flt = SimpleNamespace(H=g.H, G=g.G[:2])                 # position-only G (C_e = C)
    of = SimpleNamespace(A_c=g.attenuation[0], B_c=g.attenuation[1], C_c=g.attenuation[2],
                         D_c=g.attenuation[3])
    kinds = [k for k in ("ha", "h2", "hinf") if k not in missing]
    return SimpleNamespace(reference={k: law for k in kinds}, filters={k: flt for k in kinds},
                           output_feedback={k: of for k in kinds},
                           kalman=kalman(gp), plant=SimpleNamespace(A=gp.A))


def test_gains_from_design_picks_the_configured_entries():
    cfg = config(kind="mpc_ha_attenuation")
    d = _design(cfg)
    g = gains_from_design(cfg.controller, d)
    ref = classical_gains(cfg)
    np.testing.assert_allclose(g.G, ref.G, rtol=1e-9, atol=1e-12)   # completed from H
    np.testing.assert_array_equal(g.K_x, ref.K_x)
    assert g.attenuation is not None
    ctl = build_controller(cfg, d)
    assert ctl.kind == "mpc_ha_attenuation"
    with pytest.raises(ControlError, match="hinf"):
        gains_from_design(config(kind="hinf").controller, _design(cfg, missing=("hinf",)))


def test_build_controller_for_every_kind():
    for kind in KINDS:
        cfg = config(kind=kind)
        ctl = build_controller(cfg, _design(cfg) if kind != "computed_torque" else None)
        assert ctl.kind == kind
        if kind == "computed_torque":
            assert isinstance(ctl, ComputedTorqueController)
        robot = Robot(cfg.robot)
        theta = robot.ik(np.array([0.0, 0.08]))
        ctl.reset(theta, 0.0)
        fb = SimpleNamespace(angle=theta, velocity=np.zeros(4))
        u = ctl.update(0, fb, None)
        assert u.shape == (4,) and np.isfinite(u).all()


def test_config_section_rejects_bad_values():
    with pytest.raises(ConfigError, match="controller.kind"):
        rtctrl.config.load(None, ["controller.kind=pid"])
    with pytest.raises(ConfigError, match="controller.q_yr"):
        rtctrl.config.load(None, ["controller.q_yr=[1.0, 2.0, 3.0]"])
    with pytest.raises(ConfigError, match="controller.tuned.q_u"):
        rtctrl.config.load(None, ["controller.tuned.q_u=[1.0]"])
    with pytest.raises(ConfigError, match="controller.horizon"):
        rtctrl.config.load(None, ["controller.horizon=0"])
    cfg = rtctrl.config.load(None, ["controller.solver=qr", "controller.q_du=[0, 0, 0, 0]"])
    assert cfg.controller.solver == "qr" and cfg.controller.q_du == (0.0,) * 4


def test_default_controller_from_the_real_design_tracks_and_its_filters_stay_stable():
    cfg, design = real_design()
    ctl = build_controller(cfg, design)
    assert ctl.kind == "mpc_ha_reference"
    recs, xs, _ = simulate(cfg, gains_from_design(cfg.controller, design), 1250)
    assert np.sqrt(np.mean(np.sum((xs[:, :2] - recs["r"]) ** 2, axis=1))) < 5e-4
    # every designed estimator keeps ρ(A(x) − H C) < 1 along the whole S
    robot, ref = Robot(cfg.robot), Reference(cfg.trajectory)
    gains = [design.kalman.H] + [design.filters[k].H for k in ("h2", "hinf", "ha")]
    worst = 0.0
    for t in np.linspace(0.0, ref.t_end, 120):
        p, v, _ = ref.sample(t)
        A, _ = robot.sdc_discrete(np.concatenate([p, v]), cfg.loop.period)
        worst = max(worst, *(max(abs(np.linalg.eigvals(A - H @ C_POS))) for H in gains))
    assert worst < 1.0


@pytest.mark.parametrize("t_end", [None, 3.0])
def test_reference_window_from_the_table_and_past_it_are_the_same(t_end):
    """Bitwise the reference's own window (evaluated at each sample), in the table and past it, where the
    cycle repeats the table's last rows; also with t_end (3 s) before the motion's end (6 s)."""
    cfg = config(kind="mpc")
    if t_end is not None:
        cfg = dataclasses.replace(cfg, trajectory=dataclasses.replace(cfg.trajectory, t_end=t_end))
    robot, ref = Robot(cfg.robot), Reference(cfg.trajectory)
    ctl = build_controller(cfg, _design(cfg))
    Ts = cfg.loop.period
    ctl.reset(robot.ik(ref.p0), 0.0)
    n_table = int(np.ceil(ref.t_end / Ts))
    n_rest = int(np.ceil((ref.t0 + ref.T) / Ts))
    for k in (0, 1, 1700, n_table - 3, n_table + 30, n_rest - 3, n_rest + 30, 2 * n_table, 2 * n_rest):
        p = ref.sample(k * Ts)[0]
        fb = SimpleNamespace(angle=robot.ik(p))
        ctl.estimator.reset(np.concatenate([p, np.zeros(2)]))
        ctl.update(k, fb, None)
        expect = np.zeros((cfg.controller.horizon + 1, 2))
        ref.window_into(k - 1, expect.shape[0], Ts, expect)
        np.testing.assert_array_equal(ctl.R, expect)
        np.testing.assert_allclose(ctl.R[0], p, atol=1e-15)


def test_anytime_fallback_follows_the_last_plan_with_state_feedback():
    """u_k = U_j + K_x (x̂_k − x̂_{k0+j|k0}) for j = k − k0 < N, the predicted state from the
    closed form A^j x0 + Σ_{i<j} A^{j−1−i} B u_i of the plan as applied (its first move the
    limited one, the later ones clipped to the box); the follower steps the recursion lazily,
    also across skipped periods; before any plan and past the horizon the static law runs."""
    from rtctrl.control.controllers import AnytimeSolve
    from rtctrl.control.ha_laws import ReferenceLaw

    rng = np.random.default_rng(7)
    n, m, N = 4, 4, 6
    A = 0.9 * np.eye(n) + 0.05 * rng.standard_normal((n, n))
    B = rng.standard_normal((n, m))
    U = rng.standard_normal(N * m)
    u_max = 1.5
    first = np.clip(U[:m], -0.2, 0.2)                          # the limiter's first move
    applied = np.clip(U, -u_max, u_max)
    applied[:m] = first
    x0, r = rng.standard_normal(n), rng.standard_normal(2)
    law = ReferenceLaw(rng.standard_normal((m, n)), rng.standard_normal((m, 2)))
    anytime = AnytimeSolve(law, n, m, N)
    out = np.empty(m)

    def static(x):
        return law.K_x @ x + law.K_r @ r

    def predicted(j):
        mp = np.linalg.matrix_power
        return mp(A, j) @ x0 + sum((mp(A, j - 1 - i) @ B @ applied[i * m:(i + 1) * m] for i in range(j)),
                                   np.zeros(n))

    x = rng.standard_normal(n)
    anytime.follow(3, x, r, out)                               # no plan yet
    np.testing.assert_allclose(out, static(x), rtol=1e-13)
    anytime.remember(10, x0, A, B, U, first, u_max)
    assert (np.abs(U) > u_max).any() and (np.abs(U[:m]) > 0.2).any()    # both limits act
    for j in (0, 1, 4, 5):                                     # 2, 3 skipped
        e = 1e-2 * rng.standard_normal(n)
        anytime.follow(10 + j, predicted(j) + e, r, out)
        np.testing.assert_allclose(out, applied[j * m:(j + 1) * m] + law.K_x @ e, rtol=1e-11, atol=1e-13)
    anytime.follow(10 + N, x, r, out)                          # past the plan's horizon
    np.testing.assert_allclose(out, static(x), rtol=1e-13)
    anytime.remember(20, x0, A, B, U, first, u_max)            # a new plan restarts the prediction
    anytime.follow(22, predicted(2), r, out)
    np.testing.assert_allclose(out, applied[2 * m:3 * m], rtol=1e-11, atol=1e-13)
    anytime.reset()
    anytime.follow(21, x, r, out)
    np.testing.assert_allclose(out, static(x), rtol=1e-13)
