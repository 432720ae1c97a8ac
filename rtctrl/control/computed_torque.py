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
from rtctrl.control.torque_limits import saturate, saturate_kernel
from rtctrl.record import CONTROL_FIELDS, CONTROL_LAYOUT, SolverStatus, record_bytes, store_control_fields
from rtctrl.model import Robot
from rtctrl.model.dynamics import terms_kernel
from rtctrl.model.kinematics import as_vector4, fk_kernel, leg_kernel, normal_add, solve_sym2, tool_velocity_kernel
from rtctrl.model.trajectory import Reference

_NO_SOLVER = int(SolverStatus.NONE)


def computed_torque(robot: Robot, x: np.ndarray, p_d: np.ndarray, v_d: np.ndarray, a_d: np.ndarray,
                    kp: float, kd: float) -> np.ndarray:
    """Minimum-norm computed torque u (4,) N m (not limited) at the state x (4,).

    p_d, v_d, a_d (2,): desired position (m), velocity (m/s), acceleration
    (m/s^2); kp (1/s^2), kd (1/s): PD gains on the tool error. RT-safe.
    """
    u = np.empty(4)
    computed_torque_into(robot, float(x[0]), float(x[1]), float(x[2]), float(x[3]),
                         (float(p_d[0]), float(p_d[1]), float(v_d[0]), float(v_d[1]), float(a_d[0]), float(a_d[1])),
                         kp, kd, u)
    return u


def computed_torque_into(robot: Robot, px: float, py: float, vx: float, vy: float, ref: tuple[float, ...],
                         kp: float, kd: float, out: np.ndarray) -> None:
    """:func:`computed_torque` of the state (px, py, vx, vy) and the reference ``ref`` = (p_x, p_y,
    v_x, v_y, a_x, a_y) (:meth:`~rtctrl.model.trajectory.Reference.sample_floats`) into ``out`` (4,),
    as floats: one model evaluation (:meth:`~rtctrl.model.dynamics.Dynamics.terms`), no array made.
    RT-safe."""
    mxx, mxy, myy, dxx, dxy, dyx, dyy, g = robot.terms(px, py, vx, vy)
    computed_torque_law(mxx, mxy, myy, dxx, dxy, dyx, dyy, g, px, py, vx, vy, ref, kp, kd, out)


def computed_torque_law(mxx: float, mxy: float, myy: float, dxx: float, dxy: float, dyx: float, dyy: float,
                        g: tuple[float, ...], px: float, py: float, vx: float, vy: float, ref: tuple[float, ...],
                        kp: float, kd: float, out: np.ndarray) -> None:
    """The law on the model terms at the state (M, D = C + G^T B_f G, the rows g of G as
    :meth:`~rtctrl.model.dynamics.Dynamics.terms` gives them) into ``out`` (4,). Scalar
    arithmetic only: :func:`computed_torque_into` runs it in Python, :func:`ct_cycle` compiled
    (the same floats). RT-safe."""
    ax = ref[4] + kd * (ref[2] - vx) + kp * (ref[0] - px)
    ay = ref[5] + kd * (ref[3] - vy) + kp * (ref[1] - py)
    fx = mxx * ax + mxy * ay + dxx * vx + dxy * vy
    fy = mxy * ax + myy * ay + dyx * vx + dyy * vy
    # (G^T G)^{-1} F, then u_i = g_i . lambda
    sxx = g[0] * g[0] + g[2] * g[2] + g[4] * g[4] + g[6] * g[6]
    sxy = g[0] * g[1] + g[2] * g[3] + g[4] * g[5] + g[6] * g[7]
    syy = g[1] * g[1] + g[3] * g[3] + g[5] * g[5] + g[7] * g[7]
    lx, ly = solve_sym2(sxx, sxy, syy, fx, fy)
    out[0] = g[0] * lx + g[1] * ly
    out[1] = g[2] * lx + g[3] * ly
    out[2] = g[4] * lx + g[5] * ly
    out[3] = g[6] * lx + g[7] * ly


#: what :func:`ct_cycle` calls (:func:`rtctrl.jit.compiled`'s ``calls``)
KERNELS = (fk_kernel, tool_velocity_kernel, leg_kernel, solve_sym2, normal_add, terms_kernel, computed_torque_law,
           saturate_kernel, store_control_fields)


def ct_cycle(theta: np.ndarray, theta_dot: np.ndarray, fk_iterations: int, legs: np.ndarray, kin: np.ndarray,
             dyn: np.ndarray, ref: tuple[float, ...], kp: float, kd: float, u_max: float, x: np.ndarray,
             u: np.ndarray, r: np.ndarray, zeros: np.ndarray, layout: np.ndarray, work: np.ndarray,
             rec: np.ndarray) -> bool:
    """The cycle of :class:`ComputedTorqueController` as one compiled call: FK of theta (4,) rad, the
    tool velocity from theta_dot (4,) rad/s, the model terms, the law, the limit, into x (4,) and
    u (4,); the kernels the Python path calls one by one (:func:`~rtctrl.model.kinematics.fk_kernel`,
    :func:`~rtctrl.model.kinematics.tool_velocity_kernel`, :func:`~rtctrl.model.dynamics.terms_kernel`,
    :func:`computed_torque_law`, :func:`~rtctrl.control.torque_limits.saturate_kernel`), in its
    order: the same floats. ``legs, kin, dyn``: :meth:`~rtctrl.model.robot.Robot.kernel_arrays`. Then the
    controller's fields into the record's bytes ``rec`` at ``layout`` (:func:`~rtctrl.record.store_control_fields`;
    r (2,) = the reference position, zeros (4,) = u_a, work (4,) scratch).
    False (x, u, rec untouched) where a pose is singular: the Python path then raises its detailed error."""
    status, px, py = fk_kernel(theta, fk_iterations, legs, kin)
    if status != 0:
        return False
    status, vx, vy = tool_velocity_kernel(px, py, theta_dot, legs, kin)
    if status != 0:
        return False
    t = terms_kernel(px, py, vx, vy, legs, dyn)
    if t[0] != 0.0:
        return False
    x[0] = px
    x[1] = py
    x[2] = vx
    x[3] = vy
    computed_torque_law(t[1], t[2], t[3], t[4], t[5], t[6], t[7], t[8:], px, py, vx, vy, ref, kp, kd, u)
    saturate_kernel(u, u_max)
    r[0] = ref[0]
    r[1] = ref[1]
    store_control_fields(rec, layout, x[:2], x, r, u, zeros, u, _NO_SOLVER, 0.0, work)
    return True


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
        self._p, self._v = self._x[:2], self._x[2:]     # views of the estimate, made once
        self._u = np.zeros(4)
        #: the record last written, its array fields' views (y, xhat, r, u_r, u_a, u) and its bytes (the
        #: compiled cycle's; None: a scratch record): the loop passes one reused record, and a store
        #: into a view costs a fraction of rec[name] = ...
        self._rec: Any = None
        self._fields: tuple[np.ndarray, ...] = ()
        self._rec_bytes = record_bytes(None)
        self._store = (np.zeros(2), np.zeros(4), CONTROL_LAYOUT, np.zeros(4))   # r, u_a, layout, work
        #: the whole cycle as one compiled call (:func:`ct_cycle`) on a compiled model, else None
        self._cycle: Any = None
        if getattr(robot, "compiled", False):
            from rtctrl.jit import compiled

            self._arrays = robot.kernel_arrays()
            home = robot.home_angles()
            robot.tool_velocity(robot.fk(home), np.zeros(4))     # the model's kernels first: linked as they are
            robot.terms(0.0, 0.0, 0.0, 0.0)
            self._cycle = compiled(ct_cycle, home, np.zeros(4), 3, *self._arrays, (0.0,) * 6, self.kp, self.kd,
                                   self.u_max, np.zeros(4), np.zeros(4), np.zeros(2), np.zeros(4), CONTROL_LAYOUT,
                                   np.zeros(4), record_bytes(None), calls=KERNELS)

    def reset(self, theta0: np.ndarray, t0: float) -> None:
        """Start from the drive angles theta0 (4,) rad (at rest).

        ``t0`` (s, the loop clock at reset) is not used: the reference time of cycle k is k Ts.
        """
        self._x[:2] = self.robot.fk(np.asarray(theta0, dtype=float))
        self._x[2:] = 0.0

    def update(self, k: int, fb: Any, rec: Any) -> np.ndarray:
        """One cycle: FK + LS velocity, computed torque, limiting; one compiled call (:func:`ct_cycle`),
        or the pieces (without a compiled model, and to raise the detailed error of a singular pose:
        the same floats either way). RT-safe (the first cycle with a new record makes its field views)."""
        x, u = self._x, self._u
        ref = self.reference.sample_floats(k * self.Ts)
        if rec is not self._rec:
            self._bind(rec)
        cycle = self._cycle
        if cycle is not None and cycle(as_vector4(fb.angle, "fk: drive angles theta"),
                                       as_vector4(fb.velocity, "tool_velocity: drive rates theta_dot"), 3,
                                       *self._arrays, ref, self.kp, self.kd, self.u_max, x, u, *self._store,
                                       self._rec_bytes):
            return u                                      # the kernel stored the record's fields
        robot = self.robot
        robot.fk_into(fb.angle, self._p)
        robot.tool_velocity_into(self._p, fb.velocity, self._v)
        px, py, vx, vy = x.tolist()
        computed_torque_into(robot, px, py, vx, vy, ref, self.kp, self.kd, u)
        saturate(u, self.u_max)
        if rec is not None:
            y, xhat, r, u_r, u_a, u_rec = self._fields
            y[:] = self._p
            xhat[:] = x
            r[0], r[1] = ref[0], ref[1]
            u_r[:] = u
            u_a[:] = 0.0
            u_rec[:] = u
            rec["solver_status"] = _NO_SOLVER
            rec["sqrt_j"] = 0.0
        return u

    def _bind(self, rec: Any) -> None:
        """The field views of the cycle record ``rec``, and its bytes for the compiled cycle
        (:func:`~rtctrl.record.record_bytes`; None: a scratch record). Not RT: once per record object
        (the loop passes one)."""
        self._rec = rec
        if self._cycle is not None:
            self._rec_bytes = record_bytes(rec)
        if rec is not None:
            self._fields = tuple(rec[name] for name in CONTROL_FIELDS[:6])
