"""Laws about the reference's nominal trajectory (issue 14 item 3): the standalone H_a output
feedback, the preview reference law and the modified MPC with either as its u_Ha.

Gains come from the real SDP designs (rtctrl.aniso.robot_design) of the default config: the
output-feedback controller exists only there.
"""
from __future__ import annotations

import dataclasses
import functools
import tempfile

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from control_fixtures import config, make, simulate
from drivers.base import Feedback
from rtctrl.aniso.norms import aniso_norm, h2_norm
from rtctrl.aniso.synthesis import output_feedback_closed_loop
from rtctrl.assembly import design_needs, load_design
from rtctrl.control.controllers import C_POS
from rtctrl.control.factory import gains_from_design
from rtctrl.control.ha_laws import NominalTrajectory
from rtctrl.control.mpc import SOLVERS, MpcProblem
from rtctrl.control.output_feedback_laws import (HaOutputFeedbackController, HorizonLaw,
                                                 MpcNominalLawController, PreviewReferenceController)
from rtctrl.model import Robot
from rtctrl.model.trajectory import Reference
from rtctrl.record import SolverStatus, new_records

STEPS = 1250          # 2.5 s: rest, the start of the motion, the S in full swing


@functools.lru_cache(maxsize=1)
def design():
    """(cfg, designs) with the ha reference law and output feedback, solved once per process
    into a fresh cache; the burst window off (gain 1) so the disturbance is stationary white."""
    cfg = config()
    cfg = dataclasses.replace(cfg, design=dataclasses.replace(
        cfg.design, cache_dir=tempfile.mkdtemp(prefix="rtctrl-of-design-")),
        disturbance=dataclasses.replace(cfg.disturbance, gain=1.0))
    return cfg, load_design(cfg, needed={("ha", "reference"), ("ha", "output_feedback")})


def setup(**controller):
    cfg, dz = design()
    cfg = dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, **controller))
    return cfg, dz, gains_from_design(cfg.controller, dz)


def rms_error(recs, xs) -> float:
    return float(np.sqrt(np.mean(np.sum((xs[:, :2] - recs["r"]) ** 2, axis=1))))


# ------------------------------------------------------------------ the nominal trajectory
def test_nominal_trajectory_is_the_reference_and_a_model_trajectory():
    cfg = config()
    robot, ref, Ts = Robot(cfg.robot), Reference(cfg.trajectory), cfg.loop.period
    nom = NominalTrajectory(robot, ref, Ts)
    n = int(round(ref.t_end / Ts))
    nom.tabulate(n)
    k = np.arange(n + 1)
    np.testing.assert_allclose(nom.X[:, :2], ref.positions(k * Ts), atol=1e-15)
    # velocity rows reproduced exactly by the ZOH model, position rows to O(Ts^3): d_k is tiny
    # against the motion per step (the largest step of r is ~0.1 mm)
    A, B = np.zeros((4, 4)), np.zeros((4, 4))
    for j in (0, 600, 1700, 2900):
        robot.sdc_discrete_into(nom.X[j], Ts, A, B)
        nxt = A @ nom.X[j] + B @ nom.U[j]
        np.testing.assert_allclose(nxt[2:], nom.X[j + 1, 2:], rtol=0, atol=1e-15)
    assert nom.defect() < 1e-8
    assert np.abs(np.diff(nom.X[:, :2], axis=0)).max() > 5e-5
    # at rest (before and after the motion) x* is an equilibrium of the model, so u* = 0 there
    for j in (0, 400, n - 1):
        robot.sdc_discrete_into(nom.X[j], Ts, A, B)
        np.testing.assert_allclose(A @ nom.X[j], nom.X[j], rtol=0, atol=1e-15)
    assert not nom.U[:int(0.9 / Ts)].any() and not nom.U[-10:].any()
    assert np.abs(nom.U).max() > 1e-2
    assert nom.index(-3) == 0 and nom.index(10 ** 9) == n - 1


# ------------------------------------------------------------------ standalone H_a output feedback
def test_design_needs_of_the_new_laws():
    assert ("ha", "output_feedback") in design_needs(config(kind="ha_output_feedback").controller)
    assert ("hinf", "output_feedback") in design_needs(
        config(kind="ha_output_feedback", ha_design="hinf").controller)
    assert ("ha", "output_feedback") in design_needs(config(ha_law="output_feedback").controller)
    assert design_needs(config().controller) == {("ha", "reference")}
    assert design_needs(config(kind="ha", reference_feedforward="preview").controller) == {("ha", "reference")}


def test_output_feedback_closed_loop_is_stable_and_meets_its_certificate():
    cfg, dz = design()
    of = dz.output_feedback["ha"]
    gp = dz.plant
    A, B, C, Dyw = gp.A, gp.B_u, gp.C_y, gp.D_yw
    # the closed loop (9) assembled here entry by entry (spec §6.1), against the toolbox's
    Axx, Axi = A + B @ of.D_c @ C, B @ of.C_c
    Acl = np.block([[Axx, Axi], [of.B_c @ C, of.A_c]])
    Bcl = np.vstack([gp.B_w + B @ of.D_c @ Dyw, of.B_c @ Dyw])
    Ccl = np.hstack([gp.C_z + gp.D_zu @ of.D_c @ C, gp.D_zu @ of.C_c])
    Dcl = gp.D_zw + gp.D_zu @ of.D_c @ Dyw
    cl = output_feedback_closed_loop(gp, of.A_c, of.B_c, of.C_c, of.D_c)
    for mine, theirs in zip((Acl, Bcl, Ccl, Dcl), cl.arrays()):
        np.testing.assert_allclose(mine, theirs, rtol=0, atol=1e-14 * max(1.0, np.abs(theirs).max()))
    assert np.abs(np.linalg.eigvals(Acl)).max() < 1.0
    # achieved a-norm (Riccati route) = the design's record, below the certified gamma
    achieved, _ = aniso_norm(Acl, Bcl, Ccl, Dcl, a=dz.a)
    assert achieved == pytest.approx(of.record.achieved, rel=1e-9)
    assert achieved <= of.record.gamma * (1 + cfg.design.rtol)
    # the design point is the centre; the controller also stabilises the model along the S
    robot, ref = Robot(cfg.robot), Reference(cfg.trajectory)
    nom = NominalTrajectory(robot, ref, cfg.loop.period)
    nom.tabulate(int(round(ref.t_end / cfg.loop.period)))
    Ak, Bk = np.zeros((4, 4)), np.zeros((4, 4))
    for k in range(0, nom.U.shape[0], 250):
        robot.sdc_discrete_into(nom.X[k], cfg.loop.period, Ak, Bk)
        Ak_cl = np.block([[Ak + Bk @ of.D_c @ C, Bk @ of.C_c], [of.B_c @ C, of.A_c]])
        assert np.abs(np.linalg.eigvals(Ak_cl)).max() < 1.0


def test_ha_output_feedback_tracks_the_s_without_lag():
    cfg, dz, g = setup(kind="ha_output_feedback")
    recs, xs, ctl = simulate(cfg, g, STEPS, disturbance=False)
    assert isinstance(ctl, HaOutputFeedbackController)
    assert rms_error(recs, xs) < 1e-6                         # the nominal is exact up to O(Ts^3)
    # u = u* (recorded as u_r) + the output feedback on δy (u_a); unsaturated here
    np.testing.assert_allclose(recs["u"], recs["u_r"] + recs["u_a"], atol=1e-15)
    np.testing.assert_allclose(recs["u_r"], ctl.nominal.U[:STEPS], atol=0)
    # the static reference law of the same design lags by millimetres on the same run
    cfg_s, _, g_s = setup(kind="ha")
    recs_s, xs_s, _ = simulate(cfg_s, g_s, STEPS, disturbance=False)
    assert rms_error(recs_s, xs_s) > 1e-3


def _paired_run(cfg, g, steps, gen):
    """(δp (steps, 2), δu (steps, 4)): the nonlinear closed loop with the generator ``gen`` minus
    its undisturbed twin."""
    from sim_hw.plant import Plant

    out = []
    for dist in (gen, None):
        robot, ref = Robot(cfg.robot), Reference(cfg.trajectory)
        plant = Plant(robot, cfg.plant, cfg.loop.period, dist, 3)
        plant.reset(ref.p0)
        ctl = make(cfg, g, robot=robot, reference=ref)
        fb = Feedback(4)
        fb.angle[:] = plant.encoder_angles()
        ctl.reset(fb.angle, 0.0)
        xs, us = np.zeros((steps, 4)), np.zeros((steps, 4))
        with threadpool_limits(1):
            for k in range(steps):
                fb.angle[:] = plant.encoder_angles()
                us[k] = ctl.update(k, fb, None)
                xs[k] = plant.state
                plant.step(us[k])
        out.append((xs, us))
    (x1, u1), (x0, u0) = out
    return x1[:, :2] - x0[:, :2], u1 - u0


@pytest.mark.parametrize("model", ["white", "worst_case"])
def test_disturbance_induced_criterion_against_the_linear_loop_and_the_certificate(model):
    """RMS of z = [W_e δp; W_u δu] per unit RMS of w on the nonlinear plant (paired with its
    undisturbed twin) against the linearised closed loop (9) driven by the same samples, and
    against the design's certificate: white w gives ||T||_2/sqrt(m_w) = |||T|||_0 <= gamma; the
    worst-case shaping filter at level a of this very loop gives exactly |||T|||_a (= gamma)."""
    from rtctrl.assembly import disturbance_filter
    from rtctrl.model.disturbance import DisturbanceGenerator

    cfg, dz, g = setup(kind="ha_output_feedback")
    cfg = dataclasses.replace(cfg, disturbance=dataclasses.replace(cfg.disturbance, model=model))
    shaping = disturbance_filter(cfg, dz) if model == "worst_case" else None
    steps, Ts = 3500, cfg.loop.period
    gen = DisturbanceGenerator(cfg.disturbance, Ts, 3, shaping=shaping)
    dp, du = _paired_run(cfg, g, steps, gen)
    we, wu = cfg.design.w_e, cfg.design.w_u
    w = DisturbanceGenerator(cfg.disturbance, Ts, 3, shaping=shaping).all(steps)
    w_rms = float(np.sqrt(np.mean(np.sum(w ** 2, 1))))
    ratio = float(np.sqrt(np.mean(we ** 2 * np.sum(dp ** 2, 1) + wu ** 2 * np.sum(du ** 2, 1)))) / w_rms
    of = dz.output_feedback["ha"]
    A, B, C, D = output_feedback_closed_loop(dz.plant, of.A_c, of.B_c, of.C_c, of.D_c).arrays()
    x, z2 = np.zeros(A.shape[0]), 0.0
    for k in range(steps):                                    # the linear loop, same samples
        z = C @ x + D @ w[k]
        z2 += float(z @ z)
        x = A @ x + B @ w[k]
    linear = np.sqrt(z2 / steps) / w_rms
    assert ratio == pytest.approx(linear, rel=0.05)           # measured: 1-2 % apart
    if model == "white":
        assert linear == pytest.approx(h2_norm(A, B, C, D) / 2, rel=0.1)
        assert ratio <= of.record.gamma                        # measured 1.01e-4 vs 2.61e-4
    else:
        # exactly (stationary, infinite horizon): ||T G||_2 / ||G||_2 = |||T|||_a = the design's
        Ag, Bg, Cg, Dg = shaping.arrays()
        n, ng = A.shape[0], Ag.shape[0]
        cascade = h2_norm(np.block([[A, B @ Cg], [np.zeros((ng, n)), Ag]]), np.vstack([B @ Dg, Bg]),
                          np.hstack([C, D @ Cg]), D @ Dg) / h2_norm(Ag, Bg, Cg, Dg)
        assert cascade == pytest.approx(of.record.achieved, rel=1e-8)
        assert ratio == pytest.approx(of.record.gamma, rel=0.15)   # 3500 samples: +-7 % (measured 2.39e-4)


# ------------------------------------------------------------------ preview reference law
def test_preview_reduces_to_the_static_steady_state_on_a_constant_reference():
    cfg, dz, g = setup(kind="ha", reference_feedforward="preview")
    A, B = dz.plant.A, dz.plant.B_u                           # the centre at rest
    robot, Ts = Robot(cfg.robot), cfg.loop.period
    r = np.array([0.0, 0.0])
    ref = Reference(dataclasses.replace(cfg.trajectory, t_start=100.0, center=(0.0, -cfg.trajectory.amp_y)))
    np.testing.assert_allclose(ref.p0, r, atol=1e-15)          # held at the centre for the whole run
    nom = NominalTrajectory(robot, ref, Ts)
    nom.tabulate(10)
    x_s, u_s = nom.X[5], nom.U[5]
    assert not u_s.any()
    M = np.eye(4) - A - B @ g.K_x
    x_static = np.linalg.solve(M, B @ g.K_r @ r)
    x_preview = np.linalg.solve(M, B @ (u_s - g.K_x @ x_s))
    np.testing.assert_allclose(x_preview, x_static, atol=1e-14)
    # an off-centre hold: both steady states are [r; 0]
    r2 = np.array([0.03, -0.02])
    x2 = np.concatenate([r2, [0.0, 0.0]])
    np.testing.assert_allclose(np.linalg.solve(M, B @ g.K_r @ r2), x2, atol=1e-12)
    np.testing.assert_allclose(np.linalg.solve(M, B @ (-g.K_x @ x2)), x2, atol=1e-12)


def test_preview_removes_the_reference_lag_on_the_s():
    cfg_s, _, g = setup(kind="ha")
    cfg_p, _, _ = setup(kind="ha", reference_feedforward="preview")
    recs_s, xs_s, _ = simulate(cfg_s, g, STEPS, disturbance=False)
    recs_p, xs_p, ctl = simulate(cfg_p, g, STEPS, disturbance=False)
    assert isinstance(ctl, PreviewReferenceController)
    static, preview = rms_error(recs_s, xs_s), rms_error(recs_p, xs_p)
    assert static > 1e-3                                      # millimetres of lag
    assert preview < 0.01 * static
    # disturbed: the preview law's error is the disturbance's, not the lag
    recs_d, xs_d, _ = simulate(cfg_p, g, STEPS, disturbance=True)
    assert rms_error(recs_d, xs_d) < 0.5e-3


# ------------------------------------------------------------------ MPC with u_Ha = output feedback / preview
def _replay(ctl, recs_angles, steps):
    fb = Feedback(4)
    fb.angle[:] = recs_angles[0]
    ctl.reset(fb.angle, 0.0)
    out = np.zeros((steps, 4))
    recs = new_records(steps)
    for k in range(steps):
        fb.angle[:] = recs_angles[k]
        out[k] = ctl.update(k, fb, recs[k])
    return out, recs


def _angles(cfg, g, steps):
    """Drive angles of a disturbed closed-loop run (any law) to replay into two controllers."""
    from sim_hw.plant import Plant
    from rtctrl.model.disturbance import DisturbanceGenerator

    robot, ref = Robot(cfg.robot), Reference(cfg.trajectory)
    plant = Plant(robot, cfg.plant, cfg.loop.period, DisturbanceGenerator(cfg.disturbance, cfg.loop.period, 5), 5)
    plant.reset(ref.p0)
    ctl = make(cfg, g, robot=robot, reference=ref)
    fb = Feedback(4)
    fb.angle[:] = plant.encoder_angles()
    ctl.reset(fb.angle, 0.0)
    th = np.zeros((steps, 4))
    for k in range(steps):
        th[k] = fb.angle[:] = plant.encoder_angles()
        plant.step(ctl.update(k, fb, None))
    return th


@pytest.mark.parametrize("law", ["output_feedback", "preview"])
def test_mpc_with_a_dominant_correction_term_applies_u_ha(law):
    """Q_ΔU >> Q_YR, Q_U: the modified MPC's move is the standalone law's (limit case), the error
    shrinking with the weight ratio squared."""
    opts = dict(ha_law="output_feedback") if law == "output_feedback" else dict(reference_feedforward="preview")
    kind = "ha_output_feedback" if law == "output_feedback" else "ha"
    cfg_l, _, g = setup(kind=kind, **({} if law == "output_feedback" else opts))
    steps = 600                                               # rest, then the S starting
    th = _angles(cfg_l, g, steps)
    u_law, _ = _replay(make(cfg_l, g), th, steps)
    errs = []
    for q in (1.0, 10.0):
        cfg_m, _, g_m = setup(q_du=(q,) * 4, **opts)
        ctl = make(cfg_m, g_m)
        assert isinstance(ctl, MpcNominalLawController)
        u_mpc, recs = _replay(ctl, th, steps)
        assert (recs["solver_status"] == SolverStatus.OPTIMAL).all()
        errs.append(np.abs(u_mpc - u_law).max())
    scale = np.abs(u_law).max()
    assert scale > 1e-3
    assert errs[1] < 1e-6 * scale                             # measured 4e-8 (OF), 2e-8 (preview)
    assert errs[1] < 0.02 * errs[0]                           # measured (1/10)^2 = 0.0100


def test_mpc_output_feedback_plan_is_the_predicted_output_feedback_loop():
    """Large Q_ΔU: the whole plan U equals u_Ha simulated along the prediction step by step (the
    loop here, independent of the stacked matrices), and Q_ΔU = 0 gives conventional MPC."""
    cfg, dz, g = setup(ha_law="output_feedback")
    A_c, B_c, C_c, D_c = g.attenuation
    rng = np.random.default_rng(4)
    A, B = np.zeros((4, 4)), np.zeros((4, 4))
    Robot(cfg.robot).sdc_discrete_into(np.array([0.01, -0.02, 0.1, 0.05]), cfg.loop.period, A, B)
    N = cfg.controller.horizon
    hl = HorizonLaw(C_POS, 4, 4, N, output_feedback=g.attenuation)
    x = np.array([0.01, -0.02, 0.1, 0.05])
    xi = 1e-3 * rng.standard_normal(4)
    y = x[:2] + 2e-4 * rng.standard_normal(2)
    X = np.zeros((N, 4))
    X[:, :2] = x[:2] + 1e-3 * np.arange(N)[:, None] * np.array([1.0, -0.5])
    X[:, 2:] = [0.5, -0.25]
    Ustar = 0.01 * rng.standard_normal((N, 4))
    R = np.vstack([X[:, :2], X[-1:, :2] + [1e-3, -5e-4]])
    c = np.zeros((N, 4))
    hl.offsets_into(X, Ustar, y, x, c)
    hl.model_into(A, B)
    Rz = np.hstack([R, np.vstack([c, np.zeros((1, 4))])])
    z = np.concatenate([x, xi])
    # the loop: u_j = u*_j + C_c ξ_j + D_c δy_j, δy_0 measured, δy_j = C x_j − r_j after
    U_loop = np.zeros((N, 4))
    xj, xij = x.copy(), xi.copy()
    for j in range(N):
        dy = (y if j == 0 else xj[:2]) - X[j, :2]
        U_loop[j] = Ustar[j] + C_c @ xij + D_c @ dy
        xij = A_c @ xij + B_c @ dy
        xj = A @ xj + B @ U_loop[j]
    for solver in SOLVERS:                                    # reduced runs as cholesky here
        pb = hl.problem(cfg.controller.q_yr, cfg.controller.q_u, (1e4,) * 4, solver, keep_hessian=False)
        pb.build(hl.A_z, hl.B_z)
        U, _ = pb.solve(z, Rz)
        np.testing.assert_allclose(U.reshape(N, 4), U_loop, rtol=0, atol=1e-6 * np.abs(U_loop).max())
    # Q_ΔU = 0: the augmented problem is conventional MPC on x (the extra rows weigh nothing)
    pb0 = hl.problem(cfg.controller.q_yr, cfg.controller.q_u, (0.0,) * 4, "cholesky", keep_hessian=False)
    pb0.build(hl.A_z, hl.B_z)
    U0, sj0 = pb0.solve(z, Rz)
    conv = MpcProblem(C_POS, 4, N, cfg.controller.q_yr, cfg.controller.q_u, solver="qr")
    conv.build(A, B)
    Uc, sjc = conv.solve(x, R)
    np.testing.assert_allclose(U0, Uc, rtol=0, atol=1e-9 * np.abs(Uc).max())
    assert sj0 == pytest.approx(sjc, rel=1e-9)


def test_mpc_output_feedback_tracks_the_s_and_falls_back_to_u_ha_when_late():
    cfg, dz, g = setup(ha_law="output_feedback")
    recs, xs, ctl = simulate(cfg, g, STEPS, disturbance=True)
    assert (recs["solver_status"] == SolverStatus.OPTIMAL).all()
    assert rms_error(recs, xs) < 0.5e-3
    # a deadline already past: the cycle applies the certified output-feedback law itself
    cfg_l, _, g_l = setup(kind="ha_output_feedback")
    th = _angles(cfg_l, g_l, 300)
    u_law, _ = _replay(make(cfg_l, g_l), th, 300)
    late = make(cfg, g)
    late.deadline = -np.inf
    u_late, recs_late = _replay(late, th, 300)
    assert (recs_late["solver_status"] == SolverStatus.FALLBACK).all()
    np.testing.assert_allclose(u_late, u_law, rtol=0, atol=1e-15)
