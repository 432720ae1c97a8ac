"""Torque limits: the box-constrained first move is the constrained optimum; saturation keeps
the direction; commands never exceed u_max, also in closed loop."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from control_fixtures import classical_gains, config, simulate
from rtctrl.control.controllers import C_POS
from rtctrl.control.mpc import MpcProblem, box_qp
from rtctrl.control.torque_limits import TorqueLimiter, saturate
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


def stacked(pb: MpcProblem):
    """The full least-squares matrix 𝒜 and b of the last solve (eq. 40), assembled independently."""
    qu = np.sqrt(pb._qu2)
    return np.vstack([pb._S, np.diag(qu)]), np.concatenate([pb._b, np.zeros(pb.nu)])


@pytest.mark.parametrize("modified", [False, True])
@pytest.mark.parametrize("solver", ["cholesky", "qr", "reduced"])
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
    Afull, bfull = stacked(pb)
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
