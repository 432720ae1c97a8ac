"""MCAP recorder: one file per run, one JSON message per cycle, bounded crash loss.

File layout (readable by Foxglove and the ``mcap`` tools):

* channels ``/rtctrl/cycle``, ``/rtctrl/events``, ``/rtctrl/status``, JSON
  messages with ``jsonschema`` schemas (:mod:`rtctrl.recording.schemas`);
  a message's ``log_time`` is its loop-clock time (cycle: ``t_deadline``)
  plus ``time_offset`` in ns since the Unix epoch, ``publish_time`` the
  writer's wall clock when it wrote it, ``sequence`` the cycle index (mod 2^32);
* metadata written at start: ``rtctrl.config`` (resolved config),
  ``rtctrl.design`` (gains, gamma, a), ``rtctrl.host`` (kernel, Python,
  real-time permissions), ``rtctrl.run`` (caller's run info),
  ``rtctrl.recording`` (recorder parameters); at close:
  ``rtctrl.deadline_stats`` (:func:`rtctrl.loop.stats.deadline_stats` of
  exactly the cycles written) and ``rtctrl.summary`` (recorder counters:
  cycles, events, status, chunks, first/last cycle, ``lost_cycles`` = deadline
  indices missing that no received record's ``skipped`` explains, i.e. records
  dropped before the recorder; and ``run``, the caller's run statistics). Metadata values are JSON text, one entry per
  top-level key (:func:`encode_metadata` / :func:`decode_metadata`);
* zstd chunks whose boundaries the recorder sets itself: a chunk closes
  when it is ``chunk_time`` old on the writer's wall clock, spans
  ``chunk_time`` of loop time, or holds ``chunk_size`` bytes. A closed chunk
  is handed to the OS at once (survives a kill of the writer), so at most
  ``chunk_time`` of messages are lost when the process dies.
  :meth:`Recorder.poll` closes an old chunk while no messages arrive.
"""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import IO, Any, Callable

import numpy as np
from mcap.writer import CompressionType, Writer

from rtctrl.record import SolverStatus
from rtctrl.errors import RecordingError
from rtctrl.loop.stats import DEFAULT_BIN_WIDTH, DEFAULT_HIST_MAX, DeadlineStats
from rtctrl.recording.codec import SCALAR_INDEX, encode_values, flat_values
from rtctrl.recording.host import host_info
from rtctrl.recording.schemas import (CHANNELS, CYCLE_TOPIC, EVENTS_TOPIC, MESSAGE_ENCODING, SCHEMA_ENCODING,
                                      STATUS_TOPIC)
from rtctrl.recording.settings import RecordingConfig

PROFILE = ""  # no well-known MCAP profile fits JSON + jsonschema
LIBRARY = "rtctrl-recorder/1"
#: Bytes a Message record adds to its payload inside a chunk (opcode, length, channel, sequence, 2 times).
_MESSAGE_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8
_COMPRESSION = {"zstd": CompressionType.ZSTD, "none": CompressionType.NONE}
_I_CYCLE, _I_SKIPPED, _I_T, _I_LATENESS, _I_COMPUTE, _I_TOTAL, _I_MISSED, _I_SOLVER, _I_AGE = (
    SCALAR_INDEX[k] for k in ("cycle", "skipped", "t_deadline", "lateness", "d_compute", "d_total", "missed",
                              "solver_status", "command_age"))
_FALLBACK = int(SolverStatus.FALLBACK)


def _jsonable(value: Any) -> Any:
    """JSON-ready copy: numpy -> Python, non-finite floats -> None, tuples -> lists."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value


def encode_metadata(doc: dict[str, Any]) -> dict[str, str]:
    """MCAP metadata map of a JSON document: top-level key -> JSON text of its value.

    Raises :class:`RecordingError` naming a key whose value is not JSON-serialisable.
    """
    out = {}
    for k, v in doc.items():
        try:
            out[str(k)] = json.dumps(_jsonable(v), separators=(",", ":"), allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise RecordingError(f"metadata key {k!r}: not JSON-serialisable ({exc})") from None
    return out


def decode_metadata(data: dict[str, str]) -> dict[str, Any]:
    """Inverse of :func:`encode_metadata`."""
    return {k: json.loads(v) for k, v in data.items()}


def recording_path(settings: RecordingConfig, record: str | Path | None = None,
                   now: float | None = None) -> Path:
    """Where a run records: ``record`` when given, else a new timestamped file in ``settings.folder``.

    The timestamped name is ``time.strftime(settings.file_pattern)`` of the
    local time ``now`` (default: now); ``-1``, ``-2``, ... is appended before
    ``.mcap`` when that file exists already.
    """
    if record is not None:
        return Path(record)
    folder = Path(settings.folder)
    name = time.strftime(settings.file_pattern, time.localtime(now))
    path = folder / name
    stem = name[: -len(".mcap")]
    i = 0
    while path.exists():
        i += 1
        path = folder / f"{stem}-{i}.mcap"
    return path


class Recorder:
    """Writes one run to an MCAP file (see the module docstring for the layout).

    ``config_doc``: the resolved configuration as a plain dict (``Config.to_dict()``);
    ``design``: gains, gamma, a (arrays allowed) or None; ``host``: defaults to
    :func:`~rtctrl.recording.host.host_info` of this process; ``run_info``:
    anything the caller wants kept (command line, controller kind, ...);
    ``time_offset``: seconds added to loop-clock times to get Unix time for
    ``log_time`` (default ``time.time() - time.monotonic()``, right for a
    CLOCK_MONOTONIC loop; pass ``time.time() - t0`` for a simulated clock
    starting at t0); ``settings``: the ``recording`` config section (default:
    its defaults); ``hist_bin`` / ``hist_max``: the loop's lateness histogram
    (``loop.hist_bin`` / ``hist_max``); ``stats_keep``: cycles whose durations are kept for exact
    percentiles in ``rtctrl.deadline_stats`` (None = all: memory grows with the run; an int bounds
    it, the histogram percentiles of :mod:`rtctrl.loop.stats` beyond).

    Not thread-safe; lives in the sidecar process, never in the loop. Raises
    :class:`RecordingError` when the file cannot be created or written.
    """

    def __init__(self, path: str | Path, *, config_doc: dict[str, Any], design: dict[str, Any] | None = None,
                 host: dict[str, Any] | None = None, run_info: dict[str, Any] | None = None,
                 settings: RecordingConfig | None = None, time_offset: float | None = None,
                 hist_bin: float = DEFAULT_BIN_WIDTH, hist_max: float = DEFAULT_HIST_MAX,
                 wall_clock: Callable[[], float] = time.monotonic, stats_keep: int | None = None) -> None:
        self.path = Path(path)
        self.settings = settings if settings is not None else RecordingConfig()
        self._wall = wall_clock
        offset = time.time() - time.monotonic() if time_offset is None else float(time_offset)
        self._offset_ns = int(round(offset * 1e9))
        self._chunk_time = float(self.settings.chunk_time)
        self._chunk_time_ns = int(round(self._chunk_time * 1e9))
        self._chunk_size = int(self.settings.chunk_size)
        self._stats = DeadlineStats(hist_bin, hist_max, keep=stats_keep)  # None: exact percentiles, growing
        self._closed = False
        # open chunk bookkeeping: wall time and log time of its first message, payload bytes
        self._chunk_wall: float | None = None
        self._chunk_first_ns = 0
        self._chunk_bytes = 0
        self.cycles = 0
        self.events = 0
        self.status = 0
        self.chunks = 0
        self.lost_cycles = 0
        self.first_cycle: int | None = None
        self.last_cycle: int | None = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file: IO[bytes] = open(self.path, "wb")
        except OSError as exc:
            raise RecordingError(f"cannot create recording {self.path}: {exc.strerror or exc}") from None
        # The recorder sets chunk boundaries itself: the library's own size trigger is disabled.
        self._writer = Writer(self._file, chunk_size=1 << 62, compression=_COMPRESSION[self.settings.compression])
        try:
            self._io(self._start, config_doc, design, host, run_info, offset, hist_bin, hist_max)
        except BaseException:
            self.discard()  # a failed start leaves no broken file behind
            raise

    # ------------------------------------------------------------------ writing
    def _start(self, config_doc: dict[str, Any], design: dict[str, Any] | None, host: dict[str, Any] | None,
               run_info: dict[str, Any] | None, offset: float, hist_bin: float, hist_max: float) -> None:
        w = self._writer
        w.start(profile=PROFILE, library=LIBRARY)
        self._channel: dict[str, int] = {}
        for topic, (name, schema) in CHANNELS.items():
            data = json.dumps(schema, separators=(",", ":")).encode()
            # schema and channel records travel in the first chunk: count their exact sizes
            self._chunk_bytes += (9 + 2 + 4 + len(name) + 4 + len(SCHEMA_ENCODING) + 4 + len(data)
                                  + 9 + 2 + 2 + 4 + len(topic) + 4 + len(MESSAGE_ENCODING) + 4)
            sid = w.register_schema(name=name, encoding=SCHEMA_ENCODING, data=data)
            self._channel[topic] = w.register_channel(topic=topic, message_encoding=MESSAGE_ENCODING,
                                                      schema_id=sid)
        self._cycle_ch = self._channel[CYCLE_TOPIC]
        w.add_metadata("rtctrl.config", encode_metadata(config_doc))
        if design is not None:
            w.add_metadata("rtctrl.design", encode_metadata(design))
        w.add_metadata("rtctrl.host", encode_metadata(host if host is not None else host_info()))
        if run_info is not None:
            w.add_metadata("rtctrl.run", encode_metadata(run_info))
        w.add_metadata("rtctrl.recording", encode_metadata({
            "time_offset": offset, "hist_bin": hist_bin, "hist_max": hist_max,
            "chunk_time": self._chunk_time, "chunk_size": self._chunk_size,
            "compression": self.settings.compression, "started": time.time()}))
        w.flush()  # metadata on disk now; schemas and channels go out with the first chunk

    def _io(self, fn: Callable[..., Any], *args: Any) -> Any:
        try:
            return fn(*args)
        except OSError as exc:
            raise RecordingError(f"cannot write recording {self.path}: {exc.strerror or exc}") from None

    def _add(self, channel: int, log_time: int, data: bytes, sequence: int) -> None:
        if self._closed:
            raise RecordingError(f"recording {self.path} is closed")
        if log_time < 0:
            log_time = 0
        now = self._wall()
        if self._chunk_wall is None:
            self._chunk_wall = now
            self._chunk_first_ns = log_time
        self._writer.add_message(channel_id=channel, log_time=log_time, data=data,
                                 publish_time=time.time_ns(), sequence=sequence & 0xFFFFFFFF)
        self._chunk_bytes += len(data) + _MESSAGE_OVERHEAD
        if (now - self._chunk_wall >= self._chunk_time or log_time - self._chunk_first_ns >= self._chunk_time_ns
                or self._chunk_bytes >= self._chunk_size):
            self.flush()

    def write_cycle(self, rec: np.void) -> None:
        """Record one CYCLE_DTYPE record as a ``/rtctrl/cycle`` message and account its deadline statistics."""
        v = flat_values(rec)
        cycle = v[_I_CYCLE]
        if self.last_cycle is None:
            self.first_cycle = cycle
        else:
            gap = cycle - self.last_cycle - 1 - v[_I_SKIPPED]
            if gap > 0:  # records that never reached the recorder (ring overflow)
                self.lost_cycles += gap
        self.last_cycle = cycle
        # same accounting as DeadlineStats.add_record, from the values already extracted
        self._stats.add(v[_I_LATENESS], v[_I_COMPUTE], v[_I_TOTAL], v[_I_MISSED], v[_I_SKIPPED],
                        v[_I_SOLVER] == _FALLBACK, v[_I_AGE])
        self.cycles += 1
        self._add(self._cycle_ch, self._offset_ns + int(round(v[_I_T] * 1e9)), encode_values(v), cycle)

    def write_event(self, t: float, kind: str, text: str, data: dict[str, Any] | None = None) -> None:
        """Record one ``/rtctrl/events`` message (t: loop-clock seconds)."""
        if not isinstance(kind, str) or not kind or not isinstance(text, str):
            raise RecordingError(f"event kind and text must be strings (kind non-empty), got {kind!r}, {text!r}")
        if data is not None and not isinstance(data, dict):
            raise RecordingError(f"event data must be a dict or None, got {type(data).__name__}")
        payload = json.dumps(_jsonable({"t": float(t), "kind": kind, "text": text, "data": data}),
                             separators=(",", ":"), allow_nan=False).encode()
        self.events += 1
        self._add(self._channel[EVENTS_TOPIC], self._offset_ns + int(round(float(t) * 1e9)), payload, self.events)

    def write_status(self, status: dict[str, Any]) -> None:
        """Record one ``/rtctrl/status`` message; ``status['t']`` (loop-clock seconds) is required."""
        t = status.get("t") if isinstance(status, dict) else None
        if isinstance(t, bool) or not isinstance(t, (int, float, np.floating)):
            raise RecordingError(f"status needs a numeric 't' (loop-clock seconds), got {t!r}")
        payload = json.dumps(_jsonable(status), separators=(",", ":"), allow_nan=False).encode()
        self.status += 1
        self._add(self._channel[STATUS_TOPIC], self._offset_ns + int(round(float(t) * 1e9)), payload, self.status)

    def flush(self) -> None:
        """Close the open chunk (if any) and hand everything written to the OS."""
        if self._chunk_wall is None:
            return
        self._io(self._writer.flush)
        self.chunks += 1
        self._chunk_wall = None
        self._chunk_bytes = 0

    def poll(self) -> None:
        """Close the open chunk if it is ``chunk_time`` old; call it while idle (no messages arriving)."""
        if self._chunk_wall is not None and self._wall() - self._chunk_wall >= self._chunk_time:
            self.flush()

    def deadline_stats(self) -> dict[str, Any]:
        """Deadline statistics of the cycles written so far (the dict of :mod:`rtctrl.loop.stats`)."""
        return self._stats.summary()

    def close(self, stats: dict[str, Any] | None = None) -> None:
        """Write the close-time metadata, the summary section and the footer; close the file (idempotent).

        ``stats``: the caller's own statistics of the run (loop's live deadline
        statistics, ring drops, ...), kept under ``rtctrl.summary`` / ``run``.
        """
        if self._closed:
            return
        self.flush()
        self._closed = True
        summary = {"cycles": self.cycles, "events": self.events, "status": self.status, "chunks": self.chunks,
                   "first_cycle": self.first_cycle, "last_cycle": self.last_cycle,
                   "lost_cycles": self.lost_cycles, "closed": time.time(), "run": stats}
        try:
            self._io(self._writer.add_metadata, "rtctrl.deadline_stats", encode_metadata(self.deadline_stats()))
            self._io(self._writer.add_metadata, "rtctrl.summary", encode_metadata(summary))
            self._io(self._writer.finish)
            self._io(self._file.flush)
            self._io(os.fsync, self._file.fileno())
        finally:
            self._file.close()

    def abort(self) -> None:
        """Stop writing after a write failure (disk full): close the file without the footer
        (idempotent; the file stays, truncated, for ``rtctrl recover``; nothing raises)."""
        self._closed = True
        try:
            self._file.close()
        except OSError:
            pass  # the buffered tail could not be written either; the descriptor is closed all the same

    def discard(self) -> None:
        """Abort and remove the file (a start that failed: the recording holds no run)."""
        self.abort()
        try:
            self.path.unlink()
        except OSError:
            pass

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
