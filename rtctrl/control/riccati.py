"""The ``riccati`` solve of :class:`~rtctrl.control.mpc.MpcProblem`: one compiled kernel per cycle.

Same problem as :mod:`rtctrl.control.mpc` / :mod:`rtctrl.control.condensed` (their notation).
J is a sum of per-step outputs of one linear system (condensed docstring); written in the
state x_j = x̂_{k+j} and move u_j of step j = 0..N−1::

    z_j = E x_j + F u_j − e_j,        x_{j+1} = A x_j + B u_j,      J = Σ_j ||z_j||²

    E = [Q_YR C A; −Q_ΔU K_x; 0],  F = [Q_YR C B; Q_ΔU; Q_U],  e_j = [Q_YR r_{k+j+1}; Q_ΔU K_r r_{k+j}; 0]

(Q_ΔU = 0, K_x = 0, K_r = 0: conventional MPC). Dynamic programming over the horizon gives
the same minimiser as the normal equations of the whole horizon, with the cost-to-go
V_j(x) = xᵀP_j x − 2 q_jᵀx + c_j, V_N = 0, and for j = N−1..0::

    H_uu = FᵀF + BᵀP B,   H_ux = FᵀE + BᵀP A,   h_u = Fᵀe_j + Bᵀq       (P, q = P_{j+1}, q_{j+1})
    K_j = −H_uu⁻¹ H_ux,   k_j = H_uu⁻¹ h_u                               (u_j = K_j x_j + k_j)
    P_j = EᵀE + AᵀP A + H_uxᵀ K_j,   q_j = Eᵀe_j + Aᵀq + K_jᵀ h_u

then the forward pass u_j = K_j x_j + k_j from x_0 = x̂_k gives U and J* = Σ ||z_j||² (summed
directly: no cancellation). H_uu of step 0 is the Hessian of J in the first move with the
later moves eliminated, W⁻¹ of the first-move box (mpc docstring), exactly. Cost O(N (n + m)³)
instead of O((Nm)³): ~12 k multiply-adds at N = 20, n = m = 4, against ~90 k for the Cholesky
factor of the (80, 80) H alone.

Why compiled: in numpy every one of these small products is one call (~1-3 µs of Python and
dispatch each, ~15 per step); as numpy kernels the recursion would cost more than the
condensed solve. The whole cycle (backward pass, forward pass, J) is one numba function
(``njit(cache=True)``); numba is imported, and the kernel compiled or loaded from its on-disk
cache, when the first :class:`RiccatiProblem` is made (before the first cycle, see
:func:`kernel` for the cache directory and the measured cost).
"""
from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike

from rtctrl.control.condensed import problem_shape
from rtctrl.errors import ControlError
from rtctrl.jit import compiled


#: the sizes of this robot's MPC problem: states [p; v], drives, tool outputs (:func:`riccati_robot`)
ROBOT_SIZES = (4, 4, 2)


def riccati_kernel(A: np.ndarray, B: np.ndarray, x: np.ndarray, R: np.ndarray, Wy: np.ndarray,
                   qy: np.ndarray, qd: np.ndarray, qu: np.ndarray, Kx: np.ndarray, Kr: np.ndarray,
                   wk: np.ndarray, U: np.ndarray, Huu0: np.ndarray) -> float:
    """The kernel (module docstring) for any sizes n, m, p (read from A, B, Wy): :func:`riccati_steps`.
    Compiled by :func:`kernel`."""
    return riccati_steps(A.shape[0], B.shape[1], Wy.shape[0], A, B, x, R, Wy, qy, qd, qu, Kx, Kr, wk, U, Huu0)


def riccati_robot(A: np.ndarray, B: np.ndarray, x: np.ndarray, R: np.ndarray, Wy: np.ndarray,
                  qy: np.ndarray, qd: np.ndarray, qu: np.ndarray, Kx: np.ndarray, Kr: np.ndarray,
                  wk: np.ndarray, U: np.ndarray, Huu0: np.ndarray) -> float:
    """:func:`riccati_kernel` for the robot's sizes (:data:`ROBOT_SIZES`) as constants: compiled, the
    small loops have constant trip counts, which LLVM unrolls (0.7x the time of the general
    kernel at N = 20 on this host; the same operations in the same order, so bitwise its
    results: tested). ValueError for arrays of other sizes (:func:`riccati_steps`)."""
    n, m, p = ROBOT_SIZES
    return riccati_steps(n, m, p, A, B, x, R, Wy, qy, qd, qu, Kx, Kr, wk, U, Huu0)


def riccati_steps(n: int, m: int, p: int, A: np.ndarray, B: np.ndarray, x: np.ndarray, R: np.ndarray,
                  Wy: np.ndarray, qy: np.ndarray, qd: np.ndarray, qu: np.ndarray, Kx: np.ndarray,
                  Kr: np.ndarray, wk: np.ndarray, U: np.ndarray, Huu0: np.ndarray) -> float:
    """The recursion of n states, m moves and p outputs: U (N·m,) and H_uu of step 0 (m, m) into
    the outputs; returns J* (< 0: H_uu not positive definite). ``Wy`` = diag(q_yr) C (p, n); ``wk``
    scratch of :func:`work_size` floats.

    Stacked form (few loop nests: fast to compile): Φ = [A B] (n, n+m), Ψ = [E F] (ρ, n+m); per
    step H = ΨᵀΨ + ΦᵀP Φ = [[H_xx, H_uxᵀ], [H_ux, H_uu]] and h = Ψᵀe_j + Φᵀq = [h_x; h_u].
    ValueError where an array is not of these sizes (compiled without bounds checks: it must
    not index past an array).
    """
    N = R.shape[0] - 1
    if (A.shape[0] != n or A.shape[1] != n or B.shape[0] != n or B.shape[1] != m or x.shape[0] != n
            or R.shape[1] != p or Wy.shape[0] != p or Wy.shape[1] != n or qy.shape[0] != p or qd.shape[0] != m
            or qu.shape[0] != m or Kx.shape[0] != m or Kx.shape[1] != n or Kr.shape[0] != m or Kr.shape[1] != p
            or wk.shape[0] < work_size(n, m, p, N) or U.shape[0] != N * m or Huu0.shape[0] != m
            or Huu0.shape[1] != m):
        raise ValueError("riccati: arrays of mismatched sizes (A, B (n, n), (n, m); x (n,); R (N+1, p); Wy (p, n); "
                         "qy (p,); qd, qu (m,); Kx (m, n); Kr (m, p); wk >= work_size; U (N m,); Huu0 (m, m))")
    nm = n + m
    rho = p + 2 * m
    o = 0
    Phi = wk[o:o + n * nm].reshape((n, nm))
    o += n * nm
    Psi = wk[o:o + rho * nm].reshape((rho, nm))
    o += rho * nm
    e = wk[o:o + N * rho].reshape((N, rho))
    o += N * rho
    G0 = wk[o:o + nm * nm].reshape((nm, nm))
    o += nm * nm
    H = wk[o:o + nm * nm].reshape((nm, nm))
    o += nm * nm
    PPhi = wk[o:o + n * nm].reshape((n, nm))
    o += n * nm
    K = wk[o:o + N * m * nm].reshape((N, m, nm))             # [K_j | k_j] (m, n+1), padded to n+m
    o += N * m * nm
    P = wk[o:o + n * n].reshape((n, n))
    o += n * n
    q = wk[o:o + n]
    o += n
    h = wk[o:o + nm]
    o += nm
    w = wk[o:o + nm]                                          # [x_j; u_j]
    o += nm
    z = wk[o:o + m]
    # Φ, Ψ (the per-step output map, module docstring) and e_j
    Psi[:] = 0.0
    for c in range(nm):
        for i in range(n):
            Phi[i, c] = A[i, c] if c < n else B[i, c - n]
        for r in range(p):
            s = 0.0
            for i in range(n):
                s += Wy[r, i] * Phi[i, c]
            Psi[r, c] = s
    for a in range(m):
        for c in range(n):
            Psi[p + a, c] = -qd[a] * Kx[a, c]
        Psi[p + a, n + a] = qd[a]
        Psi[p + m + a, n + a] = qu[a]
    for j in range(N):
        for r in range(p):
            e[j, r] = qy[r] * R[j + 1, r]
        for a in range(m):
            s = 0.0
            for r in range(p):
                s += Kr[a, r] * R[j, r]
            e[j, p + a] = qd[a] * s
            e[j, p + m + a] = 0.0
    for c in range(nm):                                       # G0 = ΨᵀΨ (the same every step)
        for d in range(nm):
            s = 0.0
            for r in range(rho):
                s += Psi[r, c] * Psi[r, d]
            G0[c, d] = s
    # backward pass, V_N = 0
    P[:] = 0.0
    q[:] = 0.0
    for j in range(N - 1, -1, -1):
        for i in range(n):                                    # PΦ
            for c in range(nm):
                s = 0.0
                for t in range(n):
                    s += P[i, t] * Phi[t, c]
                PPhi[i, c] = s
        for c in range(nm):                                   # H = G0 + ΦᵀPΦ (symmetric), h = Ψᵀe_j + Φᵀq
            for d in range(c, nm):
                s = G0[c, d]
                for i in range(n):
                    s += Phi[i, c] * PPhi[i, d]
                H[c, d] = s
                H[d, c] = s
            s = 0.0
            for r in range(rho):
                s += Psi[r, c] * e[j, r]
            for i in range(n):
                s += Phi[i, c] * q[i]
            h[c] = s
        if j == 0:
            for a in range(m):
                for b in range(m):
                    Huu0[a, b] = H[n + a, n + b]
        for a in range(m):                                    # H_uu = L Lᵀ in place (its lower triangle)
            s = H[n + a, n + a]
            for b in range(a):
                s -= H[n + a, n + b] * H[n + a, n + b]
            if not s > 0.0:
                return -1.0
            s = np.sqrt(s)
            H[n + a, n + a] = s
            for r in range(a + 1, m):
                t2 = H[n + r, n + a]
                for b in range(a):
                    t2 -= H[n + r, n + b] * H[n + a, n + b]
                H[n + r, n + a] = t2 / s
        for c in range(n + 1):                                # [K_j | k_j] = H_uu⁻¹ [−H_ux | h_u]
            for a in range(m):
                s = -H[n + a, c] if c < n else h[n + a]
                for b in range(a):
                    s -= H[n + a, n + b] * z[b]
                z[a] = s / H[n + a, n + a]
            for a in range(m - 1, -1, -1):
                s = z[a]
                for b in range(a + 1, m):
                    s -= H[n + b, n + a] * z[b]
                z[a] = s / H[n + a, n + a]
                K[j, a, c] = z[a]
        for c in range(n):                                    # P_j = H_xx + H_uxᵀK_j, q_j = h_x + K_jᵀh_u
            for d in range(c, n):
                s = H[c, d]
                for a in range(m):
                    s += 0.5 * (H[n + a, c] * K[j, a, d] + H[n + a, d] * K[j, a, c])
                P[c, d] = s
                P[d, c] = s
            s = h[c]
            for a in range(m):
                s += K[j, a, c] * h[n + a]
            q[c] = s
    # forward pass: U and J* = Σ ||Ψ [x_j; u_j] − e_j||²
    for i in range(n):
        w[i] = x[i]
    J = 0.0
    for j in range(N):
        for a in range(m):
            s = K[j, a, n]
            for c in range(n):
                s += K[j, a, c] * w[c]
            w[n + a] = s
            U[j * m + a] = s
        for r in range(rho):
            s = -e[j, r]
            for c in range(nm):
                s += Psi[r, c] * w[c]
            J += s * s
        for i in range(n):
            s = 0.0
            for c in range(nm):
                s += Phi[i, c] * w[c]
            h[i] = s
        for i in range(n):
            w[i] = h[i]
    return J


def work_size(n: int, m: int, p: int, N: int) -> int:
    """Floats of the kernel's scratch ``wk`` (the slices at the top of :func:`riccati_steps`)."""
    nm, rho = n + m, p + 2 * m
    return 2 * n * nm + rho * nm + N * rho + 2 * nm * nm + N * m * nm + n * n + n + 2 * nm + m


def kernel(sizes: tuple[int, int, int] = ROBOT_SIZES) -> Callable[..., float]:
    """The compiled kernel for problems of ``sizes`` (n, m, p): :func:`riccati_robot` for the robot's,
    else :func:`riccati_kernel` (:func:`rtctrl.jit.compiled`: numba ``njit(cache=True)``, its
    on-disk cache in :func:`rtctrl.jit.cache_dir`), made once per process; the first call compiles
    (cold cache) or loads the machine code (warm cache), its cost in ``rtctrl.jit.STARTUP`` under the
    kernel's name. Not RT."""
    n, m, p = sizes
    N = 2                                                     # one call: compile or load, then run
    fn = riccati_robot if tuple(sizes) == ROBOT_SIZES else riccati_kernel
    return compiled(fn, np.eye(n), np.eye(n, m), np.zeros(n), np.zeros((N + 1, p)), np.eye(p, n),
                    np.ones(p), np.ones(m), np.ones(m), np.zeros((m, n)), np.zeros((m, p)),
                    np.zeros(work_size(n, m, p, N)), np.zeros(N * m), np.zeros((m, m)),
                    calls=(riccati_steps, work_size))


class RiccatiProblem:
    """The ``riccati`` solve (module docstring) with its buffers; same arguments as
    :class:`~rtctrl.control.condensed.CondensedProblem` (without ``keep_hessian``).

    Construction compiles or loads the kernel (not RT); :meth:`solve` is RT-safe (one compiled
    call on preallocated arrays, no allocation, GIL released). The inputs must be C-contiguous
    float64 (the kernel is compiled for that layout; :class:`MpcProblem` passes its copies).
    """

    def __init__(self, C: np.ndarray, m: int, N: int, q_yr: ArrayLike, q_u: ArrayLike,
                 q_du: ArrayLike | None = None, K_x: np.ndarray | None = None,
                 K_r: np.ndarray | None = None) -> None:
        C, p, n, modified = problem_shape(C, N, q_du, K_x, K_r)
        self.n, self.m, self.p, self.N = n, m, p, N
        # C-contiguous float64 everywhere: the layout the kernel is compiled for (a Fortran-ordered
        # K_x would make numba compile a second version at the first solve, inside a cycle)
        contiguous = np.ascontiguousarray
        self._qy = contiguous(q_yr, dtype=float)
        self._Wy = contiguous(self._qy[:, None] * C)
        self._qu = contiguous(q_u, dtype=float)
        self._qd = contiguous(q_du, dtype=float) if modified else np.zeros(m)
        self._Kx = contiguous(np.asarray(K_x, dtype=np.float64).reshape(m, n)) if modified else np.zeros((m, n))
        self._Kr = contiguous(np.asarray(K_r, dtype=np.float64).reshape(m, p)) if modified else np.zeros((m, p))
        self._wk = np.zeros(work_size(n, m, p, N))
        #: H_uu of step 0 of the last solve: the first move's Hessian W⁻¹ (m, m)
        self.first_hessian = np.zeros((m, m))
        #: whether the problem has the robot's sizes (:func:`riccati_robot`, which the fused MPC cycle calls)
        self.robot_sized = (n, m, p) == ROBOT_SIZES
        self._fn = kernel((n, m, p))
        # one call with this problem's own buffers: any specialisation is made now, not in a cycle
        self._fn(np.eye(n), np.zeros((n, m)), np.zeros(n), np.zeros((N + 1, p)), self._Wy, self._qy, self._qd,
                 self._qu, self._Kx, self._Kr, self._wk, np.zeros(N * m), self.first_hessian)

    def kernel_arrays(self) -> tuple:
        """(Wy, qy, qd, qu, Kx, Kr, wk, first_hessian): the problem's arguments of :func:`riccati_kernel`
        after A, B, x, R (and before U), for a kernel that calls it (:mod:`rtctrl.control.cycle`)."""
        return self._Wy, self._qy, self._qd, self._qu, self._Kx, self._Kr, self._wk, self.first_hessian

    def solve(self, A: np.ndarray, B: np.ndarray, x: np.ndarray, R: np.ndarray, U: np.ndarray) -> float:
        """Optimum for (A (n,n), B (n,m)), x̂_k (n,), R (N+1, p) = r_k..r_{k+N} into U (Nm,);
        returns sqrt(J*). RT-safe."""
        return sqrt_cost(self._fn(A, B, x, R, self._Wy, self._qy, self._qd, self._qu, self._Kx, self._Kr, self._wk,
                                  U, self.first_hessian))


def sqrt_cost(J: float) -> float:
    """sqrt(J*) of the kernel's result ``J``; ControlError where it reports failure (J < 0). RT-safe."""
    if J < 0.0:                                               # NaN passes: the caller checks U, sqrt(J)
        raise ControlError("MPC Riccati recursion: H_uu not positive definite or not finite (a non-finite "
                           "model A, B, or q_u = 0 where B does not act on the outputs)")
    return math.sqrt(J)                                       # = float(np.sqrt(J)) (IEEE sqrt), NaN included
