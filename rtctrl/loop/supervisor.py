"""The safety supervisor: decides, each cycle, whether the robot must stop.

Checks, in the order the cycle meets them:

* after ``drives.read()`` — first the drive events (drained into the sinks;
  a fault-class one — fault, EMCY, heartbeat loss, TPDO timeout — names the
  most specific reason), then a drive's fault bit, the drive set in FAULT,
  feedback older than ``loop.stale_limit`` cycles, non-finite angles;
* after ``controller.update()`` — a non-finite command, and the one
  estimator-divergence rule: the estimated tool position farther than
  ``loop.divergence_limit`` from the measured one for ``loop.divergence_cycles``
  consecutive cycles, or a non-finite estimate at once; ``loop.on_divergence``
  says whether that stops the robot or is counted and reported (``warn``);
* before the write — the command-age rule: the newest torque command the drives
  hold older than ``loop.max_command_age`` (the loop stalled; a shorter stall is
  only an event). Deadline misses themselves are statistics, not a stop: the
  drives do not care when the loop woke, only how old their command is.

On the first trip :meth:`Supervisor.trip` calls ``drives.quick_stop()`` at
once (the same cycle that detected the condition), so every drive is
quick-stopped within the cycle of detection; the loop then records the
``safety`` code in that cycle's record, sends an event through every sink and
leaves (with the command plane on it keeps reading instead, until the
operator's ``fault_reset`` calls :meth:`Supervisor.clear`). Nothing here
raises: a failing quick stop is recorded, not thrown.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from drivers.base import EV_EMCY, EV_FAULT, EV_HEARTBEAT, EV_TIMEOUT, DriveState
from rtctrl.loop.settings import LoopConfig
from rtctrl.protocols import DriveSet
from rtctrl.record import SAFETY, SafetyCode

#: Drive-event codes (``drives.events`` entries ``(t, code, text)``) that stop
#: the robot, and the safety code each maps to. Other codes are forwarded to
#: the sinks as information only.
FAULT_EVENTS: dict[str, SafetyCode] = {
    EV_FAULT: SafetyCode.DRIVE_FAULT,
    EV_EMCY: SafetyCode.DRIVE_FAULT,
    EV_HEARTBEAT: SafetyCode.HEARTBEAT_LOST,
    EV_TIMEOUT: SafetyCode.STALE_FEEDBACK,
}


class Supervisor:
    """Per-cycle safety checks of one run; RT-safe except on the (one) trip.

    ``code`` / ``text`` / ``cycle`` describe the trip (``SafetyCode.OK``, "",
    -1 while none happened); ``quick_stop_error`` holds the text of an
    exception raised by ``drives.quick_stop()`` itself, if any;
    ``divergence_warnings`` counts the diverged cycles under ``on_divergence: warn``.
    """

    def __init__(self, settings: LoopConfig, drives: DriveSet) -> None:
        self.drives = drives
        self.stale_limit = settings.stale_limit
        self.max_command_age = settings.max_command_age
        self.divergence_limit = settings.divergence_limit
        self.divergence_cycles = settings.divergence_cycles
        self.divergence_stops = settings.on_divergence == "stop"
        self.divergence_warnings = 0
        self._beyond = 0                  # consecutive cycles beyond divergence_limit
        self.code = SafetyCode.OK
        self.text = ""
        self.cycle = -1
        self.quick_stop_error = ""

    @property
    def tripped(self) -> bool:
        return self.code != SafetyCode.OK

    # ------------------------------------------------------------------ checks
    def check_feedback(self, fb: Any) -> tuple[SafetyCode, str]:
        """Fault bits, drive-set state, stale samples, finite angles. RT-safe when nothing is wrong.

        On Python lists of the few values (``tolist``): a numpy reduction on a 4-vector costs
        several us, a list and a few float calls well under one."""
        if True in fb.fault.tolist():
            return SafetyCode.DRIVE_FAULT, f"drive fault on drive(s) {_which(fb.fault)}"
        if self.drives.state == DriveState.FAULT:
            return SafetyCode.DRIVE_FAULT, "drive set entered FAULT"
        if max(fb.stale.tolist()) > self.stale_limit:
            stale = fb.stale > self.stale_limit
            return (SafetyCode.STALE_FEEDBACK,
                    f"no fresh feedback for more than {self.stale_limit} cycles on drive(s) {_which(stale)}")
        if not all(map(math.isfinite, fb.angle.tolist())):
            return SafetyCode.NONFINITE, "drive angle not finite"
        return SafetyCode.OK, ""

    def check_events(self, sinks: Any) -> tuple[SafetyCode, str]:
        """Drain ``drives.events`` into the sinks; a fault-class event trips. RT-safe (events are rare)."""
        events = self.drives.events
        found = SafetyCode.OK, ""
        while events:
            te, code, text = events.popleft()
            for sink in sinks:
                sink.push_event(te, "drive", str(text), {"code": str(code)})
            mapped = FAULT_EVENTS.get(code)
            if mapped is not None and found[0] == SafetyCode.OK:
                found = mapped, f"drive event {code}: {text}"
        return found

    def check_update(self, xhat: np.ndarray, y: np.ndarray, u: np.ndarray) -> tuple[SafetyCode, str]:
        """A plausible estimate (the cycle's ``xhat`` (4,) and measured tool position ``y`` (2,), the
        record's fields: the divergence rule) and a finite command ``u``.

        RT-safe when nothing is wrong (on Python lists of the values, as :meth:`check_feedback`).
        """
        x = xhat.tolist()
        yy = y.tolist()
        dist = math.hypot(x[0] - yy[0], x[1] - yy[1])
        finite = math.isfinite(dist) and all(map(math.isfinite, x))
        if finite and dist <= self.divergence_limit:
            self._beyond = 0
        else:
            self._beyond += 1
            if not finite or self._beyond >= self.divergence_cycles:
                if self.divergence_stops:
                    why = ("estimate not finite" if not finite else
                           f"|p_hat - y| = {dist:.3g} m > {self.divergence_limit:g} m for {self._beyond} cycles")
                    return SafetyCode.ESTIMATOR_DIVERGED, f"estimator diverged: {why}"
                self.divergence_warnings += 1
        if not all(map(math.isfinite, u.tolist())):
            return SafetyCode.NONFINITE, "torque command not finite"
        return SafetyCode.OK, ""

    def check_command_age(self, age: float) -> tuple[SafetyCode, str]:
        """The drives' command ``age`` s (just before a write) beyond ``loop.max_command_age`` trips. RT-safe."""
        if age > self.max_command_age:
            return (SafetyCode.COMMAND_AGE,
                    f"command age {age * 1e3:.0f} ms > {self.max_command_age * 1e3:g} ms (loop stalled)")
        return SafetyCode.OK, ""

    # ------------------------------------------------------------------ trip
    def trip(self, cycle: int, code: SafetyCode, text: str) -> None:
        """Quick-stop every drive now and remember why (the first trip wins)."""
        if self.tripped:
            return
        self.code = SafetyCode(code)
        self.text = " | ".join(text.splitlines())   # one line, whatever an exception said
        self.cycle = int(cycle)
        try:
            self.drives.quick_stop()
        except Exception as exc:  # noqa: BLE001 - a safety path must not raise
            self.quick_stop_error = f"{type(exc).__name__}: {exc}"

    def clear(self) -> None:
        """Forget the trip (``fault_reset`` command, after ``drives.fault_reset()`` when FAULT).

        The checks start afresh: a later condition trips (and quick-stops) again. Not RT.
        """
        self.code = SafetyCode.OK
        self.text = ""
        self.cycle = -1
        self.quick_stop_error = ""
        self._beyond = 0

    def describe(self) -> str:
        """One line: '<name> at cycle k: <text>'."""
        if not self.tripped:
            return ""
        return f"{SAFETY[int(self.code)]} at cycle {self.cycle}: {self.text}"


def _which(mask: np.ndarray) -> str:
    return ", ".join(str(i + 1) for i in np.flatnonzero(mask))
