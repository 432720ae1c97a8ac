"""Disturbance generator: stationary variance, AR(1) correlation, envelope window, reproducibility."""
import dataclasses

import numpy as np
import pytest

from rtctrl.model.disturbance import DisturbanceGenerator, mean_anisotropy
from rtctrl.model.settings import DisturbanceConfig


def _lag_corr(w, lag):
    return np.mean([np.corrcoef(w[:-lag, j], w[lag:, j])[0, 1] for j in range(w.shape[1])])


@pytest.mark.parametrize("alpha", [0.0, 0.9])
def test_unit_variance_and_ar1_correlation(alpha):
    cfg = DisturbanceConfig(alpha=alpha, gain=1.0)
    w = DisturbanceGenerator(cfg, 0.002, seed=11).all(200_000)
    # std of the sample variance ~ sqrt(2 (1 + a^2) / (1 - a^2) / n): 0.003 (white), 0.01 (a = 0.9)
    assert np.allclose(w.var(axis=0), 1.0, atol=0.05)
    assert np.allclose(w.mean(axis=0), 0.0, atol=0.05)
    assert _lag_corr(w, 1) == pytest.approx(alpha, abs=0.01)
    assert _lag_corr(w, 2) == pytest.approx(alpha ** 2, abs=0.015)
    # channels uncorrelated with each other
    c = np.corrcoef(w.T)
    assert np.abs(c - np.eye(4)).max() < 0.02


def test_recursion_against_direct_construction():
    cfg = DisturbanceConfig(alpha=0.7, gain=1.0)
    n = 10_000                                           # several internal blocks
    w = DisturbanceGenerator(cfg, 0.002, seed=5).all(n)
    eps = np.random.default_rng(5).standard_normal((n, 4))
    c = np.empty((n, 4))
    c[0] = eps[0]
    for k in range(1, n):
        c[k] = 0.7 * c[k - 1] + np.sqrt(1 - 0.49) * eps[k]
    assert np.allclose(w, c, rtol=0, atol=1e-12)


def test_envelope_window():
    cfg = DisturbanceConfig(window_start=4.0, window_end=5.0, gain=5.0)
    Ts = 0.5
    g = DisturbanceGenerator(cfg, Ts, seed=3)
    calm = DisturbanceGenerator(DisturbanceConfig(gain=1.0), Ts, seed=3)
    assert [g.envelope(t) for t in (3.99, 4.0, 4.5, 4.99, 5.0)] == [1.0, 5.0, 5.0, 5.0, 1.0]
    assert np.array_equal(g.envelope(np.array([3.0, 4.0, 5.0])), [1.0, 5.0, 1.0])
    ratio = g.all(14)[:, 0] / calm.all(14)[:, 0]
    assert np.allclose(ratio, [1.0] * 8 + [5.0] * 2 + [1.0] * 4)


def test_reproducible_and_order_independent():
    cfg = DisturbanceConfig(alpha=0.5)
    a = DisturbanceGenerator(cfg, 0.002, seed=42)
    b = DisturbanceGenerator(cfg, 0.002, seed=42)
    late = b.sample(9000)                     # out of order first
    ref = a.all(9001)
    assert np.array_equal(late, ref[9000])
    assert np.array_equal(np.array([b.sample(k) for k in range(100)]), ref[:100])
    other = DisturbanceGenerator(cfg, 0.002, seed=43).all(100)
    assert not np.allclose(other, ref[:100])
    assert np.array_equal(DisturbanceGenerator(cfg, 0.002).all(10), DisturbanceGenerator(cfg, 0.002).all(10))


def test_disabled_gives_zeros():
    g = DisturbanceGenerator(DisturbanceConfig(enabled=False), 0.002)
    assert not g.sample(3).any() and not g.all(50).any()


def test_mean_anisotropy_from_prediction_error():
    assert mean_anisotropy(0.0) == 0.0
    assert mean_anisotropy(0.9) == pytest.approx(3.32, abs=0.005)          # spec §3.9
    # independent route: one-step prediction error variance of the generated signal (Kolmogorov-Szego)
    w = DisturbanceGenerator(DisturbanceConfig(alpha=0.9, gain=1.0), 0.002, seed=2).all(200_000)
    coef = np.sum(w[1:] * w[:-1], axis=0) / np.sum(w[:-1] ** 2, axis=0)
    resid_var = np.var(w[1:] - coef * w[:-1], axis=0)
    estimate = -0.5 * np.sum(np.log(resid_var / w.var(axis=0)))
    assert estimate == pytest.approx(mean_anisotropy(0.9), abs=0.05)


def test_memory_and_start_up_stay_bounded_however_long_the_run():
    """A week's prepare() is instant, a long run keeps only the newest blocks, and the
    samples are still the one sequence of the seed (the same as all(), in any order)."""
    from rtctrl.model import disturbance as dmod

    cfg = dataclasses.replace(DisturbanceConfig(), enabled=True, alpha=0.6)
    gen = DisturbanceGenerator(cfg, 0.002, seed=9)
    gen.prepare(7 * 86400 * 500)                              # a week at 500 Hz
    assert len(gen._blocks) <= dmod._KEEP_BLOCKS
    n = 40 * dmod._BLOCK
    ref = DisturbanceGenerator(cfg, 0.002, seed=9).all(n)
    for k in range(0, n, 97):
        assert np.array_equal(gen.sample(k), ref[k])
    assert len(gen._blocks) <= dmod._KEEP_BLOCKS
    assert np.array_equal(gen.sample(3), ref[3])                # an old sample: regenerated from the seed
