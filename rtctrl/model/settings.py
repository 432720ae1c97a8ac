"""The ``trajectory`` and ``disturbance`` configuration sections (spec robot.md §3.8, §3.9).

Light module (no numpy import).
"""
from __future__ import annotations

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
    duration: float = setting(5.0, unit="s", doc="motion duration T of the time law", gt=0, le=3600)
    t_end: float = setting(7.0, unit="s", doc="end of the trajectory (robot at rest after t_start + duration); "
                           "the controllers tabulate the reference up to it", gt=0, le=3600)
    amp_x: float = setting(0.05, unit="m", doc="sine_s: lateral amplitude A_x", ge=0)
    amp_y: float = setting(0.08, unit="m", doc="sine_s: half height B_y (runs from +B_y to -B_y)", gt=0)
    radius: float = setting(0.04, unit="m", doc="arcs_s: arc radius rho", gt=0)
    center: tuple[float, ...] = setting((0.0, 0.0), unit="m", doc="offset (x, y) of the S in the workspace")

    def validate(self) -> None:
        if len(self.center) != 2:
            raise ConfigError("center", f"must have 2 elements (x, y), got {len(self.center)}")


@dataclass(frozen=True)
class DisturbanceConfig:
    """Gaussian disturbance w = [w_a (2); w_y (2)], unit stationary variance.

    c_k = alpha c_{k-1} + sqrt(1 - alpha^2) eps_k, w_k = g(t_k) c_k with the
    envelope g = gain on [window_start, window_end) and 1 elsewhere (paper Fig. 7).
    The plant applies f_ext = M(p) sigma_a w_a and encoder noise G(p) sigma_y w_y.
    """

    enabled: bool = setting(True, unit="", doc="apply the disturbance in simulations (false = none)")
    alpha: float = setting(0.0, unit="1", doc="AR(1) coefficient; 0 = white noise", ge=0, lt=1)
    sigma_a: float = setting(0.05, unit="m/s^2", doc="std of the acceleration (force) noise per axis", ge=0)
    sigma_y: float = setting(2.0e-4, unit="m", doc="std of the measured-position noise per axis", ge=0)
    window_start: float = setting(4.0, unit="s", doc="start of the amplitude increase window", ge=0)
    window_end: float = setting(5.0, unit="s", doc="end (exclusive) of the amplitude increase window", ge=0)
    gain: float = setting(5.0, unit="1", doc="amplitude factor inside the window", ge=0)
    seed: int = setting(1, unit="", doc="random seed of the disturbance sequence", ge=0)

    def validate(self) -> None:
        if self.window_end < self.window_start:
            raise ConfigError("window_end", f"must be >= window_start = {self.window_start:g}, got {self.window_end:g}")
