"""Build a controller of ``controller.kind`` from its settings, explicit values and gains.

Everything is prepared here, once, offline: gains, prediction-matrix buffers, gather
indices, weights. The controller's :meth:`update` then only evaluates the model and the law.
The builder of each kind is chosen through the one kinds table
(:data:`rtctrl.control.settings.KINDS`); the composition root (:mod:`rtctrl.assembly`)
supplies the robot, the reference, the period and the design's gains.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from rtctrl.control.base import Controller
from rtctrl.control.controllers import (C_POS, MpcAttenuationController, MpcController,
                                        ReferenceLawController)
from rtctrl.control.estimator import Estimator
from rtctrl.control.ha_laws import AttenuationController, ReferenceLaw
from rtctrl.control.mpc import MpcProblem
from rtctrl.control.settings import KINDS, ControllerConfig, estimator_for
from rtctrl.control.torque_limits import TorqueLimiter
from rtctrl.errors import ConfigError, ControlError

if TYPE_CHECKING:
    from rtctrl.aniso.robot_design import RobotDesigns
    from rtctrl.aniso.statespace import GeneralizedPlant
    from rtctrl.model import Robot
    from rtctrl.model.settings import DisturbanceConfig
    from rtctrl.model.trajectory import Reference


@dataclass(frozen=True)
class Gains:
    """The offline quantities one controller needs (shapes for n = 4, m = 4, p = 2).

    K_x (m,n), K_r (m,p): reference law u = K_x x + K_r r; H (n,p): predictor gain and
    G (n,p): filtered-state gain of the estimator (eq. 13 with C_e = I); attenuation:
    (A_c, B_c, C_c, D_c) of eq. (8) or None.
    """

    K_x: np.ndarray
    K_r: np.ndarray
    H: np.ndarray
    G: np.ndarray
    attenuation: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None


def filtered_state_gain(H: np.ndarray, G: np.ndarray | None, A: np.ndarray) -> np.ndarray:
    """The (n,p) filtered-state gain from a design's (H, G).

    G with n rows (C_e = I_n) is used as it is. A position-only G (C_e = C) or none is
    completed from H = A G_x (exact for uncorrelated process/measurement noise, spec §10):
    G_x = A⁻¹ H, keeping the design's own position rows when given.
    """
    H = np.asarray(H, dtype=float)
    n, p = H.shape
    if G is not None and np.shape(G) == (n, p):
        return np.array(G, dtype=float)
    Gx = np.linalg.solve(A, H)
    if G is not None:
        Gx[:np.shape(G)[0]] = G
    return Gx


def centre_plant(robot: Robot, period: float, disturbance: DisturbanceConfig,
                 x_op: np.ndarray | None = None) -> GeneralizedPlant:
    """The generalised plant (2) frozen at x_op (default: the centre at rest), C_e = I. Not RT.

    ``period`` s is the sampling time; the disturbance gains come from ``disturbance``
    (``sigma_a``, ``sigma_y``).
    """
    from rtctrl.aniso.statespace import GeneralizedPlant
    from rtctrl.model.matrices import plant_matrices

    x_op = np.zeros(4) if x_op is None else np.asarray(x_op, dtype=float)
    pm = plant_matrices(robot, x_op, period, sigma_a=disturbance.sigma_a, sigma_y=disturbance.sigma_y,
                        estimated="state")
    return GeneralizedPlant(A=pm.A, B_w=pm.B_w, B_u=pm.B, C_z=pm.C_z, D_zw=pm.D_zw, D_zu=pm.D_zu,
                            C_y=pm.C, D_yw=pm.D_yw, C_e=pm.C_e, D_ew=pm.D_ew, D_eu=pm.D_eu, dt=period)


def classical_gains(gp: GeneralizedPlant, with_attenuation: bool = False) -> Gains:
    """Design-free a = 0 gains of the plant ``gp`` (tests, benchmarks, a fallback). Not RT.

    K_x: LQR (H2 state feedback) of the robot's z (spec robot.md §3.7); K_r = the minimum-norm
    right inverse of the DC gain C (I − A − BK_x)⁻¹B (unit DC gain r -> y, formulation (d) of
    spec §6.3); (H, G): the steady-state Kalman filter (C_e = I). With ``with_attenuation``:
    the observer-based output feedback ξ⁺ = (A + BK_x − HC)ξ + Hδy, u_a = K_xξ as (8).
    """
    from rtctrl.aniso.classical import kalman, lqr

    K, _ = lqr(gp)
    A, B, C = gp.A, gp.B_u, gp.C_y
    K_r = np.linalg.pinv(C @ np.linalg.solve(np.eye(4) - A - B @ K, B))
    kf = kalman(gp)
    att = (A + B @ K - kf.H @ C, kf.H, K, np.zeros((4, 2))) if with_attenuation else None
    return Gains(K_x=K, K_r=K_r, H=kf.H, G=filtered_state_gain(kf.H, kf.G, A), attenuation=att)


def gains_from_design(settings: ControllerConfig, design: RobotDesigns) -> Gains:
    """Pick the gains of ``settings`` (kind, ha_design, estimator; ``auto`` at the level ``design.a``,
    :func:`rtctrl.control.settings.estimator_for`) out of a robot design.

    Reads ``design.reference[kind]`` (K_x, K_r), ``design.output_feedback[kind]``
    (A_c, B_c, C_c, D_c), ``design.filters[kind]`` / ``design.kalman`` (H, G) and
    ``design.plant.A`` (the design point); see :mod:`rtctrl.aniso.robot_design`.
    """
    cc = settings
    family = _kind(cc.kind).family
    law_kind = cc.kind if family == "reference_law" else cc.ha_design
    ref = _pick(design, "reference", law_kind)
    # estimator auto: the design's filter at a level a > 0, the Kalman filter (its a = 0 member) at a = 0
    est = estimator_for(cc.estimator, design.a) if cc.estimator == "auto" else cc.estimator
    flt = design.kalman if est == "kalman" else _pick(design, "filters", law_kind)
    att = None
    if uses_output_feedback(cc):
        of = _pick(design, "output_feedback", law_kind)
        att = (of.A_c, of.B_c, of.C_c, of.D_c)
    A = np.asarray(design.plant.A, dtype=float)
    return Gains(K_x=np.asarray(ref.K_x, float), K_r=np.asarray(ref.K_r, float),
                 H=np.asarray(flt.H, float), G=filtered_state_gain(flt.H, flt.G, A), attenuation=att)


def uses_output_feedback(settings: ControllerConfig) -> bool:
    """Whether the controller of ``settings`` runs the design's output-feedback controller (8):
    ``mpc_ha_attenuation``, ``ha_output_feedback``, ``mpc_ha_reference`` with ``ha_law = output_feedback``."""
    family = _kind(settings.kind).family
    return family in ("attenuation", "output_feedback") or (
        settings.kind == "mpc_ha_reference" and settings.ha_law == "output_feedback")


def _pick(design: Any, table: str, kind: str) -> Any:
    entries = getattr(design, table)
    if kind not in entries or entries[kind] is None:
        raise ControlError(f"the design has no {table} entry for {kind!r} (has: {', '.join(entries)})")
    return entries[kind]


def _kind(kind: str) -> Any:
    try:
        return KINDS[kind]
    except KeyError:
        raise ConfigError("controller.kind", f"must be one of {', '.join(KINDS)}; got {kind!r}") from None


def make_controller(settings: ControllerConfig, gains: Gains | None, *, robot: Robot, reference: Reference,
                    period: float, u_max: float) -> Controller:
    """The controller of ``settings.kind`` from explicit gains (None for a kind without a design). Not RT.

    ``robot`` provides the model and FK, ``reference`` the trajectory, ``period`` s the
    sampling time, ``u_max`` N m the torque limit of every drive.
    """
    kind = _kind(settings.kind)
    if kind.design and gains is None:
        raise ControlError(f"controller.kind {settings.kind!r} needs the design's gains")
    return _BUILDERS[kind.family](settings, gains, robot, reference, float(period), float(u_max))


def _estimator(cc: ControllerConfig, gains: Gains) -> Estimator:
    return Estimator(gains.H, gains.G, C_POS, form=cc.estimator_form)


def _computed_torque(cc: ControllerConfig, gains: Gains | None, robot: Robot, reference: Reference,
                     Ts: float, u_max: float) -> Controller:
    from rtctrl.control.computed_torque import ComputedTorqueController

    return ComputedTorqueController(robot, reference, Ts, u_max=u_max)


def _reference_law(cc: ControllerConfig, gains: Gains, robot: Robot, reference: Reference,
                   Ts: float, u_max: float) -> Controller:
    if cc.reference_feedforward == "preview":
        from rtctrl.control.ha_laws import NominalTrajectory
        from rtctrl.control.output_feedback_laws import PreviewReferenceController

        return PreviewReferenceController(cc.kind, robot, reference, Ts, _estimator(cc, gains), u_max,
                                          gains.K_x, NominalTrajectory(robot, reference, Ts))
    return ReferenceLawController(cc.kind, robot, reference, Ts, _estimator(cc, gains), u_max,
                                  ReferenceLaw(gains.K_x, gains.K_r))


def _limiter(cc: ControllerConfig, u_max: float) -> TorqueLimiter:
    return TorqueLimiter(u_max, cc.torque_limit, cc.box_max_iter, cc.limits, cc.horizon, 4)


def _mpc(cc: ControllerConfig, gains: Gains, robot: Robot, reference: Reference,
         Ts: float, u_max: float) -> Controller:
    limiter = _limiter(cc, u_max)
    keep = cc.limits == "horizon"
    if cc.kind == "mpc_ha_reference" and (cc.ha_law == "output_feedback" or cc.reference_feedforward == "preview"):
        return _mpc_nominal_law(cc, gains, robot, reference, Ts, u_max, limiter)
    if cc.kind == "mpc_ha_reference":
        pb = MpcProblem(C_POS, 4, cc.horizon, cc.q_yr, cc.q_u, cc.q_du, gains.K_x, gains.K_r, solver=cc.solver,
                        keep_hessian=keep)
    else:
        q_yr, q_u = (cc.tuned.q_yr, cc.tuned.q_u) if cc.kind == "mpc_tuned" else (cc.q_yr, cc.q_u)
        pb = MpcProblem(C_POS, 4, cc.horizon, q_yr, q_u, solver=cc.solver, keep_hessian=keep)
    return MpcController(cc.kind, robot, reference, Ts, _estimator(cc, gains), u_max, pb, limiter,
                         fallback=_fallback(cc, gains))


def _attenuation(cc: ControllerConfig, gains: Gains, robot: Robot, reference: Reference,
                 Ts: float, u_max: float) -> Controller:
    att = _attenuation_law(cc, gains)
    limiter = _limiter(cc, u_max)
    pb = MpcProblem(C_POS, 4, cc.horizon, cc.q_yr, cc.q_u, solver=cc.solver, keep_hessian=cc.limits == "horizon")
    return MpcAttenuationController(cc.kind, robot, reference, Ts, _estimator(cc, gains), u_max, pb, limiter,
                                    att, fallback=_fallback(cc, gains))


def _attenuation_law(cc: ControllerConfig, gains: Gains) -> AttenuationController:
    if gains.attenuation is None:
        raise ControlError(f"controller.kind {cc.kind!r} needs the output-feedback controller (A_c, B_c, C_c, D_c)"
                           + (" (controller.ha_law = output_feedback)" if cc.kind == "mpc_ha_reference" else ""))
    return AttenuationController(*gains.attenuation)


def _output_feedback(cc: ControllerConfig, gains: Gains, robot: Robot, reference: Reference,
                     Ts: float, u_max: float) -> Controller:
    from rtctrl.control.ha_laws import NominalTrajectory
    from rtctrl.control.output_feedback_laws import HaOutputFeedbackController

    return HaOutputFeedbackController(cc.kind, robot, reference, Ts, _estimator(cc, gains), u_max,
                                      _attenuation_law(cc, gains), NominalTrajectory(robot, reference, Ts))


def _mpc_nominal_law(cc: ControllerConfig, gains: Gains, robot: Robot, reference: Reference,
                     Ts: float, u_max: float, limiter: TorqueLimiter) -> Controller:
    """mpc_ha_reference with u_Ha = the output-feedback law (ha_law) or the preview reference law."""
    from rtctrl.control.ha_laws import NominalTrajectory
    from rtctrl.control.output_feedback_laws import HorizonLaw, MpcNominalLawController

    att = _attenuation_law(cc, gains) if cc.ha_law == "output_feedback" else None
    if att is not None:
        hl = HorizonLaw(C_POS, 4, 4, cc.horizon, output_feedback=(att.A_c, att.B_c, att.C_c, att.D_c))
    else:
        hl = HorizonLaw(C_POS, 4, 4, cc.horizon, K_x=gains.K_x)
    pb = hl.problem(cc.q_yr, cc.q_u, cc.q_du, cc.solver,
                    keep_hessian=cc.limits == "horizon")
    return MpcNominalLawController(cc.kind, robot, reference, Ts, _estimator(cc, gains), u_max, hl, pb, limiter,
                                   NominalTrajectory(robot, reference, Ts), att, cc.anytime)


def _fallback(cc: ControllerConfig, gains: Gains) -> ReferenceLaw | None:
    """The anytime fallback of the MPC kinds: the design's static law (``controller.anytime``)."""
    return ReferenceLaw(gains.K_x, gains.K_r) if cc.anytime else None


#: family of :data:`KINDS` -> builder
_BUILDERS: dict[str, Callable[..., Controller]] = {
    "computed_torque": _computed_torque,
    "reference_law": _reference_law,
    "mpc": _mpc,
    "attenuation": _attenuation,
    "output_feedback": _output_feedback,
}
