"""'S'-shape reference trajectories with a quintic time law (spec robot.md §3.8).

Time law: tau = clip((t - t0)/T, 0, 1), s = 10 tau^3 - 15 tau^4 + 6 tau^5,
s_dot = 30 tau^2 (1 - tau)^2 / T, s_dd = 60 tau (1 - tau)(1 - 2 tau) / T^2
(zero velocity and acceleration at both ends). Path p(s) with derivatives
p'(s), p''(s); then p_d = p(s), v_d = p' s_dot, a_d = p'' s_dot^2 + p' s_dd.

* ``sine_s``: p = c + (-A_x sin(2 pi s), B_y cos(pi s)), from the top (0, B_y)
  to the bottom (0, -B_y), C-infinity.
* ``arcs_s``: letter S of two 270 degree arcs of radius rho: upper arc about
  c + (0, rho) from angle 0 to 3 pi/2 counter-clockwise (s in [0, 1/2]), lower
  arc about c + (0, -rho) from pi/2 to -pi clockwise; only C^1 (the curvature
  flips sign at the centre crossing, so a_d steps there by 2 v^2 / rho). At the
  crossing itself (s = 1/2) a_d is the lower arc's, the one followed next: with
  the default timing the crossing (t = 3.5 s) is a sample instant, so a
  zero-order-hold controller applies the right acceleration over every period.
"""
from __future__ import annotations

import math

import numpy as np

from rtctrl.errors import ConfigError
from rtctrl.model.settings import TRAJECTORY_KINDS, TrajectoryConfig


class Reference:
    """Reference positions, velocities, accelerations at any time t (s)."""

    def __init__(self, cfg: TrajectoryConfig | None = None) -> None:
        self.cfg = cfg if cfg is not None else TrajectoryConfig()
        c = self.cfg
        self.t0, self.T = float(c.t_start), float(c.duration)
        self.center = np.array(c.center, dtype=float)
        self._cx, self._cy = float(self.center[0]), float(self.center[1])   # as floats, for the scalar path
        if c.kind not in TRAJECTORY_KINDS:
            raise ConfigError("trajectory.kind", f"must be one of {', '.join(TRAJECTORY_KINDS)}, got {c.kind!r}")
        self.kind = c.kind
        #: simulation end time (s)
        self.t_end = float(c.t_end)
        #: start position (2,) m (the robot starts at rest here)
        self.p0 = self.sample(0.0)[0]

    # ------------------------------------------------------------------ time law
    def _timelaw(self, t, xp=np):
        """(s, s_dot, s_dd) at time(s) t; xp = numpy for arrays, :data:`_SCALAR` for one float."""
        tau = xp.clip((t - self.t0) / self.T, 0.0, 1.0)
        om = 1.0 - tau
        s = tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)
        sd = 30.0 * tau * tau * om * om / self.T
        sdd = 60.0 * tau * om * (1.0 - 2.0 * tau) / self.T ** 2
        return s, sd, sdd

    # ------------------------------------------------------------------ path
    def _path(self, s, xp=np):
        """Components (x, y, x', y', x'', y'') of p(s), p'(s), p''(s) at path parameter(s) s in [0, 1]."""
        cx, cy = self._cx, self._cy
        if self.kind == "sine_s":
            ax, by = self.cfg.amp_x, self.cfg.amp_y
            w1, w2 = 2.0 * math.pi, math.pi
            s1, c1, s2, c2 = xp.sin(w1 * s), xp.cos(w1 * s), xp.sin(w2 * s), xp.cos(w2 * s)
            return (cx - ax * s1, cy + by * c2, -ax * w1 * c1, -by * w2 * s2,
                    ax * w1 * w1 * s1, -by * w2 * w2 * c2)
        rho = self.cfg.radius                                      # arcs_s
        upper = s < 0.5                                            # s = 0.5: the arc about to be followed
        rate = xp.where(upper, 3.0 * math.pi, -3.0 * math.pi)      # d angle / ds
        ang = xp.where(upper, 3.0 * math.pi * s, 0.5 * math.pi - 3.0 * math.pi * (s - 0.5))
        oy = xp.where(upper, rho, -rho)
        ca, sa = xp.cos(ang), xp.sin(ang)
        return (cx + rho * ca, cy + oy + rho * sa, -rho * rate * sa, rho * rate * ca,
                -rho * rate * rate * ca, -rho * rate * rate * sa)

    # ------------------------------------------------------------------ public
    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p_d, v_d, a_d), each (2,), at time t (s); constant before t_start and after the motion. RT-safe."""
        x, y, vx, vy, ax, ay = self.sample_floats(t)
        return np.array([x, y]), np.array([vx, vy]), np.array([ax, ay])

    def sample_floats(self, t: float) -> tuple[float, float, float, float, float, float]:
        """:meth:`sample` as six floats (p_x, p_y, v_x, v_y, a_x, a_y) (m, m/s, m/s^2): no array
        made. RT-safe."""
        s, sd, sdd = self._timelaw(float(t), _SCALAR)
        x, y, dx, dy, ddx, ddy = self._path(s, _SCALAR)
        return x, y, dx * sd, dy * sd, ddx * sd * sd + dx * sdd, ddy * sd * sd + dy * sdd

    def positions(self, t: np.ndarray) -> np.ndarray:
        """Reference positions (n, 2) m at the times t (n,) s."""
        x, y = self._path(self._timelaw(np.asarray(t, dtype=float))[0])[:2]
        return np.stack([x, y], axis=-1)

    def window_into(self, k: int, N: int, Ts: float, out: np.ndarray) -> None:
        """Write the future positions r_{k+1..k+N} (at t = (k+j) Ts, j = 1..N) into out (N, 2).

        RT-safe (vectorised, small temporaries only).
        """
        x, y = self._path(self._timelaw((k + np.arange(1, N + 1)) * Ts)[0])[:2]
        out[:N, 0] = x
        out[:N, 1] = y

    def path_points(self, n: int = 2001) -> np.ndarray:
        """n points (n, 2) m along the whole path (s uniform in [0, 1]), for workspace checks."""
        x, y = self._path(np.linspace(0.0, 1.0, n))[:2]
        return np.stack([x, y], axis=-1)


class _Scalar:
    """math-based stand-in for the few numpy functions the formulas use (one float at a time)."""

    sin = staticmethod(math.sin)
    cos = staticmethod(math.cos)

    @staticmethod
    def clip(v: float, lo: float, hi: float) -> float:
        return lo if v < lo else hi if v > hi else v

    @staticmethod
    def where(c: bool, a: float, b: float) -> float:
        return a if c else b


_SCALAR = _Scalar()
