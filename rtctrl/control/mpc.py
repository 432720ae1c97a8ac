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

Three exact solves of min J (``controller.solver``; the same U to ~1e-14, tests ask 1e-9):

* ``qr`` (paper eq. 41): Householder QR of the augmented [𝒜 | b] (LAPACK dgeqrf) gives
  [R_1 c_1; 0 c_z]: U = R_1⁻¹ c_1 and sqrt(J) = |c_z|, the loss of the paper's diagram.
* ``cholesky`` (default): the structured normal equations 𝒜ᵀ𝒜 U = 𝒜ᵀb. The weighted
  blocks are gathered straight into S = [Q_YR G; Q_ΔU (I − M)] (no 𝒜 assembly, the Q_U rows
  only add Q_U² to the diagonal), one GEMM SᵀS, Cholesky (dpotrf/dpotrs); J = bᵀb − (𝒜ᵀb)ᵀU.
  With N = 20 at 2 ms: build + solve ≈ 90 µs against ≈ 160 µs for the QR.
* ``reduced`` (exact for mechanical models; as fast as cholesky at N = 20, ~5x at N = 40): the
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

Torque limits act on the first move u_k only (the later moves are re-planned each cycle):
with W = (𝒜ᵀ𝒜)⁻¹ restricted to the first m×m block, eliminating the later moves gives
J(u_k) = J* + (u_k − u_k*)ᵀ W⁻¹ (u_k − u_k*) exactly, a 4-variable box QP solved by a
primal-dual active-set method (:func:`box_qp`); see :mod:`rtctrl.control.torque_limits`.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.linalg import lapack

from rtctrl.errors import ControlError

SOLVERS = ("cholesky", "qr", "reduced")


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
        P[1] = A
        s = 1
        while s < N:                                          # P[s+1..2s] = P[1..s] @ A^s
            hi = min(2 * s, N)
            np.matmul(P[1:hi - s + 1], P[s], out=P[s + 1:hi + 1])
            s = hi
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

    def __init__(self, C: np.ndarray, m: int, N: int, q_yr: Sequence[float], q_u: Sequence[float],
                 q_du: Sequence[float] | None, K_x: np.ndarray | None) -> None:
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
        _, info = lapack.dpotrf(HF, lower=0, clean=0, overwrite_a=1)
        if info != 0:
            raise ControlError(f"MPC force-space normal equations not positive definite (dpotrf info {info})")
        Fv, _ = lapack.dpotrs(HF, self._g, lower=0)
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


class MpcProblem:
    """The (modified) MPC problem of one cycle and its exact unconstrained solve.

    ``q_yr`` (p,), ``q_u`` (m,), ``q_du`` (m,) or None: diagonals of the square-root weights.
    ``K_x`` (m,n), ``K_r`` (m,p): the H_a reference law (required when ``q_du`` is given).
    ``solver``: "cholesky", "qr" or "reduced". :meth:`build` then :meth:`solve` each cycle (RT-safe:
    preallocated arrays; LAPACK workspaces are the only temporaries).
    """

    def __init__(self, C: np.ndarray, n_u: int, N: int, q_yr: Sequence[float], q_u: Sequence[float],
                 q_du: Sequence[float] | None = None,
                 K_x: np.ndarray | None = None, K_r: np.ndarray | None = None,
                 solver: str = "cholesky") -> None:
        if solver not in SOLVERS:
            raise ControlError(f"unknown MPC solver {solver!r} (known: {', '.join(SOLVERS)})")
        modified = q_du is not None
        if modified and (K_x is None or K_r is None):
            raise ControlError("modified MPC needs the reference law gains K_x and K_r")
        self.pred = Prediction(C, n_u, N, K_x if modified else None)
        n, m, p = self.pred.n, n_u, self.pred.p
        self._red = (ForceSpaceSolver(C, n_u, N, q_yr, q_u, q_du, K_x) if solver == "reduced"
                     else None)
        self._red_ok = False
        self._A = np.empty((n, n))
        self.n, self.m, self.p, self.N = n, m, p, N
        self.solver = solver
        self.modified = modified
        nu = N * m
        self.nu = nu
        self._qy = np.tile(np.asarray(q_yr, dtype=float), N)        # (Np,) diag of Q_YR
        self._qu2 = np.tile(np.asarray(q_u, dtype=float) ** 2, N)   # (Nm,)
        self._qd = np.tile(np.asarray(q_du, dtype=float), N) if modified else np.zeros(nu)   # (Nm,) diag of Q_ΔU
        self.K_r = None if K_r is None else np.array(K_r, dtype=float).reshape(m, p)
        rows = N * p + (nu if modified else 0)
        self._S = np.empty((rows, nu))                        # [Q_YR G; Q_ΔU (I − M)]
        self._b = np.empty(rows)                              # [b_1; b_2]
        self._QG = self._S[:N * p]                            # views
        self._b1 = self._b[:N * p]
        self._H = np.empty((nu, nu))
        self._Hdiag = self._H.reshape(-1)[::nu + 1]
        self._g = np.empty(nu)
        self.U = np.zeros(nu)
        self._diag = np.arange(nu)
        # weighted blocks gathered straight into S: Q_YR·(C A^j B), and for Q_ΔU (I − M) the
        # blocks −Q_ΔU·(K_x A^j B) below the diagonal, Q_ΔU on it (block N), zero above (N−1)
        self._wG = np.zeros((N + 1, p, m))
        self._qy_blk = np.asarray(q_yr, dtype=float)[:, None]
        if modified:
            self._D = self._S[N * p:]
            self._b2 = self._b[N * p:]
            self._tmp = np.empty(nu)
            self._wD = np.zeros((N + 1, m, m))
            self._wD[N] = np.diag(np.asarray(q_du, dtype=float))
            self._nqd_blk = -np.asarray(q_du, dtype=float)[:, None]
            self._d_idx = _toeplitz_index(N, m, m, 1, N - 1, diag=N)
        if solver == "qr":
            self._Aug = np.zeros((rows + nu, nu + 1), order="F")        # factored in place
            self._AugQ = np.zeros((nu, nu + 1), order="F")               # its Q_U rows: [Q_U 0]
            self._AugQ[self._diag, self._diag] = np.sqrt(self._qu2)
        self._B = np.empty((n, m))
        self._e1 = np.empty(N * p)                             # R_{k+1} − F x̂
        self._e2 = np.empty(nu)                                # K_R R_k + L x̂ (modified problem only)
        self._E = np.zeros((nu, m))
        self._E[np.arange(m), np.arange(m)] = 1.0
        self._factored = False
        self._full_built = False
        self.sqrt_j = 0.0

    def build(self, A: np.ndarray, B: np.ndarray) -> None:
        """Prediction matrices for this cycle's (A_k, B_k). RT-safe."""
        np.copyto(self._A, A)
        np.copyto(self._B, B)
        self._factored = False
        if self._red is not None:
            self._red_ok = self._red.build(A, B)
            if self._red_ok:
                self._full_built = False
                return
        self._build_full()

    def _build_full(self) -> None:
        pr = self.pred
        pr.update(self._A, self._B, gather=False)
        np.multiply(pr.blocks_G, self._qy_blk, out=self._wG)
        np.take(self._wG.reshape(-1), pr.g_index, out=self._QG.reshape(-1), mode="clip")
        if self.modified:                                     # Q_ΔU (I − M)
            np.multiply(pr.blocks_M[:self.N - 1], self._nqd_blk, out=self._wD[:self.N - 1])
            np.take(self._wD.reshape(-1), self._d_idx, out=self._D.reshape(-1), mode="clip")
        self._full_built = True

    def solve(self, x: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, float]:
        """Minimise J for state x̂_k (n,) and reference window R (N+1, p) = r_k..r_{k+N}.

        Returns (U (Nm,) — a view reused next call, sqrt(J*)). RT-safe.
        """
        N = self.N
        red = self._red if self._red_ok else None
        pf = red.pred if red is not None else self.pred       # F, L do not depend on B
        np.matmul(pf.F, x, out=self._e1)
        np.subtract(R[1:N + 1].reshape(-1), self._e1, out=self._e1)
        if self.modified:
            e2, K_r = self._e2, self.K_r
            if K_r is None:  # cannot happen: __init__ refuses a modified problem without K_r
                raise ControlError("modified MPC needs the reference law gain K_r")
            np.matmul(R[:N], K_r.T, out=e2.reshape(N, self.m))
            np.matmul(pf.L, x, out=self._tmp)
            e2 += self._tmp
        if red is not None:
            self.sqrt_j = red.solve(self._e1, self._e2, self.U)
            return self.U, self.sqrt_j
        self._full_rhs()
        if self.solver == "qr":
            self._solve_qr()
        else:
            self._solve_cholesky()
        return self.U, self.sqrt_j

    def _full_rhs(self) -> None:
        np.multiply(self._e1, self._qy, out=self._b1)         # Q_YR (R_{k+1} − F x̂)
        if self.modified:
            np.multiply(self._e2, self._qd, out=self._b2)     # Q_ΔU (K_R R_k + L x̂)

    def _solve_cholesky(self) -> None:
        H = self._H
        np.matmul(self._S.T, self._S, out=H)                  # 𝒜ᵀ𝒜 without the Q_U rows
        np.matmul(self._S.T, self._b, out=self._g)
        self._Hdiag += self._qu2                              # strided view of diag(H)
        HF = H.T                                              # symmetric: F-ordered view, in place
        _, info = lapack.dpotrf(HF, lower=0, clean=0, overwrite_a=1)
        if info != 0:
            raise ControlError(f"MPC normal equations not positive definite (dpotrf info {info})")
        U, info = lapack.dpotrs(HF, self._g, lower=0)
        self.U[:] = U
        self._factor = HF
        self._factored = True
        bb = float(self._b @ self._b)
        self.sqrt_j = float(np.sqrt(max(bb - float(self._g @ self.U), 0.0)))

    def _solve_qr(self) -> None:
        rows, nu = self._S.shape
        Aug = self._Aug
        Aug[:rows, :nu] = self._S
        Aug[:rows, nu] = self._b
        Aug[rows:] = self._AugQ                               # the last factorisation overwrote them
        qr, _, _, info = lapack.dgeqrf(Aug, overwrite_a=1)    # qr is Aug (F-ordered): no copy
        if info != 0:
            raise ControlError(f"MPC QR failed (dgeqrf info {info})")
        R1 = qr[:nu, :nu]
        U, info = lapack.dtrtrs(R1, qr[:nu, nu], lower=0)
        if info != 0:
            raise ControlError(f"MPC triangular factor singular (dtrtrs info {info})")
        self.U[:] = U
        self._factor = R1                                     # R1ᵀR1 = 𝒜ᵀ𝒜 (row signs irrelevant)
        self._factored = True
        self.sqrt_j = abs(float(qr[nu, nu]))

    def first_move_hessian(self) -> np.ndarray:
        """W⁻¹ (m, m): Hessian of J in the first move after eliminating the others. RT-safe.

        Uses the factor of the last :meth:`solve` (Cholesky or QR R_1, both R with RᵀR = 𝒜ᵀ𝒜).
        """
        if not self._factored:
            if not self._red_ok:
                raise ControlError("first_move_hessian() needs a solve() first")
            if not self._full_built:                          # reduced solve: factor the full problem
                self._build_full()
            self._full_rhs()
            self._solve_cholesky()
        Z, _ = lapack.dpotrs(self._factor, self._E, lower=0)
        return np.linalg.inv(Z[:self.m])

    def cost(self, x: np.ndarray, R: np.ndarray, U: np.ndarray) -> float:
        """J(U) evaluated directly from eq. (31) by simulating the prediction step by step.

        Independent of the stacked matrices (a check; not RT-safe). Needs the (A, B) of the
        last :meth:`build` and, for the modified problem, K_x and K_r.
        """
        A, B = self._A, self._B
        m, N = self.m, self.N
        qy, qu = self._qy[:self.p], np.sqrt(self._qu2[:m])
        xj = np.array(x, dtype=float)
        J = 0.0
        for j in range(N):
            u = U[j * m:(j + 1) * m]
            if self.modified:
                u_ha = self.pred.K_x @ xj + self.K_r @ R[j]
                J += float(np.sum((self._qd[:m] * (u - u_ha)) ** 2))
            J += float(np.sum((qu * u) ** 2))
            xj = A @ xj + B @ u
            J += float(np.sum((qy * (self.pred.C @ xj - R[j + 1])) ** 2))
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
