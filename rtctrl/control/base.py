"""The controller interface every online law implements.

A controller turns one cycle's drive feedback into the four drive torques.
It owns its state estimate; the loop runner only calls :meth:`reset` once
before the first cycle and :meth:`update` once per cycle (read -> update ->
write).
"""
from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from typing import Any, Callable

import numpy as np


class Controller(ABC):
    """Online control law (ABC).

    Subclasses set :attr:`kind` (the ``controller.kind`` name that builds
    them) and implement :meth:`reset` and :meth:`update`. The loop sets :attr:`now`
    (its clock) once and :attr:`deadline` every cycle: the time (s, on that clock) by
    which the command must be ready. Laws with an online solve honour it (anytime
    control); the others need not look.
    """

    kind: str = ""
    deadline: float = math.inf
    now: Callable[[], float] = staticmethod(time.monotonic)

    @abstractmethod
    def reset(self, theta0: np.ndarray, t0: float) -> None:
        """Initialise the estimate from the drive angles ``theta0`` (4,) rad at time ``t0`` s.

        Not RT-safe (may allocate, may evaluate the model once).
        """

    def elapse(self, periods: int) -> None:
        """``periods`` periods passed without an update (the loop skipped deadlines) while the
        drives held the last command: carry the estimate through them. RT-safe. Default: no
        state to carry."""

    @abstractmethod
    def update(self, k: int, fb: Any, rec: Any) -> np.ndarray:
        """One control cycle; returns the limited torque command u (4,) Nm.

        ``k`` is the reference index: the reference is sampled at t = k·Ts (the
        runner's trajectory clock; 0 at :meth:`reset`), ``fb`` a
        :class:`drivers.base.Feedback` (reads ``fb.angle`` (4,) rad), ``rec`` a
        cycle record (:data:`rtctrl.record.CYCLE_DTYPE` element) or None;
        the controller writes its fields ``y, xhat, r, u_r, u_a, u,
        solver_status, sqrt_j``. RT-safe: FK, estimator and law only, into
        preallocated arrays. The returned array may be reused by the next
        call (copy it to keep it).
        """
