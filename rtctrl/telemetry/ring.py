"""Shared-memory channel between the real-time loop and its sidecar process.

Why: a second Python thread in the loop's process holds the GIL for
milliseconds at a time and makes the loop wake late (measured in
``benchmarks/bench_telemetry.py``). So the recorder and the zenoh publisher
live in another process and the loop only copies bytes into shared memory.

One :class:`Channel` is one ``multiprocessing.shared_memory`` segment holding
five single-producer / single-consumer rings (:class:`SpscRing`):

=========== ============== ========================================================
ring        direction      slot
=========== ============== ========================================================
records     loop -> side   one :data:`~rtctrl.record.CYCLE_DTYPE` record
events      loop -> side   :data:`EVENT_DTYPE` (t, kind, text, data as JSON bytes)
commands    side -> loop   :data:`COMMAND_DTYPE` (id, verb code, expiry time)
stops       side -> loop   :data:`COMMAND_DTYPE`: ``stop`` only, its own slots, polled first
replies     loop -> side   :data:`REPLY_DTYPE` (id, ok, text); at least as many slots as
                           commands + stops, so that it can never overflow (see
                           :mod:`rtctrl.telemetry.commands`)
=========== ============== ========================================================

plus a small control block (:data:`CONTROL_FIELDS`, one writer per word).

Segments are named ``rtctrl-<owner pid>-<owner start time>-<random>``
(:data:`SHM_PREFIX`): :meth:`Channel.create` first unlinks the segments of
owners that are gone (:func:`reclaim_stale`), so a run killed as a whole
(SIGKILL of the process group, the OOM killer: no code of ours runs) leaks
its segment only until the next start.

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
import re
import secrets
import weakref
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np

from rtctrl.errors import TelemetryError
from rtctrl.record import CYCLE_DTYPE
from rtctrl.stop_signals import stop_signals_blocked

#: Bytes of an event's JSON ``data`` (the start-up gate's timing certificate is the largest:
#: about 0.5-0.7 kB with the platform facts).
EVENT_DATA_BYTES = 2048
#: Event slot: ``t`` s (loop clock), short ``kind`` word, one ``text`` line,
#: ``data`` = JSON object bytes (empty = None); ``truncated`` set when a field
#: was cut to fit.
EVENT_DTYPE = np.dtype([("t", "f8"), ("kind", "S32"), ("text", "S200"), ("data", f"S{EVENT_DATA_BYTES}"),
                        ("truncated", "?")])
#: Command slot: ``id`` (sidecar-chosen, > 0), ``verb`` (index into
#: :data:`rtctrl.command_rules.VERBS`) and ``expires`` (CLOCK_MONOTONIC s, the same
#: clock in both processes): the loop drops a command it finds after that time.
COMMAND_DTYPE = np.dtype([("id", "u8"), ("verb", "u1"), ("expires", "f8")])
#: Reply slot: the command's ``id``, ``ok`` and one line of ``text``.
REPLY_DTYPE = np.dtype([("id", "u8"), ("ok", "?"), ("text", "S200")])

#: Words of the control block (uint64), with their one writer:
#:
#: * ``closed`` (loop): no more records come;
#: * ``ready``, ``heartbeat``, ``consumer_pid`` (sidecar): it consumes; passes of its loop; its pid;
#: * ``taken`` (loop): id of the command the loop took last (see :meth:`Sidecar.poll_command`);
#: * ``next_id`` (sidecar): the next command id (a restarted sidecar continues the sequence);
#: * ``valid_from`` (sidecar): first id issued by the live sidecar; older ones are a dead sidecar's;
#: * ``durable`` (sidecar): records (ring index) handed to the OS in a closed chunk of the recording.
CONTROL_FIELDS = ("closed", "ready", "heartbeat", "consumer_pid", "taken", "next_id", "valid_from", "durable")
_CONTROL_INDEX = {name: i for i, name in enumerate(CONTROL_FIELDS)}
#: Prefix of every segment's name (then ``<pid>-<start time>-<random hex>``).
SHM_PREFIX = "rtctrl-"
_SHM_DIR = Path("/dev/shm")
_NAME = re.compile(r"^" + re.escape(SHM_PREFIX) + r"(\d+)-(\d+)-[0-9a-f]+$")

_HDR_WORDS = 16            # per ring: [0] write, [1] dropped, [8] read (own cache line)
_W, _D, _R = 0, 1, 8
_CTRL_WORDS = 16
_ALIGN = 64
#: ring order inside a segment
RINGS = ("records", "events", "commands", "stops", "replies")
_DTYPES = (CYCLE_DTYPE, EVENT_DTYPE, COMMAND_DTYPE, COMMAND_DTYPE, REPLY_DTYPE)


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
        w = hdr.item(_W)          # .item(): a Python int, no numpy scalar (the hot path)
        if w - hdr.item(_R) >= self.capacity:
            hdr[_D] = hdr.item(_D) + 1
            return False
        self._slots[w % self.capacity] = item
        hdr[_W] = w + 1           # publish after the slot is written
        return True

    # ------------------------------------------------------------------ consumer side
    def pop_into(self, out: np.ndarray) -> int:
        """Move up to ``len(out)`` items into ``out`` (oldest first); return how many. Consumer only."""
        hdr = self._hdr
        r = hdr.item(_R)
        n = min(hdr.item(_W) - r, out.shape[0])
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
        r = hdr.item(_R)
        if hdr.item(_W) == r:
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


def _start_time(pid: int) -> int | None:
    """Start time of process ``pid`` (clock ticks since boot, /proc/<pid>/stat field 22), None if gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_bytes()
    except OSError:
        return None
    try:
        return int(stat[stat.rindex(b")") + 2:].split()[19])
    except (ValueError, IndexError):
        return None


def _owner_alive(pid: int, start: int) -> bool:
    """Whether the process that created a segment still runs (same pid AND same start time: a reused
    pid is another process)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass                       # another user's live process
    now = _start_time(pid)
    return now is None or now == start   # no /proc: trust the pid


def segment_name(pid: int | None = None) -> str:
    """A new segment name ``rtctrl-<pid>-<start time>-<random>`` for process ``pid`` (default: this one)."""
    pid = os.getpid() if pid is None else pid
    return f"{SHM_PREFIX}{pid}-{_start_time(pid) or 0}-{secrets.token_hex(4)}"


def reclaim_stale(directory: Path = _SHM_DIR) -> list[str]:
    """Unlink the rtctrl segments whose owner process is gone; returns their names. Not RT.

    Only names of the form :func:`segment_name` makes are considered; a live owner's segment is never
    touched. (Containers with a private /dev/shm see only their own segments.)
    """
    removed: list[str] = []
    try:
        entries = list(directory.iterdir())
    except OSError:
        return removed
    for entry in entries:
        m = _NAME.match(entry.name)
        if m is None or _owner_alive(int(m.group(1)), int(m.group(2))):
            continue
        try:
            entry.unlink()
        except OSError:
            continue               # gone already, or not ours to remove
        removed.append(entry.name)
    return removed


def _unlink(shm: shared_memory.SharedMemory) -> None:
    try:
        shm.unlink()
    except FileNotFoundError:
        pass


class Channel:
    """The loop <-> sidecar shared-memory segment: five rings and a control block.

    Create it in the loop's process with :meth:`create` (which owns and
    finally unlinks the segment: at :meth:`close`, or when the object is
    garbage-collected or the interpreter exits); the sidecar process opens it
    with :meth:`attach` using :attr:`name` and :attr:`capacities`.
    """

    def __init__(self, shm: shared_memory.SharedMemory, capacities: tuple[int, ...], owner: bool) -> None:
        if len(capacities) != len(RINGS):
            raise RingError(f"a channel has {len(RINGS)} rings {RINGS}, got capacities {capacities}")
        self._shm = shm
        self._owner = owner
        self.capacities = tuple(int(c) for c in capacities)
        buf = shm.buf
        assert buf is not None, "shared memory not mapped"
        self._ctrl: np.ndarray | None = np.ndarray((_CTRL_WORDS,), np.uint64, buffer=buf, offset=0)
        off = _aligned(_CTRL_WORDS * 8)
        rings = []
        for dtype, cap in zip(_DTYPES, self.capacities):
            rings.append(SpscRing(buf, off, dtype, cap))
            off += SpscRing.nbytes(dtype, cap)
        self.records: SpscRing = rings[0]
        self.events: SpscRing = rings[1]
        self.commands: SpscRing = rings[2]
        self.stops: SpscRing = rings[3]
        self.replies: SpscRing = rings[4]
        # the creator unlinks even when close() is never called (an exception, interpreter exit)
        self._finalizer = weakref.finalize(self, _unlink, shm) if owner else None

    @staticmethod
    def size(capacities: tuple[int, ...]) -> int:
        """Bytes of a segment with these ring capacities (records, events, commands, stops, replies)."""
        return _aligned(_CTRL_WORDS * 8) + sum(SpscRing.nbytes(d, c) for d, c in zip(_DTYPES, capacities))

    @classmethod
    def create(cls, records: int, events: int = 256, commands: int = 16, replies: int | None = None,
               stops: int = 4) -> "Channel":
        """A new zeroed segment (not RT: allocates shared memory); reclaims stale segments first.

        ``replies`` defaults to (and must be at least) ``commands + stops``: every command in flight
        has its reply slot, so the reply ring cannot overflow.
        """
        replies = int(commands) + int(stops) if replies is None else int(replies)
        caps = (int(records), int(events), int(commands), int(stops), replies)
        for c in caps:
            SpscRing.check_capacity(c)
        if replies < caps[2] + caps[3]:
            raise RingError(f"reply ring capacity {replies} < commands {caps[2]} + stops {caps[3]}: "
                            "a reply could find no slot")
        reclaim_stale()
        # the first segment starts multiprocessing's resource tracker: with the stop signals blocked, so
        # that a signal to the whole process group does not kill it (rtctrl.stop_signals)
        with stop_signals_blocked():
            shm = shared_memory.SharedMemory(name=segment_name(), create=True, size=cls.size(caps))  # zero-filled
        return cls(shm, caps, owner=True)

    @classmethod
    def attach(cls, name: str, capacities: tuple[int, ...]) -> "Channel":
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
        """One control word (see :data:`CONTROL_FIELDS`). RT-safe (the loop reads the heartbeat per cycle)."""
        assert self._ctrl is not None, "channel closed"
        return int(self._ctrl[_CONTROL_INDEX[field]])

    def set(self, field: str, value: int) -> None:
        """Store one control word; each word has one writer (see :data:`CONTROL_FIELDS`)."""
        assert self._ctrl is not None, "channel closed"
        self._ctrl[_CONTROL_INDEX[field]] = value

    def mark_consumer(self) -> None:
        """Called by the sidecar once it is ready to consume."""
        self.set("consumer_pid", os.getpid())
        self.set("ready", 1)

    def close(self) -> None:
        """Release this process's mapping; the creator also unlinks the segment (idempotent)."""
        # numpy views must go before the buffer can be released.
        self._ctrl = None
        self.records = self.events = self.commands = self.stops = self.replies = None  # type: ignore[assignment]
        try:
            self._shm.close()
        except BufferError:
            pass  # someone still holds a view; the mapping goes with the process
        if self._owner:
            self._owner = False
            if self._finalizer is not None:
                self._finalizer()          # unlinks once
