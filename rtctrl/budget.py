"""An online time budget (ground floor): how long a recurring step takes, measured as it runs.

Used by the loop (the write's reserve before the deadline) and by the anytime MPC (whether
its solve still fits before the deadline). The estimate is mean + ``K`` mean absolute
deviations, both exponentially weighted (weight ``ALPHA`` on the newest sample): it
follows a loaded machine within tens of cycles and forgets one slow sample as fast.
``K`` = 1 (about the 80th percentile): a fallback costs some tracking (the last plan is
followed without re-planning), a miss costs one skipped period, so the fallback is kept for
solves that would clearly miss.
"""
from __future__ import annotations


class TimeBudget:
    """Running estimate (s) of a step's duration with a safety margin. RT-safe (floats only)."""

    ALPHA = 0.05
    K = 1.0
    #: per refused attempt, the estimate shrinks by this factor, so a step kept out by a
    #: stale estimate is tried again within a fraction of a second
    SHRINK = 0.99

    def __init__(self) -> None:
        self.mean = 0.0
        self.dev = 0.0

    @property
    def value(self) -> float:
        """The budget: mean + K deviations (s)."""
        return self.mean + self.K * self.dev

    def observe(self, seconds: float) -> None:
        """Account one measured duration (s)."""
        err = seconds - self.mean
        self.mean += self.ALPHA * err
        self.dev += self.ALPHA * ((err if err > 0.0 else -err) - self.dev)

    def shrink(self) -> None:
        """The step was not attempted (its budget did not fit): lower the estimate a little."""
        self.mean *= self.SHRINK
        self.dev *= self.SHRINK

    def reset(self) -> None:
        """Forget every sample."""
        self.mean = self.dev = 0.0
