"""Reduced dynamics in the independent coordinates p (spec robot.md §3.4b).

    M(p) p_dd + C(p, v) v + G^T B_f(theta_dot) G v = G^T u + f_ext,

with, per leg i (q_i = (theta_i, psi_i), q_dot_i = J_i v, beta_i = psi_i - theta_i):

    M_i = [[I_A, h cos beta_i], [h cos beta_i, I_B]],   C_i = h sin beta_i [[0, -psi_dot_i], [theta_dot_i, 0]],
    J_dot_i = J_i N_i J_i,   N_i = [l1 theta_dot_i e(theta_i), l2 psi_dot_i e(psi_i)]   (columns),
    M(p) = m_P I + sum_i J_i^T M_i J_i,   C(p, v) = sum_i J_i^T (M_i J_dot_i + C_i J_i),
    B_f = diag(b + F_c tanh(theta_dot_i / eps) / theta_dot_i)    (Coulomb as a state-dependent viscous term).

Two implementations:

* reference path (numpy, clear): :meth:`Dynamics.mass_matrix`, :meth:`Dynamics.coriolis`,
  :meth:`Dynamics.friction_matrix`, built literally from the formulas above;
* fast path :meth:`Dynamics.terms`: the same quantities in scalar Python arithmetic
  over the four legs, returning D = C + G^T B_f G directly. Measured on the
  project VM: ~9 us against ~86 us for the same formulas vectorised in numpy
  over the 4 legs (each numpy call on a length-4 array costs ~0.5 us, a scalar
  float operation ~15 ns). Tests check it against the reference path and the
  independent multiplier model (:mod:`rtctrl.model.dae`);
* the plant's path :meth:`Dynamics.stage`: :meth:`terms` and :meth:`Dynamics.acceleration`
  fused into one pass over the legs with the IK inlined (no tuples, lists or calls per leg),
  the same operations in the same order, so bitwise the same result (tested).
"""
from __future__ import annotations

import math
from typing import overload

import numpy as np

from rtctrl.model.kinematics import Kinematics, solve_sym2
from rtctrl.model.params import RobotParams


@overload
def tanhc(z: float | np.floating | np.integer) -> float: ...
@overload
def tanhc(z: np.ndarray) -> np.ndarray: ...
def tanhc(z: np.ndarray | float | np.floating | np.integer) -> np.ndarray | float:
    """tanh(z)/z with its limit 1 at z = 0 (series below |z| < 1e-4, error < 1e-17): a float for a
    scalar, an array for an array."""
    if isinstance(z, (int, float, np.floating, np.integer)):
        x = float(z)
        return 1.0 - x * x / 3.0 if abs(x) < 1e-4 else math.tanh(x) / x
    za = np.asarray(z, dtype=float)
    small = np.abs(za) < 1e-4
    safe = np.where(small, 1.0, za)
    return np.where(small, 1.0 - za * za / 3.0, np.tanh(safe) / safe)


class Dynamics(Kinematics):
    """Kinematics plus the inertia, velocity and friction terms of the reduced model."""

    def __init__(self, params: RobotParams | None = None) -> None:
        super().__init__(params)
        p = self.params
        self.i_a, self.i_b, self.h = float(p.i_a), float(p.i_b), float(p.h)
        self.m_p = float(p.m_p)
        self.b, self.f_c, self.eps_c = float(p.b), float(p.f_c), float(p.eps_c)

    # ------------------------------------------------------------------ reference path
    def joint_velocities(self, p: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(theta_dot (4,), psi_dot (4,)) rad/s of the velocity v (2,) m/s at pose p (2,) m."""
        qd = self.leg_jacobians(p) @ np.asarray(v, dtype=float)
        return qd[:, 0], qd[:, 1]

    def _leg_mass(self, cos_beta: np.ndarray) -> np.ndarray:
        m = np.empty(cos_beta.shape + (2, 2))
        m[..., 0, 0], m[..., 1, 1] = self.i_a, self.i_b
        m[..., 0, 1] = m[..., 1, 0] = self.h * cos_beta
        return m

    def mass_matrix(self, p: np.ndarray) -> np.ndarray:
        """M(p) = m_P I + sum_i J_i^T M_i J_i (2, 2) kg; symmetric positive definite."""
        g = self.legs(p)
        J = self.leg_jacobians(p)
        return self.m_p * np.eye(2) + np.einsum("iab,ibc,icd->ad", J.transpose(0, 2, 1), self._leg_mass(g.cos_beta), J)

    def coriolis(self, p: np.ndarray, v: np.ndarray) -> np.ndarray:
        """C(p, v) = sum_i J_i^T (M_i J_dot_i + C_i J_i) (2, 2) kg/s, linear in v; M_dot - 2C is skew."""
        g = self.legs(p)
        J = self.leg_jacobians(p)
        td, pd = self.joint_velocities(p, v)
        n = np.empty((4, 2, 2))
        n[:, :, 0] = self.l1 * td[:, None] * np.stack([g.cos_theta, g.sin_theta], axis=-1)
        n[:, :, 1] = self.l2 * pd[:, None] * np.stack([g.cos_psi, g.sin_psi], axis=-1)
        jdot = J @ n @ J
        ci = np.zeros((4, 2, 2))
        ci[:, 0, 1] = -self.h * g.sin_beta * pd
        ci[:, 1, 0] = self.h * g.sin_beta * td
        return np.einsum("iba,ibc->ac", J, self._leg_mass(g.cos_beta) @ jdot + ci @ J)

    def friction_coefficients(self, theta_dot: np.ndarray) -> np.ndarray:
        """Diagonal of B_f: b + F_c tanh(theta_dot/eps)/theta_dot (4,) N m s/rad."""
        return self.b + (self.f_c / self.eps_c) * tanhc(np.asarray(theta_dot, dtype=float) / self.eps_c)

    def friction_matrix(self, p: np.ndarray, v: np.ndarray) -> np.ndarray:
        """G^T B_f G (2, 2) kg/s: drive friction seen at the tool."""
        G = self.drive_jacobian(p)
        bf = self.friction_coefficients(G @ np.asarray(v, dtype=float))
        return G.T @ (bf[:, None] * G)

    # ------------------------------------------------------------------ fast path
    def terms(self, px: float, py: float, vx: float, vy: float) -> tuple:
        """Fast evaluation of M, D = C + G^T B_f G and G at the state (px, py, vx, vy).

        Returns the flat tuple (Mxx, Mxy, Myy, Dxx, Dxy, Dyx, Dyy, g) where g is
        the tuple (g1x, g1y, ..., g4x, g4y) of the rows of G. RT-safe (scalar
        arithmetic, no arrays). Raises the same errors as :meth:`legs`.
        """
        # numpy scalars would make every operation below ~10x slower
        px, py, vx, vy = float(px), float(py), float(vx), float(vy)
        l1, l2, ia, ib, h = self.l1, self.l2, self.i_a, self.i_b, self.h
        coulomb = self.f_c > 0.0
        mxx = myy = self.m_p
        mxy = dxx = dxy = dyx = dyy = 0.0
        g = []
        for ct, st, cp, sp, sb, cb in self.legs_scalar(px, py):
            q1, q2 = 1.0 / (l1 * sb), -1.0 / (l2 * sb)
            gx, gy, kx, ky = cp * q1, sp * q1, ct * q2, st * q2   # rows of J_i
            td, pd = gx * vx + gy * vy, kx * vx + ky * vy          # theta_dot, psi_dot
            hc, hs, cot = h * cb, h * sb, cb / sb
            # P_i = M_i (J_i N_i) + C_i + diag(b_f, 0); J_i N_i in closed form
            p11 = (ia * cot - hc * l1 / (l2 * sb)) * td + self.b
            if coulomb:
                p11 += (self.f_c / self.eps_c) * tanhc(td / self.eps_c)
            p12 = (ia * l2 / (l1 * sb) - hc * cot - hs) * pd
            p21 = (hc * cot - ib * l1 / (l2 * sb) + hs) * td
            p22 = (hc * l2 / (l1 * sb) - ib * cot) * pd
            mxx += (ia * gx + 2.0 * hc * kx) * gx + ib * kx * kx
            mxy += (ia * gx + hc * kx) * gy + (hc * gx + ib * kx) * ky
            myy += (ia * gy + 2.0 * hc * ky) * gy + ib * ky * ky
            # D += J_i^T P_i J_i
            ux, uy = p11 * gx + p21 * kx, p11 * gy + p21 * ky
            wx, wy = p12 * gx + p22 * kx, p12 * gy + p22 * ky
            dxx += ux * gx + wx * kx
            dxy += ux * gy + wx * ky
            dyx += uy * gx + wy * kx
            dyy += uy * gy + wy * ky
            g.append(gx)
            g.append(gy)
        return mxx, mxy, myy, dxx, dxy, dyx, dyy, tuple(g)

    def stage(self, px: float, py: float, vx: float, vy: float, u0: float, u1: float, u2: float, u3: float,
              fx: float, fy: float, sx: float = 0.0, sy: float = 0.0) -> tuple[float, float, float, float]:
        """One fused model evaluation of the plant's integrator: (ax, ay, fx', fy'). RT-safe.

        The tool acceleration M^{-1} (G^T u - D v + f') with f' = (fx, fy) + M (sx, sy): a
        force given directly and/or as an acceleration (sx, sy) scaled by this state's M
        (the plant's f_ext = M sigma_a w_a). Floats in, floats out (no ``float()`` casts:
        the caller passes Python floats). The same arithmetic, operation for operation and in
        the same order, as :meth:`terms` followed by :meth:`acceleration` (bitwise equal
        results, tested), without the per-leg tuples, the list of G rows and the calls: about
        twice as fast, and the RK4 plant makes four of these per period.
        """
        l1, l2, ia, ib, h, b = self.l1, self.l2, self.i_a, self.i_b, self.h, self.b
        fcoul, eps = self.f_c / self.eps_c, self.eps_c
        coulomb = self.f_c > 0.0
        c0, c1, sb_min = self._ik_c0, self._ik_c1, self.params.sin_beta_min
        mxx = myy = self.m_p
        mxy = dxx = dxy = dyx = dyy = rx = ry = 0.0
        for (ax, ay, sg, _), ui in zip(self._legs, (u0, u1, u2, u3)):
            # legs_scalar(), inlined
            dx, dy = px - ax, py - ay
            r2 = dx * dx + dy * dy
            ca = (c0 + r2) / (c1 * r2)
            s2 = 1.0 / r2 - ca * ca
            if not s2 > 0.0:
                self.legs_scalar(px, py)                 # raises the detailed error
            sa = sg * math.sqrt(s2)
            ct, st = ca * dx - sa * dy, ca * dy + sa * dx
            cp, sp = (dx - l1 * ct) / l2, (dy - l1 * st) / l2
            sb, cb = ct * sp - st * cp, ct * cp + st * sp
            if abs(sb) < sb_min:
                self.legs_scalar(px, py)
            # terms(), per leg
            q1, q2 = 1.0 / (l1 * sb), -1.0 / (l2 * sb)
            gx, gy, kx, ky = cp * q1, sp * q1, ct * q2, st * q2
            td, pd = gx * vx + gy * vy, kx * vx + ky * vy
            hc, hs, cot = h * cb, h * sb, cb / sb
            p11 = (ia * cot - hc * l1 / (l2 * sb)) * td + b
            if coulomb:
                z = td / eps
                p11 += fcoul * (1.0 - z * z / 3.0 if abs(z) < 1e-4 else math.tanh(z) / z)
            p12 = (ia * l2 / (l1 * sb) - hc * cot - hs) * pd
            p21 = (hc * cot - ib * l1 / (l2 * sb) + hs) * td
            p22 = (hc * l2 / (l1 * sb) - ib * cot) * pd
            mxx += (ia * gx + 2.0 * hc * kx) * gx + ib * kx * kx
            mxy += (ia * gx + hc * kx) * gy + (hc * gx + ib * kx) * ky
            myy += (ia * gy + 2.0 * hc * ky) * gy + ib * ky * ky
            ux, uy = p11 * gx + p21 * kx, p11 * gy + p21 * ky
            wx, wy = p12 * gx + p22 * kx, p12 * gy + p22 * ky
            dxx += ux * gx + wx * kx
            dxy += ux * gy + wx * ky
            dyx += uy * gx + wy * kx
            dyy += uy * gy + wy * ky
            # acceleration(): G^T u, in its order
            rx += gx * ui
            ry += gy * ui
        if sx != 0.0 or sy != 0.0:
            fx += mxx * sx + mxy * sy
            fy += mxy * sx + myy * sy
        rx = rx - dxx * vx - dxy * vy + fx
        ry = ry - dyx * vx - dyy * vy + fy
        det = mxx * myy - mxy * mxy
        return (myy * rx - mxy * ry) / det, (mxx * ry - mxy * rx) / det, fx, fy

    def acceleration(self, px: float, py: float, vx: float, vy: float, u: tuple | list | np.ndarray,
                     fx: float = 0.0, fy: float = 0.0, terms: tuple | None = None) -> tuple[float, float]:
        """Tool acceleration (ax, ay) m/s^2 = M^{-1} (G^T u - D v + f_ext); scalar, RT-safe.

        ``terms``: the result of :meth:`terms` at this state, if the caller already has it.
        """
        mxx, mxy, myy, dxx, dxy, dyx, dyy, g = self.terms(px, py, vx, vy) if terms is None else terms
        u0, u1, u2, u3 = float(u[0]), float(u[1]), float(u[2]), float(u[3])
        rx = g[0] * u0 + g[2] * u1 + g[4] * u2 + g[6] * u3 - dxx * vx - dxy * vy + fx
        ry = g[1] * u0 + g[3] * u1 + g[5] * u2 + g[7] * u3 - dyx * vx - dyy * vy + fy
        return solve_sym2(mxx, mxy, myy, rx, ry)
