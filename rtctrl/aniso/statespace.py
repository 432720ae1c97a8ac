"""Value types of the toolbox: a discrete-time LTI system and a generalised plant.

Both are frozen dataclasses holding read-only ``float64`` arrays whose shapes are
checked on construction; a wrong shape raises :class:`ShapeError` naming the
matrix and the expected shape. Nothing here depends on the robot.

Conventions (discrete time, sample index k)::

    StateSpace          x⁺ = A x + B w,          z = C x + D w
    GeneralizedPlant    x⁺ = A x + B_w w + B_u u
                        z  = C_z x + D_zw w + D_zu u      (performance output)
                        y  = C_y x + D_yw w               (measurement)
                        e  = C_e x + D_ew w + D_eu u      (output to estimate)

with n states, m_w disturbance inputs, m_u controls, p_z, p_y, p_e outputs.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from rtctrl.errors import DesignError


class ShapeError(DesignError, ValueError):
    """A matrix has the wrong shape (the message names it and the expected shape)."""


class UnstableSystemError(DesignError, ValueError):
    """A norm was asked of a system whose A is not Schur (spectral radius >= 1)."""


def as_matrix(name: str, value: object, shape: tuple[int | None, int | None]) -> np.ndarray:
    """``value`` as a read-only 2-D float64 array of ``shape`` (None = any size).

    A 1-D input is accepted only where one dimension is 1. Raises
    :class:`ShapeError` ``"B: expected shape (4, 2), got (4, 3)"``.
    """
    arr = np.array(value, dtype=float, copy=True)
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    if arr.ndim == 1:
        if shape[1] == 1:
            arr = arr.reshape(-1, 1)
        elif shape[0] == 1:
            arr = arr.reshape(1, -1)
    want = tuple("*" if s is None else s for s in shape)
    if arr.ndim != 2 or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        raise ShapeError(f"{name}: expected shape {_fmt(want)}, got {_fmt(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise ShapeError(f"{name}: contains NaN or inf")
    arr.setflags(write=False)
    return arr


def _fmt(shape: tuple) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ")"


def spectral_radius(A: np.ndarray) -> float:
    """max |eig(A)|; 0 for an empty matrix."""
    return float(np.max(np.abs(np.linalg.eigvals(A)))) if A.size else 0.0


def require_stable(A: np.ndarray, what: str = "system") -> float:
    """Return ρ(A); raise :class:`UnstableSystemError` unless ρ(A) < 1."""
    rho = spectral_radius(A)
    if not rho < 1.0:
        raise UnstableSystemError(f"{what} is not stable: spectral radius of A is {rho:.12g} >= 1")
    return rho


@dataclass(frozen=True, init=False)
class StateSpace:
    """Discrete-time LTI system ``x⁺ = A x + B w, z = C x + D w``.

    Shapes: A (n, n), B (n, m), C (p, n), D (p, m); D defaults to zeros (the
    attribute is always an array). ``dt`` is the sample period in seconds
    (information only; None = unspecified).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    dt: float | None = None

    def __init__(self, A: object, B: object, C: object, D: object | None = None, dt: float | None = None) -> None:
        # the dataclass's own __init__ with D optional: validated, read-only float arrays
        A_ = as_matrix("A", A, (None, None))
        n = A_.shape[0]
        if A_.shape[1] != n:
            raise ShapeError(f"A: expected a square matrix, got {_fmt(A_.shape)}")
        B_ = as_matrix("B", B, (n, None))
        C_ = as_matrix("C", C, (None, n))
        D_ = as_matrix("D", np.zeros((C_.shape[0], B_.shape[1])) if D is None else D, (C_.shape[0], B_.shape[1]))
        for name, val in (("A", A_), ("B", B_), ("C", C_), ("D", D_), ("dt", dt)):
            object.__setattr__(self, name, val)

    @property
    def n(self) -> int:
        """Number of states."""
        return self.A.shape[0]

    @property
    def m(self) -> int:
        """Number of inputs (disturbance channels)."""
        return self.B.shape[1]

    @property
    def p(self) -> int:
        """Number of outputs."""
        return self.C.shape[0]

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, C, D)."""
        return self.A, self.B, self.C, self.D


def as_system(A, B=None, C=None, D=None) -> StateSpace:
    """Accept either a :class:`StateSpace` or the four arrays; validate shapes."""
    if isinstance(A, StateSpace):
        if B is not None or C is not None or D is not None:
            raise ShapeError("pass either a StateSpace or the arrays (A, B, C, D), not both")
        return A
    if B is None or C is None:
        raise ShapeError("a system needs at least A, B and C")
    return StateSpace(A, B, C, D)


_PLANT_FIELDS = ("A", "B_w", "B_u", "C_z", "D_zw", "D_zu", "C_y", "D_yw", "C_e", "D_ew", "D_eu")


@dataclass(frozen=True, init=False)
class GeneralizedPlant:
    """Generalised plant for synthesis (see the module docstring for the equations).

    Shapes: A (n, n), B_w (n, m_w), B_u (n, m_u), C_z (p_z, n), D_zw (p_z, m_w),
    D_zu (p_z, m_u), C_y (p_y, n), D_yw (p_y, m_w), C_e (p_e, n), D_ew (p_e, m_w),
    D_eu (p_e, m_u). The D matrices default to zeros (D_zw, D_zu are always
    arrays). The measurement (C_y) is needed only for output feedback and
    filtering, the estimated output (C_e) only for filtering; when absent they
    (and their D matrices) are None: :meth:`measurement` / :meth:`estimated_output`
    return them or raise. ``dt`` is the sample period in seconds (information only).
    """

    A: np.ndarray
    B_w: np.ndarray
    B_u: np.ndarray
    C_z: np.ndarray
    D_zw: np.ndarray
    D_zu: np.ndarray
    C_y: np.ndarray | None = None
    D_yw: np.ndarray | None = None
    C_e: np.ndarray | None = None
    D_ew: np.ndarray | None = None
    D_eu: np.ndarray | None = None
    dt: float | None = field(default=None)

    def __init__(self, A: object, B_w: object, B_u: object, C_z: object, D_zw: object | None = None,
                 D_zu: object | None = None, C_y: object | None = None, D_yw: object | None = None,
                 C_e: object | None = None, D_ew: object | None = None, D_eu: object | None = None,
                 dt: float | None = None) -> None:
        # the dataclass's own __init__ with the D matrices optional: validated, read-only float arrays
        A_ = as_matrix("A", A, (None, None))
        n = A_.shape[0]
        if A_.shape[1] != n:
            raise ShapeError(f"A: expected a square matrix, got {_fmt(A_.shape)}")
        B_w_ = as_matrix("B_w", B_w, (n, None))
        B_u_ = as_matrix("B_u", B_u, (n, None))
        m_w, m_u = B_w_.shape[1], B_u_.shape[1]
        C_z_ = as_matrix("C_z", C_z, (None, n))
        p_z = C_z_.shape[0]
        vals: dict[str, object] = {
            "A": A_, "B_w": B_w_, "B_u": B_u_, "C_z": C_z_,
            "D_zw": _or_zeros("D_zw", D_zw, p_z, m_w), "D_zu": _or_zeros("D_zu", D_zu, p_z, m_u),
            "C_y": None, "D_yw": None, "C_e": None, "D_ew": None, "D_eu": None, "dt": dt}
        if C_y is not None:
            C_y_ = as_matrix("C_y", C_y, (None, n))
            vals["C_y"] = C_y_
            vals["D_yw"] = _or_zeros("D_yw", D_yw, C_y_.shape[0], m_w)
        elif D_yw is not None:
            raise ShapeError("D_yw given without C_y")
        if C_e is not None:
            C_e_ = as_matrix("C_e", C_e, (None, n))
            p_e = C_e_.shape[0]
            vals["C_e"] = C_e_
            vals["D_ew"] = _or_zeros("D_ew", D_ew, p_e, m_w)
            vals["D_eu"] = _or_zeros("D_eu", D_eu, p_e, m_u)
        elif D_ew is not None or D_eu is not None:
            raise ShapeError("D_ew / D_eu given without C_e")
        for name, val in vals.items():
            object.__setattr__(self, name, val)

    # ---------------------------------------------------------------- dimensions
    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def m_w(self) -> int:
        return self.B_w.shape[1]

    @property
    def m_u(self) -> int:
        return self.B_u.shape[1]

    @property
    def p_z(self) -> int:
        return self.C_z.shape[0]

    @property
    def p_y(self) -> int:
        return 0 if self.C_y is None else self.C_y.shape[0]

    @property
    def p_e(self) -> int:
        return 0 if self.C_e is None else self.C_e.shape[0]

    def measurement(self, what: str) -> tuple[np.ndarray, np.ndarray]:
        """(C_y, D_yw); raises :class:`ShapeError` if C_y is missing (needed by ``what``)."""
        if self.C_y is None or self.D_yw is None:
            raise ShapeError(f"{what} needs the measurement matrices C_y (and D_yw)")
        return self.C_y, self.D_yw

    def estimated_output(self, what: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(C_e, D_ew, D_eu); raises :class:`ShapeError` if C_e is missing (needed by ``what``)."""
        if self.C_e is None or self.D_ew is None or self.D_eu is None:
            raise ShapeError(f"{what} needs the estimated-output matrices C_e (and D_ew, D_eu)")
        return self.C_e, self.D_ew, self.D_eu

    def require_measurement(self, what: str) -> None:
        """Raise :class:`ShapeError` if C_y is missing (needed by ``what``)."""
        self.measurement(what)

    def require_estimated_output(self, what: str) -> None:
        """Raise :class:`ShapeError` if C_y or C_e is missing (needed by ``what``)."""
        self.measurement(what)
        self.estimated_output(what)

    def replace(self, **changes) -> "GeneralizedPlant":
        """A copy with some matrices replaced (validated again)."""
        return replace(self, **changes)

    def matrices(self) -> dict[str, np.ndarray | None]:
        """Name -> matrix (None where absent), in the canonical field order."""
        return {k: getattr(self, k) for k in _PLANT_FIELDS}


def _or_zeros(name: str, value: object, rows: int, cols: int) -> np.ndarray:
    return as_matrix(name, np.zeros((rows, cols)) if value is None else value, (rows, cols))
