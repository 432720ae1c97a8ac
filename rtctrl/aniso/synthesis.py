"""Convex H2 / H∞ / anisotropic synthesis: state feedback, output feedback, filter.

One anisotropy level ``a`` selects the criterion minimised over the closed loop
T (from w to z, or from w to the estimation error):

* ``a = 0``     H2:   γ bounds ‖T‖₂/√m_w  (= |||T|||₀),
* ``0 < a < ∞`` H_a:  γ bounds |||T|||_a (spec/anisotropic.md §4–§6),
* ``a = inf``   H∞:   γ bounds ‖T‖∞.

a = 0 and a = ∞ have their own LMIs (the H_a problem degenerates there, spec
§3.3, §7.1). Every result carries the solver's status, its solve time, the
total time including the cvxpy compilation, and the norm of the designed
closed loop **re-computed** by :mod:`rtctrl.aniso.norms` (``achieved``).
A result is ``ok`` only if the solver returned a point, the closed loop is
stable and ``achieved <= gamma (1 + rtol)``; otherwise ``status`` says why,
``message`` explains, and the gain fields are None — never silently wrong gains.

Numerics: ``scaling`` ("h2" / "kalman" / a :class:`~rtctrl.aniso.scaling.Scaling`)
and ``delta`` (delta-form LMIs, normally the sample period) implement the
recipe of spec §10; ``eps`` is the strictness margin in scaled coordinates.
Offline only (not RT-safe): each call builds and solves an SDP.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from rtctrl.errors import DesignError
from rtctrl.aniso import lmi
from rtctrl.aniso.lmi import USABLE, kind_of, val
from rtctrl.aniso.norms import aniso_norm, h2_norm, hinf_norm
from rtctrl.aniso.scaling import (Scaling, h2_scaling, identity_scaling, kalman_scaling,
                                  scale_plant)
from rtctrl.aniso.classical import kalman, lqr
from rtctrl.aniso.statespace import GeneralizedPlant, StateSpace, require_stable, spectral_radius

DEFAULT_SOLVER = "CLARABEL"


# ------------------------------------------------------------------ results
@dataclass(frozen=True)
class SynthesisResult:
    """Common part of every synthesis result.

    gamma: certified bound on the criterion (None if the solve failed);
    achieved: the criterion of the designed closed loop recomputed by the
    Riccati / Lyapunov / level-set algorithms; status: the solver status, or
    "unstable" / "inaccurate" when the re-check failed; solve_time: solver time
    [s]; total_time: wall time including the cvxpy compilation [s];
    spectral_radius: ρ of the closed-loop A; info: extra diagnostics (η, scaling,
    conditioning).
    """

    kind: str
    a: float
    gamma: float | None
    achieved: float | None
    status: str
    ok: bool
    message: str
    solve_time: float
    total_time: float
    spectral_radius: float | None
    closed_loop: StateSpace | None
    info: dict = field(default_factory=dict)

    def require(self) -> "SynthesisResult":
        """Return self if ok, else raise :class:`DesignError` with the message and status."""
        if not self.ok:
            raise DesignError(self.message, self.status)
        return self

    @property
    def relative_gap(self) -> float | None:
        """gamma / achieved − 1 (conservatism of the certificate; ~0 at a tight optimum)."""
        if self.gamma is None or not self.achieved:
            return None
        return self.gamma / self.achieved - 1.0


@dataclass(frozen=True)
class StateFeedbackResult(SynthesisResult):
    """u = K x; K (m_u, n)."""

    K: np.ndarray | None = None


@dataclass(frozen=True)
class OutputFeedbackResult(SynthesisResult):
    """ξ⁺ = A_c ξ + B_c y, u = C_c ξ + D_c y; A_c (n, n), B_c (n, p_y), C_c (m_u, n), D_c (m_u, p_y)."""

    A_c: np.ndarray | None = None
    B_c: np.ndarray | None = None
    C_c: np.ndarray | None = None
    D_c: np.ndarray | None = None


@dataclass(frozen=True)
class FilterResult(SynthesisResult):
    """x̂⁺ = A x̂ + B_u u + H (y − C_y x̂), ê = C_e x̂ + D_eu u + G (y − C_y x̂);
    H (n, p_y), G (p_e, p_y)."""

    H: np.ndarray | None = None
    G: np.ndarray | None = None


# ------------------------------------------------------------------ helpers
def criterion(sys: StateSpace, a: float) -> float:
    """The criterion minimised at level a: ‖T‖₂/√m (a=0), |||T|||_a, ‖T‖∞ (a=inf)."""
    kind = kind_of(a)
    if kind == "h2":
        return h2_norm(sys) / math.sqrt(sys.m)
    if kind == "hinf":
        return hinf_norm(sys)
    return aniso_norm(sys, a)[0]


def _resolve_scaling(plant: GeneralizedPlant, scaling) -> Scaling:
    if scaling is None or scaling == "none":
        return identity_scaling(plant)
    if isinstance(scaling, Scaling):
        return scaling
    if scaling == "h2":
        return h2_scaling(plant)
    if scaling == "kalman":
        return kalman_scaling(plant)
    raise DesignError(f"unknown scaling {scaling!r} (use None, 'h2', 'kalman' or a Scaling)")


def _finish(cls, kind, a, info_solve, gamma, closed_loop, gains, rtol, extra, **gain_none):
    """Re-check the designed closed loop and build the result."""
    t0 = extra.pop("_t0")
    base = dict(kind=kind, a=a, solve_time=info_solve.solve_time,
                total_time=info_solve.total_time, info=extra)
    if info_solve.status not in USABLE or closed_loop is None:
        return cls(gamma=None, achieved=None, status=info_solve.status, ok=False,
                   message=info_solve.message or f"solver status {info_solve.status}",
                   spectral_radius=None, closed_loop=None, **base, **gain_none)
    rho = spectral_radius(closed_loop.A)
    if not rho < 1.0:
        return cls(gamma=gamma, achieved=None, status="unstable", ok=False,
                   message=f"{kind} design: closed loop not stable (spectral radius {rho:.9g}); "
                           f"solver status was {info_solve.status!r}",
                   spectral_radius=rho, closed_loop=closed_loop, **base, **gain_none)
    achieved = criterion(closed_loop, a)
    base["total_time"] = time.perf_counter() - t0
    if achieved > gamma * (1.0 + rtol):
        return cls(gamma=gamma, achieved=achieved, status="inaccurate", ok=False,
                   message=f"{kind} design (a={a:g}): achieved norm {achieved:.9g} exceeds the "
                           f"bound gamma {gamma:.9g} by {achieved / gamma - 1:.2e} > rtol {rtol:g} "
                           f"(solver status {info_solve.status!r}); gains rejected",
                   spectral_radius=rho, closed_loop=closed_loop, **base, **gain_none)
    return cls(gamma=gamma, achieved=achieved, status=info_solve.status, ok=True,
               message=f"{kind} design (a={a:g}): gamma {gamma:.9g}, achieved {achieved:.9g} "
                       f"(solver status {info_solve.status!r})",
               spectral_radius=rho, closed_loop=closed_loop, **base, **gains)


def _delta_parts(A: np.ndarray, B: np.ndarray, delta: float | None):
    """(A_d, B_d) = ((A − I)/δ, B/δ) for the delta form, or (A, B)."""
    if delta is None:
        return A, B
    if not delta > 0:
        raise DesignError(f"delta must be > 0 (the sample period), got {delta!r}")
    return (A - np.eye(A.shape[0])) / delta, B / delta


def _common_args(a, eps, rtol, solver):
    kind = kind_of(a)
    if not eps >= 0:
        raise DesignError(f"eps must be >= 0, got {eps!r}")
    if not rtol >= 0:
        raise DesignError(f"rtol must be >= 0, got {rtol!r}")
    return kind, solver or DEFAULT_SOLVER


# ------------------------------------------------------------------ staged solve
def _solve_staged(build, solver, t0, options, eps, center, recondition=None):
    """Stage 1 minimises γ²; an optional stage 2 keeps γ² <= (1 + slack)·γ*² and
    either maximises the margin s of LMI1 ⪰ sI (``center`` = slack; a well-centred,
    suboptimal point whose certificate survives solver tolerances — useful for H∞,
    where the optimum sits on the boundary) or, for output feedback, maximises s in
    [Y, I; I, X − sI] ⪰ 0 (``recondition`` = (slack, bound), spec §7.3).
    ``build(margin)`` returns a dict with "perf" and the variables. If stage 2
    fails, the stage-1 point is kept and the failure is recorded in the info.
    Returns (SolveInfo, variables, info dict).
    """
    import cvxpy as cp

    v = build(None)
    prob = cp.Problem(cp.Minimize(v["perf"].gamma2), v["perf"].constraints)
    si = lmi.solve(prob, solver, t0, options)
    extra: dict = {}
    if si.status not in USABLE or (center is None and recondition is None):
        return si, v, extra
    g_star = si.value
    s_var = cp.Variable()
    if recondition is not None:
        slack, bound = recondition
        v2 = build(None)
        n = v2["X"].shape[0]
        x_max = float(np.max(np.linalg.eigvalsh(val(v["X"]))))
        y_max = float(np.max(np.linalg.eigvalsh(val(v["Y"]))))
        more = [lmi.psd(bound * x_max * np.eye(n) - v2["X"], 0.0),
                lmi.psd(bound * y_max * np.eye(n) - v2["Y"], 0.0),
                lmi.psd(cp.bmat([[v2["Y"], np.eye(n)], [np.eye(n), v2["X"] - s_var * np.eye(n)]]),
                        0.0)]
        stage = "recondition"
    else:
        slack = center
        v2 = build(s_var)
        more = [s_var >= eps, s_var <= 1.0]
        stage = "center"
    cons = v2["perf"].constraints + more + [v2["perf"].gamma2 <= (1.0 + slack) * g_star]
    si2 = lmi.solve(cp.Problem(cp.Maximize(s_var), cons), solver, t0, options)
    extra["stage1"] = {"status": si.status, "gamma2_scaled": g_star, "solve_time": si.solve_time}
    extra["stage2"] = {"kind": stage, "slack": slack, "status": si2.status}
    if si2.status not in USABLE:
        extra["stage2"]["message"] = si2.message
        return si, v, extra
    extra["stage2"]["s"] = float(val(s_var))
    si2.value = float(val(v2["perf"].gamma2))
    si2.solve_time += si.solve_time
    return si2, v2, extra


# ------------------------------------------------------------------ state feedback
def synthesize_state_feedback(plant: GeneralizedPlant, a: float, *, solver: str | None = None,
                              eps: float = 1e-9, scaling=None, delta: float | None = None,
                              center: float | None = None, rtol: float = 1e-5,
                              solver_options: dict | None = None) -> StateFeedbackResult:
    """Optimal u = K x for the criterion at level a (spec §4).

    Variables Q = P⁻¹ ≻ 0, Z = K Q; blocks Π = Q, 𝔄 = AQ + B_uZ, 𝔅 = B_w,
    ℭ = C_zQ + D_zuZ, 𝔇 = D_zw (the template of :mod:`rtctrl.aniso.lmi`), K = ZQ⁻¹.
    Closed loop: (A + B_uK, B_w, C_z + D_zuK, D_zw). ``center``: relative slack on
    γ² of the centring stage (see :func:`_solve_staged`), None = off.
    """
    import cvxpy as cp

    t0 = time.perf_counter()
    kind, solver = _common_args(a, eps, rtol, solver)
    sc = _resolve_scaling(plant, scaling)
    sp = scale_plant(plant, sc)
    n, m_u = sp.n, sp.m_u
    Ad, Bd = _delta_parts(sp.A, sp.B_u, delta)

    def build(margin):
        Q = cp.Variable((n, n), symmetric=True)
        Zk = cp.Variable((m_u, n))
        perf = lmi.performance_lmis(a, sp.m_w, Q, Ad @ Q + Bd @ Zk, sp.B_w,
                                    sp.C_z @ Q + sp.D_zu @ Zk, sp.D_zw, eps=eps, delta=delta,
                                    margin=margin)
        return {"Q": Q, "Z": Zk, "perf": perf}

    si, v, extra = _solve_staged(build, solver, t0, solver_options, eps, center)
    extra.update(_t0=t0, scaling=sc, delta=delta)
    if si.status not in USABLE:
        return _finish(StateFeedbackResult, kind, a, si, None, None, {}, rtol, extra, K=None)
    K_s = np.linalg.solve(val(v["Q"]).T, val(v["Z"]).T).T
    K = (sc.S_u[:, None] * K_s) / sc.T_x[None, :]
    gamma = math.sqrt(max(si.value, 0.0)) / sc.s_z
    if v["perf"].eta is not None:
        extra["eta"] = float(val(v["perf"].eta)) / sc.s_z**2
    cl = StateSpace(plant.A + plant.B_u @ K, plant.B_w, plant.C_z + plant.D_zu @ K, plant.D_zw,
                    dt=plant.dt)
    return _finish(StateFeedbackResult, kind, a, si, gamma, cl, {"K": K}, rtol, extra, K=None)


# ------------------------------------------------------------------ output feedback
def output_feedback_closed_loop(plant: GeneralizedPlant, A_c, B_c, C_c, D_c) -> StateSpace:
    """Closed loop of the plant with ξ⁺ = A_cξ + B_cy, u = C_cξ + D_cy (spec §5.1), state [x; ξ]."""
    A, Bw, Bu, Cz, Dzw, Dzu, Cy, Dyw = (plant.A, plant.B_w, plant.B_u, plant.C_z, plant.D_zw,
                                        plant.D_zu, plant.C_y, plant.D_yw)
    Acl = np.block([[A + Bu @ D_c @ Cy, Bu @ C_c], [B_c @ Cy, A_c]])
    Bcl = np.vstack([Bw + Bu @ D_c @ Dyw, B_c @ Dyw])
    Ccl = np.hstack([Cz + Dzu @ D_c @ Cy, Dzu @ C_c])
    Dcl = Dzw + Dzu @ D_c @ Dyw
    return StateSpace(Acl, Bcl, Ccl, Dcl, dt=plant.dt)


def matched_scaling(plant: GeneralizedPlant, a: float, output_feedback: bool) -> Scaling:
    """:func:`~rtctrl.aniso.scaling.h2_scaling`'s T_x, S_u, S_y with s_z = 1/criterion(T_ref, a), the scale matched
    to the design's own level ``a`` (used for H∞, where the H2 scale is far off).

    T_ref is a stabilising controller whose criterion at level ``a`` (‖·‖₂/√m_w, |||·|||_a or
    ‖·‖∞) bounds the optimum from above, so the scaled optimum is at most 1: the LQR loop
    u = K_l x for state feedback, the observer-based LQG loop ξ⁺ = (A + B_uK_l − HC_y)ξ + Hy,
    u = K_lξ (H the Kalman predictor gain) for ``output_feedback``. See :mod:`rtctrl.aniso.scaling`.
    """
    base = h2_scaling(plant)
    K, _ = lqr(plant)
    if output_feedback:
        H = kalman(plant).H
        C_y, _ = plant.measurement("matched_scaling")
        cl = output_feedback_closed_loop(plant, plant.A + plant.B_u @ K - H @ C_y, H, K,
                                         np.zeros((plant.m_u, plant.p_y)))
    else:
        cl = StateSpace(plant.A + plant.B_u @ K, plant.B_w, plant.C_z + plant.D_zu @ K, plant.D_zw,
                        dt=plant.dt)
    require_stable(cl.A, "reference loop of the matched scaling")
    g = criterion(cl, a)
    return Scaling(base.T_x, base.S_u, base.S_y, s_z=1.0 / g if g > 0 else base.s_z)


def _of_problem(sp: GeneralizedPlant, a: float, eps: float, delta: float | None, margin=None):
    """Variables and constraints of the output-feedback LMIs (spec §5.2) on the scaled plant."""
    import cvxpy as cp

    n, m_u, p_y = sp.n, sp.m_u, sp.p_y
    A, Bw, Bu, Cz, Dzw, Dzu, Cy, Dyw = (sp.A, sp.B_w, sp.B_u, sp.C_z, sp.D_zw, sp.D_zu,
                                        sp.C_y, sp.D_yw)
    X = cp.Variable((n, n), symmetric=True)
    Y = cp.Variable((n, n), symmetric=True)
    Ab = cp.Variable((n, n))      # 𝐀 (or 𝐀_d in delta form: 𝐀 = I + δ𝐀_d)
    Bb = cp.Variable((n, p_y))    # 𝐁 (or 𝐁_d: 𝐁 = δ𝐁_d)
    Cb = cp.Variable((m_u, n))
    Db = cp.Variable((m_u, p_y))
    eye = np.eye(n)
    Pi = cp.bmat([[Y, eye], [eye, X]])
    Ad, Bd = _delta_parts(A, Bu, delta)
    AA = cp.bmat([[Ad @ Y + Bd @ Cb, Ad + Bd @ Db @ Cy], [Ab, X @ Ad + Bb @ Cy]])
    Bb_full = Bb if delta is None else delta * Bb
    BB = cp.vstack([Bw + Bu @ Db @ Dyw, X @ Bw + Bb_full @ Dyw])
    CC = cp.hstack([Cz @ Y + Dzu @ Cb, Cz + Dzu @ Db @ Cy])
    DD = Dzw + Dzu @ Db @ Dyw
    perf = lmi.performance_lmis(a, sp.m_w, Pi, AA, BB, CC, DD, eps=eps, delta=delta,
                                margin=margin)
    return dict(X=X, Y=Y, Ab=Ab, Bb=Bb, Cb=Cb, Db=Db, perf=perf)


def _reconstruct(sp: GeneralizedPlant, v: dict, delta: float | None):
    """Controller from the LMI variables (spec §5.3), delta-aware.

    Returns (A_c, B_c, C_c, D_c, cond(I − XY), λ_min(X − Y⁻¹)).
    """
    X, Y = val(v["X"]), val(v["Y"])
    X, Y = (X + X.T) / 2, (Y + Y.T) / 2
    Ab, Bb, Cb, Db = val(v["Ab"]), val(v["Bb"]), val(v["Cb"]), val(v["Db"])
    n = sp.n
    A, Bu, Cy = sp.A, sp.B_u, sp.C_y
    Wl, s, Wrt = np.linalg.svd(np.eye(n) - X @ Y)
    U = Wl * np.sqrt(s)
    V = Wrt.T * np.sqrt(s)
    cond = float(s[0] / s[-1]) if s[-1] > 0 else math.inf
    Dc = Db
    Cc = np.linalg.solve(V, (Cb - Dc @ Cy @ Y).T).T           # (𝐂 − D_cC_yY)V⁻ᵀ
    if delta is None:
        Bc = np.linalg.solve(U, Bb - X @ Bu @ Dc)
        core = Ab - X @ (A + Bu @ Dc @ Cy) @ Y - U @ Bc @ Cy @ Y - X @ Bu @ Cc @ V.T
        Ac = np.linalg.solve(U, np.linalg.solve(V, core.T).T)
    else:
        # 𝐀 = I + δ𝐀_d, 𝐁 = δ𝐁_d, A = I + δA_d, B_u = δB_d: the identity part of
        # the bracket is I − XY = UVᵀ, so A_c = I + δ·A_cd without cancellation.
        Ad, Bd = _delta_parts(A, Bu, delta)
        Bcd = np.linalg.solve(U, Bb - X @ Bd @ Dc)
        core = Ab - X @ (Ad + Bd @ Dc @ Cy) @ Y - U @ Bcd @ Cy @ Y - X @ Bd @ Cc @ V.T
        Ac = np.eye(n) + delta * np.linalg.solve(U, np.linalg.solve(V, core.T).T)
        Bc = delta * Bcd
    lam = float(np.min(np.linalg.eigvalsh(X - np.linalg.inv(Y))))
    return Ac, Bc, Cc, Dc, cond, lam


def synthesize_output_feedback(plant: GeneralizedPlant, a: float, *, solver: str | None = None,
                               eps: float = 1e-9, scaling=None, delta: float | None = None,
                               center: float | None = None, rtol: float = 1e-5,
                               recondition: bool = False, recondition_slack: float = 1e-3,
                               recondition_bound: float = 10.0,
                               solver_options: dict | None = None) -> OutputFeedbackResult:
    """Full-order dynamic output feedback ξ⁺ = A_cξ + B_cy, u = C_cξ + D_cy (spec §5; paper eq. 8, 11).

    LMIs of spec §5.2 with the linearising change of variables (X, Y, 𝐀, 𝐁, 𝐂, 𝐃);
    reconstruction (11) with the balanced U, V from the SVD of I − XY.
    ``recondition``: a second SDP with γ² <= (1 + recondition_slack)·γ*² maximises
    s in [Y, I; I, X − sI] ⪰ 0 with X, Y bounded by recondition_bound times their
    first-solve largest eigenvalues (spec §7.3), making I − XY better conditioned.
    ``center``: the margin-centring second stage instead (ignored with recondition).
    info: "cond_I_XY", "lambda_min_X_minus_Yinv" (scaled coordinates), "eta".
    """
    t0 = time.perf_counter()
    kind, solver = _common_args(a, eps, rtol, solver)
    plant.require_measurement("output feedback")
    sc = _resolve_scaling(plant, scaling)
    sp = scale_plant(plant, sc)
    si, v, extra = _solve_staged(lambda margin: _of_problem(sp, a, eps, delta, margin), solver,
                                 t0, solver_options, eps, None if recondition else center,
                                 (recondition_slack, recondition_bound) if recondition else None)
    extra.update(_t0=t0, scaling=sc, delta=delta)
    none = dict(A_c=None, B_c=None, C_c=None, D_c=None)
    if si.status not in USABLE:
        return _finish(OutputFeedbackResult, kind, a, si, None, None, {}, rtol, extra, **none)
    Ac, Bc_s, Cc_s, Dc_s, cond, lam = _reconstruct(sp, v, delta)
    Sy = sc.S_y if sc.S_y is not None else np.ones(sp.p_y)
    Bc = Bc_s / Sy[None, :]
    Cc = sc.S_u[:, None] * Cc_s
    Dc = (sc.S_u[:, None] * Dc_s) / Sy[None, :]
    gamma = math.sqrt(max(si.value, 0.0)) / sc.s_z
    extra.update(cond_I_XY=cond, lambda_min_X_minus_Yinv=lam)
    if v["perf"].eta is not None:
        extra["eta"] = float(val(v["perf"].eta)) / sc.s_z**2
    cl = output_feedback_closed_loop(plant, Ac, Bc, Cc, Dc)
    return _finish(OutputFeedbackResult, kind, a, si, gamma, cl,
                   dict(A_c=Ac, B_c=Bc, C_c=Cc, D_c=Dc), rtol, extra, **none)


# ------------------------------------------------------------------ filter
def filter_plant(plant: GeneralizedPlant, D_c: np.ndarray | None = None) -> GeneralizedPlant:
    """The plant seen by the estimator of paper eq. (12)–(13) when u_a = C_cξ + D_c δy.

    A_xx = A + B_uD_cC_y, B_x = B_w + B_uD_cD_yw, C_ex = C_e + D_euD_cC_y,
    D_e = D_ew + D_euD_cD_yw. The optimal error dynamics do not depend on D_c:
    the gains satisfy H_paper = H + B_uD_c and G_paper = G + D_euD_c, with (H, G)
    the gains designed for D_c = 0 (u treated as a known input).
    """
    if D_c is None:
        return plant
    Dc = np.asarray(D_c, float)
    return plant.replace(A=plant.A + plant.B_u @ Dc @ plant.C_y,
                         B_w=plant.B_w + plant.B_u @ Dc @ plant.D_yw,
                         C_e=plant.C_e + plant.D_eu @ Dc @ plant.C_y,
                         D_ew=plant.D_ew + plant.D_eu @ Dc @ plant.D_yw)


def filter_error_system(plant: GeneralizedPlant, H, G) -> StateSpace:
    """Error system of the estimator: (A − HC_y, B_w − HD_yw, C_e − GC_y, D_ew − GD_yw)."""
    return StateSpace(plant.A - H @ plant.C_y, plant.B_w - H @ plant.D_yw,
                      plant.C_e - G @ plant.C_y, plant.D_ew - G @ plant.D_yw, dt=plant.dt)


def synthesize_filter(plant: GeneralizedPlant, a: float, *, solver: str | None = None,
                      eps: float = 1e-9, scaling=None, delta: float | None = None,
                      center: float | None = None, rtol: float = 1e-5,
                      solver_options: dict | None = None) -> FilterResult:
    """Optimal estimator gains (H, G) for the criterion at level a (spec §6.2; paper eq. 13–22).

    Variables ℛ ≻ 0, 𝒳 = ℛH, G; blocks Π = ℛ, 𝔄 = ℛA − 𝒳C_y, 𝔅 = ℛB_w − 𝒳D_yw,
    ℭ = C_e − GC_y, 𝔇 = D_ew − GD_yw; H = ℛ⁻¹𝒳. For the paper's controller-dependent
    matrices pass ``filter_plant(plant, D_c)``. The estimator convention is that of
    :class:`~rtctrl.aniso.classical.KalmanFilter`.
    """
    import cvxpy as cp

    t0 = time.perf_counter()
    kind, solver = _common_args(a, eps, rtol, solver)
    plant.require_estimated_output("filter synthesis")
    sc = _resolve_scaling(plant, scaling)
    sp = scale_plant(plant, sc)
    n, p_y, p_e = sp.n, sp.p_y, sp.p_e
    Ad, _ = _delta_parts(sp.A, sp.B_u, delta)

    def build(margin):
        Rv = cp.Variable((n, n), symmetric=True)
        Xv = cp.Variable((n, p_y))    # 𝒳 (or 𝒳_d: 𝒳 = δ𝒳_d)
        Gv = cp.Variable((p_e, p_y))
        X_full = Xv if delta is None else delta * Xv
        perf = lmi.performance_lmis(a, sp.m_w, Rv, Rv @ Ad - Xv @ sp.C_y,
                                    Rv @ sp.B_w - X_full @ sp.D_yw, sp.C_e - Gv @ sp.C_y,
                                    sp.D_ew - Gv @ sp.D_yw, eps=eps, delta=delta, margin=margin)
        return {"R": Rv, "X": X_full, "G": Gv, "perf": perf}

    si, v, extra = _solve_staged(build, solver, t0, solver_options, eps, center)
    extra.update(_t0=t0, scaling=sc, delta=delta)
    if si.status not in USABLE:
        return _finish(FilterResult, kind, a, si, None, None, {}, rtol, extra, H=None, G=None)
    Sy = sc.S_y if sc.S_y is not None else np.ones(p_y)
    H_s = np.linalg.solve(val(v["R"]), val(v["X"]))
    H = (sc.T_x[:, None] * H_s) / Sy[None, :]
    G = val(v["G"]) / Sy[None, :] / sc.s_e
    gamma = math.sqrt(max(si.value, 0.0)) / sc.s_e
    if v["perf"].eta is not None:
        extra["eta"] = float(val(v["perf"].eta)) / sc.s_e**2
    err = filter_error_system(plant, H, G)
    return _finish(FilterResult, kind, a, si, gamma, err, {"H": H, "G": G}, rtol, extra,
                   H=None, G=None)
