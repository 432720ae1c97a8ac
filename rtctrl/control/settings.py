"""The ``controller:`` configuration section (light module: no heavy imports).

Weights follow the paper's convention: ``Q_YR``, ``Q_U``, ``Q_ΔU`` are the
*square roots* of the weights, J = ||Q_YR (Ŷ − R)||² + ||Q_U U||² + ...; the
config holds their diagonals per step (the same for every step of the horizon).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

from rtctrl.schema import setting
from rtctrl.errors import ConfigError


class Kind(NamedTuple):
    """One controller kind: how the factory builds it and whether it needs the offline design."""

    family: str       # the builder in rtctrl.control.factory: mpc, reference_law, attenuation, computed_torque
    design: bool      # needs the robot design (gains of rtctrl.aniso)
    doc: str


#: The one table of controller kinds: the config's choices, the factory's dispatch and
#: whether a design is needed all derive from it.
KINDS: dict[str, Kind] = {
    "mpc_ha_reference": Kind("mpc", True, "modified MPC with reference H_a control (paper eqs. 31-41, proposed)"),
    "mpc_ha_attenuation": Kind("attenuation", True, "MPC + H_a output-feedback attenuation (eq. 30)"),
    "mpc": Kind("mpc", True, "conventional MPC (eqs. 23-29)"),
    "mpc_tuned": Kind("mpc", True, "conventional MPC with tuned weights (Fig. 4)"),
    "ha": Kind("reference_law", True, "H_a reference law u = K_x x + K_r r"),
    "h2": Kind("reference_law", True, "H2 reference law (a = 0)"),
    "hinf": Kind("reference_law", True, "H-infinity reference law (a -> inf)"),
    "ha_output_feedback": Kind("output_feedback", True,
                               "H_a dynamic output feedback (eq. 8) of controller.ha_design on the measured "
                               "y - r about the reference's nominal trajectory, plus its nominal torque"),
    "computed_torque": Kind("computed_torque", False, "computed torque with minimum-norm distribution"),
}


#: ``controller.estimator`` values (:func:`estimator_for` resolves ``auto``).
ESTIMATORS = ("auto", "design", "kalman")


def estimator_for(estimator: str, a: float) -> str:
    """The estimator ``controller.estimator`` names at the design level ``a`` (nat/step, resolved):
    ``auto`` -> ``design`` (the anisotropic filter) when a > 0, ``kalman`` (its a = 0 member) at a = 0."""
    if estimator != "auto":
        return estimator
    return "design" if a > 0 else "kalman"


@dataclass(frozen=True)
class TunedMpcConfig:
    """Weights of ``controller.kind = mpc_tuned`` (found by the automatic search of ``rtctrl compare``)."""

    q_yr: tuple[float, ...] = setting(
        (1.0, 1.0), unit="1/m", gt=0.0,
        doc="diagonal of the square-root tracking weight Q_yr (x, y) of the tuned MPC")
    q_u: tuple[float, ...] = setting(
        (3.162e-3, 3.162e-3, 3.162e-3, 3.162e-3), unit="1/(N m)", gt=0.0,
        doc="diagonal of the square-root torque weight Q_u (drives 1..4) of the tuned MPC")

    def validate(self) -> None:
        _check_len("q_yr", self.q_yr, 2)
        _check_len("q_u", self.q_u, 4)


@dataclass(frozen=True)
class ControllerConfig:
    """Online control law: which one, its horizon, weights, estimator and torque limiting."""

    kind: str = setting(
        "mpc_ha_reference", choices=tuple(KINDS),
        doc="control law: " + "; ".join(f"{name} = {k.doc}" for name, k in KINDS.items()))
    horizon: int = setting(
        20, unit="samples", ge=1, le=200,
        doc="MPC prediction horizon N (preview N*Ts; 20 at 2 ms = 40 ms)")
    q_yr: tuple[float, ...] = setting(
        (1.0, 1.0), unit="1/m", gt=0.0,
        doc="diagonal of the square-root tracking weight Q_yr on (y - r) per step (x, y)")
    q_u: tuple[float, ...] = setting(
        (1.0e-3, 1.0e-3, 1.0e-3, 1.0e-3), unit="1/(N m)", gt=0.0,
        doc="diagonal of the square-root torque weight Q_u per step (drives 1..4); "
            "regularises the 4-to-2 torque distribution (Q_u-weighted minimum norm)")
    q_du: tuple[float, ...] = setting(
        (2.0e-4, 2.0e-4, 2.0e-4, 2.0e-4), unit="1/(N m)", ge=0.0,
        doc="diagonal of the square-root weight Q_dU on (u - u_Ha) per step (mpc_ha_reference): "
            "0 gives conventional MPC, large values pull the first move to the H_a reference action")
    ha_design: str = setting(
        "ha", choices=("ha", "h2", "hinf"),
        doc="design whose gains K_x, K_r (mpc_ha_reference) or output-feedback controller "
            "(mpc_ha_attenuation) and filter the MPC kinds use")
    ha_law: str = setting(
        "reference", choices=("reference", "output_feedback"),
        doc="u_Ha inside mpc_ha_reference (eq. 31): reference = the reference law K_x x + K_r r (eq. 3, "
            "the paper's); output_feedback = the H_a dynamic output-feedback controller (eq. 8) of "
            "controller.ha_design on y - r about the reference's nominal trajectory, predicted over "
            "the horizon (see docs/mathematics.md)")
    reference_feedforward: str = setting(
        "static", choices=("static", "preview"),
        doc="reference part of the reference laws (ha, h2, hinf and the u_Ha of mpc_ha_reference with "
            "ha_law = reference): static = K_r r (eq. 3, unit DC gain); preview = our extension beyond "
            "the paper, the nominal feed-forward u* + K_x (x - x*) of the reference's state and torque "
            "(one step of preview; no velocity lag)")
    estimator: str = setting(
        "auto", choices=ESTIMATORS,
        doc="state estimator: kalman = the steady-state Kalman filter, the a = 0 anisotropic "
            "estimator, matched to the white (mean anisotropy 0) disturbance; design = the filter "
            "(H, G) synthesised with the design used (the a = design.a anisotropic filter for ha; "
            "controller.ha_design for the MPC kinds); auto = design when the design's level "
            "design.a (after auto) is > 0, kalman when it is 0 (the filter of the design the law "
            "uses: with kind or ha_design hinf / h2, that design's filter)")
    estimator_form: str = setting(
        "absolute", choices=("absolute", "deviation"),
        doc="absolute: x_hat propagated with A(x_hat), B(x_hat); deviation: paper eq. (1)/(13), "
            "x_hat = x* + dx_hat with the nominal x* propagated under u_r")
    solver: str = setting(
        "riccati", choices=("riccati", "cholesky", "qr", "reduced"),
        doc="MPC least-squares solve, all with the same optimum: riccati = the backward Riccati "
            "recursion over the horizon and the forward pass, one compiled (numba) kernel per cycle, "
            "O(N) instead of O(N^3) (the fastest); qr = orthogonal-triangular "
            "decomposition of the stacked square-root system (paper eqs. 39-41); cholesky = its "
            "normal equations, formed from the block-Toeplitz structure without the stacked matrix; "
            "reduced = the exact reduction to the 2 generalised forces per step of the over-actuated "
            "robot (N*2 instead of N*4 unknowns; at N = 20 about 1.2x slower than cholesky; falls back "
            "to cholesky when B lacks that structure or the torque box needs the full problem)")
    torque_limit: str = setting(
        "box", choices=("box", "saturate"),
        doc="when the unconstrained first move exceeds robot.u_max: box = box-constrained solve "
            "of the MPC problem (primal-dual active set, falling back to saturation), saturate = scale "
            "the command down uniformly (keeps its direction)")
    limits: str = setting(
        "first_move", choices=("first_move", "horizon"),
        doc="moves of the MPC plan the torque box binds (torque_limit = box): first_move = the applied "
            "move only (4-variable QP; later moves re-planned each cycle); horizon = all N moves, the "
            "box-constrained QP solved exactly by DAQP when the unconstrained plan leaves the box "
            "(falls back to first_move on a failure or budget overrun)")
    anytime: bool = setting(
        True, doc="MPC kinds: when the solve would not finish before the write deadline (its time measured "
                  "online) or fails, follow the last plan with the design's state feedback, "
                  "u = U_j + K_x (x - x_plan,j), or past its horizon the certified static law u = K_x x + K_r r "
                  "(solver_status fallback); false = always solve, a late cycle then misses its deadline")
    box_max_iter: int = setting(
        8, unit="iterations", ge=1, le=100,
        doc="iteration budget of the box-constrained solve per cycle (limits = horizon: per move of "
            "the plan, N times this in all)")
    tuned: TunedMpcConfig = setting(TunedMpcConfig(), doc="weights of the tuned MPC")

    def validate(self) -> None:
        _check_len("q_yr", self.q_yr, 2)
        _check_len("q_u", self.q_u, 4)
        _check_len("q_du", self.q_du, 4)
        if self.limits == "horizon" and self.torque_limit != "box":
            raise ConfigError("limits", f"horizon needs torque_limit = box, got {self.torque_limit!r}")


def _check_len(key: str, value: tuple[float, ...], n: int) -> None:
    if len(value) != n:
        raise ConfigError(key, f"must have {n} elements, got {len(value)}")
