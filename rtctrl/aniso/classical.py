"""Riccati-based classical designs: LQR (H2 state feedback) and the steady-state Kalman filter.

They are the a = 0 references of the anisotropic designs and the source of the
numerical scalings in :mod:`rtctrl.aniso.scaling`. Shapes follow
:class:`~rtctrl.aniso.statespace.GeneralizedPlant`. Offline only (not RT-safe).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from rtctrl.errors import DesignError
from rtctrl.aniso.statespace import GeneralizedPlant


#: Relative residual above which a DARE solution is rejected (as for the anisotropic Riccati equation).
DARE_RTOL = 1e-8


def _checked_dare(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, S: np.ndarray,
                  what: str) -> tuple[np.ndarray, np.ndarray]:
    """Stabilising X of AᵀXA − X − (AᵀXB + S)(R + BᵀXB)⁻¹(BᵀXA + Sᵀ) + Q = 0 and its gain
    K = −(R + BᵀXB)⁻¹(BᵀXA + Sᵀ).

    A (n, n), B (n, m), Q (n, n), R (m, m), S (n, m). scipy's solution is re-checked
    (spec §7.4: never trust a DARE without its residual): relative residual <= DARE_RTOL
    and ρ(A + BK) < 1, else :class:`DesignError` naming ``what`` and the failed check.
    """
    try:
        X = sla.solve_discrete_are(A, B, Q, R, s=S)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise DesignError(f"{what}: the DARE has no stabilising solution: {exc}") from None
    X = (X + X.T) / 2
    N = B.T @ X @ A + S.T
    K = -np.linalg.solve(R + B.T @ X @ B, N)
    t1 = A.T @ X @ A
    res = np.linalg.norm(t1 - X + N.T @ K + Q) / max(
        sum(np.linalg.norm(t) for t in (t1, X, N.T @ K, Q)), 1e-300)
    if not res <= DARE_RTOL:
        raise DesignError(f"{what}: DARE solution has relative residual {res:.2e} > {DARE_RTOL:g}")
    rho = float(np.max(np.abs(np.linalg.eigvals(A + B @ K))))
    if not rho < 1.0:
        raise DesignError(f"{what}: DARE solution is not stabilising (spectral radius {rho:.9g})")
    return X, K


def lqr(plant: GeneralizedPlant) -> tuple[np.ndarray, np.ndarray]:
    """H2-optimal state feedback u = K x for z = C_z x + D_zu u (+ D_zw w).

    Minimises ‖T_zw‖₂ by the DARE with Q = C_zᵀC_z, R = D_zuᵀD_zu (must be ≻ 0),
    S = C_zᵀD_zu: K = −(R + B_uᵀXB_u)⁻¹(B_uᵀXA + Sᵀ). Returns (K (m_u, n), X (n, n)).
    """
    A, B = plant.A, plant.B_u
    Q = plant.C_z.T @ plant.C_z
    R = plant.D_zu.T @ plant.D_zu
    S = plant.C_z.T @ plant.D_zu
    if np.min(np.linalg.eigvalsh(R)) <= 1e-14 * max(1.0, np.max(np.abs(R))):
        raise DesignError("lqr: D_zuᵀD_zu must be positive definite (every control weighted)")
    X, K = _checked_dare(A, B, Q, R, S, "lqr")
    return K, X


@dataclass(frozen=True)
class KalmanFilter:
    """Steady-state Kalman predictor/filter with correlated noise (spec §6.2).

    Estimator (the convention of every filter in this package)::

        x̂⁺ = A x̂ + B_u u + H (y − C_y x̂)           H (n, p_y)
        ê  = C_e x̂ + D_eu u + G (y − C_y x̂)         G (p_e, p_y)

    ``Sigma`` (n, n) is the one-step prediction error covariance, ``W_y`` (p_y, p_y)
    the innovation covariance.
    """

    H: np.ndarray
    G: np.ndarray | None
    Sigma: np.ndarray
    W_y: np.ndarray


def kalman(plant: GeneralizedPlant) -> KalmanFilter:
    """Σ = DARE(Aᵀ, C_yᵀ, B_wB_wᵀ, D_ywD_ywᵀ, s = B_wD_ywᵀ), W_y = C_yΣC_yᵀ + D_ywD_ywᵀ,
    H = (AΣC_yᵀ + B_wD_ywᵀ)W_y⁻¹, G = (C_eΣC_yᵀ + D_ewD_ywᵀ)W_y⁻¹ (None without C_e).

    Needs D_ywD_ywᵀ ≻ 0 (every measurement noisy).
    """
    C, Dy = plant.measurement("kalman")
    A, Bw = plant.A, plant.B_w
    V = Dy @ Dy.T
    if np.min(np.linalg.eigvalsh(V)) <= 1e-14 * max(1.0, np.max(np.abs(V))):
        raise DesignError("kalman: D_yw D_ywᵀ must be positive definite (every measurement noisy)")
    Sig, _ = _checked_dare(A.T, C.T, Bw @ Bw.T, V, Bw @ Dy.T, "kalman")   # dual: ρ(A − H C_y) < 1
    Wy = C @ Sig @ C.T + V
    H = np.linalg.solve(Wy.T, (A @ Sig @ C.T + Bw @ Dy.T).T).T
    G = None
    if plant.C_e is not None:
        C_e, D_ew, _ = plant.estimated_output("kalman")
        G = np.linalg.solve(Wy.T, (C_e @ Sig @ C.T + D_ew @ Dy.T).T).T
    return KalmanFilter(H, G, Sig, Wy)
