"""Discretisation of the frozen linear-like model x_dot = A_c x + B_c u (spec robot.md §3.6).

The SDC matrices have the block structure A_c = [[0, I], [0, F]], B_c = [[0], [H]]
with F = -M^{-1} D, D = C + G^T B_f G (2x2) and H = M^{-1} G^T (2x4), formed from the model
terms (M, D, G) by :func:`sdc_blocks`. Zero-order hold:

    expm([[A_c, B_c], [0, 0]] T) = [[A, B], [0, I]],
    A = [[I, Phi1], [0, E]],   B = [[Phi2 H], [Phi1 H]],
    E = e^{F T},  Phi1 = int_0^T e^{F s} ds,  Phi2 = int_0^T (T - s) e^{F s} ds.

:func:`sdc_zoh_into` computes E, Phi1, Phi2 without any matrix exponential:
every analytic function of a 2x2 matrix X is alpha I + beta X (Cayley-Hamilton,
X^2 = tr(X) X - det(X) I), so the Taylor series of the three functions at
X = F tau (tau = T / 2^s, ||X|| <= 1/2) reduce to scalar Horner recurrences,
followed by s doubling steps E(2t) = E^2, Phi1(2t) = Phi1 (I + E),
Phi2(2t) = 2 Phi2 + Phi1^2 done on the (alpha, beta) pairs. Tested against
:func:`zoh_expm` (scipy.linalg.expm of the 8x8 block matrix) to ~1e-13.

:func:`sdc_blocks`, :func:`mul_pair` and :func:`sdc_zoh_into` are kernels (:mod:`rtctrl.jit`): plain
Python that numba compiles with the same IEEE operations in the same order, so the compiled
and the interpreted forms give the same floats (tests/test_discretisation_compiled.py).
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import scipy.linalg


def _s2_coefficients() -> np.ndarray:
    """1/(k+2)! for k = 0..30 (the truncation orders :func:`sdc_zoh_into` can pick), formed by the
    chain c_0 = 1/2, c_{k+1} = c_k / (k + 3): the same floats at every order, so one table."""
    coef = np.empty(31)
    c = 0.5
    for k in range(31):
        coef[k] = c
        c /= k + 3
    return coef


#: the Horner coefficients of S2 = sum_k X^k/(k+2)! (a constant of the compiled kernel: no allocation per call)
_S2_COEF = _s2_coefficients()


def sdc_blocks(t: tuple) -> tuple:
    """F = -M^{-1} D and H = M^{-1} G^T from the model terms: ``t`` the 16 floats of
    :func:`rtctrl.model.dynamics.terms_kernel` (status, Mxx, Mxy, Myy, Dxx, Dxy, Dyx, Dyy,
    g1x, g1y, ..., g4x, g4y; the status is not read); returns the 12 floats (F00, F01, F10, F11,
    H00..H03, H10..H13), both row-major. M^{-1} = [[Myy, -Mxy], [-Mxy, Mxx]] / det M (M is SPD;
    det M = 0 raises ZeroDivisionError, compiled too). RT-safe (scalar arithmetic; a kernel:
    interpreted or compiled, the same floats)."""
    mxx, mxy, myy, dxx, dxy, dyx, dyy = t[1], t[2], t[3], t[4], t[5], t[6], t[7]
    det = mxx * myy - mxy * mxy
    ixx, ixy, iyy = myy / det, -mxy / det, mxx / det
    return (-(ixx * dxx + ixy * dyx), -(ixx * dxy + ixy * dyy),
            -(ixy * dxx + iyy * dyx), -(ixy * dxy + iyy * dyy),
            ixx * t[8] + ixy * t[9], ixx * t[10] + ixy * t[11], ixx * t[12] + ixy * t[13], ixx * t[14] + ixy * t[15],
            ixy * t[8] + iyy * t[9], ixy * t[10] + iyy * t[11], ixy * t[12] + iyy * t[13], ixy * t[14] + iyy * t[15])


def mul_pair(a: tuple[float, float], b: tuple[float, float], t: float, d: float) -> tuple[float, float]:
    """(a0 I + a1 X)(b0 I + b1 X) = (a0 b0 - d a1 b1) I + (a0 b1 + a1 b0 + t a1 b1) X."""
    return a[0] * b[0] - d * a[1] * b[1], a[0] * b[1] + a[1] * b[0] + t * a[1] * b[1]


def sdc_zoh_into(terms: tuple, T: float, A_out: np.ndarray, B_out: np.ndarray) -> None:
    """Write the ZOH discretisation (A, B) of the SDC model at the model terms ``terms`` (the 16
    floats of :func:`sdc_blocks`) over the period T (s) into A_out (4, 4) and B_out (4, 4)
    (float64, C-contiguous: the layout the compiled kernel is made for; another one makes numba
    compile a new one at its first call). A kernel (:func:`compiled_zoh` compiles it with
    :func:`sdc_blocks` and :func:`mul_pair`); RT-safe: scalar arithmetic plus element writes into
    the preallocated outputs (the Horner coefficients are the constant :data:`_S2_COEF`).
    """
    fh = sdc_blocks(terms)
    f00, f01, f10, f11 = fh[0], fh[1], fh[2], fh[3]
    nrm = T * max(abs(f00) + abs(f01), abs(f10) + abs(f11))
    s = 0
    while nrm > 0.5 and s < 64:
        nrm *= 0.5
        s += 1
    tau = T / (1 << s) if s < 63 else T * 2.0 ** -s
    t = tau * (f00 + f11)
    d = tau * tau * (f00 * f11 - f01 * f10)
    # truncation order K: nrm^(K+1) / (K+3)! below 1e-18
    K, term, fact = 0, nrm, 6.0
    while term / fact > 1e-18 and K < 30:
        K += 1
        term *= nrm
        fact *= K + 2
    # Horner for S2 = sum_k X^k/(k+2)!  (coefficient 1/(k+2)!)
    a, b = _S2_COEF[K], 0.0
    for k in range(K - 1, -1, -1):
        a, b = _S2_COEF[k] - d * b, a + t * b
    u2 = (a, b)
    u1 = (1.0 - d * u2[1], u2[0] + t * u2[1])          # S1 = I + X S2
    e = (1.0 - d * u1[1], u1[0] + t * u1[1])           # E = I + X S1
    for _ in range(s):
        sq = mul_pair(u1, u1, t, d)
        u2 = (2.0 * u2[0] + sq[0], 2.0 * u2[1] + sq[1])
        u1 = mul_pair(u1, (1.0 + e[0], e[1]), t, d)
        e = mul_pair(e, e, t, d)
    # back to matrices: (alpha I + beta X) with X = tau F; Phi1 = tau S1, Phi2 = tau^2 S2
    ea, eb = e[0], e[1] * tau
    p1a, p1b = tau * u1[0], tau * tau * u1[1]
    p2a, p2b = tau * tau * u2[0], tau * tau * tau * u2[1]
    A_out.fill(0.0)
    A_out[0, 0] = A_out[1, 1] = 1.0
    A_out[0, 2], A_out[0, 3] = p1a + p1b * f00, p1b * f01
    A_out[1, 2], A_out[1, 3] = p1b * f10, p1a + p1b * f11
    A_out[2, 2], A_out[2, 3] = ea + eb * f00, eb * f01
    A_out[3, 2], A_out[3, 3] = eb * f10, ea + eb * f11
    for j in range(4):
        h0, h1 = fh[4 + j], fh[8 + j]
        fh0, fh1 = f00 * h0 + f01 * h1, f10 * h0 + f11 * h1
        B_out[0, j] = p2a * h0 + p2b * fh0
        B_out[1, j] = p2a * h1 + p2b * fh1
        B_out[2, j] = p1a * h0 + p1b * fh0
        B_out[3, j] = p1a * h1 + p1b * fh1


def compiled_zoh() -> Callable[[tuple, float, np.ndarray, np.ndarray], None]:
    """:func:`sdc_zoh_into` compiled by numba (:func:`rtctrl.jit.compiled`, with the kernels it calls),
    once per process: compiles it or loads it from the cache now, with a warm call at F = 0, H = 0.
    Not RT; the function it returns is."""
    from rtctrl.jit import compiled

    return compiled(sdc_zoh_into, (0.0, 1.0, 0.0, 1.0) + (0.0,) * 12, 1e-3, np.zeros((4, 4)), np.zeros((4, 4)),
                    calls=(sdc_blocks, mul_pair))


def zoh_expm(A_c: np.ndarray, B_c: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray]:
    """Reference ZOH: scipy.linalg.expm of [[A_c, B_c], [0, 0]] T; returns (A (n,n), B (n,m)). Not RT-safe."""
    n, m = B_c.shape
    big = np.zeros((n + m, n + m))
    big[:n, :n] = A_c
    big[:n, n:] = B_c
    ex = scipy.linalg.expm(big * T)
    return ex[:n, :n].copy(), ex[:n, n:].copy()


def euler(A_c: np.ndarray, B_c: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray]:
    """Explicit-Euler discretisation A = I + T A_c, B = T B_c."""
    return np.eye(A_c.shape[0]) + T * A_c, T * B_c
