"""The loop runner on the real sim drive backend and the computed-torque controller.

Short trajectory (0.4 s of motion) so that a real-clock run stays short.
"""
from __future__ import annotations

import numpy as np
import pytest

from drivers.base import DriveState
from rtctrl import config
from rtctrl.assembly import Assembly, build_controller, run_cycles, run_length, simulate
from rtctrl.loop.clock import MonotonicClock, SimulatedClock
from rtctrl.loop.runner import StopRequest
from rtctrl.loop.sinks import ArraySink
from rtctrl.record import SafetyCode
from rtctrl.metrics import tracking_metrics

SHORT = ["trajectory.t_start=0.04", "trajectory.duration=0.4", "trajectory.t_end=0.5",
         "controller.kind=computed_torque"]


def _cfg(*extra: str):
    return config.load(None, [*SHORT, *extra])


def _run(cfg, controller=None, clock=None, stop=None, duration=None):
    clock = clock or SimulatedClock()
    controller = controller or build_controller(cfg)
    parts = Assembly(cfg, duration)
    sink = ArraySink(parts.n_cycles)
    drives = parts.drives()
    try:
        res = parts.run(clock=clock, drives=drives, controller=controller, sinks=[sink], stop=stop)
        after = drives.state
    finally:
        drives.shutdown()
    return res, sink, after


class Wrapped:
    """The real controller, with one misbehaviour at cycle ``at`` (a test stand-in)."""

    def __init__(self, inner, at: int, action):
        self.inner, self.at, self.action = inner, at, action
        self.kind = inner.kind

    def reset(self, theta0, t0):
        self.inner.reset(theta0, t0)

    def elapse(self, periods):
        self.inner.elapse(periods)

    def update(self, k, fb, rec):
        u = self.inner.update(k, fb, rec)
        if k >= self.at:
            u = self.action(k, u, rec)
        return u


def test_simulated_and_real_clock_give_the_same_control_trajectory():
    # catch_up keeps k = cycle count on a noisy machine; the miss limit is out of the way
    cfg = _cfg("loop.overrun=catch_up", "loop.max_command_age=1.0", "loop.gate_seconds=0")
    sim, s_sim, _ = _run(cfg)
    real, s_real, _ = _run(cfg, clock=MonotonicClock(cfg.loop.spin))
    a, b = s_sim.records, s_real.records
    assert sim.reason == real.reason == "completed" and len(a) == len(b) == 250
    assert np.ptp(a["y"][:, 1]) > 0.05 and np.abs(a["u"]).max() > 0.01   # the robot really moved
    for field in ("theta", "y", "xhat", "r", "u"):
        np.testing.assert_array_equal(a[field], b[field], err_msg=field)
    assert (a["lateness"] == 0).all() and (b["lateness"] >= 0).all()
    assert (b["t_wake"][1:] > b["t_wake"][:-1]).all()


def test_simulate_records_every_cycle_and_its_live_tracking_matches_the_records():
    cfg = _cfg()
    plants = []
    res = simulate(cfg, plant_hook=lambda p: plants.append(p) or p)
    assert res.reason == "completed" and len(res.records) == res.cycles == 250
    assert len(plants) == 1 and plants[0].k >= 250          # the hooked plant is the one that ran
    # the live figures are RMS and max of |y - r| (m): plain numpy over the records, and rtctrl.metrics (mm)
    e = res.records["y"] - res.records["r"]
    assert res.tracking_rms == pytest.approx(np.linalg.norm(e) / np.sqrt(len(e)), rel=1e-12)
    assert res.tracking_max == pytest.approx(max(float(np.linalg.norm(row)) for row in e), rel=1e-12)
    m = tracking_metrics(res.records, cfg.loop.period, None)
    assert res.tracking_rms * 1e3 == pytest.approx(m["e_norm_rms_all"], rel=1e-12)
    assert res.tracking_max * 1e3 == pytest.approx(m["e_norm_max_all"], rel=1e-12)
    assert res.final["state"] == "INACTIVE" and res.final["torque"] == [0.0] * 4


def test_an_exception_in_update_quick_stops_and_does_not_escape():
    cfg = _cfg()

    def boom(k, u, rec):
        raise ZeroDivisionError("injected\nsecond line")

    res, sink, after = _run(cfg, Wrapped(build_controller(cfg), 40, boom))
    recs = sink.records
    assert res.reason == "safety" and res.safety == SafetyCode.EXCEPTION and res.safety_cycle == 40
    assert "ZeroDivisionError" in res.safety_text and "injected | second line" in res.safety_text
    assert "\n" not in res.safety_text                     # the daemon prints it as one line
    assert recs["cycle"][-1] == 40 and recs["safety"][-1] == SafetyCode.EXCEPTION
    assert (recs["u"][-1] == 0).all() and (recs["safety"][:-1] == 0).all()
    assert after in (DriveState.INACTIVE, DriveState.FAULT)
    kinds = [e[1] for e in sink.events]
    assert "exception" in kinds and "safety" in kinds
    assert any(e[1] == "drive" and e[3]["code"] == "quick_stop" for e in sink.events)
    assert res.final["torque"] == [0.0] * 4


def test_a_non_finite_command_never_reaches_the_drives():
    cfg = _cfg()
    res, sink, _ = _run(cfg, Wrapped(build_controller(cfg), 25, lambda k, u, rec: u * np.nan))
    assert res.safety == SafetyCode.NONFINITE and res.safety_cycle == 25
    assert np.isfinite(res.final["angle"]).all() and res.final["torque"] == [0.0] * 4


def _offset(first: int, last: int = 10**9, dx: float = 0.2):
    """A misbehaviour: the estimate ``dx`` m off the measurement in cycles first..last."""
    def action(k, u, rec):
        if k <= last:
            rec["xhat"][0] += dx
        return u
    return action


def test_estimator_divergence_is_one_rule_of_distance_and_persistence():
    cfg = _cfg()
    n = cfg.loop.divergence_cycles
    res, sink, _ = _run(cfg, Wrapped(build_controller(cfg), 30, _offset(30)))
    assert res.safety == SafetyCode.ESTIMATOR_DIVERGED and res.safety_cycle == 30 + n - 1
    assert f"for {n} cycles" in res.safety_text
    assert sink.records["safety"][-1] == SafetyCode.ESTIMATOR_DIVERGED and (sink.records["u"][-1] == 0).all()
    # a shorter excursion is not a divergence
    res, _, _ = _run(cfg, Wrapped(build_controller(cfg), 30, _offset(30, 30 + n - 2)))
    assert res.reason == "completed" and res.divergence_warnings == 0
    # a non-finite estimate trips at once
    res, _, _ = _run(cfg, Wrapped(build_controller(cfg), 30, _offset(30, dx=np.nan)))
    assert res.safety == SafetyCode.ESTIMATOR_DIVERGED and res.safety_cycle == 30
    assert "not finite" in res.safety_text


def test_estimator_divergence_warns_instead_when_configured():
    cfg = _cfg("loop.on_divergence=warn", "loop.divergence_cycles=5")
    res, sink, _ = _run(cfg, Wrapped(build_controller(cfg), 200, _offset(200)))
    assert res.reason == "completed" and res.divergence_warnings == 250 - 204    # cycles 204..249
    warnings = [e for e in sink.events if e[1] == "estimator"]
    assert len(warnings) == 1 and warnings[0][3]["cycle"] == 204      # one event, at the first warning


def test_a_stop_request_ends_the_run_with_zero_torque():
    cfg = _cfg()
    stop = StopRequest()

    def request(k, u, rec):
        stop.set("test stop")
        return u

    res, sink, after = _run(cfg, Wrapped(build_controller(cfg), 100, request), stop=stop)
    assert res.reason == "stopped" and res.cycles == 101 and res.safety == SafetyCode.OK
    assert res.final["state"] == "INACTIVE" and res.final["torque"] == [0.0] * 4
    assert any(e[1] == "stop" and e[2] == "test stop" for e in sink.events)


class Mailbox:
    """Stand-in for the sidecar's command mailbox (Sidecar.poll_command / reply), one command at cycle ``at``."""

    def __init__(self, verbs_at: dict[int, str]):
        from rtctrl.telemetry.commands import Command

        self.pending = {k: Command(i + 1, v) for i, (k, v) in enumerate(verbs_at.items())}
        self.polls = 0
        self.replies = []
        self.lost = False
        self.lost_since = None
        self.heartbeat = 0                  # a live sidecar's count: it advances with every poll

    def poll_command(self):
        cmd = self.pending.pop(self.polls, None)
        self.polls += 1
        self.heartbeat += 1
        return cmd

    def reply(self, cmd, ok, text):
        self.replies.append((cmd.verb, ok, text))


def _command_run(cfg, box, controller=None, n=1000):
    parts = Assembly(cfg)
    drives = parts.drives()
    sink = ArraySink(n)
    try:
        res = parts.run(clock=SimulatedClock(), drives=drives, controller=controller or parts.controller(),
                        sinks=[sink], commands=box)
    finally:
        drives.shutdown()
    return res, sink


def _dist_mm(text: str) -> float:
    return float(text.split(" mm from")[0].rsplit(" ", 1)[1])


def test_command_plane_pauses_holds_restarts_the_trajectory_and_stops():
    from rtctrl.model import Robot
    from rtctrl.model.trajectory import Reference

    cfg = _cfg()
    ref, robot, Ts = Reference(cfg.trajectory), Robot(cfg.robot), cfg.loop.period
    # t_start = 0.04 s = cycle 20: disabled at 10 (robot at p0 at rest), enabled at 30, restarted at 40;
    # the trajectory (250 cycles) then ends at cycle 290 and holds its end; a restart there is refused
    box = Mailbox({5: "start_trajectory", 10: "disable", 15: "disable", 30: "enable", 35: "enable",
                   40: "start_trajectory", 300: "start_trajectory", 310: "fault_reset", 700: "stop"})
    res, sink = _command_run(cfg, box)
    assert [(v, ok) for v, ok, _ in box.replies] == [
        ("start_trajectory", False), ("disable", True), ("disable", False), ("enable", True), ("enable", False),
        ("start_trajectory", True), ("start_trajectory", False), ("fault_reset", False), ("stop", True)]
    assert "already running" in box.replies[0][2] and "needs ACTIVE" in box.replies[2][2]
    assert res.reason == "stopped" and res.safety == SafetyCode.OK and res.cycles == 700
    assert res.final["state"] == "INACTIVE" and res.final["torque"] == [0.0] * 4
    recs = sink.records
    assert len(recs) == 700 and (recs["cycle"] == np.arange(700)).all()    # the loop ran on past the end
    state = recs["drive_state"][:, 0]
    assert (state[10:30] == DriveState.INACTIVE).all() and (recs["u"][10:30] == 0).all()
    assert (state[:10] == DriveState.ACTIVE).all() and (state[30:] == DriveState.ACTIVE).all()
    # the reference follows the trajectory clock: cycle k of 40..289 plays t = (k - 40) Ts
    for k in (40, 41, 100, 200, 289):
        np.testing.assert_array_equal(recs["r"][k], ref.sample((k - 40) * Ts)[0])
    assert np.ptp(recs["r"][40:290, 1]) > 0.05
    # before: held at p0 (clock frozen at 10 from the disable to the restart); after: held at the end
    np.testing.assert_array_equal(recs["r"][:40], np.tile(ref.p0, (40, 1)))
    p_end = ref.sample(ref.t_end)[0]
    np.testing.assert_array_equal(recs["r"][290:], np.tile(p_end, (410, 1)))
    assert np.linalg.norm(recs["y"][31:40] - ref.p0, axis=1).max() < 1e-3       # the enabled robot holds p0
    assert np.linalg.norm(recs["y"][-1] - p_end) < 1e-3 and np.abs(recs["u"][291:]).max() > 0
    # the refusal names the distance of the tool from the start: FK of that cycle's angles
    d = np.linalg.norm(robot.fk(recs["theta"][299]) - ref.p0) * 1e3
    assert d > 5 and _dist_mm(box.replies[6][2]) == pytest.approx(d, abs=0.06)
    assert any(e[1] == "trajectory" and e[3]["cycle"] == 290 for e in sink.events)
    assert res.stats["cycles"] == 700                                # the statistics count every cycle


def test_command_plane_survives_a_safety_trip_until_fault_reset():
    cfg = _cfg()
    once = []

    def nan_once(k, u, rec):                     # one non-finite command at trajectory cycle 10
        if once:
            return u
        once.append(k)
        return u * np.nan

    box = Mailbox({20: "enable", 30: "fault_reset", 40: "enable", 50: "start_trajectory", 400: "stop"})
    res, sink = _command_run(cfg, box, Wrapped(build_controller(cfg), 10, nan_once))
    assert [(v, ok) for v, ok, _ in box.replies] == [("enable", False), ("fault_reset", True), ("enable", True),
                                                      ("start_trajectory", True), ("stop", True)]
    assert "fault_reset first" in box.replies[0][2]
    assert res.reason == "stopped" and res.safety == SafetyCode.OK and res.cycles == 400
    recs = sink.records
    assert once == [10] and (recs["safety"][:10] == 0).all()
    assert (recs["safety"][10:30] == SafetyCode.NONFINITE).all() and (recs["safety"][30:] == 0).all()
    assert (recs["u"][10:40] == 0).all() and (recs["drive_state"][11:40] != DriveState.ACTIVE).all()
    assert [e[3]["cycle"] for e in sink.events if e[1] == "safety"] == [10]
    # after the reset and enable the trajectory runs from its start (cycle 50) to its end, and holds it
    from rtctrl.model.trajectory import Reference

    ref = Reference(cfg.trajectory)
    np.testing.assert_array_equal(recs["r"][150], ref.sample(100 * cfg.loop.period)[0])
    assert np.linalg.norm(recs["y"][-1] - ref.sample(ref.t_end)[0]) < 1e-3


def test_a_sidecar_lost_while_a_trip_waits_for_fault_reset_ends_the_run():
    """Tripped, the command plane waits for fault_reset; the sidecar then dies: no fault_reset nor stop can
    come any more, so the run ends (safety) instead of reading the drives for ever."""
    import time

    class DiesLater(Mailbox):
        def poll_command(self):
            if self.polls == 60:                 # long after the trip at cycle 10
                self.lost, self.lost_since = True, time.monotonic() - 10.0
            return super().poll_command()

    class Bounded(ArraySink):                     # a loop that reads for ever is stopped, and fails below
        def push(self, rec):
            super().push(rec)
            if len(self.records) >= 5000:
                stop.set("test bound")

    cfg = _cfg()
    stop = StopRequest()
    parts = Assembly(cfg)
    drives = parts.drives()
    sink = Bounded(5000)
    try:
        res = parts.run(clock=SimulatedClock(), drives=drives, sinks=[sink], stop=stop, commands=DiesLater({}),
                        controller=Wrapped(build_controller(cfg), 10, lambda k, u, rec: u * np.nan))
    finally:
        drives.shutdown()
    assert not stop.requested and res.reason == "safety" and res.safety == SafetyCode.NONFINITE
    assert res.safety_cycle == 10
    safety = [e for e in sink.events if e[1] == "safety"]
    assert len(safety) == 2 and safety[1][3]["name"] == "sidecar_lost" and "(dead)" in safety[1][2]
    assert res.final["state"] in ("INACTIVE", "FAULT") and res.final["torque"] == [0.0] * 4


def test_a_drive_fault_during_the_final_deactivate_makes_the_run_a_safety_stop():
    """A drive faults while the completed run's deactivate runs (it raises, as the CAN master's does on a
    faulted drive): the quick stop that follows succeeds, the next read finds the fault (FAULT): no trip
    says why, so the run's end is a safety stop, not 'completed'."""
    from drivers.base import DriveWiring
    from rtctrl.errors import DriveFaultError
    from sim_hw.sim_drive import SimDriveSet

    class FaultsOnDeactivate(SimDriveSet):
        broken = False

        def _deactivate(self):
            self.broken = True
            raise DriveFaultError("drive 2 faulted during the disable")

        def _read(self):
            fb = super()._read()
            fb.fault[1] = self.broken
            return fb

    cfg = _cfg("trajectory.t_end=0.1")
    parts = Assembly(cfg)
    drives = FaultsOnDeactivate.open(cfg.drives, DriveWiring(period=parts.period, torque_limit=cfg.robot.u_max,
                                                             plant_factory=parts.plant))
    try:
        res = parts.run(clock=SimulatedClock(), drives=drives, controller=parts.controller())
    finally:
        drives.shutdown()
    assert res.reason == "safety" and res.safety == SafetyCode.DRIVE_FAULT and res.final["state"] == "FAULT"
    assert res.final["fault"] == [False, True, False, False]
    assert "after the stop action of a completed run" in res.safety_text


def test_a_stop_action_that_fails_at_the_end_makes_the_run_a_safety_stop():
    """The run completed, but its stop action failed (the drives are FAULT, their state unknown): not a
    clean 'completed' (exit 0) but a safety stop, with the event."""
    from drivers.base import DriveWiring
    from sim_hw.sim_drive import SimDriveSet

    class DeactivateFails(SimDriveSet):
        def _deactivate(self):
            raise OSError("bus gone")

        def _quick_stop(self):                   # _safe's fallback fails too
            raise OSError("bus gone")

    cfg = _cfg("trajectory.t_end=0.1")
    parts = Assembly(cfg)
    drives = DeactivateFails.open(cfg.drives, DriveWiring(period=parts.period, torque_limit=cfg.robot.u_max,
                                                          plant_factory=parts.plant))
    sink = ArraySink(parts.n_cycles)
    try:
        res = parts.run(clock=SimulatedClock(), drives=drives, controller=parts.controller(), sinks=[sink])
    finally:
        drives.shutdown()
    assert res.reason == "safety" and res.safety == SafetyCode.DRIVE_FAULT and res.final["state"] == "FAULT"
    assert "after the stop action of a completed run" in res.safety_text
    assert [e[3]["quick_stop_error"] for e in sink.events if e[1] == "safety"] == ["OSError: bus gone"]


def test_a_trip_not_reset_ends_the_command_run_as_a_safety_stop():
    cfg = _cfg()
    box = Mailbox({30: "stop"})
    res, sink = _command_run(cfg, box, Wrapped(build_controller(cfg), 10, lambda k, u, rec: u * np.nan))
    assert box.replies == [("stop", True, "stopping")]
    assert res.reason == "safety" and res.safety == SafetyCode.NONFINITE and res.safety_cycle == 10
    assert res.cycles == 30 and (sink.records["u"][10:] == 0).all()


def test_progress_is_reported_about_once_per_second_of_loop_time():
    calls = []
    res = simulate(_cfg(), duration=2.1, progress=lambda k, n: calls.append((k, n)))
    assert res.cycles == 1050 and calls == [(499, 1050), (999, 1050)]


def test_run_length_takes_the_duration_then_loop_duration_then_the_trajectory_end():
    cfg = _cfg()
    assert run_length(cfg) == cfg.trajectory.t_end == 0.5 and run_cycles(cfg) == 250
    assert run_length(cfg, 2.1) == 2.1 and run_cycles(cfg, 2.1) == 1050
    cfg = _cfg("loop.duration=0.3")
    assert run_length(cfg) == 0.3 and run_length(cfg, 0.7) == 0.7 and run_cycles(cfg) == 150


class Busy:
    """The real controller, made ``extra`` s slower per update by spinning on the real clock."""

    def __init__(self, inner, extra: float):
        self.inner, self.extra, self.kind = inner, extra, inner.kind

    def reset(self, theta0, t0):
        self.inner.reset(theta0, t0)

    def elapse(self, periods):
        self.inner.elapse(periods)

    def update(self, k, fb, rec):
        import time

        end = time.monotonic() + self.extra
        while time.monotonic() < end:
            pass
        return self.inner.update(k, fb, rec)


def test_the_start_up_gate_refuses_a_period_the_platform_cannot_hold():
    from rtctrl.errors import TimingError

    cfg = _cfg("loop.gate_seconds=0.05")
    parts = Assembly(cfg)
    drives = parts.drives()
    try:
        with pytest.raises(TimingError, match=r"cannot hold loop.period = 2 ms: median work .* loop.allow_degraded"):
            parts.run(clock=MonotonicClock(cfg.loop.spin), drives=drives, controller=Busy(parts.controller(), 0.003))
        assert drives.state == DriveState.INACTIVE              # never enabled
    finally:
        drives.shutdown()
    # allow_degraded: the run goes on, and its certificate says what the gate found
    cfg = _cfg("loop.gate_seconds=0.05", "loop.allow_degraded=true", "loop.max_command_age=1.0",
               "trajectory.t_end=0.05")
    parts = Assembly(cfg)
    drives = parts.drives()
    try:
        sink = ArraySink(parts.n_cycles)
        res = parts.run(clock=MonotonicClock(cfg.loop.spin), drives=drives,
                        controller=Busy(parts.controller(), 0.003), sinks=[sink])
    finally:
        drives.shutdown()
    cert = res.certificate
    assert res.reason == "completed" and cert is not None and cert["holds"] is False
    assert cert["work_p50"] > cfg.loop.period and cert["cycles"] >= 1 and "policy" in cert["platform"]
    assert any(e[1] == "certificate" and e[3]["holds"] is False for e in sink.events)
    # statistics count from the enable: the gate's cycles are not in them
    assert res.stats["cycles"] == len(sink.records) == res.cycles


def test_no_gate_on_a_simulated_clock():
    res, _, _ = _run(_cfg())
    assert res.certificate is None and not any(e[1] == "certificate" for e in res.events)


def _slow_solve_run(cfg, gains, slow, follow_plan=True):
    """A simulated-clock run in which the MPC's solves take 3 periods while t is in ``slow``."""
    parts = Assembly(cfg)
    ctl = parts.controller(gains=gains)
    if not follow_plan:
        ctl.anytime.N = 0                  # no plan to follow: every fallback is the static law
    clock = SimulatedClock()

    def slowed(fn):
        def timed(*args):
            if slow[0] <= clock.now() < slow[1]:
                clock.advance(3 * cfg.loop.period)
            return fn(*args)
        return timed

    ctl.problem.solve = slowed(ctl.problem.solve)       # the solve of the pieces
    assert ctl._cycle is not None                       # ... and the compiled cycle's (rtctrl.control.cycle)
    ctl._cycle = slowed(ctl._cycle)
    drives = parts.drives()
    sink = ArraySink(parts.n_cycles)
    try:
        res = parts.run(clock=clock, drives=drives, controller=ctl, sinks=[sink])
    finally:
        drives.shutdown()
    return res, sink.records


def test_the_mpc_falls_back_when_its_solve_would_miss_the_deadline():
    """On the simulated clock the solves are made to take 3 periods for a while: once the
    measured budget no longer fits, the cycles follow the last plan with K_x feedback (or,
    past its horizon, the static H_a law u = K_x x + K_r r) instead (solver_status FALLBACK)
    and do not miss; when the solves are fast again the budget decays and the MPC comes back.
    Following the plan keeps the MPC's preview: it tracks closer to the undisturbed run than
    the static law does."""
    from control_fixtures import classical_gains
    from rtctrl.control.ha_laws import ReferenceLaw
    from rtctrl.control.torque_limits import saturate
    from rtctrl.record import SolverStatus

    # an S the controller can track (the short test S of 0.4 s saturates the torques)
    cfg = _cfg("controller.kind=mpc_ha_reference", "trajectory.t_start=0.1", "trajectory.duration=2.0",
               "trajectory.t_end=2.2")
    gains = classical_gains(cfg)
    slow = (0.6, 1.2)                      # s of simulated time in which a solve takes 3 periods
    res, recs = _slow_solve_run(cfg, gains, slow)
    fell = recs["solver_status"] == SolverStatus.FALLBACK
    assert res.reason == "completed" and fell.any() and res.stats["fallbacks"] == int(fell.sum())
    assert recs["missed"].any() and not recs["missed"][fell].any()      # slow solves miss, fallbacks do not
    in_slow = (recs["t_deadline"] >= slow[0]) & (recs["t_deadline"] < slow[1])
    assert fell[in_slow].sum() > recs["missed"][in_slow].sum()            # fallbacks replaced misses
    assert not fell[-1]                                                    # the solve came back

    _, static = _slow_solve_run(cfg, gains, slow, follow_plan=False)
    fell_s = static["solver_status"] == SolverStatus.FALLBACK
    law = ReferenceLaw(gains.K_x, gains.K_r)
    for rec in static[fell_s][:20]:        # without a plan the fallback is exactly the static law
        u = law(rec["xhat"], rec["r"], np.zeros(4))
        saturate(u, cfg.robot.u_max)
        np.testing.assert_allclose(rec["u"], u, rtol=1e-12, atol=1e-15)
    _, quiet = _slow_solve_run(cfg, gains, (0.0, 0.0))
    assert not (quiet["solver_status"] == SolverStatus.FALLBACK).any()

    def err(r):                            # RMS tracking error over the slow window
        w = (r["t_deadline"] >= slow[0]) & (r["t_deadline"] < slow[1])
        return np.sqrt(np.mean(np.sum((r["y"][w] - r["r"][w]) ** 2, axis=1)))

    # measured: quiet 0.27 mm, following the plan 0.72 mm, the static law 13 mm (its K_r lags)
    assert err(recs) - err(quiet) < 0.1 * (err(static) - err(quiet))


def test_statistics_past_the_trajectory_stay_right():
    """With the command plane the loop runs on past the planned cycles: its live statistics
    (log-spaced histograms past the exact buffer) agree with the exact ones of the records,
    compute percentiles included (issue: a p99 that equalled the max, compute 'n/a')."""
    from rtctrl.loop.stats import LOG_RATIO, deadline_stats

    cfg = _cfg()
    parts = Assembly(cfg)
    clock = SimulatedClock()
    rng = np.random.default_rng(3)

    def spend(k, u, rec):                 # each update costs a random 5..80 % of a period
        clock.advance(rng.uniform(0.05, 0.8) * cfg.loop.period)
        return u

    box = Mailbox({900: "stop"})
    drives = parts.drives()
    sink = ArraySink(1000)
    try:
        res = parts.run(clock=clock, drives=drives, controller=Wrapped(parts.controller(), 0, spend),
                        sinks=[sink], commands=box)
    finally:
        drives.shutdown()
    live, exact = res.stats, deadline_stats(sink.records)
    assert res.cycles == 900 > parts.n_cycles and live["percentiles"] == "histogram"
    for name in ("compute", "total"):
        for key, q in (("p50", 50), ("p99", 99)):
            higher = float(np.percentile(sink.records["d_" + name], q, method="higher"))
            assert exact[f"{name}_{key}"] * (1 - 1e-9) <= live[f"{name}_{key}"] <= higher * LOG_RATIO, (name, key)
        assert live[f"{name}_p99"] < live[f"{name}_max"] == exact[f"{name}_max"]
    assert live["cycles"] == exact["cycles"] and live["misses"] == exact["misses"]


def test_a_lost_sidecar_stops_the_robot_when_the_command_plane_is_on():
    """With the command plane on, a dead sidecar means no remote stop: after telemetry.sidecar_grace
    the loop stops the robot itself (safety stop sidecar_lost) and ends the run."""
    import time

    class Dying(Mailbox):
        def poll_command(self):
            if self.polls == 300:
                self.lost, self.lost_since = True, time.monotonic() - 10.0   # gone long ago
            return super().poll_command()

    res, sink = _command_run(_cfg(), Dying({}))
    assert res.reason == "safety" and res.safety == SafetyCode.SIDECAR_LOST and res.safety_cycle == 300
    assert "(dead): the command plane (remote stop) is gone" in res.safety_text
    assert res.final["state"] in ("INACTIVE", "FAULT") and res.final["torque"] == [0.0] * 4


def test_a_hung_sidecar_stops_the_robot_after_the_grace_and_a_restart_within_it_does_not():
    """A sidecar that is alive but silent (SIGSTOP, a stuck disk: its heartbeat stops) is as lost as
    a dead one once telemetry.sidecar_grace has passed: safety stop, whatever its watcher's own (10 s)
    hang timeout. A restart shorter than the grace (dead, then back with a new heartbeat) ends
    nothing: the run goes on to the stop command."""
    import time

    class Hung(Mailbox):
        def poll_command(self):
            if 300 <= self.polls < 300_000:      # (then a stop: a loop that never trips ends, and fails below)
                self.polls += 1                  # polled, but the heartbeat stands still
                return None
            return super().poll_command()

    res, _ = _command_run(_cfg("telemetry.sidecar_grace=0.05"), Hung({300_000: "stop"}))
    assert res.reason == "safety" and res.safety == SafetyCode.SIDECAR_LOST and res.safety_cycle > 300
    assert "no live sidecar for more than 0.05 s (silent)" in res.safety_text

    class Restarted(Mailbox):
        reads = 0                                # the loop reads the heartbeat once per cycle

        @property
        def heartbeat(self):
            self.reads += 1
            if self.reads == 300:                # dies: no heartbeat, the loop does not poll a lost mailbox
                self.lost, self.lost_since = True, time.monotonic()
            elif self.reads == 320:              # back: a new sidecar, counting from its own start
                self.lost, self.lost_since = False, None
            return 299 if 300 <= self.reads < 320 else self.reads

        @heartbeat.setter
        def heartbeat(self, value):
            pass

    res, _ = _command_run(_cfg(), Restarted({400: "stop"}))
    assert res.reason == "stopped" and res.safety == SafetyCode.OK and res.cycles > 400


def test_a_restart_has_the_whole_grace_for_its_first_heartbeat():
    """The dead rule and the silent rule each have the whole telemetry.sidecar_grace: a restart dead for
    0.6 of it, then silent for another 0.6 (its first heartbeat waits for the backlog) stops nothing. Found
    with a real SIGKILLed sidecar (docs/reliability.md): back after 1.65 s of the 2 s grace, silent 0.34 s
    more, and the loop stopped the robot (sidecar_lost, silent), counting the silence from the dead
    sidecar's last heartbeat."""
    import time

    grace = 1.0

    def sleep_until(t):                          # the stimulus: real time passes inside one cycle
        while (left := t - time.monotonic()) > 0:
            time.sleep(left)

    class SlowRestart(Mailbox):
        reads = 0                                # the loop reads the heartbeat once per cycle, after lost_since
        back = 0.0

        @property
        def heartbeat(self):
            self.reads += 1
            r = self.reads
            if r == 300:                         # dies
                self.lost, self.lost_since = True, time.monotonic()
            elif r == 301:                       # dead (this cycle's check sees it) for 0.6 of the grace
                sleep_until(self.lost_since + 0.6 * grace)
            elif r == 302:                       # back, ready
                self.lost, self.lost_since, self.back = False, None, time.monotonic()
            elif r == 303:                       # its first batch: silent for another 0.6 of the grace
                sleep_until(self.back + 0.6 * grace)
            return 299 if 300 <= r <= 304 else r

        @heartbeat.setter
        def heartbeat(self, value):
            pass

    res, _ = _command_run(_cfg(f"telemetry.sidecar_grace={grace}"), SlowRestart({400: "stop"}))
    assert res.reason == "stopped" and res.safety == SafetyCode.OK and res.cycles > 400, res.safety_text


@pytest.mark.parametrize("scenario, stop_by", [
    ("hung at 1 s", 3.0),                         # alive and silent: one grace after its last heartbeat
    ("hung at 1 s, dead at 2.9 s, back at 4.8 s", 3.0),   # measured from its last heartbeat, not its death
    ("crash loop: back 1.5 s after each death, one heartbeat, dead 1.5 s later", 4.5),
    ("dead at 1 s, back at 2.65 s, first heartbeat at 3.0 s", None),   # the restart of the real sidecar
])
def test_the_command_plane_is_lost_one_grace_after_the_last_sign_of_life(monkeypatch, scenario, stop_by):
    """check_mailbox on a clock of 2 ms cycles, grace 2 s: each heartbeat, and a restarted sidecar's
    return, is a sign of life; no sign of life for the grace stops the robot, whatever happened in
    between. Was (a review, 18 Dec, of the rule that counted a restart's silence from its return only):
    a sidecar that hung, then died and came back stopped the robot 5.8 s after its last heartbeat, a
    crash loop only after (restarts + 1) graces."""
    import time

    from rtctrl.loop.runner import CommandPlane, _CommandPlane

    clock = [0.0]
    monkeypatch.setattr(time, "monotonic", lambda: clock[0])

    class Box:
        lost_since = None
        heartbeat = 0

    box = Box()
    plane = _CommandPlane(CommandPlane(box, lambda theta: 0.0, grace=2.0), None, None, None, None)

    def state(t):                                  # (lost_since, beating) of the scenario at time t
        if scenario.startswith("hung at 1 s, dead"):
            return (2.9 if 2.9 <= t < 4.8 else None), t < 1.0 or 4.8 <= t < 4.802
        if scenario.startswith("hung"):
            return None, t < 1.0
        if scenario.startswith("crash loop"):      # dies at 1, 4, 7 ...; back 1.5 s later, one beat, dies again
            if t < 1.0:
                return None, True
            phase, start = (t - 1.0) % 3.0, 1.0 + 3.0 * ((t - 1.0) // 3.0)
            return (start if phase < 1.5 else None), 1.5 <= phase < 1.502
        return (1.0 if 1.0 <= t < 2.65 else None), t < 1.0 or t >= 3.0

    stopped_at = None
    for k in range(6000):                          # 12 s
        t = clock[0] = k * 0.002
        since, beating = state(t)
        box.lost_since = since
        if beating:
            box.heartbeat += 1
        code, text = plane.check_mailbox()
        if code != SafetyCode.OK:
            stopped_at = t
            break
    if stop_by is None:
        assert stopped_at is None, (scenario, stopped_at, text)
    else:
        assert stopped_at is not None and stopped_at <= stop_by + 0.01, (scenario, stopped_at)


def test_a_stop_command_during_the_start_up_gate_is_taken_and_the_drives_are_never_enabled():
    """The gate polls the mailbox: a stop ends the run before the enable (0 cycles, drives never
    enabled, the stop answered); another verb is refused with the reason."""
    cfg = _cfg("loop.gate_seconds=0.2", "loop.allow_degraded=true")
    box = Mailbox({0: "enable", 3: "stop"})
    parts = Assembly(cfg)
    drives = parts.drives()
    try:
        res = parts.run(clock=MonotonicClock(cfg.loop.spin), drives=drives, controller=parts.controller(),
                        commands=box)
        assert drives.state == DriveState.INACTIVE
    finally:
        drives.shutdown()
    assert res.reason == "stopped" and res.cycles == 0
    assert box.replies == [("enable", False, "enable refused: the start-up gate is running (only stop is taken)"),
                           ("stop", True, "stopping: the drives are not enabled")]
    assert not any(text == "INACTIVE -> ACTIVE" for _t, kind, text, _d in res.events if kind == "drive")
