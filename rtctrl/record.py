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


def _offset(name: str) -> int:
    """Byte offset of field ``name`` in :data:`CYCLE_DTYPE`."""
    fields = CYCLE_DTYPE.fields
    assert fields is not None
    return int(fields[name][1])


#: the fields a controller fills in each cycle record, in :func:`store_control_fields`' order
CONTROL_FIELDS = ("y", "xhat", "r", "u_r", "u_a", "u", "solver_status", "sqrt_j")
#: (byte offset, byte size) of each of :data:`CONTROL_FIELDS` in :data:`CYCLE_DTYPE`: where a compiled
#: cycle writes them (:func:`store_control_fields`)
CONTROL_LAYOUT = np.array([(_offset(f), CYCLE_DTYPE[f].itemsize) for f in CONTROL_FIELDS], dtype=np.int64)


def record_bytes(rec: np.void | np.ndarray | None) -> np.ndarray:
    """The bytes (itemsize,) uint8 of the cycle record ``rec`` (a structured scalar of
    :data:`CYCLE_DTYPE`, sharing its memory), or of a new scratch record for None (no record kept).
    What :func:`store_control_fields` writes into. Not RT."""
    one = new_records(1) if rec is None else np.asarray(rec).reshape(1)
    if one.dtype != CYCLE_DTYPE:
        raise TypeError(f"record_bytes: a record of CYCLE_DTYPE expected, got dtype {one.dtype}")
    if not one.flags.writeable:
        raise ValueError("record_bytes: the cycle record is read-only")
    return one.view(np.uint8)


def store_control_fields(rec: np.ndarray, layout: np.ndarray, y: np.ndarray, xhat: np.ndarray, r: np.ndarray,
                         u_r: np.ndarray, u_a: np.ndarray, u: np.ndarray, status: int, sqrt_j: float,
                         work: np.ndarray) -> None:
    """rec[f] = value for the :data:`CONTROL_FIELDS`, into the record's bytes ``rec`` (itemsize,) uint8
    (:func:`record_bytes`) at ``layout`` (:data:`CONTROL_LAYOUT`): y (2,), xhat (4,), r (2,), u_r, u_a,
    u (4,) float64, ``status`` (-128..127), ``sqrt_j``; ``work`` (>= 4,) float64 scratch. Called by
    the compiled cycles, where these were eight numpy stores by field (~10 µs in the loop). The packed
    dtype leaves the fields unaligned, so each value goes through the aligned ``work`` and is copied
    as bytes (no misaligned typed access). ValueError, before any write, when a vector's length is not
    its field's, a field ends past ``rec`` (compiled without bounds checks: it must not write past the
    record) or ``status`` is out of int8's range (as the store by name refuses it)."""
    if layout.shape[0] != 8 or layout.shape[1] != 2 or work.shape[0] < 4:
        raise ValueError("store_control_fields: layout (8, 2) and work (>= 4,) expected")
    if layout[6, 1] != 1 or layout[7, 1] != 8:
        raise ValueError("store_control_fields: solver_status (1 byte) and sqrt_j (8 bytes) expected")
    if not -128 <= status <= 127:
        raise ValueError("store_control_fields: status out of int8's range")
    for f in range(8):
        if layout[f, 0] < 0 or layout[f, 1] < 0 or layout[f, 1] > rec.shape[0] - layout[f, 0]:
            raise ValueError("store_control_fields: a field ends past the record")
    for f, v in enumerate((y, xhat, r, u_r, u_a, u)):
        if 8 * v.shape[0] != layout[f, 1] or v.shape[0] > work.shape[0]:
            raise ValueError("store_control_fields: a vector's length is not its field's")
    raw = work.view(np.uint8)
    for f, v in enumerate((y, xhat, r, u_r, u_a, u)):
        for i in range(v.shape[0]):
            work[i] = v[i]
        for i in range(layout[f, 1]):
            rec[layout[f, 0] + i] = raw[i]
    rec[layout[6, 0]] = status & 0xFF                      # the int8's two's complement byte
    work[0] = sqrt_j
    for i in range(8):
        rec[layout[7, 0] + i] = raw[i]
