"""MPC family: prediction matrices, the (modified) MPC least-squares problem, three exact solves.

Notation (paper §VI; n states, m inputs, p outputs, horizon N). One pair (A, B) = (A_k, B_k)
is used over the whole horizon, re-evaluated every cycle at the current estimate::

    x̂_{k+j} = A^j x̂_k + Σ_{i<j} A^{j-1-i} B u_{k+i}

    Ŷ_{k+1} = F x̂_k + G U_k                       (eqs. 24-25)
      F  (Np, n):   block j-1      = C A^j,             j = 1..N
      G  (Np, Nm):  block (j-1, i) = C A^{j-1-i} B,     i <= j-1, else 0

    K_x X̂_k = L x̂_k + M U_k                        (eq. 34, derived from the recursion above)
      L  (Nm, n):   block j        = K_x A^j,           j = 0..N-1
      M  (Nm, Nm):  block (j, i)   = K_x A^{j-1-i} B,   i < j, else 0 (zero block diagonal)

The paper's printed (35) shows ``C`` where ``K_x`` belongs in M (OCR/typo): M predicts
K_x x̂_{k+j}, not ŷ. Its block rows are also shifted by one step against G: X̂_k starts at
x̂_k (eq. 32), Ŷ_{k+1} at ŷ_{k+1}.

Cost (eq. 31; Q_* are square roots of the weights, diagonal, the same every step)::

    J(U) = ||Q_YR (F x̂ + G U − R_{k+1})||² + ||Q_ΔU ((I − M) U − L x̂ − K_R R_k)||² + ||Q_U U||²

with R_{k+1} = [r_{k+1}; ..; r_{k+N}], R_k = [r_k; ..; r_{k+N-1}], K_R = I_N ⊗ K_r. Q_ΔU = 0
is conventional MPC (eqs. 23, 28). J = ||𝒜 U − b||² with (eqs. 38-40)::

    𝒜 = [Q_YR G; Q_ΔU (I − M); Q_U],   b = [Q_YR (R_{k+1} − F x̂); Q_ΔU (K_R R_k + L x̂); 0]

Four exact solves of min J (``controller.solver``; the same U to ~1e-14, tests ask 1e-9):

* ``riccati`` (default, :class:`~rtctrl.control.riccati.RiccatiProblem`): dynamic programming
  over the horizon (backward Riccati recursion, forward pass), O(N) in one compiled kernel;
  the first move's Hessian is its first-step H_uu. The horizon-wide box (``qp_data``) forms
  the condensed H, g of the same cycle on demand.

* ``qr`` (paper eq. 41, :class:`StackedLeastSquares`): Householder QR of the augmented
  [𝒜 | b] (LAPACK dgeqrf) gives [R_1 c_1; 0 c_z]: U = R_1⁻¹ c_1 and sqrt(J) = |c_z|, the loss
  of the paper's diagram. 𝒜 has 4N extra rows for the Q_ΔU term; kept as the paper's route
  and the independent reference.
* ``cholesky`` (:class:`~rtctrl.control.condensed.CondensedProblem`): the normal
  equations 𝒜ᵀ𝒜 U = 𝒜ᵀb formed without 𝒜. G and M are block Toeplitz in the same impulse
  response A^l B, so H = 𝒜ᵀ𝒜 is a prefix sum along the block diagonals of the Gram matrix of
  one (ρ, Nm) matrix of per-step output blocks, ρ = p + m (+ m with Q_ΔU): the Q_ΔU term adds
  m rows to that matrix, not 4N rows to 𝒜, and the modified problem runs the same kernels as
  the conventional one. Cholesky (dpotrf/dpotrs); J = bᵀb − gᵀU.
* ``reduced`` (exact for mechanical models; at N = 20 ~1.2x slower than cholesky): the
  over-actuated robot's B has rank 2, B = [B_p; B_v] = B̄ B_v with B̄ = [T; I], T = B_p B_v⁺ (checked every cycle; ZOH of
  [0; M⁻¹Gᵀ] has this form). Every prediction then depends on U only through the
  generalised forces f_j = B_v u_j (2 per step), and for fixed f_j the torques are
  separable per step: min ||Q_ΔU(u − c_j)||² + ||Q_U u||² s.t. B_v u = f_j, with
  c_j = (M̄F + e_2)_j (M = M̄ (I ⊗ B_v)), has the closed form (Λ = Q_ΔU² + Q_U²)
  u_j = c̃_j + Λ⁻¹B_vᵀΩ(f_j − B_v c̃_j), c̃ = Λ⁻¹Q_ΔU²c, Ω = (B_vΛ⁻¹B_vᵀ)⁻¹ = ZᵀZ, and value
  ||Z(f_j − B_v c̃_j)||² + ||V c_j||², V² = Q_ΔU²Q_U²Λ⁻¹. J is then a least-squares problem in
  F (N·2 unknowns instead of N·4) with the same minimum: rows Q_YR(Ḡ F − e_1),
  (I⊗Z)((I − (I⊗B_vΛ⁻¹Q_ΔU²) M̄) F − (I⊗B_vΛ⁻¹Q_ΔU²) e_2), (I⊗V)(M̄ F + e_2); U is recovered
  per step. Q_U = 0 is not allowed (config: q_u > 0). When the structure check fails, or the
  torque box needs the full Hessian, the cycle uses the Cholesky solve.

Torque limits (``controller.limits``, :mod:`rtctrl.control.torque_limits`): ``first_move``
(default) binds u_k only (the later moves are re-planned each cycle): with W = (𝒜ᵀ𝒜)⁻¹
restricted to the first m×m block, eliminating the later moves gives
J(u_k) = J* + (u_k − u_k*)ᵀ W⁻¹ (u_k − u_k*) exactly, a 4-variable box QP solved by a
primal-dual active-set method (:func:`box_qp`). ``horizon`` binds all N moves: the box QP in
U with H, g of :meth:`MpcProblem.qp_data`, solved by DAQP.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import lapack

from rtctrl.control.condensed import CondensedProblem, powers_into, problem_shape
from rtctrl.control.riccati import RiccatiProblem, sqrt_cost
from rtctrl.errors import ControlError

SOLVERS = ("riccati", "cholesky", "qr", "reduced")


def _toeplitz_index(N: int, rows: int, cols: int, shift: int, zero: int, diag: int | None = None) -> np.ndarray:
    """Flat gather index of a block lower-triangular Toeplitz matrix.

    Entry (j, a, i, b) of the (N·rows, N·cols) matrix reads block ``j − i − shift`` of a
    stacked (·, rows, cols) array when ``j − i − shift >= 0``, else block ``zero`` (kept
    all-zero by the caller); with ``diag`` given, the block diagonal j = i reads block ``diag``.
    """
    j = np.arange(N)[:, None, None, None]
    a = np.arange(rows)[None, :, None, None]
    i = np.arange(N)[None, None, :, None]
    b = np.arange(cols)[None, None, None, :]
    lag = j - i - shift
    blk = np.where(lag >= 0, lag, zero)
    if diag is not None:
        blk = np.where(j == i, diag, blk)
    return ((blk * rows + a) * cols + b).reshape(-1).astype(np.intp)


class Prediction:
    """Preallocated prediction matrices F, G (and L, M when K_x is given) of one (A, B).

    :meth:`update` is RT-safe: powers A^0..A^N by repeated doubling (log2 N batched
    products), then batched products for the distinct blocks C A^j B and K_x A^j B, and one
    gather per Toeplitz matrix; no Python loop over the horizon. Shapes in the module
    docstring; ``F``, ``G``, ``L``, ``M`` are overwritten in place every call. The blocks
    are kept in ``blocks_G`` (N+1, p, m) and ``blocks_M`` (N, m, m), last block zero, for
    callers that gather weighted copies themselves (:class:`MpcProblem`).
    """

    def __init__(self, C: np.ndarray, n_u: int, N: int, K_x: np.ndarray | None = None) -> None:
        C = np.array(C, dtype=float)
        p, n = C.shape
        if N < 1:
            raise ControlError(f"horizon N must be >= 1, got {N}")
        self.n, self.m, self.p, self.N = n, n_u, p, N
        self.C = C
        self.K_x = None if K_x is None else np.array(K_x, dtype=float).reshape(-1, n)   # (k, n)
        self.P = np.empty((N + 1, n, n))
        self.P[0] = np.eye(n)
        self._CP = np.empty((N + 1, p, n))
        self.blocks_G = np.zeros((N + 1, p, n_u))            # C A^j B, j < N; block N = 0
        self.F = self._CP[1:].reshape(N * p, n)               # view
        self.G = np.empty((N * p, N * n_u))
        self.g_index = _toeplitz_index(N, p, n_u, 0, N)
        if self.K_x is not None:
            k = self.K_x.shape[0]
            self._KP = np.empty((N, k, n))
            self.L = self._KP.reshape(N * k, n)               # view
            self.blocks_M = np.zeros((N, k, n_u))             # K_x A^j B, j < N-1; block N-1 = 0
            self.M = np.empty((N * k, N * n_u))
            self._m_idx = _toeplitz_index(N, k, n_u, 1, N - 1)

    def update(self, A: np.ndarray, B: np.ndarray, gather: bool = True) -> None:
        """Rebuild F (and L) and the blocks for this cycle's A (n,n), B (n,m); with ``gather``
        also the Toeplitz matrices G (and M). RT-safe."""
        P, N = self.P, self.N
        powers_into(P, A)
        np.matmul(self.C, P, out=self._CP)
        np.matmul(self._CP[:N], B, out=self.blocks_G[:N])
        if gather:
            np.take(self.blocks_G.reshape(-1), self.g_index, out=self.G.reshape(-1), mode="clip")
        if self.K_x is not None:
            np.matmul(self.K_x, P[:N], out=self._KP)
            if N > 1:
                np.matmul(self._KP[:N - 1], B, out=self.blocks_M[:N - 1])
            if gather:
                np.take(self.blocks_M.reshape(-1), self._m_idx, out=self.M.reshape(-1), mode="clip")


class ForceSpaceSolver:
    """The ``reduced`` solve of :class:`MpcProblem` (module docstring): N·r unknowns f_j.

    ``r`` = rank of B = the number of velocity rows of x = [p; v]; implemented for r = 2 (the
    planar robot), otherwise :meth:`build` returns False and the caller uses the full solve.
    RT-safe after construction.
    """

    def __init__(self, C: np.ndarray, m: int, N: int, q_yr: ArrayLike, q_u: ArrayLike,
                 q_du: ArrayLike | None, K_x: np.ndarray | None) -> None:
        C = np.asarray(C, dtype=float)
        p, n = C.shape
        r = n - p
        self.n, self.m, self.p, self.r, self.N = n, m, p, r, N
        modified = q_du is not None
        self.modified = modified
        self.pred = Prediction(C, r, N, K_x if modified else None)
        qu2 = np.asarray(q_u, dtype=float) ** 2
        qd2 = np.asarray(q_du, dtype=float) ** 2 if modified else np.zeros(m)
        lam = qd2 + qu2
        self._lam_inv = 1.0 / lam
        self._wd_lam = qd2 / lam                              # c̃ = (Q_ΔU²/Λ) c
        self._V = np.sqrt(qd2 * qu2 / lam)
        self._negV = -self._V
        self._qy = np.tile(np.asarray(q_yr, dtype=float), N)
        self._qy_blk = np.asarray(q_yr, dtype=float)[:, None]
        nf = N * r
        self.nf = nf
        rows = N * p + nf + (N * m if modified else 0)
        self._S = np.empty((rows, nf))
        self._b = np.empty(rows)
        self._S1, self._S2 = self._S[:N * p], self._S[N * p:N * p + nf]
        self._b1, self._b2 = self._b[:N * p], self._b[N * p:N * p + nf]
        self._wG = np.zeros((N + 1, p, r))
        self._wZ = np.zeros((N + 1, r, r))                    # block N: Z, N−1: 0, l: −Z K Ψ̄_l
        self._z_idx = _toeplitz_index(N, r, r, 1, N - 1, diag=N)
        if modified:
            self._S3, self._b3 = self._S[N * p + nf:], self._b[N * p + nf:]
            self._wV = np.zeros((N, m, r))
            self._v_idx = _toeplitz_index(N, m, r, 1, N - 1)
            self._Mbar = np.empty((N * m, nf))
        self._Bbar = np.zeros((n, r))
        self._Bbar[n - r:] = np.eye(r)
        self._H = np.empty((nf, nf))
        self._g = np.empty(nf)
        self._c = np.zeros((N, m))
        self._Pd = np.empty((m, r))                          # Λ⁻¹B_vᵀΩ
        self._Om = np.empty((r, r))
        self._Bv = np.empty((r, m))
        self.sqrt_j = 0.0

    def build(self, A: np.ndarray, B: np.ndarray) -> bool:
        """Prediction matrices in force space; False if B is not [T B_v; B_v] (then unusable)."""
        n, r, N = self.n, self.r, self.N
        Bv, Bp = B[n - r:], B[:n - r]
        if r != 2 or not self._split_2(Bv, Bp):               # closed-form 2x2 algebra (speed)
            return False
        d = Bp - self._Bbar[:n - r] @ Bv                      # the structure B_p = T B_v
        if float(d.ravel() @ d.ravel()) > 1e-20 * float(Bp.ravel() @ Bp.ravel()) + 1e-300:
            return False
        self._Bv[:] = Bv
        pr = self.pred
        pr.update(A, self._Bbar, gather=False)
        Z = self._wZ[N]
        np.multiply(pr.blocks_G, self._qy_blk, out=self._wG)
        np.take(self._wG.reshape(-1), pr.g_index, out=self._S1.reshape(-1), mode="clip")
        if self.modified:
            ZK = Z @ (Bv * self._wd_lam)                      # Z B_v Λ⁻¹ Q_ΔU²
            self._ZK = ZK
            np.matmul(-ZK, pr.blocks_M[:N - 1], out=self._wZ[:N - 1])
            np.multiply(pr.blocks_M[:N - 1], self._V[:, None], out=self._wV[:N - 1])
            np.take(self._wV.reshape(-1), self._v_idx, out=self._S3.reshape(-1), mode="clip")
            np.take(pr.blocks_M.reshape(-1), self._v_idx, out=self._Mbar.reshape(-1), mode="clip")
        np.take(self._wZ.reshape(-1), self._z_idx, out=self._S2.reshape(-1), mode="clip")
        return True

    def _split_2(self, Bv: np.ndarray, Bp: np.ndarray) -> bool:
        """T = B_p B_vᵀ(B_vB_vᵀ)⁻¹ into B̄, Ω = (B_vΛ⁻¹B_vᵀ)⁻¹ = ZᵀZ, Λ⁻¹B_vᵀΩ, for r = 2."""
        (w11, w12), (_, w22) = (Bv @ Bv.T).tolist()
        det = w11 * w22 - w12 * w12
        if not det > 1e-300:
            return False
        (q11, q12), (q21, q22) = (Bp @ Bv.T).tolist()
        self._Bbar[0, 0] = (q11 * w22 - q12 * w12) / det
        self._Bbar[0, 1] = (q12 * w11 - q11 * w12) / det
        self._Bbar[1, 0] = (q21 * w22 - q22 * w12) / det
        self._Bbar[1, 1] = (q22 * w11 - q21 * w12) / det
        (a, b), (_, c) = ((Bv * self._lam_inv) @ Bv.T).tolist()
        det = a * c - b * b
        if not det > 0.0:
            return False
        o11, o12, o22 = c / det, -b / det, a / det            # Ω
        z11 = math.sqrt(o11)
        z12 = o12 / z11
        z22 = math.sqrt(o22 - z12 * z12)
        Z = self._wZ[self.N]
        Z[0, 0], Z[0, 1], Z[1, 0], Z[1, 1] = z11, z12, 0.0, z22
        self._Om[0, 0], self._Om[0, 1], self._Om[1, 0], self._Om[1, 1] = o11, o12, o12, o22
        np.matmul(Bv.T * self._lam_inv[:, None], self._Om, out=self._Pd)
        return True

    def solve(self, e1: np.ndarray, e2: np.ndarray, U: np.ndarray) -> float:
        """Optimal U (Nm,) into ``U`` from e_1 = R_{k+1} − F x̂ and e_2 = K_R R_k + L x̂ (read only by the
        modified problem); returns sqrt(J*)."""
        N, m = self.N, self.m
        np.multiply(e1, self._qy, out=self._b1)
        if self.modified:
            np.matmul(e2.reshape(N, m), self._ZK.T, out=self._b2.reshape(N, self.r))
            np.multiply(e2.reshape(N, m), self._negV, out=self._b3.reshape(N, m))
        else:
            self._b2[:] = 0.0
        H = self._H
        np.matmul(self._S.T, self._S, out=H)
        np.matmul(self._S.T, self._b, out=self._g)
        HF = H.T
        _, info = lapack.dpotrf(HF, lower=1, clean=0, overwrite_a=1)   # lower: faster in OpenBLAS
        if info != 0:
            raise ControlError(f"MPC force-space normal equations not positive definite (dpotrf info {info})")
        Fv, _ = lapack.dpotrs(HF, self._g, lower=1)
        c = self._c
        if self.modified:
            np.matmul(self._Mbar, Fv, out=c.reshape(-1))
            c += e2.reshape(N, m)
            c *= self._wd_lam                                  # c̃
        f = Fv.reshape(N, self.r) - c @ self._Bv.T            # f_j − B_v c̃_j
        np.matmul(f, self._Pd.T, out=U.reshape(N, m))
        U += c.reshape(-1)
        self.sqrt_j = float(np.sqrt(max(float(self._b @ self._b) - float(self._g @ Fv), 0.0)))
        return self.sqrt_j


def _residuals(pred: Prediction, K_r: np.ndarray | None, x: np.ndarray, R: np.ndarray,
               e1: np.ndarray, e2: np.ndarray, tmp: np.ndarray) -> None:
    """e_1 = R_{k+1} − F x̂ (Np,) and, with ``K_r``, e_2 = K_R R_k + L x̂ (Nm,) into the buffers
    (``tmp`` (Nm,) scratch). RT-safe."""
    N = pred.N
    np.matmul(pred.F, x, out=e1)
    np.subtract(R[1:N + 1].reshape(-1), e1, out=e1)
    if K_r is not None:
        np.matmul(R[:N], K_r.T, out=e2.reshape(N, -1))
        np.matmul(pred.L, x, out=tmp)
        e2 += tmp


class StackedLeastSquares:
    """The ``qr`` solve (paper eqs. 39-41): Householder QR of the stacked [𝒜 | b].

    𝒜 is assembled from the Toeplitz matrices G, M of :class:`Prediction` (4N extra rows
    for the Q_ΔU term); kept as the paper's route and the independent reference of the
    structured solve. RT-safe after construction (LAPACK workspaces are the only temporaries).
    """

    def __init__(self, C: np.ndarray, m: int, N: int, q_yr: np.ndarray, q_u: np.ndarray,
                 q_du: np.ndarray | None, K_x: np.ndarray | None, K_r: np.ndarray | None) -> None:
        modified = q_du is not None
        self.pred = Prediction(C, m, N, K_x if modified else None)
        p = self.pred.p
        nu = N * m
        self.N, self.m, self.nu = N, m, nu
        self.K_r = K_r if modified else None
        self._qy = np.tile(q_yr, N)
        self._qd = np.tile(q_du, N) if q_du is not None else np.zeros(0)
        rows = N * p + (nu if modified else 0)
        self._S = np.empty((rows, nu))                        # [Q_YR G; Q_ΔU (I − M)]
        self._QG = self._S[:N * p]
        self._wG = np.zeros((N + 1, p, m))
        self._qy_blk = q_yr[:, None]
        if q_du is not None:
            self._D = self._S[N * p:]
            self._wD = np.zeros((N + 1, m, m))               # −Q_ΔU K_x A^j B, 0 (N−1), Q_ΔU (N)
            self._wD[N] = np.diag(q_du)
            self._nqd_blk = -q_du[:, None]
            self._d_idx = _toeplitz_index(N, m, m, 1, N - 1, diag=N)
        self._Aug = np.zeros((rows + nu, nu + 1), order="F")  # factored in place
        self._AugQ = np.zeros((nu, nu + 1), order="F")        # its Q_U rows: [Q_U 0]
        self._AugQ[np.arange(nu), np.arange(nu)] = np.tile(q_u, N)
        self._e1 = np.empty(N * p)
        self._e2 = np.empty(nu)
        self._tmp = np.empty(nu)
        self.factor = np.empty((nu, nu), order="F")           # R_1 of the last solve (R_1ᵀR_1 = 𝒜ᵀ𝒜)
        self.factor_lower = 0

    def build(self, A: np.ndarray, B: np.ndarray) -> None:
        """𝒜 for this cycle's (A, B). RT-safe."""
        pr, N = self.pred, self.N
        pr.update(A, B, gather=False)
        np.multiply(pr.blocks_G, self._qy_blk, out=self._wG)
        np.take(self._wG.reshape(-1), pr.g_index, out=self._QG.reshape(-1), mode="clip")
        if self.K_r is not None:                              # Q_ΔU (I − M)
            np.multiply(pr.blocks_M[:N - 1], self._nqd_blk, out=self._wD[:N - 1])
            np.take(self._wD.reshape(-1), self._d_idx, out=self._D.reshape(-1), mode="clip")

    def solve(self, x: np.ndarray, R: np.ndarray, U: np.ndarray) -> float:
        """Optimal U (Nm,) into ``U``; returns sqrt(J*) = |c_z|. RT-safe."""
        rows, nu = self._S.shape
        N, p = self.N, self.pred.p
        _residuals(self.pred, self.K_r, x, R, self._e1, self._e2, self._tmp)
        Aug = self._Aug
        Aug[:rows, :nu] = self._S
        np.multiply(self._e1, self._qy, out=Aug[:N * p, nu])  # b = [Q_YR e_1; Q_ΔU e_2]
        if self.K_r is not None:
            np.multiply(self._e2, self._qd, out=Aug[N * p:rows, nu])
        Aug[rows:] = self._AugQ                               # the last factorisation overwrote them
        qr, _, _, info = lapack.dgeqrf(Aug, overwrite_a=1)    # qr is Aug (F-ordered): no copy
        if info != 0:
            raise ControlError(f"MPC QR failed (dgeqrf info {info})")
        R1 = qr[:nu, :nu]
        Ux, info = lapack.dtrtrs(R1, qr[:nu, nu], lower=0)
        if info != 0:
            raise ControlError(f"MPC triangular factor singular (dtrtrs info {info})")
        U[:] = Ux
        np.copyto(self.factor, R1)                            # row signs irrelevant for RᵀR
        return abs(float(qr[nu, nu]))


class MpcProblem:
    """The (modified) MPC problem of one cycle and its exact unconstrained solve.

    ``q_yr`` (p,), ``q_u`` (m,), ``q_du`` (m,) or None: diagonals of the square-root weights.
    ``K_x`` (m,n), ``K_r`` (m,p): the H_a reference law (required when ``q_du`` is given).
    ``solver``: "riccati" (:class:`~rtctrl.control.riccati.RiccatiProblem`), "cholesky"
    (:class:`~rtctrl.control.condensed.CondensedProblem`), "qr"
    (:class:`StackedLeastSquares`) or "reduced" (:class:`ForceSpaceSolver`, falling back to
    cholesky). ``keep_hessian``: :meth:`qp_data` is used (the horizon-wide torque box).
    :meth:`build` then :meth:`solve` each cycle; both RT-safe (preallocated arrays; LAPACK
    workspaces are the only temporaries), and so are :meth:`first_move_hessian` and
    :meth:`qp_data` after them.
    """

    def __init__(self, C: np.ndarray, n_u: int, N: int, q_yr: Sequence[float], q_u: Sequence[float],
                 q_du: Sequence[float] | None = None,
                 K_x: np.ndarray | None = None, K_r: np.ndarray | None = None,
                 solver: str = "riccati", keep_hessian: bool = False) -> None:
        if solver not in SOLVERS:
            raise ControlError(f"unknown MPC solver {solver!r} (known: {', '.join(SOLVERS)})")
        C, p, n, modified = problem_shape(C, N, q_du, K_x, K_r)
        self.C = np.array(C)                                  # a copy: the caller's C may change
        m = n_u
        self.n, self.m, self.p, self.N, self.nu = n, m, p, N, N * m
        self.solver = solver
        self.modified = modified
        self.q_yr = np.array(q_yr, dtype=float)
        self.q_u = np.array(q_u, dtype=float)
        self.q_du = np.array(q_du, dtype=float) if modified else np.zeros(m)
        self.K_x = None if K_x is None else np.array(K_x, dtype=float).reshape(m, n)
        self.K_r = None if K_r is None else np.array(K_r, dtype=float).reshape(m, p)
        qd = self.q_du if modified else None
        self._ne = CondensedProblem(self.C, m, N, self.q_yr, self.q_u, qd, self.K_x, self.K_r, keep_hessian)
        self._qr = (StackedLeastSquares(self.C, m, N, self.q_yr, self.q_u, qd, self.K_x, self.K_r)
                    if solver == "qr" else None)
        self._red = (ForceSpaceSolver(self.C, m, N, self.q_yr, self.q_u, qd, self.K_x) if solver == "reduced"
                     else None)
        self._ric = (RiccatiProblem(self.C, m, N, self.q_yr, self.q_u, qd, self.K_x, self.K_r)
                     if solver == "riccati" else None)
        self._red_ok = False
        self._ne_built = False                                # H of this cycle factored
        self._ne_grad = False                                 # g of this cycle formed
        self._A = np.zeros((n, n))
        self._B = np.zeros((n, m))
        self._x = np.empty(n)
        self._R = np.empty((N + 1, p))
        self._e1 = np.empty(N * p)
        self._e2 = np.empty(self.nu)
        self.U = np.zeros(self.nu)
        self._E = np.zeros((self.nu, m))
        self._E[np.arange(m), np.arange(m)] = 1.0
        self.sqrt_j = 0.0

    @property
    def model(self) -> tuple[np.ndarray, np.ndarray]:
        """The problem's own (A (n, n), B (n, m)) of the last :meth:`build`: a caller that evaluates the
        model into them (the MPC controller) makes its build a no-op copy and keeps them current when
        it solves without :meth:`build` (:mod:`rtctrl.control.cycle`, which sets :attr:`U` and
        :attr:`sqrt_j`; :meth:`qp_data` is for ``limits = horizon``, where that cycle never runs)."""
        return self._A, self._B

    @property
    def riccati(self) -> RiccatiProblem | None:
        """The ``riccati`` solver's problem (None with another solver)."""
        return self._ric

    def build(self, A: np.ndarray, B: np.ndarray) -> None:
        """Prediction matrices (and, for cholesky, the factored H) for this cycle's (A_k, B_k). RT-safe."""
        self._A[...] = A                                      # not np.copyto: half its cost on small arrays
        self._B[...] = B
        self._ne_built = self._ne_grad = False
        if self._ric is not None:                             # all of it in solve(): one kernel
            return
        if self._qr is not None:
            self._qr.build(A, B)
            return
        if self._red is not None:
            self._red_ok = self._red.build(A, B)
            if self._red_ok:
                return
        self._ne.build(A, B)
        self._ne_built = True

    def solve(self, x: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, float]:
        """Minimise J for state x̂_k (n,) and reference window R (N+1, p) = r_k..r_{k+N}.

        Returns (U (Nm,) — a view reused next call, sqrt(J*)). RT-safe.
        """
        if self._ne_built:
            self.sqrt_j = self._ne.solve(x, R, self.U)
            self._ne_grad = True
            return self.U, self.sqrt_j
        self._x[...] = x                                      # for qp_data()
        self._R[...] = R
        if self._ric is not None:                             # C-contiguous copies: the kernel's layout
            self.sqrt_j = self._ric.solve(self._A, self._B, self._x, self._R, self.U)
            return self.U, self.sqrt_j
        if self._qr is not None:
            self.sqrt_j = self._qr.solve(x, R, self.U)
            return self.U, self.sqrt_j
        red = self._red
        assert red is not None and self._red_ok
        _residuals(red.pred, self.K_r if self.modified else None, x, R, self._e1, self._e2,
                   self.U)                                    # U as scratch: the solve overwrites it
        self.sqrt_j = red.solve(self._e1, self._e2, self.U)
        return self.U, self.sqrt_j

    def solved(self, J: float) -> tuple[np.ndarray, float]:
        """:meth:`solve`'s result for a plan the compiled cycle solved into :attr:`U` with the
        ``riccati`` kernel (J* = ``J``; :mod:`rtctrl.control.cycle`), raising as :meth:`solve`. RT-safe."""
        self.sqrt_j = sqrt_cost(J)
        return self.U, self.sqrt_j

    def _condensed(self) -> CondensedProblem:
        """The structured problem of this cycle, built and its gradient formed (after a :meth:`solve`)."""
        if not self._ne_built:
            self._ne.build(self._A, self._B)
            self._ne_built = True
        if not self._ne_grad:
            self._ne.gradient(self._x, self._R)
            self._ne_grad = True
        return self._ne

    def qp_data(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(H (Nm,Nm), g (Nm,), bᵀb) of the last :meth:`solve`: J(U) = UᵀHU − 2gᵀU + bᵀb.

        Needs ``keep_hessian``. Views reused next cycle. RT-safe.
        """
        if not self._ne.keep_hessian:
            raise ControlError("qp_data() needs MpcProblem(keep_hessian=True)")
        ne = self._condensed()
        return ne.H, ne.g, ne.bb

    def first_move_hessian(self) -> np.ndarray:
        """W⁻¹ (m, m): Hessian of J in the first move after eliminating the others. RT-safe.

        Uses the factor of the last :meth:`solve` (Cholesky or QR R_1, both R with RᵀR = 𝒜ᵀ𝒜;
        riccati: H_uu of its first step, the same matrix, computed by the recursion).
        """
        if self._ric is not None:
            return self._ric.first_hessian
        src: StackedLeastSquares | CondensedProblem = self._qr if self._qr is not None else self._condensed()
        Z, _ = lapack.dpotrs(src.factor, self._E, lower=src.factor_lower)
        return np.linalg.inv(Z[:self.m])

    def cost(self, x: np.ndarray, R: np.ndarray, U: np.ndarray) -> float:
        """J(U) evaluated directly from eq. (31) by simulating the prediction step by step.

        Independent of the stacked matrices (a check; not RT-safe). Needs the (A, B) of the
        last :meth:`build` and, for the modified problem, K_x and K_r.
        """
        A, B, C = self._A, self._B, self.C
        m, N = self.m, self.N
        xj = np.array(x, dtype=float)
        J = 0.0
        for j in range(N):
            u = U[j * m:(j + 1) * m]
            if self.modified:
                assert self.K_x is not None and self.K_r is not None
                u_ha = self.K_x @ xj + self.K_r @ R[j]
                J += float(np.sum((self.q_du * (u - u_ha)) ** 2))
            J += float(np.sum((self.q_u * u) ** 2))
            xj = A @ xj + B @ u
            J += float(np.sum((self.q_yr * (C @ xj - R[j + 1])) ** 2))
        return J


def box_qp(S: np.ndarray, u_star: np.ndarray, lb: np.ndarray, ub: np.ndarray,
           max_iter: int) -> tuple[np.ndarray, bool]:
    """min ½(u − u*)ᵀ S (u − u*) s.t. lb <= u <= ub, S (m,m) SPD, m small. RT-safe.

    Primal-dual active-set method (Hintermüller-Ito-Kunisch) with the multiplier scaled by
    diag(S): each iteration fixes the predicted active bounds, solves for the free variables
    and updates the sets from λ = S(u* − u); exact once the sets repeat. Returns (u, ok):
    ok = the KKT conditions hold (bounds, λ >= 0 at the upper, <= 0 at the lower, 0 free);
    on a budget overrun ok is False and u is the last iterate clipped to the box.
    """
    m = u_star.shape[0]
    d = np.diag(S)
    up = u_star > ub
    lo = u_star < lb
    u = np.empty(m)
    tol = 1e-12 * (1.0 + float(np.max(np.abs(ub - lb))))
    for _ in range(max_iter):
        free = ~(up | lo)
        u[up] = ub[up]
        u[lo] = lb[lo]
        act = ~free
        if free.any():
            rhs = S[free] @ u_star - S[np.ix_(free, act)] @ u[act]
            u[free] = np.linalg.solve(S[np.ix_(free, free)], rhs)
        lam = S @ (u_star - u)                                # = −∇ at u
        t = u + lam / d
        up_new = t > ub
        lo_new = t < lb
        if np.array_equal(up_new, up) and np.array_equal(lo_new, lo):
            ok = (bool(np.all(u >= lb - tol)) and bool(np.all(u <= ub + tol))
                  and bool(np.all(lam[up] >= -tol * d[up])) and bool(np.all(lam[lo] <= tol * d[lo])))
            return np.clip(u, lb, ub), ok
        up, lo = up_new, lo_new
    return np.clip(u, lb, ub), False
