"""The ``trajectory`` and ``disturbance`` configuration sections (spec robot.md §3.8, §3.9).

Light module (no numpy import).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from rtctrl.schema import setting
from rtctrl.errors import ConfigError


#: Reference shapes of :class:`rtctrl.model.trajectory.Reference`.
TRAJECTORY_KINDS = ("sine_s", "arcs_s")


@dataclass(frozen=True)
class TrajectoryConfig:
    """'S'-shape reference with a quintic (smoothstep) time law.

    tau = clip((t - t_start)/duration, 0, 1), s = 10 tau^3 - 15 tau^4 + 6 tau^5;
    ``sine_s``: p = center + (-amp_x sin(2 pi s), amp_y cos(pi s)) (C-infinity);
    ``arcs_s``: two 270 degree arcs of ``radius`` (letter S, only C^1).
    """

    kind: str = setting("sine_s", unit="", doc="reference shape: sine_s (smooth) or arcs_s (two 270 deg arcs)",
                        choices=TRAJECTORY_KINDS)
    t_start: float = setting(1.0, unit="s", doc="motion start time (robot at rest before)", ge=0, le=3600)
    duration: float = setting(5.0, unit="s", doc="motion duration T of the time law (>= 1 ms: its accelerations "
                            "scale with 1/T^2)", ge=1e-3, le=3600)
    t_end: float = setting(7.0, unit="s", doc="end of the trajectory (robot at rest after t_start + duration); "
                           "the controllers tabulate the reference up to it", gt=0, le=3600)
    amp_x: float = setting(0.05, unit="m", doc="sine_s: lateral amplitude A_x", ge=0)
    amp_y: float = setting(0.08, unit="m", doc="sine_s: half height B_y (runs from +B_y to -B_y)", gt=0)
    radius: float = setting(0.04, unit="m", doc="arcs_s: arc radius rho", gt=0)
    center: tuple[float, ...] = setting((0.0, 0.0), unit="m", doc="offset (x, y) of the S in the workspace")

    def validate(self) -> None:
        if len(self.center) != 2:
            raise ConfigError("center", f"must have 2 elements (x, y), got {len(self.center)}")


#: ``disturbance.model`` values; ``worst_case`` may name the closed loop: ``worst_case:KIND``.
DISTURBANCE_MODELS = ("ar", "white", "statespace", "worst_case")
#: Closed loops ``worst_case:KIND`` may name: the output-feedback designs (rtctrl.aniso.robot_design.KINDS).
WORST_CASE_KINDS = ("h2", "hinf", "ha")
#: Disturbance channels (w_a x, w_a y, w_y x, w_y y).
N_CHANNELS = 4


@dataclass(frozen=True)
class DisturbanceConfig:
    """Gaussian disturbance w = [w_a (2); w_y (2)] = g(t) c with a stationary coloured part c.

    c = G eps (eps ~ N(0, I_4) white) through the shaping filter G of ``model``
    (:mod:`rtctrl.model.disturbance`), every model normalised to the power of the white
    model, E|c|^2 = P = sum(sigma_w^2) (4 by default: unit variance per channel):

    * ``ar`` (default): per channel c_i = alpha_i c_i(k-1) + sqrt(1 - alpha_i^2) sigma_w,i eps_i,
      alpha = (alpha_a, alpha_y), each pair defaulting to ``alpha``; all zero = white noise;
    * ``white``: c_i = sigma_w,i eps_i (the alpha keys are not used);
    * ``statespace``: x+ = A x + B eps, c = C x + D eps from ``ss_A/ss_B/ss_C/ss_D``
      (row-major), stable, scaled to the power P;
    * ``worst_case[:KIND]``: the worst-case shaping filter at mean anisotropy ``design.a``
      of the closed loop w -> z of the KIND output-feedback design (default ha), from the
      anisotropic norm computation (built by the assembly), scaled to the power P.

    The envelope is g = gain on [window_start, window_end) and 1 elsewhere (paper Fig. 7).
    The plant applies f_ext = M(p) sigma_a w_a and encoder noise G(p) sigma_y w_y.
    """

    enabled: bool = setting(True, unit="", doc="apply the disturbance in simulations (false = none)")
    model: str = setting("ar", unit="",
                         doc="shaping filter of the stationary part: ar (AR(1) per channel; all alpha 0 = "
                             "white), white, statespace (ss_A..ss_D), worst_case[:h2|hinf|ha] (worst case "
                             "at level design.a of that closed loop, default ha); all normalised to the "
                             "white model's power sum(sigma_w^2)")
    alpha: float = setting(0.0, unit="1", doc="model ar: AR(1) coefficient of every channel not set by "
                                              "alpha_a / alpha_y; 0 = white noise", ge=0, lt=1)
    alpha_a: tuple[float, ...] = setting((0.9, 0.9), unit="1", doc="model ar: AR(1) coefficients of the "
                                         "two acceleration channels (empty = alpha); the default 0.9 per 2 ms "
                                         "step is a slowly varying force (correlation time 19 ms), see "
                                         "docs/comparison.md", gt=-1, lt=1)
    alpha_y: tuple[float, ...] = setting((), unit="1", doc="model ar: AR(1) coefficients of the two "
                                                           "measurement channels (empty = alpha)", gt=-1, lt=1)
    sigma_w: tuple[float, ...] = setting((1.0, 1.0, 1.0, 1.0), unit="1",
                                         doc="std of each channel (a_x, a_y, y_x, y_y) of the white model, "
                                             "in units of sigma_a / sigma_y; sets the power P = sum(sigma_w^2) "
                                             "of every model; at most 1e6, and within a factor 1e6 of each other "
                                             "(a wider spread makes the model numerically singular)", gt=0, le=1e6)
    ss_A: tuple[float, ...] = setting((), unit="1", doc="model statespace: A (n x n, row-major), Schur stable")
    ss_B: tuple[float, ...] = setting((), unit="1", doc="model statespace: B (n x 4, row-major)")
    ss_C: tuple[float, ...] = setting((), unit="1", doc="model statespace: C (4 x n, row-major)")
    ss_D: tuple[float, ...] = setting((), unit="1", doc="model statespace: D (4 x 4, row-major); "
                                                        "empty = zero")
    sigma_a: float = setting(0.05, unit="m/s^2", doc="std of the acceleration (force) noise per axis "
                                                                 "(at most 100 m/s^2, 10 g)", ge=0, le=100)
    sigma_y: float = setting(2.0e-4, unit="m", doc="std of the measured-position noise per axis "
                                                              "(at most 0.05 m, a fifth of the workspace)",
                             ge=0, le=0.05)
    window_start: float = setting(4.0, unit="s", doc="start of the amplitude increase window", ge=0)
    window_end: float = setting(5.0, unit="s", doc="end (exclusive) of the amplitude increase window", ge=0)
    gain: float = setting(5.0, unit="1", doc="amplitude factor inside the window", ge=0)
    seed: int = setting(1, unit="", doc="random seed of the disturbance sequence", ge=0)

    @property
    def base_model(self) -> str:
        """``model`` without a ``:KIND`` suffix."""
        return self.model.split(":", 1)[0]

    @property
    def worst_case_kind(self) -> str:
        """The closed loop named by ``worst_case[:KIND]`` (default ``ha``)."""
        _, _, kind = self.model.partition(":")
        return kind or "ha"

    def validate(self) -> None:
        if self.window_end < self.window_start:
            raise ConfigError("window_end", f"must be >= window_start = {self.window_start:g}, got {self.window_end:g}")
        base, sep, kind = self.model.partition(":")
        if base not in DISTURBANCE_MODELS or (sep and base != "worst_case"):
            raise ConfigError("model", f"must be one of {', '.join(DISTURBANCE_MODELS)} or worst_case:KIND; "
                                       f"got {self.model!r}")
        if sep and kind not in WORST_CASE_KINDS:
            raise ConfigError("model", f"worst_case:KIND needs KIND in {', '.join(WORST_CASE_KINDS)}; "
                                       f"got {kind!r}")
        for key in ("alpha_a", "alpha_y"):
            if len(getattr(self, key)) not in (0, 2):
                raise ConfigError(key, f"must have 2 elements (x, y) or none, got {len(getattr(self, key))}")
        if len(self.sigma_w) != N_CHANNELS:
            raise ConfigError("sigma_w", f"must have {N_CHANNELS} elements, got {len(self.sigma_w)}")
        if min(self.sigma_w) < 1e-6 * max(self.sigma_w):
            raise ConfigError("sigma_w", f"channels must be within a factor 1e6 of each other, got {self.sigma_w}")
        if base == "statespace":
            statespace_order(self)


def statespace_order(cfg: DisturbanceConfig) -> int:
    """The order n of the ``statespace`` filter, its shapes checked (n^2, 4n, 4n, 16 or 0 entries).

    Raises :class:`ConfigError` naming the key. Stability needs numpy: it is checked
    where the filter is built (:func:`rtctrl.model.disturbance.statespace_filter`).
    """
    m = N_CHANNELS
    n = math.isqrt(len(cfg.ss_A))
    if n * n != len(cfg.ss_A):
        raise ConfigError("ss_A", f"must hold n x n entries (row-major), got {len(cfg.ss_A)}")
    for key, size, shape in (("ss_B", n * m, f"{n} x {m}"), ("ss_C", m * n, f"{m} x {n}")):
        if len(getattr(cfg, key)) != size:
            raise ConfigError(key, f"must hold {shape} = {size} entries (row-major, n = {n} from ss_A), "
                                   f"got {len(getattr(cfg, key))}")
    if len(cfg.ss_D) not in (0, m * m):
        raise ConfigError("ss_D", f"must hold {m} x {m} = {m * m} entries (row-major) or none, got {len(cfg.ss_D)}")
    if n == 0 and not any(cfg.ss_D):
        raise ConfigError("ss_D", "model statespace without states needs a nonzero D")
    return n
