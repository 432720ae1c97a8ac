"""The H_a laws of the paper: the reference law (eq. 3), the attenuation controller (eq. 8)
and the reference's nominal trajectory (x*, u*) about which the output-feedback and preview laws act.

Gains come from the offline designs (:mod:`rtctrl.aniso`); nothing here solves anything.
"""
from __future__ import annotations

from typing import Any

import numpy as np


class ReferenceLaw:
    """u = K_x x̂ + K_r r (paper eq. 3; H2, H∞ or H_a gains), K_x (m,n), K_r (m,p)."""

    def __init__(self, K_x: np.ndarray, K_r: np.ndarray) -> None:
        self.K_x = np.array(K_x, dtype=float)
        self.K_r = np.array(K_r, dtype=float).reshape(self.K_x.shape[0], -1)

    def __call__(self, x: np.ndarray, r: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Write K_x x (n,) + K_r r (p,) into ``out`` (m,) and return it. RT-safe."""
        np.matmul(self.K_x, x, out=out)
        out += self.K_r @ r
        return out


class AttenuationController:
    """Dynamic output feedback on the deviation δy (paper eq. 8), ξ_0 = 0::

        ξ_{k+1} = A_c ξ_k + B_c δy_k,     u_a,k = C_c ξ_k + D_c δy_k

    A_c (n_c,n_c), B_c (n_c,p), C_c (m,n_c), D_c (m,p). :meth:`output` then :meth:`advance`
    once per cycle with the same δy. RT-safe.
    """

    def __init__(self, A_c: np.ndarray, B_c: np.ndarray, C_c: np.ndarray, D_c: np.ndarray) -> None:
        self.A_c = np.array(A_c, dtype=float)
        self.B_c = np.array(B_c, dtype=float)
        self.C_c = np.array(C_c, dtype=float)
        self.D_c = np.array(D_c, dtype=float)
        self.xi = np.zeros(self.A_c.shape[0])
        self._t = np.zeros_like(self.xi)

    def reset(self) -> None:
        """ξ ← 0 (the ξ_0 = 0 of eq. 8). RT-safe."""
        self.xi[:] = 0.0

    def output(self, dy: np.ndarray, out: np.ndarray) -> np.ndarray:
        """u_a = C_c ξ + D_c δy written into ``out`` (m,). RT-safe."""
        np.matmul(self.C_c, self.xi, out=out)
        out += self.D_c @ dy
        return out

    def advance(self, dy: np.ndarray) -> None:
        """ξ ← A_c ξ + B_c δy. RT-safe."""
        np.matmul(self.A_c, self.xi, out=self._t)
        self._t += self.B_c @ dy
        self.xi[:] = self._t


class NominalTrajectory:
    """The reference's nominal state and input of the model (the x*, u* of paper eqs. 1 and 7).

    For the tool reference r(t) with velocity ṙ(t) and the state x = [p; v] (p = C x, v the
    velocity rows), per sample k (t = k Ts)::

        x*_k = [r_k; ṙ_k]
        u*_k = B_v⁺ (ṙ_{k+1} − [A x*_k]_v),     (A, B) = the ZOH model at x*_k, B_v = its velocity rows

    i.e. the minimum-norm torque whose ZOH step reproduces the reference velocity exactly;
    the position rows then match to the defect d_k = r_{k+1} − [A x*_k + B u*_k]_p = O(Ts³ r⃛)
    (the ZOH of the exact SDC form; :meth:`defect`). The deviation δx = x − x* then obeys the
    deviation system (7), δx⁺ = A δx + B (u − u*) + B_w w − d, so any law acting on δx or
    δy = y − C x* tracks r with the loop its design certifies and no reference lag. Before
    the motion and after it x* is at rest and u* = 0 (no gravity: every rest point is an
    equilibrium). Shapes: X (K+1, n), U (K, m). :meth:`tabulate` is not RT; :meth:`index`
    and the tables are read RT-safely.
    """

    def __init__(self, robot: Any, reference: Any, Ts: float, p: int = 2) -> None:
        self.robot = robot
        self.reference = reference
        self.Ts = float(Ts)
        self.p = int(p)
        self.X = np.zeros((0, 2 * self.p))
        self.U = np.zeros((0, 4))
        self.D = np.zeros((0, self.p))

    def tabulate(self, n: int) -> None:
        """x*_0..x*_n, u*_0..u*_{n-1} and the defects (skipped when already that long). Not RT."""
        if self.U.shape[0] >= n:
            return
        p = self.p
        X = np.zeros((n + 1, 2 * p))
        for k in range(n + 1):
            pos, vel, _ = self.reference.sample(k * self.Ts)
            X[k, :p], X[k, p:] = pos, vel
        A, B = np.zeros((2 * p, 2 * p)), np.zeros((2 * p, 4))
        U, D = np.zeros((n, 4)), np.zeros((n, p))
        moving = np.flatnonzero(np.any(X[:-1, p:] != 0.0, axis=1) | np.any(X[1:, p:] != 0.0, axis=1))
        for j in moving.tolist():                             # at rest: x* an equilibrium, u* = 0
            self.robot.sdc_discrete_into(X[j], self.Ts, A, B)
            ax = A @ X[j]
            Bv = B[p:]
            U[j] = Bv.T @ np.linalg.solve(Bv @ Bv.T, X[j + 1, p:] - ax[p:])   # minimum norm
            D[j] = X[j + 1, :p] - ax[:p] - B[:p] @ U[j]
        self.X, self.U, self.D = X, U, D

    def index(self, k: int) -> int:
        """Table row of sample k: clamped to the table (the reference holds still beyond it). RT-safe."""
        return min(max(k, 0), self.U.shape[0] - 1)

    def defect(self) -> float:
        """max_k |d_k| (m): how far the nominal is from an exact model trajectory."""
        return float(np.abs(self.D).max()) if self.D.size else 0.0
