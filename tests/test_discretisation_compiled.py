"""The compiled SDC discretisation (issue 12): :meth:`Robot.sdc_discrete_into` as the compiled
model terms plus one compiled kernel (:func:`rtctrl.model.discretisation.sdc_zoh_into`, which
forms F, H with :func:`~rtctrl.model.discretisation.sdc_blocks` and does the structured ZOH).

Checked against: the Python code it replaced (the model's ``_blocks`` and ``zoh_into`` of
:data:`BASELINE`, read from git) bitwise; the kernel interpreted, bitwise; scipy's expm of the
block matrix (independent route) where the scaling-and-squaring steps s > 0; the exact limit F = 0.
No timing is asserted here.
"""
from __future__ import annotations

import dataclasses
import pickle
import sys

import numpy as np
import pytest

from baseline_source import baseline_module
from rtctrl import config
from rtctrl.errors import ModelError
from rtctrl.model import Robot
from rtctrl.model.discretisation import compiled_zoh, sdc_blocks, sdc_zoh_into, zoh_expm
from rtctrl.model.dynamics import terms_kernel

#: the revision before the compiled discretisation: its Python ``_blocks`` + ``zoh_into`` is the oracle
BASELINE = "fc90e2c"


@pytest.fixture(scope="module")
def baseline_robot() -> type:
    """:data:`BASELINE`'s ``Robot`` class (its robot.py and discretisation.py from git, on this
    tree's model terms, which the issue leaves as they are)."""
    old_disc = baseline_module(BASELINE, "rtctrl/model/discretisation.py", "baseline_discretisation")
    here = sys.modules["rtctrl.model.discretisation"]
    sys.modules["rtctrl.model.discretisation"] = old_disc        # what the old robot.py imports
    try:
        return baseline_module(BASELINE, "rtctrl/model/robot.py", "baseline_robot").Robot
    finally:
        sys.modules["rtctrl.model.discretisation"] = here


def _terms(rng: np.random.Generator, scale: float) -> tuple:
    """Model terms (status 0, M, D, G) of a well-conditioned synthetic model: M SPD (eigenvalues
    0.5..5), D SPD times ``scale`` (so F = -M^{-1} D stable, ||F|| ~ scale), G random."""
    q, _ = np.linalg.qr(rng.normal(size=(2, 2)))
    M = q @ np.diag(rng.uniform(0.5, 5.0, 2)) @ q.T
    q, _ = np.linalg.qr(rng.normal(size=(2, 2)))
    D = q @ np.diag(rng.uniform(0.1, 1.0, 2)) @ q.T * scale
    return tuple(float(v) for v in (0.0, M[0, 0], M[0, 1], M[1, 1], D[0, 0], D[0, 1], D[1, 0], D[1, 1],
                                    *rng.normal(size=8)))


def _steps(terms: tuple, T: float) -> int:
    """The kernel's scaling-and-squaring steps s at these terms and period (its own rule)."""
    f = sdc_blocks(terms)
    nrm, s = T * max(abs(f[0]) + abs(f[1]), abs(f[2]) + abs(f[3])), 0
    while nrm > 0.5:
        nrm, s = nrm * 0.5, s + 1
    return s


def _old_zoh(old: object, terms: tuple, T: float) -> tuple[np.ndarray, np.ndarray]:
    """The baseline's ``sdc_discrete_into`` on given model terms (its ``terms`` replaced)."""
    old.terms = lambda *state: terms[1:8] + (terms[8:],)     # type: ignore[attr-defined]
    A, B = np.full((4, 4), np.nan), np.full((4, 4), np.nan)
    old.sdc_discrete_into(np.zeros(4), T, A, B)               # type: ignore[attr-defined]
    return A, B


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.tolist() == b.tolist()


def test_robot_equals_the_baseline_code_bitwise(baseline_robot):
    """sdc_discrete_into, sdc_discrete and sdc_continuous against the Python code they replaced, on
    random states and periods (1e-4 s to 20 s: s = 0 and s > 0), with and without Coulomb
    friction, near zero velocity too: the same floats."""
    rng = np.random.default_rng(21)
    steps = set()
    for f_c in (0.0, 0.02):
        params = dataclasses.replace(config.default().robot, f_c=f_c)
        new, old = Robot(params), baseline_robot(params)
        for trial in range(200):
            x = np.r_[rng.uniform(-0.06, 0.06, 2), rng.uniform(-2.0, 2.0, 2) if trial % 10 else [1e-9, -1e-9]]
            T = float(10.0 ** rng.uniform(-4.0, 1.3))
            A, B, A_old, B_old = (np.full((4, 4), np.nan) for _ in range(4))
            new.sdc_discrete_into(x, T, A, B)
            old.sdc_discrete_into(x, T, A_old, B_old)
            assert _same(A, A_old) and _same(B, B_old), (f_c, trial)
            assert all(_same(a, b) for a, b in zip(new.sdc_discrete(x, T), (A, B)))
            assert all(_same(a, b) for a, b in zip(new.sdc_continuous(x), old.sdc_continuous(x)))
            steps.add(_steps(new._raw_terms(x), T))
    assert 0 in steps and max(steps) >= 4                     # both regimes were exercised


def test_kernel_compiled_equals_interpreted_and_baseline_bitwise(baseline_robot):
    """The compiled kernel, the same source interpreted and the baseline's Python on synthetic
    terms over a wide range of ||F T|| (F ~ 0 to ||F T|| ~ 1e3, s up to ~11), random periods,
    and F = 0 exactly (D = 0) and F ~ 1e-30: the same floats."""
    kernel = compiled_zoh()
    old = baseline_robot()
    rng = np.random.default_rng(22)
    steps = set()
    for trial in range(600):
        terms = _terms(rng, float(10.0 ** rng.uniform(-3.0, 3.0)))
        if trial % 50 == 0:
            terms = terms[:4] + (0.0,) * 4 + terms[8:]            # F = 0
        elif trial % 50 == 1:
            terms = terms[:4] + tuple(1e-30 * v for v in terms[4:8]) + terms[8:]
        T = float(10.0 ** rng.uniform(-4.0, 0.0))
        A, B, A_py, B_py = (np.full((4, 4), np.nan) for _ in range(4))
        kernel(terms, T, A, B)
        sdc_zoh_into(terms, T, A_py, B_py)
        A_old, B_old = _old_zoh(old, terms, T)
        assert _same(A, A_py) and _same(B, B_py), trial
        assert _same(A, A_old) and _same(B, B_old), trial
        steps.add(_steps(terms, T))
    assert 0 in steps and max(steps) >= 8


def test_kernel_equals_expm_with_scaling_and_squaring():
    """Independent route: scipy.linalg.expm of the 8x8 block matrix [[A_c, B_c], [0, 0]] T, on
    the synthetic terms with s > 0 (||F T|| from 1/2 to ~1e3), to 1e-13 of the largest entry."""
    kernel = compiled_zoh()
    rng = np.random.default_rng(23)
    checked = 0
    while checked < 200:
        terms = _terms(rng, float(10.0 ** rng.uniform(0.0, 3.0)))
        T = float(10.0 ** rng.uniform(-2.0, 0.0))
        if _steps(terms, T) == 0:
            continue
        fh = sdc_blocks(terms)
        A_c, B_c = np.zeros((4, 4)), np.zeros((4, 4))
        A_c[0, 2] = A_c[1, 3] = 1.0
        A_c[2:, 2:] = np.reshape(fh[:4], (2, 2))
        B_c[2:] = np.reshape(fh[4:], (2, 4))
        A, B = np.empty((4, 4)), np.empty((4, 4))
        kernel(terms, T, A, B)
        Ae, Be = zoh_expm(A_c, B_c, T)
        assert np.abs(A - Ae).max() <= 1e-13 * np.abs(Ae).max()
        assert np.abs(B - Be).max() <= 1e-13 * np.abs(Be).max()
        checked += 1


def test_f_zero_is_exact():
    """F = 0 (D = 0): A = [[I, T I], [0, I]], B = [[T^2/2 H], [T H]] with H = M^{-1} G^T, exactly."""
    terms = _terms(np.random.default_rng(24), 1.0)
    terms = terms[:4] + (0.0,) * 4 + terms[8:]
    T = 0.01
    A, B = np.empty((4, 4)), np.empty((4, 4))
    compiled_zoh()(terms, T, A, B)
    H = np.reshape(sdc_blocks(terms)[4:], (2, 4))
    assert _same(A, np.block([[np.eye(2), T * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]]))
    assert _same(B, np.vstack([T * T / 2 * H, T * H]))


def test_unreachable_pose_raises_and_leaves_the_outputs():
    """An out-of-reach pose raises the model's error (as :meth:`terms` does) before any write; a
    state of the wrong length raises ModelError naming it."""
    robot = Robot()
    A, B = np.full((4, 4), 7.0), np.full((4, 4), 7.0)
    far = np.array([1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ModelError) as direct:
        robot.terms(1.0, 0.0, 0.0, 0.0)
    for call in (lambda: robot.sdc_discrete_into(far, 0.002, A, B), lambda: robot.sdc_continuous(far)):
        with pytest.raises(ModelError) as raised:
            call()
        assert type(raised.value) is type(direct.value) and str(raised.value) == str(direct.value)
    assert (A == 7.0).all() and (B == 7.0).all()
    with pytest.raises(ModelError, match="4 elements"):
        robot.sdc_discrete_into(np.zeros(3), 0.002, A, B)


def test_pickled_robot_leaves_the_compiled_kernel_out():
    """A pickled model (sent to another process) carries no compiled ZOH kernel: the receiver runs
    the kernels' Python source (no numba there), with the same result."""
    robot = Robot()
    x, A, B = np.array([0.02, 0.01, 0.05, -0.03]), np.empty((4, 4)), np.empty((4, 4))
    robot.sdc_discrete_into(x, 0.002, A, B)
    assert robot._zoh is not None
    blob = pickle.dumps(robot)
    assert b"numba" not in blob
    copy = pickle.loads(blob)
    assert copy._zoh is None
    A2, B2 = np.empty((4, 4)), np.empty((4, 4))
    copy.sdc_discrete_into(x, 0.002, A2, B2)
    assert _same(A2, A) and _same(B2, B)
    assert copy._zoh is sdc_zoh_into and copy._terms is terms_kernel       # interpreted
