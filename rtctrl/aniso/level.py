"""``design.a: auto``: the anisotropy level of the designs follows the disturbance model.

The H_a designs are optimal for disturbances of mean anisotropy at most ``a`` (spec
anisotropic.md §1); the level that matches a disturbance model is its own mean anisotropy,

    Ā(G) = −½ ln det(m Ξ / ‖G‖₂²)   (nat/step, m = 4 channels),

of the model's normalised shaping filter G (:func:`rtctrl.model.disturbance.shaping_filter`;
Ξ the one-step prediction-error covariance, by the Kalman DARE of
:func:`rtctrl.aniso.norms.mean_anisotropy`). Only the stationary part c = G ε counts: the
envelope (``gain`` window) and ``disturbance.enabled`` do not, so a run and its undisturbed twin
get the same design.

White noise of equal channel variances has Ā = 0 (values below :data:`ZERO`, rounding of the
DARE, count as 0): ``auto`` then resolves to a = 0 exactly, the H2 member of the family (the
``ha`` designs are then the H2 ones, and ``controller.estimator: auto`` takes the Kalman filter).
``worst_case`` models are refused: their level *is* ``design.a``. Offline, not RT.
"""
from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

from rtctrl.aniso.settings import AUTO, DesignConfig
from rtctrl.errors import ConfigError

if TYPE_CHECKING:
    from rtctrl.model.disturbance import ShapingFilter
    from rtctrl.model.settings import DisturbanceConfig

#: nat/step: a mean anisotropy below this is rounding (the DARE of a white filter gives ~1e-16): 0.
ZERO = 1e-12


def filter_mean_anisotropy(g: ShapingFilter) -> float:
    """Ā (nat/step) of the square shaping filter ``g`` (Riccati route); values below :data:`ZERO`
    are 0 (and -0.0 prints as 0)."""
    from rtctrl.aniso.norms import mean_anisotropy

    value = mean_anisotropy(*g.arrays())
    return 0.0 if abs(value) < ZERO else value


def disturbance_mean_anisotropy(disturbance: DisturbanceConfig) -> float:
    """Ā (nat/step) of the normalised shaping filter of ``disturbance.model`` (not ``worst_case``:
    :class:`ConfigError` naming ``design.a``, the worst case's own level)."""
    from rtctrl.model.disturbance import shaping_filter

    if disturbance.base_model == "worst_case":
        raise ConfigError("design.a", f"auto needs a disturbance model whose mean anisotropy is known "
                                      f"beforehand; disturbance.model {disturbance.model} is the worst case "
                                      "at level design.a itself: set design.a to a number")
    try:
        return filter_mean_anisotropy(shaping_filter(disturbance))
    except ConfigError as exc:
        raise ConfigError(exc.key, f"{exc.reason} (needed by design.a = auto)") from None


def resolve_design(design: DesignConfig, disturbance: DisturbanceConfig) -> DesignConfig:
    """``design`` with ``a: auto`` replaced by :func:`disturbance_mean_anisotropy` of ``disturbance``
    (0.0 for white noise); unchanged when ``a`` is a number. The design cache keys on the result."""
    if design.a != AUTO:
        return design
    return dataclasses.replace(design, a=disturbance_mean_anisotropy(disturbance))
