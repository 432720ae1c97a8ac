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
``stopped``    a stop was requested (signal, ``stop`` command) -> ``drives.quick_stop()``;
``safety``     the supervisor tripped (fault, stale feedback, divergence,
               misses, an exception in read/update/write) -> ``drives.quick_stop()``
               in that same cycle, ``safety`` set in the record, one event.

The controller runs on a trajectory clock ``k_traj`` (``controller.update(k_traj, ...)``),
which advances with the cycles while the trajectory runs and the drives are
ACTIVE. The reference is constant before its start and after its end, so a
clock that stands still holds the robot there.

**Command plane** (``commands`` given, ``telemetry.commands``): the loop does
not end at the trajectory's end, on ``disable`` or on a safety trip; it reads
the drives every cycle (controller update and write only while they are
ACTIVE; ``u`` = 0 in the other records, whose y / xhat / r keep the last
controlled cycle's values) until ``stop`` or a signal. It starts as without
the plane: drives enabled, trajectory running. The verbs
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
import traceback
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from drivers.base import DriveState
from rtctrl.command_rules import START_TOLERANCE, refusal
from rtctrl.errors import DriveStateError
from rtctrl.loop.scheduler import Deadlines, RealtimeSession
from rtctrl.loop.settings import LoopConfig
from rtctrl.loop.sinks import ArraySink
from rtctrl.loop.stats import DeadlineStats
from rtctrl.loop.supervisor import Supervisor
from rtctrl.protocols import Clock, CommandSource, Controller, DriveSet, RecordSink
from rtctrl.record import SAFETY, SafetyCode, new_records

#: Exact-percentile buffer of the live statistics (cycles); beyond it the
#: live percentiles come from the histogram (24 bytes per cycle).
_KEEP_MAX = 2_000_000
#: Controller calls before the first cycle (results discarded, estimate reset after them).
_WARM_UP = 3
#: Extra periods after the stop during which the final drive states are read.
_SETTLE_CYCLES = 5


class StopRequest:
    """A stop flag the loop polls once per cycle (set from a signal handler or a command)."""

    def __init__(self) -> None:
        self.requested = False
        self.reason = ""

    def set(self, reason: str = "stop requested") -> None:
        """Ask the loop to stop at the next cycle boundary (async-signal-safe: plain stores).

        The drives are then quick-stopped.
        """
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
    read for a few periods after the stop action.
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
        stop: StopRequest | None = None, commands: CommandPlane | None = None) -> RunResult:
    """Run the loop for ``n_cycles`` cycles (the trajectory / duration), until a stop, or a
    safety trip (with ``commands``: until a stop; see the module docstring).

    ``settings`` the ``loop`` section (period, overrun policy, safety limits, statistics,
    real-time measures); ``clock`` a MonotonicClock or SimulatedClock; ``drives`` a drive
    set (configured and activated here when needed); ``controller`` an online law;
    ``sinks`` receive every record and every event; ``progress(k, n)`` is called about
    once per second of loop time (outside the timed part of a cycle); ``stop`` is polled
    each cycle; ``commands`` (optional) is the command plane: its mailbox is polled once
    per cycle.

    Errors while configuring / activating the drives or warming the controller up
    (before the first cycle) propagate, the drives quick-stopped (the daemon reports
    them as fatal); from the first cycle on, nothing escapes.
    """
    stop = stop or StopRequest()
    plane = None if commands is None else _CommandPlane(commands, drives, stop, controller, clock)
    return CycleLoop(settings, n_cycles, clock=clock, drives=drives, controller=controller, sinks=sinks,
                     progress=progress, stop=stop, plane=plane).run()


@dataclass(frozen=True)
class CommandPlane:
    """What the loop needs to serve the command plane: the ``mailbox`` (the sidecar) and
    ``start_distance(theta)``, the tool's distance (m) from the trajectory's start at the
    drive angles ``theta`` (4,) rad, which gates ``start_trajectory``."""

    mailbox: CommandSource
    start_distance: Callable[[np.ndarray], float]


class CycleLoop:
    """The cycle state of one run, and :meth:`run`, which executes it.

    Everything a cycle touches is made here, once: the preallocated record and its
    per-field views, the statistics, the supervisor, the deadlines. The cycles
    themselves are one flat method, :meth:`_cycles`, on local variables (the fastest
    names in CPython): the hot path is the whole reason for this class.
    """

    def __init__(self, settings: LoopConfig, n_cycles: int, *, clock: Clock, drives: DriveSet,
                 controller: Controller, sinks: Sequence[RecordSink], progress: Callable[[int, int], None] | None,
                 stop: StopRequest, plane: _CommandPlane | None) -> None:
        self.settings = settings
        self.period = settings.period
        self.n_cycles = max(1, int(n_cycles))
        self.clock, self.drives, self.controller = clock, drives, controller
        self.sinks = list(sinks)
        self.progress, self.stop, self.plane = progress, stop, plane
        self.buf = new_records(1)
        self.stats = DeadlineStats(settings.hist_bin, settings.hist_max, keep=min(self.n_cycles, _KEEP_MAX))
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

    def run(self) -> RunResult:
        """Bring the drives up, warm the controller up, run the cycles, stop the drives. Not RT
        (but :meth:`_cycles` is)."""
        drives, clock, sinks = self.drives, self.clock, self.sinks
        _bring_up(drives)
        fb = drives.read()
        self._warm_up(fb)
        with RealtimeSession(self.settings) as session:
            for sink in sinks:
                sink.push_event(clock.now(), "realtime", "real-time measures applied", session.facts)
            self.deadlines.start(clock.now() + self.period)
            try:
                self._cycles(fb)
            except BaseException:                  # KeyboardInterrupt, SystemExit: stop, then let it go
                _safe(drives.quick_stop, drives)
                raise
            self._stop_drives()
            final = _settle(drives, clock, self.period)
            self.sup.check_events(sinks)           # the stop's own drive events, recorded too
        return self._result(session.facts, final)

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
        # per-field views of buf, made once: an item store into them is ~10x cheaper than rec[name] = x
        (f_cycle, f_deadline, f_wake, f_late, f_read, f_comp, f_write, f_total, f_missed, f_skipped,
         f_state, f_safety) = (buf[name] for name in ("cycle", "t_deadline", "t_wake", "lateness", "d_read",
                                                      "d_compute", "d_write", "d_total", "missed", "skipped",
                                                      "drive_state", "safety"))
        f_theta, f_status, f_u = buf["theta"][0], buf["drive_status"][0], buf["u"][0]
        f_y, f_r = buf["y"][0], buf["r"][0]
        k_traj = 0                                  # trajectory clock (cycles)
        running = True                              # the trajectory clock advances
        progress_every = max(1, int(round(1.0 / period)))
        now = clock.now
        sq_sum = 0.0
        err_max = 0.0
        reason = "completed"
        skipped = 0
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
                code = SafetyCode.OK
                text = ""
                t_read = t_upd = t_done = now()
                u = None
                wrote = False
                try:
                    fb = drives.read()
                    t_upd = now()
                    code, text = sup.check_events(sinks)
                    if code == SafetyCode.OK:
                        code, text = sup.check_feedback(fb)
                    if code == SafetyCode.OK and (plane is None or (drives.state == DriveState.ACTIVE
                                                                    and not sup.tripped)):
                        u = controller.update(k_traj, fb, rec)
                        t_write = now()
                        code, text = sup.check_update(rec, u)
                        if code == SafetyCode.OK:
                            drives.write(u)
                            wrote = True
                        t_done = now()
                        if sup.divergence_warnings == 1 and not warned:   # loop.on_divergence: warn
                            warned = True
                            for sink in sinks:
                                sink.push_event(t_done, "estimator", "estimate implausible; continuing (warn)",
                                                {"cycle": k, "limit_m": sup.divergence_limit})
                    else:
                        t_write = t_done = now()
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
                stats.add(t_wake - t_deadline, d_compute, t_done - t_read, missed, skipped)
                if not sup.tripped:
                    code, text = sup.check_misses(stats.consecutive_misses)
                    if code != SafetyCode.OK:
                        sup.trip(k, code, text)        # the cycle's own write already went out
                f_cycle[0] = k
                f_deadline[0] = t_deadline
                f_wake[0] = t_wake
                f_late[0] = t_wake - t_deadline
                f_read[0] = t_upd - t_read
                f_comp[0] = d_compute
                f_write[0] = t_done - t_write
                f_total[0] = t_done - t_read
                f_missed[0] = missed
                f_skipped[0] = skipped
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
                    ex = float(f_y[0] - f_r[0])
                    ey = float(f_y[1] - f_r[1])
                    e2 = ex * ex + ey * ey
                    sq_sum += e2
                    tracked += 1
                    if e2 > err_max:
                        err_max = e2
                if sup.tripped and sup.cycle == k:     # tripped in this cycle
                    for sink in sinks:
                        sink.push_event(now(), "safety", sup.describe(),
                                        {"code": int(sup.code), "name": SAFETY[int(sup.code)], "cycle": sup.cycle,
                                         "quick_stop_error": sup.quick_stop_error})
                    if plane is None:
                        reason = "safety"
                        break
                    running = False                # the command plane waits for fault_reset
                skipped = dl.advance(t_done)
                if running and wrote:
                    k_traj += dl.k - k
                if progress is not None and executed % progress_every == 0:
                    progress(k, n_cycles)
        finally:
            self.reason, self.executed, self.tracked = reason, executed, tracked
            self.sq_sum, self.err_max = sq_sum, err_max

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
            records=array.records if array is not None else None,
            events=list(getattr(log, "events", ())) if log is not None else [],
        )


def _bring_up(drives: DriveSet) -> None:
    if drives.state == DriveState.UNCONFIGURED:
        drives.configure()
    if drives.state == DriveState.INACTIVE:
        drives.activate()
    if drives.state != DriveState.ACTIVE:
        raise DriveStateError(f"drives are {drives.state.name}, cannot start the loop")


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
        self.commands, self.start_distance = plane.mailbox, plane.start_distance
        self.drives, self.stop, self.controller, self.clock = drives, stop, controller, clock

    def serve(self, fb: Any, k_traj: int, running: bool) -> tuple[int, bool]:
        """Carry out the mailbox's next command, if any, on the last feedback ``fb``; returns the
        new (trajectory clock, trajectory running). RT-safe on the empty path.

        A verb whose effect raises quick-stops the drives and is answered as failed.
        """
        cmd = self.commands.poll_command()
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
