"""State estimator of paper eq. (13): anisotropic gains (H, G), Kalman as the a = 0 case.

One cycle, with ν_k = y_k − C x̂_{k|k-1} (the innovation; in deviation form
δy_k − C δx̂_k, the same number)::

    x̂_{k|k}   = x̂_{k|k-1} + G ν_k                     filtered estimate, used by the law
    x̂_{k+1|k} = A_k x̂_{k|k-1} + B_k u_k + H ν_k        prediction (eq. 13)

G (n, p) is the filtered-state gain, i.e. the ê-gain of (13) with C_e = I_n (for
uncorrelated noise H = A G, spec §10). The estimation error x − x̂_{k|k-1} obeys
x̃⁺ = (A − HC) x̃ + (B_w − H D_yw) w (eq. 14), so its covariance is the Lyapunov solution
of that system (the check in the tests).

Forms (``controller.estimator_form``):

* ``absolute`` — A_k, B_k = A(x̂_{k|k}), B(x̂_{k|k}), the same matrices the MPC uses;
* ``deviation`` — the paper's deviation form about the nominal deterministic model (eq. 1):
  x*_{k+1} = A(x*_k) x*_k + B(x*_k) u_{r,k}, δx̂⁺ = A(x*_k) δx̂ + B(x*_k)(u_k − u_{r,k}) + H ν,
  x̂ = x* + δx̂. The split keeps x* + δx̂ driven by the applied u, so both forms coincide
  for an LTI model; they differ only through where A(·), B(·) are evaluated.

Default ``absolute`` (measured on the disturbed S, default controller, 3500 cycles): estimation
error RMS 0.0903 mm (absolute) vs 0.0904 mm (deviation), tracking 0.1643 vs 0.1642 mm — with no
gravity f(x, u) = A(x)x + B(x)u has no offset term, so the forms coincide (spec §10). But the
nominal x* runs open loop (the disturbance is not in it) and drifted 20 mm from x̂ in those 7 s:
in a long daemon run the deviation form's linearisation point would wander off the robot (and
out of the workspace), while the absolute form evaluates the model where the robot is.

Gains (``controller.estimator``): ``auto``, the default, takes the anisotropic filter of the
design's level a when a > 0 and the Kalman filter (the a = 0 member) at a = 0; measured
trade-off (tracking against torque increments) in docs/comparison.md.

Whether the estimate is still plausible is the safety supervisor's one divergence rule
(:mod:`rtctrl.loop.supervisor`, keys ``loop.divergence_*``), applied to the cycle record.
"""
from __future__ import annotations

import numpy as np

from rtctrl.errors import ControlError

FORMS = ("absolute", "deviation")


class Estimator:
    """Predictor/filter of eq. (13) with constant gains H (n,p), G (n,p), C (p,n).

    The caller evaluates the model: :meth:`correct` with y, then A_k, B_k at
    :attr:`linearisation_point` (x̂_{k|k} or x*_k), then :meth:`predict`. Each is one compiled
    call (:func:`correct_kernel`, :func:`predict_kernel`; compiled, or loaded from numba's
    cache, at construction): the matrix formulas in plain sums, equal to numpy's matmul to
    round-off, not bitwise (BLAS sums in its own order; 1e-13 N m in the closed loop). RT-safe.
    """

    def __init__(self, H: np.ndarray, G: np.ndarray, C: np.ndarray, *, form: str = "absolute") -> None:
        if form not in FORMS:
            raise ControlError(f"unknown estimator form {form!r} (known: {', '.join(FORMS)})")
        from rtctrl.jit import compiled

        self.C = np.array(C, dtype=float)
        p, n = self.C.shape
        # C-contiguous (scipy's gains come Fortran-ordered): the layout every kernel is warmed with
        self.H = np.ascontiguousarray(np.array(H, dtype=float).reshape(n, p))
        self.G = np.ascontiguousarray(np.array(G, dtype=float).reshape(n, p))
        self.form = form
        self.n, self.p = n, p
        self.x_pred = np.zeros(n)      # x̂_{k|k-1} (absolute coordinates in both forms)
        self.x_filt = np.zeros(n)      # x̂_{k|k}
        self.x_nom = np.zeros(n)       # x*_k (deviation form)
        self.nu = np.zeros(p)          # innovation ν_k
        self._t = np.zeros(n)
        self._w = np.zeros(n)
        self._deviation = form == "deviation"
        self._correct = compiled(correct_kernel, self.C, self.G, self._t, self.nu, self.nu.copy(), self._w)
        self._predict = compiled(predict_kernel, np.zeros((n, n)), np.zeros((n, n)), self.H, np.zeros(n),
                                 np.zeros(n), self.nu, self._t, self._w, self._w.copy(), self._w.copy(), False)

    def reset(self, x0: np.ndarray) -> None:
        """Start from x̂_{0|-1} = x*_0 = x0 (n,)."""
        self.x_pred[:] = x0
        self.x_filt[:] = x0
        self.x_nom[:] = x0
        self.nu[:] = 0.0

    @property
    def linearisation_point(self) -> np.ndarray:
        """Where to evaluate A_k, B_k this cycle: x̂_{k|k} (absolute) or x*_k (deviation)."""
        return self.x_filt if self.form == "absolute" else self.x_nom

    def kernel_arrays(self) -> tuple:
        """(C, G, H, x_pred, nu, x_filt, x_nom, deviation, t, w): what :func:`correct_kernel` and
        :func:`predict_kernel` take, for a kernel that calls them (:mod:`rtctrl.control.cycle`); the
        estimator's own arrays (the kernel updates the estimate in place)."""
        return (self.C, self.G, self.H, self.x_pred, self.nu, self.x_filt, self.x_nom, self._deviation,
                self._t, self._w)

    def correct(self, y: np.ndarray) -> np.ndarray:
        """Measurement update with y_k (p,); returns x̂_{k|k} (a view). RT-safe."""
        self._correct(self.C, self.G, self.x_pred, y, self.nu, self.x_filt)
        return self.x_filt

    def predict(self, A: np.ndarray, B: np.ndarray, u: np.ndarray, u_r: np.ndarray | None = None) -> None:
        """Time update with A_k (n,n), B_k (n,m), applied u_k (m,), reference part u_r,k (m,).

        ``u_r`` matters only in deviation form (x* is propagated under it; None = u). RT-safe.
        """
        self._predict(A, B, self.H, u, u if u_r is None else u_r, self.nu, self.x_pred, self.x_nom, self._t,
                      self._w, self._deviation)


def correct_kernel(C: np.ndarray, G: np.ndarray, x_pred: np.ndarray, y: np.ndarray, nu: np.ndarray,
                   x_filt: np.ndarray) -> None:
    """ν = y − C x̂_{k|k-1} into ``nu`` (p,), x̂_{k|k} = x̂_{k|k-1} + G ν into ``x_filt`` (n,);
    C (p, n), G (n, p). Compiled by :class:`Estimator`."""
    p, n = C.shape
    for i in range(p):
        s = 0.0
        for j in range(n):
            s += C[i, j] * x_pred[j]
        nu[i] = y[i] - s
    for i in range(n):
        s = 0.0
        for j in range(p):
            s += G[i, j] * nu[j]
        x_filt[i] = s + x_pred[i]


def predict_kernel(A: np.ndarray, B: np.ndarray, H: np.ndarray, u: np.ndarray, u_r: np.ndarray, nu: np.ndarray,
                   x_pred: np.ndarray, x_nom: np.ndarray, t: np.ndarray, w: np.ndarray, deviation: bool) -> None:
    """The time update of eq. (13) in place; A (n, n), B (n, m), H (n, p), u, u_r (m,), ν (p,);
    ``t``, ``w`` (n,) work arrays. Absolute form: x̂⁺ = A x̂ + B u + H ν. Deviation form: x*⁺ = A x* +
    B u_r into ``x_nom``, x̂⁺ = x*⁺ + A (x̂ − x*) + B (u − u_r) + H ν. Compiled by :class:`Estimator`."""
    n, m = B.shape
    p = nu.shape[0]
    for i in range(n):                # each product summed on its own, then added in the order of
        sa = 0.0                      # the numpy expression it replaced: ((A x + B u) [+ x*⁺]) + H ν
        for j in range(n):
            sa += A[i, j] * (x_pred[j] - x_nom[j] if deviation else x_pred[j])
        sb = 0.0
        for j in range(m):
            sb += B[i, j] * (u[j] - u_r[j] if deviation else u[j])
        s = sa + sb
        if deviation:
            na = 0.0
            for j in range(n):
                na += A[i, j] * x_nom[j]
            nb = 0.0
            for j in range(m):
                nb += B[i, j] * u_r[j]
            w[i] = na + nb
            s += w[i]
        sh = 0.0
        for j in range(p):
            sh += H[i, j] * nu[j]
        t[i] = s + sh
    for i in range(n):
        x_pred[i] = t[i]
        if deviation:
            x_nom[i] = w[i]
