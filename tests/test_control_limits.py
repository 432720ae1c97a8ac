"""Torque limits: the box-constrained first move is the constrained optimum; the horizon-wide box
(DAQP) is the constrained optimum against Clarabel; saturation keeps the direction; commands
never exceed u_max, also in closed loop."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from control_fixtures import classical_gains, config, make, simulate
from mpc_dense import dense_problem
from rtctrl.control.controllers import C_POS
from rtctrl.control.mpc import MpcProblem, box_qp
from rtctrl.control.torque_limits import TorqueLimiter, saturate
from rtctrl.errors import ControlError
from rtctrl.record import SolverStatus
from rtctrl.model import Robot

N = 20
U_MAX = 0.05


@pytest.fixture(scope="module")
def far_case():
    """A state 2 cm off the reference: the unconstrained optimum violates a 0.05 N m box."""
    cfg = config()
    robot = Robot(cfg.robot)
    x = np.array([0.02, -0.01, 0.0, 0.0])
    A, B = robot.sdc_discrete(x, cfg.loop.period)
    R = np.zeros((N + 1, 2))
    return x, A, B, R, classical_gains(cfg)


def stacked(pb: MpcProblem, A, B, x, R):
    """The full least-squares matrix 𝒜 and b of ``pb`` (eq. 40), assembled independently."""
    return dense_problem(A, B, pb.C, pb.N, pb.q_yr, pb.q_u, x, R,
                         pb.q_du if pb.modified else None, pb.K_x, pb.K_r)


@pytest.mark.parametrize("modified", [False, True])
@pytest.mark.parametrize("solver", ["riccati", "cholesky", "qr", "reduced"])
def test_box_first_move_equals_bounded_least_squares(far_case, modified, solver):
    x, A, B, R, g = far_case
    pb = MpcProblem(C_POS, 4, N, (1.0, 1.0), (1e-3,) * 4, (1e-3,) * 4 if modified else None,
                    g.K_x, g.K_r, solver=solver)
    pb.build(A, B)
    U, sj = pb.solve(x, R)
    u = U[:4].copy()
    assert np.abs(u).max() > 2 * U_MAX                  # the unconstrained optimum violates
    lim = TorqueLimiter(U_MAX, "box", max_iter=8)
    status, sj_box = lim.limit_first_move(pb, u, None, sj)
    assert status == SolverStatus.OPTIMAL
    assert np.abs(u).max() <= U_MAX * (1 + 1e-12)
    # independent route: bounded-variable least squares on the whole horizon, box on u_k only
    Afull, bfull = stacked(pb, A, B, x, R)
    lb = np.full(pb.nu, -np.inf)
    ub = np.full(pb.nu, np.inf)
    lb[:4], ub[:4] = -U_MAX, U_MAX
    ref = lsq_linear(Afull, bfull, bounds=(lb, ub), method="bvls", tol=1e-14)
    np.testing.assert_allclose(u, ref.x[:4], atol=1e-9 * U_MAX)
    assert sj_box == pytest.approx(np.linalg.norm(Afull @ ref.x - bfull), rel=1e-7)


def test_box_qp_matches_bvls_on_random_problems():
    rng = np.random.default_rng(7)
    for _ in range(200):
        L = rng.standard_normal((4, 4)) + 2 * np.eye(4)
        S = L @ L.T
        u_star = 3 * rng.standard_normal(4)
        lb, ub = -np.ones(4), np.ones(4)
        u, ok = box_qp(S, u_star, lb, ub, max_iter=20)
        ref = lsq_linear(L.T, L.T @ u_star, bounds=(lb, ub), method="bvls", tol=1e-14)
        assert ok
        f = lambda v: (v - u_star) @ S @ (v - u_star)       # noqa: E731
        assert f(u) <= f(ref.x) * (1 + 1e-10) + 1e-12
        np.testing.assert_allclose(u, ref.x, atol=1e-8)


def test_saturate_keeps_direction_and_limit():
    u = np.array([0.3, -2.0, 0.5, 1.2])
    d = u / np.linalg.norm(u)
    s = saturate(u, 1.0)
    assert s == pytest.approx(0.5)
    assert np.abs(u).max() == pytest.approx(1.0)
    np.testing.assert_allclose(u / np.linalg.norm(u), d, rtol=1e-15)
    v = np.array([0.1, -0.2, 0.0, 0.3])
    assert saturate(v, 1.0) == 1.0 and v[3] == 0.3


def test_saturate_strategy_and_budget_overrun_fall_back_to_direction_preserving():
    """A strongly coupled random system (the robot's box QPs converge in one iteration)."""
    rng = np.random.default_rng(11)
    A = np.eye(4) + 0.3 * rng.standard_normal((4, 4))
    B = rng.standard_normal((4, 4))
    C = rng.standard_normal((2, 4))
    seen = {"saturate": 0, "box": 0}
    for _ in range(60):
        x = rng.standard_normal(4)
        R = rng.standard_normal((4, 2))
        for strategy, iters in (("saturate", 8), ("box", 1)):
            pb = MpcProblem(C, 4, 3, (1.0, 1.0), (1e-2,) * 4)
            pb.build(A, B)
            U, sj = pb.solve(x, R)
            u = U[:4].copy()
            u0 = u.copy()
            status, _ = TorqueLimiter(0.1, strategy, iters).limit_first_move(pb, u, None, sj)
            assert np.abs(u).max() <= 0.1 * (1 + 1e-12)
            if status == SolverStatus.SATURATED:
                seen[strategy] += 1
                assert np.abs(u).max() == pytest.approx(0.1)
                np.testing.assert_allclose(u / np.linalg.norm(u), u0 / np.linalg.norm(u0), rtol=1e-12)
    assert seen["saturate"] >= 50                       # (almost) every case violated the box
    assert seen["box"] > 0                              # one iteration is not always enough


def test_offset_box_keeps_the_total_within_limits(far_case):
    x, A, B, R, _ = far_case
    pb = MpcProblem(C_POS, 4, N, (1.0, 1.0), (1e-3,) * 4)
    pb.build(A, B)
    U, sj = pb.solve(x, R)
    u_r = U[:4].copy()
    u_a = np.array([0.04, -0.04, 0.0, 0.02])
    status, _ = TorqueLimiter(U_MAX, "box").limit_first_move(pb, u_r, u_a, sj)
    assert status == SolverStatus.OPTIMAL
    assert np.abs(u_r + u_a).max() <= U_MAX * (1 + 1e-12)
    assert np.abs(u_r + u_a).max() == pytest.approx(U_MAX)    # a bound is active


@pytest.mark.parametrize("kind", ["mpc_ha_reference", "mpc", "mpc_ha_attenuation", "ha"])
def test_closed_loop_torques_never_exceed_a_tight_limit(kind):
    cfg = config(kind=kind)
    cfg = dataclasses.replace(cfg, robot=dataclasses.replace(cfg.robot, u_max=0.06))
    recs, xs, _ = simulate(cfg, classical_gains(cfg, with_attenuation=True), 1500)
    u = recs["u"]
    assert np.abs(u).max() <= 0.06 * (1 + 1e-12)
    if kind != "ha":
        # the limit is active in the run (the unconstrained law wanted more)
        assert (np.abs(u).max(axis=1) >= 0.06 * (1 - 1e-9)).sum() > 10
    np.testing.assert_allclose(recs["u"], recs["u_r"] + recs["u_a"], atol=1e-15)


def assert_kkt(Afull, bfull, U, lb, ub):
    """KKT conditions of min ||𝒜U − b||² on the box at U, from the independent 𝒜, b."""
    grad = Afull.T @ (Afull @ U - bfull)
    tol = 1e-10 * np.abs(Afull.T @ bfull).max()
    at_ub, at_lb = U >= ub - 1e-12, U <= lb + 1e-12
    free = ~(at_ub | at_lb)
    assert np.all(U >= lb - 1e-15) and np.all(U <= ub + 1e-15)
    assert np.abs(grad[free]).max(initial=0.0) <= tol
    assert np.all(grad[at_ub] <= tol) and np.all(grad[at_lb] >= -tol)


def clarabel_box(Afull, bfull, lb, ub):
    """min ||𝒜U − b||² s.t. lb <= U <= ub by Clarabel (interior point, through cvxpy), tight."""
    import cvxpy as cp

    U = cp.Variable(Afull.shape[1])
    prob = cp.Problem(cp.Minimize(cp.sum_squares(Afull @ U - bfull)), [U >= lb, U <= ub])
    prob.solve(solver="CLARABEL", tol_gap_abs=1e-14, tol_gap_rel=1e-14, tol_feas=1e-14)
    assert prob.status == "optimal"
    return U.value


@pytest.mark.parametrize("modified", [False, True])
@pytest.mark.parametrize("solver", ["riccati", "cholesky", "qr", "reduced"])
def test_horizon_box_equals_clarabel(far_case, modified, solver):
    x, A, B, R, g = far_case
    pb = MpcProblem(C_POS, 4, N, (1.0, 1.0), (1e-3,) * 4, (1e-3,) * 4 if modified else None,
                    g.K_x, g.K_r, solver=solver, keep_hessian=True)
    pb.build(A, B)
    U, sj = pb.solve(x, R)
    assert (np.abs(U.reshape(N, 4)).max(axis=1) > U_MAX).sum() > N // 2    # most moves violate
    u = U[:4].copy()
    lim = TorqueLimiter(U_MAX, "box", 8, "horizon", N, 4)
    status, sj_box = lim.limit(pb, u, None, sj)
    assert status == SolverStatus.OPTIMAL
    assert np.abs(pb.U).max() <= U_MAX
    np.testing.assert_array_equal(u, pb.U[:4])
    Afull, bfull = stacked(pb, A, B, x, R)
    ref = clarabel_box(Afull, bfull, -U_MAX, U_MAX)
    assert np.abs(pb.U - ref).max() <= 1e-7                                  # N m
    assert_kkt(Afull, bfull, pb.U, np.full(pb.nu, -U_MAX), np.full(pb.nu, U_MAX))
    assert sj_box == pytest.approx(np.linalg.norm(Afull @ pb.U - bfull), rel=1e-7)
    assert sj_box >= np.linalg.norm(Afull @ ref - bfull) * (1 - 1e-9)       # nothing better is feasible


def test_horizon_box_with_offset_binds_the_total_first_move(far_case):
    """mpc_ha_attenuation: the first move's box is shifted by u_a, the later moves keep |u| <= u_max."""
    x, A, B, R, _ = far_case
    pb = MpcProblem(C_POS, 4, N, (1.0, 1.0), (1e-3,) * 4, keep_hessian=True)
    pb.build(A, B)
    U, sj = pb.solve(x, R)
    u = U[:4].copy()
    u_a = np.array([0.04, -0.04, 0.0, 0.02])
    status, _ = TorqueLimiter(U_MAX, "box", 8, "horizon", N, 4).limit(pb, u, u_a, sj)
    assert status == SolverStatus.OPTIMAL
    assert np.abs(u + u_a).max() <= U_MAX * (1 + 1e-12)
    assert np.abs(pb.U[4:]).max() <= U_MAX
    lb = np.full(pb.nu, -U_MAX)
    ub = np.full(pb.nu, U_MAX)
    lb[:4], ub[:4] = -U_MAX - u_a, U_MAX - u_a
    Afull, bfull = stacked(pb, A, B, x, R)
    np.testing.assert_allclose(pb.U, clarabel_box(Afull, bfull, lb, ub), rtol=0, atol=1e-7)
    assert_kkt(Afull, bfull, pb.U, lb, ub)


def test_horizon_box_qp_matches_clarabel_on_random_problems():
    """HorizonBox (DAQP) on random dense box QPs, warm-started from one to the next as in the loop."""
    from rtctrl.control.torque_limits import HorizonBox

    rng = np.random.default_rng(3)
    nu = 24
    qp = HorizonBox(nu, 200)
    U = np.empty(nu)
    for _ in range(20):
        L = rng.standard_normal((nu + 6, nu))
        b = 3 * rng.standard_normal(nu + 6)
        qp.lb[:] = -rng.uniform(0.2, 1.0, nu)
        qp.ub[:] = rng.uniform(0.2, 1.0, nu)
        fval = qp.solve(L.T @ L, L.T @ b, U)
        assert fval is not None
        ref = clarabel_box(L, b, qp.lb, qp.ub)
        assert np.abs(U - ref).max() <= 1e-7
        assert_kkt(L, b, U, qp.lb, qp.ub)
        assert 2 * fval + b @ b == pytest.approx(np.sum((L @ ref - b) ** 2), rel=1e-9)


def test_horizon_limits_in_closed_loop_keep_every_planned_move_in_the_box():
    cfg = config(limits="horizon")
    cfg = dataclasses.replace(cfg, robot=dataclasses.replace(cfg.robot, u_max=0.04))
    gains = classical_gains(cfg)
    ctl = make(cfg, gains)
    qp, runs = ctl.limiter._qp, []
    solve = qp.solve
    qp.solve = lambda H, g, U: runs.append(1) or solve(H, g, U)               # count the real solves
    recs, _, ctl = simulate(cfg, gains, 1500, controller=ctl)
    assert np.abs(recs["u"]).max() <= 0.04 * (1 + 1e-12)
    assert len(runs) > 50                                                     # the plan left the box
    assert (np.abs(recs["u"]).max(axis=1) >= 0.04 * (1 - 1e-9)).sum() > 10     # and the applied move hit it
    assert np.all(recs["solver_status"] == SolverStatus.OPTIMAL)              # never fell back
    assert np.abs(ctl.problem.U).max() <= 0.04 * (1 + 1e-12)                  # the whole last plan


def test_horizon_limits_need_the_box_strategy():
    from rtctrl.errors import ConfigError

    with pytest.raises(ConfigError, match="limits"):
        config(limits="horizon", torque_limit="saturate").controller.validate()
    with pytest.raises(ControlError, match="horizon"):
        TorqueLimiter(1.0, "saturate", 8, "horizon", N, 4)
