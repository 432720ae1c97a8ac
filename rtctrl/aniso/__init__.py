"""Anisotropy-based analysis and synthesis for discrete-time LTI systems (offline).

Usable on its own (``from rtctrl.aniso import aniso_norm, synthesize_output_feedback``):

* analysis — :func:`h2_norm`, :func:`hinf_norm`, :func:`aniso_norm` (Riccati
  algorithm), :func:`aniso_norm_inf` (bounded-real-lemma formula),
  :func:`aniso_norm_sdp` (convex BRL, cvxpy), :func:`aniso_point` (Ā(q), N(q)),
  :func:`mean_anisotropy` of a shaping filter;
* synthesis (cvxpy + Clarabel) — :func:`synthesize_state_feedback`,
  :func:`synthesize_output_feedback`, :func:`synthesize_filter` for H2 (a = 0),
  H_a (0 < a < ∞) and H∞ (a = inf); classical references :func:`lqr`,
  :func:`kalman`; the reference law :func:`reference_gain`;
* value types — :class:`StateSpace`, :class:`GeneralizedPlant`, :class:`Scaling`.

The robot's designs and their cache are in :mod:`rtctrl.aniso.robot_design`.
Names are imported lazily, so ``import rtctrl.aniso.settings`` (done by the
configuration loader) stays light and does not load scipy or cvxpy.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from rtctrl.lazy import lazy_exports

if TYPE_CHECKING:  # what mypy and IDEs see: the same names as _EXPORTS (tests/test_layering.py checks)
    from rtctrl.aniso.analysis_sdp import SdpNormResult as SdpNormResult, aniso_norm_sdp as aniso_norm_sdp
    from rtctrl.aniso.classical import KalmanFilter as KalmanFilter, kalman as kalman, lqr as lqr
    from rtctrl.aniso.norms import (
        AnisoPoint as AnisoPoint, AnisoPrecisionWarning as AnisoPrecisionWarning, RiccatiError as RiccatiError,
        aniso_norm as aniso_norm, aniso_norm_inf as aniso_norm_inf, aniso_point as aniso_point, freqresp as freqresp,
        h2_norm as h2_norm, hinf_norm as hinf_norm, hinf_norm_peak as hinf_norm_peak,
        mean_anisotropy as mean_anisotropy)
    from rtctrl.aniso.reference import dc_gain as dc_gain, reference_gain as reference_gain
    from rtctrl.aniso.scaling import (
        Scaling as Scaling, h2_scaling as h2_scaling, kalman_scaling as kalman_scaling, scale_plant as scale_plant)
    from rtctrl.aniso.statespace import (
        GeneralizedPlant as GeneralizedPlant, ShapeError as ShapeError, StateSpace as StateSpace,
        UnstableSystemError as UnstableSystemError)
    from rtctrl.aniso.synthesis import (
        FilterResult as FilterResult, OutputFeedbackResult as OutputFeedbackResult,
        StateFeedbackResult as StateFeedbackResult, SynthesisResult as SynthesisResult, criterion as criterion,
        filter_error_system as filter_error_system, filter_plant as filter_plant,
        output_feedback_closed_loop as output_feedback_closed_loop, synthesize_filter as synthesize_filter,
        synthesize_output_feedback as synthesize_output_feedback,
        synthesize_state_feedback as synthesize_state_feedback)

#: public name -> submodule that defines it (imported on first access, see rtctrl.lazy)
_EXPORTS = {
    "StateSpace": "statespace", "GeneralizedPlant": "statespace", "ShapeError": "statespace",
    "UnstableSystemError": "statespace",
    "h2_norm": "norms", "hinf_norm": "norms", "hinf_norm_peak": "norms", "aniso_norm": "norms",
    "aniso_norm_inf": "norms", "aniso_point": "norms", "AnisoPoint": "norms",
    "mean_anisotropy": "norms", "freqresp": "norms", "AnisoPrecisionWarning": "norms",
    "RiccatiError": "norms",
    "aniso_norm_sdp": "analysis_sdp", "SdpNormResult": "analysis_sdp",
    "synthesize_state_feedback": "synthesis", "synthesize_output_feedback": "synthesis",
    "synthesize_filter": "synthesis", "filter_plant": "synthesis",
    "filter_error_system": "synthesis", "output_feedback_closed_loop": "synthesis",
    "criterion": "synthesis", "SynthesisResult": "synthesis", "StateFeedbackResult": "synthesis",
    "OutputFeedbackResult": "synthesis", "FilterResult": "synthesis",
    "lqr": "classical", "kalman": "classical", "KalmanFilter": "classical",
    "Scaling": "scaling", "h2_scaling": "scaling", "kalman_scaling": "scaling",
    "scale_plant": "scaling",
    "reference_gain": "reference", "dc_gain": "reference",
}
__all__ = sorted(_EXPORTS)

if not TYPE_CHECKING:
    __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
