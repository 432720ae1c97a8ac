"""Kinematics of the 4-RRR planar robot (spec robot.md §3.3).

Notation: e(a) = (cos a, sin a), e_perp(a) = (-sin a, cos a). Leg i has its
drive at A_i, driven angle theta_i (proximal arm l1), passive absolute angle
psi_i (distal arm l2), elbow B_i = A_i + l1 e(theta_i), and closes the loop
A_i + l1 e(theta_i) + l2 e(psi_i) = p.

The functions here are the clear, vectorised reference path: they accept
any number of poses p of shape (..., 2) and return per-leg arrays (..., 4).
The single-pose paths are scalar: :meth:`Kinematics.legs_scalar` in Python, and the
per-cycle ones compiled by numba (:mod:`rtctrl.jit`): :meth:`Kinematics.fk`
(:func:`fk_kernel`) and :meth:`Kinematics.tool_velocity` (:func:`tool_velocity_kernel`
with :func:`leg_kernel`), the arithmetic of the Python code they replaced in its order
(bitwise its results, tested). The fast single-state path of the dynamics
(:mod:`rtctrl.model.dynamics`) repeats the inverse kinematics in scalar form for speed
and is tested against this module.

Inverse kinematics without trigonometry: with d = p - A_i, r^2 = |d|^2,
cos(alpha) = (l1^2 + r^2 - l2^2) / (2 l1 r) and theta = phi + sigma alpha
(phi = atan2(d)),
    e(theta) = (cos(alpha)/r) d + sigma (sin(alpha)/r) E d,   E = [[0, -1], [1, 0]],
    e(psi)   = (d - l1 e(theta)) / l2,
    sin(beta) = e(theta) x e(psi),  cos(beta) = e(theta) . e(psi),   beta = psi - theta.
"""
from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple

import numpy as np

from rtctrl.errors import ModelError, SingularPoseError, UnreachablePoseError
from rtctrl.model.params import RobotParams


class LegGeometry(NamedTuple):
    """Per-leg unit vectors of a batch of poses; every field has shape (..., 4)."""

    cos_theta: np.ndarray
    sin_theta: np.ndarray
    cos_psi: np.ndarray
    sin_psi: np.ndarray
    sin_beta: np.ndarray
    cos_beta: np.ndarray


def _wrap(a: np.ndarray | float) -> np.ndarray | float:
    """Angle(s) wrapped into [-pi, pi) (plain float arithmetic for a float)."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def solve_sym2(a00: float, a01: float, a11: float, b0: float, b1: float) -> tuple[float, float]:
    """Solution (x0, x1) of [[a00, a01], [a01, a11]] x = (b0, b1) by Cramer's rule (scalar, RT-safe).

    The one 2x2 solve of the scalar fast paths (normal equations, M^{-1} f); the
    caller guarantees a nonsingular matrix.
    """
    det = a00 * a11 - a01 * a01
    return (a11 * b0 - a01 * b1) / det, (a00 * b1 - a01 * b0) / det


def normal_add(a00: float, a01: float, a11: float, b0: float, b1: float, gx: float, gy: float,
               r: float) -> tuple[float, float, float, float, float]:
    """The normal equations [[a00, a01], [a01, a11]] x = (b0, b1) of a 2-unknown least-squares problem
    with the row (gx, gy) and right-hand side r added: (a00 + gx², a01 + gx gy, a11 + gy², b0 + gx r,
    b1 + gy r). Scalar, RT-safe; for :func:`solve_sym2`."""
    return a00 + gx * gx, a01 + gx * gy, a11 + gy * gy, b0 + gx * r, b1 + gy * r


class Kinematics:
    """Geometry of the robot: IK, FK, drive and leg Jacobians, workspace checks.

    Angles returned by :meth:`ik` are continuous over the reachable set: each
    lies within +-pi of the leg's angle at the home pose p = 0 (so leg 4 reads
    about +191.5 deg at the centre, as in the spec, and never jumps by 2 pi).
    """

    def __init__(self, params: RobotParams | None = None) -> None:
        self.params = params if params is not None else RobotParams()
        p = self.params
        a = p.a
        #: drive positions A_i (4, 2) m
        self.anchors = np.array([[a, a], [-a, a], [-a, -a], [a, -a]], dtype=float)
        self.l1, self.l2 = float(p.l1), float(p.l2)
        self.sigma = np.array(p.elbow, dtype=float)
        self.r_min, self.r_max = abs(self.l1 - self.l2), self.l1 + self.l2
        # home-pose angles in the spec's convention theta = phi + sigma*alpha, phi = atan2(p - A_i)
        home = self.legs(np.zeros(2))
        phi = np.arctan2(-self.anchors[:, 1], -self.anchors[:, 0])
        self._theta_home = phi + _wrap(np.arctan2(home.sin_theta, home.cos_theta) - phi)
        self._psi_home = np.arctan2(home.sin_psi, home.cos_psi)
        #: constants of the scalar IK: l1^2 - l2^2 and 2 l1 (computed once, rounded as inline)
        self._ik_c0, self._ik_c1 = self.l1 * self.l1 - self.l2 * self.l2, 2.0 * self.l1
        #: per-leg constants of the scalar path: (A_x, A_y, sigma, theta_home)
        self._legs = tuple((float(self.anchors[i, 0]), float(self.anchors[i, 1]), float(self.sigma[i]),
                            float(self._theta_home[i])) for i in range(4))
        #: the compiled kernels' model: legs (4, 4) rows (A_x, A_y, sigma, theta_home) (shared with
        #: :mod:`rtctrl.model.dynamics`) and the constants (l1, l2, l1^2 - l2^2, 2 l1, sin_beta_min) (5,)
        self._kernel_legs = np.array(self._legs, dtype=float)
        self._kernel_k = np.array([self.l1, self.l2, self._ik_c0, self._ik_c1, self.params.sin_beta_min])
        # fk_kernel, tool_velocity_kernel: compiled at the first fk() / tool_velocity() (not RT)
        self._fk: Callable[..., Any] | None = None
        self._tool_velocity: Callable[..., Any] | None = None
        self._compile = True                 # False in a pickled copy (__getstate__): the kernels' Python source

    #: attributes holding compiled kernels, left out of a pickle (:meth:`__getstate__`)
    _COMPILED_ATTRS: tuple[str, ...] = ("_fk", "_tool_velocity")

    def __getstate__(self) -> dict[str, Any]:
        """The state without the compiled kernels, as a model that runs their Python source. numba
        pickles a dispatcher without its cache link (the receiver would compile it again: seconds),
        and the one receiver, the telemetry sidecar's scene (niced, beside the loop, FK at the scene
        rate), needs no numba: the kernels are plain Python, the same floats (tested), ~10x slower.
        A process that needs the model at cycle speed makes its own."""
        state = self.__dict__.copy()
        for name in self._COMPILED_ATTRS:
            state[name] = None
        state["_compile"] = False
        return state

    def _kernel(self, fn: Callable[..., Any], *warm_args: Any, calls: tuple[Callable[..., Any], ...] = ()
                ) -> Callable[..., Any]:
        """``fn`` compiled (:func:`rtctrl.jit.compiled`, which also warms it with ``warm_args``), or ``fn``
        itself in a pickled copy (:meth:`__getstate__`). Not RT."""
        if not self._compile:
            return fn
        from rtctrl.jit import compiled

        return compiled(fn, *warm_args, calls=calls)

    def legs_scalar(self, px: float, py: float) -> list[tuple]:
        """Scalar IK of the four legs at one pose: per leg (cos theta, sin theta, cos psi, sin psi,
        sin beta, cos beta); raises like :meth:`legs`. RT-safe.

        The single-pose fast path (plain float arithmetic, ~15 ns per operation against
        ~0.5 us per numpy call on a length-4 array); the formulas of :meth:`legs`.
        The compiled kernels (:func:`leg_kernel`, one leg; :func:`~rtctrl.model.dynamics.rk4_zoh`,
        ``terms_kernel``) repeat them, operation for operation (bitwise-tested); this form stays
        for the detailed error path and the Python callers.
        """
        l1, l2, c0, c1, sb_min = self.l1, self.l2, self._ik_c0, self._ik_c1, self.params.sin_beta_min
        out = []
        for ax, ay, sg, _ in self._legs:
            dx, dy = px - ax, py - ay
            r2 = dx * dx + dy * dy
            ca = (c0 + r2) / (c1 * r2)
            s2 = 1.0 / r2 - ca * ca
            sb = 0.0
            if s2 > 0.0:
                sa = sg * math.sqrt(s2)
                ct, st = ca * dx - sa * dy, ca * dy + sa * dx
                cp, sp = (dx - l1 * ct) / l2, (dy - l1 * st) / l2
                sb = ct * sp - st * cp
            if not s2 > 0.0 or abs(sb) < sb_min:
                self.legs(np.array([px, py]))          # raises the detailed error
                # only reached if rounding differs between the two paths at the threshold
                cls = UnreachablePoseError if not s2 > 0.0 else SingularPoseError
                raise cls(f"pose p = ({px:.6g}, {py:.6g}) m: a leg is out of reach or singular")
            out.append((ct, st, cp, sp, sb, ct * cp + st * sp))
        return out

    # ------------------------------------------------------------------ legs
    def legs(self, p: np.ndarray) -> LegGeometry:
        """Per-leg geometry of pose(s) p (..., 2) m.

        Raises :class:`UnreachablePoseError` if a leg cannot reach a pose and
        :class:`SingularPoseError` if a leg is stretched/folded
        (|sin beta| < robot.sin_beta_min); the message names the pose and leg.
        """
        p = np.asarray(p, dtype=float)
        if p.shape[-1:] != (2,):
            raise ModelError(f"pose must have shape (..., 2), got {p.shape}")
        dx = p[..., 0:1] - self.anchors[:, 0]
        dy = p[..., 1:2] - self.anchors[:, 1]
        r2 = dx * dx + dy * dy
        with np.errstate(divide="ignore", invalid="ignore"):
            ca = (self.l1 ** 2 - self.l2 ** 2 + r2) / (2.0 * self.l1 * r2)
            s2 = 1.0 / r2 - ca * ca
        bad = ~(s2 > 0.0)
        if bad.any():
            idx = tuple(np.argwhere(bad)[0])
            raise UnreachablePoseError(self._describe(p, idx, np.sqrt(r2[idx]), "cannot reach"))
        sa = self.sigma * np.sqrt(s2)
        ct, st = ca * dx - sa * dy, ca * dy + sa * dx
        cp, sp = (dx - self.l1 * ct) / self.l2, (dy - self.l1 * st) / self.l2
        sb = ct * sp - st * cp
        cb = ct * cp + st * sp
        sing = np.abs(sb) < self.params.sin_beta_min
        if sing.any():
            idx = tuple(np.argwhere(sing)[0])
            raise SingularPoseError(self._describe(p, idx, np.sqrt(r2[idx]),
                                                   f"is singular (|sin beta| = {abs(sb[idx]):.3g}, stretched or "
                                                   f"folded) at"))
        return LegGeometry(ct, st, cp, sp, sb, cb)

    def _describe(self, p: np.ndarray, idx: tuple, r: float, what: str) -> str:
        point = p[idx[:-1]] if p.ndim > 1 else p
        leg = idx[-1]
        where = f" (point {idx[0]} of the batch)" if p.ndim > 1 else ""
        return (f"leg {leg + 1} {what} pose p = ({point[0]:.6g}, {point[1]:.6g}) m{where}: distance "
                f"{r:.6g} m from its drive A{leg + 1}, reach is ({self.r_min:.6g}, {self.r_max:.6g}) m")

    # ------------------------------------------------------------------ IK / FK
    def ik(self, p: np.ndarray) -> np.ndarray:
        """Drive angles theta (..., 4) rad of pose(s) p (..., 2) m; a single pose takes the scalar path (RT-safe)."""
        p = np.asarray(p, dtype=float)
        if p.shape == (2,):
            out = np.empty(4)
            for i, (g, leg) in enumerate(zip(self.legs_scalar(float(p[0]), float(p[1])), self._legs)):
                out[i] = leg[3] + _wrap(math.atan2(g[1], g[0]) - leg[3])
            return out
        g = self.legs(p)
        return self._theta_home + _wrap(np.arctan2(g.sin_theta, g.cos_theta) - self._theta_home)

    def passive_angles(self, p: np.ndarray) -> np.ndarray:
        """Absolute distal-arm angles psi (..., 4) rad of pose(s) p (..., 2) m."""
        g = self.legs(p)
        return self._psi_home + _wrap(np.arctan2(g.sin_psi, g.cos_psi) - self._psi_home)

    def loop_closure(self, theta: np.ndarray, psi: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Residuals Phi_i = A_i + l1 e(theta_i) + l2 e(psi_i) - p, shape (..., 4, 2) m."""
        c = np.stack([np.cos(theta), np.sin(theta)], axis=-1)
        e = np.stack([np.cos(psi), np.sin(psi)], axis=-1)
        return self.anchors + self.l1 * c + self.l2 * e - np.asarray(p, dtype=float)[..., None, :]

    def home_angles(self) -> np.ndarray:
        """The drive angles theta (4,) rad at the home pose p = 0 (a new array): a regular pose, on
        which the compiled kernels are warmed before the first cycle."""
        return self._theta_home.copy()

    def fk(self, theta: np.ndarray, iterations: int = 3) -> np.ndarray:
        """Tool position p (2,) m (a new array) from the four drive angles theta (4,) rad.

        The elbows B_i = A_i + l1 e(theta_i) lie at distance l2 from p. Circle 1
        subtracted from circles 2..4 gives the linear least-squares problem
        2 (B_i - B_1)^T p = |B_i|^2 - |B_1|^2 (3 equations, 2 unknowns); its
        solution is refined by ``iterations`` Gauss-Newton steps on the four
        residuals |p - B_i| - l2 (all legs weighted equally; only matters for
        noisy angles). RT-safe: one compiled call (:func:`fk_kernel`) and the output
        array; the first call in a process compiles it or loads it from the cache (not RT;
        the loop's warm-up makes it before the first cycle). Raises
        :class:`SingularPoseError` naming the angles where the elbows are on one line,
        :class:`ModelError` for theta not of shape (4,).
        """
        out = np.empty(2)
        self.fk_into(theta, out, iterations)
        return out

    def fk_into(self, theta: np.ndarray, out: np.ndarray, iterations: int = 3) -> None:
        """:meth:`fk` into ``out`` (2,) (any writable sequence of 2 floats, e.g. a view x[:2]; left as
        it was when fk raises): no array allocated for a C-contiguous float64 theta. RT-safe (as
        :meth:`fk`)."""
        if self._fk is None:
            self._fk = self._kernel(fk_kernel, self.home_angles(), 3, self._kernel_legs, self._kernel_k,
                                    calls=(solve_sym2, normal_add))
        t = as_vector4(theta, "fk: drive angles theta")
        status, px, py = self._fk(t, iterations, self._kernel_legs, self._kernel_k)
        if status:
            raise SingularPoseError(f"fk: drive angles theta = {np.round(t, 6).tolist()} rad "
                                    f"put the elbows on one line; the tool position is not determined")
        out[0], out[1] = px, py

    # ------------------------------------------------------------------ Jacobians
    def drive_jacobian(self, p: np.ndarray) -> np.ndarray:
        """G = d theta / d p (..., 4, 2): rows g_i^T = e(psi_i)^T / (l1 sin beta_i); theta_dot = G p_dot.

        A single pose takes the scalar path (RT-safe).
        """
        p = np.asarray(p, dtype=float)
        if p.shape == (2,):
            return np.array(self.drive_rows(float(p[0]), float(p[1])))
        g = self.legs(p)
        q = 1.0 / (self.l1 * g.sin_beta)
        return np.stack([g.cos_psi * q, g.sin_psi * q], axis=-1)

    def drive_rows(self, px: float, py: float) -> list[tuple[float, float]]:
        """Rows g_i = e(psi_i) / (l1 sin beta_i) of G at one pose, as float pairs. RT-safe."""
        rows = []
        for g in self.legs_scalar(px, py):
            q = 1.0 / (self.l1 * g[4])
            rows.append((g[2] * q, g[3] * q))
        return rows

    def sensors_into(self, px: float, py: float, theta: np.ndarray, G: np.ndarray) -> None:
        """Drive angles (:meth:`ik`) into theta (4,) and drive Jacobian (:meth:`drive_jacobian`) into
        G (4, 2) at one pose from one :meth:`legs_scalar`, the same values as the two calls. RT-safe."""
        l1 = self.l1
        for i, (g, leg) in enumerate(zip(self.legs_scalar(px, py), self._legs)):
            theta[i] = leg[3] + _wrap(math.atan2(g[1], g[0]) - leg[3])
            q = 1.0 / (l1 * g[4])
            G[i, 0], G[i, 1] = g[2] * q, g[3] * q

    def tool_velocity(self, p: np.ndarray, theta_dot: np.ndarray) -> np.ndarray:
        """Least-squares tool velocity v (2,) m/s = (G^T G)^{-1} G^T theta_dot (a new array) at the pose
        p (2,) m from the 4 drive rates theta_dot (4,) rad/s, G the drive Jacobian (:meth:`drive_rows`).

        RT-safe: one compiled call (:func:`tool_velocity_kernel`) and the output array; the first
        call in a process compiles it or loads it from the cache (not RT; the loop's warm-up makes
        it before the first cycle). Raises like :meth:`legs` where a leg is out of reach or
        singular, :class:`ModelError` for theta_dot not of shape (4,).
        """
        out = np.empty(2)
        self.tool_velocity_into(p, theta_dot, out)
        return out

    def tool_velocity_into(self, p: np.ndarray, theta_dot: np.ndarray, out: np.ndarray) -> None:
        """:meth:`tool_velocity` into ``out`` (2,) (any writable sequence of 2 floats, e.g. a view
        x[2:]; left as it was when it raises): no array allocated for a C-contiguous float64
        theta_dot. RT-safe (as :meth:`tool_velocity`)."""
        if self._tool_velocity is None:
            self._tool_velocity = self._kernel(tool_velocity_kernel, 0.0, 0.0, np.zeros(4), self._kernel_legs,
                                               self._kernel_k, calls=(leg_kernel, solve_sym2, normal_add))
        px, py = float(p[0]), float(p[1])
        status, vx, vy = self._tool_velocity(px, py, as_vector4(theta_dot, "tool_velocity: drive rates theta_dot"),
                                             self._kernel_legs, self._kernel_k)
        if status:
            self.legs_scalar(px, py)                   # raises the detailed error
            raise SingularPoseError(f"pose p = ({px:.6g}, {py:.6g}) m: a leg is out of reach or singular")
        out[0], out[1] = vx, vy

    def leg_jacobians(self, p: np.ndarray) -> np.ndarray:
        """J_i = K_i^{-1} (..., 4, 2, 2) with (theta_dot_i, psi_dot_i) = J_i p_dot.

        J_i = 1/(l1 l2 sin beta_i) [[l2 cos psi_i, l2 sin psi_i], [-l1 cos theta_i, -l1 sin theta_i]].
        """
        g = self.legs(p)
        q1 = 1.0 / (self.l1 * g.sin_beta)
        q2 = -1.0 / (self.l2 * g.sin_beta)
        row1 = np.stack([g.cos_psi * q1, g.sin_psi * q1], axis=-1)
        row2 = np.stack([g.cos_theta * q2, g.sin_theta * q2], axis=-1)
        return np.stack([row1, row2], axis=-2)

    # ------------------------------------------------------------------ workspace
    def workspace_margin(self, points: np.ndarray) -> float:
        """Smallest distance (m) of the points (n, 2) to any workspace bound; < 0 means outside.

        Bounds: the square |x|, |y| <= robot.workspace_half and each leg's
        reach |l1 - l2| < |p - A_i| < l1 + l2.
        """
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        square = self.params.workspace_half - np.abs(pts)
        r = np.linalg.norm(pts[:, None, :] - self.anchors, axis=-1)
        return float(min(square.min(), (r - self.r_min).min(), (self.r_max - r).min()))

    def check_workspace(self, points: np.ndarray) -> None:
        """Raise a :class:`ModelError` subclass naming the first point (and leg) outside the workspace.

        Checks the square |x|, |y| <= robot.workspace_half, then the per-leg
        reach and singularity via :meth:`legs`. Used by the config validator on
        the reference path.
        """
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        w = self.params.workspace_half
        out = np.abs(pts) > w
        if out.any():
            i = int(np.argwhere(out.any(axis=1))[0, 0])
            raise UnreachablePoseError(f"pose p = ({pts[i, 0]:.6g}, {pts[i, 1]:.6g}) m (point {i}) is outside the "
                                       f"workspace square |x|, |y| <= {w:g} m")
        self.legs(pts)


# ---------------------------------------------------------------------- compiled kernels
# Plain Python functions of floats and float64 arrays, compiled by :func:`rtctrl.jit.compiled`;
# ``legs`` (4, 4) and ``k`` (5,) are :attr:`Kinematics._kernel_legs` / ``_kernel_k``. Each is the
# arithmetic of the Python method it serves, operation for operation and in its order, so the
# compiled results are bitwise those of the interpreted kernel and of that method (tested in
# tests/test_kinematics_compiled.py).

def as_vector4(a: Any, what: str) -> np.ndarray:
    """``a`` as the C-contiguous float64 (4,) array the kernels are compiled for (``a`` itself when it
    is one: no copy); raises :class:`ModelError` naming ``what`` for another shape. A read-only
    array (e.g. ``np.frombuffer``) is another numba type: its first call compiles a second
    version (seconds), so the RT callers pass writable arrays."""
    v = np.ascontiguousarray(a, dtype=float)
    if v.shape != (4,):
        raise ModelError(f"{what} must have shape (4,), got {v.shape}")
    return v


def leg_kernel(px: float, py: float, i: int, legs: np.ndarray, k: np.ndarray) -> tuple[int, float, float, float,
                                                                                          float, float, float]:
    """Leg i of :meth:`Kinematics.legs_scalar` at the pose (px, py) m: (status, cos theta, sin theta,
    cos psi, sin psi, sin beta, cos beta), status 0; 1 (the rest 0) where the leg is out of reach,
    2 where it is singular (|sin beta| < sin_beta_min). Scalar, no allocation. The same leg
    arithmetic is inline in :mod:`rtctrl.model.dynamics`' kernels (written when a kernel could call
    only kernels of its own file); the bitwise tests tie the copies together."""
    l1, l2, c0, c1 = k[0], k[1], k[2], k[3]
    dx, dy = px - legs[i, 0], py - legs[i, 1]
    r2 = dx * dx + dy * dy
    ca = (c0 + r2) / (c1 * r2)
    s2 = 1.0 / r2 - ca * ca
    if not s2 > 0.0:
        return 1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    sa = legs[i, 2] * math.sqrt(s2)
    ct, st = ca * dx - sa * dy, ca * dy + sa * dx
    cp, sp = (dx - l1 * ct) / l2, (dy - l1 * st) / l2
    sb = ct * sp - st * cp
    if abs(sb) < k[4]:
        return 2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    return 0, ct, st, cp, sp, sb, ct * cp + st * sp


def tool_velocity_kernel(px: float, py: float, theta_dot: np.ndarray, legs: np.ndarray,
                         k: np.ndarray) -> tuple[int, float, float]:
    """:meth:`Kinematics.tool_velocity` at the pose (px, py) m from theta_dot (4,) rad/s: (status, vx,
    vy), status 0, or that of :func:`leg_kernel` (vx = vy = 0) for the first leg out of reach or
    singular. The rows g_i = e(psi_i) / (l1 sin beta_i) of :meth:`Kinematics.drive_rows`, then the
    normal equations (G^T G) v = G^T theta_dot solved by :func:`solve_sym2`. No allocation."""
    l1 = k[0]
    sxx = sxy = syy = rx = ry = 0.0
    for i in range(4):
        status, _, _, cp, sp, sb, _ = leg_kernel(px, py, i, legs, k)
        if status:
            return status, 0.0, 0.0
        q = 1.0 / (l1 * sb)
        sxx, sxy, syy, rx, ry = normal_add(sxx, sxy, syy, rx, ry, cp * q, sp * q, theta_dot[i])
    vx, vy = solve_sym2(sxx, sxy, syy, rx, ry)
    return 0, vx, vy


def fk_kernel(theta: np.ndarray, iterations: int, legs: np.ndarray, k: np.ndarray) -> tuple[int, float, float]:
    """:meth:`Kinematics.fk` of theta (4,) rad: (status, px, py), status 0, or 1 (px = py = 0) where the
    elbows are (numerically) on one line. The elbows B_i = A_i + l1 e(theta_i), the normal
    equations of 2 (B_i - B_1)^T p = |B_i|^2 - |B_1|^2 (i = 2..4), then ``iterations`` Gauss-Newton
    steps on the residuals |p - B_i| - l2. No allocation (the elbows in two tuples)."""
    l1, l2 = k[0], k[1]
    bx = (legs[0, 0] + l1 * math.cos(theta[0]), legs[1, 0] + l1 * math.cos(theta[1]),
          legs[2, 0] + l1 * math.cos(theta[2]), legs[3, 0] + l1 * math.cos(theta[3]))
    by = (legs[0, 1] + l1 * math.sin(theta[0]), legs[1, 1] + l1 * math.sin(theta[1]),
          legs[2, 1] + l1 * math.sin(theta[2]), legs[3, 1] + l1 * math.sin(theta[3]))
    # normal equations of the linear LS problem
    n00 = n01 = n11 = r0 = r1 = 0.0
    q1 = bx[0] * bx[0] + by[0] * by[0]
    for i in range(1, 4):
        ax, ay = 2.0 * (bx[i] - bx[0]), 2.0 * (by[i] - by[0])
        n00, n01, n11, r0, r1 = normal_add(n00, n01, n11, r0, r1, ax, ay, bx[i] * bx[i] + by[i] * by[i] - q1)
    if not n00 * n11 - n01 * n01 > 1e-12 * (n00 + n11) ** 2:
        return 1, 0.0, 0.0
    px, py = solve_sym2(n00, n01, n11, r0, r1)
    for _ in range(iterations):
        h00 = h01 = h11 = g0 = g1 = 0.0
        for i in range(4):
            ex, ey = px - bx[i], py - by[i]
            dist = math.sqrt(ex * ex + ey * ey)
            h00, h01, h11, g0, g1 = normal_add(h00, h01, h11, g0, g1, ex / dist, ey / dist, dist - l2)
        dx, dy = solve_sym2(h00, h01, h11, g0, g1)
        px -= dx
        py -= dy
    return 0, px, py
