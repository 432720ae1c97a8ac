"""The control loop: one code path for the daemon, offline simulation and tests.

:func:`run` executes, on absolute deadlines t0 + k*T of the given clock,
strictly ``drives.read() -> controller.update() -> drives.write()`` per
cycle, fills one preallocated :data:`~rtctrl.record.CYCLE_DTYPE` record,
hands it to every sink, updates the live :class:`~rtctrl.loop.stats.DeadlineStats`
and asks the :class:`~rtctrl.loop.supervisor.Supervisor` whether to stop.
With a :class:`~rtctrl.loop.clock.SimulatedClock` nothing sleeps, so the
maths is the same as on the real clock (a test checks it).

The hot path does no logging and no I/O; the records it touches are
preallocated; the only Python objects it creates are small numpy views and
floats. It ends in one of three ways (``RunResult.reason``):

``completed``  the trajectory (or ``duration``) ran out -> ``drives.deactivate()``
               (zero torque, disabled);
``stopped``    a stop was requested (signal, ``stop`` command) -> ``drives.quick_stop()``
               (a stop before the drives were enabled: they never are, 0 cycles);
``safety``     the supervisor tripped (fault, stale feedback, divergence, the drives'
               command older than ``loop.max_command_age``, a lost sidecar with the
               command plane on, an exception in read/update/write) ->
               ``drives.quick_stop()`` in that same cycle, ``safety`` set in the record,
               one event; or the drives are FAULT after the stop action of a completed or
               stopped run (it failed: their state is unknown), one event.

Time-true overrun (``loop.overrun: skip``, the default): after a cycle that ends past
the next deadline the passed deadlines are skipped and counted, the drives and the
controller are told (``elapse``: the sim plant and the estimate are carried through
them with the held command), and the trajectory clock jumps with the deadlines. A gap
between two wake-ups longer than two periods is an event ``stall``; only the command
age stops the robot.

The controller runs on a trajectory clock ``k_traj`` (``controller.update(k_traj, ...)``),
which advances with the deadlines while the trajectory runs and the drives are
ACTIVE. The reference is constant before its start and after its end, so a
clock that stands still holds the robot there.

**Command plane** (``commands`` given, ``telemetry.commands``): the loop does
not end at the trajectory's end, on ``disable`` or on a safety trip; it reads
the drives every cycle (controller update and write only while they are
ACTIVE; ``u`` = 0 in the other records, whose y / xhat / r keep the last
controlled cycle's values) until ``stop`` or a signal, or until the sidecar serving
the mailbox is lost (``telemetry.sidecar_grace``: dead, or silent) -- also while a trip
waits for ``fault_reset``, which could then never come. It starts as without
the plane: drives enabled, trajectory running. During the start-up gate only ``stop``
is taken. The verbs
(:func:`rtctrl.command_rules.refusal` says when each is allowed):

``disable``           ``drives.deactivate()``; the trajectory clock stops.
``enable``            ``controller.reset(angles)`` (estimate at rest at the measured
                      pose, law state cleared), ``drives.activate()``; the robot holds
                      the reference of the stopped clock. Exact where the reference is
                      at rest (before the start, after the end); stopped in mid-motion,
                      the frozen sample still carries the motion's velocity /
                      preview, so the hold sits off that point (computed torque by
                      (kd v_d + a_d) / kp).
``start_trajectory``  only with the tool within :data:`~rtctrl.command_rules.START_TOLERANCE` of the
                      trajectory's start (there is no move to the start): the clock
                      restarts from 0, the trajectory runs to its end, then holds.
``fault_reset``       after a trip (quick stop as always, event recorded, the loop
                      keeps reading): ``drives.fault_reset()`` when FAULT and
                      :meth:`Supervisor.clear`; then ``enable`` works again.
``stop``              ends the run (``stopped``, or ``safety`` while a trip is not reset).

``enable`` and ``fault_reset`` wait for the drives and rebuild the controller's
state (not RT): that cycle is late.

No exception from read / update / write escapes :func:`run`.

The loop knows its parts only through the protocols of :mod:`rtctrl.protocols`; the
composition root (:mod:`rtctrl.assembly`) builds them and the run's length.
"""
from __future__ import annotations

import dataclasses
import math
import os
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from drivers.base import DriveState
from rtctrl.budget import TimeBudget
from rtctrl.command_rules import START_TOLERANCE, refusal
from rtctrl.errors import DriveStateError, TimingError
from rtctrl.loop.scheduler import Deadlines, RealtimeSession
from rtctrl.loop.settings import LoopConfig
from rtctrl.loop.sinks import ArraySink
from rtctrl.loop.stats import CHUNK as STATS_CHUNK, DeadlineStats
from rtctrl.loop.supervisor import Supervisor
from rtctrl.protocols import Clock, CommandSource, Controller, DriveSet, RecordSink
from rtctrl.record import SAFETY, SafetyCode, SolverStatus, new_records

#: Exact-percentile buffer of the live statistics (cycles); beyond it the
#: live percentiles come from the histogram (24 bytes per cycle).
_KEEP_MAX = 2_000_000
#: Controller calls before the first cycle (results discarded, estimate reset after them).
_WARM_UP = 3
#: Noted cycles from which the loop accounts its statistics (:meth:`DeadlineStats.flush`) where
#: a cycle leaves the time for it, one chunk at a time (on the simulated clock, which has no
#: deadline to keep: all of them at once, a quarter of the cost per cycle; the same statistics).
_STATS_FLUSH_AT = 256
#: Extra periods after the stop during which the final drive states are read.
_SETTLE_CYCLES = 5
#: The record fields the loop fills every cycle with one tuple store, in this order.
_TIMING_FIELDS = ("cycle", "seq", "command_age", "t_deadline", "t_wake", "lateness", "d_read", "d_compute",
                  "d_write", "d_total", "missed", "skipped")
#: s, at most one ``stall`` event per this interval, except for a stall 25 % longer than any
#: before (every stall is counted in ``stalls``)
STALL_EVENT_SPACING = 0.5


class StopRequest:
    """A stop flag the loop polls once per cycle (set from a signal handler or a command)."""

    def __init__(self) -> None:
        self.requested = False
        self.reason = ""

    def set(self, reason: str = "stop requested") -> None:
        """Ask the loop to stop at the next cycle boundary (async-signal-safe: plain stores).

        The drives are then quick-stopped. The first request's ``reason`` is kept (a second signal
        during the stop does not rename it).
        """
        if not self.requested:
            self.reason = reason
            self.requested = True


@dataclass
class RunResult:
    """What one run did. JSON-ready via :meth:`summary`.

    ``records`` is the first :class:`ArraySink`'s array (None without one),
    ``events`` the events of the first sink that keeps them (ArraySink, EventLog).
    ``final`` holds the drives as the loop left them: ``state`` (DriveSet state
    name), ``drive_status`` (4 statuswords), ``torque`` (4 measured torques,
    Nm), ``fault`` (4 bools), ``stale`` (cycles since each drive's last fresh
    sample: a silent drive's values are its last report), ``angle`` (rad),
    read for a few periods after the stop action. ``stalls`` counts the gaps between
    two cycles longer than two periods (an event ``stall`` for one 25 % longer than any before,
    else at most one per ``STALL_EVENT_SPACING``, carrying the count so far), ``stall_max`` the
    longest (s); ``certificate`` is the start-up gate's timing certificate (None without
    a gate: simulated clock or ``loop.gate_seconds = 0``).
    """

    reason: str
    safety: int
    safety_text: str
    safety_cycle: int
    cycles: int
    last_cycle: int
    stats: dict[str, Any]
    tracking_rms: float
    tracking_max: float
    realtime: dict[str, Any]
    final: dict[str, Any]
    dropped: int
    divergence_warnings: int
    stalls: int = 0
    stall_max: float = 0.0
    certificate: dict[str, Any] | None = None
    records: np.ndarray | None = None
    events: list[tuple[float, str, str, dict | None]] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """Plain-dict view without the record array (for printing and JSON)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
               if f.name not in ("records", "events")}
        out["safety_name"] = SAFETY[self.safety]
        out["events"] = [{"t": t, "kind": k, "text": x, "data": d} for t, k, x, d in self.events]
        return out


def run(settings: LoopConfig, n_cycles: int, *, clock: Clock, drives: DriveSet, controller: Controller,
        sinks: Sequence[RecordSink] = (), progress: Callable[[int, int], None] | None = None,
        stop: StopRequest | None = None, commands: CommandPlane | None = None,
        on_enabled: Callable[[dict[str, Any] | None], None] | None = None) -> RunResult:
    """Run the loop for ``n_cycles`` cycles (the trajectory / duration), until a stop, or a
    safety trip (with ``commands``: until a stop; see the module docstring).

    ``settings`` the ``loop`` section (period, overrun policy, safety limits, statistics,
    real-time measures); ``clock`` a MonotonicClock or SimulatedClock; ``drives`` a drive
    set (configured and activated here when needed); ``controller`` an online law;
    ``sinks`` receive every record and every event; ``progress(k, n)`` is called about
    once per second of loop time (outside the timed part of a cycle); ``stop`` is polled
    each cycle; ``commands`` (optional) is the command plane: its mailbox is polled once
    per cycle; ``on_enabled(certificate)`` is called once the drives are enabled, just
    before the first cycle (the daemon's readiness).

    Before the drives are enabled, on a real clock, the start-up gate runs
    ``loop.gate_seconds`` of feedback-only cycles and measures the platform (the run's
    timing certificate, also an event ``certificate``); when the platform cannot hold the
    period it raises :class:`~rtctrl.errors.TimingError` naming what to change, unless
    ``loop.allow_degraded``. Errors while configuring / gating / activating the drives or
    warming the controller up (before the first cycle) propagate, the drives
    quick-stopped (the daemon reports them as fatal); from the first cycle on, nothing
    escapes.
    """
    stop = stop or StopRequest()
    plane = None if commands is None else _CommandPlane(commands, drives, stop, controller, clock)
    return CycleLoop(settings, n_cycles, clock=clock, drives=drives, controller=controller, sinks=sinks,
                     progress=progress, stop=stop, plane=plane, on_enabled=on_enabled).run()


@dataclass(frozen=True)
class CommandPlane:
    """What the loop needs to serve the command plane: the ``mailbox`` (the sidecar) and
    ``start_distance(theta)``, the tool's distance (m) from the trajectory's start at the
    drive angles ``theta`` (4,) rad, which gates ``start_trajectory``."""

    mailbox: CommandSource
    start_distance: Callable[[np.ndarray], float]
    #: s the mailbox may stay dead or silent (no heartbeat) before the robot is stopped
    #: (``telemetry.sidecar_grace``)
    grace: float = 2.0


class CycleLoop:
    """The cycle state of one run, and :meth:`run`, which executes it.

    Everything a cycle touches is made here, once: the preallocated record and its
    per-field views, the statistics, the supervisor, the deadlines. The cycles
    themselves are one flat method, :meth:`_cycles`, on local variables (the fastest
    names in CPython): the hot path is the whole reason for this class.
    """

    def __init__(self, settings: LoopConfig, n_cycles: int, *, clock: Clock, drives: DriveSet,
                 controller: Controller, sinks: Sequence[RecordSink], progress: Callable[[int, int], None] | None,
                 stop: StopRequest, plane: _CommandPlane | None,
                 on_enabled: Callable[[dict[str, Any] | None], None] | None = None) -> None:
        self.settings = settings
        self.on_enabled = on_enabled
        self.period = settings.period
        self.n_cycles = max(1, int(n_cycles))
        self.clock, self.drives, self.controller = clock, drives, controller
        self.sinks = list(sinks)
        self.progress, self.stop, self.plane = progress, stop, plane
        self.buf = new_records(1)
        self.stats = DeadlineStats(settings.hist_bin, settings.hist_max, keep=min(self.n_cycles, _KEEP_MAX))
        self.flush_cost = 0.0                       # s, one statistics chunk (measured by the warm-up)
        self.sup = Supervisor(settings, drives)
        if plane is not None:
            plane.sup = self.sup
        self.deadlines = Deadlines(self.period, settings.overrun)
        # what the cycles leave behind
        self.reason = "completed"
        self.executed = 0
        self.tracked = 0
        self.sq_sum = 0.0
        self.err_max = 0.0
        self.stalls = 0
        self.stall_max = 0.0
        self.certificate: dict[str, Any] | None = None

    def run(self) -> RunResult:
        """Configure the drives, warm the controller up, pass the start-up gate, enable the
        drives, run the cycles, stop the drives. Not RT (but :meth:`_cycles` is)."""
        drives, clock, sinks, controller = self.drives, self.clock, self.sinks, self.controller
        if drives.state == DriveState.UNCONFIGURED:
            drives.configure()
        fb = drives.read()
        controller.now = clock.now                 # the clock of controller.deadline
        self._warm_up(fb)
        with RealtimeSession(self.settings) as session:
            for sink in sinks:
                sink.push_event(clock.now(), "realtime", "real-time measures applied", session.facts)
            try:
                if drives.state == DriveState.INACTIVE and self.settings.gate_seconds > 0 and not clock.simulated:
                    self.certificate = self._gate(session.facts)
                if self.stop.requested:                # a stop before the enable: never enable
                    self.reason = "stopped"
                    for sink in sinks:
                        sink.push_event(clock.now(), "stop", f"{self.stop.reason} before the drives were enabled",
                                        {"cycle": -1})
                    return self._result(session.facts, _settle(drives, clock, self.period))
                if drives.state == DriveState.INACTIVE:
                    drives.activate()
                if drives.state != DriveState.ACTIVE:
                    raise DriveStateError(f"drives are {drives.state.name}, cannot start the loop")
                if self.certificate is not None:        # the gate moved the estimate and time on
                    fb = drives.read()
                    controller.reset(np.array(fb.angle, dtype=float), clock.now())
            except BaseException:
                _safe(drives.quick_stop, drives)   # never leave enabled drives behind
                raise
            if self.on_enabled is not None:
                self.on_enabled(self.certificate)
            self.deadlines.start(clock.now() + self.period)
            try:
                self._cycles(fb)
            except BaseException:                  # KeyboardInterrupt, SystemExit: stop, then let it go
                _safe(drives.quick_stop, drives)
                raise
            self._stop_drives()
            final = _settle(drives, clock, self.period)
            self.sup.check_events(sinks)           # the stop's own drive events, recorded too
            self._check_final()
        return self._result(session.facts, final)

    def _gate(self, realtime: dict[str, Any]) -> dict[str, Any]:
        """The start-up gate: ``gate_seconds`` of feedback-only cycles at the period (drives
        INACTIVE: read and controller update, no write) on absolute deadlines, skipping the
        passed ones. Warms every path and measures the platform; returns the timing
        certificate, or raises :class:`TimingError` when the platform cannot hold the period
        (unless ``loop.allow_degraded``). Not RT (it allocates its arrays first)."""
        period, clock, drives, controller = self.period, self.clock, self.drives, self.controller
        settings = self.settings
        n = max(1, int(round(settings.gate_seconds / period)))
        lateness, work = np.zeros(n), np.zeros(n)
        scratch = new_records(1)[0]
        t0 = clock.now() + period
        done = skipped = 0
        plane = self.plane
        for i in range(n):
            if plane is not None:
                plane.take_stop()
            if self.stop.requested:               # a signal or a stop command during the gate: no enable
                break
            t_deadline = t0 + i * period
            if clock.now() > t_deadline + period:
                skipped += 1                      # behind: this deadline has passed
                continue
            t_wake = clock.wait_until(t_deadline)
            t_read = clock.now()
            fb = drives.read()
            controller.update(0, fb, scratch)
            t_done = clock.now()
            lateness[done] = t_wake - t_deadline
            work[done] = t_done - t_read          # read + compute (a sim read steps the plant: as a write would)
            done += 1
        for sink in self.sinks:
            sink.push_event(clock.now(), "gate", "start-up gate done", {"cycles": done})
        if self.stop.requested:
            return {"cycles": done, "holds": False, "verdict": "stopped during the gate"}
        cert = timing_certificate(period, settings.max_command_age, lateness[:done], work[:done], skipped,
                                  realtime)
        for sink in self.sinks:
            sink.push_event(clock.now(), "certificate", cert["verdict"], cert)
        if not cert["holds"] and not settings.allow_degraded:
            raise TimingError(f"the platform cannot hold loop.period = {period * 1e3:g} ms: {cert['verdict']}; "
                              "raise loop.period, set loop.realtime.sched_fifo=true, pin the loop to an isolated "
                              "CPU (loop.realtime.cpu), or set loop.allow_degraded=true")
        return cert

    def _warm_up(self, fb: Any) -> None:
        """The first calls of a law are slow (lazy numpy / BLAS paths, caches); the estimate is
        reset after them, so the maths of the run does not see them."""
        controller, clock = self.controller, self.clock
        theta0 = np.array(fb.angle, dtype=float)
        try:
            controller.reset(theta0, clock.now())
            scratch = new_records(1)[0]
            for _ in range(_WARM_UP):
                controller.update(0, fb, scratch)
            controller.reset(theta0, clock.now())
            # the statistics' accounting too: its first chunk (cold numpy paths) seeds the loop's budget
            noted = DeadlineStats(keep=STATS_CHUNK)
            for _ in range(STATS_CHUNK):
                noted.add(0.0, 0.0, 0.0, False, 0)
            t0 = clock.now()
            noted.flush(STATS_CHUNK)
            self.flush_cost = clock.now() - t0
        except BaseException:
            _safe(self.drives.quick_stop, self.drives)   # never leave enabled drives behind
            raise

    def _cycles(self, fb: Any) -> None:
        """Every cycle of the run: read -> update -> write, record, statistics, safety. RT-safe."""
        period, n_cycles = self.period, self.n_cycles
        clock, drives, controller, sinks = self.clock, self.drives, self.controller, self.sinks
        plane, stop, progress = self.plane, self.stop, self.progress
        stats, sup, dl = self.stats, self.sup, self.deadlines
        buf = self.buf
        rec = buf[0]                                # the one reused record (a view into buf)
        # per-field views of buf, made once: an item store into them is ~10x cheaper than rec[name] = x;
        # the loop's own scalar fields through one multi-field view: one tuple store per cycle
        f_timing = buf[list(_TIMING_FIELDS)]
        f_state, f_safety = buf["drive_state"], buf["safety"]
        f_theta, f_status, f_u = buf["theta"][0], buf["drive_status"][0], buf["u"][0]
        f_y, f_r, f_xhat = buf["y"][0], buf["r"][0], buf["xhat"][0]
        f_solver = buf["solver_status"]
        fallback = int(SolverStatus.FALLBACK)
        ACTIVE = DriveState.ACTIVE
        stall_gap = 2.0 * period                    # a gap between two wakes longer than this is a stall
        stalls = 0
        stall_max = 0.0
        stall_quiet = -math.inf                     # no stall event before this time (rate limit)
        write = TimeBudget()                        # the write's duration: reserved before the deadline
        flush = TimeBudget()                        # the statistics' accounting: made where it fits
        flush.observe(self.flush_cost)              # seeded by the warm-up's chunk, never from 0
        chunk = None if clock.simulated else STATS_CHUNK
        t_cmd = now_ = clock.now()                  # when the drives got their newest command
        t_prev = now_ - period                      # the previous cycle's wake-up
        k_traj = 0                                  # trajectory clock (cycles)
        running = True                              # the trajectory clock advances
        progress_every = max(1, int(round(1.0 / period)))
        now = clock.now
        sq_sum = 0.0
        err_max = 0.0
        reason = "completed"
        skipped = pending = 0
        executed = 0
        tracked = 0
        warned = False
        try:
            while True:
                k = dl.k
                if running and k_traj >= n_cycles:
                    if plane is None:
                        break
                    running = False                # hold the end
                    for sink in sinks:
                        sink.push_event(now(), "trajectory", "trajectory completed; holding its end", {"cycle": k})
                if plane is not None:
                    k_traj, running = plane.serve(fb, k_traj, running)
                if stop.requested:
                    reason = "stopped"
                    break
                t_deadline = dl.at(k)
                t_wake = clock.wait_until(t_deadline)
                gap = t_wake - t_prev
                t_prev = t_wake
                if gap > stall_gap:                    # the loop was away: an event, not (yet) a stop
                    stalls += 1
                    notable = gap > 1.25 * stall_max      # a quarter longer than any before
                    if gap > stall_max:
                        stall_max = gap
                    # an event for a notably longer stall, else at most one per STALL_EVENT_SPACING:
                    # a loaded host must not flood the event ring (every stall is counted)
                    if notable or t_wake >= stall_quiet:
                        stall_quiet = t_wake + STALL_EVENT_SPACING
                        for sink in sinks:
                            sink.push_event(t_wake, "stall", f"loop stalled {gap * 1e3:.1f} ms",
                                            {"cycle": k, "gap_s": gap, "command_age_s": t_wake - t_cmd,
                                             "stalls": stalls})
                code = SafetyCode.OK
                text = ""
                t_read = t_upd = t_done = now()
                age = 0.0
                u = None
                wrote = False
                try:
                    commanding = drives.state == ACTIVE and not sup.tripped
                    if pending:                        # the skipped periods passed for the plant and
                        drives.elapse(pending)         # the estimate too (inside the try: a plant that
                        controller.elapse(pending)     # fails in them is a safety stop like any other)
                        pending = 0
                    fb = drives.read()
                    t_upd = now()
                    if commanding:                     # a stall first: the drives' own reaction to it
                        age = t_upd - t_cmd            # (their timeout EMCY) is its consequence
                        code, text = sup.check_command_age(age)
                    event_code, event_text = sup.check_events(sinks)
                    if code == SafetyCode.OK:
                        code, text = event_code, event_text
                    if code == SafetyCode.OK:
                        code, text = sup.check_feedback(fb)
                    if code == SafetyCode.OK and plane is not None:
                        code, text = plane.check_mailbox()
                    if code == SafetyCode.OK and (plane is None or (drives.state == ACTIVE and not sup.tripped)):
                        controller.deadline = t_deadline + period - write.value
                        u = controller.update(k_traj, fb, rec)
                        t_write = now()
                        code, text = sup.check_update(f_xhat, f_y, u)
                        age = t_write - t_cmd
                        if code == SafetyCode.OK:
                            code, text = sup.check_command_age(age)
                        if code == SafetyCode.OK:
                            drives.write(u)
                            wrote = True
                        t_done = now()
                        if wrote:                      # the command's age counts from the write's start:
                            t_cmd = t_write            # a stall inside the write is in it (conservative)
                            write.observe(t_done - t_write)
                        if sup.divergence_warnings == 1 and not warned:   # loop.on_divergence: warn
                            warned = True
                            for sink in sinks:
                                sink.push_event(t_done, "estimator", "estimate implausible; continuing (warn)",
                                                {"cycle": k, "limit_m": sup.divergence_limit})
                    else:
                        t_write = t_done = now()
                        if drives.state != ACTIVE:
                            t_cmd = t_done                 # disabled drives hold no command to age
                except Exception as exc:  # noqa: BLE001 - nothing escapes the loop
                    code = SafetyCode.EXCEPTION
                    text = f"{type(exc).__name__} in cycle {k}: {exc}"
                    t_write = t_done = now()
                    for sink in sinks:
                        sink.push_event(t_done, "exception", text, {"traceback": traceback.format_exc(limit=6)})
                if code != SafetyCode.OK:
                    sup.trip(k, code, text)                # quick stop now, this cycle

                missed = t_done > t_deadline + period
                d_compute = t_write - t_upd if u is not None else 0.0
                fell_back = u is not None and f_solver[0] == fallback
                stats.add(t_wake - t_deadline, d_compute, t_done - t_read, missed, skipped, fell_back, age)
                f_timing[0] = (k, executed, age, t_deadline, t_wake, t_wake - t_deadline, t_upd - t_read, d_compute,
                               t_done - t_write, t_done - t_read, missed, skipped)     # _TIMING_FIELDS
                f_theta[:] = fb.angle
                f_status[:] = fb.status
                f_state[0] = int(drives.state)
                if not wrote:
                    f_u[:] = 0.0                       # nothing was commanded this cycle
                f_safety[0] = int(sup.code)
                for sink in sinks:
                    sink.push(rec)
                executed += 1
                if u is not None:
                    y0, y1 = f_y.tolist()
                    r0, r1 = f_r.tolist()
                    ex = y0 - r0
                    ey = y1 - r1
                    e2 = ex * ex + ey * ey
                    sq_sum += e2
                    tracked += 1
                    if e2 > err_max:
                        err_max = e2
                if sup.tripped and sup.cycle == k:     # tripped in this cycle
                    _safety_event(sinks, now(), sup)
                    if plane is None or sup.code == SafetyCode.SIDECAR_LOST:
                        reason = "safety"          # (no fault_reset can come without the sidecar)
                        break
                    running = False                # the command plane waits for fault_reset
                elif sup.tripped and plane is not None:   # waiting for a fault_reset that needs the sidecar
                    lost, lost_text = plane.check_mailbox()
                    if lost != SafetyCode.OK:
                        _safety_event(sinks, now(), sup, lost, f"{sup.describe()}; then {lost_text}", k)
                        reason = "safety"          # no fault_reset nor stop can come any more
                        break
                if stats.pending >= _STATS_FLUSH_AT:   # one bounded chunk (simulated: all), in the time left before the
                    t_flush = now()                    # next deadline (with a margin: twice the budget)
                    if t_deadline + period - t_flush > 2.0 * flush.value:
                        stats.flush(chunk)
                        flush.observe(now() - t_flush)
                    else:
                        flush.shrink()                 # tried again soon (a full buffer accounts one chunk)
                skipped = dl.advance(t_done)
                pending = skipped if wrote else 0      # carried through at the next cycle's start
                if running and wrote:
                    k_traj += dl.k - k
                if progress is not None and executed % progress_every == 0:
                    progress(k, n_cycles)
        finally:
            self.reason, self.executed, self.tracked = reason, executed, tracked
            self.sq_sum, self.err_max = sq_sum, err_max
            self.stalls, self.stall_max = stalls, stall_max

    def _stop_drives(self) -> None:
        """The stop action of how the cycles ended (see the module docstring)."""
        drives = self.drives
        if self.reason == "completed":
            _safe(drives.deactivate, drives)
        elif self.reason == "stopped":
            _safe(drives.quick_stop, drives)
            for sink in self.sinks:
                sink.push_event(self.clock.now(), "stop", self.stop.reason or "stop requested",
                                {"cycle": self.deadlines.k})
        if self.sup.tripped:
            self.reason = "safety"                 # the command plane's run ended with the trip not reset

    def _check_final(self) -> None:
        """Drives left FAULT at the end with no trip to say why (the stop action failed, or a drive
        faulted during it or the reads after it): their state is unknown, so the run's end is a
        safety stop, not a clean one. ``safety_cycle`` is then the cycle after the last."""
        if self.drives.state == DriveState.FAULT and not self.sup.tripped:
            self.sup.trip(self.deadlines.k, SafetyCode.DRIVE_FAULT,
                          f"the drives are FAULT after the stop action of a {self.reason} run")
            _safety_event(self.sinks, self.clock.now(), self.sup)
            self.reason = "safety"

    def _result(self, realtime: dict[str, Any], final: dict[str, Any]) -> RunResult:
        sinks, sup = self.sinks, self.sup
        array = next((s for s in sinks if isinstance(s, ArraySink)), None)
        log = next((s for s in sinks if hasattr(s, "events")), None)
        return RunResult(
            reason=self.reason,
            safety=int(sup.code),
            safety_text=sup.describe(),
            safety_cycle=sup.cycle,
            cycles=self.executed,
            last_cycle=self.deadlines.k,
            stats=self.stats.summary(),
            tracking_rms=math.sqrt(self.sq_sum / self.tracked) if self.tracked else 0.0,
            tracking_max=math.sqrt(self.err_max),
            realtime=realtime,
            final=final,
            dropped=sum(int(getattr(s, "dropped", 0)) for s in sinks),
            divergence_warnings=sup.divergence_warnings,
            stalls=self.stalls,
            stall_max=self.stall_max,
            certificate=self.certificate,
            records=array.records if array is not None else None,
            events=list(getattr(log, "events", ())) if log is not None else [],
        )


def timing_certificate(period: float, max_command_age: float, lateness: np.ndarray, work: np.ndarray,
                       skipped: int, realtime: dict[str, Any]) -> dict[str, Any]:
    """The timing certificate of a start-up gate: what the platform did at ``period`` s.

    ``lateness`` (s) of each gate cycle's wake-up, ``work`` (s) its read + compute (the
    write cannot be measured with the drives inactive; the sim backend's read steps the
    plant as its write would), ``skipped`` deadlines that had passed, ``realtime`` the
    measures in force.
    The platform *holds* the period when the median cycle's work fits a period (otherwise
    every cycle overruns: no fallback can help) and the worst wake-ups (p99.9 lateness) plus
    the p99 work stay within ``max_command_age`` (so the stalls seen are events, not stops;
    slow cycles in between are what the anytime fallback and the skip policy absorb). Not RT.
    """
    def q(x: np.ndarray, p: float) -> float:     # to the ns: the certificate fits one event
        return round(float(np.percentile(x, p)), 9) if x.size else 0.0

    cert: dict[str, Any] = {
        "period": period, "cycles": int(lateness.size), "skipped": int(skipped),
        "lateness_p50": q(lateness, 50), "lateness_p99": q(lateness, 99), "lateness_p999": q(lateness, 99.9),
        "lateness_max": q(lateness, 100),
        "work_p50": q(work, 50), "work_p99": q(work, 99), "work_max": q(work, 100),
        "max_command_age": max_command_age, "platform": platform_facts(realtime),
    }
    fits = cert["work_p50"] <= period
    bounded = cert["lateness_p999"] + cert["work_p99"] <= max_command_age
    cert["holds"] = bool(fits and bounded and lateness.size > 0)
    if not fits:
        cert["verdict"] = f"median work {cert['work_p50'] * 1e3:.3g} ms > period {period * 1e3:g} ms"
    elif not bounded:
        cert["verdict"] = (f"lateness p99.9 {cert['lateness_p999'] * 1e3:.1f} ms + work p99 "
                           f"{cert['work_p99'] * 1e3:.2f} ms > loop.max_command_age {max_command_age * 1e3:g} ms")
    elif not lateness.size:
        cert["verdict"] = "no gate cycle ran (every deadline passed)"
    else:
        cert["verdict"] = (f"holds {period * 1e3:g} ms: work p99 {cert['work_p99'] * 1e6:.0f} us, lateness p99.9 "
                           f"{cert['lateness_p999'] * 1e6:.0f} us")
    return cert


def platform_facts(realtime: dict[str, Any]) -> dict[str, Any]:
    """Scheduling policy, memory lock, CPU isolation and frequency governor, where readable. Not RT."""
    facts: dict[str, Any] = {"realtime": realtime}
    try:
        facts["policy"] = {os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_RR: "SCHED_RR"}.get(os.sched_getscheduler(0),
                                                                                      "SCHED_OTHER")
        facts["cpus"] = sorted(os.sched_getaffinity(0))
    except (OSError, AttributeError):
        pass
    for key, path in (("isolated", "/sys/devices/system/cpu/isolated"),
                      ("governor", "/sys/devices/system/cpu/cpu0/cpufreq/scaling_governor")):
        try:
            facts[key] = Path(path).read_text().strip()
        except OSError:
            facts[key] = None
    try:
        with open("/proc/self/status") as f:
            facts["locked_kb"] = next((int(line.split()[1]) for line in f if line.startswith("VmLck:")), None)
    except OSError:
        facts["locked_kb"] = None
    return facts


def _safety_event(sinks: Sequence[RecordSink], t: float, sup: Supervisor, code: SafetyCode | None = None,
                  text: str | None = None, cycle: int | None = None) -> None:
    """The event of a trip (or of ``code`` ending a tripped run at ``cycle``), to every sink. Not RT:
    once per trip."""
    code = sup.code if code is None else code
    for sink in sinks:                           # a dict of its own per sink, as every event has
        sink.push_event(t, "safety", sup.describe() if text is None else text,
                        {"code": int(code), "name": SAFETY[int(code)], "cycle": sup.cycle if cycle is None else cycle,
                         "quick_stop_error": sup.quick_stop_error})


def _safe(action: Callable[[], None], drives: DriveSet) -> None:
    """Run a stop action; on failure fall back to quick_stop (a stop path must not raise)."""
    try:
        action()
    except Exception:  # noqa: BLE001
        try:
            drives.quick_stop()
        except Exception:  # noqa: BLE001
            pass


def _settle(drives: DriveSet, clock: Clock, period: float) -> dict[str, Any]:
    """Read the drives for a few periods after the stop; their last report is the final state."""
    fb = None
    t = clock.now()
    for i in range(_SETTLE_CYCLES):
        clock.wait_until(t + (i + 1) * period)
        try:
            fb = drives.read()
        except Exception:  # noqa: BLE001 - e.g. a backend that cannot read after the stop
            break
    state = drives.state
    out: dict[str, Any] = {"state": getattr(state, "name", str(state))}
    if fb is not None:
        out.update(drive_status=[int(s) for s in fb.status], torque=[float(x) for x in fb.torque],
                   fault=[bool(f) for f in fb.fault], stale=[int(n) for n in fb.stale],
                   angle=[float(a) for a in fb.angle])
    return out


class _CommandPlane:
    """The loop's side of the command plane: the state rules and the effects of the verbs.

    Built once before the first cycle, not RT; :meth:`serve` runs once per cycle.
    ``sup`` is set by the :class:`CycleLoop` that serves the plane.
    """

    sup: Supervisor

    def __init__(self, plane: CommandPlane, drives: DriveSet, stop: StopRequest, controller: Controller,
                 clock: Clock) -> None:
        self.commands, self.start_distance, self.grace = plane.mailbox, plane.start_distance, plane.grace
        self.drives, self.stop, self.controller, self.clock = drives, stop, controller, clock
        self._beat = -1                     # the mailbox's heartbeat last seen, and its last sign of life:
        self._beat_t = time.monotonic()     # a change of it, or a restarted process's return
        self._dead = False

    def check_mailbox(self) -> tuple[SafetyCode, str]:
        """SIDECAR_LOST when no remote ``stop`` can arrive any more: no sign of life of the mailbox's
        process for more than ``grace`` s: dead (``lost_since``) since then, or alive and silent (its
        ``heartbeat`` unchanged: hung). A sign of life is a heartbeat, or a restarted process's return
        (its first heartbeat may wait for its first batch of the backlog). A sidecar that hangs and
        then dies is measured from its last heartbeat. RT-safe (attribute reads)."""
        commands = self.commands
        now = time.monotonic()
        since = commands.lost_since          # read once: the watcher thread clears it when a restart is ready
        beat = commands.heartbeat
        if beat != self._beat:
            self._beat, self._beat_t = beat, now
        if since is not None:
            self._dead = True
            if now - min(since, self._beat_t) <= self.grace:
                return SafetyCode.OK, ""
            why = "dead"
        else:
            if self._dead:                   # back: its return is a sign of life
                self._dead, self._beat_t = False, now
            if now - self._beat_t <= self.grace:
                return SafetyCode.OK, ""
            why = "silent"
        return (SafetyCode.SIDECAR_LOST,
                f"no live sidecar for more than {self.grace:g} s ({why}): the command plane (remote stop) is gone")

    def take_stop(self) -> None:
        """Before the drives are enabled (the start-up gate): carry out a ``stop`` from the mailbox,
        refuse every other verb (nothing to act on yet). RT-safe on the empty path."""
        commands = self.commands
        if commands.lost:
            return
        cmd = commands.poll_command()
        while cmd is not None:
            if cmd.verb == "stop":
                self.stop.set("stop command")
                commands.reply(cmd, True, "stopping: the drives are not enabled")
            else:
                commands.reply(cmd, False, f"{cmd.verb} refused: the start-up gate is running (only stop is taken)")
            cmd = commands.poll_command()

    def serve(self, fb: Any, k_traj: int, running: bool) -> tuple[int, bool]:
        """Carry out the mailbox's next command, if any, on the last feedback ``fb``; returns the
        new (trajectory clock, trajectory running). RT-safe on the empty path.

        A verb whose effect raises quick-stops the drives and is answered as failed.
        """
        commands = self.commands
        if commands.lost:
            return k_traj, running                 # nothing to poll; check_mailbox() decides
        cmd = commands.poll_command()
        if cmd is None:
            return k_traj, running
        drives, verb = self.drives, cmd.verb
        why = refusal(verb, drives.state.name, running, self.sup.tripped)
        if why is None and verb == "start_trajectory":
            dist = float(self.start_distance(fb.angle))
            if dist > START_TOLERANCE:
                why = (f"start_trajectory refused: the tool is {dist * 1e3:.1f} mm from the trajectory's start "
                       f"(at most {START_TOLERANCE * 1e3:g} mm)")
        if why is not None:
            self.commands.reply(cmd, False, why)
            return k_traj, running
        try:
            if verb == "stop":
                self.stop.set("stop command")
                text = "stopping"
            elif verb == "disable":
                drives.deactivate()
                running = False
                text = f"drives disabled; trajectory clock held at cycle {k_traj}"
            elif verb == "enable":
                self.controller.reset(np.array(fb.angle, dtype=float), self.clock.now())   # before any torque
                drives.activate()
                text = f"drives enabled; holding the reference of trajectory cycle {k_traj}"
            elif verb == "start_trajectory":
                k_traj, running = 0, True
                text = "trajectory started"
            else:                                   # fault_reset
                if drives.state == DriveState.FAULT:
                    drives.fault_reset()
                self.sup.clear()
                text = f"fault reset; drives {drives.state.name}"
        except Exception as exc:  # noqa: BLE001 - nothing escapes the loop; leave the drives safe
            _safe(drives.quick_stop, drives)
            self.commands.reply(cmd, False, f"{verb} failed ({type(exc).__name__}: {exc}); drives quick-stopped")
            return k_traj, False
        self.commands.reply(cmd, True, text)
        return k_traj, running
