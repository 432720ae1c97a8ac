"""An independent dense assembly of the MPC least-squares problem (eqs. 31, 38-40) for the tests.

Built with explicit loops over the horizon from the definitions, sharing no code with
rtctrl.control.mpc / condensed: J(U) = ||𝒜 U − b||² with the Q_YR, Q_ΔU and Q_U rows.
"""
from __future__ import annotations

import numpy as np


def dense_problem(A, B, C, N, q_yr, q_u, x, R, q_du=None, K_x=None, K_r=None):
    """(𝒜, b) of J for the window R (N+1, p) = r_k..r_{k+N} and state x (n,)."""
    n, m = B.shape
    Ap = [np.linalg.matrix_power(A, j) for j in range(N + 1)]
    # state prediction x_{k+j} = A^j x + Σ_{i<j} A^{j-1-i} B u_i, j = 0..N
    Phi = [np.zeros((n, N * m)) for _ in range(N + 1)]
    for j in range(N + 1):
        for i in range(j):
            Phi[j][:, i * m:(i + 1) * m] = Ap[j - 1 - i] @ B
    rows, rhs = [], []
    for j in range(1, N + 1):                            # Q_YR (C x_j − r_j)
        rows.append(np.diag(q_yr) @ C @ Phi[j])
        rhs.append(np.diag(q_yr) @ (R[j] - C @ Ap[j] @ x))
    for j in range(N):
        E = np.zeros((m, N * m))
        E[:, j * m:(j + 1) * m] = np.eye(m)
        if q_du is not None:                             # Q_ΔU (u_j − K_x x_j − K_r r_j)
            rows.append(np.diag(q_du) @ (E - K_x @ Phi[j]))
            rhs.append(np.diag(q_du) @ (K_x @ Ap[j] @ x + K_r @ R[j]))
        rows.append(np.diag(q_u) @ E)                    # Q_U u_j
        rhs.append(np.zeros(m))
    return np.vstack(rows), np.concatenate(rhs)
