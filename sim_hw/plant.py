"""The simulated robot: nonlinear dynamics integrated by RK4 under zero-order-hold torques.

One :meth:`Plant.step` is one control period Ts: the commanded torque is
saturated, held constant, and the true robot (the model with the
``plant`` section's mismatch factors and extra Coulomb friction) is
integrated with ``plant.substeps`` RK4 steps. The external force
f_ext = M_true(p_k) sigma_a w_a(k) (held over the period) comes from the
disturbance generator; the measured drive angles are

    theta_meas = IK(p) + G(p) sigma_y w_y(k) + N(0, encoder_noise^2)    (then quantised),

so that FK(theta_meas) = p + sigma_y w_y to first order (consistent with D_yw).
Deterministic for a given seed and disturbance generator.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from rtctrl.errors import ModelError
from rtctrl.model import Robot
from rtctrl.model.disturbance import DisturbanceGenerator
from rtctrl.model.params import RobotParams
from sim_hw.settings import PlantConfig

#: steps whose encoder noise and disturbance samples are taken at once (per-step numpy calls on
#: 4 values cost more than the values); small, because the refill runs inside a step, i.e. inside
#: the sim drives' write (tens of µs at 128; a 1024-step window cost 1-1.4 ms on this host)
_WINDOW = 128


def true_params(robot: Robot, cfg: PlantConfig) -> RobotParams:
    """RobotParams of the simulated robot: the model's with the plant's mismatch applied."""
    p = robot.params
    return dataclasses.replace(
        p,
        m1=p.m1 * cfg.mass_factor, m2=p.m2 * cfg.mass_factor, m_p=p.m_p * cfg.mass_factor,
        i1c=p.inertia_1c * cfg.inertia_factor, i2c=p.inertia_2c * cfg.inertia_factor,
        j_d=p.j_d * cfg.inertia_factor,
        b=p.b * cfg.friction_factor, f_c=p.f_c * cfg.friction_factor + cfg.coulomb_friction,
    )


class Plant:
    """Nonlinear plant stepped once per control period (not RT-safe; simulation only)."""

    def __init__(self, robot: Robot, plant_cfg: PlantConfig | None = None, Ts: float = 0.002,
                 disturbance: DisturbanceGenerator | None = None, seed: int | None = None) -> None:
        self.cfg = plant_cfg if plant_cfg is not None else PlantConfig()
        if not Ts > 0:
            raise ModelError(f"plant period Ts must be > 0, got {Ts!r}")
        self.model = robot
        self.true = Robot(true_params(robot, self.cfg))
        self.Ts = float(Ts)
        self.disturbance = disturbance
        self.seed = int(self.cfg.seed if seed is None else seed)
        self.u_limit = float(self.cfg.torque_limit if self.cfg.torque_limit is not None else robot.params.u_max)
        counts = self.cfg.encoder_counts
        self._quantum = 2.0 * math.pi / counts if counts > 0 else 0.0
        self._theta, self._G = np.empty(4), np.empty((4, 2))   # sensor geometry of step _legs_k
        self._gw = np.empty(4)                                 # G sigma_y w_y of a read
        self._integrate = self.true.integrator()               # compiled now (or loaded from the cache)
        self._legs_k = -1
        self.reset(np.zeros(2))

    # ------------------------------------------------------------------ lifecycle
    def reset(self, p0: np.ndarray, v0: np.ndarray | None = None) -> None:
        """Put the robot at p0 (2,) m with velocity v0 (2,) m/s (default at rest); k = 0; reseeds the noise."""
        p0 = np.asarray(p0, dtype=float)
        self.true.legs(p0)                                   # unreachable/singular -> error now
        vx, vy = (0.0, 0.0) if v0 is None else (float(v0[0]), float(v0[1]))
        self._x = [float(p0[0]), float(p0[1]), vx, vy]       # the state as floats (the sensors' input)
        self._xa = np.array(self._x)                         # and as the integrator's array
        self._v = self._xa[2:]                               # its velocity (a view)
        self.k = 0
        self.applied_torque = np.zeros(4)
        self._rng = np.random.default_rng(self.seed)
        self._k0 = 0                                         # the disturbance's and the noise's step 0
        self._window_k0 = -_WINDOW                           # no window of steps drawn yet
        self._draw_noise()

    def restart_disturbance(self) -> None:
        """Restart the disturbance and the encoder noise here, as :meth:`reset` starts them: their
        step 0 (the disturbance's window, its realization, the noise stream) is now. The drive
        backends call it when the drives are first enabled, so that a run's disturbance is the same
        draw on the same time axis as the trajectory, however many feedback-only cycles (the
        start-up gate) ran before. At step 0 it changes nothing (tested). Not RT."""
        self._k0 = self.k
        self._rng = np.random.default_rng(self.seed)
        self._window_k0 = self.k - _WINDOW                   # the current window is of the old origin
        self._draw_noise()

    @property
    def t(self) -> float:
        """Simulated time k Ts (s)."""
        return self.k * self.Ts

    @property
    def position(self) -> tuple[float, float]:
        """True tool position (px, py) m as floats (no array made)."""
        return self._x[0], self._x[1]

    @property
    def state(self) -> np.ndarray:
        """True state x = [px, py, vx, vy] (4,) (a copy)."""
        return np.array(self._x)

    # ------------------------------------------------------------------ stepping
    def external_force(self, terms: tuple | None = None) -> tuple[float, float]:
        """f_ext = M_true(p_k) sigma_a w_a(k) (N) applied during the current period.

        ``terms``: the true robot's :meth:`~rtctrl.model.dynamics.Dynamics.terms` at the current state, if known.
        """
        if self.disturbance is None:
            return 0.0, 0.0
        if terms is None:
            terms = self.true.terms(*self._x)
        mxx, mxy, myy = terms[:3]
        ax, ay = self._w_a                                     # sigma_a w_a(k) (m/s^2) of the period
        return mxx * ax + mxy * ay, mxy * ax + myy * ay

    def step(self, u: np.ndarray) -> None:
        """Advance one period under the (saturated) torque u (4,) N m held constant.

        The ``plant.substeps`` RK4 steps are one compiled call (:meth:`~rtctrl.model.dynamics.Dynamics.integrator`,
        :func:`~rtctrl.model.dynamics.rk4_zoh`), the first stage also forming f_ext = M(p_k) sigma_a w_a
        (:meth:`external_force`); bitwise the results of the plant it replaced
        (``tests/plant_reference.py``: per stage ``terms`` + ``acceleration`` in Python; tested).
        """
        lim = self.u_limit
        nlim = -lim
        u0, u1, u2, u3 = np.asarray(u, dtype=float).tolist()      # Python floats, as float(u_i)
        ut = self.applied_torque
        ut[:] = (min(max(u0, nlim), lim), min(max(u1, nlim), lim), min(max(u2, nlim), lim),
                 min(max(u3, nlim), lim))
        sx, sy = self._w_a
        n = self.cfg.substeps
        sensed = self._integrate(self._xa, ut, sx, sy, n, self.Ts / n, self._theta, self._G)
        self._x = self._xa.tolist()
        self.k += 1
        self._draw_noise()
        if sensed:                                             # the integrator formed the new step's geometry
            self._legs_k = self.k

    # ------------------------------------------------------------------ sensors
    def _draw_noise(self) -> None:
        """The current step's independent encoder noise (``_enc_noise`` (4,) rad, None without noise)
        and disturbance sample w(k), taken once for the step and every read in it: sigma_a w_a
        (``_w_a``, m/s^2) and sigma_y w_y (``_w_y`` (2,) m, None without a disturbance). Rows of the
        window of steps :meth:`_next_window` prepares; k only ever advances by one (or restarts at 0)."""
        self._legs_k = -1                                      # the sensor geometry is of the previous step
        j = self.k - self._window_k0
        if not 0 <= j < _WINDOW:
            self._next_window()
            j = 0
        self._enc_noise = None if self._noise is None else self._noise[j]
        self._w_a = self._wa[j]
        self._w_y = None if self._wy is None else self._wy[j]

    def _next_window(self) -> None:
        """Steps k .. k + _WINDOW - 1 at once: their encoder noise from the step's generator (one
        draw of the whole window is the same stream as one draw of 4 per step: numpy's generator
        keeps no state between draws) and their disturbance samples scaled as the step's read
        uses them (:meth:`~rtctrl.model.disturbance.DisturbanceGenerator.samples`: the same
        products, elementwise)."""
        k = self._window_k0 = self.k
        s = self.cfg.encoder_noise
        self._noise = s * self._rng.standard_normal((_WINDOW, 4)) if s > 0 else None
        d = self.disturbance
        if d is None:
            self._wa: list[list[float]] = [[0.0, 0.0]] * _WINDOW
            self._wy: np.ndarray | None = None
        else:
            w = d.samples(k - self._k0, _WINDOW)
            self._wa = (d.cfg.sigma_a * w[:, :2]).tolist()         # per step [ax, ay] as floats
            self._wy = d.cfg.sigma_y * w[:, 2:4]

    def _geometry(self) -> tuple[np.ndarray, np.ndarray]:
        """(theta (4,), G (4, 2)) of the true robot at the current step: one leg evaluation per step,
        shared by every sensor read of that step (same values as ``ik`` / ``drive_jacobian``): formed
        by the integrator with the step (:meth:`step`), else (after :meth:`reset`) by ``sensors_into``."""
        if self._legs_k != self.k:
            self.true.sensors_into(self._x[0], self._x[1], self._theta, self._G)
            self._legs_k = self.k
        return self._theta, self._G

    def encoder_angles(self) -> np.ndarray:
        """Measured drive angles theta (4,) rad at the current step (noise + quantisation)."""
        out = np.empty(4)
        self.encoder_angles_into(out)
        return out

    def drive_velocities(self) -> np.ndarray:
        """True drive velocities theta_dot = G(p) v (4,) rad/s."""
        out = np.empty(4)
        self.drive_velocities_into(out)
        return out

    def encoder_angles_into(self, out: np.ndarray) -> None:
        """:meth:`encoder_angles` into ``out`` (4,) (the sim drives' feedback array), in place, so no
        array is made. ``G.dot(w, out=)`` is the BLAS product ``G @ w`` computes (bitwise: tested) at
        half the call's cost."""
        theta, G = self._geometry()
        if self._w_y is None:
            out[:] = theta
        else:
            np.add(theta, G.dot(self._w_y, out=self._gw), out=out)
        if self._enc_noise is not None:
            out += self._enc_noise
        q = self._quantum
        if q > 0.0:
            np.rint(np.divide(out, q, out=out), out=out)      # np.round's own kernel, fewer calls
            out *= q

    def drive_velocities_into(self, out: np.ndarray) -> None:
        """:meth:`drive_velocities` into ``out`` (4,), no array made."""
        self._geometry()[1].dot(self._v, out=out)
