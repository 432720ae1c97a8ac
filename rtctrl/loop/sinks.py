"""Where the loop puts each cycle record: :class:`ArraySink` and :class:`EventLog`
(implementations of :class:`rtctrl.protocols.RecordSink`).

A sink receives the loop's one reused record every cycle and must copy it
(the loop overwrites it in the next cycle). The daemon's sink is the
shared-memory ring of the sidecar (``rtctrl.telemetry.sidecar``); offline runs
and tests use :class:`ArraySink`.
"""
from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from rtctrl.record import CYCLE_DTYPE


class EventLog:
    """A sink that keeps only the last ``capacity`` events (the daemon's summary); records are ignored."""

    def __init__(self, capacity: int = 256) -> None:
        self.dropped = 0
        self.events: deque[tuple[float, str, str, dict | None]] = deque(maxlen=capacity)

    def push(self, rec: np.void) -> None:
        """Ignore the record. RT-safe."""

    def push_event(self, t: float, kind: str, text: str, data: dict[str, Any] | None = None) -> None:
        """Keep one event (the oldest go when full)."""
        self.events.append((t, kind, text, data))

    def close(self) -> None:
        """Nothing to flush."""


class ArraySink:
    """In-memory sink: a preallocated array of ``capacity`` records (offline runs, tests).

    ``records`` is the filled part (a view). Events go to the list ``events``
    as ``(t, kind, text, data)`` tuples; they are rare, so appending is fine.
    """

    def __init__(self, capacity: int) -> None:
        self._buf = np.zeros(int(capacity), dtype=CYCLE_DTYPE)
        self._n = 0
        self.dropped = 0
        self.events: list[tuple[float, str, str, dict | None]] = []

    def push(self, rec: np.void) -> None:
        """Copy ``rec`` into the next slot; drop and count when full. RT-safe."""
        if self._n < self._buf.shape[0]:
            self._buf[self._n] = rec
            self._n += 1
        else:
            self.dropped += 1

    def push_event(self, t: float, kind: str, text: str, data: dict[str, Any] | None = None) -> None:
        """Keep one event."""
        self.events.append((t, kind, text, data))

    def close(self) -> None:
        """Nothing to flush; the records stay readable."""

    @property
    def records(self) -> np.ndarray:
        """The records pushed so far, in order (shape (n,), a view of the buffer)."""
        return self._buf[: self._n]
