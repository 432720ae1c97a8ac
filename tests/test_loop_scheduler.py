"""Deadlines, overrun policy and the real-time session.

The overrun policies are driven on the simulated clock by an artificially
slow controller stand-in (it lets simulated time pass inside update()) on the
real sim drive backend; expected counts come from a separate schedule model
in units of the period.
"""
from __future__ import annotations

import dataclasses
import gc
import logging
import math
import os

import numpy as np
import pytest
import threadpoolctl

from drivers.base import DriveState
from rtctrl import config
from rtctrl.assembly import Assembly
from rtctrl.loop.clock import SimulatedClock
from rtctrl.record import SafetyCode
from rtctrl.loop.scheduler import Deadlines, RealtimeSession
from rtctrl.loop.sinks import ArraySink

T = 0.002


class SlowController:
    """Controller stand-in: zero torque; cycle k takes cost[k] periods of simulated time."""

    kind = "slow_stand_in"

    def __init__(self, clock: SimulatedClock, cost: dict[int, float]) -> None:
        self.clock = clock
        self.cost = cost
        self.calls: list[int] = []
        self.u = np.zeros(4)

    def reset(self, theta0, t0):
        self.calls.clear()

    def elapse(self, periods):
        """No state to carry."""

    def update(self, k, fb, rec):
        self.calls.append(k)
        self.clock.advance(self.cost.get(k, 0.0) * T)
        rec["u"] = self.u
        return self.u


def schedule_model(cost: dict[int, float], n: int, policy: str):
    """Reference schedule in units of T: deadline k at k + 1 (the runner starts one period ahead)."""
    t = 0.0
    k = 0
    out = []  # (k, lateness, missed, skipped_before)
    skipped = 0
    while k < n:
        start = max(t, k + 1.0)
        end = start + cost.get(k, 0.0)
        missed = end > k + 2.0
        out.append((k, start - (k + 1.0), missed, skipped))
        t = end
        if policy == "skip" and missed:
            nxt = math.floor(end)          # first deadline j + 1 > end (end is never an integer here)
            skipped = nxt - (k + 1)
            k = nxt
        else:
            skipped = 0
            k += 1
    return out


def _cfg(**loop):
    cfg = config.default()
    return dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, period=T, **loop))


def _run(policy: str, cost: dict[int, float], n: int = 60, **loop):
    cfg = _cfg(overrun=policy, **loop)
    clock = SimulatedClock()
    ctrl = SlowController(clock, cost)
    sink = ArraySink(n)
    parts = Assembly(cfg, n * T)
    drives = parts.drives()
    try:
        res = parts.run(clock=clock, drives=drives, controller=ctrl, sinks=[sink])
    finally:
        drives.shutdown()
    return res, sink.records, ctrl


COST = {10: 2.5, 30: 0.7, 31: 1.6, 45: 3.25}


@pytest.mark.parametrize("policy", ["skip", "catch_up"])
def test_overrun_policy_counts_match_the_schedule_model(policy):
    res, recs, ctrl = _run(policy, COST)
    want = schedule_model(COST, 60, policy)
    assert recs["cycle"].tolist() == [w[0] for w in want] == ctrl.calls
    assert recs["missed"].tolist() == [w[2] for w in want]
    assert recs["skipped"].tolist() == [w[3] for w in want]
    np.testing.assert_allclose(recs["lateness"], [w[1] * T for w in want], atol=1e-12)
    assert res.stats["misses"] == sum(w[2] for w in want)
    assert res.stats["skipped"] == sum(w[3] for w in want)
    assert res.reason == "completed" and res.safety == SafetyCode.OK
    if policy == "skip":
        # by hand: 2.5 T at k=10 -> miss, deadlines 11, 12 skipped; k=31 (1.6 T) -> 1 skipped; 3.25 T -> 3
        assert (res.stats["misses"], res.stats["skipped"]) == (3, 6)
        assert len(recs) == 60 - 6
    else:
        assert res.stats["skipped"] == 0 and len(recs) == 60
        assert res.stats["misses"] > 3          # the late cycles that run back to back miss too


def test_a_stall_shorter_than_the_command_age_limit_is_an_event_a_longer_one_a_stop():
    # cycle 20 takes 10.5 T = 21 ms: the drives' command is then 11.5 T old at its write (< 50 ms)
    res, recs, _ = _run("skip", {20: 10.5}, max_command_age=0.05)
    assert res.reason == "completed" and res.safety == SafetyCode.OK
    assert res.stats["misses"] == 1 and res.stats["skipped"] == 10
    assert res.stats["command_age_max"] == pytest.approx(11.5 * T) == recs["command_age"].max()
    stalls = [e for e in res.events if e[1] == "stall"]
    assert res.stalls == len(stalls) == 1 and stalls[0][3]["gap_s"] == pytest.approx(11 * T)
    assert res.stall_max == pytest.approx(11 * T)
    assert (recs["seq"] == np.arange(len(recs))).all() and recs["cycle"][-1] == 59
    # catch-up runs the late cycles back to back: many misses, but the drives always had a fresh command
    res, recs, _ = _run("catch_up", {20: 10.5}, max_command_age=0.05)
    assert res.reason == "completed" and res.stats["misses"] > 1 and len(recs) == 60
    # 30.5 T = 61 ms: the command would be 63 ms old at the write (limit 50 ms) -> no write, safety stop
    res, recs, _ = _run("skip", {20: 30.5}, max_command_age=0.05)
    assert res.reason == "safety" and res.safety == SafetyCode.COMMAND_AGE and res.safety_cycle == 20
    assert "command age 63 ms > 50 ms (loop stalled)" in res.safety_text
    assert recs["cycle"][-1] == 20 and (recs["u"][-1] == 0).all() and recs["safety"][-1] == SafetyCode.COMMAND_AGE
    assert res.final["state"] in ("INACTIVE", "FAULT")


def test_many_stalls_are_all_counted_but_their_events_are_rate_limited():
    """A host that stalls every few cycles must not flood the event ring (its overflow is lost
    data, exit 4): every stall is counted, one ``stall`` event per STALL_EVENT_SPACING at most
    (but for one 25 % longer than any before: here only the first), each carrying the count so far."""
    from rtctrl.loop.runner import STALL_EVENT_SPACING

    n = 1500                                                   # 3 s at T = 2 ms
    cost = {k: 3.5 for k in range(10, n, 7)}                   # a 3.5 T cycle every 7th: ~200 stalls
    res, recs, _ = _run("skip", cost, n=n, max_command_age=0.05)
    assert res.reason == "completed"
    events = [e for e in res.events if e[1] == "stall"]
    gaps = np.diff(recs["t_wake"])
    assert res.stalls == int((gaps > 2 * T + 1e-12).sum()) > 100
    assert 1 <= len(events) <= n * T / STALL_EVENT_SPACING + 1
    times = [e[0] for e in events]
    assert all(b - a >= STALL_EVENT_SPACING for a, b in zip(times, times[1:]))
    counts = [e[3]["stalls"] for e in events]
    assert counts == sorted(counts) and counts[0] == 1


def test_deadlines_are_absolute_and_skip_to_the_first_future_one():
    d = Deadlines(0.001, "skip")
    d.start(100.0)
    assert d.at(1000) == 100.0 + 1000 * 0.001          # multiplication, no accumulated sum
    assert d.advance(100.0 + 0.0005) == 0 and d.k == 1
    assert d.advance(d.at(4) + 1e-7) == 3 and d.k == 5  # cycle 1 ran past deadline 4 -> 2, 3, 4 skipped
    c = Deadlines(0.001, "catch_up")
    c.start(0.0)
    assert c.advance(0.5) == 0 and c.k == 1
    with pytest.raises(ValueError):
        Deadlines(0.001, "later")


def test_realtime_session_applies_restores_and_records_refusals(caplog):
    before_gc = gc.isenabled()
    before_blas = [i["num_threads"] for i in threadpoolctl.threadpool_info()]
    before_sched = os.sched_getscheduler(0)
    cpu = os.cpu_count() + 7                                   # no such CPU -> refused
    cfg = _cfg(gc="disable", realtime=dataclasses.replace(config.default().loop.realtime,
                                                          cpu=cpu, sched_fifo=True, priority=10))
    with caplog.at_level(logging.WARNING, logger="rtctrl.loop"):
        with RealtimeSession(cfg.loop) as s:
            assert not gc.isenabled() and gc.get_freeze_count() > 0
            assert all(i["num_threads"] == 1 for i in threadpoolctl.threadpool_info())
            fifo_inside = os.sched_getscheduler(0) == os.SCHED_FIFO
    facts = s.facts
    assert facts["cpu_affinity"] is False
    assert any(f"cpu affinity {cpu}" in w for w in facts["warnings"])
    assert any(f"cpu affinity {cpu}" in r.getMessage() for r in caplog.records)
    # SCHED_FIFO: applied when permitted, else a warning; either way the fact says which
    assert facts["sched_fifo"] is fifo_inside
    assert fifo_inside or any("SCHED_FIFO" in w for w in facts["warnings"])
    assert gc.isenabled() == before_gc and gc.get_freeze_count() == 0
    assert [i["num_threads"] for i in threadpoolctl.threadpool_info()] == before_blas
    assert os.sched_getscheduler(0) == before_sched


def test_bring_up_and_final_state_of_a_completed_run():
    res, recs, _ = _run("skip", {}, n=20)
    assert res.final["state"] == DriveState.INACTIVE.name
    assert res.cycles == 20 and (recs["drive_state"] == DriveState.ACTIVE).all()


def test_skipped_deadlines_pass_for_the_simulated_plant_too():
    """Time-true skip: the sim plant is stepped through the skipped periods with the held
    command, so after a stall plant time = deadline time (= the reference's index)."""
    cost = {10: 2.5, 30: 3.25}
    _, recs, _ = _run("skip", cost)
    res_c, recs_c, _ = _run("catch_up", {})
    # plant time: the records' deadline index k is the number of periods the plant has run
    assert recs["skipped"].sum() == 2 + 3
    k = recs["cycle"]
    assert (k == np.cumsum(1 + np.r_[0, recs["skipped"][1:]]) - 1).all()
    # zero torque, the robot at rest: both policies leave it where it was, whatever was skipped
    np.testing.assert_allclose(recs["theta"][-1], recs_c["theta"][-1], atol=1e-6)
