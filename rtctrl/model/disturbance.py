"""Disturbance signal w_k = [w_a (2); w_y (2)] with an amplitude increase (spec robot.md §3.9, paper Fig. 7).

    c_0 ~ N(0, I),  c_k = alpha c_{k-1} + sqrt(1 - alpha^2) eps_k,  eps_k ~ N(0, I_4),
    w_k = g(k Ts) c_k,   g(t) = gain on [window_start, window_end), 1 elsewhere.

c is stationary with unit variance and lag-1 correlation alpha (alpha = 0:
white). The sequence depends only on the seed: samples are generated in
order, in blocks, whatever the order of the calls. With
``disturbance.enabled = false`` every sample is zero.
"""
from __future__ import annotations

from collections import deque

import numpy as np
import scipy.signal

from rtctrl.model.settings import DisturbanceConfig

_BLOCK = 4096
#: Blocks kept (the newest): 16 x 4096 samples = 131 s at 2 ms.
_KEEP_BLOCKS = 16


def mean_anisotropy(alpha: float, m_w: int = 4) -> float:
    """Mean anisotropy of the stationary part: A = -(m_w / 2) ln(1 - alpha^2) (0 for white noise).

    From A = -(1/4 pi) int ln det(m_w S(w) / ||G||_2^2) dw with the AR(1)
    spectrum S = (1 - alpha^2) / |1 - alpha e^{-iw}|^2 I (Kolmogorov-Szego:
    the integral of ln S is 2 pi ln of the one-step prediction variance 1 - alpha^2).
    """
    return -0.5 * m_w * float(np.log1p(-alpha * alpha))


class DisturbanceGenerator:
    """Reproducible disturbance samples w_k (4,) for k = 0, 1, ... at period Ts (s).

    Samples are made in blocks of :data:`_BLOCK`, always in order from the seed, and only
    the last :data:`_KEEP_BLOCKS` blocks are kept: memory and the cost of a sample stay
    bounded however long a run is. Asking again for a sample older than that regenerates
    the sequence from its start (offline use only; the plant asks in order).
    """

    def __init__(self, cfg: DisturbanceConfig | None = None, Ts: float = 0.002, seed: int | None = None) -> None:
        self.cfg = cfg if cfg is not None else DisturbanceConfig()
        self.Ts = float(Ts)
        self.seed = int(self.cfg.seed if seed is None else seed)
        self._zero = np.zeros(4)
        self._restart()

    def _restart(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._blocks: deque[np.ndarray] = deque()
        self._first = 0                 # index of the oldest kept block
        self._next = 0                  # index of the next block to generate

    def _generate(self) -> np.ndarray:
        """The next block of c (``_BLOCK``, 4), continuing the AR(1) recursion."""
        a = self.cfg.alpha
        eps = self._rng.standard_normal((_BLOCK, 4))
        if self._next == 0:
            first, rest = eps[0:1], eps[1:]                 # stationary start c_0 ~ N(0, I)
            zi = (a * first[0])[None, :]
        else:
            first, rest = eps[0:0], eps
            zi = (a * self._blocks[-1][-1])[None, :]
        block, _ = scipy.signal.lfilter([np.sqrt(1.0 - a * a)], [1.0, -a], rest, axis=0, zi=zi)
        self._next += 1
        return np.concatenate([first, block])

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

    def all(self, n: int) -> np.ndarray:
        """w_0..w_{n-1} as an (n, 4) array (from a fresh run of the sequence; offline)."""
        out = np.zeros((n, 4))
        if not self.cfg.enabled or n <= 0:
            return out
        fresh = DisturbanceGenerator(self.cfg, self.Ts, self.seed)
        for b in range((n - 1) // _BLOCK + 1):
            lo = b * _BLOCK
            hi = min(n, lo + _BLOCK)
            out[lo:hi] = fresh._block(b)[: hi - lo]
        return np.asarray(self.envelope(np.arange(n) * self.Ts))[:, None] * out
