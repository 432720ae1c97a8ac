"""The robot's H2 / H∞ / H_a designs at the configured operating point, with a cache.

For the model frozen at ``design.operating_point`` and sampled at the loop's period
(:func:`robot_plant`: matrices from :func:`rtctrl.model.matrices.plant_matrices`,
disturbance scales from ``disturbance.sigma_a/sigma_y``), and for each kind in
``KINDS`` = ("h2", "hinf", "ha") (a = 0, ∞, ``design.a``):

* reference law u = K_x x + K_r r: K_x (4, 4) from state-feedback synthesis on
  z = [W_e p; W_u u], K_r (4, 2) for unit DC gain (:mod:`rtctrl.aniso.reference`);
* output-feedback attenuation controller (A_c, B_c, C_c, D_c) on δy (paper eq. 8, 11);
* estimator gains H (4, 2), G (4, 2) (``estimated = state``, filtered-state gain)
  or (2, 2) (``position``) for x̂⁺ = A x̂ + B u + H (y − C x̂), ê = C_e x̂ + G (y − C x̂);

plus the steady-state Kalman filter (the a = 0 estimator, from the DARE).

**Numerics (spec §10).** Every SDP is solved in scaled coordinates (LQR-based
scaling for the controllers, Kalman-based for the filters) and first in delta
form. A design is accepted only if the solver status is "optimal" (when
``require_optimal``) **and** the achieved norm, re-computed by the Riccati /
level-set algorithms, equals γ to ``rtol`` relative. Otherwise the next
formulation is tried: delta / standard form, and for H∞ (whose optimum lies on
the boundary of the LMI set) a second stage at γ² <= (1 + slack)γ*² that centres
the point (state feedback, filter) or reconditions I − XY (output feedback).
Every attempt is recorded; if none passes, :class:`DesignError` lists them.

**Cache.** Results are stored as ``design-<key>.npz`` + ``.json`` in
``design.cache_dir``; the key hashes the plant matrices (exact bytes), the
sample period (``plant.dt``) and the design settings. :func:`load_or_design` loads a matching
entry without importing cvxpy or solving anything; a missing, corrupted or
mismatched entry is recomputed with a message.

**Only what is needed.** ``needed`` names the (kind, problem) pairs a caller uses (the
daemon: those of its controller kind, see :func:`rtctrl.assembly.design_needs`); only
they are solved, so a design the controller does not use cannot stop it. An entry holds
the pairs solved so far; a later call that needs more solves only the missing ones and
stores the union. A needed design that fails raises one line naming it and the period.
"""
from __future__ import annotations

import dataclasses
import math
import time
import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Iterable

import numpy as np

from rtctrl.errors import DesignError
from rtctrl.aniso import cache
from rtctrl.aniso.classical import KalmanFilter, kalman
from rtctrl.aniso.settings import DesignConfig
from rtctrl.aniso.statespace import GeneralizedPlant

if TYPE_CHECKING:
    from rtctrl.model import Robot
    from rtctrl.model.settings import DisturbanceConfig

KINDS = ("h2", "hinf", "ha")
PROBLEMS = ("reference", "output_feedback", "filter")
#: Every (kind, problem) pair: what ``needed=None`` designs.
ALL: tuple[tuple[str, str], ...] = tuple((k, p) for k in KINDS for p in PROBLEMS)
#: Bump when the stored contents or the design procedure change.
CACHE_FORMAT = 2

Progress = Callable[[str], None] | None


class DesignCacheWarning(UserWarning):
    """The design cache could not be used (corrupted / unwritable); designs were recomputed."""


# ------------------------------------------------------------------ result types
@dataclass(frozen=True)
class ProblemRecord:
    """Summary of one accepted synthesis: γ (certified bound), achieved (re-computed),
    status (solver), spectral radius of the closed loop, times [s], the formulation
    that passed and the failed attempts before it."""

    problem: str
    kind: str
    a: float
    gamma: float
    achieved: float
    status: str
    spectral_radius: float
    solve_time: float
    total_time: float
    formulation: str
    rejected: tuple[str, ...] = ()

    @property
    def relative_gap(self) -> float:
        """γ / achieved − 1."""
        return self.gamma / self.achieved - 1.0


@dataclass(frozen=True)
class ReferenceDesign:
    """u = K_x x + K_r r; K_x (4, 4), K_r (4, 2), dc_gain = C(I − A − BK_x)⁻¹BK_r (2, 2)."""

    K_x: np.ndarray
    K_r: np.ndarray
    dc_gain: np.ndarray
    record: ProblemRecord


@dataclass(frozen=True)
class OutputFeedbackDesign:
    """ξ⁺ = A_c ξ + B_c δy, u_a = C_c ξ + D_c δy; A_c (4, 4), B_c (4, 2), C_c (4, 4), D_c (4, 2)."""

    A_c: np.ndarray
    B_c: np.ndarray
    C_c: np.ndarray
    D_c: np.ndarray
    record: ProblemRecord


@dataclass(frozen=True)
class FilterDesign:
    """Estimator gains H (4, 2), G (4, 2) or (2, 2); γ refers to the weighted error."""

    H: np.ndarray
    G: np.ndarray
    record: ProblemRecord


@dataclass(frozen=True)
class RobotDesigns:
    """The designs of one model/settings: dicts keyed by kind ("h2", "hinf", "ha"), holding
    the (kind, problem) pairs asked for (:meth:`covers`; all of them by default).

    ``plant`` is the generalised plant designed for (``plant.A`` is the design
    point's A), ``Ts`` [s] its sample period, ``x_op`` (4,) the operating point,
    ``a`` the H_a level; ``kalman`` the steady-state Kalman filter (H, G, Sigma,
    W_y); ``key`` the cache key, ``path`` the cache file (None if not stored),
    ``from_cache`` whether this came from the cache, ``design_time`` [s] the
    time spent solving (0 when loaded).
    """

    Ts: float
    x_op: np.ndarray
    a: float
    plant: GeneralizedPlant
    kalman: KalmanFilter
    reference: dict[str, ReferenceDesign]
    output_feedback: dict[str, OutputFeedbackDesign]
    filters: dict[str, FilterDesign]
    key: str
    path: str | None = None
    from_cache: bool = False
    design_time: float = 0.0
    settings: dict[str, object] = field(default_factory=dict)

    def records(self) -> list[ProblemRecord]:
        """The record of every problem designed, in the order of KINDS x PROBLEMS."""
        return [entry.record for kind, problem in ALL for entry in [self._tables()[problem].get(kind)]
                if entry is not None]

    def _tables(self) -> dict[str, dict[str, Any]]:
        return {"reference": self.reference, "output_feedback": self.output_feedback, "filter": self.filters}

    def covers(self) -> frozenset[tuple[str, str]]:
        """The (kind, problem) pairs this holds."""
        return frozenset((k, p) for p, table in self._tables().items() for k in table)

    def table(self) -> str:
        """Human-readable table: gamma, achieved, ρ, status, times, formulation."""
        head = (f"{'kind':5} {'a':>6} {'problem':16} {'gamma':>12} {'achieved':>12} {'rel.gap':>9} "
                f"{'rho(cl)':>9} {'status':10} {'solve[s]':>8} {'total[s]':>8}  formulation")
        lines = [head, "-" * len(head)]
        for r in self.records():
            a = "inf" if math.isinf(r.a) else f"{r.a:g}"
            lines.append(f"{r.kind:5} {a:>6} {r.problem:16} {r.gamma:12.6e} {r.achieved:12.6e} "
                         f"{r.relative_gap:9.1e} {r.spectral_radius:9.6f} {r.status:10} "
                         f"{r.solve_time:8.3f} {r.total_time:8.3f}  {r.formulation}"
                         + (f" (after {len(r.rejected)} rejected)" if r.rejected else ""))
        return "\n".join(lines)


# ------------------------------------------------------------------ model
def robot_plant(robot: Robot, period: float, settings: DesignConfig,
                disturbance: DisturbanceConfig) -> GeneralizedPlant:
    """The generalised plant of ``robot`` at ``settings.operating_point``, sampled at ``period`` [s]
    (``plant.dt``), with the disturbance scales ``disturbance.sigma_a`` / ``sigma_y``."""
    from rtctrl.model.matrices import plant_matrices

    Ts = float(period)
    pm = plant_matrices(robot, np.asarray(settings.operating_point, float), Ts,
                        sigma_a=disturbance.sigma_a, sigma_y=disturbance.sigma_y,
                        w_e=settings.w_e, w_u=settings.w_u, method=settings.discretisation,
                        estimated=settings.estimated)
    return GeneralizedPlant(A=pm.A, B_w=pm.B_w, B_u=pm.B, C_z=pm.C_z, D_zw=pm.D_zw, D_zu=pm.D_zu,
                            C_y=pm.C, D_yw=pm.D_yw, C_e=pm.C_e, D_ew=pm.D_ew, D_eu=pm.D_eu, dt=Ts)


def _period(plant: GeneralizedPlant) -> float:
    """The sample period [s] the plant was discretised with (required for a design)."""
    if plant.dt is None:
        raise DesignError("the generalised plant has no sample period (plant.dt is None)", status="failed")
    return float(plant.dt)


def _settings(settings: DesignConfig, Ts: float) -> dict[str, object]:
    """The design settings the result depends on (cache location excluded) and the period ``Ts``."""
    d = dataclasses.asdict(settings)
    for k in ("cache", "cache_dir"):
        d.pop(k)
    d["operating_point"] = list(d["operating_point"])
    d["Ts"] = float(Ts)
    return d


def design_key(settings: DesignConfig, plant: GeneralizedPlant) -> str:
    """Cache key: SHA-256 of the format version, the settings (with Ts = ``plant.dt``) and the
    plant matrices."""
    arrays = {k: v for k, v in plant.matrices().items() if v is not None}
    return cache.digest({"format": CACHE_FORMAT, "settings": _settings(settings, _period(plant))}, arrays)


# ------------------------------------------------------------------ solving
def _attempts(problem: str, kind: str, d: DesignConfig, Ts: float) -> list[tuple[str, dict]]:
    """Formulations to try, in order (see the module docstring).

    H∞ state and output feedback start with the output scale matched to the H∞ level
    (``"scaling": "matched"``, see :func:`rtctrl.aniso.synthesis.matched_scaling`), which keeps
    the scaled optimum below 1 at any period; the H2-scaled formulations follow as fallbacks.
    """
    delta = [("delta", {"delta": Ts})] if d.delta_form else []
    std = [("standard", {"delta": None})]
    plain = delta + std
    matched = {"scaling": "matched"} if d.scaling and problem != "filter" else {}
    if kind == "hinf":
        if problem == "output_feedback":
            ref = {"recondition": True, "recondition_slack": d.hinf_recondition_slack}
            label = f"recondition({d.hinf_recondition_slack:g})"
            first = [(f"{n}+matched-scaled+{label}", {**kw, **ref, **matched}) for n, kw in delta] + \
                [(f"{n}+matched-scaled", {**kw, **matched}) for n, kw in delta] if matched else []
            return first + [(f"{n}+{label}", {**kw, **ref}) for n, kw in delta] + plain + \
                [(f"{n}+{label}", {**kw, **ref}) for n, kw in std]
        ref = {"center": d.hinf_center_slack}
        label = f"center({d.hinf_center_slack:g})"
        first = [(f"{n}+matched-scaled", {**kw, **matched}) for n, kw in delta] if matched else []
        return first + plain[:1] + [(f"{n}+{label}", {**kw, **ref}) for n, kw in delta] + plain[1:] + \
            [(f"{n}+{label}", {**kw, **ref}) for n, kw in std]
    if problem == "output_feedback" and d.recondition:
        ref = {"recondition": True, "recondition_slack": d.recondition_slack}
        return [(f"{n}+recondition({d.recondition_slack:g})", {**kw, **ref}) for n, kw in plain]
    return plain


def _solve(problem: str, kind: str, a: float, plant: GeneralizedPlant, d: DesignConfig, Ts: float,
           progress: Progress):
    """Run the attempts until one passes; returns (result, ProblemRecord)."""
    from rtctrl.aniso import synthesis as syn

    synthesizers: dict[str, Callable[..., Any]] = {
        "reference": syn.synthesize_state_feedback, "output_feedback": syn.synthesize_output_feedback,
        "filter": syn.synthesize_filter}
    fn = synthesizers[problem]
    default_scaling = ("kalman" if problem == "filter" else "h2") if d.scaling else None
    rejected: list[str] = []
    t0 = time.perf_counter()
    for label, kw in _attempts(problem, kind, d, Ts):
        kw = dict(kw)
        scaling: Any = kw.pop("scaling", default_scaling)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # cvxpy "may be inaccurate": judged below instead
            if scaling == "matched":
                from rtctrl.aniso.synthesis import matched_scaling
                scaling = matched_scaling(plant, a, problem == "output_feedback")
            res = fn(plant, a, solver=d.solver, eps=d.eps, scaling=scaling, rtol=d.rtol, **kw)
        gap = res.relative_gap
        if res.ok and (res.status == "optimal" or not d.require_optimal) and abs(gap) <= d.rtol:
            rec = ProblemRecord(problem, kind, a, float(res.gamma), float(res.achieved), res.status,
                                float(res.spectral_radius), float(res.solve_time),
                                time.perf_counter() - t0, label, tuple(rejected))
            if progress:
                progress(f"  {kind:4} {problem:15} gamma {res.gamma:.6e} achieved {res.achieved:.6e} "
                         f"status {res.status} ({label}, {rec.total_time:.2f} s)")
            return res, rec
        why = res.message if not res.ok else (
            f"status {res.status!r}" if res.status != "optimal" and d.require_optimal
            else f"gamma/achieved - 1 = {gap:.2e}")
        rejected.append(f"{label}: {' '.join(str(why).split())}")
    raise DesignError(f"design {kind} {problem} failed at Ts = {Ts:g} s in every formulation: "
                      + "; ".join(rejected), status="failed")


def _filter_weight(plant: GeneralizedPlant, kf: KalmanFilter, estimated: str) -> np.ndarray:
    """Per-component weights of e: 1/(Kalman prediction error std) for the state, 1 for position."""
    if estimated == "state":
        return 1.0 / np.sqrt(np.diag(kf.Sigma))
    return np.ones(plant.p_e)


def design_all(settings: DesignConfig, plant: GeneralizedPlant, progress: Progress = None,
               needed: Iterable[tuple[str, str]] | None = None,
               have: RobotDesigns | None = None) -> RobotDesigns:
    """Solve the designs ``needed`` ((kind, problem) pairs; None = all of :data:`ALL`) of
    ``plant`` (from :func:`robot_plant`, sample period ``plant.dt``) with ``settings`` (no
    cache); entries of ``have`` (same key) are kept and not solved again. Raises
    :class:`DesignError` (one line naming the design and the period) if a needed one cannot
    be certified.

    BLAS is limited to one thread meanwhile: the matrices are tiny, and waking
    OpenBLAS threads costs ~1 ms per call on a loaded 2-core machine (measured:
    a 20x20 triangular solve takes 1 ms multi-threaded, 23 µs single-threaded).
    """
    from threadpoolctl import threadpool_limits

    want = _needed(needed)
    with threadpool_limits(1):
        return _design_all(settings, plant, progress, want, have)


def _needed(needed: Iterable[tuple[str, str]] | None) -> frozenset[tuple[str, str]]:
    want = frozenset(ALL) if needed is None else frozenset((str(k), str(p)) for k, p in needed)
    unknown = sorted(want - frozenset(ALL))
    if unknown:
        raise DesignError(f"unknown design(s) {unknown}: kinds are {KINDS}, problems {PROBLEMS}",
                          status="failed")
    return want


def _design_all(d: DesignConfig, plant: GeneralizedPlant, progress: Progress,
                want: frozenset[tuple[str, str]], have: RobotDesigns | None) -> RobotDesigns:
    from rtctrl.aniso.reference import dc_gain, reference_gain

    t0 = time.perf_counter()
    Ts = _period(plant)
    kf = kalman(plant)
    C_y, _ = plant.measurement("design_all")
    wgt = _filter_weight(plant, kf, d.estimated)
    plant_f = plant.replace(C_e=wgt[:, None] * plant.C_e, D_ew=wgt[:, None] * plant.D_ew,
                            D_eu=wgt[:, None] * plant.D_eu)
    refs: dict[str, ReferenceDesign] = dict(have.reference) if have is not None else {}
    ofs: dict[str, OutputFeedbackDesign] = dict(have.output_feedback) if have is not None else {}
    flts: dict[str, FilterDesign] = dict(have.filters) if have is not None else {}
    done = have.covers() if have is not None else frozenset()
    for kind, problem in ALL:
        if (kind, problem) not in want or (kind, problem) in done:
            continue
        a = {"h2": 0.0, "hinf": math.inf, "ha": d.level}[kind]
        if problem == "reference":
            sf, rec = _solve("reference", kind, a, plant, d, Ts, progress)
            K_r = reference_gain(plant.A, plant.B_u, C_y, sf.K)
            refs[kind] = ReferenceDesign(sf.K, K_r, dc_gain(plant.A, plant.B_u, C_y, sf.K) @ K_r, rec)
        elif problem == "output_feedback":
            of, rec = _solve("output_feedback", kind, a, plant, d, Ts, progress)
            ofs[kind] = OutputFeedbackDesign(of.A_c, of.B_c, of.C_c, of.D_c, rec)
        else:
            fl, rec = _solve("filter", kind, a, plant_f, d, Ts, progress)
            flts[kind] = FilterDesign(fl.H, fl.G / wgt[:, None], rec)
    spent = time.perf_counter() - t0 + (have.design_time if have is not None else 0.0)
    return RobotDesigns(Ts=Ts, x_op=np.asarray(d.operating_point, float), a=d.level, plant=plant,
                        kalman=kf, reference=refs, output_feedback=ofs, filters=flts,
                        key=design_key(d, plant), design_time=spent, settings=_settings(d, Ts))


# ------------------------------------------------------------------ cache (de)serialisation
_REC_FIELDS = [f.name for f in dataclasses.fields(ProblemRecord)]
#: The stored arrays of each problem (``<kind>/<name>``).
_ARRAYS = {"reference": ("K_x", "K_r", "dc_gain"), "output_feedback": ("A_c", "B_c", "C_c", "D_c"),
           "filter": ("H", "G")}


def _to_cache(dz: RobotDesigns) -> tuple[dict[str, np.ndarray], dict]:
    arrays: dict[str, np.ndarray] = {"kalman/H": dz.kalman.H, "kalman/Sigma": dz.kalman.Sigma,
                                     "kalman/W_y": dz.kalman.W_y}
    if dz.kalman.G is not None:
        arrays["kalman/G"] = dz.kalman.G
    for problem, table in dz._tables().items():
        for kind, entry in table.items():
            arrays.update({f"{kind}/{name}": getattr(entry, name) for name in _ARRAYS[problem]})
    records = []
    for rec in dz.records():
        row = dataclasses.asdict(rec)
        row["a"] = "inf" if math.isinf(rec.a) else rec.a
        row["rejected"] = list(rec.rejected)
        records.append(row)
    meta = {"format": CACHE_FORMAT, "Ts": dz.Ts, "x_op": dz.x_op.tolist(), "a": dz.a,
            "design_time": dz.design_time, "settings": dz.settings, "records": records}
    return arrays, meta


def _from_cache(arrays: dict[str, np.ndarray], meta: dict, plant: GeneralizedPlant, key: str,
                path: str) -> RobotDesigns:
    try:
        if meta.get("format") != CACHE_FORMAT:
            raise cache.CacheError(f"cache format {meta.get('format')!r} != {CACHE_FORMAT}")
        recs = {}
        for row in meta["records"]:
            row = dict(row)
            row["a"] = math.inf if row["a"] == "inf" else float(row["a"])
            row["rejected"] = tuple(row["rejected"])
            recs[(row["kind"], row["problem"])] = ProblemRecord(**{k: row[k] for k in _REC_FIELDS})
        names = {f"{k}/{n}" for k, p in recs for n in _ARRAYS[p]}
        if set(arrays) - {f"kalman/{n}" for n in ("H", "G", "Sigma", "W_y")} != names:
            raise cache.CacheError(f"{path}: its arrays do not match its records")
        kf = KalmanFilter(arrays["kalman/H"], arrays.get("kalman/G"), arrays["kalman/Sigma"],
                          arrays["kalman/W_y"])
        g = lambda kind, name: arrays[f"{kind}/{name}"]  # noqa: E731
        refs = {k: ReferenceDesign(g(k, "K_x"), g(k, "K_r"), g(k, "dc_gain"), recs[(k, p)])
                for k, p in recs if p == "reference"}
        ofs = {k: OutputFeedbackDesign(g(k, "A_c"), g(k, "B_c"), g(k, "C_c"), g(k, "D_c"), recs[(k, p)])
               for k, p in recs if p == "output_feedback"}
        flts = {k: FilterDesign(g(k, "H"), g(k, "G"), recs[(k, p)]) for k, p in recs if p == "filter"}
        return RobotDesigns(Ts=float(meta["Ts"]), x_op=np.asarray(meta["x_op"], float),
                            a=float(meta["a"]), plant=plant, kalman=kf, reference=refs,
                            output_feedback=ofs, filters=flts, key=key, path=path, from_cache=True,
                            design_time=0.0, settings=meta["settings"])
    except (KeyError, TypeError, ValueError) as exc:
        raise cache.CacheError(f"{path}: incomplete or malformed entry ({exc!r})") from None


def load_or_design(settings: DesignConfig, plant: GeneralizedPlant, progress: Progress = None, *,
                   force: bool = False, needed: Iterable[tuple[str, str]] | None = None) -> RobotDesigns:
    """The designs ``needed`` ((kind, problem) pairs, None = all) of ``plant`` (from
    :func:`robot_plant`) with ``settings``: from the cache if its entry holds them, else the
    missing ones solved (the cached ones kept) and the union stored.

    ``progress(msg)`` receives one line per step (None = silent; cache problems
    then become a :class:`DesignCacheWarning`). ``force`` recomputes the needed ones and
    overwrites the entry. With ``settings.cache`` false nothing is read or written.
    """
    d = settings
    key = design_key(d, plant)
    want = _needed(needed)

    def note(msg: str) -> None:
        if progress:
            progress(msg)
        else:
            warnings.warn(msg, DesignCacheWarning, stacklevel=3)

    have = None
    if d.cache and not force:
        try:
            arrays, meta = cache.load(d.cache_dir, key)
            path = str(cache.paths(d.cache_dir, key)[0])
            have = _from_cache(arrays, meta, plant, key, path)
            if want <= have.covers():
                if progress:
                    progress(f"design cache: using {path} (no solve)")
                return have
            if progress:
                progress(f"design cache: {path} lacks {_names(want - have.covers())}; solving those")
        except cache.CacheError as exc:
            if str(exc).startswith("no cached design"):
                if progress:
                    progress(f"design cache: {exc}; solving")
            else:
                note(f"design cache unusable: {exc}; recomputing")
    if progress:
        progress(f"designing {_names(want)} at x* = {list(d.operating_point)}, Ts = {_period(plant):g} s, "
                 f"a = {d.a:g}")
    out = design_all(d, plant, progress, want, have)
    if not d.cache:
        return out
    arrays, meta = _to_cache(out)
    try:
        path = str(cache.save(d.cache_dir, key, arrays, meta))
    except cache.CacheError as exc:
        note(f"design not stored: {exc}")
        return out
    if progress:
        progress(f"design cache: stored {path} ({out.design_time:.2f} s of design)")
    return dataclasses.replace(out, path=path, from_cache=False)


def _names(pairs: Iterable[tuple[str, str]]) -> str:
    """'ha reference, ha filter' in the order of :data:`ALL` (all nine: 'every design')."""
    chosen = set(pairs)
    if chosen == set(ALL):
        return "every design"
    return ", ".join(f"{k} {p}" for k, p in ALL if (k, p) in chosen)
