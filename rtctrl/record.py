"""The per-cycle record: the single source of truth for what one cycle logs.

One :data:`CYCLE_DTYPE` record is filled per control cycle by the loop (timing,
drive feedback, safety) and by the controller (``y``, ``xhat``, ``r``,
``u_r``, ``u_a``, ``u``, ``solver_status``, ``sqrt_j``); sinks copy it into a
preallocated array (offline) or a shared-memory ring (daemon). All times are
seconds on the loop's clock (CLOCK_MONOTONIC for the daemon, simulated time
offline); durations are seconds.

Field meanings:

============== ========== ==========================================================
cycle          i8         deadline index k (t_deadline = t0 + k*T); gaps = skipped
seq            i8         consecutive number of the executed cycle (no gaps)
t_deadline     f8  s      the cycle's absolute deadline (release time)
t_wake         f8  s      when the loop actually woke for it
lateness       f8  s      t_wake - t_deadline (>= 0 on a real clock)
d_read         f8  s      drives.read() duration
d_compute      f8  s      controller.update() duration
d_write        f8  s      drives.write() duration
d_total        f8  s      read start -> write end
missed         ?          the cycle finished after the next deadline (t_deadline + T)
skipped        i4         deadlines skipped just before this cycle (overrun policy skip)
command_age    f8  s      age of the newest torque command the drives hold, at the write (or the wake)
y              (2,)f8 m   measured tool position (FK of the encoder angles)
xhat           (4,)f8     state estimate [px, py, vx, vy] (m, m/s)
r              (2,)f8 m   reference position at this cycle
u_r, u_a, u    (4,)f8 Nm  reference part, attenuation part, total torque command
solver_status  i1         :data:`SOLVER_STATUS` code of the online solve (0 = none)
sqrt_j         f8         square root of the MPC cost (0 when not applicable)
drive_state    (4,)i1     ``drivers.base.DriveState`` of the drive set after the read (the same for
                          the four; each drive's own CiA 402 state is in drive_status)
drive_status   (4,)u2     CiA 402 statusword (or emulated) per drive
theta          (4,)f8 rad encoder angles read this cycle
safety         i1         :data:`SAFETY` code; non-zero on the cycle the supervisor tripped
============== ========== ==========================================================

On a cycle the supervisor stops before the controller ran (a fault seen in
the read), ``u`` is 0 and the controller's fields keep the previous cycle's
values; ``d_compute`` is 0.
"""
from __future__ import annotations

from enum import IntEnum

import numpy as np

CYCLE_DTYPE = np.dtype([
    ("cycle", "i8"),
    ("seq", "i8"),
    ("t_deadline", "f8"),
    ("t_wake", "f8"),
    ("lateness", "f8"),
    ("d_read", "f8"),
    ("d_compute", "f8"),
    ("d_write", "f8"),
    ("d_total", "f8"),
    ("missed", "?"),
    ("skipped", "i4"),
    ("command_age", "f8"),
    ("y", "f8", (2,)),
    ("xhat", "f8", (4,)),
    ("r", "f8", (2,)),
    ("u_r", "f8", (4,)),
    ("u_a", "f8", (4,)),
    ("u", "f8", (4,)),
    ("solver_status", "i1"),
    ("sqrt_j", "f8"),
    ("drive_state", "i1", (4,)),
    ("drive_status", "u2", (4,)),
    ("theta", "f8", (4,)),
    ("safety", "i1"),
])


class SolverStatus(IntEnum):
    """Outcome of the controller's online solve in one cycle (record field ``solver_status``)."""

    NONE = 0          # no online solve (linear law, computed torque)
    OPTIMAL = 1       # solved to the requested accuracy
    INACCURATE = 2    # solved, accuracy below the request (result still used)
    MAX_ITER = 3      # iteration limit reached (result used, flagged)
    INFEASIBLE = 4    # no feasible point; fallback command used
    FALLBACK = 5      # solve skipped (no time left) or failed; the last plan + K_x feedback (or the static H_a law) ran
    ERROR = 6         # the solver raised; fallback command used
    SATURATED = 7     # the move was scaled down into the torque box (saturate, or the box solve's budget ran out)


#: code -> name of every ``solver_status`` value.
SOLVER_STATUS: dict[int, str] = {int(s): s.name.lower() for s in SolverStatus}


class SafetyCode(IntEnum):
    """Why the safety supervisor stopped the robot (record field ``safety``)."""

    OK = 0
    DRIVE_FAULT = 1           # a drive reports a fault (fault bit, FAULT state, EMCY)
    HEARTBEAT_LOST = 2        # a drive's heartbeat / bus communication was lost
    STALE_FEEDBACK = 3        # no fresh TPDO for more than loop.stale_limit cycles
    ESTIMATOR_DIVERGED = 4    # the state estimate left its plausible region
    COMMAND_AGE = 5           # the drives' command older than loop.max_command_age (the loop stalled)
    EXCEPTION = 6             # read / update / write raised
    NONFINITE = 7             # the command or the measurement is not finite
    SIDECAR_LOST = 8          # command plane on, no sidecar for telemetry.sidecar_grace: no remote stop left


#: code -> name of every ``safety`` value.
SAFETY: dict[int, str] = {int(s): s.name.lower() for s in SafetyCode}


def new_records(n: int) -> np.ndarray:
    """A zeroed, preallocated array of ``n`` cycle records (shape (n,))."""
    return np.zeros(n, dtype=CYCLE_DTYPE)
