"""Structured normal equations of the (modified) MPC: the ``cholesky`` solve of :class:`MpcProblem`.

Same problem as :mod:`rtctrl.control.mpc` (its notation). Every term of J is a per-step output
z_j, j = 1..N, of ρ rows that depends on the moves through the impulse response of one
linear system::

    z_j = [Q_YR (C x̂_{k+j} − r_{k+j});                       p rows
           Q_ΔU (u_{j−1} − K_x x̂_{k+j−1} − K_r r_{k+j−1});    m rows (modified MPC only)
           Q_U u_{j−1}]                                      m rows
        = Σ_{i<j} Y_{j−1−i} u_i − b_j

    Y_0 = [Q_YR C B; Q_ΔU; Q_U],   Y_l = [Q_YR C A^l B; −Q_ΔU K_x A^{l−1} B; 0]   (l >= 1)
    b_j = [Q_YR (r_{k+j} − C A^j x̂); Q_ΔU (K_r r_{k+j−1} + K_x A^{j−1} x̂); 0]

J = Σ_j ||z_j||² = Uᵀ H U − 2 gᵀU + bᵀb. Because the weights are the same every step, the
Hessian is a sum of shifted copies of one Gram matrix (block (a, b), d = b − a >= 0)::

    H_ab = Σ_{j>b} Y_{j−1−a}ᵀ Y_{j−1−b} = Σ_{s=0}^{N−1−b} Q_{s+d, s},    Q = 𝐘ᵀ𝐘,   𝐘 = [Y_0 .. Y_{N−1}] (ρ, Nm)

so H is a prefix sum along the block diagonals of the (Nm, Nm) matrix Q: one GEMM with
inner dimension ρ (6 conventional, 10 modified), a gather of Q's block diagonals into
D (N, N·m·m), one GEMM with the lower-triangular ones matrix for the prefix sums and one
gather into H. The Q_ΔU term costs 4 rows of 𝐘 (not 4N rows of a stacked least-squares
matrix), so the modified problem takes the same kernels as the conventional one. The
gradient g_a = Σ_{j>a} Y_{j−1−a}ᵀ b_j is the same correlation: one GEMM 𝐘ᵀ[b_1 .. b_N], a
gather of its diagonals, one GEMV. Then Cholesky (dpotrf/dpotrs) on H U = g and
J* = bᵀb − gᵀU. The b_j come from one GEMM with a sliding-window view [ζ_{j−1}, ζ_j] of
ζ_j = [W A^j x̂; r_{k+j}] (W = [Q_YR C; −Q_ΔU K_x]).

All buffers, gather indices and strided views are made in ``__init__``; :meth:`build` and
:meth:`solve` are RT-safe (numpy/LAPACK kernels into preallocated arrays, no Python loop
over the horizon: the powers A^j take log2 N batched products).
"""
from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import as_strided
from numpy.typing import ArrayLike
from scipy.linalg import lapack

from rtctrl.errors import ControlError


def powers_into(P: np.ndarray, A: np.ndarray) -> None:
    """P[j] = A^j for j = 1..N into P (N+1, n, n) (P[0] is left as it is, the identity), by
    doubling: about log2(N) batched matmuls instead of N. RT-safe."""
    N = P.shape[0] - 1
    P[1] = A
    s = 1
    while s < N:                                              # P[s+1..2s] = P[1..s] @ A^s
        hi = min(2 * s, N)
        np.matmul(P[1:hi - s + 1], P[s], out=P[s + 1:hi + 1])
        s = hi


def problem_shape(C: ArrayLike, N: int, q_du: ArrayLike | None, K_x: np.ndarray | None,
                  K_r: np.ndarray | None) -> tuple[np.ndarray, int, int, bool]:
    """The checks every solve of :class:`~rtctrl.control.mpc.MpcProblem` shares: C as float (p, n),
    p, n, and whether it is the modified MPC (``q_du`` given); :class:`ControlError` for a horizon
    N < 1 or a modified MPC without the reference law gains. Not RT (construction)."""
    C = np.asarray(C, dtype=float)
    p, n = C.shape
    if N < 1:
        raise ControlError(f"horizon N must be >= 1, got {N}")
    modified = q_du is not None
    if modified and (K_x is None or K_r is None):
        raise ControlError("modified MPC needs the reference law gains K_x and K_r")
    return C, p, n, modified


class CondensedProblem:
    """H, g of J(U) = UᵀHU − 2gᵀU + bᵀb and their Cholesky solve (module docstring).

    ``C`` (p,n); ``q_yr`` (p,), ``q_u`` (m,), ``q_du`` (m,) or None (conventional MPC):
    diagonals of the square-root weights; ``K_x`` (m,n), ``K_r`` (m,p) with ``q_du``.
    ``keep_hessian``: keep H (:attr:`H`, (Nm, Nm), symmetric) after the factorisation
    (the horizon-wide torque box needs it), otherwise H is factored in place.
    """

    def __init__(self, C: np.ndarray, m: int, N: int, q_yr: ArrayLike, q_u: ArrayLike,
                 q_du: ArrayLike | None = None, K_x: np.ndarray | None = None,
                 K_r: np.ndarray | None = None, keep_hessian: bool = False) -> None:
        C, p, n, modified = problem_shape(C, N, q_du, K_x, K_r)
        qy = np.asarray(q_yr, dtype=float)
        qu = np.asarray(q_u, dtype=float)
        md = m if modified else 0
        q = p + md                                           # rows of W: [Q_YR C; −Q_ΔU K_x]
        rho = q + m                                          # rows of Y_l: + Q_U
        nu = N * m
        self.n, self.m, self.p, self.N, self.nu = n, m, p, N, nu
        W = [qy[:, None] * C]
        qd = np.asarray(q_du if q_du is not None else np.zeros(m), dtype=float)
        if modified:
            W.append(-qd[:, None] * np.asarray(K_x, dtype=float).reshape(m, n))
        self._W = np.vstack(W)                               # (q, n)
        self._P = np.empty((N + 1, n, n))                    # A^0 .. A^N
        self._P[0] = np.eye(n)
        self._OP = np.empty((N + 1, q, n))                   # W A^j
        # Y blocks gathered from [W A^l B (N, q, m) | Q_ΔU | Q_U | 0]
        nb = N * q * m
        self._blk = np.zeros(nb + 2 * m * m + 1)
        self._OPB = self._blk[:nb].reshape(N, q, m)
        if modified:
            self._blk[nb:nb + m * m] = np.diag(qd).ravel()
        self._blk[nb + m * m:nb + 2 * m * m] = np.diag(qu).ravel()
        r, lag, b = np.meshgrid(np.arange(rho), np.arange(N), np.arange(m), indexing="ij")
        idx = np.full(r.shape, nb + 2 * m * m)               # zero
        idx = np.where(r < p, (lag * q + r) * m + b, idx)
        d_row = (r >= p) & (r < q)
        idx = np.where(d_row & (lag >= 1), ((lag - 1) * q + r) * m + b, idx)
        idx = np.where(d_row & (lag == 0), nb + (r - p) * m + b, idx)
        idx = np.where((r >= q) & (lag == 0), nb + m * m + (r - q) * m + b, idx)
        self._y_idx = idx.reshape(-1).astype(np.intp)
        self._Y = np.empty((rho, nu))                        # 𝐘 = [Y_0 .. Y_{N−1}]
        self._Qf = np.zeros(nu * nu + 1)                     # Q = 𝐘ᵀ𝐘, then one zero
        self._Q = self._Qf[:nu * nu].reshape(nu, nu)
        s, d, a, b = np.meshgrid(np.arange(N), np.arange(N), np.arange(m), np.arange(m), indexing="ij")
        self._d_idx = np.where(s + d < N, ((s + d) * m + a) * nu + s * m + b, nu * nu).reshape(-1).astype(np.intp)
        self._D = np.empty((N, N * m * m))                   # D[s, (d, α, β)] = Q_{s+d, s}[α, β]
        self._tri = np.tril(np.ones((N, N)))
        self._T = np.empty((N, N * m * m))                   # prefix sums over s
        a, al, b, be = np.meshgrid(np.arange(N), np.arange(m), np.arange(N), np.arange(m), indexing="ij")
        hi = np.where(a <= b, (((N - 1 - b) * N + (b - a)) * m + al) * m + be,
                      (((N - 1 - a) * N + (a - b)) * m + be) * m + al)
        self._h_idx = hi.reshape(-1).astype(np.intp)
        self._Hg = np.empty((nu, nu))                        # gathered H, factored in place ...
        self.keep_hessian = keep_hessian
        self.H = np.empty((nu, nu)) if keep_hessian else self._Hg   # ... unless kept here
        self._LF = self._Hg.T                                # F-ordered view for LAPACK (H symmetric)
        # right-hand side: ζ_j = [W A^j x̂; r_j], b_j = Wh [ζ_{j−1}; ζ_j]
        w = q + p
        self._Z = np.zeros((N + 1, w))
        it = self._Z.itemsize
        self._Zh = as_strided(self._Z, shape=(N, 2 * w), strides=(w * it, it), writeable=False)
        Wh = np.zeros((rho, 2 * w))
        Wh[:p, w:w + p] = -np.eye(p)
        Wh[:p, w + q:w + q + p] = np.diag(qy)
        if modified:
            Wh[p:q, p:q] = -np.eye(m)
            Wh[p:q, q:q + p] = qd[:, None] * np.asarray(K_r, dtype=float).reshape(m, p)
        self._WhT = Wh.T.copy()
        self._b = np.empty((N, rho))                         # rows b_1 .. b_N
        self._bf = self._b.reshape(-1)
        self._Zgf = np.zeros(nu * N + 1)                     # 𝐘ᵀ[b_1 .. b_N], then one zero
        self._Zg = self._Zgf[:nu * N].reshape(nu, N)
        t, a, be = np.meshgrid(np.arange(N), np.arange(N), np.arange(m), indexing="ij")
        self._g_idx = np.where(t + a < N, (t * m + be) * N + t + a, nu * N).reshape(-1).astype(np.intp)
        self._G2 = np.empty((N, nu))
        self._ones = np.ones(N)
        self.g = np.empty(nu)
        self.bb = 0.0

    def build(self, A: np.ndarray, B: np.ndarray) -> None:
        """H for this cycle's (A (n,n), B (n,m)) and its Cholesky factor. RT-safe.

        Raises ControlError when H is not positive definite (not for q_u > 0).
        """
        P, N = self._P, self.N
        powers_into(P, A)
        np.matmul(self._W, P, out=self._OP)
        np.matmul(self._OP[:N], B, out=self._OPB)
        np.take(self._blk, self._y_idx, out=self._Y.reshape(-1), mode="clip")
        np.matmul(self._Y.T, self._Y, out=self._Q)
        np.take(self._Qf, self._d_idx, out=self._D.reshape(-1), mode="clip")
        np.matmul(self._tri, self._D, out=self._T)
        np.take(self._T.reshape(-1), self._h_idx, out=self._Hg.reshape(-1), mode="clip")
        if self.keep_hessian:
            np.copyto(self.H, self._Hg)
        # lower: OpenBLAS's dpotrf is ~1.7x faster for the lower factor at Nm = 80 (measured)
        _, info = lapack.dpotrf(self._LF, lower=1, clean=0, overwrite_a=1)
        if info != 0:
            raise ControlError(f"MPC normal equations not positive definite (dpotrf info {info})")

    def gradient(self, x: np.ndarray, R: np.ndarray) -> None:
        """g (Nm,) and bᵀb for state x̂_k (n,) and reference window R (N+1, p) = r_k..r_{k+N}. RT-safe."""
        q = self._OP.shape[1]
        np.matmul(self._OP, x, out=self._Z[:, :q])
        self._Z[:, q:] = R
        np.matmul(self._Zh, self._WhT, out=self._b)
        np.matmul(self._Y.T, self._b.T, out=self._Zg)
        np.take(self._Zgf, self._g_idx, out=self._G2.reshape(-1), mode="clip")
        np.matmul(self._ones, self._G2, out=self.g)
        self.bb = float(self._bf @ self._bf)

    def solve(self, x: np.ndarray, R: np.ndarray, U: np.ndarray) -> float:
        """The unconstrained optimum into ``U`` (Nm,) after :meth:`build`; returns sqrt(J*). RT-safe."""
        self.gradient(x, R)
        np.copyto(U, self.g)
        lapack.dpotrs(self._LF, U, lower=1, overwrite_b=1)    # in place (U contiguous float64)
        return float(np.sqrt(max(self.bb - float(self.g @ U), 0.0)))

    #: the Cholesky factor of :attr:`factor` is the lower one (LAPACK ``lower=1``)
    factor_lower = 1

    @property
    def factor(self) -> np.ndarray:
        """Lower Cholesky factor L (F-ordered, LLᵀ = H) of the last :meth:`build`."""
        return self._LF
