"""The ``design`` configuration section: offline H2 / H∞ / H_a designs of the robot.

Light module (no numpy / cvxpy import). Used by :mod:`rtctrl.aniso.robot_design`
and ``rtctrl design``. The sample period is ``loop.period``; the disturbance
scales are ``disturbance.sigma_a`` / ``disturbance.sigma_y``.
"""
from __future__ import annotations

from dataclasses import dataclass

from rtctrl.schema import setting
from rtctrl.errors import ConfigError

#: ``design.a: auto``: the level follows the disturbance (resolved by :func:`rtctrl.aniso.level.resolve_design`).
AUTO = "auto"


@dataclass(frozen=True)
class DesignConfig:
    """Operating point, anisotropy level, weights and numerics of the offline designs."""

    operating_point: tuple[float, ...] = setting(
        (0.0, 0.0, 0.0, 0.0), unit="m, m, m/s, m/s",
        doc="state x* = [px, py, vx, vy] at which the SDC model is frozen (default: workspace centre, at rest)")
    a: float | str = setting(
        AUTO, unit="nat/step", ge=0, le=100, choices=(AUTO,),
        doc="anisotropy level of the H_a designs (mean anisotropy per time step of the disturbance); "
            "a = 0 is H2 (the ha design is then the H2 one) and H-inf a -> inf; auto = the mean "
            "anisotropy of the configured disturbance model (its normalised shaping filter; 0 for "
            "white noise of equal channel variances), see docs/study.md; not with disturbance.model "
            "worst_case, whose level is this key; at most 100 (beyond it the H_a design is the H-inf one "
            "to round-off: use the hinf kinds)")
    w_e: float = setting(1.0, unit="1", doc="weight W_e on the position error in z = [W_e (p - r); W_u u]",
                         ge=1e-9, le=1e9)
    w_u: float = setting(1.0e-2, unit="m/(N m)", doc="weight W_u on the torques in z = [W_e (p - r); W_u u]",
                         ge=1e-9, le=1e9)
    discretisation: str = setting("zoh", doc="discretisation of the frozen SDC model", choices=("zoh", "euler"))
    estimated: str = setting(
        "state", doc="estimator error e: state = x - x^ weighted by 1/(Kalman error std) per component "
                     "(G is 4x2, the filtered-state gain); position = p - p^ (G is 2x2)",
        choices=("state", "position"))
    solver: str = setting("CLARABEL", doc="cvxpy SDP solver", choices=("CLARABEL", "SCS"))
    eps: float = setting(1.0e-9, unit="1", doc="strictness margin of every LMI (M >= eps I), scaled coordinates",
                         ge=0, lt=1e-3)
    scaling: bool = setting(True, doc="solve in scaled coordinates (spec §10: LQR/Kalman-based diagonal scaling)")
    delta_form: bool = setting(True, doc="use the delta-form (x, (x+ - x)/sqrt(Ts)) LMIs first (spec §10)")
    hinf_center_slack: float = setting(
        3.0e-5, unit="1", doc="H-inf state feedback / filter: relative slack on gamma^2 of the centring stage "
                              "tried when the plain solve fails its check", gt=0, lt=0.1)
    hinf_recondition_slack: float = setting(
        1.0e-4, unit="1", doc="H-inf output feedback: relative slack on gamma^2 of the reconditioning stage "
                              "(maximise lambda_min(X - Y^-1)), tried first", gt=0, lt=0.1)
    recondition: bool = setting(False, doc="also recondition the H2 / H_a output-feedback designs (spec §7.3)")
    recondition_slack: float = setting(1.0e-3, unit="1",
                                       doc="relative slack on gamma^2 of that reconditioning", gt=0, lt=0.1)
    rtol: float = setting(1.0e-5, unit="1",
                          doc="a design is accepted only if |achieved / gamma - 1| <= rtol (achieved norm "
                              "re-computed by the Riccati / level-set algorithms)", gt=0, lt=0.1)
    require_optimal: bool = setting(True, doc="accept only solver status 'optimal' (not 'optimal_inaccurate')")
    cache: bool = setting(True, doc="store designs in and load them from cache_dir")
    cache_dir: str = setting("~/.cache/rtctrl", unit="path",
                             doc="folder of the design cache files design-<hash>.npz/.json (~ expanded; "
                                 "relative = to the working directory)")

    @property
    def level(self) -> float:
        """The numeric anisotropy level ``a`` (nat/step); :class:`ConfigError` naming ``a`` while it
        is still ``auto`` (resolve it first: :func:`rtctrl.aniso.level.resolve_design`)."""
        if isinstance(self.a, str):
            raise ConfigError("design.a", f"{self.a!r} is not resolved yet: the level follows the disturbance "
                                   "(rtctrl.aniso.level.resolve_design, done by the composition root)")
        return float(self.a)

    def validate(self) -> None:
        if len(self.operating_point) != 4:
            raise ConfigError("operating_point",
                              f"must have 4 elements [px, py, vx, vy], got {len(self.operating_point)}")
        if not self.cache_dir.strip():
            raise ConfigError("cache_dir", "must not be empty")
