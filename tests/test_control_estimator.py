"""Estimator (eq. 13): error statistics vs the design's prediction, forms, stability, divergence."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import solve_discrete_lyapunov

from control_fixtures import centre_plant, classical_gains, config, real_design, simulate
from rtctrl.aniso.classical import kalman
from rtctrl.control.controllers import C_POS
from rtctrl.control.estimator import Estimator
from rtctrl.control.factory import filtered_state_gain
from rtctrl.errors import ControlError
from rtctrl.model import Robot
from rtctrl.model.trajectory import Reference


def stationary_errors(gp, H, G, steps, seed, form="absolute"):
    """Run the estimator on the frozen LTI model with white w; returns (pred. errors, filt. errors)."""
    rng = np.random.default_rng(seed)
    A, Bw, C, Dy = gp.A, gp.B_w, gp.C_y, gp.D_yw
    est = Estimator(H, G, C, form=form)
    x = np.zeros(4)
    est.reset(x)
    u = np.zeros(4)
    e_pred = np.empty((steps, 4))
    e_filt = np.empty((steps, 4))
    W = rng.standard_normal((steps, 4))
    for k in range(steps):
        w = W[k]
        y = C @ x + Dy @ w
        e_pred[k] = x - est.x_pred
        xf = est.correct(y)
        e_filt[k] = x - xf
        est.predict(A, gp.B_u, u, u)
        x = A @ x + Bw @ w
    return e_pred, e_filt


def batch_cov(e, batches=50):
    """Mean of e eᵀ and its standard error from batch means (the errors are correlated in time)."""
    n = e.shape[0] // batches
    covs = np.array([b.T @ b / n for b in e[:n * batches].reshape(batches, n, -1)])
    return covs.mean(axis=0), covs.std(axis=0, ddof=1) / np.sqrt(batches)


@pytest.fixture(scope="module")
def plant():
    return centre_plant(config())


@pytest.mark.parametrize("gain", ["kalman", "kalman/2", "ha", "hinf"])
def test_stationary_error_covariance_matches_design_prediction(plant, gain):
    """Empirical covariance of x − x̂ vs the Lyapunov prediction of the error system (14).

    kalman: the prediction is the design's own Σ (DARE); kalman/2: a suboptimal stable gain;
    ha / hinf: the anisotropic / H∞ filters of rtctrl.aniso.robot_design (a = design.a, ∞).
    """
    gp = plant
    kf = kalman(gp)
    if gain.startswith("kalman"):
        H = kf.H * (0.5 if gain == "kalman/2" else 1.0)
        G = filtered_state_gain(H, None, gp.A)
    else:
        cfg, design = real_design()
        np.testing.assert_allclose(design.plant.B_w, gp.B_w, rtol=1e-12, atol=0)
        np.testing.assert_allclose(design.plant.D_yw, gp.D_yw, rtol=1e-12, atol=0)
        flt = design.filters[gain]
        H, G = flt.H, filtered_state_gain(flt.H, flt.G, design.plant.A)
    Acl = gp.A - H @ gp.C_y
    Bcl = gp.B_w - H @ gp.D_yw
    assert max(abs(np.linalg.eigvals(Acl))) < 1
    S_pred = solve_discrete_lyapunov(Acl, Bcl @ Bcl.T)
    if gain == "kalman":
        np.testing.assert_allclose(S_pred, kf.Sigma, rtol=1e-8, atol=1e-12 * np.abs(kf.Sigma).max())
    else:
        assert np.trace(S_pred[:2, :2]) > np.trace(kf.Sigma[:2, :2])  # Kalman is the H2 optimum
    IGC = np.eye(4) - G @ gp.C_y
    S_filt = IGC @ S_pred @ IGC.T + G @ gp.D_yw @ gp.D_yw.T @ G.T
    e_pred, e_filt = stationary_errors(gp, H, G, 100_000, seed=4)
    for emp_e, pred in ((e_pred[1000:], S_pred), (e_filt[1000:], S_filt)):
        mean, se = batch_cov(emp_e)
        d = np.diag_indices(4)
        z = np.abs(mean[d] - pred[d]) / se[d]
        assert z.max() < 4.5, (mean[d], pred[d], se[d])
        assert np.abs(mean[d] / pred[d] - 1).max() < 0.15  # and the estimate is sharp enough to mean it
    # the filtered estimate is better than the prediction in position
    assert S_filt[0, 0] < S_pred[0, 0]


def test_kalman_filtered_gain_from_position_only_g_is_exact(plant):
    """G_x = A⁻¹H completion equals the C_e = I Kalman gain (uncorrelated noise)."""
    gp = plant
    kf_state = kalman(gp)
    kf_pos = kalman(gp.replace(C_e=gp.C_y, D_ew=np.zeros((2, 4)), D_eu=np.zeros((2, 4))))
    assert kf_pos.G.shape == (2, 2)
    Gx = filtered_state_gain(kf_pos.H, kf_pos.G, gp.A)
    np.testing.assert_allclose(Gx, kf_state.G, rtol=1e-9, atol=1e-12)


def test_deviation_and_absolute_forms_coincide_for_an_lti_model(plant):
    gp = plant
    kf = kalman(gp)
    rng = np.random.default_rng(1)
    a = Estimator(kf.H, kf.G, C_POS, form="absolute")
    d = Estimator(kf.H, kf.G, C_POS, form="deviation")
    x0 = np.array([0.01, -0.02, 0.0, 0.0])
    a.reset(x0)
    d.reset(x0)
    for _ in range(500):
        y = x0[:2] + 1e-3 * rng.standard_normal(2)
        u, u_r = 0.1 * rng.standard_normal(4), 0.1 * rng.standard_normal(4)
        np.testing.assert_allclose(a.correct(y), d.correct(y), rtol=0, atol=1e-13)
        a.predict(gp.A, gp.B_u, u, u_r)
        d.predict(gp.A, gp.B_u, u, u_r)
    np.testing.assert_allclose(a.x_pred, d.x_pred, rtol=0, atol=1e-13)
    assert np.abs(d.x_nom - d.x_pred).max() > 1e-3           # the split is non-trivial


def test_error_dynamics_stay_stable_along_the_trajectory():
    """ρ(A(x) − H C) < 1 at every state of the S reference (the model is state-dependent)."""
    cfg = config()
    robot, ref = Robot(cfg.robot), Reference(cfg.trajectory)
    g = classical_gains(cfg)
    radii = []
    for t in np.linspace(0.0, ref.t_end, 300):
        p, v, _ = ref.sample(t)
        A, _ = robot.sdc_discrete(np.concatenate([p, v]), cfg.loop.period)
        radii.append(max(abs(np.linalg.eigvals(A - g.H @ C_POS))))
    assert max(radii) < 0.99


def test_forms_measured_on_the_nonlinear_plant_agree():
    """Along the disturbed S (first 3 s) both forms give the same estimation error within 2 %."""
    rms = {}
    for form in ("absolute", "deviation"):
        cfg = config(kind="mpc", estimator_form=form)
        recs, xs, _ = simulate(cfg, classical_gains(cfg), 1500)
        rms[form] = np.sqrt(np.mean((xs[:, :2] - recs["xhat"][:, :2]) ** 2))
    assert rms["absolute"] == pytest.approx(rms["deviation"], rel=0.02)
    assert rms["absolute"] < 2e-4                             # better than the raw measurement noise


def test_an_unknown_form_is_refused(plant):
    kf = kalman(plant)
    with pytest.raises(ControlError, match="form"):
        Estimator(kf.H, kf.G, C_POS, form="relative")


@pytest.mark.parametrize("form", ["absolute", "deviation"])
def test_the_compiled_update_is_the_matrix_formula(form):
    """correct() and predict() (one compiled call each) against eq. (13) in numpy on random gains,
    models and inputs, and the kernels compiled against the same kernels interpreted (bitwise)."""
    from rtctrl.control.estimator import correct_kernel, predict_kernel

    rng = np.random.default_rng(11)
    n, p, m = 4, 2, 4
    for _ in range(50):
        H, G, C = rng.normal(size=(n, p)), rng.normal(size=(n, p)), rng.normal(size=(p, n))
        A, B = rng.normal(size=(n, n)), rng.normal(size=(n, m))
        x0, y, u, ur = rng.normal(size=n), rng.normal(size=p), rng.normal(size=m), rng.normal(size=m)
        est = Estimator(H, G, C, form=form)
        est.reset(x0)
        est.x_nom[:] = xn = rng.normal(size=n)               # a nominal apart from the estimate
        nu = y - C @ x0
        np.testing.assert_allclose(est.correct(y), x0 + G @ nu, rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(est.nu, nu, rtol=1e-14, atol=1e-14)
        est.predict(A, B, u, ur)
        if form == "absolute":
            want, want_nom = A @ x0 + B @ u + H @ nu, xn
        else:
            want_nom = A @ xn + B @ ur
            want = want_nom + A @ (x0 - xn) + B @ (u - ur) + H @ nu
        np.testing.assert_allclose(est.x_pred, want, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(est.x_nom, want_nom, rtol=1e-13, atol=1e-13)
        # the kernels' source, interpreted: the same floats
        nu_i, xf_i = np.empty(p), np.empty(n)
        correct_kernel(C, G, x0, y, nu_i, xf_i)
        assert nu_i.tolist() == est.nu.tolist() and xf_i.tolist() == est.x_filt.tolist()
        xp_i, xn_i = x0.copy(), xn.copy()
        predict_kernel(A, B, H, u, ur, nu_i, xp_i, xn_i, np.empty(n), np.empty(n), form == "deviation")
        assert xp_i.tolist() == est.x_pred.tolist() and xn_i.tolist() == est.x_nom.tolist()
