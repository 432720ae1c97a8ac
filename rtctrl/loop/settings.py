"""The ``loop`` configuration section (light module: no heavy imports)."""
from __future__ import annotations

from dataclasses import dataclass

from rtctrl.schema import setting
from rtctrl.errors import ConfigError


#: s, longest run (loop.duration, --duration).
MAX_DURATION = 7 * 86400.0
#: Most bins of the lateness histogram (hist_max / hist_bin): it is preallocated.
MAX_HIST_BINS = 1_000_000


@dataclass(frozen=True)
class RealtimeConfig:
    """OS real-time measures, each off by default and applied only when asked.

    When one is asked for but the system refuses it (no privilege, no such
    CPU), the loop runs anyway, prints one warning and records the fact.
    """

    sched_fifo: bool = setting(False, doc="run the loop thread under SCHED_FIFO (needs CAP_SYS_NICE / RLIMIT_RTPRIO)")
    priority: int = setting(80, doc="SCHED_FIFO priority when sched_fifo is on", ge=1, le=99)
    mlockall: bool = setting(False, doc="lock all current and future pages in RAM (mlockall MCL_CURRENT|MCL_FUTURE)")
    cpu: int | None = setting(None, doc="pin the loop process to this CPU index (null = no pinning)", ge=0)


@dataclass(frozen=True)
class LoopConfig:
    """The fixed-period control loop: timing, overrun policy, safety limits, statistics."""

    period: float = setting(0.002, unit="s", doc="control period T (absolute deadlines t0 + k*T on CLOCK_MONOTONIC)",
                            gt=0.0, le=1.0)
    spin: float = setting(0.0002, unit="s",
                          doc="busy-wait this long before each deadline (sleep until deadline - spin, then spin)",
                          ge=0.0)
    overrun: str = setting("skip", doc="after a cycle that ends past the next deadline: skip = jump to the next "
                           "future deadline and count the skipped ones; the reference follows the deadlines (wall "
                           "time), right for real drives and the daemon; catch_up = run the late cycles back to back "
                           "(cycle count = deadline count: for deterministic replays on stepped plants)",
                           choices=("skip", "catch_up"))
    max_command_age: float = setting(0.1, unit="s", doc="safety stop when the newest torque command the drives "
                                     "hold is older than this (the loop stalled); a shorter stall is a recorded "
                                     "event. Keep it below drives.command_timeout, the drives' own timeout "
                                     "(100 ms: above the 10-50 ms stalls of a loaded PC without an RT kernel)",
                                     gt=0.0, le=1.0)
    stale_limit: int = setting(3, unit="cycles",
                               doc="a drive's feedback older than this many cycles -> safety stop", ge=1)
    divergence_limit: float = setting(0.005, unit="m", doc="estimator divergence: the estimated tool position "
                                      "farther than this from the measured one for divergence_cycles consecutive "
                                      "cycles (a non-finite estimate at once)", gt=0.0, le=1.0)
    divergence_cycles: int = setting(25, unit="cycles", doc="consecutive cycles beyond divergence_limit that "
                                     "declare the estimator diverged", ge=1)
    on_divergence: str = setting("stop", doc="what a divergence does: stop = safety stop; warn = record one event, "
                                 "count the diverged cycles and continue", choices=("stop", "warn"))
    gc: str = setting("disable", doc="garbage collector during a daemon run (offline runs leave it alone): "
                      "disable = collect, freeze and disable; freeze = collect and freeze, automatic collection "
                      "stays on; default = leave it alone",
                      choices=("disable", "freeze", "default"))
    duration: float | None = setting(None, unit="s", doc="run length (null = until the trajectory ends); at most "
                                     "a week: a longer daemon run is a restart", gt=0.0, le=MAX_DURATION)
    hist_bin: float = setting(10e-6, unit="s", doc="bin width of the lateness histogram", gt=0.0)
    hist_max: float = setting(0.005, unit="s", doc="upper end of the lateness histogram (beyond: overflow count)",
                              gt=0.0)
    gate_seconds: float = setting(1.0, unit="s", doc="start-up gate: before enabling the drives, run this long at "
                                  "the period with the drives inactive, measure the platform (the run's timing "
                                  "certificate) and refuse to enable when it cannot hold the period; 0 = no gate",
                                  ge=0.0, le=60.0)
    allow_degraded: bool = setting(False, doc="enable the drives even when the start-up gate finds that the "
                                   "platform cannot hold the period (the certificate still says so)")
    realtime: RealtimeConfig = setting(RealtimeConfig(), doc="OS real-time measures (all off by default)")

    def validate(self) -> None:
        if self.max_command_age < 2 * self.period:
            raise ConfigError("max_command_age", f"must be >= 2 periods ({2 * self.period:g} s), "
                              f"got {self.max_command_age:g}")
        if self.spin >= self.period:
            raise ConfigError("spin", f"must be < period ({self.period:g} s), got {self.spin:g}")
        if self.hist_max < self.hist_bin:
            raise ConfigError("hist_max", f"must be >= hist_bin ({self.hist_bin:g} s), got {self.hist_max:g}")
        if self.hist_max / self.hist_bin > MAX_HIST_BINS:
            raise ConfigError("hist_bin", f"hist_max / hist_bin = {self.hist_max / self.hist_bin:.3g} bins, more than "
                              f"{MAX_HIST_BINS} (the histogram is preallocated)")
