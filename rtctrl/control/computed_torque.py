"""Computed-torque control with minimum-norm torque distribution (spec robot.md §3.5).

    a_cmd = a_d + kd (v_d - v) + kp (p_d - p)
    F     = M(p) a_cmd + (C(p, v) + G^T B_f G) v          (generalised force at the tool)
    u     = G (G^T G)^{-1} F = (G^T)^+ F                   (minimum-norm of the 4 torques)

Any u + N nu with N = null(G^T) gives the same motion (internal preload);
the minimum-norm choice has no preload. Exact model inversion: with the true
state and an exact model the closed loop is p_e_dd + kd p_e_d + kp p_e = 0
up to the zero-order hold.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from rtctrl.control.base import Controller
from rtctrl.control.torque_limits import saturate
from rtctrl.record import SolverStatus
from rtctrl.model import Robot
from rtctrl.model.kinematics import solve_sym2
from rtctrl.model.trajectory import Reference


def computed_torque(robot: Robot, x: np.ndarray, p_d: np.ndarray, v_d: np.ndarray, a_d: np.ndarray,
                    kp: float, kd: float) -> np.ndarray:
    """Minimum-norm computed torque u (4,) N m (not limited) at the state x (4,).

    p_d, v_d, a_d (2,): desired position (m), velocity (m/s), acceleration
    (m/s^2); kp (1/s^2), kd (1/s): PD gains on the tool error. RT-safe.
    """
    px, py, vx, vy = float(x[0]), float(x[1]), float(x[2]), float(x[3])
    mxx, mxy, myy, dxx, dxy, dyx, dyy, g = robot.terms(px, py, vx, vy)
    ax = float(a_d[0]) + kd * (float(v_d[0]) - vx) + kp * (float(p_d[0]) - px)
    ay = float(a_d[1]) + kd * (float(v_d[1]) - vy) + kp * (float(p_d[1]) - py)
    fx = mxx * ax + mxy * ay + dxx * vx + dxy * vy
    fy = mxy * ax + myy * ay + dyx * vx + dyy * vy
    # (G^T G)^{-1} F, then u_i = g_i . lambda
    sxx = g[0] * g[0] + g[2] * g[2] + g[4] * g[4] + g[6] * g[6]
    sxy = g[0] * g[1] + g[2] * g[3] + g[4] * g[5] + g[6] * g[7]
    syy = g[1] * g[1] + g[3] * g[3] + g[5] * g[5] + g[7] * g[7]
    lx, ly = solve_sym2(sxx, sxy, syy, fx, fy)
    return np.array([g[0] * lx + g[1] * ly, g[2] * lx + g[3] * ly, g[4] * lx + g[5] * ly, g[6] * lx + g[7] * ly])


class ComputedTorqueController(Controller):
    """Computed torque on measured feedback (``controller.kind = computed_torque``).

    Feedback: y = FK(fb.angle) (least squares over the four encoders) and the
    tool velocity from the drives' velocities by least squares,
    v = (G^T G)^{-1} G^T fb.velocity (no estimator: the drives measure the
    joint rates). Reference time of cycle k is k Ts (cycle 0 = trajectory
    time 0). Torques are limited to u_max by uniform scaling
    (:func:`rtctrl.control.torque_limits.saturate`).
    """

    kind = "computed_torque"

    def __init__(self, robot: Robot, reference: Reference, Ts: float, kp: float = 400.0, kd: float = 40.0,
                 u_max: float | None = None) -> None:
        self.robot, self.reference, self.Ts = robot, reference, float(Ts)
        self.kp, self.kd = float(kp), float(kd)
        self.u_max = float(robot.params.u_max if u_max is None else u_max)
        self._x = np.zeros(4)

    def reset(self, theta0: np.ndarray, t0: float) -> None:
        """Start from the drive angles theta0 (4,) rad (at rest).

        ``t0`` (s, the loop clock at reset) is not used: the reference time of cycle k is k Ts.
        """
        self._x[:2] = self.robot.fk(np.asarray(theta0, dtype=float))
        self._x[2:] = 0.0

    def update(self, k: int, fb: Any, rec: Any) -> np.ndarray:
        """One cycle: FK + LS velocity, computed torque, limiting. RT-safe."""
        x = self._x
        x[:2] = self.robot.fk(fb.angle)
        x[2:] = self.robot.tool_velocity(x[:2], fb.velocity)
        p_d, v_d, a_d = self.reference.sample(k * self.Ts)
        u = computed_torque(self.robot, x, p_d, v_d, a_d, self.kp, self.kd)
        saturate(u, self.u_max)
        if rec is not None:
            rec["y"] = x[:2]
            rec["xhat"] = x
            rec["r"] = p_d
            rec["u_r"] = u
            rec["u_a"] = 0.0
            rec["u"] = u
            rec["solver_status"] = int(SolverStatus.NONE)
            rec["sqrt_j"] = 0.0
        return u
