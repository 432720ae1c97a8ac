"""Disturbance signal w_k = [w_a (2); w_y (2)] with an amplitude increase (spec robot.md §3.9, paper Fig. 7).

    w_k = g(k Ts) c_k,   g(t) = gain on [window_start, window_end), 1 elsewhere,
    c = G eps,           eps_k ~ N(0, I_4) white, G the shaping filter of ``disturbance.model``.

Every model's stationary part c has the power of the white model,
E|c_k|^2 = P = sum_i sigma_w,i^2 (4 by default: unit variance per channel):

* ``ar`` (the default) and ``white``: per channel i, from the stationary start
  c_0,i = sigma_w,i eps_0,i,

      c_k,i = alpha_i c_{k-1,i} + sqrt(1 - alpha_i^2) sigma_w,i eps_k,i,

  alpha = (alpha_a (2), alpha_y (2)) (``white``: alpha = 0). With the defaults (alpha = 0,
  sigma_w = 1) this is the unit white noise of before, bit for bit;
* ``statespace`` and ``worst_case``: x_{k+1} = A x_k + B eps_k, c_k = C x_k + D eps_k with
  x_0 ~ N(0, W_c) (stationary, W_c = A W_c A^T + B B^T), C and D scaled so that
  ||G||_2^2 = tr(C W_c C^T + D D^T) = P. The worst case needs the closed loop, so its
  raw filter comes from the composition root (:func:`rtctrl.assembly.disturbance_generator`).

:func:`shaping_filter` gives the normalised (A, B, C, D) of every model (for the AR
channels A = diag(alpha), B = diag(sqrt(1 - alpha^2) sigma_w), C = A, D = B; the state is
c_{k-1}). The sequence depends only on the seed: samples are generated in order, in
blocks, whatever the order of the calls. With ``disturbance.enabled = false`` every
sample is zero.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg
import scipy.signal

from rtctrl.errors import ConfigError
from rtctrl.model.settings import N_CHANNELS, DisturbanceConfig, statespace_order

_BLOCK = 4096
#: Blocks kept (the newest): 16 x 4096 samples = 131 s at 2 ms.
_KEEP_BLOCKS = 16


@dataclass(frozen=True)
class ShapingFilter:
    """A square shaping filter c = G eps: x+ = A x + B eps, c = C x + D eps.

    A (n, n) Schur stable, B (n, 4), C (4, n), D (4, 4); n = 0 is a static (correlated white) filter.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray

    @property
    def n(self) -> int:
        """Number of states."""
        return int(self.A.shape[0])

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, C, D)."""
        return self.A, self.B, self.C, self.D

    def gramian(self) -> np.ndarray:
        """Stationary state covariance W_c (n, n): W_c = A W_c A^T + B B^T."""
        if self.n == 0:
            return np.zeros((0, 0))
        W = scipy.linalg.solve_discrete_lyapunov(self.A, self.B @ self.B.T)
        return (W + W.T) / 2

    def power(self) -> float:
        """E|c|^2 = ||G||_2^2 = tr(C W_c C^T + D D^T)."""
        return float(np.trace(self.C @ self.gramian() @ self.C.T) + np.sum(self.D ** 2))

    def scaled(self, power: float) -> ShapingFilter:
        """The same filter with C, D scaled so that its power is ``power``."""
        s = math.sqrt(power / self.power())
        return ShapingFilter(self.A, self.B, s * self.C, s * self.D)

    def to_dict(self) -> dict[str, Any]:
        """Plain lists (for JSON): A, B, C, D and n."""
        return {"n": self.n, "A": self.A.tolist(), "B": self.B.tolist(), "C": self.C.tolist(),
                "D": self.D.tolist()}


def reference_power(cfg: DisturbanceConfig) -> float:
    """P = sum_i sigma_w,i^2: the power E|c|^2 of the white model, shared by every model."""
    return float(sum(s * s for s in cfg.sigma_w))


def ar_coefficients(cfg: DisturbanceConfig) -> np.ndarray:
    """AR(1) coefficients (4,) of the channels (a_x, a_y, y_x, y_y): zero for ``white``,
    ``alpha_a`` / ``alpha_y`` (each defaulting to ``alpha``) for ``ar``."""
    if cfg.base_model == "white":
        return np.zeros(N_CHANNELS)
    a = (cfg.alpha_a or (cfg.alpha,) * 2) + (cfg.alpha_y or (cfg.alpha,) * 2)
    return np.asarray(a, dtype=float)


def ar_mean_anisotropy(alpha: np.ndarray, sigma: np.ndarray) -> float:
    """Mean anisotropy (nat/step) of independent AR(1) channels of stationary std ``sigma`` (m,).

    A = -(1/2) ln det(m Xi / P), Xi = diag(sigma_i^2 (1 - alpha_i^2)) the one-step
    prediction-error covariance (Kolmogorov-Szego) and P = sum sigma_i^2 = ||G||_2^2:
    A = -(1/2) sum_i [ln(m sigma_i^2 / P) + ln(1 - alpha_i^2)].
    """
    alpha, sigma = np.asarray(alpha, float), np.asarray(sigma, float)
    m = alpha.size
    s2 = sigma ** 2
    return float(-0.5 * np.sum(np.log(m * s2 / np.sum(s2)) + np.log1p(-alpha * alpha)))


def mean_anisotropy(alpha: float, m_w: int = 4) -> float:
    """Mean anisotropy of m_w equal AR(1) channels: A = -(m_w / 2) ln(1 - alpha^2) (0 for white noise)."""
    return ar_mean_anisotropy(np.full(m_w, float(alpha)), np.ones(m_w))


def _stable(A: np.ndarray, key: str) -> None:
    if A.size and not np.max(np.abs(np.linalg.eigvals(A))) < 1.0:
        rho = float(np.max(np.abs(np.linalg.eigvals(A))))
        raise ConfigError(key, f"shaping filter must be stable (spectral radius < 1), got {rho:.6g}")


def statespace_filter(cfg: DisturbanceConfig) -> ShapingFilter:
    """The raw (unnormalised) filter of ``ss_A..ss_D`` (row-major); shapes and stability
    checked (:class:`ConfigError` naming ``disturbance.ss_*``)."""
    try:
        n = statespace_order(cfg)
    except ConfigError as exc:
        raise exc.under("disturbance") from None
    m = N_CHANNELS
    A = np.asarray(cfg.ss_A, float).reshape(n, n)
    B = np.asarray(cfg.ss_B, float).reshape(n, m)
    C = np.asarray(cfg.ss_C, float).reshape(m, n)
    D = np.asarray(cfg.ss_D, float).reshape(m, m) if cfg.ss_D else np.zeros((m, m))
    _stable(A, "disturbance.ss_A")
    g = ShapingFilter(A, B, C, D)
    if not g.power() > 0:
        raise ConfigError("disturbance.ss_C", "the statespace filter has zero power (C W_c C^T + D D^T = 0)")
    return g


def shaping_filter(cfg: DisturbanceConfig, worst_case: ShapingFilter | None = None) -> ShapingFilter:
    """The normalised shaping filter (power :func:`reference_power`) of ``cfg.model``.

    ``worst_case`` is the raw worst-case filter of ``worst_case[:KIND]`` (from the
    anisotropic norm computation of the closed loop; see
    :func:`rtctrl.assembly.disturbance_filter`); other models build their own.
    """
    base = cfg.base_model
    if base in ("ar", "white"):
        a = ar_coefficients(cfg)
        sigma = np.asarray(cfg.sigma_w, float)
        b = np.diag(np.sqrt(1.0 - a * a) * sigma)
        return ShapingFilter(np.diag(a), b, np.diag(a), b)
    if base == "statespace":
        raw = statespace_filter(cfg)
    elif worst_case is None:
        raise ConfigError("disturbance.model", f"{cfg.model}: the worst-case filter needs the closed loop; "
                                               "build it with rtctrl.assembly.disturbance_filter")
    else:
        raw = worst_case
        _stable(raw.A, "disturbance.model")
    return raw.scaled(reference_power(cfg))


class DisturbanceGenerator:
    """Reproducible disturbance samples w_k (4,) for k = 0, 1, ... at period Ts (s).

    ``shaping`` is the normalised filter of a ``worst_case`` model (see
    :func:`shaping_filter`); the other models need none. Samples are made in blocks of
    :data:`_BLOCK`, always in order from the seed, and only the last :data:`_KEEP_BLOCKS`
    blocks are kept: memory and the cost of a sample stay bounded however long a run is.
    Asking again for a sample older than that regenerates the sequence from its start
    (offline use only; the plant asks in order).
    """

    def __init__(self, cfg: DisturbanceConfig | None = None, Ts: float = 0.002, seed: int | None = None,
                 shaping: ShapingFilter | None = None) -> None:
        self.cfg = cfg if cfg is not None else DisturbanceConfig()
        self.Ts = float(Ts)
        self.seed = int(self.cfg.seed if seed is None else seed)
        self._zero = np.zeros(4)
        # AR / white channels: the scalar recursion (the historical sequence, bit for bit);
        # statespace / worst case: the state-space recursion of the normalised filter
        self._ar: tuple[np.ndarray, np.ndarray] | None = None
        self.shaping: ShapingFilter | None = None
        if self.cfg.base_model in ("ar", "white"):
            self._ar = (ar_coefficients(self.cfg), np.asarray(self.cfg.sigma_w, float))
        elif self.cfg.enabled:
            self.shaping = shaping if shaping is not None else shaping_filter(self.cfg)
            w, v = np.linalg.eigh(self.shaping.gramian())
            self._x0_factor = v * np.sqrt(np.clip(w, 0.0, None))     # x_0 = F z, F F^T = W_c
        self._restart()

    def _restart(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._blocks: deque[np.ndarray] = deque()
        self._first = 0                 # index of the oldest kept block
        self._next = 0                  # index of the next block to generate
        self._x = np.zeros(0)           # state after the last block: x (state space), unit c (AR)

    def _generate(self) -> np.ndarray:
        """The next block of c (``_BLOCK``, 4), continuing the recursion."""
        eps = self._rng.standard_normal((_BLOCK, 4))
        self._next += 1
        if self._ar is not None:
            return self._generate_ar(eps)
        g = self.shaping
        assert g is not None
        if self._next == 1:
            self._x = self._x0_factor @ self._rng.standard_normal(g.n)      # stationary start
        out = np.empty((_BLOCK, 4))
        x = self._x
        A, B, C, D = g.arrays()
        for k in range(_BLOCK):
            out[k] = C @ x + D @ eps[k]
            x = A @ x + B @ eps[k]
        self._x = x
        return out

    def _generate_ar(self, eps: np.ndarray) -> np.ndarray:
        assert self._ar is not None
        alpha, sigma = self._ar
        if self._next == 1:
            first, rest = eps[0:1], eps[1:]                 # stationary start c_0 ~ N(0, I)
            prev = first[0]
        else:
            first, rest = eps[0:0], eps
            prev = self._x
        if np.all(alpha == alpha[0]):
            # one filter for all channels (the historical computation)
            a = float(alpha[0])
            block, _ = scipy.signal.lfilter([np.sqrt(1.0 - a * a)], [1.0, -a], rest, axis=0,
                                            zi=(a * prev)[None, :])
        else:
            block = np.empty_like(rest)
            for j, a in enumerate(alpha):
                block[:, j], _ = scipy.signal.lfilter([np.sqrt(1.0 - a * a)], [1.0, -a], rest[:, j],
                                                      zi=[a * prev[j]])
        unit = np.concatenate([first, block])
        self._x = unit[-1]
        return unit * sigma

    def _block(self, b: int) -> np.ndarray:
        if b < self._first:
            self._restart()
        while self._next <= b:
            self._blocks.append(self._generate())
            if len(self._blocks) > _KEEP_BLOCKS:
                self._blocks.popleft()
                self._first += 1
        return self._blocks[b - self._first]

    def prepare(self, n: int) -> None:
        """Generate the samples k < n now, at most the kept blocks (before a real-time run; not RT-safe)."""
        if n > 0:
            self._block(min((n - 1) // _BLOCK, _KEEP_BLOCKS - 1))

    def envelope(self, t: float | np.ndarray) -> float | np.ndarray:
        """Amplitude factor g(t): cfg.gain on [window_start, window_end), 1 elsewhere."""
        c = self.cfg
        if isinstance(t, (int, float)):
            return float(c.gain) if c.window_start <= t < c.window_end else 1.0
        ts = np.asarray(t, dtype=float)
        g = np.where((ts >= c.window_start) & (ts < c.window_end), c.gain, 1.0)
        return float(g) if g.ndim == 0 else g

    def sample(self, k: int) -> np.ndarray:
        """w_k (4,) = envelope(k Ts) c_k. RT-safe within a prepared block; a new block (every
        ``_BLOCK`` samples) costs one block's generation."""
        if not self.cfg.enabled:
            return self._zero.copy()
        return self.envelope(k * self.Ts) * self._block(k // _BLOCK)[k % _BLOCK]

    def samples(self, k0: int, n: int) -> np.ndarray:
        """w_k0..w_{k0+n-1} as a new (n, 4) array: the values of :meth:`sample` (the same products,
        elementwise), for a consumer that takes many at once. Not RT-safe (allocates)."""
        out = np.zeros((max(n, 0), 4))
        if not self.cfg.enabled or n <= 0:
            return out
        for b in range(k0 // _BLOCK, (k0 + n - 1) // _BLOCK + 1):
            lo, hi = max(k0, b * _BLOCK), min(k0 + n, (b + 1) * _BLOCK)
            out[lo - k0:hi - k0] = self._block(b)[lo - b * _BLOCK:hi - b * _BLOCK]
        return np.asarray(self.envelope(np.arange(k0, k0 + n) * self.Ts))[:, None] * out

    def all(self, n: int) -> np.ndarray:
        """w_0..w_{n-1} as an (n, 4) array (from a fresh run of the sequence; offline)."""
        return DisturbanceGenerator(self.cfg, self.Ts, self.seed, self.shaping).samples(0, n)
