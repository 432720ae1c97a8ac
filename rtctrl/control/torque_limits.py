"""Torque limiting: every command leaves the controller inside |u_i| <= u_max.

Strategies (``controller.torque_limit``):

* ``box`` (MPC kinds, default): when the unconstrained first move violates the box, solve
  the MPC problem with the box on the applied move, exactly, through its condensed
  4-variable QP (see :mod:`rtctrl.control.mpc`) within ``controller.box_max_iter``
  active-set iterations; on a budget overrun fall back to :func:`saturate`.
* ``saturate``: scale the whole command by one factor so that the largest drive torque
  equals the limit. One factor keeps the direction of u, hence of the generalised force
  Gᵀu at the tool (the over-actuated robot keeps pushing the same way, only weaker).

Which moves the box binds (``controller.limits``, with ``box``):

* ``first_move`` (default): the applied move only, as above; the later moves of the plan
  may exceed the box (they are re-planned every cycle).
* ``horizon``: |u_{k+j}| <= u_max on all N moves: when the unconstrained plan violates the
  box, the box-constrained QP min UᵀHU − 2gᵀU (H, g of
  :class:`~rtctrl.control.condensed.CondensedProblem`) is solved exactly by DAQP (a dual
  active-set method, workspace allocated once, warm-started with the last cycle's active
  set); on a failure or budget overrun the first-move limit above is applied instead.

The linear laws (ha, h2, hinf) always use :func:`saturate`.
"""
from __future__ import annotations

import numpy as np

from rtctrl.control.mpc import MpcProblem, box_qp
from rtctrl.errors import ControlError
from rtctrl.record import SolverStatus

STRATEGIES = ("box", "saturate")
LIMITS = ("first_move", "horizon")
_OPTIMAL = int(SolverStatus.OPTIMAL)       # once: int() of the IntEnum member is a call per cycle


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


def saturate_kernel(u: np.ndarray, u_max: float) -> None:
    """:func:`saturate` for compiled callers (:func:`~rtctrl.control.computed_torque.ct_cycle`):
    the same peak (``max`` keeps the first of equal or unordered values: NaN first is kept, a later
    NaN is passed over) and the same products. RT-safe."""
    peak = abs(u[0])
    for i in range(1, u.shape[0]):
        a = abs(u[i])
        if a > peak:
            peak = a
    if peak > u_max:
        s = u_max / peak
        for i in range(u.shape[0]):
            u[i] *= s


class HorizonBox:
    """min ½UᵀHU − gᵀU s.t. lb <= U <= ub (Nm,) by DAQP, one workspace for every cycle.

    ``nu`` = N·m variables, ``iter_limit`` active-set iterations per solve. DAQP works on
    its own factorisation of H (refreshed by :meth:`solve`); its tolerances are set so that
    the result is the exact optimum of the final active set (primal_tol 1e-10 N m).
    RT-safe after construction except for DAQP's small result objects (x, info dict).
    """

    def __init__(self, nu: int, iter_limit: int) -> None:
        import daqp  # type: ignore[import-not-found]  # no stubs

        self.nu = nu
        self.ub = np.ones(nu)
        self.lb = -self.ub
        self._f = np.zeros(nu)
        self._model = daqp.Model()
        flag, _ = self._model.setup(np.eye(nu), self._f, np.zeros((0, nu)), self.ub, self.lb)
        if flag < 0:
            raise ControlError(f"DAQP setup failed (exitflag {flag})")
        self._model.settings = {"iter_limit": int(iter_limit), "primal_tol": 1e-10}
        self.iterations = 0                                   # of the last solve
        self.solves = 0                                       # count of solves

    def solve(self, H: np.ndarray, g: np.ndarray, U: np.ndarray) -> float | None:
        """The optimum into ``U`` within [:attr:`lb`, :attr:`ub`] (set by the caller); returns its
        ½UᵀHU − gᵀU, or None (U untouched) when DAQP fails or runs out of iterations."""
        self.solves += 1
        np.negative(g, out=self._f)
        if self._model.update(H=H, f=self._f, bupper=self.ub, blower=self.lb) < 0:
            return None
        x, fval, flag, info = self._model.solve()
        self.iterations = int(info["iterations"])
        if flag < 1:
            return None
        np.clip(x, self.lb, self.ub, out=U)                  # removes violations below primal_tol
        return float(fval)


class TorqueLimiter:
    """Applies the configured strategy to an MPC solve's first move or whole plan. RT-safe.

    ``limits`` = "horizon" needs the plan's ``horizon`` N and ``m`` inputs per move and
    ``strategy`` "box"; its iteration budget is ``max_iter`` per move of the plan (N·max_iter).
    """

    def __init__(self, u_max: float, strategy: str = "box", max_iter: int = 8, limits: str = "first_move",
                 horizon: int = 0, m: int = 4) -> None:
        if strategy not in STRATEGIES:
            raise ControlError(f"unknown torque-limit strategy {strategy!r} (known: {', '.join(STRATEGIES)})")
        if limits not in LIMITS:
            raise ControlError(f"unknown torque-limit range {limits!r} (known: {', '.join(LIMITS)})")
        if limits == "horizon" and strategy != "box":
            raise ControlError(f"controller.limits = horizon needs torque_limit = box, not {strategy!r}")
        self.u_max = float(u_max)
        self.strategy = strategy
        self.max_iter = int(max_iter)
        self.limits = limits
        self._qp = None
        if limits == "horizon":
            if horizon < 1:
                raise ControlError(f"controller.limits = horizon needs the horizon N >= 1, got {horizon}")
            self._qp = HorizonBox(horizon * m, self.max_iter * horizon)
            self._t = np.empty(horizon * m)

    def limit(self, problem: MpcProblem, u: np.ndarray, offset: np.ndarray | None,
              sqrt_j: float) -> tuple[int, float]:
        """Limit ``problem``'s last solve (first move u (m,), = problem.U[:m], in place).

        ``limits`` first_move: :meth:`limit_first_move`. horizon: the box on every move of
        problem.U (the first move's box shifted by ``offset`` as in :meth:`limit_first_move`);
        the constrained plan is written into problem.U and its first move into u.
        Returns (SolverStatus code, sqrt(J) at the returned plan).
        """
        qp = self._qp
        if qp is None:
            return self.limit_first_move(problem, u, offset, sqrt_j)
        lim, m = self.u_max, u.shape[0]
        U, t = problem.U, self._t
        qp.ub.fill(lim)                                       # box centre 0, or −offset on the first move
        qp.lb.fill(-lim)
        if offset is not None:
            np.subtract(lim, offset, out=qp.ub[:m])
            np.subtract(-lim, offset, out=qp.lb[:m])
            np.add(U[:m], offset, out=t[:m])
            np.abs(U[m:], out=t[m:])
            np.abs(t[:m], out=t[:m])
        else:
            np.abs(U, out=t)
        if t.max() <= lim:
            return _OPTIMAL, sqrt_j
        H, g, bb = problem.qp_data()
        fval = qp.solve(H, g, U)
        if fval is None:
            return self.limit_first_move(problem, u, offset, sqrt_j)
        u[:] = U[:m]
        return _OPTIMAL, float(np.sqrt(max(2.0 * fval + bb, 0.0)))

    def limit_first_move(self, problem: MpcProblem, u: np.ndarray, offset: np.ndarray | None,
                         sqrt_j: float) -> tuple[int, float]:
        """Limit the first move u (m,) of ``problem``'s last solve in place.

        ``offset`` (m,) is a torque added after the MPC (u_a of eq. 30; None = 0): the box
        on u is then [−u_max − offset, u_max − offset] so that u + offset is within limits.
        Returns (SolverStatus code, sqrt(J) at the returned move).
        """
        lim = self.u_max
        if offset is None:                  # the checks in float math: 4 floats, cheaper than numpy here
            if max(map(abs, u.tolist())) <= lim:
                return _OPTIMAL, sqrt_j
            lb = np.full(u.shape[0], -lim)
            ub = np.full(u.shape[0], lim)
        else:
            if all(-lim - o <= v <= lim - o for v, o in zip(u.tolist(), offset.tolist())):
                return _OPTIMAL, sqrt_j
            lb = -lim - offset
            ub = lim - offset
        u_star = u.copy()
        if self.strategy == "box":
            S = problem.first_move_hessian()
            v, ok = box_qp(S, u_star, lb, ub, self.max_iter)
            if ok:
                u[:] = v
                d = v - u_star
                return _OPTIMAL, float(np.sqrt(sqrt_j ** 2 + float(d @ S @ d)))
        if offset is None:
            saturate(u, lim)
        else:                       # keep the direction of the total u + offset
            tot = u + offset
            saturate(tot, lim)
            u[:] = tot - offset
        S = problem.first_move_hessian()
        d = u - u_star
        return int(SolverStatus.SATURATED), float(np.sqrt(sqrt_j ** 2 + float(d @ S @ d)))
