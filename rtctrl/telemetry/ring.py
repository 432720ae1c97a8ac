"""Shared-memory channel between the real-time loop and its sidecar process.

Why: a second Python thread in the loop's process holds the GIL for
milliseconds at a time and makes the loop wake late (measured in
``benchmarks/bench_telemetry.py``). So the recorder and the zenoh publisher
live in another process and the loop only copies bytes into shared memory.

One :class:`Channel` is one ``multiprocessing.shared_memory`` segment holding
four single-producer / single-consumer rings (:class:`SpscRing`):

=========== ============== ========================================================
ring        direction      slot
=========== ============== ========================================================
records     loop -> side   one :data:`~rtctrl.record.CYCLE_DTYPE` record
events      loop -> side   :data:`EVENT_DTYPE` (t, kind, text, data as JSON bytes)
commands    side -> loop   :data:`COMMAND_DTYPE` (id, verb code, expiry time)
replies     loop -> side   :data:`REPLY_DTYPE` (id, ok, text)
=========== ============== ========================================================

plus a small control block (:data:`CONTROL_FIELDS`): the producer's "closed"
flag, the consumer's "ready" flag and its heartbeat.

Ring protocol: the producer writes the slot, then publishes it by storing
the new write index; the consumer copies slots up to the write index, then
stores the new read index. Each index has exactly one writer, so no lock is
needed. When the ring is full the producer does not wait: it drops the item
and increments ``dropped`` (written only by the producer), so
``written + dropped == offered`` holds exactly. This relies on the stores
becoming visible in program order (true on x86-64, TSO); see the README's
doubts for weakly ordered CPUs.
"""
from __future__ import annotations

import os
from multiprocessing import shared_memory

import numpy as np

from rtctrl.errors import TelemetryError
from rtctrl.record import CYCLE_DTYPE

#: Event slot: ``t`` s (loop clock), short ``kind`` word, one ``text`` line,
#: ``data`` = JSON object bytes (empty = None); ``truncated`` set when a field
#: was cut to fit.
EVENT_DTYPE = np.dtype([("t", "f8"), ("kind", "S32"), ("text", "S200"), ("data", "S512"),
                        ("truncated", "?")])
#: Command slot: ``id`` (sidecar-chosen, > 0), ``verb`` (index into
#: :data:`rtctrl.command_rules.VERBS`) and ``expires`` (CLOCK_MONOTONIC s, the same
#: clock in both processes): the loop drops a command it finds after that time.
COMMAND_DTYPE = np.dtype([("id", "u4"), ("verb", "u1"), ("expires", "f8")])
#: Reply slot: the command's ``id``, ``ok`` and one line of ``text``.
REPLY_DTYPE = np.dtype([("id", "u4"), ("ok", "?"), ("text", "S200")])

#: Indices of the control block (uint64 words).
CONTROL_FIELDS = ("closed", "ready", "heartbeat", "consumer_pid")

_HDR_WORDS = 16            # per ring: [0] write, [1] dropped, [8] read (own cache line)
_W, _D, _R = 0, 1, 8
_CTRL_WORDS = 8
_ALIGN = 64


def _aligned(n: int) -> int:
    return (n + _ALIGN - 1) // _ALIGN * _ALIGN


class RingError(TelemetryError):
    """The shared-memory channel cannot be built or opened."""


class SpscRing:
    """Fixed-capacity single-producer / single-consumer ring over a buffer.

    ``buf`` is any writable buffer (a shared-memory segment); the ring uses
    ``nbytes(dtype, capacity)`` bytes from ``offset``. The producer calls
    :meth:`push`, the consumer :meth:`pop_into` / :meth:`pop`.
    """

    def __init__(self, buf: memoryview, offset: int, dtype: np.dtype, capacity: int) -> None:
        self.check_capacity(capacity)
        self.dtype = np.dtype(dtype)
        self.capacity = int(capacity)
        self._hdr = np.ndarray((_HDR_WORDS,), np.uint64, buffer=buf, offset=offset)
        self._slots = np.ndarray((self.capacity,), self.dtype, buffer=buf, offset=offset + _HDR_WORDS * 8)

    @staticmethod
    def check_capacity(capacity: int) -> None:
        """Reject a capacity below 2."""
        if int(capacity) < 2:
            raise RingError(f"ring capacity must be >= 2, got {capacity}")

    @staticmethod
    def nbytes(dtype: np.dtype, capacity: int) -> int:
        """Bytes a ring of ``capacity`` slots of ``dtype`` occupies (cache-line aligned)."""
        return _aligned(_HDR_WORDS * 8 + np.dtype(dtype).itemsize * int(capacity))

    # ------------------------------------------------------------------ producer side
    def push(self, item: np.void | tuple) -> bool:
        """Copy ``item`` into the next free slot; False (and ``dropped`` += 1) when full.

        RT-safe: never blocks, never waits for the consumer, allocates nothing
        beyond numpy scalars. Producer only.
        """
        hdr = self._hdr
        w = int(hdr[_W])
        if w - int(hdr[_R]) >= self.capacity:
            hdr[_D] = int(hdr[_D]) + 1
            return False
        self._slots[w % self.capacity] = item
        hdr[_W] = w + 1           # publish after the slot is written
        return True

    # ------------------------------------------------------------------ consumer side
    def pop_into(self, out: np.ndarray) -> int:
        """Move up to ``len(out)`` items into ``out`` (oldest first); return how many. Consumer only."""
        hdr = self._hdr
        r = int(hdr[_R])
        n = min(int(hdr[_W]) - r, out.shape[0])
        if n <= 0:
            return 0
        i = r % self.capacity
        first = min(n, self.capacity - i)
        out[:first] = self._slots[i:i + first]
        if n > first:
            out[first:n] = self._slots[: n - first]
        hdr[_R] = r + n           # free the slots only after copying them
        return n

    def pop(self) -> np.void | None:
        """The oldest item (a copy) or None when empty. Consumer only; RT-safe."""
        hdr = self._hdr
        r = int(hdr[_R])
        if int(hdr[_W]) == r:
            return None
        item = self._slots[r % self.capacity].copy()
        hdr[_R] = r + 1
        return item

    # ------------------------------------------------------------------ either side
    @property
    def written(self) -> int:
        """Items accepted by :meth:`push` so far."""
        return int(self._hdr[_W])

    @property
    def read(self) -> int:
        """Items taken by the consumer so far."""
        return int(self._hdr[_R])

    @property
    def dropped(self) -> int:
        """Items refused because the ring was full."""
        return int(self._hdr[_D])

    def __len__(self) -> int:
        return int(self._hdr[_W]) - int(self._hdr[_R])


class Channel:
    """The loop <-> sidecar shared-memory segment: four rings and a control block.

    Create it in the loop's process with :meth:`create` (which owns and
    finally unlinks the segment); the sidecar process opens it with
    :meth:`attach` using :attr:`name`.
    """

    def __init__(self, shm: shared_memory.SharedMemory, capacities: tuple[int, int, int, int],
                 owner: bool) -> None:
        self._shm = shm
        self._owner = owner
        self.capacities = capacities
        buf = shm.buf
        self._ctrl = np.ndarray((_CTRL_WORDS,), np.uint64, buffer=buf, offset=0)
        off = _aligned(_CTRL_WORDS * 8)
        rings = []
        for dtype, cap in zip((CYCLE_DTYPE, EVENT_DTYPE, COMMAND_DTYPE, REPLY_DTYPE), capacities):
            rings.append(SpscRing(buf, off, dtype, cap))
            off += SpscRing.nbytes(dtype, cap)
        self.records, self.events, self.commands, self.replies = rings

    @staticmethod
    def size(capacities: tuple[int, int, int, int]) -> int:
        """Bytes of a segment with these ring capacities (records, events, commands, replies)."""
        dtypes = (CYCLE_DTYPE, EVENT_DTYPE, COMMAND_DTYPE, REPLY_DTYPE)
        return _aligned(_CTRL_WORDS * 8) + sum(SpscRing.nbytes(d, c) for d, c in zip(dtypes, capacities))

    @classmethod
    def create(cls, records: int, events: int = 256, commands: int = 16, replies: int = 16) -> "Channel":
        """A new zeroed segment (not RT: allocates shared memory)."""
        caps = (int(records), int(events), int(commands), int(replies))
        for c in caps:
            SpscRing.check_capacity(c)
        shm = shared_memory.SharedMemory(create=True, size=cls.size(caps))  # zero-filled (ftruncate)
        return cls(shm, caps, owner=True)

    @classmethod
    def attach(cls, name: str, capacities: tuple[int, int, int, int]) -> "Channel":
        """Open an existing segment from another process.

        Meant for a process started with the ``spawn`` method by the creator:
        it shares the creator's resource tracker, so the segment is unlinked
        once, by the creator (or by the tracker if the creator dies).
        """
        try:
            shm = shared_memory.SharedMemory(name=name)
        except FileNotFoundError:
            raise RingError(f"shared-memory segment {name!r} does not exist") from None
        return cls(shm, tuple(capacities), owner=False)

    @property
    def name(self) -> str:
        """The shared-memory segment's name (pass it to :meth:`attach`)."""
        return self._shm.name

    def get(self, field: str) -> int:
        """One control word (see :data:`CONTROL_FIELDS`)."""
        return int(self._ctrl[CONTROL_FIELDS.index(field)])

    def set(self, field: str, value: int) -> None:
        """Store one control word; each word has one writer (closed: loop; the rest: sidecar)."""
        self._ctrl[CONTROL_FIELDS.index(field)] = value

    def mark_consumer(self) -> None:
        """Called by the sidecar once it is ready to consume."""
        self.set("consumer_pid", os.getpid())
        self.set("ready", 1)

    def close(self) -> None:
        """Release this process's mapping; the creator also unlinks the segment."""
        # numpy views must go before the buffer can be released.
        self._ctrl = None
        self.records = self.events = self.commands = self.replies = None
        try:
            self._shm.close()
        except BufferError:
            pass  # someone still holds a view; the mapping goes with the process
        if self._owner:
            self._shm.unlink()
            self._owner = False
