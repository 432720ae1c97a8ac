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
        self._bytes = self._buf.view(np.uint8).reshape(self._buf.shape[0], CYCLE_DTYPE.itemsize)
        self._n = 0
        self.dropped = 0
        self.events: list[tuple[float, str, str, dict | None]] = []
        self._src: np.void | None = None            # the record last pushed, and its bytes (a view)
        self._src_bytes: np.ndarray | None = None

    def push(self, rec: np.void) -> None:
        """Copy ``rec`` into the next slot; drop and count when full. RT-safe.

        A :data:`CYCLE_DTYPE` record is copied as its bytes, through a byte view of it made
        once for the loop's one reused record (about 1 us, against about 5 us for numpy's
        field-by-field copy of a structured item); another dtype goes field by field."""
        n = self._n
        if n < self._buf.shape[0]:
            if rec is not self._src:
                self._src = rec
                self._src_bytes = np.frombuffer(rec, np.uint8) if rec.dtype == CYCLE_DTYPE else None
            if self._src_bytes is not None:
                self._bytes[n] = self._src_bytes
            else:
                self._buf[n] = rec
            self._n = n + 1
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
