"""Deadline arithmetic and the real-time session of the loop process.

:class:`Deadlines` holds the absolute deadlines t0 + k*T (computed by
multiplication, so no error accumulates) and applies the overrun policy.
:class:`RealtimeSession` applies, for the duration of a run, what the
``loop`` configuration asks for: CPU affinity, SCHED_FIFO, mlockall, the
garbage-collection policy, and always BLAS pinned to one thread. A measure
that is asked for but refused by the system gives one warning (logger
``rtctrl.loop``) and a recorded fact; the run goes on.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import math
import os
from typing import Any

from rtctrl.errors import ConfigError
from rtctrl.loop.settings import LoopConfig

log = logging.getLogger("rtctrl.loop")

_MCL_CURRENT = 1
_MCL_FUTURE = 2


class Deadlines:
    """Absolute deadlines of a fixed-period loop and its overrun policy.

    ``k`` is the index of the current deadline ``t(k) = t0 + k*period``.
    After a cycle that finished at ``t_done``, :meth:`advance` moves to the
    next deadline: ``catch_up`` always takes k + 1 (late cycles then run back
    to back); ``skip`` takes the first deadline strictly after ``t_done`` when
    k + 1 has already passed, and returns how many deadlines it skipped.
    """

    def __init__(self, period: float, overrun: str) -> None:
        if overrun not in ("skip", "catch_up"):
            raise ConfigError("loop.overrun", f"must be skip or catch_up, got {overrun!r}")
        self.period = float(period)
        self.skip = overrun == "skip"
        self.t0 = 0.0
        self.k = 0

    def start(self, t0: float) -> None:
        """Deadline 0 at ``t0`` (s)."""
        self.t0 = float(t0)
        self.k = 0

    def at(self, k: int) -> float:
        """Absolute time of deadline ``k``. RT-safe."""
        return self.t0 + k * self.period

    def advance(self, t_done: float) -> int:
        """Move to the next deadline after a cycle ending at ``t_done``; returns the skipped count. RT-safe."""
        k_next = self.k + 1
        skipped = 0
        if self.skip and t_done > self.at(k_next):
            k_target = math.floor((t_done - self.t0) / self.period) + 1
            if self.at(k_target) <= t_done:  # rounding at an exact multiple
                k_target += 1
            skipped = k_target - k_next
            k_next = k_target
        self.k = k_next
        return skipped


class RealtimeSession:
    """Context manager: the process-wide real-time measures of one run.

    On enter: CPU affinity (``realtime.cpu``), SCHED_FIFO at
    ``realtime.priority``, ``mlockall``, the ``gc`` policy (collect then
    freeze; ``disable`` also switches automatic collection off), and
    ``threadpoolctl.threadpool_limits(1)`` for BLAS/OpenMP. On exit
    everything is restored. ``facts`` (a JSON-ready dict) records what was
    asked, what was applied and each refusal.
    """

    def __init__(self, settings: LoopConfig) -> None:
        self.cfg = settings
        self.facts: dict[str, Any] = {"warnings": []}
        self._restore: list[Any] = []

    def _refused(self, what: str, why: str) -> None:
        text = f"real-time measure {what} refused: {why}; running without it"
        log.warning("rtctrl: warning: %s", text)
        self.facts["warnings"].append(text)

    def __enter__(self) -> "RealtimeSession":
        rt = self.cfg.realtime
        facts = self.facts
        if rt.cpu is not None:
            facts["cpu_affinity"] = self._affinity(rt.cpu)
        if rt.sched_fifo:
            facts["sched_fifo"] = self._fifo(rt.priority)
        if rt.mlockall:
            facts["mlockall"] = self._mlockall()
        facts["gc"] = self._gc(self.cfg.gc)
        facts["blas_threads"] = self._blas()
        return self

    def __exit__(self, *exc: Any) -> None:
        while self._restore:
            self._restore.pop()()

    # ---------------------------------------------------------------- measures
    def _affinity(self, cpu: int) -> bool:
        try:
            before = os.sched_getaffinity(0)
            os.sched_setaffinity(0, {cpu})
        except (OSError, AttributeError) as exc:
            self._refused(f"cpu affinity {cpu}", str(exc))
            return False
        self._restore.append(lambda: os.sched_setaffinity(0, before))
        return True

    def _fifo(self, priority: int) -> bool:
        try:
            before = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, AttributeError) as exc:
            self._refused(f"SCHED_FIFO priority {priority}", str(exc))
            return False
        self._restore.append(lambda: os.sched_setscheduler(0, before[0], before[1]))
        return True

    def _mlockall(self) -> bool:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
            if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
                raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
        except (OSError, AttributeError) as exc:
            self._refused("mlockall", str(exc))
            return False
        self._restore.append(libc.munlockall)
        return True

    def _gc(self, policy: str) -> str:
        if policy == "default":
            return policy
        gc.collect()
        gc.freeze()  # long-lived objects out of the young generations: later collections stay short
        self._restore.append(gc.unfreeze)
        if policy == "disable" and gc.isenabled():
            gc.disable()
            self._restore.append(gc.enable)
        return policy

    def _blas(self) -> int | None:
        try:
            from threadpoolctl import threadpool_limits
        except ImportError as exc:
            self._refused("BLAS single thread", str(exc))
            return None
        limiter = threadpool_limits(1)
        self._restore.append(limiter.restore_original_limits)
        return 1
