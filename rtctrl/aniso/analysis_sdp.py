"""Independent analysis route: the norm of a system as the value of a convex SDP.

The template of :mod:`rtctrl.aniso.lmi` with Π = P, 𝔄 = PA, 𝔅 = PB, ℭ = C,
𝔇 = D is the strict bounded real lemma (spec/anisotropic.md §3.3): its value is
|||F|||_a² (a > 0), ‖F‖∞² (a = inf) or ‖F‖₂²/m (a = 0), attained at
η = 1/q_a. It shares no code with the Riccati algorithm of
:mod:`rtctrl.aniso.norms`, so the two cross-check each other (and the LMI
template used by every synthesis routine). Offline only.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from rtctrl.aniso import lmi
from rtctrl.aniso.lmi import USABLE, kind_of, val
from rtctrl.aniso.norms import _split
from rtctrl.aniso.statespace import require_stable


@dataclass(frozen=True)
class SdpNormResult:
    """gamma: the SDP bound (None if the solve failed); eta: its η (≈ 1/q_a; None for H2)."""

    gamma: float | None
    eta: float | None
    status: str
    solve_time: float
    total_time: float


def aniso_norm_sdp(A, B=None, C=None, D=None, a: float | None = None, *, solver: str = "CLARABEL",
                   eps: float = 0.0, delta: float | None = None,
                   solver_options: dict | None = None) -> SdpNormResult:
    """min γ² subject to the LMIs of spec §3.3 for F ~ (A, B, C, D) at level a.

    ``aniso_norm_sdp(A, B, C, D, a)`` or ``aniso_norm_sdp(sys, a)``. a = 0 is the
    H2 LMI (γ = ‖F‖₂/√m), a = inf the H∞ one. ``eps``: strictness margin (0 =
    non-strict, the exact value); ``delta``: use the delta form with this δ.
    """
    import cvxpy as cp

    sys, a = _split(A, B, C, D, a)
    kind_of(a)
    require_stable(sys.A)
    t0 = time.perf_counter()
    n = sys.n
    P = cp.Variable((n, n), symmetric=True)
    Ad = sys.A if delta is None else (sys.A - np.eye(n)) / delta
    perf = lmi.performance_lmis(a, sys.m, P, P @ Ad, P @ sys.B, sys.C, sys.D, eps=eps, delta=delta)
    prob = cp.Problem(cp.Minimize(perf.gamma2), perf.constraints)
    si = lmi.solve(prob, solver, t0, solver_options)
    if si.status not in USABLE or si.value is None:
        return SdpNormResult(None, None, si.status, si.solve_time, si.total_time)
    eta = None if perf.eta is None else float(val(perf.eta))
    return SdpNormResult(math.sqrt(max(si.value, 0.0)), eta, si.status, si.solve_time,
                         si.total_time)
