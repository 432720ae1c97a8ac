"""Clocks of the loop: the real one (CLOCK_MONOTONIC) and a simulated one.

Both have ``now() -> float`` (seconds) and ``wait_until(t) -> t_wake``; the
loop runner does not know which one it drives, so offline simulation, tests
and the daemon share one code path and the clock cannot change the maths.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import time

_CLOCK_MONOTONIC = time.CLOCK_MONOTONIC
_TIMER_ABSTIME = 1
_EINTR = 4


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _libc_clock_nanosleep():
    """libc's clock_nanosleep, or None where ctypes cannot find it."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        fn = libc.clock_nanosleep
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.c_void_p]
    fn.restype = ctypes.c_int
    return fn


class MonotonicClock:
    """Real time on CLOCK_MONOTONIC; waits on absolute deadlines.

    :meth:`wait_until` sleeps with ``clock_nanosleep(CLOCK_MONOTONIC,
    TIMER_ABSTIME)`` until ``t - spin`` (absolute, so no drift accumulates;
    ctypes releases the GIL while asleep), then busy-waits until ``t``: the
    spin absorbs the kernel's wake-up latency up to ``spin`` seconds. Falls
    back to ``time.sleep`` of the remaining time where libc is not reachable.
    """

    simulated = False

    def __init__(self, spin: float = 0.0002) -> None:
        self.spin = float(spin)
        self._nanosleep = _libc_clock_nanosleep()
        self._ts = _Timespec()
        self._ts_ref = ctypes.byref(self._ts)

    @staticmethod
    def now() -> float:
        """Seconds on CLOCK_MONOTONIC. RT-safe."""
        return time.clock_gettime(_CLOCK_MONOTONIC)

    def wait_until(self, t: float) -> float:
        """Return at (just after) absolute time ``t``; returns the wake-up time. RT-safe.

        Returns at once, with the current time, when ``t`` has passed.
        """
        now = time.clock_gettime
        t_sleep = t - self.spin
        if now(_CLOCK_MONOTONIC) < t_sleep:
            if self._nanosleep is not None:
                sec = int(t_sleep)
                self._ts.tv_sec = sec
                self._ts.tv_nsec = int((t_sleep - sec) * 1e9)
                # EINTR (a signal) -> sleep again to the same absolute time.
                while self._nanosleep(_CLOCK_MONOTONIC, _TIMER_ABSTIME, self._ts_ref, None) == _EINTR:
                    pass
            else:
                time.sleep(max(0.0, t_sleep - now(_CLOCK_MONOTONIC)))
        t_now = now(_CLOCK_MONOTONIC)
        while t_now < t:
            t_now = now(_CLOCK_MONOTONIC)
        return t_now


class SimulatedClock:
    """Simulated time: :meth:`wait_until` jumps to the deadline instantly.

    ``advance(dt)`` lets a test stand-in model computation time (an
    artificially slow controller calls it inside ``update``).
    """

    simulated = True

    def __init__(self, t0: float = 0.0) -> None:
        self.t = float(t0)

    def now(self) -> float:
        """Current simulated time (s). RT-safe."""
        return self.t

    def wait_until(self, t: float) -> float:
        """Jump to ``t`` unless it has passed; returns the (simulated) wake-up time. RT-safe."""
        if t > self.t:
            self.t = float(t)
        return self.t

    def advance(self, dt: float) -> None:
        """Let ``dt`` seconds of simulated time pass (models work taking time)."""
        self.t += float(dt)
