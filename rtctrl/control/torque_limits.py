"""Torque limiting: every command leaves the controller inside |u_i| <= u_max.

Strategies (``controller.torque_limit``):

* ``box`` (MPC kinds, default): when the unconstrained first move violates the box, solve
  the MPC problem with the box on the applied move, exactly, through its condensed
  4-variable QP (see :mod:`rtctrl.control.mpc`) within ``controller.box_max_iter``
  active-set iterations; on a budget overrun fall back to :func:`saturate`.
* ``saturate``: scale the whole command by one factor so that the largest drive torque
  equals the limit. One factor keeps the direction of u, hence of the generalised force
  Gᵀu at the tool (the over-actuated robot keeps pushing the same way, only weaker).

The linear laws (ha, h2, hinf) always use :func:`saturate`.
"""
from __future__ import annotations

import numpy as np

from rtctrl.control.mpc import MpcProblem, box_qp
from rtctrl.errors import ControlError
from rtctrl.record import SolverStatus

STRATEGIES = ("box", "saturate")


def saturate(u: np.ndarray, u_max: float) -> float:
    """Scale u (m,) in place by s = min(1, u_max / max|u_i|); returns s. RT-safe.

    A non-finite u is left as it is (the supervisor stops on it).
    """
    peak = max(map(abs, u.tolist()))                        # 4 floats: cheaper than numpy here
    if peak > u_max:
        s = u_max / peak
        u *= s
        return s
    return 1.0


class TorqueLimiter:
    """Applies the configured strategy to the first move of an MPC solve. RT-safe."""

    def __init__(self, u_max: float, strategy: str = "box", max_iter: int = 8) -> None:
        if strategy not in STRATEGIES:
            raise ControlError(f"unknown torque-limit strategy {strategy!r} (known: {', '.join(STRATEGIES)})")
        self.u_max = float(u_max)
        self.strategy = strategy
        self.max_iter = int(max_iter)

    def limit_first_move(self, problem: MpcProblem, u: np.ndarray, offset: np.ndarray | None,
                         sqrt_j: float) -> tuple[int, float]:
        """Limit the first move u (m,) of ``problem``'s last solve in place.

        ``offset`` (m,) is a torque added after the MPC (u_a of eq. 30; None = 0): the box
        on u is then [−u_max − offset, u_max − offset] so that u + offset is within limits.
        Returns (SolverStatus code, sqrt(J) at the returned move).
        """
        lim = self.u_max
        if offset is None:
            if max(map(abs, u.tolist())) <= lim:
                return int(SolverStatus.OPTIMAL), sqrt_j
            lb = np.full(u.shape[0], -lim)
            ub = np.full(u.shape[0], lim)
        else:
            lb = -lim - offset
            ub = lim - offset
            if bool(np.all(u >= lb)) and bool(np.all(u <= ub)):
                return int(SolverStatus.OPTIMAL), sqrt_j
        u_star = u.copy()
        if self.strategy == "box":
            S = problem.first_move_hessian()
            v, ok = box_qp(S, u_star, lb, ub, self.max_iter)
            if ok:
                u[:] = v
                d = v - u_star
                return int(SolverStatus.OPTIMAL), float(np.sqrt(sqrt_j ** 2 + float(d @ S @ d)))
        if offset is None:
            saturate(u, lim)
        else:                       # keep the direction of the total u + offset
            tot = u + offset
            saturate(tot, lim)
            u[:] = tot - offset
        S = problem.first_move_hessian()
        d = u - u_star
        return int(SolverStatus.SATURATED), float(np.sqrt(sqrt_j ** 2 + float(d @ S @ d)))
