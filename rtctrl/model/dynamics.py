"""Reduced dynamics in the independent coordinates p (spec robot.md §3.4b).

    M(p) p_dd + C(p, v) v + G^T B_f(theta_dot) G v = G^T u + f_ext,

with, per leg i (q_i = (theta_i, psi_i), q_dot_i = J_i v, beta_i = psi_i - theta_i):

    M_i = [[I_A, h cos beta_i], [h cos beta_i, I_B]],   C_i = h sin beta_i [[0, -psi_dot_i], [theta_dot_i, 0]],
    J_dot_i = J_i N_i J_i,   N_i = [l1 theta_dot_i e(theta_i), l2 psi_dot_i e(psi_i)]   (columns),
    M(p) = m_P I + sum_i J_i^T M_i J_i,   C(p, v) = sum_i J_i^T (M_i J_dot_i + C_i J_i),
    B_f = diag(b + F_c tanh(theta_dot_i / eps) / theta_dot_i)    (Coulomb as a state-dependent viscous term).

Three paths:

* reference path (numpy, clear): :meth:`Dynamics.mass_matrix`, :meth:`Dynamics.coriolis`,
  :meth:`Dynamics.friction_matrix`, built literally from the formulas above;
* fast path :meth:`Dynamics.terms`: the same quantities in scalar Python arithmetic
  over the four legs, returning D = C + G^T B_f G directly. Measured on the
  project VM: ~9 us against ~86 us for the same formulas vectorised in numpy
  over the 4 legs (each numpy call on a length-4 array costs ~0.5 us, a scalar
  float operation ~15 ns). Tests check it against the reference path and the
  independent multiplier model (:mod:`rtctrl.model.dae`);
* the plant's integrator :func:`rk4_zoh` (:meth:`Dynamics.integrator`): one control period of
  RK4 steps, each stage :meth:`terms` and :meth:`acceleration` fused into one pass over the legs
  with the IK inlined, the same operations in the same order (products used twice formed once:
  the same rounded values), so bitwise the same result (tested); compiled by numba
  (:mod:`rtctrl.jit`): about 5 us a period against about 100 us for the same arithmetic in
  Python (four stages a period at ``plant.substeps = 1``).
"""
from __future__ import annotations

import math
from typing import Callable, overload

import numpy as np

from rtctrl.errors import SingularPoseError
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
        #: the constants of terms_kernel / rk4_zoh (:data:`_KERNEL_CONSTANTS`); their legs: ``_kernel_legs``
        self._kernel_c = np.array([self.l1, self.l2, self.i_a, self.i_b, self.h, self.b, self.f_c / self.eps_c,
                                   self.eps_c, 1.0 if self.f_c > 0.0 else 0.0, self._ik_c0, self._ik_c1,
                                   self.params.sin_beta_min, self.m_p])
        self._terms: Callable[..., tuple] | None = None     # terms_kernel, compiled at the first terms()

    #: attributes holding compiled kernels, left out of a pickle (:meth:`Kinematics.__getstate__`)
    _COMPILED_ATTRS = Kinematics._COMPILED_ATTRS + ("_terms",)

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
        the tuple (g1x, g1y, ..., g4x, g4y) of the rows of G. RT-safe (one compiled call,
        :func:`terms_kernel`; the first call in a process compiles it or loads it from the
        cache: not RT, the loop's warm-up makes it before the first cycle). Raises the same
        errors as :meth:`legs`.
        """
        if self._terms is None:
            self._terms = self._kernel(terms_kernel, 0.0, 0.0, 0.0, 0.0, self._kernel_legs, self._kernel_c)
        t = self._terms(float(px), float(py), float(vx), float(vy), self._kernel_legs, self._kernel_c)
        if t[0] != 0.0:
            self.legs_scalar(float(px), float(py))          # raises the detailed error
            raise SingularPoseError(f"pose p = ({px:.6g}, {py:.6g}) m: a leg is out of reach or singular")
        return t[1], t[2], t[3], t[4], t[5], t[6], t[7], t[8:]

    def integrator(self) -> Callable[[np.ndarray, np.ndarray, float, float, int, float, np.ndarray, np.ndarray],
                                     bool]:
        """The plant's integrator on this model: ``step(x, u, sx, sy, n, h, theta, G)`` advances x (4,)
        in place by ``n`` RK4 steps of ``h`` s under the held torque u (4,) (saturated by the caller)
        and f_ext = M(p) (sx, sy) formed at the start, and puts the sensor geometry of the new
        state into theta (4,), G (4, 2) (:meth:`sensors_into`'s values); False when the new state
        has none (out of reach or singular: :meth:`sensors_into` raises there). :func:`rk4_zoh`,
        compiled by numba: made here, not RT; the step is RT-safe. Raises like :meth:`legs` where
        a stage's pose is out of reach or singular, x left as it was."""
        legs, c = self._kernel_legs, self._kernel_c
        bad = np.zeros(2)
        x0 = np.array([0.5 * (legs[0, 0] + legs[2, 0]), 0.5 * (legs[0, 1] + legs[2, 1]), 0.0, 0.0])
        kernel = self._kernel(rk4_zoh, x0, np.zeros(4), 0.0, 0.0, 1, 1e-3, legs, c, bad, np.zeros(4),
                              np.zeros((4, 2)), calls=(terms_kernel,))

        def step(x: np.ndarray, u: np.ndarray, sx: float, sy: float, n: int, h: float, theta: np.ndarray,
                 G: np.ndarray) -> bool:
            status = kernel(x, u, sx, sy, n, h, legs, c, bad, theta, G)
            if status == 1:
                self.legs_scalar(float(bad[0]), float(bad[1]))      # raises the detailed error
                raise SingularPoseError(f"pose p = ({bad[0]:.6g}, {bad[1]:.6g}) m: a leg is out of reach "
                                        "or singular")          # only if rounding differs at the threshold
            return status == 0
        return step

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


#: :func:`terms_kernel`'s result where a leg is out of reach or singular
_TERMS_FAILED = (1.0,) + (0.0,) * 15


def terms_kernel(px: float, py: float, vx: float, vy: float, legs: np.ndarray, c: np.ndarray) -> tuple:
    """:meth:`Dynamics.terms` as one compiled function: (status, Mxx, Mxy, Myy, Dxx, Dxy, Dyx, Dyy,
    g1x, g1y, ..., g4x, g4y), status 0.0, or 1.0 (the rest 0) where a leg is out of reach or
    singular. ``legs``, ``c`` as in :func:`rk4_zoh`. The arithmetic of the Python path it
    replaced (``legs_scalar`` per leg, then the per-leg sums), operation for operation: bitwise
    its results (tested, compiled and interpreted)."""
    l1, l2, ia, ib, h, b = c[0], c[1], c[2], c[3], c[4], c[5]
    fcoul, eps, coulomb, c0, c1, sb_min, m_p = c[6], c[7], c[8] != 0.0, c[9], c[10], c[11], c[12]
    mxx = myy = m_p
    mxy = dxx = dxy = dyx = dyy = 0.0
    g = [0.0] * 8
    for i in range(4):
        dx, dy = px - legs[i, 0], py - legs[i, 1]           # legs_scalar()
        r2 = dx * dx + dy * dy
        ca = (c0 + r2) / (c1 * r2)
        s2 = 1.0 / r2 - ca * ca
        if not s2 > 0.0:
            return _TERMS_FAILED
        sa = legs[i, 2] * math.sqrt(s2)
        ct, st = ca * dx - sa * dy, ca * dy + sa * dx
        cp, sp = (dx - l1 * ct) / l2, (dy - l1 * st) / l2
        sb = ct * sp - st * cp
        if abs(sb) < sb_min:
            return _TERMS_FAILED
        cb = ct * cp + st * sp
        q1, q2 = 1.0 / (l1 * sb), -1.0 / (l2 * sb)
        gx, gy, kx, ky = cp * q1, sp * q1, ct * q2, st * q2   # rows of J_i
        td, pd = gx * vx + gy * vy, kx * vx + ky * vy          # theta_dot, psi_dot
        hc, hs, cot = h * cb, h * sb, cb / sb
        # P_i = M_i (J_i N_i) + C_i + diag(b_f, 0); J_i N_i in closed form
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
        # D += J_i^T P_i J_i
        ux, uy = p11 * gx + p21 * kx, p11 * gy + p21 * ky
        wx, wy = p12 * gx + p22 * kx, p12 * gy + p22 * ky
        dxx += ux * gx + wx * kx
        dxy += ux * gy + wx * ky
        dyx += uy * gx + wy * kx
        dyy += uy * gy + wy * ky
        g[2 * i] = gx
        g[2 * i + 1] = gy
    return (0.0, mxx, mxy, myy, dxx, dxy, dyx, dyy, g[0], g[1], g[2], g[3], g[4], g[5], g[6], g[7])


def rk4_zoh(x: np.ndarray, u: np.ndarray, sx: float, sy: float, n: int, h: float, legs: np.ndarray,
            c: np.ndarray, bad: np.ndarray, theta: np.ndarray, G: np.ndarray) -> int:
    """One control period of the reduced dynamics under the held torque: ``n`` RK4 steps of ``h`` s
    of x = [px, py, vx, vy] (4,) in place. The plant's integrator, compiled (:meth:`Dynamics.integrator`).

    ``u`` (4,) N m (already saturated), f_ext = M(p_0) (sx, sy) (the acceleration disturbance
    scaled by the mass matrix at the period's start, held), ``legs`` (4, 4) (A_x, A_y, sigma,
    theta_home) and ``c`` (:data:`_KERNEL_CONSTANTS`) the model's constants. Every RK4 stage is
    :func:`terms_kernel` (:meth:`Dynamics.terms`) then the arithmetic of
    :meth:`Dynamics.acceleration`, operation for operation (bitwise its results: tested,
    compiled and interpreted). At the new state it
    also forms the sensor geometry, the drive angles into ``theta`` (4,) and the drive Jacobian
    into ``G`` (4, 2), as :meth:`~rtctrl.model.kinematics.Kinematics.sensors_into` does (bitwise).
    Returns 0; 1 with the pose at which a stage's leg is out of reach or singular in ``bad`` (2,)
    (x untouched: the caller raises the detailed error); 2 when the new state itself is (x
    updated, theta / G not: the sensors' own path raises).
    """
    l1, l2, c0, c1, sb_min = c[0], c[1], c[9], c[10], c[11]

    def stage(px: float, py: float, vx: float, vy: float, fx: float, fy: float, sx: float,
              sy: float) -> tuple[float, float, float, float, bool]:
        t = terms_kernel(px, py, vx, vy, legs, c)               # Dynamics.terms(), then acceleration()
        if t[0] != 0.0:
            return 0.0, 0.0, fx, fy, False
        mxx, mxy, myy, dxx, dxy, dyx, dyy = t[1], t[2], t[3], t[4], t[5], t[6], t[7]
        if sx != 0.0 or sy != 0.0:
            fx += mxx * sx + mxy * sy
            fy += mxy * sx + myy * sy
        rx = t[8] * u[0] + t[10] * u[1] + t[12] * u[2] + t[14] * u[3] - dxx * vx - dxy * vy + fx
        ry = t[9] * u[0] + t[11] * u[1] + t[13] * u[2] + t[15] * u[3] - dyx * vx - dyy * vy + fy
        det = mxx * myy - mxy * mxy
        return (myy * rx - mxy * ry) / det, (mxx * ry - mxy * rx) / det, fx, fy, True

    px, py, vx, vy = x[0], x[1], x[2], x[3]
    a1x, a1y, fx, fy, ok = stage(px, py, vx, vy, 0.0, 0.0, sx, sy)
    if not ok:
        bad[0], bad[1] = px, py
        return 1
    for i in range(n):
        if i:
            a1x, a1y, fx, fy, ok = stage(px, py, vx, vy, fx, fy, 0.0, 0.0)
            if not ok:
                bad[0], bad[1] = px, py
                return 1
        p2x, p2y, v2x, v2y = px + 0.5 * h * vx, py + 0.5 * h * vy, vx + 0.5 * h * a1x, vy + 0.5 * h * a1y
        a2x, a2y, fx, fy, ok = stage(p2x, p2y, v2x, v2y, fx, fy, 0.0, 0.0)
        if not ok:
            bad[0], bad[1] = p2x, p2y
            return 1
        p3x, p3y, v3x, v3y = px + 0.5 * h * v2x, py + 0.5 * h * v2y, vx + 0.5 * h * a2x, vy + 0.5 * h * a2y
        a3x, a3y, fx, fy, ok = stage(p3x, p3y, v3x, v3y, fx, fy, 0.0, 0.0)
        if not ok:
            bad[0], bad[1] = p3x, p3y
            return 1
        p4x, p4y, v4x, v4y = px + h * v3x, py + h * v3y, vx + h * a3x, vy + h * a3y
        a4x, a4y, fx, fy, ok = stage(p4x, p4y, v4x, v4y, fx, fy, 0.0, 0.0)
        if not ok:
            bad[0], bad[1] = p4x, p4y
            return 1
        px += h / 6.0 * (vx + 2.0 * v2x + 2.0 * v3x + v4x)
        py += h / 6.0 * (vy + 2.0 * v2y + 2.0 * v3y + v4y)
        vx += h / 6.0 * (a1x + 2.0 * a2x + 2.0 * a3x + a4x)
        vy += h / 6.0 * (a1y + 2.0 * a2y + 2.0 * a3y + a4y)
    x[0], x[1], x[2], x[3] = px, py, vx, vy
    for i in range(4):                                  # sensors_into() at the new state
        dx, dy = px - legs[i, 0], py - legs[i, 1]
        r2 = dx * dx + dy * dy
        ca = (c0 + r2) / (c1 * r2)
        s2 = 1.0 / r2 - ca * ca
        if not s2 > 0.0:
            return 2
        sa = legs[i, 2] * math.sqrt(s2)
        ct, st = ca * dx - sa * dy, ca * dy + sa * dx
        cp, sp = (dx - l1 * ct) / l2, (dy - l1 * st) / l2
        sb = ct * sp - st * cp
        if abs(sb) < sb_min:
            return 2
        home = legs[i, 3]
        theta[i] = home + ((math.atan2(st, ct) - home + math.pi) % (2.0 * math.pi) - math.pi)
        q = 1.0 / (l1 * sb)
        G[i, 0], G[i, 1] = cp * q, sp * q
    return 0


#: The constants vector ``c`` of :func:`rk4_zoh`, in its order.
_KERNEL_CONSTANTS = ("l1", "l2", "i_a", "i_b", "h", "b", "f_c / eps_c", "eps_c", "f_c > 0", "l1^2 - l2^2", "2 l1",
                     "sin_beta_min", "m_p")
