"""Disturbance generator: stationary variance, AR(1) correlation, envelope window, reproducibility."""
import dataclasses
import math

import numpy as np
import pytest

from rtctrl.model.disturbance import DisturbanceGenerator, mean_anisotropy
from rtctrl.model.settings import DisturbanceConfig


def _lag_corr(w, lag):
    return np.mean([np.corrcoef(w[:-lag, j], w[lag:, j])[0, 1] for j in range(w.shape[1])])


@pytest.mark.parametrize("alpha", [0.0, 0.9])
def test_unit_variance_and_ar1_correlation(alpha):
    cfg = DisturbanceConfig(alpha=alpha, alpha_a=(), gain=1.0)             # alpha on every channel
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
    cfg = DisturbanceConfig(alpha=0.7, alpha_a=(), gain=1.0)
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


# --------------------------------------------------------------------------- disturbance models
from rtctrl import config  # noqa: E402
from rtctrl.errors import ConfigError  # noqa: E402
from rtctrl.model.disturbance import (ShapingFilter, ar_coefficients, ar_mean_anisotropy,  # noqa: E402
                                      reference_power, shaping_filter)

#: sha256 of DisturbanceGenerator(DisturbanceConfig(alpha_a=()), 0.002).all(10_000).tobytes(), computed with the
#: implementation before the disturbance models (commit 1d80d35), whose default was white (alpha 0 on
#: every channel): the same configuration gives the same sequence.
DEFAULT_SHA256 = "e1e31b59d9b32b2f3894001622c296a6a910601b607a07f3777c733d0e5ab286"

#: A coupled 2-state statespace filter (row-major) for the tests: lightly damped, mixes the channels.
SS = dict(ss_A=(0.9, 0.2, -0.2, 0.9), ss_B=(1.0, 0.5, 0.0, 0.0, 0.0, 1.0, 0.3, 0.0),
          ss_C=(1.0, 0.0, 0.0, 1.0, 0.5, 0.5, 0.0, 0.2), ss_D=(0.3, 0, 0, 0, 0, 0.3, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0))


def _spectral_mean_anisotropy(g: ShapingFilter, n: int = 1 << 16) -> tuple[float, float]:
    """(mean anisotropy, ||G||_2^2) by the spectral formula, numerically integrated (independent of the
    Riccati route): A = -(1/4 pi) int ln det(m S(w) / ||G||^2) dw, ||G||^2 = (1/2 pi) int tr S(w) dw,
    S = G G^*, G(e^{iw}) = C (e^{iw} I - A)^{-1} B + D from the eigen-decomposition of A; the periodic
    trapezoid rule on n points (spectrally accurate for these smooth integrands)."""
    w = 2 * np.pi * np.arange(n) / n
    z = np.exp(1j * w)
    A, B, C, D = g.arrays()
    m = D.shape[0]
    if A.shape[0]:
        lam, V = np.linalg.eig(A)
        CV, VB = C @ V, np.linalg.solve(V, B)
        G = np.einsum("ij,fj,jk->fik", CV, 1.0 / (z[:, None] - lam[None, :]), VB) + D
    else:
        G = np.broadcast_to(D.astype(complex), (n, m, m))
    S = G @ np.conj(np.swapaxes(G, 1, 2))
    power = float(np.mean(np.trace(S, axis1=1, axis2=2).real))
    _, logdet = np.linalg.slogdet(m * S / power)
    return float(-0.5 * np.mean(logdet.real)), power


def _models():
    """(label, DisturbanceConfig) of every shipped model except the worst case."""
    return [
        ("white", DisturbanceConfig(model="white", alpha=0.9)),                 # alpha not used
        ("white_sigma", DisturbanceConfig(model="white", sigma_w=(1.0, 2.0, 0.5, 1.0))),
        ("ar_shared", DisturbanceConfig(alpha=0.9, alpha_a=())),
        ("ar_mixed", DisturbanceConfig(alpha_a=(0.95, 0.5), alpha_y=(0.0, -0.3), sigma_w=(1.0, 2.0, 0.5, 1.0))),
        ("statespace", DisturbanceConfig(model="statespace", **SS)),
    ]


def test_default_sequence_is_bit_identical_to_before():
    import hashlib

    w = DisturbanceGenerator(DisturbanceConfig(alpha_a=()), 0.002).all(10_000)     # the white default of then
    assert hashlib.sha256(w.tobytes()).hexdigest() == DEFAULT_SHA256


def test_ar_per_channel_against_direct_recursion_and_statistics():
    cfg = DisturbanceConfig(alpha_a=(0.95, 0.5), alpha_y=(0.0, -0.3), sigma_w=(1.0, 2.0, 0.5, 1.0), gain=1.0)
    alpha, sigma = ar_coefficients(cfg), np.array(cfg.sigma_w)
    assert alpha.tolist() == [0.95, 0.5, 0.0, -0.3]
    n = 10_000
    w = DisturbanceGenerator(cfg, 0.002, seed=5).all(n)
    eps = np.random.default_rng(5).standard_normal((n, 4))
    c = np.empty((n, 4))
    c[0] = eps[0]
    for k in range(1, n):
        c[k] = alpha * c[k - 1] + np.sqrt(1 - alpha ** 2) * eps[k]
    assert np.allclose(w, sigma * c, rtol=0, atol=1e-12)
    long = DisturbanceGenerator(cfg, 0.002, seed=6).all(200_000)
    assert np.allclose(long.var(axis=0) / sigma ** 2, 1.0, atol=0.06)
    for j in range(4):
        assert np.corrcoef(long[:-1, j], long[1:, j])[0, 1] == pytest.approx(alpha[j], abs=0.01)
    # the acceleration and measurement channels are coloured separately: only alpha_y colours w_y
    only_a = DisturbanceConfig(alpha_a=(0.9, 0.9), gain=1.0)
    wa = DisturbanceGenerator(only_a, 0.002, seed=1).all(100_000)
    assert _lag_corr(wa[:, :2], 1) == pytest.approx(0.9, abs=0.01)
    assert abs(_lag_corr(wa[:, 2:], 1)) < 0.01


def test_white_model_ignores_alpha_and_keeps_sigma_per_channel():
    cfg = DisturbanceConfig(model="white", alpha=0.9, sigma_w=(1.0, 2.0, 0.5, 1.0), gain=1.0)
    w = DisturbanceGenerator(cfg, 0.002, seed=4).all(200_000)
    assert np.allclose(w.var(axis=0), np.array(cfg.sigma_w) ** 2, rtol=0.02)
    assert abs(_lag_corr(w, 1)) < 0.01
    ref = np.random.default_rng(4).standard_normal((200_000, 4))
    assert np.array_equal(w, ref * np.array(cfg.sigma_w))


def test_statespace_sequence_against_dlsim_and_its_power():
    import scipy.signal

    cfg = DisturbanceConfig(model="statespace", gain=1.0, **SS)
    gen = DisturbanceGenerator(cfg, 0.002, seed=8)
    g = gen.shaping
    assert g.power() == pytest.approx(reference_power(cfg), rel=1e-12) == 4.0
    n = 9000                                                  # spans three blocks
    w = gen.all(n)
    # independent route: scipy's dlsim of the normalised filter from the same noise and start state
    rng = np.random.default_rng(8)
    eps = [rng.standard_normal((4096, 4))]
    x0 = gen._x0_factor @ rng.standard_normal(g.n)
    eps += [rng.standard_normal((4096, 4)) for _ in range(2)]
    _, c, _ = scipy.signal.dlsim((g.A, g.B, g.C, g.D, 1.0), np.vstack(eps)[:n], x0=x0)
    assert np.allclose(w, c, rtol=0, atol=1e-10)
    long = DisturbanceGenerator(cfg, 0.002, seed=9).all(300_000)
    assert np.sum(long.var(axis=0)) == pytest.approx(4.0, rel=0.03)     # the white model's power


@pytest.mark.parametrize("overrides, key, words", [
    (["disturbance.ss_A=[0.5, 0, 0]"], "disturbance.ss_A", "n x n"),
    (["disturbance.ss_A=[0.5]", "disturbance.ss_B=[1, 0, 0]", "disturbance.ss_C=[1, 0, 0, 0]"],
     "disturbance.ss_B", "1 x 4"),
    (["disturbance.ss_A=[0.5]", "disturbance.ss_B=[1, 0, 0, 0]", "disturbance.ss_C=[1, 0, 0]"],
     "disturbance.ss_C", "4 x 1"),
    (["disturbance.ss_A=[0.5]", "disturbance.ss_B=[1, 0, 0, 0]", "disturbance.ss_C=[1, 0, 0, 0]",
      "disturbance.ss_D=[1]"], "disturbance.ss_D", "4 x 4"),
    (["disturbance.model=worst_case:mpc"], "disturbance.model", "KIND"),
    (["disturbance.model=pink"], "disturbance.model", "one of"),
    (["disturbance.alpha_a=[0.5]"], "disturbance.alpha_a", "2 elements"),
    (["disturbance.sigma_w=[1, 1]"], "disturbance.sigma_w", "4 elements"),
])
def test_config_errors_name_the_key(overrides, key, words):
    extra = [] if any("model" in o for o in overrides) or "alpha" in overrides[0] or "sigma" in overrides[0] \
        else ["disturbance.model=statespace"]
    with pytest.raises(ConfigError) as err:
        config.load(None, extra + overrides)
    assert err.value.key == key and words in err.value.reason


def test_unstable_statespace_filter_is_refused_naming_the_key():
    cfg = DisturbanceConfig(model="statespace", ss_A=(1.01,), ss_B=(1.0, 0, 0, 0), ss_C=(1.0, 0, 0, 0),
                            ss_D=tuple(np.eye(4).ravel()))
    with pytest.raises(ConfigError) as err:
        DisturbanceGenerator(cfg, 0.002)
    assert err.value.key == "disturbance.ss_A" and "stable" in err.value.reason


@pytest.mark.parametrize("label, cfg", _models(), ids=[m[0] for m in _models()])
def test_mean_anisotropy_two_routes_and_power(label, cfg):
    """Each model's normalised filter: the spectral formula (numerical integral) against the Riccati
    (Kalman DARE) route of rtctrl.aniso.norms, the AR closed form where there is one, and its power."""
    from rtctrl.aniso.norms import mean_anisotropy as riccati_route

    g = shaping_filter(cfg)
    spectral, power = _spectral_mean_anisotropy(g)
    riccati = riccati_route(*g.arrays())
    assert power == pytest.approx(reference_power(cfg), rel=1e-9)
    assert riccati == pytest.approx(spectral, rel=1e-6, abs=1e-9)
    if cfg.base_model in ("ar", "white"):
        closed = ar_mean_anisotropy(ar_coefficients(cfg), np.array(cfg.sigma_w))
        assert closed == pytest.approx(riccati, rel=1e-9, abs=1e-12)
    if label == "white":
        assert riccati == pytest.approx(0.0, abs=1e-12)
    else:
        assert riccati > 0.05                      # coloured or unequal channels: anisotropic


@pytest.fixture(scope="module")
def worst_case_setup():
    from rtctrl import assembly
    from rtctrl.aniso.synthesis import output_feedback_closed_loop

    cfg = config.load(None, ["disturbance.model=worst_case:ha", "design.a=0.5"])   # its level: a number
    design = assembly.load_design(cfg)
    of = design.output_feedback["ha"]
    F = output_feedback_closed_loop(design.plant, of.A_c, of.B_c, of.C_c, of.D_c)
    return cfg, design, F, assembly.disturbance_filter(cfg, design)


def test_worst_case_has_mean_anisotropy_a_and_attains_the_norm(worst_case_setup):
    from rtctrl.aniso.norms import aniso_norm, freqresp, h2_norm, mean_anisotropy as riccati_route, worst_case_filter
    from rtctrl.aniso.statespace import StateSpace

    cfg, _, F, g = worst_case_setup
    a = cfg.design.a
    spectral, power = _spectral_mean_anisotropy(g, 1 << 17)
    assert power == pytest.approx(4.0, rel=1e-9)                       # the white model's power
    assert riccati_route(*g.arrays()) == pytest.approx(a, rel=1e-8)
    assert spectral == pytest.approx(a, rel=1e-5)
    # the worst case attains the a-anisotropic norm: ||F G|| / ||G|| = |||F|||_a (> the white ratio)
    A, B, C, D = g.arrays()
    FG = StateSpace(np.block([[F.A, F.B @ C], [np.zeros((g.n, F.n)), A]]), np.vstack([F.B @ D, B]),
                    np.hstack([F.C, F.D @ C]), F.D @ D)
    norm_a, q = aniso_norm(F, a)
    assert h2_norm(FG) / math.sqrt(power) == pytest.approx(norm_a, rel=1e-7)
    assert norm_a > h2_norm(F) / 2 * 1.01
    # frequency domain: G G^* = (I - q F^* F)^{-1}, checked as G^* (I - q F^* F) G = I. The Riccati
    # solution is accepted at relative residual 1e-8 and the closed loop's slow poles (|1 - lambda| ~ 0.02)
    # amplify that near w = 0 (measured: 2e-6 at w = 0.01, 1e-9 at 0.3, 3e-13 at 2).
    raw, q2 = worst_case_filter(F, a)
    assert q2 == pytest.approx(q, rel=1e-12)
    for w, tol in ((0.01, 1e-5), (0.3, 1e-8), (2.0, 1e-11)):
        Gw, Fw = freqresp(raw, w)[0], freqresp(F, w)[0]
        M = np.eye(4) - q * Fw.conj().T @ Fw
        assert np.abs(Gw.conj().T @ M @ Gw - np.eye(4)).max() < tol, w


def test_worst_case_generator_through_the_assembly(worst_case_setup):
    from rtctrl import assembly

    cfg, design, _, g = worst_case_setup
    gen = assembly.disturbance_generator(dataclasses.replace(
        cfg, disturbance=dataclasses.replace(cfg.disturbance, gain=1.0)), 0.002, design)
    assert np.array_equal(gen.shaping.A, g.A)
    w = gen.all(100_000)
    assert np.sum(w.var(axis=0)) == pytest.approx(4.0, rel=0.05)
    with pytest.raises(ConfigError) as err:
        DisturbanceGenerator(cfg.disturbance, 0.002)                # the worst case needs the closed loop
    assert err.value.key == "disturbance.model"
