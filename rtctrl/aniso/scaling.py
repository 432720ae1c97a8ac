"""Diagonal scalings that make interior-point solvers accurate (spec §7.5, §10).

A plant at a 2 ms sample period has entries from 1e-7 to 1 and γ² ~ 1e-9,
below the solvers' tolerances; a status "optimal" then proves nothing. The
synthesis functions therefore solve for the scaled plant

    x = T_x x̃,  u = S_u ũ,  y = S_y ỹ,  z̃ = s_z z,  ẽ = s_e e

(T_x, S_u, S_y diagonal, s_z, s_e scalars), i.e.

    Ã = T⁻¹AT, B̃_w = T⁻¹B_w, B̃_u = T⁻¹B_uS_u, C̃_z = s_zC_zT, D̃_zw = s_zD_zw,
    D̃_zu = s_zD_zuS_u, C̃_y = S_y⁻¹C_yT, D̃_yw = S_y⁻¹D_yw, C̃_e = s_eC_eT,
    D̃_ew = s_eD_ew, D̃_eu = s_eD_euS_u,

and transform the gains back. State, input and measurement scalings do not
change any norm of the closed loop; s_z and s_e multiply it (γ = γ̃/s_z).
w is never scaled: the anisotropy of w is not invariant under non-orthogonal
transformations.

s_z sets the scaled optimum γ̃ = s_z γ. The H2 choice s_z = 1/|||T_LQR|||₀ puts the H2
optimum near 1, but the H∞ optima far above it, and further the shorter the period: output
feedback 19x (Ts = 2 ms) to 27x (1 ms), state feedback 8.7x (1 ms) to 17.5x (0.25 ms).
There Clarabel stops on "insufficient progress" (output feedback at 1 ms, state feedback at
0.25 ms) or returns an unstable controller. :func:`rtctrl.aniso.synthesis.matched_scaling` takes s_z from the LQR
(state feedback) or LQG (output feedback) loop's criterion at the design's own level, an
upper bound of the optimum (γ̃ = 0.64 and 0.59 at 0.25–10 ms): the H∞ designs then pass
at every period tried.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rtctrl.aniso.classical import kalman, lqr
from rtctrl.aniso.norms import dlyap, h2_norm
from rtctrl.aniso.statespace import GeneralizedPlant, ShapeError, require_stable
from rtctrl.errors import DesignError


@dataclass(frozen=True)
class Scaling:
    """x = diag(T_x) x̃, u = diag(S_u) ũ, y = diag(S_y) ỹ, z̃ = s_z z, ẽ = s_e e.

    T_x (n,), S_u (m_u,), S_y (p_y,) or None, all entries > 0.
    """

    T_x: np.ndarray
    S_u: np.ndarray
    S_y: np.ndarray | None
    s_z: float = 1.0
    s_e: float = 1.0


def identity_scaling(plant: GeneralizedPlant) -> Scaling:
    """No scaling."""
    return Scaling(np.ones(plant.n), np.ones(plant.m_u),
                   None if plant.C_y is None else np.ones(plant.p_y))


def scale_plant(plant: GeneralizedPlant, sc: Scaling) -> GeneralizedPlant:
    """The plant in scaled coordinates (formulas in the module docstring)."""
    T, S = np.asarray(sc.T_x, float), np.asarray(sc.S_u, float)
    if T.shape != (plant.n,) or S.shape != (plant.m_u,):
        raise ShapeError(f"scaling: T_x must have shape ({plant.n},) and S_u ({plant.m_u},), "
                         f"got {T.shape} and {S.shape}")
    Ti = 1.0 / T
    ch = dict(A=Ti[:, None] * plant.A * T, B_w=Ti[:, None] * plant.B_w,
              B_u=Ti[:, None] * plant.B_u * S, C_z=sc.s_z * plant.C_z * T,
              D_zw=sc.s_z * plant.D_zw, D_zu=sc.s_z * plant.D_zu * S)
    if plant.C_y is not None:
        C_y, D_yw = plant.measurement("scale_plant")
        Sy = np.ones(plant.p_y) if sc.S_y is None else np.asarray(sc.S_y, float)
        if Sy.shape != (plant.p_y,):
            raise ShapeError(f"scaling: S_y must have shape ({plant.p_y},), got {Sy.shape}")
        ch.update(C_y=(C_y * T) / Sy[:, None], D_yw=D_yw / Sy[:, None])
    if plant.C_e is not None:
        C_e, D_ew, D_eu = plant.estimated_output("scale_plant")
        ch.update(C_e=sc.s_e * C_e * T, D_ew=sc.s_e * D_ew, D_eu=sc.s_e * D_eu * S)
    return plant.replace(**ch)


def _positive(v: np.ndarray) -> np.ndarray:
    """Replace zero / tiny entries (unexcited channels) by the largest one."""
    v = np.sqrt(np.maximum(np.asarray(v, float), 0.0))
    top = float(np.max(v)) if v.size else 1.0
    top = top if top > 0 else 1.0
    return np.where(v > 1e-9 * top, v, top)


def h2_scaling(plant: GeneralizedPlant) -> Scaling:
    """The scaling of spec §10 from the LQR (H2 state-feedback) closed loop.

    With K_l = lqr(plant), W = dlyap(A + B_uK_l, B_wB_wᵀ) and g2 = ‖T_l‖₂/√m_w:
    s_z = 1/g2, T_x = √diag W, S_u = √diag(K_l W K_lᵀ), S_y = √diag(C_y W C_yᵀ).
    Zero entries (channels the disturbance does not reach) are replaced by the
    largest entry of the same vector.
    """
    K, _ = lqr(plant)
    Acl = plant.A + plant.B_u @ K
    require_stable(Acl, "LQR closed loop")
    W = dlyap(Acl, plant.B_w @ plant.B_w.T)
    g2 = h2_norm(Acl, plant.B_w, plant.C_z + plant.D_zu @ K, plant.D_zw) / math.sqrt(plant.m_w)
    S_y = None if plant.C_y is None else _positive(np.diag(plant.C_y @ W @ plant.C_y.T))
    return Scaling(_positive(np.diag(W)), _positive(np.diag(K @ W @ K.T)), S_y,
                   s_z=1.0 / g2 if g2 > 0 else 1.0)


def kalman_scaling(plant: GeneralizedPlant) -> Scaling:
    """Scaling for filter design from the steady-state Kalman filter.

    T_x = √diag Σ (prediction error spread), S_y = √diag W_y (innovation spread),
    s_e = 1/(‖T_e‖₂/√m_w) of the Kalman error system (needs C_e).
    """
    C_y, D_yw = plant.measurement("kalman_scaling")
    C_e, D_ew, _ = plant.estimated_output("kalman_scaling")
    kf = kalman(plant)
    H, G = kf.H, kf.G
    if G is None:  # cannot happen: kalman() computes G whenever the plant has C_e
        raise DesignError("kalman_scaling: the Kalman filter has no estimated-output gain G")
    err = (plant.A - H @ C_y, plant.B_w - H @ D_yw, C_e - G @ C_y, D_ew - G @ D_yw)
    g2 = h2_norm(*err) / math.sqrt(plant.m_w)
    return Scaling(_positive(np.diag(kf.Sigma)), np.ones(plant.m_u), _positive(np.diag(kf.W_y)),
                   s_z=1.0, s_e=1.0 / g2 if g2 > 0 else 1.0)
