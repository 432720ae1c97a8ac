"""The concrete controllers: one cycle = FK -> estimator -> model update -> law -> limit.

Every controller runs the same cycle (:meth:`EstimatingController.update`)::

    y_k      = FK(fb.angle)                            measured tool position (2,)
    x̂_{k|k}  = estimator.correct(y_k)                  eq. (13), filtered estimate
    A_k, B_k = model at x̂_{k|k} (absolute form) or x*_k (deviation form), ZOH, once
    R        = r_k .. r_{k+N}                           reference window (positions)
    u_r, u_a = law(x̂_{k|k}, R, A_k, B_k)               the kind's law, limited to u_max
    estimator.predict(A_k, B_k, u_k, u_r,k)            x̂_{k+1|k}

and writes y, xhat (= x̂_{k|k}), r (= r_k), u_r, u_a, u, solver_status, sqrt_j into the
cycle record. :meth:`update` is RT-safe (preallocated arrays; numpy/LAPACK and the compiled
kernels, compiled or loaded when the controller is made, before its first cycle). The MPC
kinds with the ``riccati`` solver and the box on the first move (on the robot's problem sizes,
which every kind has) run the whole cycle as one compiled call (:mod:`rtctrl.control.cycle`),
the same floats. Whether the estimate stays
plausible is judged by the loop's supervisor from the record (y, xhat).

Why so few numpy calls per cycle: on length-4 arrays a numpy call costs ~1-6 µs of Python and
dispatch, about what the compiled kernels of the cycle cost; scalars are checked in plain float
math and the record's fields are written through views bound once per record.
"""
from __future__ import annotations

import math
from abc import abstractmethod
from typing import Any

import numpy as np

from rtctrl.budget import TimeBudget
from rtctrl.control.base import Controller
from rtctrl.control.cycle import FK_FAILED, MODEL_FAILED, SOLVED, compiled_cycle, keep_plan
from rtctrl.control.estimator import Estimator
from rtctrl.control.ha_laws import AttenuationController, ReferenceLaw
from rtctrl.control.mpc import MpcProblem
from rtctrl.control.torque_limits import TorqueLimiter, saturate
from rtctrl.errors import ControlError
from rtctrl.model.kinematics import as_vector4
from rtctrl.record import CONTROL_FIELDS, CONTROL_LAYOUT, SolverStatus, record_bytes

C_POS = np.hstack([np.eye(2), np.zeros((2, 2))])   # y = C x: the tool position
_OPTIMAL = int(SolverStatus.OPTIMAL)


class EstimatingController(Controller):
    """Common cycle of the model-based controllers; subclasses implement :meth:`_law`.

    ``robot`` provides ``fk(theta)`` and ``sdc_discrete_into(x, Ts, A, B)``; ``reference``
    provides ``positions(t)``, ``t0``, ``T`` (motion start and duration) and ``t_end``;
    ``window`` = N + 1 samples r_k..r_{k+N} are used per cycle. :meth:`reset` tabulates
    r_k = positions(k Ts) once, past both t_end and the motion's end plus two windows, so a
    cycle only slices the table: beyond it the reference is at rest (tau = 1 exactly) and the
    window is the table's last ``window`` rows, the same floats.
    """

    def __init__(self, kind: str, robot: Any, reference: Any, Ts: float, estimator: Estimator,
                 u_max: float, window: int) -> None:
        self.kind = kind
        self.robot = robot
        self.reference = reference
        self.Ts = float(Ts)
        self.estimator = estimator
        self.u_max = float(u_max)
        n = estimator.n
        self.A = np.zeros((n, n))
        self.B = np.zeros((n, 4))
        self.R = np.zeros((window, 2))
        self._window_rows = window
        self._table = np.zeros((window, 2))
        self._last = 0                      # first row of the table's last window (at rest)
        self.u = np.zeros(4)
        self.u_r = np.zeros(4)
        self.u_a = np.zeros(4)
        self.status = int(SolverStatus.NONE)
        self.sqrt_j = 0.0
        #: periods since reset(): +1 per update, +n per elapse(n) (wall time, whatever the
        #: reference index does: it stands still while the trajectory is held)
        self.periods = 0
        self._x0 = np.zeros(n)
        self._rec: Any = None               # the record the views below write into
        self._views: tuple[np.ndarray, ...] = ()

    def reset(self, theta0: np.ndarray, t0: float) -> None:
        """Estimate at rest at FK(theta0); clears the law's state. Not RT."""
        self._x0[:2] = self.robot.fk(np.asarray(theta0, dtype=float))
        self._x0[2:] = 0.0
        self.estimator.reset(self._x0)
        ref, w = self.reference, self._window_rows
        t_rest = max(float(ref.t_end), float(ref.t0) + float(ref.T))
        n = int(np.ceil(t_rest / self.Ts)) + 2 * w + 1   # the last w rows >= one period past the motion
        self._table = ref.positions(np.arange(n) * self.Ts)
        self._last = n - w
        self.u[:] = self.u_r[:] = self.u_a[:] = 0.0
        self.periods = 0
        self._reset_law()

    def update(self, k: int, fb: Any, rec: Any) -> np.ndarray:
        est = self.estimator
        self.periods += 1
        y = self.robot.fk(fb.angle)
        x = est.correct(y)
        self.robot.sdc_discrete_into(est.linearisation_point, self.Ts, self.A, self.B)
        self._window(k)
        self._law(x, y)
        return self._finish(rec, y, x)

    def _window(self, k: int) -> None:
        """R = r_k .. r_{k+N}, a view of the table (beyond it: its last rows, at rest). RT-safe."""
        if k < 0:
            raise ControlError(f"reference index k = {k}: must be >= 0 (0 at reset())")
        start = k if k < self._last else self._last
        self.R = self._table[start:start + self._window_rows]

    def _finish(self, rec: Any, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        """The estimator's prediction with the cycle's u, then :meth:`_record`; returns u. RT-safe."""
        self.estimator.predict(self.A, self.B, self.u, self.u_r)
        return self._record(rec, y, x)

    def _record(self, rec: Any, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        """The cycle's fields into the record ``rec`` (None: no record); returns u. RT-safe."""
        if rec is None:
            return self.u
        if rec is not self._rec:
            self._bind(rec)
        v_y, v_x, v_r, v_ur, v_ua, v_u, v_status, v_sj = self._views
        v_y[...] = y
        v_x[...] = x
        v_r[...] = self.R[0]
        v_ur[...] = self.u_r
        v_ua[...] = self.u_a
        v_u[...] = self.u
        v_status[...] = self.status
        v_sj[...] = self.sqrt_j
        return self.u

    def _bind(self, rec: Any) -> None:
        """Views of the fields update() writes in the cycle record ``rec`` (a structured scalar of
        :data:`~rtctrl.record.CYCLE_DTYPE`; None: no record). The loop passes the same record every
        cycle, so this runs once (about what the eight stores by name cost); a store into a view costs
        a third of one by name. Not RT."""
        self._rec = rec
        if rec is not None:
            fields = np.asarray(rec)                           # 0-d, sharing the record's memory
            self._views = tuple(fields[f] for f in CONTROL_FIELDS)

    def elapse(self, periods: int) -> None:
        """Predict the estimate through ``periods`` skipped periods with the held command u_k
        (x̂_{k+1+s|k}: the plant ran u_k over them) and the last model A_k, B_k. RT-safe."""
        est = self.estimator
        self.periods += periods
        est.nu[:] = 0.0                       # no measurement in the skipped periods
        for _ in range(periods):
            est.predict(self.A, self.B, self.u, self.u_r)

    def _reset_law(self) -> None:
        """Clear the law's own state (default: none)."""

    @abstractmethod
    def _law(self, x: np.ndarray, y: np.ndarray) -> None:
        """Fill u_r, u_a, u (limited), status, sqrt_j from x̂_{k|k} (n,), y_k (2,), self.R, A, B."""


class ReferenceLawController(EstimatingController):
    """H2 / H∞ / H_a reference law u = K_x x̂_{k|k} + K_r r_k (eq. 3), saturated (direction kept)."""

    def __init__(self, kind: str, robot: Any, reference: Any, Ts: float, estimator: Estimator,
                 u_max: float, law: ReferenceLaw) -> None:
        super().__init__(kind, robot, reference, Ts, estimator, u_max, window=1)
        self.law = law

    def _law(self, x: np.ndarray, y: np.ndarray) -> None:
        self.law(x, self.R[0], self.u)
        saturate(self.u, self.u_max)
        self.u_r[:] = self.u


class AnytimeSolve:
    """The anytime part of the MPC kinds: run the solve only when it fits before the deadline.

    When it does not fit (or fails) the cycle follows the last solved plan, shifted to now,
    with the design's state feedback around it (:meth:`follow`)::

        u_k = U_j + K_x (x̂_{k|k} − x̂_{k0+j|k0}),   j = k − k0 < N

    where k counts control periods (wall time, skipped ones included), U = [u_{k0}; ..;
    u_{k0+N−1}] is the plan as applied (its first move limited, the others clipped to the box)
    and the predicted states x̂_{k0+j|k0} come from the plan's own model (A_{k0}, B_{k0}).
    The deviation from the plan then obeys e_{k+1} = (A + B K_x) e_k, the closed loop the
    offline design certifies, and the plan keeps the MPC's preview of the reference (the
    static law's K_r lags by mm). Past the plan's horizon (or before any solve) the static
    law u = K_x x̂ + K_r r_k runs. Both cost
    a few µs. The solve's duration is measured online (:class:`~rtctrl.budget.TimeBudget`): with the
    compiled cycle (:mod:`rtctrl.control.cycle`) the whole cycle's, decided at the cycle's start.
    With a simulated clock no time passes inside a cycle, so the solve always runs (offline
    runs are deterministic).
    """

    def __init__(self, fallback: ReferenceLaw | None, n: int = 4, m: int = 4, N: int = 0) -> None:
        self.fallback = fallback
        self.budget = TimeBudget()
        self.N, self.m = N, m
        self._U = np.zeros(N * m)           # the last solved plan
        self._moves = self._U.reshape(N, m)  # (view) its moves
        self._A = np.zeros((n, n))          # its model
        self._B = np.zeros((n, m))
        self._xp = np.zeros(n)              # x̂_{k0+j|k0}, advanced lazily
        self._t = np.zeros(n)
        self._w = np.zeros(n)
        self._k0 = 0                        # deadline index of the plan's first move
        self._j = -1                        # index of _xp in the plan; -1: no plan
        if fallback is not None:            # compiled (or loaded) now, never inside a cycle
            from rtctrl.jit import compiled

            self._keep = compiled(keep_plan, np.zeros(m), np.zeros(m), 1.0, np.zeros((n, n)), np.zeros((n, m)),
                                  np.zeros(n), np.zeros(m), np.zeros((n, n)), np.zeros((n, m)), np.zeros(n))

    def reset(self) -> None:
        """Forget the plan and the measured durations. Not RT."""
        self.budget.reset()
        self._j = -1

    def fits(self, now: float, deadline: float) -> bool:
        """Whether a solve started at ``now`` ends by ``deadline`` (no fallback: always). RT-safe."""
        if self.fallback is None or now + self.budget.value <= deadline:
            return True
        self.budget.shrink()
        return False

    def took(self, seconds: float) -> None:
        """Account one solve's duration (the compiled cycle's: the whole cycle's). RT-safe."""
        self.budget.observe(seconds)

    def remember(self, k: int, x: np.ndarray, A: np.ndarray, B: np.ndarray, U: np.ndarray,
                 first: np.ndarray, u_max: float) -> None:
        """Keep the plan U (Nm,) solved at period ``k`` from x̂ (n,) with (A, B), as applied: its
        first move is ``first`` (m,) (the limited one), the later ones clipped to ±u_max
        (:func:`keep_plan`). RT-safe; the arrays C-contiguous float64 (the kernel's layout)."""
        if self.fallback is None:
            return
        self._keep(U, first, u_max, A, B, x, self._U, self._A, self._B, self._xp)
        self.kept(k)

    def keep_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(U, A, B, x̂) keep buffers of :func:`keep_plan`, for a kernel that keeps the plan itself
        (:func:`~rtctrl.control.cycle.mpc_cycle`, which then calls :meth:`kept`)."""
        return self._U, self._A, self._B, self._xp

    def kept(self, k: int) -> None:
        """The keep buffers hold the plan solved at period ``k``. RT-safe."""
        self._k0, self._j = k, 0

    def follow(self, k: int, x: np.ndarray, r: np.ndarray, out: np.ndarray) -> None:
        """The fallback command for period ``k`` into ``out`` (m,), unsaturated. RT-safe."""
        law = self.fallback
        assert law is not None
        j = k - self._k0
        if self._j < 0 or not self._j <= j < self.N:
            law(x, r, out)                                    # no plan left: the static law
            return
        moves = self._moves
        while self._j < j:                                    # x̂_{i+1} = A x̂_i + B u_i
            np.matmul(self._A, self._xp, out=self._t)
            np.matmul(self._B, moves[self._j], out=self._w)
            np.add(self._t, self._w, out=self._xp)
            self._j += 1
        np.subtract(x, self._xp, out=self._t)
        np.matmul(law.K_x, self._t, out=out)
        out += moves[j]


class MpcController(EstimatingController):
    """Conventional / tuned MPC (eqs. 23-29) or modified MPC with reference H_a control (31-41).

    The unconstrained optimum comes from ``problem`` (QR or Cholesky), then ``limiter`` limits
    the first move or the whole plan (``controller.limits``); sqrt(J) of the applied plan is
    recorded. With a ``fallback`` law the cycle applies it instead (``solver_status`` FALLBACK)
    when the solve would not finish before :attr:`deadline` or fails (see :class:`AnytimeSolve`).
    """

    def __init__(self, kind: str, robot: Any, reference: Any, Ts: float, estimator: Estimator,
                 u_max: float, problem: MpcProblem, limiter: TorqueLimiter,
                 fallback: ReferenceLaw | None = None) -> None:
        super().__init__(kind, robot, reference, Ts, estimator, u_max, window=problem.N + 1)
        self.problem = problem
        self.limiter = limiter
        self.anytime = AnytimeSolve(fallback, estimator.n, problem.m, problem.N)
        self.A, self.B = problem.model                    # one model: the problem's stays current
        self._fits: bool | None = None          # the cycle's anytime decision, when update() made it
        self._y = np.zeros(C_POS.shape[0])
        self._cycle = None
        self._rec_bytes = record_bytes(None)    # the record's bytes, which the compiled cycle stores into
        ric = problem.riccati
        if (ric is not None and limiter.limits == "first_move" and limiter.u_max == self.u_max
                and ric.robot_sized and getattr(robot, "compiled", False)):
            self._head = (3, *robot.kernel_arrays(), *estimator.kernel_arrays()[:8], self.Ts, self.A, self.B)
            wy, qy, qd, qu, kx, kr, wk, huu = ric.kernel_arrays()
            self._tail = (wy, qy, qd, qu, kx, kr, wk, problem.U, huu, self.u_max, fallback is not None,
                          *self.anytime.keep_arrays(), self._y, self.u, self.u_r, *estimator.kernel_arrays()[8:],
                          self.u_a, CONTROL_LAYOUT, _OPTIMAL, np.zeros(4))
            home = robot.home_angles()
            x0 = np.concatenate([robot.fk(home), np.zeros(2)])   # compiles (or loads) the model's kernels
            robot.sdc_discrete_into(x0, self.Ts, np.zeros((4, 4)), np.zeros((4, 4)))  # first: linked as they are
            own = tuple(a.copy(order="K") if isinstance(a, np.ndarray) else a
                        for a in (*self._head, self.R, *self._tail, self._rec_bytes))
            self._cycle = compiled_cycle((home, *own))   # warmed on copies (same layouts): the state untouched

    def update(self, k: int, fb: Any, rec: Any) -> np.ndarray:
        """The cycle (module docstring); with the ``riccati`` solver and the box on the first move as
        one compiled call (:mod:`rtctrl.control.cycle`), the pieces finishing a cycle that call
        stops in (the same floats either way). RT-safe."""
        if self._cycle is None:
            return super().update(k, fb, rec)
        t0 = self.now()
        self._fits = self.anytime.fits(t0, self.deadline)
        if not self._fits:
            return super().update(k, fb, rec)
        self._window(k)
        if rec is not self._rec:
            self._bind(rec)
        code, J = self._cycle(as_vector4(fb.angle, "fk: drive angles theta"), *self._head, self.R, *self._tail,
                              self._rec_bytes)
        if code == FK_FAILED or code == MODEL_FAILED:   # the pieces redo the cycle (idempotent up to
            return super().update(k, fb, rec)           # where it stopped) and raise the detailed error
        self._fits = None
        self.periods += 1
        anytime = self.anytime
        x = self.estimator.x_filt
        if code == SOLVED:                     # the pieces apply the plan: limiter or fallback
            self._apply(x, _solve_into(self, x, self.u, None, True, (J, t0)))
            return self._finish(rec, self._y, x)
        if anytime.fallback is not None:
            anytime.kept(self.periods)
        self.status = _OPTIMAL                 # the kernel stored the record's fields
        self.sqrt_j = self.problem.sqrt_j = math.sqrt(J)
        anytime.took(self.now() - t0)
        return self.u

    def _bind(self, rec: Any) -> None:
        """The field views, and the record's bytes for the compiled cycle (:func:`~rtctrl.record.record_bytes`:
        a record of :data:`~rtctrl.record.CYCLE_DTYPE`, writable; None: a scratch record). Not RT."""
        super()._bind(rec)
        if self._cycle is not None:
            self._rec_bytes = record_bytes(rec)

    def _reset_law(self) -> None:
        self.anytime.reset()

    def _law(self, x: np.ndarray, y: np.ndarray) -> None:
        fits, self._fits = self._fits, None
        self._apply(x, _solve_into(self, x, self.u, None, fits))

    def _apply(self, x: np.ndarray, solved: bool) -> None:
        """u = the limited plan's first move (``solved``) or the fallback's; u_r = u. RT-safe."""
        if not solved:
            self.fallback_law(x, self.u)
        self.u_r[:] = self.u

    def fallback_law(self, x: np.ndarray, out: np.ndarray) -> None:
        """The anytime fallback (:meth:`AnytimeSolve.follow`) into ``out``, saturated; status
        FALLBACK. RT-safe."""
        self.anytime.follow(self.periods, x, self.R[0], out)
        saturate(out, self.u_max)
        self.status, self.sqrt_j = int(SolverStatus.FALLBACK), 0.0


def _solve_into(ctl: Any, x: np.ndarray, u: np.ndarray, offset: np.ndarray | None,
                fits: bool | None = None, solved: tuple[float, float] | None = None) -> bool:
    """The MPC's limited first move into ``u`` (status, sqrt_j set) when the solve fits before
    the controller's deadline (``fits``: decided already this cycle; None: decide now) and
    succeeds; False otherwise (nothing applied). ``solved`` = (J*, start time) of the plan the
    compiled cycle solved into ``ctl.problem`` (no build and solve here). RT-safe."""
    anytime = ctl.anytime
    t0 = ctl.now() if solved is None else solved[1]
    if not (anytime.fits(t0, ctl.deadline) if fits is None else fits):
        return False
    pb = ctl.problem
    try:
        if solved is None:
            pb.build(ctl.A, ctl.B)
            U, sj = pb.solve(x, ctl.R)
        else:
            U, sj = pb.solved(solved[0])
        first = U[:4]
        if anytime.fallback is not None and not (math.isfinite(sj) and all(map(math.isfinite, first.tolist()))):
            return False
        u[...] = first
        ctl.status, ctl.sqrt_j = ctl.limiter.limit(pb, u, offset, sj)
    except (np.linalg.LinAlgError, ControlError):        # a failed solve: the fallback's case
        if anytime.fallback is None:
            raise
        return False
    anytime.remember(ctl.periods, x, ctl.A, ctl.B, U, u, ctl.u_max)
    anytime.took(ctl.now() - t0)
    return True


class MpcAttenuationController(EstimatingController):
    """MPC with anisotropic disturbance attenuation (eq. 30): u = u_r + u_a.

    u_r: conventional MPC on x̂_{k|k}; u_a: the output-feedback controller (8) on
    δy_k = y_k − C x*_k, with the nominal x* of eq. (1) propagated under u_r (shared with the
    estimator in deviation form, else propagated here with its own model evaluation at x*).
    The box for u_r is shifted by u_a so that the total stays within u_max.
    """

    def __init__(self, kind: str, robot: Any, reference: Any, Ts: float, estimator: Estimator,
                 u_max: float, problem: MpcProblem, limiter: TorqueLimiter,
                 attenuation: AttenuationController, fallback: ReferenceLaw | None = None) -> None:
        super().__init__(kind, robot, reference, Ts, estimator, u_max, window=problem.N + 1)
        self.problem = problem
        self.limiter = limiter
        self.anytime = AnytimeSolve(fallback, estimator.n, problem.m, problem.N)
        self.att = attenuation
        self._shared = estimator.form == "deviation"
        self.x_nom = estimator.x_nom if self._shared else np.zeros(estimator.n)
        self._An = np.zeros_like(self.A)
        self._Bn = np.zeros_like(self.B)
        self._dy = np.zeros(2)
        self._t = np.zeros(estimator.n)

    def _reset_law(self) -> None:
        self.anytime.reset()
        self.att.reset()
        if not self._shared:
            self.x_nom[:] = self._x0

    def _law(self, x: np.ndarray, y: np.ndarray) -> None:
        np.subtract(y, self.x_nom[:2], out=self._dy)          # δy = y − C x*
        self.att.output(self._dy, self.u_a)
        if not _solve_into(self, x, self.u_r, self.u_a):   # the plan or the certified static law
            self.anytime.follow(self.periods, x, self.R[0], self.u_r)
            self.status, self.sqrt_j = int(SolverStatus.FALLBACK), 0.0
        np.add(self.u_r, self.u_a, out=self.u)
        saturate(self.u, self.u_max)                          # no-op unless u_a alone exceeds
        self.att.advance(self._dy)
        if not self._shared:                                  # x*_{k+1} = A(x*) x* + B(x*) u_r
            self.robot.sdc_discrete_into(self.x_nom, self.Ts, self._An, self._Bn)
            np.matmul(self._An, self.x_nom, out=self._t)
            self._t += self._Bn @ self.u_r
            self.x_nom[:] = self._t
