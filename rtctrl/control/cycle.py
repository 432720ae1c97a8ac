"""The MPC cycle as one compiled kernel: FK -> correct -> model -> Riccati solve -> plan kept -> predict.

:class:`~rtctrl.control.controllers.MpcController` with the ``riccati`` solver, the box on
the first move and the robot's problem sizes (:data:`~rtctrl.control.riccati.ROBOT_SIZES`)
runs its cycle (the controllers module docstring) through :func:`mpc_cycle`:
the kernels the pieces run one by one (:func:`~rtctrl.model.kinematics.fk_kernel`, the
estimator's :func:`~rtctrl.control.estimator.correct_kernel`, the model terms and their ZOH,
the Riccati recursion, :func:`keep_plan`,
:func:`~rtctrl.control.estimator.predict_kernel`), called in the same order on the same
arrays, so its floats are the pieces' bitwise (tested over whole closed-loop runs). What it
saves is the Python between them: each piece is a call into numba (~2-3 µs of dispatch and
argument unboxing here) plus the glue around it (views, copies, checks), ~100 µs of a 150 µs
cycle on this host before (docs/benchmarks.md).

Where a piece needs Python, the kernel stops and says where (:data:`FK_FAILED`,
:data:`MODEL_FAILED`: nothing after that stage done; :data:`SOLVED`: the plan is solved but
not finite or its first move leaves the box), and the controller finishes that cycle with the
pieces (which raise the detailed errors, limit the move, run the fallback).
"""
from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

from rtctrl.control.estimator import correct_kernel, predict_kernel
from rtctrl.control.riccati import riccati_robot, riccati_steps, work_size
from rtctrl.model.discretisation import mul_pair, sdc_blocks, sdc_zoh_into
from rtctrl.model.dynamics import terms_kernel
from rtctrl.model.kinematics import fk_kernel, normal_add, solve_sym2
from rtctrl.record import store_control_fields

#: :func:`mpc_cycle`'s codes: the whole cycle done (the record's fields stored: only here); FK failed
#: (singular pose: nothing done); the model terms failed (y, x̂_{k|k} done); solved, but the plan is not
#: finite or its first move leaves the box (y, x̂_{k|k}, A, B, the plan and H_uu of step 0 done; no
#: move, keep, predict)
DONE, FK_FAILED, MODEL_FAILED, SOLVED = 0, 1, 2, 3


def keep_plan(U: np.ndarray, first: np.ndarray, u_max: float, A: np.ndarray, B: np.ndarray, x: np.ndarray,
              U_keep: np.ndarray, A_keep: np.ndarray, B_keep: np.ndarray, x_keep: np.ndarray) -> None:
    """The plan as applied into the keep buffers: U_keep (Nm,) = U (Nm,) clipped to ±u_max, its first
    m entries = ``first`` (m,); A_keep, B_keep, x_keep = copies of A (n,n), B (n,m), x̂ (n,). Compiled
    by :class:`~rtctrl.control.controllers.AnytimeSolve` (one call for what were six numpy calls on
    small arrays) and called by :func:`mpc_cycle`. ValueError on mismatched shapes (compiled
    without bounds checks: it must not write past a buffer). Scalar loops only: numba compiles
    them in a fraction of the time of array slice assignments."""
    m = first.shape[0]
    n, mb = B.shape
    if (U.shape[0] != U_keep.shape[0] or U.shape[0] < m or A.shape[0] != n or A.shape[1] != n
            or A_keep.shape[0] != n or A_keep.shape[1] != n or B_keep.shape[0] != n or B_keep.shape[1] != mb
            or x.shape[0] != n or x_keep.shape[0] != n):
        raise ValueError("keep_plan: mismatched shapes (U and U_keep (Nm,), Nm >= m; A, B, x as their keep buffers)")
    for i in range(m):
        U_keep[i] = first[i]
    for i in range(m, U.shape[0]):                            # the order of np.minimum, then np.maximum
        v = U[i]
        if v > u_max:
            v = u_max
        if v < -u_max:
            v = -u_max
        U_keep[i] = v
    for i in range(n):
        for j in range(n):
            A_keep[i, j] = A[i, j]
        for j in range(mb):
            B_keep[i, j] = B[i, j]
        x_keep[i] = x[i]


#: what :func:`mpc_cycle` calls (:func:`rtctrl.jit.compiled`'s ``calls``)
KERNELS = (fk_kernel, solve_sym2, normal_add, correct_kernel, terms_kernel, sdc_zoh_into, sdc_blocks, mul_pair,
           riccati_robot, riccati_steps, work_size, keep_plan, predict_kernel, store_control_fields)


def mpc_cycle(theta: np.ndarray, fk_iterations: int, legs: np.ndarray, kin: np.ndarray, dyn: np.ndarray,
              C: np.ndarray, G: np.ndarray, H: np.ndarray, x_pred: np.ndarray, nu: np.ndarray,
              x_filt: np.ndarray, x_nom: np.ndarray, deviation: bool, Ts: float, A: np.ndarray, B: np.ndarray,
              R: np.ndarray, Wy: np.ndarray, qy: np.ndarray, qd: np.ndarray, qu: np.ndarray, Kx: np.ndarray,
              Kr: np.ndarray, wk: np.ndarray, U: np.ndarray, Huu0: np.ndarray, u_max: float, keep: bool,
              U_keep: np.ndarray, A_keep: np.ndarray, B_keep: np.ndarray, x_keep: np.ndarray,
              y: np.ndarray, u: np.ndarray, u_r: np.ndarray, t: np.ndarray, w: np.ndarray, u_a: np.ndarray,
              layout: np.ndarray, solver_status: int, work: np.ndarray, rec: np.ndarray) -> tuple[int, float]:
    """One cycle of the MPC kinds into the given arrays; returns (code, J*) (J* = 0 before the solve).

    theta (4,) drive angles; ``legs, kin, dyn`` the model's kernel constants
    (:meth:`~rtctrl.model.robot.Robot.kernel_arrays`); C (p, n), G (n, p), H (n, p), x_pred,
    nu, x_filt, x_nom and the form (``deviation``) the estimator's; A, B (n, n), (n, m) out;
    R (N+1, p) = r_k..r_{k+N}; Wy .. Huu0 the Riccati problem's (:func:`~rtctrl.control.riccati.riccati_robot`:
    the robot's sizes);
    ``keep``: keep the applied plan into U_keep .. x_keep (the anytime fallback's); y (p,),
    u, u_r (m,) out; t, w (n,) the estimator's work arrays; the whole cycle done, it stores the
    controller's fields (u_a (m,) the attenuation part, ``solver_status``, sqrt(J*)) into
    the record's bytes ``rec`` at ``layout`` through ``work`` (:func:`~rtctrl.record.store_control_fields`).
    Compiled by :func:`compiled_cycle`.
    """
    status, px, py = fk_kernel(theta, fk_iterations, legs, kin)
    if status != 0:
        return FK_FAILED, 0.0
    y[0] = px
    y[1] = py
    correct_kernel(C, G, x_pred, y, nu, x_filt)
    lin = x_nom if deviation else x_filt
    terms = terms_kernel(lin[0], lin[1], lin[2], lin[3], legs, dyn)
    if terms[0] != 0.0:
        return MODEL_FAILED, 0.0
    sdc_zoh_into(terms, Ts, A, B)
    J = riccati_robot(A, B, x_filt, R, Wy, qy, qd, qu, Kx, Kr, wk, U, Huu0)
    if not (J >= 0.0 and J < math.inf):                      # H_uu not positive definite, or not finite
        return SOLVED, J
    m = u.shape[0]
    for i in range(m):
        if not abs(U[i]) <= u_max:                            # the box binds (or NaN): the limiter's case
            return SOLVED, J
    for i in range(m):
        u[i] = U[i]
        u_r[i] = U[i]
    if keep:
        keep_plan(U, u, u_max, A, B, x_filt, U_keep, A_keep, B_keep, x_keep)
    predict_kernel(A, B, H, u, u_r, nu, x_pred, x_nom, t, w, deviation)
    store_control_fields(rec, layout, y, x_filt, R[0], u_r, u_a, u, solver_status, math.sqrt(J), work)
    return DONE, J


def compiled_cycle(warm_args: tuple[Any, ...]) -> Callable[..., tuple[int, float]]:
    """:func:`mpc_cycle` compiled with :data:`KERNELS` (:func:`rtctrl.jit.compiled`), once per process,
    warmed with ``warm_args`` (copies of the controller's own arrays, their layouts kept: any
    specialisation is made now, also for a second controller in the process). Not RT."""
    from rtctrl.jit import compiled

    return compiled(mpc_cycle, *warm_args, calls=KERNELS)
