"""Laws about the reference's nominal trajectory: H_a output feedback, preview reference law, and
the modified MPC whose u_Ha is one of them (issue 14, item 3).

All three act on the deviation from the nominal (x*_k, u*_k) of the reference
(:class:`~rtctrl.control.ha_laws.NominalTrajectory`), the deviation system (7) of the paper:

* :class:`HaOutputFeedbackController` (``controller.kind = ha_output_feedback``): the design's
  H_a dynamic output-feedback controller (8) on the measured δy_k = y_k − C x*_k, plus the
  nominal torque::

      ξ_{k+1} = A_c ξ_k + B_c δy_k,    u_k = u*_k + C_c ξ_k + D_c δy_k

  With δx = x − x* the closed loop is exactly the designed one (9) driven by w (and the
  nominal's defect d_k = O(Ts³)), so the tracking error is what the H_a design certifies and
  no estimator enters the law (the estimator still runs, for the record and the supervisor).
* :class:`PreviewReferenceController` (``controller.reference_feedforward = preview``, our
  extension beyond the paper): the reference law with the static K_r r_k replaced by the
  nominal feed-forward, u_k = K_x x̂_{k|k} + (u*_k − K_x x*_k), i.e. u = u* + K_x (x̂ − x*).
  It previews one step (ṙ_{k+1} inside u*_k). The loop is the certified A + B K_x; on a
  constant reference it has the static law's steady state x = [r; 0].
* :class:`MpcNominalLawController` (``mpc_ha_reference`` with ``controller.ha_law =
  output_feedback`` or ``reference_feedforward = preview``): the modified MPC (31)-(41) with
  u_Ha along the horizon given by one of the two laws above, see :class:`HorizonLaw`.

RT-safe: every :meth:`update` runs on preallocated arrays (numpy/LAPACK only).
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from rtctrl.budget import TimeBudget
from rtctrl.control.controllers import EstimatingController
from rtctrl.control.estimator import Estimator
from rtctrl.control.ha_laws import AttenuationController, NominalTrajectory
from rtctrl.control.mpc import MpcProblem
from rtctrl.control.torque_limits import TorqueLimiter, saturate
from rtctrl.errors import ControlError
from rtctrl.record import SolverStatus


class _NominalMixin:
    """Shared: the nominal table, sized at reset; the cycle's reference index k."""

    nominal: NominalTrajectory
    _table: np.ndarray
    _k: int = 0

    def _tabulate(self, extra: int) -> None:
        self.nominal.tabulate(self._table.shape[0] + extra)


class HaOutputFeedbackController(_NominalMixin, EstimatingController):
    """u = u*_k + C_c ξ_k + D_c (y_k − C x*_k), ξ⁺ = A_c ξ + B_c (y_k − C x*_k) (module docstring).

    Records u_r = u*_k (the nominal torque), u_a = the output-feedback part, u = their sum
    saturated (direction kept). ``law`` holds (A_c, B_c, C_c, D_c) of the design. Skipped
    periods (:meth:`elapse`) carry only the estimate: with no measurement ξ is held.
    """

    def __init__(self, kind: str, robot: Any, reference: Any, Ts: float, estimator: Estimator,
                 u_max: float, law: AttenuationController, nominal: NominalTrajectory) -> None:
        super().__init__(kind, robot, reference, Ts, estimator, u_max, window=1)
        self.law = law
        self.nominal = nominal
        self._dy = np.zeros(law.B_c.shape[1])

    def update(self, k: int, fb: Any, rec: Any) -> np.ndarray:
        self._k = k
        return super().update(k, fb, rec)

    def _reset_law(self) -> None:
        self._tabulate(1)
        self.law.reset()

    def _law(self, x: np.ndarray, y: np.ndarray) -> None:
        nom = self.nominal
        i = nom.index(self._k)
        np.subtract(y, nom.X[i, :self._dy.shape[0]], out=self._dy)     # δy = y − C x*
        self.law.output(self._dy, self.u_a)
        self.u_r[:] = nom.U[i]
        np.add(self.u_r, self.u_a, out=self.u)
        saturate(self.u, self.u_max)
        self.law.advance(self._dy)


class PreviewReferenceController(_NominalMixin, EstimatingController):
    """u = K_x x̂_{k|k} + (u*_k − K_x x*_k) (module docstring), saturated; u_r = u."""

    def __init__(self, kind: str, robot: Any, reference: Any, Ts: float, estimator: Estimator,
                 u_max: float, K_x: np.ndarray, nominal: NominalTrajectory) -> None:
        super().__init__(kind, robot, reference, Ts, estimator, u_max, window=1)
        self.K_x = np.array(K_x, dtype=float)
        self.nominal = nominal
        self._dx = np.zeros(estimator.n)

    def update(self, k: int, fb: Any, rec: Any) -> np.ndarray:
        self._k = k
        return super().update(k, fb, rec)

    def _reset_law(self) -> None:
        self._tabulate(1)

    def _law(self, x: np.ndarray, y: np.ndarray) -> None:
        nom = self.nominal
        i = nom.index(self._k)
        np.subtract(x, nom.X[i], out=self._dx)
        np.matmul(self.K_x, self._dx, out=self.u)
        self.u += nom.U[i]
        saturate(self.u, self.u_max)
        self.u_r[:] = self.u


class HorizonLaw:
    """u_Ha along the MPC horizon as an affine law of an augmented state: u_Ha,k+j = K z_{k+j} + c_j.

    The modified MPC (31) penalises Q_ΔU (u_{k+j} − u_Ha,k+j), j = 0..N−1, with u_Ha the
    paper's K_x x̂ + K_r r (eq. 3). Here u_Ha is either

    * ``output_feedback`` (A_c, B_c, C_c, D_c): z = [x; ξ] with the predicted outputs
      C x_{k+j} in place of the measurements (j >= 1), so over the horizon
      ξ_{k+j+1} = A_c ξ + B_c (C x_{k+j} − r_{k+j}) and u_Ha = u*_{k+j} + C_c ξ + D_c (C x_{k+j} − r_{k+j}):
      K = [D_c C, C_c], A_z = [A 0; B_c C A_c], B_z = [B; 0]; at j = 0 the measured y_k is used
      (ρ_0 = r_k − (y_k − C x̂_k) below), so the first u_Ha is the standalone law's own;
    * ``preview`` (K_x): z = x, K = K_x, c_j = u*_{k+j} − K_x x*_{k+j}.

    The offsets c_j (independent of the moves) are linear in the known window: for output
    feedback c = U* + T ρ with ρ_j = r_{k+j} (ρ_0 corrected as above), T (Nm, Np) block
    (j, i) = −D_c (i = j), −C_c A_c^{j−1−i} B_c (i < j). They enter :class:`MpcProblem`
    unchanged through m extra output columns: C_z = [C 0; 0 0] with zero tracking weight on the
    extra rows, K_r = [0 I_m] and the reference window R_z = [r | c], so the problem's own
    K_R R_k + L z term is exactly Σ K A_z^j z + c_j. Not RT (construction); the methods are.
    """

    def __init__(self, C: np.ndarray, n: int, m: int, N: int, *,
                 output_feedback: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
                 K_x: np.ndarray | None = None) -> None:
        C = np.asarray(C, dtype=float)
        p = C.shape[0]
        self.n, self.m, self.p, self.N = n, m, p, N
        if output_feedback is not None:
            A_c, B_c, C_c, D_c = (np.asarray(v, dtype=float) for v in output_feedback)
            nc = A_c.shape[0]
            self.K = np.hstack([D_c @ C, C_c])
            self.A_c, self.B_c, self.D_c = A_c, B_c, D_c
            T = np.zeros((N, m, N, p))
            Phi = np.zeros((nc, p))                           # A_c^l B_c
            blocks = [-D_c]
            Phi[:] = B_c
            for _ in range(1, N):
                blocks.append(-C_c @ Phi)
                Phi = A_c @ Phi
            for j in range(N):
                for i in range(j + 1):
                    T[j, :, i, :] = blocks[j - i]
            self.T = T.reshape(N * m, N * p)
        elif K_x is not None:
            nc = 0
            self.K = np.asarray(K_x, dtype=float).reshape(m, n)
            self.T = np.zeros((0, 0))
        else:
            raise ControlError("HorizonLaw needs the output-feedback controller or K_x")
        self.output_feedback = output_feedback is not None
        self.nz = n + nc
        self.C_z = np.zeros((p + m, self.nz))
        self.C_z[:p, :n] = C
        self.K_r = np.hstack([np.zeros((m, p)), np.eye(m)])
        self.A_z = np.zeros((self.nz, self.nz))
        self.B_z = np.zeros((self.nz, m))
        if output_feedback is not None:
            self.A_z[n:, :n] = self.B_c @ C
            self.A_z[n:, n:] = self.A_c
        self._rho = np.zeros((N, p))
        self._c = np.zeros(N * m)
        self._t = np.zeros(N * m)

    def problem(self, q_yr: Sequence[float], q_u: Sequence[float], q_du: Sequence[float], solver: str,
                keep_hessian: bool) -> MpcProblem:
        """The :class:`MpcProblem` in the augmented coordinates (``reduced`` -> ``cholesky``: the
        force-space reduction needs the plain mechanical state)."""
        q = [float(v) for v in q_yr] + [0.0] * self.m
        return MpcProblem(self.C_z, self.m, self.N, q, q_u, q_du, self.K, self.K_r,
                          solver="cholesky" if solver == "reduced" else solver, keep_hessian=keep_hessian)

    def model_into(self, A: np.ndarray, B: np.ndarray) -> None:
        """A_z, B_z for this cycle's plant (A, B). RT-safe."""
        n = self.n
        self.A_z[:n, :n] = A
        self.B_z[:n] = B

    def offsets_into(self, X: np.ndarray, U: np.ndarray, y: np.ndarray, x: np.ndarray,
                     out: np.ndarray) -> None:
        """c_j (N, m) into ``out`` from the nominal window X (N, n) = x*_{k..k+N−1}, U (N, m) =
        u*_{k..k+N−1}, the measurement y_k (p,) and the filtered estimate x̂_{k|k} (n,). RT-safe."""
        p = self.p
        if not self.output_feedback:                          # c_j = u*_j − K_x x*_j
            np.matmul(X, self.K.T, out=out)
            np.subtract(U, out, out=out)
            return
        rho = self._rho
        rho[:] = X[:, :p]
        rho[0] -= y
        rho[0] += x[:p]                                       # ρ_0 = r_k − (y_k − C x̂_k)
        np.matmul(self.T, rho.reshape(-1), out=self._t)
        np.add(U.reshape(-1), self._t, out=out.reshape(-1))


class MpcNominalLawController(_NominalMixin, EstimatingController):
    """Modified MPC (31)-(41) with u_Ha from a :class:`HorizonLaw` (output feedback or preview).

    Per cycle: z = [x̂_{k|k}; ξ_k] (or x̂), the window R_z = [r_{k..k+N} | c], the problem in
    the augmented coordinates, the first move limited (``limiter``). The output-feedback
    state ξ is advanced with the measured δy_k whatever the MPC applied (the H_a controller
    runs alongside, as its u_Ha is the MPC's target). ``anytime``: when the solve would not
    finish before :attr:`deadline` (time measured online) or fails, the cycle applies u_Ha,k
    itself (the certified law; status FALLBACK). Records u_r = u (the MPC's move), u_a = 0.
    """

    def __init__(self, kind: str, robot: Any, reference: Any, Ts: float, estimator: Estimator,
                 u_max: float, horizon_law: HorizonLaw, problem: MpcProblem, limiter: TorqueLimiter,
                 nominal: NominalTrajectory, attenuation: AttenuationController | None,
                 anytime: bool) -> None:
        N = problem.N
        super().__init__(kind, robot, reference, Ts, estimator, u_max, window=N + 1)
        self.hl = horizon_law
        self.problem = problem
        self.limiter = limiter
        self.nominal = nominal
        self.att = attenuation
        self.anytime = anytime
        self.budget = TimeBudget()
        n, m, p = horizon_law.n, horizon_law.m, horizon_law.p
        self.z = np.zeros(horizon_law.nz)
        self.Rz = np.zeros((N + 1, p + m))
        self._c = np.zeros((N, m))                            # the offsets, copied into Rz[:N, p:]
        self._idx = np.arange(N)
        self._rows = np.zeros(N, dtype=np.intp)
        self._X = np.zeros((N, n))
        self._U = np.zeros((N, m))
        self._dy = np.zeros(p)
        self._dx = np.zeros(n)
        self.u_ha = np.zeros(m)

    def update(self, k: int, fb: Any, rec: Any) -> np.ndarray:
        self._k = k
        return super().update(k, fb, rec)

    def _reset_law(self) -> None:
        self._tabulate(self.problem.N + 1)
        self.budget.reset()
        if self.att is not None:
            self.att.reset()

    def _law(self, x: np.ndarray, y: np.ndarray) -> None:
        nom, p = self.nominal, self.hl.p
        np.add(self._idx, self._k, out=self._rows)
        np.clip(self._rows, 0, nom.U.shape[0] - 1, out=self._rows)
        np.take(nom.X, self._rows, axis=0, out=self._X)
        np.take(nom.U, self._rows, axis=0, out=self._U)
        np.subtract(y, self._X[0, :p], out=self._dy)          # δy_k = y_k − C x*_k
        self._u_ha(x)
        t0 = self.now()
        if not (self.anytime and t0 + self.budget.value > self.deadline) and self._solve(x, y):
            self.budget.observe(self.now() - t0)
        else:
            if self.anytime and t0 + self.budget.value > self.deadline:
                self.budget.shrink()
            self.u[:] = self.u_ha
            saturate(self.u, self.u_max)
            self.status, self.sqrt_j = int(SolverStatus.FALLBACK), 0.0
        self.u_r[:] = self.u
        if self.att is not None:
            self.att.advance(self._dy)

    def _u_ha(self, x: np.ndarray) -> None:
        """u_Ha,k of the law (the fallback and the MPC's first target)."""
        if self.att is not None:
            self.att.output(self._dy, self.u_ha)
            self.u_ha += self._U[0]
        else:
            np.subtract(x, self._X[0], out=self._dx)
            np.matmul(self.hl.K, self._dx, out=self.u_ha)
            self.u_ha += self._U[0]

    def _solve(self, x: np.ndarray, y: np.ndarray) -> bool:
        hl, n, p = self.hl, self.hl.n, self.hl.p
        self.z[:n] = x
        if self.att is not None:
            self.z[n:] = self.att.xi
        self.Rz[:, :p] = self.R
        hl.offsets_into(self._X, self._U, y, x, self._c)
        self.Rz[:self.problem.N, p:] = self._c
        hl.model_into(self.A, self.B)
        pb = self.problem
        try:
            pb.build(hl.A_z, hl.B_z)
            U, sj = pb.solve(self.z, self.Rz)
            if not (np.isfinite(sj) and np.isfinite(U[:4]).all()):
                if not self.anytime:
                    raise ControlError("MPC solve returned non-finite moves")
                return False
            self.u[:] = U[:4]
            self.status, self.sqrt_j = self.limiter.limit(pb, self.u, None, sj)
        except (np.linalg.LinAlgError, ControlError):
            if not self.anytime:
                raise
            return False
        return True
