"""Norms of discrete-time LTI systems: H2, H∞ and the a-anisotropic norm.

Every function takes either four arrays ``(A, B, C, D)`` or one
:class:`~rtctrl.aniso.statespace.StateSpace`; the system ``F ~ (A, B, C, D)``
maps m inputs to p outputs through n states and must be stable (ρ(A) < 1),
otherwise :class:`~rtctrl.aniso.statespace.UnstableSystemError` is raised.
None of these functions is real-time safe (they solve Riccati equations).

Definitions (``spec/anisotropic.md`` §1–§2, Vladimirov–Kurdyukov–Semyonov 1996,
Diamond et al. 2001)::

    ‖F‖₂²   = tr(C W_c Cᵀ + D Dᵀ),   W_c = A W_c Aᵀ + B Bᵀ
    ‖F‖∞    = max_ω σ_max(F(e^{iω}))
    |||F|||_a = sup { ‖F G‖₂ / ‖G‖₂ : Ā(G) <= a }       (a >= 0, nats per step)

with ‖F‖₂/√m = |||F|||₀ <= |||F|||_a <= ‖F‖∞ and |||F|||_a -> ‖F‖∞ as a -> ∞.
``m`` is always the number of inputs (disturbance channels).

The anisotropic norm is computed through the Riccati equation in
q ∈ [0, q_max), q_max = ‖F‖∞⁻²::

    R = AᵀRA + q CᵀC + Lᵀ Σ⁻¹ L,   Σ = (I − BᵀRB − q DᵀD)⁻¹ ≻ 0,
    L = Σ (BᵀRA + q DᵀC),          ρ(A + BL) < 1,

the worst-input Gramian S = (A+BL) S (A+BL)ᵀ + BΣBᵀ and, with M = BᵀRB + qDᵀD
and δ = tr(L S Lᵀ) + tr(Σ M) (cancellation-free forms of T − m),

    Ā(q) = ½ [ m·log1p(δ/m) + Σ_i log1p(−μ_i(M)) ],    N(q)² = δ / (q (m + δ)).

Then |||F|||_a = N(q_a) with Ā(q_a) = a (Brent's method).
"""
from __future__ import annotations

import functools
import math
import warnings
from dataclasses import dataclass
from typing import Callable, TypeVar

import numpy as np
import scipy.linalg as sla
from scipy.optimize import brentq, minimize_scalar

from rtctrl.errors import DesignError
from rtctrl.aniso.statespace import StateSpace, as_system, require_stable

#: Relative Riccati residual above which a solution is rejected (spec §7.4:
#: scipy returns non-solutions with residuals ~4e-7 just beyond q_max).
RICCATI_RTOL = 1e-8

_Ret = TypeVar("_Ret")


class AnisoPrecisionWarning(RuntimeWarning):
    """q_a is indistinguishable from q_max in double precision; the norm returned
    is N at the largest admissible q (within ~1e-5 of ‖F‖∞)."""


class RiccatiError(DesignError):
    """No admissible stabilising solution of the anisotropic Riccati equation at this q."""


# ------------------------------------------------------------------ small helpers
def single_blas_thread(fn: Callable[..., _Ret]) -> Callable[..., _Ret]:
    """Run ``fn`` with BLAS limited to one thread (restored afterwards).

    The matrices here are tiny: waking OpenBLAS worker threads costs ~1 ms per
    LAPACK call on a loaded 2-core machine, which made one aniso_norm 30x slower
    (measured: 20x20 triangular solve 1 ms multi-threaded vs 23 µs single).
    """
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=1, user_api="blas"):
            return fn(*args, **kwargs)
    return wrapper


def dlyap(A: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Symmetric solution X of ``X = A X Aᵀ + Q`` (A Schur)."""
    X = sla.solve_discrete_lyapunov(A, Q)
    return (X + X.T) / 2


def balanced(sys: StateSpace) -> StateSpace:
    """The same system after a diagonal similarity x = T x_b that balances A (LAPACK gebal).

    Every norm is invariant under it; it makes the Lyapunov / Riccati solves of
    badly scaled realisations (states in 1e-5 m next to O(1) controller states)
    well conditioned.
    """
    if sys.n == 0:
        return sys
    _, (t, _perm) = sla.matrix_balance(sys.A, permute=False, separate=True)
    t = np.asarray(t, float)
    return StateSpace((sys.A * t[None, :]) / t[:, None], sys.B / t[:, None], sys.C * t[None, :],
                      sys.D, dt=sys.dt)


def _split(A, B, C, D, extra):
    """Support both ``f(A, B, C, D, x)`` and ``f(sys, x)``."""
    if isinstance(A, StateSpace):
        if C is not None or D is not None:
            raise DesignError("pass either a StateSpace or the arrays (A, B, C, D), not both")
        return A, (B if extra is None else extra)
    return as_system(A, B, C, D), extra


def freqresp(sys: StateSpace, omega: float | np.ndarray) -> np.ndarray:
    """F(e^{iω}) for every ω in ``omega`` (rad/sample): complex array (len(ω), p, m)."""
    omega = np.atleast_1d(np.asarray(omega, dtype=float))
    A, B, C, D = sys.arrays()
    n = sys.n
    if n == 0:
        return np.broadcast_to(D.astype(complex), (omega.size,) + D.shape).copy()
    # Hessenberg form makes each solve O(n²)-ish and keeps it stable.
    H, Qh = sla.hessenberg(A, calc_q=True)
    Bh, Ch = Qh.T @ B, C @ Qh
    out = np.empty((omega.size, sys.p, sys.m), dtype=complex)
    eye = np.eye(n)
    for k, w in enumerate(omega):
        out[k] = Ch @ np.linalg.solve(np.exp(1j * w) * eye - H, Bh) + D
    return out


def sigma_max(sys: StateSpace, omega: float) -> float:
    """Largest singular value of F(e^{iω})."""
    return float(np.linalg.svd(freqresp(sys, omega)[0], compute_uv=False)[0])


# ------------------------------------------------------------------ H2
def h2_norm(A, B=None, C=None, D=None) -> float:
    """‖F‖₂ = sqrt(tr(C W_c Cᵀ + D Dᵀ)), W_c the controllability Gramian.

    In discrete time D contributes tr(DDᵀ) (the norm is finite with D ≠ 0).
    """
    sys = balanced(as_system(A, B, C, D))
    require_stable(sys.A)
    Wc = dlyap(sys.A, sys.B @ sys.B.T)
    val = np.trace(sys.C @ Wc @ sys.C.T) + np.sum(sys.D**2)
    return float(math.sqrt(max(val, 0.0)))


# ------------------------------------------------------------------ H∞ (level sets)
def _unit_circle_frequencies(sys: StateSpace, gamma: float, tol: float) -> np.ndarray:
    """Frequencies in [0, π] where some singular value of F(e^{iω}) equals γ.

    They are the unit-circle eigenvalues of the pencil M − zE with
    E = [[I,0,0],[0,−Aᵀ,0],[0,−Bᵀ,0]],
    M = [[A,0,B],[CᵀC,−I,CᵀD],[DᵀC,0,DᵀD−γ²I]].
    """
    A, B, C, D = sys.arrays()
    n, m = sys.n, sys.m
    Z = np.zeros
    M = np.block([[A, Z((n, n)), B],
                  [C.T @ C, -np.eye(n), C.T @ D],
                  [D.T @ C, Z((m, n)), D.T @ D - gamma**2 * np.eye(m)]])
    E = np.block([[np.eye(n), Z((n, n)), Z((n, m))],
                  [Z((n, n)), -A.T, Z((n, m))],
                  [Z((m, n)), -B.T, Z((m, m))]])
    z = sla.eigvals(M, E)
    z = z[np.isfinite(z)]
    on = z[np.abs(np.abs(z) - 1.0) < tol]
    return np.sort(np.abs(np.angle(on)))


def hinf_norm_peak(A, B=None, C=None, D=None, *, rtol: float = 1e-12,
                   max_iter: int = 60) -> tuple[float, float]:
    """(‖F‖∞, ω_peak) by the Boyd–Balakrishnan / Bruinsma–Steinbuch level-set method.

    The returned value is σ_max(F(e^{iω_peak})) (or ‖D‖, ≤ ‖F‖∞ by the maximum
    principle, if larger), a lower bound that the last level set
    γ = (1 + 2 rtol)·value certifies (no unit-circle eigenvalue) unless the
    iteration stagnated within rtol. Unit-circle eigenvalues are only test
    points, so they are accepted with a loose tolerance (near a sharp peak the
    two crossings nearly coincide and the computed eigenvalues leave the circle
    by ~1e-6); the peak found is then polished by a bounded scalar search, which
    can only raise the bound.
    """
    sys = balanced(as_system(A, B, C, D))
    require_stable(sys.A)
    if sys.n == 0:
        return float(np.linalg.norm(sys.D, 2)), 0.0
    # Initial lower bound: ω = 0, π and the angles of the poles.
    cand = [0.0, math.pi] + [abs(float(np.angle(lam))) for lam in np.linalg.eigvals(sys.A)]
    vals = [sigma_max(sys, w) for w in cand]
    k = int(np.argmax(vals))
    g_lb, w_pk = vals[k], cand[k]
    g_lb = max(g_lb, float(np.linalg.norm(sys.D, 2)))
    for _ in range(max_iter):
        gamma = (1.0 + 2.0 * rtol) * g_lb
        w = _unit_circle_frequencies(sys, gamma, 1e-5)
        if w.size == 0:
            break
        pts = np.unique(np.concatenate(([0.0, math.pi], w, (w[:-1] + w[1:]) / 2)))
        s = [sigma_max(sys, x) for x in pts]
        j = int(np.argmax(s))
        if s[j] <= g_lb * (1.0 + rtol):
            break
        g_lb, w_pk = s[j], float(pts[j])
    # polish: σ_max is smooth near a simple peak; search ±(distance to the nearest pole angle or 1e-2)
    half = max(min([abs(w_pk - c) for c in cand if abs(w_pk - c) > 1e-12] + [1e-2]), 1e-9)
    res = minimize_scalar(lambda x: -sigma_max(sys, x), bounds=(max(w_pk - half, 0.0), min(w_pk + half, math.pi)),
                          method="bounded", options={"xatol": 1e-14})
    if -res.fun > g_lb:
        g_lb, w_pk = -float(res.fun), float(res.x)
    return float(g_lb), float(w_pk)


def hinf_norm(A, B=None, C=None, D=None) -> float:
    """‖F‖∞ = max_ω σ_max(F(e^{iω})) (level-set / Hamiltonian-pencil method)."""
    return hinf_norm_peak(A, B, C, D)[0]


# ------------------------------------------------------------------ anisotropic Riccati
@dataclass(frozen=True)
class AnisoPoint:
    """The anisotropic Riccati solution at one q and the functions Ā(q), N(q).

    R (n, n) stabilising solution, L (m, n), Sigma (m, m); ``residual`` is the
    relative Riccati residual ‖R − rhs(R)‖_F / (sum of the Frobenius norms of R and of the rhs terms).
    """

    q: float
    mean_anisotropy: float
    norm: float
    R: np.ndarray
    L: np.ndarray
    Sigma: np.ndarray
    residual: float


def _riccati_terms(sys: StateSpace, q: float, R: np.ndarray):
    A, B, C, D = sys.arrays()
    M = B.T @ R @ B + q * (D.T @ D)
    M = (M + M.T) / 2
    Sinv = np.eye(sys.m) - M
    N = B.T @ R @ A + q * (D.T @ C)
    L = np.linalg.solve(Sinv, N)
    t1, t2, t3 = A.T @ R @ A, q * (C.T @ C), N.T @ L
    rhs = t1 + t2 + t3
    # The residual is measured against the sizes of the terms (Σ grows near q_max).
    scale = sum(np.linalg.norm(t) for t in (R, t1, t2, t3))
    return M, Sinv, L, ((rhs + rhs.T) / 2, scale)


def _residual(R: np.ndarray, rhs_scale) -> float:
    rhs, scale = rhs_scale
    return float(np.linalg.norm(R - rhs) / max(scale, 1e-300))


def _policy_iteration(sys: StateSpace, q: float, L: np.ndarray, max_iter: int = 200):
    """Newton / policy iteration for the stabilising Riccati solution, from a stabilising L.

    With L fixed, R_L solves the Stein equation R = A_LᵀRA_L + q C_LᵀC_L − LᵀL
    (A_L = A + BL, C_L = C + DL); then L <- Σ(BᵀRA + qDᵀC). Since
    R* = max_L [A_LᵀR*A_L + qC_LᵀC_L − LᵀL], every iterate satisfies R_L ⪯ R*
    (so Σ stays ≻ 0), the sequence increases monotonically and converges
    quadratically near R* whenever q < q_max. Returns (R, M, Sinv, L, rhs, res)
    or None if an iterate loses stability or Σ ≻ 0 (q >= q_max).
    """
    A_, B_, C_, D_ = sys.arrays()
    best = None
    for _ in range(max_iter):
        AL, CL = A_ + B_ @ L, C_ + D_ @ L
        if not np.max(np.abs(np.linalg.eigvals(AL))) < 1.0:
            return best
        try:
            R = dlyap(AL.T, q * (CL.T @ CL) - L.T @ L)
            M, Sinv, L_new, rhs = _riccati_terms(sys, q, R)
        except (np.linalg.LinAlgError, ValueError):
            return best
        if not np.all(np.linalg.eigvalsh(Sinv) > 0):
            return best
        res = _residual(R, rhs)
        if best is not None and not res < best[-1]:
            if best[-1] <= RICCATI_RTOL:
                return best  # converged to rounding level
        if best is None or res < best[-1]:
            best = (R, M, Sinv, L_new, rhs, res)
        if res <= 1e-15:
            return best
        L = L_new
    return best


def aniso_point(A, B=None, C=None, D=None, q: float | None = None, *,
                warm_L: np.ndarray | None = None) -> AnisoPoint:
    """Solve the anisotropic Riccati equation at ``q`` and evaluate Ā(q), N(q).

    The solution comes from scipy's DARE refined by policy iteration, or, when the
    DARE fails (its QZ reordering breaks down for nearly all-pass systems near
    q_max), from policy iteration started at ``warm_L`` (any L with A + BL Schur,
    e.g. the L of a smaller q) or at L = 0. Raises :class:`RiccatiError` if there
    is no admissible stabilising solution (q >= q_max, or the solution fails the
    residual, Σ ≻ 0, R ⪰ 0 or ρ(A + BL) < 1 checks). At q = 0: R = 0, Ā = 0,
    N = ‖F‖₂/√m.
    """
    sys, q = _split(A, B, C, D, q)
    if q is None or not q >= 0:
        raise DesignError(f"q must be >= 0, got {q!r}")
    require_stable(sys.A)
    n, m = sys.n, sys.m
    if q == 0.0:
        h2 = h2_norm(sys)
        return AnisoPoint(0.0, 0.0, h2 / math.sqrt(m), np.zeros((n, n)), np.zeros((m, n)),
                          np.eye(m), 0.0)
    A_, B_, C_, D_ = sys.arrays()
    sol = None
    try:
        X = sla.solve_discrete_are(A_, B_, -q * (C_.T @ C_), np.eye(m) - q * (D_.T @ D_),
                                   s=-q * (C_.T @ D_))
        R = -(X + X.T) / 2
        M, Sinv, L, rhs = _riccati_terms(sys, q, R)
        sol = (R, M, Sinv, L, rhs, _residual(R, rhs))
        if sol[-1] > 1e-15:
            refined = _policy_iteration(sys, q, L, max_iter=5)
            if refined is not None and refined[-1] < sol[-1]:
                sol = refined
    except (np.linalg.LinAlgError, ValueError):
        pass
    if sol is None or sol[-1] > RICCATI_RTOL:
        L0 = np.zeros((m, n)) if warm_L is None else np.asarray(warm_L, float)
        pi = _policy_iteration(sys, q, L0)
        if pi is not None and (sol is None or pi[-1] < sol[-1]):
            sol = pi
    if sol is None:
        raise RiccatiError(f"anisotropic Riccati equation has no stabilising solution at "
                           f"q={q:.17g} (q >= q_max)")
    R, M, Sinv, L, rhs, res = sol
    if res > RICCATI_RTOL:
        raise RiccatiError(f"anisotropic Riccati solution at q={q:.17g} has relative residual "
                           f"{res:.2e} > {RICCATI_RTOL:g} (q is at or beyond q_max)")
    mu = np.linalg.eigvalsh(M)
    if not np.all(mu < 1.0):
        raise RiccatiError(f"Σ is not positive definite at q={q:.17g} (q >= q_max)")
    if np.min(np.linalg.eigvalsh(R)) < -1e-10 * max(1.0, np.max(np.abs(R))):
        raise RiccatiError(f"Riccati solution is not positive semidefinite at q={q:.17g}")
    AL = A_ + B_ @ L
    if not np.max(np.abs(np.linalg.eigvals(AL))) < 1.0:
        raise RiccatiError(f"Riccati solution is not stabilising at q={q:.17g} (q >= q_max)")
    Sigma = np.linalg.inv(Sinv)
    Sigma = (Sigma + Sigma.T) / 2
    S = dlyap(AL, B_ @ Sigma @ B_.T)
    delta = float(np.trace(L @ S @ L.T) + np.sum(Sigma * M))
    abar = 0.5 * (m * math.log1p(delta / m) + float(np.sum(np.log1p(-mu))))
    norm = math.sqrt(max(delta, 0.0) / (q * (m + delta)))
    return AnisoPoint(float(q), float(abar), float(norm), R, L, Sigma, res)


# ------------------------------------------------------------------ anisotropic norm
@single_blas_thread
def aniso_norm(A, B=None, C=None, D=None, a: float | None = None) -> tuple[float, float]:
    """(|||F|||_a, q_a): the a-anisotropic norm and the q solving Ā(q) = a.

    ``aniso_norm(A, B, C, D, a)`` or ``aniso_norm(sys, a)``. a >= 0 in nats per
    time step; a = 0 gives (‖F‖₂/√m, 0); a = inf gives (‖F‖∞, q_max). When
    q_a cannot be separated from q_max in double precision (large a), an
    :class:`AnisoPrecisionWarning` is issued and N at the largest admissible q
    is returned.
    """
    sys, a = _split(A, B, C, D, a)
    if a is None or not a >= 0:
        raise DesignError(f"anisotropy level a must be >= 0, got {a!r}")
    sys = balanced(sys)
    require_stable(sys.A)
    if a == 0:
        return h2_norm(sys) / math.sqrt(sys.m), 0.0
    ginf = hinf_norm(sys)
    if ginf == 0.0:
        return 0.0, math.inf
    q_max = 1.0 / ginf**2
    if math.isinf(a):
        return ginf, q_max
    lo, lo_pt = 0.0, None
    hi = None
    for k in range(1, 60):
        q = q_max * (1.0 - 2.0**-k)
        if lo_pt is not None and q <= lo:
            break  # 1 − 2^-k rounds to 1: q_max reached in double precision
        try:
            pt = aniso_point(sys, q, warm_L=None if lo_pt is None else lo_pt.L)
        except RiccatiError:
            break
        if pt.mean_anisotropy > a:
            hi = q
            break
        lo, lo_pt = q, pt
    if hi is None:
        last = lo_pt if lo_pt is not None else aniso_point(sys, 0.0)
        warnings.warn(f"aniso_norm: a={a:g} needs q closer to q_max than double precision "
                      f"allows; returning N at 1 − q/q_max = {1 - last.q / q_max:.1e} "
                      f"(Ā there = {last.mean_anisotropy:.4g}), within "
                      f"{1 - last.norm / ginf:.1e} of ‖F‖∞", AnisoPrecisionWarning, stacklevel=2)
        return last.norm, last.q
    warm = None if lo_pt is None else lo_pt.L  # stabilising for every q (it does not depend on q)
    q_a = brentq(lambda x: aniso_point(sys, x, warm_L=warm).mean_anisotropy - a, lo, hi,
                 xtol=1e-300, rtol=4 * np.finfo(float).eps, maxiter=200)
    return aniso_point(sys, q_a, warm_L=warm).norm, float(q_a)


@single_blas_thread
def aniso_norm_inf(A, B=None, C=None, D=None, a: float | None = None) -> tuple[float, float]:
    """Independent route: |||F|||_a² = inf_{0<q<q_max} (1 − e^{−2a/m} det(Σ_q)^{−1/m}) / q.

    This is the bounded real lemma of spec §3.1 read as a formula; it uses only
    Σ_q (no Gramian, no root finding). Returns (norm, minimising q). a > 0.
    """
    sys, a = _split(A, B, C, D, a)
    if a is None or not a > 0 or math.isinf(a):
        raise DesignError(f"aniso_norm_inf needs a finite a > 0, got {a!r}")
    sys = balanced(sys)
    require_stable(sys.A)
    m = sys.m
    q_max = 1.0 / hinf_norm(sys) ** 2

    def phi_t(t: float) -> float:
        q = q_max * -math.expm1(-t)  # q = q_max (1 − e^{−t}), t ∈ (0, 37)
        try:
            pt = aniso_point(sys, q)
        except RiccatiError:
            return math.inf
        M = np.eye(m) - np.linalg.inv(pt.Sigma)  # Σ⁻¹ = I − M, ln det Σ⁻¹ = Σ log1p(−μ_i)
        logdet_sinv = float(np.sum(np.log1p(-np.linalg.eigvalsh((M + M.T) / 2))))
        return -math.expm1(-2.0 * a / m + logdet_sinv / m) / q

    ts = np.linspace(1e-3, 37.0, 120)
    vals = np.array([phi_t(t) for t in ts])
    j = int(np.argmin(vals))
    lo, hi = ts[max(j - 1, 0)], ts[min(j + 1, ts.size - 1)]
    res = minimize_scalar(phi_t, bounds=(lo, hi), method="bounded",
                          options={"xatol": 1e-12, "maxiter": 500})
    best_t, best = (res.x, res.fun) if res.fun < vals[j] else (ts[j], vals[j])
    return math.sqrt(best), q_max * -math.expm1(-best_t)


# ------------------------------------------------------------------ mean anisotropy
def mean_anisotropy(A, B=None, C=None, D=None) -> float:
    """Mean anisotropy Ā(G) (nats per step) of the sequence W = G V, V white N(0, I_m).

    G ~ (A, B, C, D) is a square (m x m) stable shaping filter. By Szegő–Kolmogorov,
    Ā = −½ ln det(m Ξ / ‖G‖₂²) with Ξ the one-step prediction-error (innovation)
    covariance, from the Kalman DARE P = DARE(Aᵀ, Cᵀ, BBᵀ, DDᵀ, s=BDᵀ),
    Ξ = C P Cᵀ + D Dᵀ. A zero feedthrough is handled by the shift
    G -> zG ~ (A, B, CA, CB), which leaves the spectrum unchanged.
    """
    sys = as_system(A, B, C, D)
    if sys.p != sys.m:
        raise DesignError(f"mean_anisotropy needs a square shaping filter, got {sys.p}x{sys.m}")
    require_stable(sys.A, "shaping filter")
    m = sys.m
    g2 = h2_norm(sys) ** 2
    A_, B_, C_, D_ = sys.arrays()
    for _ in range(sys.n + 1):
        if np.any(D_):
            break
        C_, D_ = C_ @ A_, C_ @ B_
    if np.linalg.matrix_rank(D_) < m:
        raise DesignError("mean_anisotropy: the first nonzero Markov parameter of the shaping "
                          "filter is singular (rank-deficient spectra are not supported)")
    if sys.n:
        P = sla.solve_discrete_are(A_.T, C_.T, B_ @ B_.T, D_ @ D_.T, s=B_ @ D_.T)
        Xi = C_ @ P @ C_.T + D_ @ D_.T
    else:
        Xi = D_ @ D_.T
    sign, logdet = np.linalg.slogdet(m * Xi / g2)
    return float(-0.5 * logdet) if sign > 0 else math.inf


# ------------------------------------------------------------------ worst-case input
@single_blas_thread
def worst_case_filter(A, B=None, C=None, D=None, a: float | None = None) -> tuple[StateSpace, float]:
    """(G_a, q_a): the worst-case shaping filter of F at mean anisotropy level a (spec §2, step 3).

    G_q ~ (A + BL, B V, L, V) with V Vᵀ = Σ (Cholesky) at q = q_a of :func:`aniso_norm`,
    so G_q G_q^* = (I − q F^*F)⁻¹ on the unit circle,
    Ā(G_a) = a and ‖F G_a‖₂ / ‖G_a‖₂ = |||F|||_a: the input of bounded mean anisotropy
    that F amplifies most. G_a is square (m x m, m = inputs of F), on F's (balanced)
    states; its power ‖G_a‖₂² = m + δ is the one of the Riccati solution (normalise as
    needed). ``worst_case_filter(A, B, C, D, a)`` or ``worst_case_filter(sys, a)``;
    0 <= a < inf (a = 0: G = I, white noise). Not RT-safe.
    """
    sys, a = _split(A, B, C, D, a)
    if a is None or not 0 <= a < math.inf:
        raise DesignError(f"worst_case_filter needs a finite a >= 0, got {a!r}")
    sys = balanced(sys)
    _, q = aniso_norm(sys, a)
    pt = aniso_point(sys, q)
    A_, B_, _, _ = sys.arrays()
    V = np.linalg.cholesky(pt.Sigma)
    return StateSpace(A_ + B_ @ pt.L, B_ @ V, pt.L, V, dt=sys.dt), float(q)
