"""The plant and the model terms as they were before issue 12's compiled kernels: the independent
references the fast :class:`sim_hw.plant.Plant` and :meth:`rtctrl.model.dynamics.Dynamics.terms`
are tested against (tests/test_sim_speed.py: bitwise equal results and trajectories). Not
product code."""
from __future__ import annotations

import numpy as np

from rtctrl.model.dynamics import Dynamics, tanhc
from sim_hw.plant import Plant


def python_terms(dyn: Dynamics, px: float, py: float, vx: float, vy: float) -> tuple:
    """:meth:`Dynamics.terms` as it was in Python (``legs_scalar`` per leg): (Mxx, Mxy, Myy, Dxx,
    Dxy, Dyx, Dyy, g)."""
    px, py, vx, vy = float(px), float(py), float(vx), float(vy)
    l1, l2, ia, ib, h = dyn.l1, dyn.l2, dyn.i_a, dyn.i_b, dyn.h
    coulomb = dyn.f_c > 0.0
    mxx = myy = dyn.m_p
    mxy = dxx = dxy = dyx = dyy = 0.0
    g = []
    for ct, st, cp, sp, sb, cb in dyn.legs_scalar(px, py):
        q1, q2 = 1.0 / (l1 * sb), -1.0 / (l2 * sb)
        gx, gy, kx, ky = cp * q1, sp * q1, ct * q2, st * q2
        td, pd = gx * vx + gy * vy, kx * vx + ky * vy
        hc, hs, cot = h * cb, h * sb, cb / sb
        p11 = (ia * cot - hc * l1 / (l2 * sb)) * td + dyn.b
        if coulomb:
            p11 += (dyn.f_c / dyn.eps_c) * tanhc(td / dyn.eps_c)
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
        g.append(gx)
        g.append(gy)
    return mxx, mxy, myy, dxx, dxy, dyx, dyy, tuple(g)


class ReferencePlant(Plant):
    """The plant as it was before the fused stages (issue 12): per RK4 stage :func:`python_terms`
    + :meth:`~rtctrl.model.dynamics.Dynamics.acceleration`,
    and IK / drive Jacobian evaluated anew by every sensor read. Kept as the reference the
    fast :class:`Plant` is tested against (tests/test_sim_speed.py) and timed beside
    (benchmarks/bench_model.py); same constructor. Not for use elsewhere.
    """

    def step(self, u: np.ndarray) -> None:
        lim = self.u_limit
        ut = tuple(min(max(float(ui), -lim), lim) for ui in u)
        self.applied_torque[:] = ut
        px, py, vx, vy = self._x
        dyn = self.true
        first = python_terms(dyn, px, py, vx, vy)       # shared by f_ext and the first RK4 stage
        fx, fy = self.external_force(first)

        def acc(px: float, py: float, vx: float, vy: float, ut: tuple, fx: float, fy: float,
                terms: tuple | None = None) -> tuple[float, float]:
            t = python_terms(dyn, px, py, vx, vy) if terms is None else terms
            return dyn.acceleration(px, py, vx, vy, ut, fx, fy, t)
        n = self.cfg.substeps
        h = self.Ts / n
        for i in range(n):
            a1x, a1y = acc(px, py, vx, vy, ut, fx, fy, first if i == 0 else None)
            p2x, p2y, v2x, v2y = px + 0.5 * h * vx, py + 0.5 * h * vy, vx + 0.5 * h * a1x, vy + 0.5 * h * a1y
            a2x, a2y = acc(p2x, p2y, v2x, v2y, ut, fx, fy)
            p3x, p3y, v3x, v3y = px + 0.5 * h * v2x, py + 0.5 * h * v2y, vx + 0.5 * h * a2x, vy + 0.5 * h * a2y
            a3x, a3y = acc(p3x, p3y, v3x, v3y, ut, fx, fy)
            p4x, p4y, v4x, v4y = px + h * v3x, py + h * v3y, vx + h * a3x, vy + h * a3y
            a4x, a4y = acc(p4x, p4y, v4x, v4y, ut, fx, fy)
            px += h / 6.0 * (vx + 2.0 * v2x + 2.0 * v3x + v4x)
            py += h / 6.0 * (vy + 2.0 * v2y + 2.0 * v3y + v4y)
            vx += h / 6.0 * (a1x + 2.0 * a2x + 2.0 * a3x + a4x)
            vy += h / 6.0 * (a1y + 2.0 * a2y + 2.0 * a3y + a4y)
        self._x = [px, py, vx, vy]
        self.k += 1
        self._draw_noise()

    def encoder_angles_into(self, out: np.ndarray) -> None:     # what the sim drives read
        out[:] = self.encoder_angles()

    def drive_velocities_into(self, out: np.ndarray) -> None:
        out[:] = self.drive_velocities()

    def encoder_angles(self) -> np.ndarray:
        p = np.array(self._x[:2])
        theta = self.true.ik(p)
        d = self.disturbance
        if d is not None:
            w = d.sample(self.k - self._k0)
            theta = theta + self.true.drive_jacobian(p) @ (d.cfg.sigma_y * w[2:4])
        if self._enc_noise is not None:
            theta = theta + self._enc_noise
        if self._quantum > 0.0:
            theta = np.round(theta / self._quantum) * self._quantum
        return theta

    def drive_velocities(self) -> np.ndarray:
        return self.true.drive_jacobian(np.array(self._x[:2])) @ np.array(self._x[2:])
