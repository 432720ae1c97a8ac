"""The cycle-cost changes of issue 12 keep every result: the compiled plan keeper, the record views,
the first-move checks in float math and the non-finite / failed-solve paths of the anytime MPC.

Each new piece is checked against an independent route (numpy, stores by field name, the numpy box
test) and the compiled kernel against its source interpreted, bitwise. No timing is asserted here
(benchmarks/bench_control.py).
"""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from control_fixtures import classical_gains, config, simulate
from rtctrl.control.controllers import AnytimeSolve, _solve_into, keep_plan
from rtctrl.control.ha_laws import ReferenceLaw
from rtctrl.control.mpc import MpcProblem
from rtctrl.control.torque_limits import TorqueLimiter
from rtctrl.errors import ControlError
from rtctrl.record import (CONTROL_FIELDS, CONTROL_LAYOUT, CYCLE_DTYPE, SolverStatus, new_records, record_bytes,
                           store_control_fields)

FIELDS = CONTROL_FIELDS


def _plan_case(rng: np.random.Generator, n: int, m: int, N: int, u_max: float) -> tuple[np.ndarray, ...]:
    """A plan with moves inside, beyond and exactly on the box, and non-finite ones."""
    U = 2.0 * u_max * rng.standard_normal(N * m)
    U[m:m + 6] = [u_max, -u_max, np.nan, np.inf, -np.inf, -0.0]
    first = np.clip(rng.standard_normal(m), -0.3 * u_max, 0.3 * u_max)
    return U, first, rng.standard_normal((n, n)), rng.standard_normal((n, m)), rng.standard_normal(n)


def test_keep_plan_compiled_equals_interpreted_and_numpy_bitwise():
    """The compiled kernel (as AnytimeSolve calls it), its source interpreted and the numpy route it
    replaced (np.minimum, np.maximum, first move set, copies) give the same bytes, NaN and ±inf
    included; the inputs are left untouched."""
    rng = np.random.default_rng(5)
    n, m, N, u_max = 4, 4, 6, 0.7
    anytime = AnytimeSolve(ReferenceLaw(np.zeros((m, n)), np.zeros((m, 2))), n, m, N)
    for _ in range(20):
        U, first, A, B, x = _plan_case(rng, n, m, N, u_max)
        inputs = [a.copy() for a in (U, first, A, B, x)]
        anytime.remember(3, x, A, B, U, first, u_max)
        py = [np.full(N * m, 9.0), np.full((n, n), 9.0), np.full((n, m), 9.0), np.full(n, 9.0)]
        keep_plan(U, first, u_max, A, B, x, *py)
        ref = np.maximum(np.minimum(U, u_max), -u_max)
        ref[:m] = first
        for got, want in ((anytime._U, ref), (anytime._A, A), (anytime._B, B), (anytime._xp, x)):
            assert got.tobytes() == want.tobytes()
        for got, want in zip(py, (ref, A, B, x)):
            assert got.tobytes() == want.tobytes()
        assert all(a.tobytes() == b.tobytes() for a, b in zip(inputs, (U, first, A, B, x)))
        assert np.isnan(anytime._U[m + 2]) and anytime._U[m + 3] == u_max and anytime._U[m + 4] == -u_max


def test_keep_plan_refuses_mismatched_buffers_compiled_and_interpreted():
    """The kernel runs without bounds checks: a plan shorter than a move or buffers of another size
    raise before anything is written (an AnytimeSolve without a horizon is still made)."""
    law = ReferenceLaw(np.zeros((4, 4)), np.zeros((4, 2)))
    anytime = AnytimeSolve(law, 4, 4, 0)
    good = (np.zeros(8), np.zeros(4), 1.0, np.eye(4), np.eye(4), np.ones(4), np.zeros(8), np.zeros((4, 4)),
            np.zeros((4, 4)), np.zeros(4))
    for fn in (anytime._keep, keep_plan):
        fn(*good)
        for i, bad in ((0, np.zeros(2)), (6, np.zeros(12)), (7, np.zeros((3, 4))), (8, np.zeros((4, 3))),
                       (9, np.zeros(3))):
            args = list(good)
            args[i] = bad
            if i == 0:
                args[6] = np.zeros(2)                         # a plan shorter than its first move
            before = [np.array(a, copy=True) for a in args[6:]]
            with pytest.raises(ValueError, match="mismatched shapes"):
                fn(*args)
            assert all(a.tobytes() == b.tobytes() for a, b in zip(args[6:], before))
    with pytest.raises(ValueError, match="mismatched shapes"):
        anytime.remember(0, np.ones(4), np.eye(4), np.eye(4), np.zeros(0), np.zeros(4), 1.0)


def test_anytime_without_fallback_keeps_nothing_and_compiles_nothing():
    anytime = AnytimeSolve(None, 4, 4, 3)
    assert not hasattr(anytime, "_keep")
    anytime.remember(1, np.ones(4), np.eye(4), np.eye(4), np.ones(12), np.ones(4), 0.5)
    assert not anytime._U.any() and anytime._j == -1


def test_store_control_fields_is_the_stores_by_name_bitwise_compiled_and_interpreted():
    """The compiled cycles' record store (bytes through an aligned scratch) writes exactly what the
    eight stores by field name write, into the one record it is given (its neighbours untouched), for
    random values, signed zeros, NaN, ±inf and every int8 status; interpreted and compiled alike."""
    from rtctrl.jit import compiled

    rng = np.random.default_rng(12)
    work = np.zeros(4)
    kernel = compiled(store_control_fields, record_bytes(None), CONTROL_LAYOUT, *(np.zeros(n) for n in
                                                                                 (2, 4, 2, 4, 4, 4)), 0, 0.0, work)
    specials = np.array([-0.0, np.nan, np.inf, -np.inf, 5e-324, -1.7976931348623157e308])
    for case, status in enumerate((-128, -1, 0, 1, 7, 127)):
        vals = [rng.standard_normal(n) for n in (2, 4, 2, 4, 4, 4)]
        vals[case % 6][0] = specials[case]
        sqrt_j = float(specials[(case + 1) % 6])
        want = new_records(3)
        want[:] = np.frombuffer(rng.bytes(want.nbytes), CYCLE_DTYPE)        # whatever the buffer held
        for fn in (store_control_fields, kernel):
            got = want.copy()
            fn(record_bytes(got[1]), CONTROL_LAYOUT, *vals, status, sqrt_j, work)
            ref = want.copy()
            for name, value in zip(CONTROL_FIELDS, [*vals, status, sqrt_j]):
                ref[1][name] = value
            assert got.tobytes() == ref.tobytes(), (fn, status)


def test_store_control_fields_refuses_a_misfit_before_writing():
    """A vector of the wrong length, a layout past the record, a dtype that is not CYCLE_DTYPE: refused
    by name, the record untouched (compiled without bounds checks, the kernel must not write past it)."""
    from rtctrl.jit import compiled

    work = np.zeros(4)
    good = [np.ones(n) for n in (2, 4, 2, 4, 4, 4)]
    kernel = compiled(store_control_fields, record_bytes(None), CONTROL_LAYOUT, *good, 0, 0.0, work)
    past = CONTROL_LAYOUT.copy()
    past[7, 0] = CYCLE_DTYPE.itemsize - 4
    for fn in (store_control_fields, kernel):
        rec = new_records(1)
        for layout, vals, status, scratch, what in (
                (CONTROL_LAYOUT, [*good[:5], np.ones(5)], 1, work, "length"),       # the last vector: checked first
                (past, good, 1, work, "past the record"),
                (CONTROL_LAYOUT, good, 128, work, "status out of int8's range"),
                (CONTROL_LAYOUT, good, -129, work, "status out of int8's range"),
                (CONTROL_LAYOUT, good, 1, np.zeros(3), r"work \(>= 4,\)")):
            with pytest.raises(ValueError, match=what):
                fn(record_bytes(rec[0]), layout, *vals, status, 1.0, scratch)
            assert not rec.tobytes().strip(b"\0")
    with pytest.raises(TypeError, match="CYCLE_DTYPE"):
        record_bytes(np.zeros(1, [("y", "f8", (2,))])[0])
    frozen = new_records(1)
    frozen.flags.writeable = False
    with pytest.raises(ValueError, match="read-only"):
        record_bytes(frozen[0])


def test_record_views_write_the_record_passed_each_cycle():
    """update() writes through views bound to the record it is given: the same record every cycle
    (the loop), a new one per cycle (offline), a standalone record and back; each holds exactly the
    controller's values of its cycle (as stores by field name would write them) and no other record
    is touched afterwards."""
    cfg = config()
    _, _, ctl = simulate(cfg, classical_gains(cfg), 5)
    buf, other = new_records(4), new_records(1)
    standalone = other[0].copy()
    same = buf[0]                                             # one record object, passed twice in a row
    # (memory, record object): buf[0] also as fresh objects of the same memory (indexing makes a new one)
    order = [("b0", same), ("b0", same), ("b1", buf[1]), ("alone", standalone), ("b2", buf[2]), ("b0", buf[0]),
             ("o0", other[0]), ("b3", buf[3]), ("b0", same)]
    last: dict[str, np.ndarray] = {}
    for k, (key, rec) in enumerate(order):
        fb = SimpleNamespace(angle=ctl.robot.ik(ctl.reference.sample(k * cfg.loop.period)[0]))
        ctl.update(k, fb, rec)
        want = new_records(1)[0]
        want["y"], want["xhat"], want["r"] = ctl.robot.fk(fb.angle), ctl.estimator.x_filt, ctl.R[0]
        want["u_r"], want["u_a"], want["u"] = ctl.u_r, ctl.u_a, ctl.u
        want["solver_status"], want["sqrt_j"] = ctl.status, ctl.sqrt_j
        for f in FIELDS:
            assert np.asarray(rec[f]).tobytes() == np.asarray(want[f]).tobytes(), f
        assert rec["solver_status"] == SolverStatus.OPTIMAL and rec["sqrt_j"] > 0.0
        last[key] = np.asarray(rec).copy()
    for key, rec in (("b0", buf[0]), ("b1", buf[1]), ("b2", buf[2]), ("b3", buf[3]), ("o0", other[0]),
                     ("alone", standalone)):              # later cycles wrote only their own record
        assert np.asarray(rec).tobytes() == last[key].tobytes(), key
    assert len({last[key]["u"].tobytes() for key in last}) == len(last)    # every cycle's command differs


def _far_problem(rng: np.random.Generator) -> tuple[MpcProblem, np.ndarray, float]:
    """A solved problem whose first move is large against the box below."""
    A = np.eye(4) + 0.05 * rng.standard_normal((4, 4))
    B = 0.1 * rng.standard_normal((4, 4))
    pb = MpcProblem(np.hstack([np.eye(2), np.zeros((2, 2))]), 4, 5, (1.0, 1.0), (1e-2,) * 4)
    pb.build(A, B)
    U, sj = pb.solve(rng.standard_normal(4), rng.standard_normal((6, 2)))
    return pb, U[:4].copy(), sj


def test_first_move_box_check_in_float_math_is_the_numpy_check():
    """limit_first_move returns the solve untouched exactly when the numpy test
    all(u >= −u_max − offset) and all(u <= u_max − offset) holds (bounds met with equality, just
    outside them, NaN), and otherwise limits u so that u + offset is within the box."""
    rng = np.random.default_rng(9)
    pb, u_star, sj = _far_problem(rng)
    lim = 0.5 * float(np.abs(u_star).max())
    lt = TorqueLimiter(lim, "box")
    seen = {True: 0, False: 0}
    for i in range(120):
        off = 0.3 * lim * rng.standard_normal(4)
        u = u_star.copy() if i % 3 else np.clip(u_star, -lim - off, lim - off)
        if i % 4 == 1:
            u[i % 4] = lim - off[i % 4]                       # on the upper bound
        if i % 10 == 7:
            u[1] = np.nextafter(-lim - off[1], -np.inf)       # just below the lower bound
        if i == 11:
            u[2] = np.nan
        inside = bool(np.all(u >= -lim - off)) and bool(np.all(u <= lim - off))
        seen[inside] += 1
        before = u.copy()
        status, got_sj = lt.limit_first_move(pb, u, off, sj)
        if inside:
            assert (status, got_sj) == (SolverStatus.OPTIMAL, sj) and u.tobytes() == before.tobytes()
        elif np.isfinite(before).all():
            assert u.tobytes() != before.tobytes()
            assert np.abs(u + off).max() <= lim * (1 + 1e-12) and got_sj >= sj
    assert seen[True] > 20 and seen[False] > 20


@pytest.fixture(scope="module")
def running():
    """A default-kind controller (anytime on) after a few closed-loop cycles, and one without the fallback."""
    cfg = config()
    gains = classical_gains(cfg)
    _, _, with_fb = simulate(cfg, gains, 20)
    _, _, without = simulate(config(anytime=False), gains, 20)
    return with_fb, without


def test_non_finite_solve_falls_back_and_keeps_the_last_plan(running):
    """A non-finite estimate gives a non-finite plan and sqrt(J): with the fallback the solve is not
    applied (u untouched, the plan and the measured duration kept); without it, it is applied as
    before (the supervisor stops on it)."""
    ctl, bare = running
    x = np.full(4, np.nan)
    plan, budget = ctl.anytime._U.copy(), (ctl.anytime.budget.mean, ctl.anytime.budget.dev)
    u = np.full(4, 7.0)
    assert _solve_into(ctl, x, u, None) is False
    assert (u == 7.0).all() and ctl.anytime._U.tobytes() == plan.tobytes()
    assert (ctl.anytime.budget.mean, ctl.anytime.budget.dev) == budget
    assert np.isnan(ctl.problem.U[:4]).all()
    assert _solve_into(bare, x, u, None) is True
    assert np.isnan(u).all() and bare.status == SolverStatus.SATURATED


def test_failed_solve_raises_without_fallback_and_falls_back_with_it(running):
    """H_uu not positive definite (a NaN model): ControlError without the fallback, False with it."""
    ctl, bare = running
    saved = ctl.A[0, 0], bare.A[0, 0]
    ctl.A[0, 0] = bare.A[0, 0] = np.nan
    u = np.zeros(4)
    try:
        assert _solve_into(ctl, ctl.estimator.x_filt, u, None) is False
        with pytest.raises(ControlError, match="not positive definite"):
            _solve_into(bare, bare.estimator.x_filt, u, None)
    finally:
        ctl.A[0, 0], bare.A[0, 0] = saved


def _run_with_deadlines(cfg, ctl, steps: int, late_every: int):
    """The closed loop of control_fixtures.simulate, every ``late_every``-th cycle given a deadline already
    passed (the anytime fallback's case) and the others none."""
    from drivers.base import Feedback
    from rtctrl.model.disturbance import DisturbanceGenerator
    from sim_hw.plant import Plant

    Ts = cfg.loop.period
    plant = Plant(ctl.robot, cfg.plant, Ts, DisturbanceGenerator(cfg.disturbance, Ts, 3), 3)
    plant.reset(ctl.reference.p0)
    fb = Feedback(4)
    fb.angle[:] = plant.encoder_angles()
    ctl.reset(fb.angle, 0.0)
    recs = new_records(steps)
    for k in range(steps):
        fb.angle[:] = plant.encoder_angles()
        ctl.deadline = -np.inf if k % late_every == late_every - 1 else np.inf
        plant.step(ctl.update(k, fb, recs[k]))
    return recs, ctl.estimator.x_pred.copy()


@pytest.mark.parametrize("form", ["absolute", "deviation"])
def test_the_compiled_cycle_gives_the_pieces_floats_bitwise(form):
    """rtctrl.control.cycle.mpc_cycle calls the pieces' kernels in their order on the same arrays: a whole
    closed-loop run of the disturbed S (u_max 0.04 N m, so the box binds in some cycles, which the pieces
    finish; every 7th cycle past its deadline: the fallback) gives bitwise the records of the same
    controller with the compiled cycle switched off (the pieces only)."""
    import dataclasses

    from control_fixtures import make

    cfg = config(estimator_form=form)
    cfg = dataclasses.replace(cfg, robot=dataclasses.replace(cfg.robot, u_max=0.04))
    gains = classical_gains(cfg)
    fused, pieces = (make(cfg, gains) for _ in range(2))
    assert fused._cycle is not None
    pieces._cycle = None
    calls = []
    cycle = fused._cycle
    signatures = len(cycle.signatures)                      # all made before the first cycle
    fused._cycle = lambda *a: calls.append(1) or cycle(*a)
    steps = 2500                                           # 1 s at rest, then the S's fastest part
    a, xa = _run_with_deadlines(cfg, fused, steps, 7)
    b, xb = _run_with_deadlines(cfg, pieces, steps, 7)
    for f in FIELDS:
        assert a[f].tobytes() == b[f].tobytes(), f
    assert xa.tobytes() == xb.tobytes()
    assert len(cycle.signatures) == signatures              # no compile inside a cycle
    status = a["solver_status"]
    assert (status == SolverStatus.FALLBACK).sum() == steps // 7
    assert len(calls) == steps - steps // 7                # the compiled cycle ran whenever the solve fitted
    at_box = np.isclose(np.abs(a["u"]).max(axis=1), 0.04, rtol=1e-12) & (status != SolverStatus.FALLBACK)
    assert 0 < at_box.sum() < 0.5 * steps                   # some cycles finished by the pieces' limiter


def test_a_negative_reference_index_is_refused_by_name(running):
    """k < 0 has no reference window (the table starts at k = 0): a clear error, never a short window read
    past its end by the compiled cycle."""
    ctl, _ = running
    with pytest.raises(ControlError, match=r"reference index k = -1: must be >= 0"):
        ctl.update(-1, SimpleNamespace(angle=ctl.robot.ik(ctl.reference.p0)), None)
