"""MPC family: prediction matrices, closed form (28), QR vs fast solve, sqrt(J), limits of Q_ΔU."""
from __future__ import annotations

import numpy as np
import pytest

from control_fixtures import classical_gains, config
from mpc_dense import dense_problem
from rtctrl.control.controllers import C_POS
from rtctrl.control.mpc import MpcProblem, Prediction
from rtctrl.errors import ControlError
from rtctrl.model import Robot
from rtctrl.model.trajectory import Reference

N = 20
QY, QU, QD = (1.0, 1.0), (1e-3,) * 4, (1e-3,) * 4


@pytest.fixture(scope="module")
def robot_case():
    """Robot matrices at a moving state on the S, the reference window there, classical gains."""
    cfg = config()
    robot, ref = Robot(cfg.robot), Reference(cfg.trajectory)
    k = 1500
    p, v, _ = ref.sample(k * cfg.loop.period)
    x = np.array([p[0] + 3e-4, p[1] - 2e-4, v[0] * 0.9, v[1] * 1.1])
    A, B = robot.sdc_discrete(x, cfg.loop.period)
    R = np.zeros((N + 1, 2))
    ref.window_into(k - 1, N + 1, cfg.loop.period, R)
    return x, A, B, R, classical_gains(cfg)


def random_case(seed=0, n=4, m=4, p=2):
    rng = np.random.default_rng(seed)
    A = np.eye(n) + 0.05 * rng.standard_normal((n, n))
    B = 0.1 * rng.standard_normal((n, m))
    C = rng.standard_normal((p, n))
    return A, B, C, rng.standard_normal((m, n)), rng.standard_normal((m, p)), rng


def test_prediction_matrices_match_explicit_powers():
    A, B, C, Kx, _, _ = random_case(1)
    for n_h in (1, 2, 5, 13):
        pr = Prediction(C, 4, n_h, Kx)
        pr.update(A, B)
        Ap = [np.linalg.matrix_power(A, j) for j in range(n_h + 1)]
        F = np.vstack([C @ Ap[j] for j in range(1, n_h + 1)])
        G = np.zeros((2 * n_h, 4 * n_h))
        L = np.vstack([Kx @ Ap[j] for j in range(n_h)])
        M = np.zeros((4 * n_h, 4 * n_h))
        for j in range(n_h):
            for i in range(j + 1):
                G[2 * j:2 * j + 2, 4 * i:4 * i + 4] = C @ Ap[j - i] @ B
            for i in range(j):
                M[4 * j:4 * j + 4, 4 * i:4 * i + 4] = Kx @ Ap[j - 1 - i] @ B
        np.testing.assert_allclose(pr.F, F, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(pr.G, G, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(pr.L, L, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(pr.M, M, rtol=1e-12, atol=1e-12)


def test_L_and_M_predict_the_reference_action_along_the_state_recursion():
    """K_x X̂ = L x̂ + M U against the simulated x̂_{k+j} (eq. 34 derived, not printed (35))."""
    A, B, C, Kx, _, rng = random_case(2)
    pr = Prediction(C, 4, 7, Kx)
    pr.update(A, B)
    x, U = rng.standard_normal(4), rng.standard_normal(28)
    xs, kx = x.copy(), []
    for j in range(7):
        kx.append(Kx @ xs)
        xs = A @ xs + B @ U[4 * j:4 * j + 4]
    np.testing.assert_allclose(pr.L @ x + pr.M @ U, np.concatenate(kx), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("solver", ["riccati", "cholesky", "qr"])
def test_conventional_mpc_equals_closed_form_28(robot_case, solver):
    x, A, B, R, _ = robot_case
    pb = MpcProblem(C_POS, 4, N, QY, QU, solver=solver)
    pb.build(A, B)
    U, _ = pb.solve(x, R)
    # eq. (28) with F, G built by explicit loops
    Ap = [np.linalg.matrix_power(A, j) for j in range(N + 1)]
    F = np.vstack([C_POS @ Ap[j] for j in range(1, N + 1)])
    G = np.zeros((2 * N, 4 * N))
    for j in range(N):
        for i in range(j + 1):
            G[2 * j:2 * j + 2, 4 * i:4 * i + 4] = C_POS @ Ap[j - i] @ B
    QYR = np.kron(np.eye(N), np.diag(QY))
    QUU = np.kron(np.eye(N), np.diag(QU))
    W = QYR.T @ QYR
    Ur = np.linalg.solve(G.T @ W @ G + QUU.T @ QUU, G.T @ W @ (R[1:].reshape(-1) - F @ x))
    Msel = np.hstack([np.eye(4), np.zeros((4, 4 * (N - 1)))])          # eq. (29)
    np.testing.assert_allclose(U[:4], Msel @ Ur, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(U, Ur, rtol=1e-8, atol=1e-10 * np.abs(Ur).max())


@pytest.mark.parametrize("fast", ["riccati", "cholesky", "reduced"])
@pytest.mark.parametrize("q_du", [None, QD, (1e-3, 2e-3, 0.0, 5e-4)])
def test_qr_and_fast_solves_agree(robot_case, fast, q_du):
    x, A, B, R, g = robot_case
    q_u = (1e-3, 2e-3, 1e-3, 5e-4)                      # unequal drive weights
    out = []
    for solver in ("qr", fast):
        pb = MpcProblem(C_POS, 4, N, (1.0, 1.5), q_u, q_du, g.K_x, g.K_r, solver=solver)
        pb.build(A, B)
        U, sj = pb.solve(x, R)
        out.append((U.copy(), sj))
        if solver == "reduced":
            assert pb._red_ok                            # the force-space path was taken
    (Uq, jq), (Uc, jc) = out
    assert np.abs(Uq).max() > 1e-3                       # a non-trivial solution
    assert np.abs(Uq - Uc).max() <= 1e-9 * max(1.0, np.abs(Uq).max())
    assert abs(jq - jc) <= 1e-9 * max(1.0, jq)


@pytest.mark.parametrize("n_h", [1, 2, 7, 20])
@pytest.mark.parametrize("modified", [False, True])
def test_structured_normal_equations_equal_dense_least_squares(n_h, modified):
    """H, g of the Toeplitz prefix-sum build are 𝒜ᵀ𝒜, 𝒜ᵀb of the dense stacked problem, and
    the Cholesky solve is its least-squares solution (numpy lstsq on 𝒜, b built by loops)."""
    A, B, C, Kx, Kr, rng = random_case(4)
    x, R = rng.standard_normal(4), rng.standard_normal((n_h + 1, 2))
    q_yr, q_u, q_du = (1.0, 0.7), (0.1, 0.2, 0.05, 0.3), ((0.3, 0.1, 0.0, 0.2) if modified else None)
    pb = MpcProblem(C, 4, n_h, q_yr, q_u, q_du, Kx, Kr, solver="cholesky", keep_hessian=True)
    pb.build(A, B)
    U, sj = pb.solve(x, R)
    H, g, bb = pb.qp_data()
    Ad, bd = dense_problem(A, B, C, n_h, np.array(q_yr), np.array(q_u), x, R,
                           None if q_du is None else np.array(q_du), Kx, Kr)
    np.testing.assert_allclose(H, Ad.T @ Ad, rtol=0, atol=1e-12 * np.abs(Ad.T @ Ad).max())
    np.testing.assert_allclose(g, Ad.T @ bd, rtol=0, atol=1e-12 * np.abs(Ad.T @ bd).max())
    assert bb == pytest.approx(bd @ bd, rel=1e-13)
    ref = np.linalg.lstsq(Ad, bd, rcond=None)[0]
    assert np.abs(U - ref).max() <= 1e-9 * np.abs(ref).max()
    assert sj == pytest.approx(np.linalg.norm(Ad @ ref - bd), rel=1e-9)


@pytest.mark.parametrize("n_h", [1, 2, 7, 20])
@pytest.mark.parametrize("modified", [False, True])
@pytest.mark.parametrize("dims", [(4, 4, 2), (6, 3, 2), (3, 5, 1)])
def test_riccati_recursion_equals_dense_least_squares(n_h, modified, dims):
    """The compiled Riccati kernel: U, sqrt(J*) and the first move's Hessian equal numpy lstsq on
    the dense stacked problem (built by loops) and the inverse of its normal-equation Hessian, for
    non-square B and C too; the condensed H, g of the same cycle (horizon box) still agree."""
    n, m, p = dims
    A, B, C, Kx, Kr, rng = random_case(11 + n_h, n, m, p)
    x, R = rng.standard_normal(n), rng.standard_normal((n_h + 1, p))
    q_yr = rng.uniform(0.5, 2.0, p)
    q_u = rng.uniform(0.05, 0.3, m)
    q_du = rng.uniform(0.0, 0.4, m) if modified else None
    pb = MpcProblem(C, m, n_h, q_yr, q_u, q_du, Kx, Kr, solver="riccati", keep_hessian=True)
    pb.build(A, B)
    U, sj = pb.solve(x, R)
    Ad, bd = dense_problem(A, B, C, n_h, q_yr, q_u, x, R, q_du, Kx, Kr)
    ref = np.linalg.lstsq(Ad, bd, rcond=None)[0]
    assert np.abs(ref).max() > 1e-2                               # a non-trivial optimum
    assert np.abs(U - ref).max() <= 1e-9 * np.abs(ref).max()
    assert sj == pytest.approx(np.linalg.norm(Ad @ ref - bd), rel=1e-9)
    Hd = Ad.T @ Ad
    W_inv = np.linalg.inv(np.linalg.inv(Hd)[:m, :m])              # Schur complement: later moves eliminated
    S = pb.first_move_hessian()
    assert np.abs(S - W_inv).max() <= 1e-9 * np.abs(W_inv).max()
    H, g, bb = pb.qp_data()                                       # condensed, built on demand
    np.testing.assert_allclose(H, Hd, rtol=0, atol=1e-12 * np.abs(Hd).max())
    np.testing.assert_allclose(g, Ad.T @ bd, rtol=0, atol=1e-12 * np.abs(Ad.T @ bd).max())


def test_riccati_kernel_cache_dir_and_start_up(monkeypatch, tmp_path):
    """numba's cache (rtctrl.jit): NUMBA_CACHE_DIR wins, then systemd's CACHE_DIRECTORY, then
    XDG_CACHE_HOME; making a riccati problem compiles or loads the kernel before any cycle and
    records its cost."""
    from rtctrl import jit

    for var in ("NUMBA_CACHE_DIR", "CACHE_DIRECTORY", "XDG_CACHE_HOME"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert jit.cache_dir() == tmp_path / "xdg" / "rtctrl" / "numba"
    monkeypatch.setenv("CACHE_DIRECTORY", str(tmp_path / "svc"))
    assert jit.cache_dir() == tmp_path / "svc" / "numba"
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "nb"))
    assert jit.cache_dir() == tmp_path / "nb"
    MpcProblem(C_POS, 4, 3, QY, (0.1,) * 4)
    st = jit.STARTUP["riccati_robot"]
    assert st["import_s"] >= 0.0 and st["load_s"] > 0.0 and st["cache_dir"]


def test_riccati_problem_compiles_at_construction_never_at_the_first_solve():
    """Gains given Fortran-ordered (as a design's arrays may be) are copied C-contiguous: the first
    solve inside a cycle finds the kernel specialised already (no hidden compile there)."""
    from rtctrl.control import riccati

    A, B, C, _, _, rng = random_case(3)
    K_x, K_r = np.asfortranarray(rng.standard_normal((4, 4))), np.asfortranarray(rng.standard_normal((4, 2)))
    pb = MpcProblem(C, 4, 6, QY, (0.1,) * 4, (0.01,) * 4, K_x, K_r, solver="riccati")
    before = len(riccati.kernel().signatures)
    pb.build(A, B)
    pb.solve(rng.standard_normal(4), rng.standard_normal((7, 2)))
    assert len(riccati.kernel().signatures) == before


def test_riccati_names_a_singular_problem():
    """q_u = 0 with an input that does not act on the outputs: H_uu singular -> ControlError."""
    A, B, C, _, _, rng = random_case(2)
    pb = MpcProblem(C, 4, 5, QY, (0.0,) * 4, solver="riccati")
    pb.build(A, np.zeros_like(B))
    with pytest.raises(ControlError, match="not positive definite"):
        pb.solve(rng.standard_normal(4), np.zeros((6, 2)))


def test_reduced_solver_falls_back_when_b_lacks_the_mechanical_structure():
    A, B, C, Kx, Kr, rng = random_case(3)
    x, R = rng.standard_normal(4), rng.standard_normal((N + 1, 2))
    sols = []
    for solver in ("reduced", "cholesky"):
        pb = MpcProblem(C, 4, N, QY, (0.1,) * 4, (0.2,) * 4, Kx, Kr, solver=solver)
        pb.build(A, B)
        sols.append(pb.solve(x, R)[0].copy())
        if solver == "reduced":
            assert not pb._red_ok
    np.testing.assert_allclose(sols[0], sols[1], rtol=0, atol=1e-12 * np.abs(sols[1]).max())


@pytest.mark.parametrize("solver", ["qr", "riccati", "cholesky", "reduced"])
@pytest.mark.parametrize("modified", [False, True])
def test_sqrt_j_equals_cost_from_definition(robot_case, solver, modified):
    x, A, B, R, g = robot_case
    pb = MpcProblem(C_POS, 4, N, QY, QU, QD if modified else None, g.K_x, g.K_r, solver=solver)
    pb.build(A, B)
    U, sj = pb.solve(x, R)
    J = pb.cost(x, R, U)                                # step-by-step simulation of eq. (31)
    assert sj == pytest.approx(np.sqrt(J), rel=1e-9)
    # and U is the minimiser: perturbations only increase the directly evaluated cost
    rng = np.random.default_rng(5)
    for _ in range(5):
        dU = 1e-3 * rng.standard_normal(U.shape)
        assert pb.cost(x, R, U + dU) > J


def test_vanishing_q_du_reduces_to_conventional_mpc(robot_case):
    x, A, B, R, g = robot_case
    conv = MpcProblem(C_POS, 4, N, QY, QU)
    conv.build(A, B)
    Uc = conv.solve(x, R)[0].copy()
    gaps = []
    for q in (0.0, 1e-8, 1e-6):
        mod = MpcProblem(C_POS, 4, N, QY, QU, (q,) * 4, g.K_x, g.K_r, solver="qr")
        mod.build(A, B)
        gaps.append(np.abs(mod.solve(x, R)[0] - Uc).max())
    assert gaps[0] <= 1e-12 * np.abs(Uc).max()
    assert gaps[1] < gaps[2]                            # converges as Q_ΔU -> 0
    assert gaps[1] <= 1e-6 * np.abs(Uc).max()


def test_large_q_du_first_move_approaches_ha_reference_action(robot_case):
    x, A, B, R, g = robot_case
    u_ha = g.K_x @ x + g.K_r @ R[0]
    gaps = []
    for q in (1e-3, 1e-1, 1e1, 1e3):
        mod = MpcProblem(C_POS, 4, N, QY, QU, (q,) * 4, g.K_x, g.K_r)
        mod.build(A, B)
        gaps.append(np.linalg.norm(mod.solve(x, R)[0][:4] - u_ha))
    assert all(b < a for a, b in zip(gaps, gaps[1:]))
    assert gaps[-1] <= 1e-4 * np.linalg.norm(u_ha)
    # the whole plan becomes the H_a closed loop's own torques: u_j = K_x x̂_{k+j} + K_r r_{k+j}
    mod = MpcProblem(C_POS, 4, N, QY, QU, (1e4,) * 4, g.K_x, g.K_r)
    mod.build(A, B)
    U = mod.solve(x, R)[0]
    xs = x.copy()
    for j in range(N):
        np.testing.assert_allclose(U[4 * j:4 * j + 4], g.K_x @ xs + g.K_r @ R[j], rtol=1e-4,
                                   atol=1e-6 * np.abs(u_ha).max())
        xs = A @ xs + B @ U[4 * j:4 * j + 4]


def test_bad_arguments_are_rejected():
    with pytest.raises(ControlError, match="solver"):
        MpcProblem(C_POS, 4, N, QY, QU, solver="lu")
    with pytest.raises(ControlError, match="K_x"):
        MpcProblem(C_POS, 4, N, QY, QU, QD)
    with pytest.raises(ControlError, match="horizon"):
        Prediction(C_POS, 4, 0)


def test_the_robot_sized_riccati_kernel_is_the_general_one_bitwise():
    """riccati_robot (the robot's sizes as constants, compiled) gives bitwise the general kernel's U, H_uu
    and J* on random problems of the modified MPC; it refuses other sizes by name, and a problem of other
    sizes runs the general kernel, which then agrees with the QR route."""
    from rtctrl.control import riccati

    robot, general = riccati.kernel(), riccati.kernel((4, 4, 3))
    assert robot.py_func.__code__ is riccati.riccati_robot.__code__
    assert general.py_func.__code__ is riccati.riccati_kernel.__code__
    rng = np.random.default_rng(17)
    for trial in range(40):
        n, m, p, N = 4, 4, 2, int(rng.integers(1, 25))
        A, B = np.eye(n) + 0.05 * rng.standard_normal((n, n)), 0.1 * rng.standard_normal((n, m))
        args = (A, B, rng.standard_normal(n), rng.standard_normal((N + 1, p)), rng.standard_normal((p, n)),
                rng.random(p) + 0.1, rng.random(m), rng.random(m) + 1e-3, rng.standard_normal((m, n)),
                rng.standard_normal((m, p)))
        got = []
        for fn in (robot, general):
            U, H = np.zeros(N * m), np.zeros((m, m))
            J = fn(*args, np.zeros(riccati.work_size(n, m, p, N)), U, H)
            got.append((J, U.tolist(), H.tolist()))
        assert got[0] == got[1], trial
    with pytest.raises(ValueError, match="mismatched sizes"):          # other sizes: refused, compiled
        robot(np.eye(3), np.eye(3, 4), *args[2:], np.zeros(riccati.work_size(3, 4, 2, N)), np.zeros(N * 4),
              np.zeros((4, 4)))
    for fn in (robot, general):                                       # a short scratch: refused too
        with pytest.raises(ValueError, match="mismatched sizes"):
            fn(*args, np.zeros(riccati.work_size(n, m, p, N) - 1), np.zeros(N * m), np.zeros((m, m)))
    C = rng.standard_normal((3, 4))                                   # three outputs: the general kernel
    fast, qr = (MpcProblem(C, 4, 6, (1.0, 1.5, 0.5), (0.1,) * 4, solver=s) for s in ("riccati", "qr"))
    assert fast.riccati._fn.py_func.__code__ is riccati.riccati_kernel.__code__
    A, B = np.eye(4) + 0.05 * rng.standard_normal((4, 4)), 0.1 * rng.standard_normal((4, 4))
    x, R = rng.standard_normal(4), rng.standard_normal((7, 3))
    for pb in (fast, qr):
        pb.build(A, B)
    (U1, s1), (U2, s2) = fast.solve(x, R), qr.solve(x, R)
    np.testing.assert_allclose(U1, U2, rtol=0, atol=1e-9 * np.abs(U2).max())
    assert abs(s1 - s2) <= 1e-9 * s2
