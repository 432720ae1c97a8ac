"""The plant as it was before the fused RK4 stages (issue 12): the independent reference the
fast :class:`sim_hw.plant.Plant` is tested against (tests/test_sim_speed.py: bitwise equal
trajectories) and timed beside (benchmarks/bench_model.py). Not product code."""
from __future__ import annotations

import numpy as np

from sim_hw.plant import Plant


class ReferencePlant(Plant):
    """The plant as it was before the fused stages (issue 12): per RK4 stage
    :meth:`~rtctrl.model.dynamics.Dynamics.terms` + :meth:`~rtctrl.model.dynamics.Dynamics.acceleration`,
    and IK / drive Jacobian evaluated anew by every sensor read. Kept as the reference the
    fast :class:`Plant` is tested against (tests/test_sim_speed.py) and timed beside
    (benchmarks/bench_model.py); same constructor. Not for use elsewhere.
    """

    def step(self, u: np.ndarray) -> None:
        lim = self.u_limit
        ut = tuple(min(max(float(ui), -lim), lim) for ui in u)
        self.applied_torque[:] = ut
        px, py, vx, vy = self._x
        first = self.true.terms(px, py, vx, vy)          # shared by f_ext and the first RK4 stage
        fx, fy = self.external_force(first)
        acc = self.true.acceleration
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

    def encoder_angles(self) -> np.ndarray:
        p = np.array(self._x[:2])
        theta = self.true.ik(p)
        d = self.disturbance
        if d is not None:
            w = d.sample(self.k)
            theta = theta + self.true.drive_jacobian(p) @ (d.cfg.sigma_y * w[2:4])
        if self._enc_noise is not None:
            theta = theta + self._enc_noise
        if self._quantum > 0.0:
            theta = np.round(theta / self._quantum) * self._quantum
        return theta

    def drive_velocities(self) -> np.ndarray:
        return self.true.drive_jacobian(np.array(self._x[:2])) @ np.array(self._x[2:])
