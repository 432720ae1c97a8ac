"""The robot model: kinematics + dynamics + linear-like (SDC) form and its discretisation.

State x = [px, py, vx, vy] (m, m/s), input u = [u1..u4] (N m at the arms),
drive angles theta (4,) rad. The exact linear-like form (spec robot.md §3.6)

    x_dot = A_c(x) x + B_c(x) u,
    A_c = [[0, I], [0, -M^{-1}(C + G^T B_f G)]],   B_c = [[0], [M^{-1} G^T]],

is identical to the nonlinear dynamics f(x, u) (no approximation).
"""
from __future__ import annotations

from typing import Callable, cast

import numpy as np

from rtctrl.errors import ModelError
from rtctrl.model.discretisation import compiled_zoh, euler, sdc_blocks, sdc_zoh_into, zoh_expm
from rtctrl.model.dynamics import Dynamics
from rtctrl.model.params import RobotParams


class Robot(Dynamics):
    """4-RRR planar parallel robot with a point tool; ``Robot()`` uses the default parameters.

    Holds only constants after construction, so one instance can be shared
    (the RT-safe methods keep no state; callers own their output arrays).
    """

    #: attributes holding compiled kernels, left out of a pickle (see Kinematics.__getstate__)
    _COMPILED_ATTRS = Dynamics._COMPILED_ATTRS + ("_zoh",)

    def __init__(self, params: RobotParams | None = None) -> None:
        super().__init__(params)
        self._zoh: Callable[..., None] | None = None   # sdc_zoh_into, compiled at the first sdc_discrete_into()

    @property
    def compiled(self) -> bool:
        """Whether this model runs its compiled kernels (False in a pickled copy: their Python source)."""
        return self._compile

    def kernel_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(legs (4, 4), kinematic constants, dynamic constants): the constant arrays the compiled kernels
        take (``legs, k`` of :func:`~rtctrl.model.kinematics.fk_kernel`, ``legs, c`` of
        :func:`~rtctrl.model.dynamics.terms_kernel`), for a kernel that calls them
        (:mod:`rtctrl.control.cycle`). The model's own arrays: read only."""
        return self._kernel_legs, self._kernel_k, self._kernel_c

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _state(x: np.ndarray) -> tuple[float, float, float, float]:
        if len(x) != 4:
            raise ModelError(f"state must have 4 elements [px, py, vx, vy], got {len(x)}")
        return float(x[0]), float(x[1]), float(x[2]), float(x[3])

    def _raw_terms(self, x: np.ndarray) -> tuple:
        """The 16 floats of the compiled terms kernel at x (4,) (status 0, M, D, G: see
        :func:`~rtctrl.model.discretisation.sdc_blocks`): one compiled call, RT-safe after the first
        (which compiles the kernel through :meth:`terms`). Raises as :meth:`terms` does where the
        pose is out of reach or singular."""
        px, py, vx, vy = self._state(x)
        kernel = self._terms
        if kernel is None:                                # the first call in the process
            self.terms(px, py, vx, vy)                    # compiles the kernel (or raises)
            kernel = cast(Callable[..., tuple], self._terms)
        t = kernel(px, py, vx, vy, self._kernel_legs, self._kernel_c)
        if t[0] != 0.0:
            self.terms(px, py, vx, vy)                    # the same kernel fails: raises its detailed error
        return t

    # ------------------------------------------------------------------ dynamics
    def dynamics(self, x: np.ndarray, u: np.ndarray, f_ext: np.ndarray | None = None) -> np.ndarray:
        """x_dot (4,) = [v; M^{-1}(G^T u - C v - G^T B_f G v + f_ext)]; f_ext (2,) N at the tool. RT-safe."""
        px, py, vx, vy = self._state(x)
        fx, fy = (0.0, 0.0) if f_ext is None else (float(f_ext[0]), float(f_ext[1]))
        ax, ay = self.acceleration(px, py, vx, vy, u, fx, fy)
        return np.array([vx, vy, ax, ay])

    def kinetic_energy(self, x: np.ndarray) -> float:
        """T = 1/2 v^T M(p) v (J) (reference path)."""
        v = np.asarray(x[2:4], dtype=float)
        return 0.5 * float(v @ self.mass_matrix(x[0:2]) @ v)

    # ------------------------------------------------------------------ SDC form
    def sdc_continuous(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(A_c (4,4), B_c (4,4)) of the exact linear-like form at x (4,): F and H of
        :func:`~rtctrl.model.discretisation.sdc_blocks` (interpreted; the blocks the ZOH of
        :meth:`sdc_discrete_into` is formed from). Allocates: not RT."""
        fh = sdc_blocks(self._raw_terms(x))
        A = np.zeros((4, 4))
        A[0, 2] = A[1, 3] = 1.0
        A[2:, 2:] = np.reshape(fh[:4], (2, 2))
        B = np.zeros((4, 4))
        B[2:, :] = np.reshape(fh[4:], (2, 4))
        return A, B

    def sdc_discrete_into(self, x: np.ndarray, Ts: float, A_out: np.ndarray, B_out: np.ndarray) -> None:
        """Frozen-coefficient ZOH (A, B) at x (4,) over Ts (s) written into preallocated A_out,
        B_out (4,4) (float64, C-contiguous). RT-safe: two compiled calls, the model terms
        (:func:`~rtctrl.model.dynamics.terms_kernel`) and the block formation plus structured
        closed-form ZOH (:func:`~rtctrl.model.discretisation.sdc_zoh_into`, no expm). The first
        call in a process compiles them or loads them from the cache (not RT; the loop's warm-up
        makes it). Raises as :meth:`terms` where the pose is out of reach or singular.
        """
        t = self._raw_terms(x)
        if self._zoh is None:
            self._zoh = compiled_zoh() if self._compile else sdc_zoh_into
        self._zoh(t, float(Ts), A_out, B_out)

    def sdc_discrete(self, x: np.ndarray, Ts: float, method: str = "zoh") -> tuple[np.ndarray, np.ndarray]:
        """Discrete (A (4,4), B (4,4)) with x_{k+1} ~ A x_k + B u_k, frozen at x.

        method: "zoh" (structured closed form, default), "expm" (reference:
        scipy.linalg.expm of the block matrix; same result to ~1e-13) or
        "euler" (A = I + Ts A_c, B = Ts B_c).
        """
        if method == "zoh":
            A, B = np.empty((4, 4)), np.empty((4, 4))
            self.sdc_discrete_into(x, Ts, A, B)
            return A, B
        if method == "expm":
            return zoh_expm(*self.sdc_continuous(x), Ts)
        if method == "euler":
            return euler(*self.sdc_continuous(x), Ts)
        raise ModelError(f"sdc_discrete: method must be 'zoh', 'expm' or 'euler', got {method!r}")
