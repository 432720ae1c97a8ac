"""The compiled single-pose kinematics (issue 12): :meth:`Kinematics.fk` (``fk_kernel``) and
:meth:`Kinematics.tool_velocity` (``tool_velocity_kernel`` with ``leg_kernel``).

Each kernel is checked three ways: compiled against the same function interpreted (bitwise),
against the Python methods it replaced (``Kinematics.fk``, ``Kinematics.tool_velocity`` of
:data:`BASELINE`, read from git: bitwise), and against independent routes (IK round trip and loop
closure, the least-squares optimality of FK on noisy angles, G v = theta_dot and the normal
equations / an SVD least-squares solve for the tool velocity). No timing is asserted here.
"""
from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from baseline_source import baseline_module
from rtctrl.errors import ModelError, SingularPoseError, UnreachablePoseError
from rtctrl.jit import compiled
from rtctrl.model.dynamics import Dynamics
from rtctrl.model.kinematics import Kinematics, fk_kernel, leg_kernel, tool_velocity_kernel


#: the revision before the compiled kinematics: its Python ``Kinematics.fk`` / ``tool_velocity`` are the oracle
BASELINE = "fc90e2c"


@pytest.fixture(scope="module")
def old():
    """:data:`BASELINE`'s ``Kinematics`` (its kinematics.py from git), the methods the kernels replaced."""
    return baseline_module(BASELINE, "rtctrl/model/kinematics.py", "baseline_kinematics").Kinematics()


@pytest.fixture(scope="module")
def kin() -> Dynamics:
    return Dynamics()          # the model the controllers use (a Kinematics with the dynamics' arrays)


def _poses(n: int, seed: int, half: float = 0.1) -> np.ndarray:
    """n random poses (n, 2) m in the workspace square |x|, |y| <= half."""
    return np.random.default_rng(seed).uniform(-half, half, size=(n, 2))


def _elbows(kin: Kinematics, theta: np.ndarray) -> np.ndarray:
    """B_i = A_i + l1 e(theta_i) (4, 2) m, numpy (independent of the kernels)."""
    return kin.anchors + kin.l1 * np.stack([np.cos(theta), np.sin(theta)], axis=-1)


# ---------------------------------------------------------------------- FK
def test_fk_is_the_old_fk_and_the_interpreted_kernel_bitwise(kin, old):
    """Exact angles (the IK's) and noisy ones, 0-5 Gauss-Newton steps: the compiled kernel, the
    kernel interpreted and the old method give the same floats."""
    rng = np.random.default_rng(11)
    legs, k = kin._kernel_legs, kin._kernel_k
    kin.fk(kin.ik(np.zeros(2)))                     # compiles (or loads) the kernel
    compiled_fk = kin._fk
    assert compiled_fk is not None and compiled_fk.py_func.__code__ is fk_kernel.__code__
    for trial, p in enumerate(_poses(2000, seed=12)):
        theta = kin.ik(p) + (rng.normal(0.0, 1e-3, 4) if trial % 2 else 0.0)
        iterations = trial % 6
        want = old.fk(theta, iterations)
        assert kin.fk(theta, iterations).tolist() == want.tolist(), trial
        assert fk_kernel(theta, iterations, legs, k) == (0, want[0], want[1])
        assert compiled_fk(theta, iterations, legs, k) == (0, want[0], want[1])


def test_fk_of_ik_and_ik_of_fk_round_trip(kin):
    """Independent route: on in-workspace poses the elbows of fk(ik(p)) are l2 from it (loop
    closure), fk(ik(p)) = p and ik(fk(theta)) = theta (the batched numpy IK) to 1e-12."""
    pts = _poses(500, seed=13)
    thetas = kin.ik(pts)                             # batched numpy path
    est = np.array([kin.fk(th) for th in thetas])
    assert np.abs(est - pts).max() < 1e-12
    assert np.abs(kin.ik(est) - thetas).max() < 1e-12
    for th, q in zip(thetas, est):
        assert np.abs(np.linalg.norm(q - _elbows(kin, th), axis=1) - kin.l2).max() < 1e-12


@pytest.mark.parametrize("noise, iterations", [(1e-4, 3), (1e-2, 10)])
def test_fk_of_noisy_angles_is_the_least_squares_optimum(kin, noise, iterations):
    """Noisy angles (the elbow circles miss a common point): fk is a minimum of the sum of squared
    residuals |p - B_i| - l2 (numpy): its gradient is at rounding level and moving off it by 1e-7 m
    in any axis direction increases the sum."""
    rng = np.random.default_rng(14)
    for p in _poses(300, seed=15):
        theta = kin.ik(p) + rng.normal(0.0, noise, 4)
        q = kin.fk(theta, iterations)
        B = _elbows(kin, theta)

        def cost(x: np.ndarray) -> float:
            return float(np.sum((np.linalg.norm(x - B, axis=1) - kin.l2) ** 2))

        e = q - B
        d = np.linalg.norm(e, axis=1)
        assert np.abs(d - kin.l2).max() > 1e-7            # the noise left real residuals
        assert np.abs((e / d[:, None]).T @ (d - kin.l2)).max() < 1e-15
        for step in 1e-7 * np.array([[1, 0], [-1, 0], [0, 1], [0, -1]]):
            assert cost(q + step) > cost(q)


@pytest.mark.parametrize("theta", [[-math.pi / 2, -math.pi / 2, math.pi / 2, math.pi / 2],   # elbows on y = 0
                                   [math.pi, 0.0, 0.0, math.pi],                              # on x = 0
                                   [float("nan"), 0.0, 0.0, 0.0]])
def test_fk_with_the_elbows_on_one_line_raises_naming_the_angles(kin, old, theta):
    with pytest.raises(SingularPoseError) as before:
        old.fk(np.array(theta))
    with pytest.raises(SingularPoseError, match=r"fk: drive angles theta = \[.*\] rad put the elbows on one line") \
            as new:
        kin.fk(np.array(theta))
    assert str(new.value) == str(before.value)
    assert fk_kernel(np.array(theta), 3, kin._kernel_legs, kin._kernel_k)[0] == 1


def test_the_into_variants_write_views_and_take_lists(kin):
    """fk_into / tool_velocity_into into the halves of a state vector (as the controllers hold it),
    from arrays and from lists: the values of fk / tool_velocity; nothing written when they raise."""
    theta = kin.ik(np.array([0.03, -0.07]))
    rates = np.array([0.1, -0.2, 0.3, 0.05])
    x = np.full(4, 7.0)
    assert kin.fk_into(theta, x[:2]) is None
    assert x[:2].tolist() == kin.fk(theta).tolist() == kin.fk(theta.tolist()).tolist() and x[2:].tolist() == [7, 7]
    assert kin.tool_velocity_into(x[:2], rates, x[2:]) is None
    assert x[2:].tolist() == kin.tool_velocity(x[:2], rates.tolist()).tolist() and x[2] != 7.0
    y = np.full(2, 7.0)
    with pytest.raises(SingularPoseError):
        kin.fk_into([math.pi, 0.0, 0.0, math.pi], y)
    with pytest.raises(UnreachablePoseError):
        kin.tool_velocity_into(np.array([1.0, 0.0]), rates, y)
    assert y.tolist() == [7.0, 7.0]


def test_a_wrong_shape_is_named(kin):
    with pytest.raises(ModelError, match=r"fk: drive angles theta must have shape \(4,\), got \(3,\)"):
        kin.fk(np.zeros(3))
    with pytest.raises(ModelError, match=r"tool_velocity: drive rates theta_dot must have shape \(4,\), got \(4, 1\)"):
        kin.tool_velocity(np.zeros(2), np.zeros((4, 1)))


# ---------------------------------------------------------------------- tool velocity
def test_leg_kernel_is_legs_scalar_bitwise(kin):
    """Each leg of the compiled kernel and of the kernel interpreted is legs_scalar's leg."""
    legs, k = kin._kernel_legs, kin._kernel_k
    compiled_leg = compiled(leg_kernel, 0.0, 0.0, 0, legs, k)
    for px, py in _poses(500, seed=16):
        for i, want in enumerate(kin.legs_scalar(float(px), float(py))):
            assert leg_kernel(float(px), float(py), i, legs, k) == (0, *want)
            assert compiled_leg(float(px), float(py), i, legs, k) == (0, *want)


def _near_stretched_pose(kin: Kinematics, beta: float) -> np.ndarray:
    """A pose where leg 1's arms make the angle beta (|p - A_1|^2 = l1^2 + l2^2 + 2 l1 l2 cos beta),
    on the line from A_1 to the centre (the other legs comfortably in reach)."""
    r = math.sqrt(kin.l1 ** 2 + kin.l2 ** 2 + 2.0 * kin.l1 * kin.l2 * math.cos(beta))
    a1 = kin.anchors[0]
    return a1 - r * a1 / np.linalg.norm(a1)


def test_leg_kernel_statuses(kin):
    legs, k = kin._kernel_legs, kin._kernel_k
    singular = _near_stretched_pose(kin, 2e-4)                       # |sin beta| < sin_beta_min = 1e-3
    far = kin.anchors[0] - 0.56 * kin.anchors[0] / np.linalg.norm(kin.anchors[0])   # beyond l1 + l2 = 0.55 m
    assert leg_kernel(float(singular[0]), float(singular[1]), 0, legs, k)[0] == 2
    assert leg_kernel(float(far[0]), float(far[1]), 0, legs, k)[0] == 1
    assert leg_kernel(float(far[0]), float(far[1]), 2, legs, k)[0] == 0       # leg 3 reaches it


def test_tool_velocity_is_the_old_method_and_the_interpreted_kernel_bitwise(kin, old):
    rng = np.random.default_rng(17)
    legs, k = kin._kernel_legs, kin._kernel_k
    kin.tool_velocity(np.zeros(2), np.zeros(4))                      # compiles (or loads) the kernel
    compiled_tv = kin._tool_velocity
    assert compiled_tv is not None and compiled_tv.py_func.__code__ is tool_velocity_kernel.__code__
    for p in _poses(2000, seed=18):
        td = rng.normal(0.0, 1.0, 4)
        want = old.tool_velocity(p, td)
        assert kin.tool_velocity(p, td).tolist() == want.tolist()
        assert tool_velocity_kernel(float(p[0]), float(p[1]), td, legs, k) == (0, want[0], want[1])
        assert compiled_tv(float(p[0]), float(p[1]), td, legs, k) == (0, want[0], want[1])


def test_tool_velocity_inverts_the_drive_jacobian(kin):
    """Independent route: G from the batched numpy path; consistent rates theta_dot = G v give v back,
    inconsistent ones the least-squares solution (normal equations G^T (G v - theta_dot) = 0, and
    numpy's SVD solver)."""
    rng = np.random.default_rng(19)
    for p in _poses(300, seed=20):
        G = kin.drive_jacobian(p[None, :])[0]
        v = rng.uniform(-0.5, 0.5, 2)
        scale = np.abs(G).max()
        assert np.abs(kin.tool_velocity(p, G @ v) - v).max() < 1e-13
        td = G @ v + rng.normal(0.0, 0.5, 4)
        w = kin.tool_velocity(p, td)
        assert np.abs(G.T @ (G @ w - td)).max() < 1e-12 * scale * scale * np.abs(td).max()
        np.testing.assert_allclose(w, np.linalg.lstsq(G, td, rcond=None)[0], rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("where", ["singular", "out of reach"])
def test_tool_velocity_raises_the_detailed_error(kin, old, where):
    """A singular or unreachable pose: the same error as before (legs_scalar's detailed message)."""
    a1 = kin.anchors[0]
    p = _near_stretched_pose(kin, 2e-4) if where == "singular" else a1 - 0.56 * a1 / np.linalg.norm(a1)
    cls = SingularPoseError if where == "singular" else UnreachablePoseError
    with pytest.raises(cls) as before:
        old.tool_velocity(p, np.ones(4))
    with pytest.raises(cls, match=r"leg 1 .* pose p = ") as new:
        kin.tool_velocity(p, np.ones(4))
    assert str(new.value) == str(before.value)


def test_a_pickled_model_runs_its_kernels_python_source(kin):
    """numba pickles a dispatcher without its cache: the model is pickled without its kernels and
    runs their Python source on the other side (the telemetry sidecar's scene: no numba there),
    with the same results."""
    p = np.array([0.02, 0.05])
    theta = kin.ik(p)
    kin.fk(theta), kin.tool_velocity(p, np.ones(4))
    blob = pickle.dumps(kin)
    assert b"numba" not in blob
    copy = pickle.loads(blob)
    assert kin._fk is not None and copy._fk is None and copy._tool_velocity is None
    assert copy.fk(theta).tolist() == kin.fk(theta).tolist()
    assert copy._fk is fk_kernel                                  # the Python source, not compiled
    assert copy.tool_velocity(p, np.ones(4)).tolist() == kin.tool_velocity(p, np.ones(4)).tolist()
