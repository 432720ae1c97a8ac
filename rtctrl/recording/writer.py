"""MCAP recorder: one run in one or more files (rotation), one JSON message per cycle, bounded crash loss.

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
  exactly the cycles of the file) and ``rtctrl.summary`` (the file's counters:
  cycles, events, status, chunks, first/last cycle, ``lost_cycles`` = deadline
  indices missing that no received record's ``skipped`` explains, i.e. records
  dropped before the recorder; ``segment``, ``rotated``, ``next``, ``retention``; and ``run``, the
  caller's run statistics, in the run's last file). Metadata values are JSON text, one entry per
  top-level key (:func:`encode_metadata` / :func:`decode_metadata`);
* zstd chunks whose boundaries the recorder sets itself: a chunk closes
  when it is ``chunk_time`` old on the writer's wall clock, spans
  ``chunk_time`` of loop time, or holds ``chunk_size`` bytes. A closed chunk
  is handed to the OS at once (survives a kill of the writer), so at most
  ``chunk_time`` of messages are lost when the process dies.
  :meth:`Recorder.poll` closes an old chunk while no messages arrive;
* with ``foxglove_log``: ``/rtctrl/log`` (``foxglove.Log``, protobuf) beside ``/rtctrl/events``, one per
  event; with a ``scene`` feed: ``/rtctrl/scene`` and ``/rtctrl/tf`` at ``recording.scene_rate``
  (:mod:`rtctrl.recording.foxglove_channels`, :mod:`rtctrl.telemetry.scene`);
* rotation (``recording.rotate_bytes`` / ``rotate_seconds`` of the file's cycles; checked before each
  cycle, never before an event or status, so every file holds cycles): the file is finished (close-time metadata
  of its own cycles, summary, footer) and the run goes on in ``<stem>_000001.mcap``, ... with the same
  start metadata plus ``rtctrl.recording`` ``segment`` / ``previous``, so that every file stands alone
  (``rtctrl stats FILE``); the timing certificate (the ``certificate`` event) is kept in every file
  from the one it arrived in on as ``rtctrl.certificate`` metadata. Whenever a file starts, retention
  deletes the oldest recordings of the folder (``keep_files`` / ``keep_bytes``,
  :mod:`rtctrl.recording.rotation`), never the file being written; what it deleted is an event
  (kind ``recording``) and in the file's ``rtctrl.summary`` ``retention``.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Callable, Protocol

import numpy as np
from mcap.writer import CompressionType, Writer

from rtctrl.record import SolverStatus
from rtctrl.errors import RecordingError
from rtctrl.loop.stats import DEFAULT_BIN_WIDTH, DEFAULT_HIST_MAX, DeadlineStats
from rtctrl.outfiles import not_a_regular_file
from rtctrl.recording.codec import SCALAR_INDEX, encode_values, flat_values
from rtctrl.recording.host import host_info
from rtctrl.recording.rotation import apply_retention, family_regex, resolve_folder, segment_path
from rtctrl.recording.schemas import (CHANNELS, CYCLE_TOPIC, EVENTS_TOPIC, LOG_TOPIC, MESSAGE_ENCODING,
                                      SCHEMA_ENCODING, STATUS_TOPIC)
from rtctrl.recording.settings import RecordingConfig

if TYPE_CHECKING:
    from rtctrl.recording.foxglove_channels import NativeChannel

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

    The folder is :func:`rtctrl.recording.rotation.resolve_folder` of ``settings.folder`` (relative:
    inside the state directory). The timestamped name is ``time.strftime(settings.file_pattern)`` of the
    local time ``now`` (default: now); ``-1``, ``-2``, ... is appended before ``.mcap`` when that file
    exists already.
    """
    if record is not None:
        return Path(record)
    folder = resolve_folder(settings.folder)
    name = time.strftime(settings.file_pattern, time.localtime(now))
    path = folder / name
    stem = name[: -len(".mcap")]
    i = 0
    while path.exists():
        i += 1
        path = folder / f"{stem}-{i}.mcap"
    return path


@dataclasses.dataclass
class _FileCounts:
    """The counters of one file (its ``rtctrl.summary``)."""

    cycles: int = 0
    events: int = 0
    status: int = 0
    chunks: int = 0
    lost_cycles: int = 0
    first_cycle: int | None = None
    last_cycle: int | None = None


class NativeFeed(Protocol):
    """Foxglove-native messages derived from the cycle records (:class:`rtctrl.telemetry.scene.SceneFeed`)."""

    #: topics it writes (keys of :data:`rtctrl.recording.foxglove_channels.NATIVE_CHANNELS`)
    topics: tuple[str, ...]

    def messages(self, rec: np.void, stamp_ns: int) -> list[tuple[str, bytes]]:
        """(topic, protobuf bytes) due for ``rec`` (its log time ``stamp_ns``); usually none."""
        ...


class Recorder:
    """Writes one run to MCAP files (see the module docstring for the layout and the rotation).

    ``path``: the run's first file; ``config_doc``: the resolved configuration as a plain dict
    (``Config.to_dict()``); ``design``: gains, gamma, a (arrays allowed) or None; ``host``: defaults to
    :func:`~rtctrl.recording.host.host_info` of this process; ``run_info``:
    anything the caller wants kept (command line, controller kind, ...);
    ``time_offset``: seconds added to loop-clock times to get Unix time for
    ``log_time`` (default ``time.time() - time.monotonic()``, right for a
    CLOCK_MONOTONIC loop; pass ``time.time() - t0`` for a simulated clock
    starting at t0); ``settings``: the ``recording`` config section (default:
    its defaults); ``hist_bin`` / ``hist_max``: the loop's lateness histogram
    (``loop.hist_bin`` / ``hist_max``); ``stats_keep``: cycles whose durations are kept for exact
    percentiles in ``rtctrl.deadline_stats`` (None = all: memory grows with the file; an int bounds
    it, the histogram percentiles of :mod:`rtctrl.loop.stats` beyond); ``foxglove_log``: write
    ``/rtctrl/log`` (``foxglove.Log``) for every event; ``scene``: a :class:`NativeFeed` for the scene
    channels (None = none).

    :attr:`path` is the file being written, :attr:`files` every file of the run so far; the counters
    (``cycles``, ``events``, ``status``, ``chunks``, ``lost_cycles``, ``first_cycle``, ``last_cycle``)
    count the whole run, each file's ``rtctrl.summary`` its own part.

    Not thread-safe; lives in the sidecar process, never in the loop. Raises
    :class:`RecordingError` when a file cannot be created or written; a file that could not be
    started is removed (no broken file), a finished one stays complete.
    """

    def __init__(self, path: str | Path, *, config_doc: dict[str, Any], design: dict[str, Any] | None = None,
                 host: dict[str, Any] | None = None, run_info: dict[str, Any] | None = None,
                 settings: RecordingConfig | None = None, time_offset: float | None = None,
                 hist_bin: float = DEFAULT_BIN_WIDTH, hist_max: float = DEFAULT_HIST_MAX,
                 wall_clock: Callable[[], float] = time.monotonic, stats_keep: int | None = None,
                 foxglove_log: bool = False, scene: NativeFeed | None = None) -> None:
        self.first = Path(path)
        self.path = self.first
        self.settings = s = settings if settings is not None else RecordingConfig()
        self._wall = wall_clock
        offset = time.time() - time.monotonic() if time_offset is None else float(time_offset)
        self._offset_ns = int(round(offset * 1e9))
        self._chunk_time = float(s.chunk_time)
        self._chunk_time_ns = int(round(self._chunk_time * 1e9))
        self._chunk_size = int(s.chunk_size)
        self._rotate_bytes = int(s.rotate_bytes)
        self._rotate_ns = int(round(float(s.rotate_seconds) * 1e9))
        self._start_docs = (config_doc, design, host if host is not None else host_info(), run_info,
                            {"time_offset": offset, "hist_bin": hist_bin, "hist_max": hist_max,
                             "chunk_time": self._chunk_time, "chunk_size": self._chunk_size,
                             "compression": s.compression, "rotate_bytes": self._rotate_bytes,
                             "rotate_seconds": float(s.rotate_seconds)})
        self._hist = (hist_bin, hist_max, stats_keep)
        self._native: dict[str, NativeChannel] = {}
        if foxglove_log or scene is not None:
            from rtctrl.recording.foxglove_channels import NATIVE_CHANNELS, event_log

            self._event_log = event_log
            topics = ((LOG_TOPIC,) if foxglove_log else ()) + (tuple(scene.topics) if scene is not None else ())
            self._native = {t: NATIVE_CHANNELS[t] for t in topics}
        self._scene = scene
        self._names = family_regex(s.file_pattern, self.first)
        self._certificate: dict[str, Any] | None = None
        self._closed = False
        self._file: IO[bytes] | None = None
        self.cycles = self.events = self.status = self.chunks = self.lost_cycles = 0
        self.first_cycle: int | None = None
        self.last_cycle: int | None = None
        #: every file of the run, in order (the last one is being written until close)
        self.files: list[Path] = []
        #: index of the file being written (0 = the first, 1 = <stem>_000001.mcap, ...)
        self.segment = 0
        self._open(self.first, None)

    # ------------------------------------------------------------------ files
    def _open(self, path: Path, previous: Path | None) -> None:
        """Create ``path`` and write its start (a failure removes it and raises); then retention."""
        self.path = path
        self._closed = False
        self._stats = DeadlineStats(self._hist[0], self._hist[1], keep=self._hist[2])
        self._chunk_wall: float | None = None   # open chunk: wall time and log time of its first message
        self._chunk_first_ns = 0
        self._chunk_bytes = 0
        self._file_first_ns: int | None = None  # log time of the file's first cycle
        self._size_due = False
        self._has_certificate = False
        self._part = _FileCounts()
        problem = not_a_regular_file(path)     # never opened, and never removed after a failed start
        if problem:
            self._file = None
            self._closed = True
            raise RecordingError(f"cannot create recording {path}: it {problem}")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(path, "wb")
        except OSError as exc:
            self._file = None
            self._closed = True
            raise RecordingError(f"cannot create recording {path}: {exc.strerror or exc}") from None
        # The recorder sets chunk boundaries itself: the library's own size trigger is disabled.
        self._writer = Writer(self._file, chunk_size=1 << 62, compression=_COMPRESSION[self.settings.compression])
        try:
            self._io(self._start, previous)
        except BaseException:
            self.discard()  # a failed start leaves no broken file behind
            raise
        self.files.append(path)
        self._retention = apply_retention(path.parent, self._names, keep_files=self.settings.keep_files,
                                          keep_bytes=self.settings.keep_bytes, protect=(path,))
        self._retention_told = not (self._retention.deleted or self._retention.errors)

    def _start(self, previous: Path | None) -> None:
        config_doc, design, host, run_info, recording = self._start_docs
        w = self._writer
        w.start(profile=PROFILE, library=LIBRARY)
        self._channel: dict[str, int] = {}
        channels = [(topic, name, SCHEMA_ENCODING, json.dumps(schema, separators=(",", ":")).encode(),
                     MESSAGE_ENCODING) for topic, (name, schema) in CHANNELS.items()]
        channels += [(c.topic, c.schema_name, c.encoding, c.schema_data, c.encoding) for c in self._native.values()]
        for topic, name, schema_encoding, data, message_encoding in channels:
            # schema and channel records travel in the first chunk: count their exact sizes
            self._chunk_bytes += (9 + 2 + 4 + len(name) + 4 + len(schema_encoding) + 4 + len(data)
                                  + 9 + 2 + 2 + 4 + len(topic) + 4 + len(message_encoding) + 4)
            sid = w.register_schema(name=name, encoding=schema_encoding, data=data)
            self._channel[topic] = w.register_channel(topic=topic, message_encoding=message_encoding,
                                                      schema_id=sid)
        self._cycle_ch = self._channel[CYCLE_TOPIC]
        w.add_metadata("rtctrl.config", encode_metadata(config_doc))
        if design is not None:
            w.add_metadata("rtctrl.design", encode_metadata(design))
        w.add_metadata("rtctrl.host", encode_metadata(host))
        if run_info is not None:
            w.add_metadata("rtctrl.run", encode_metadata(run_info))
        w.add_metadata("rtctrl.recording", encode_metadata({
            **recording, "started": time.time(), "segment": self.segment,
            "previous": None if previous is None else previous.name}))
        self._write_certificate()
        w.flush()  # metadata on disk now; schemas and channels go out with the first chunk

    def _write_certificate(self) -> None:
        if self._certificate is not None and not self._has_certificate:
            self._writer.add_metadata("rtctrl.certificate", encode_metadata(self._certificate))
            self._has_certificate = True

    def _finish(self, stats: dict[str, Any] | None, rotated: str | None, following: Path | None) -> None:
        """Close-time metadata, summary section and footer of the file being written; close it."""
        self.flush()
        self._closed = True
        summary = {**dataclasses.asdict(self._part), "closed": time.time(), "run": stats, "segment": self.segment,
                   "rotated": rotated, "next": None if following is None else following.name,
                   "retention": self._retention.as_dict()}
        assert self._file is not None
        try:
            self._io(self._write_certificate)
            self._io(self._writer.add_metadata, "rtctrl.deadline_stats", encode_metadata(self.deadline_stats()))
            self._io(self._writer.add_metadata, "rtctrl.summary", encode_metadata(summary))
            self._io(self._writer.finish)
            self._io(self._file.flush)
            self._io(os.fsync, self._file.fileno())
        finally:
            self._file.close()

    def _before(self, log_time: int, cycle: bool) -> None:
        """Before a message of ``log_time`` ns: refuse when closed; before a cycle, rotate when due.

        Only a cycle rotates, and the duration is that of the file's cycles: events and status
        arrive out of step with the cycles (their own ring; stamped when they happen), so a file
        that they could end would hold none."""
        if self._closed:
            raise RecordingError(f"recording {self.path} is closed")
        if cycle:
            first = self._file_first_ns
            if first is not None and (self._size_due or (self._rotate_ns and log_time - first >= self._rotate_ns)):
                self._rotate("size" if self._size_due else "duration")
            if self._file_first_ns is None:
                self._file_first_ns = log_time
        if not self._retention_told:
            self._retention_told = True
            r = self._retention
            mb = sum(b for _, b in r.deleted) / 1e6
            text = (f"retention deleted {len(r.deleted)} old recording(s) ({mb:.1f} MB); kept {r.kept_files} "
                    f"files, {r.kept_bytes / 1e6:.1f} MB" + (f"; {len(r.errors)} could not be deleted"
                                                             if r.errors else ""))
            self._event((log_time - self._offset_ns) * 1e-9, "recording", text, r.as_dict())

    def _rotate(self, reason: str) -> None:
        """Finish the file being written and continue in the next one (see the module docstring)."""
        following = segment_path(self.first, self.segment + 1)
        previous = self.path
        self._finish(None, reason, following)
        self.segment += 1
        self._open(following, previous)

    def _io(self, fn: Callable[..., Any], *args: Any) -> Any:
        try:
            return fn(*args)
        except OSError as exc:
            raise RecordingError(f"cannot write recording {self.path}: {exc.strerror or exc}") from None

    # ------------------------------------------------------------------ writing
    def _add(self, topic: str, log_time: int, data: bytes, sequence: int) -> None:
        now = self._wall()
        if self._chunk_wall is None:
            self._chunk_wall = now
            self._chunk_first_ns = log_time
        self._writer.add_message(channel_id=self._channel[topic], log_time=log_time, data=data,
                                 publish_time=time.time_ns(), sequence=sequence & 0xFFFFFFFF)
        self._chunk_bytes += len(data) + _MESSAGE_OVERHEAD
        if (now - self._chunk_wall >= self._chunk_time or log_time - self._chunk_first_ns >= self._chunk_time_ns
                or self._chunk_bytes >= self._chunk_size):
            self.flush()

    def write_cycle(self, rec: np.void) -> None:
        """Record one CYCLE_DTYPE record as a ``/rtctrl/cycle`` message (and the scene feed's messages due)
        and account its deadline statistics."""
        v = flat_values(rec)
        log_time = max(0, self._offset_ns + int(round(v[_I_T] * 1e9)))
        self._before(log_time, True)
        cycle = v[_I_CYCLE]
        part = self._part
        if self.last_cycle is None:
            self.first_cycle = cycle
        else:
            gap = cycle - self.last_cycle - 1 - v[_I_SKIPPED]
            if gap > 0:  # records that never reached the recorder (ring overflow)
                self.lost_cycles += gap
                part.lost_cycles += gap
        if part.first_cycle is None:
            part.first_cycle = cycle
        self.last_cycle = part.last_cycle = cycle
        # same accounting as DeadlineStats.add_record, from the values already extracted
        self._stats.add(v[_I_LATENESS], v[_I_COMPUTE], v[_I_TOTAL], v[_I_MISSED], v[_I_SKIPPED],
                        v[_I_SOLVER] == _FALLBACK, v[_I_AGE])
        self.cycles += 1
        part.cycles += 1
        self._add(CYCLE_TOPIC, log_time, encode_values(v), cycle)
        if self._scene is not None:
            for topic, data in self._scene.messages(rec, log_time):
                self._add(topic, log_time, data, cycle)

    def write_event(self, t: float, kind: str, text: str, data: dict[str, Any] | None = None) -> None:
        """Record one ``/rtctrl/events`` message (t: loop-clock seconds), and its ``/rtctrl/log`` Log.

        A ``certificate`` event (the start-up gate's timing certificate) is also kept as
        ``rtctrl.certificate`` metadata in this file and every later file of the run."""
        if not isinstance(kind, str) or not kind or not isinstance(text, str):
            raise RecordingError(f"event kind and text must be strings (kind non-empty), got {kind!r}, {text!r}")
        if data is not None and not isinstance(data, dict):
            raise RecordingError(f"event data must be a dict or None, got {type(data).__name__}")
        self._before(max(0, self._offset_ns + int(round(float(t) * 1e9))), False)
        self._event(t, kind, text, data)
        if kind == "certificate":
            self._certificate = {"t": float(t), "verdict": text, "data": data}
            self._has_certificate = False      # this file gets it at close (it may hold an older one)

    def _event(self, t: float, kind: str, text: str, data: dict[str, Any] | None) -> None:
        payload = json.dumps(_jsonable({"t": float(t), "kind": kind, "text": text, "data": data}),
                             separators=(",", ":"), allow_nan=False).encode()
        log_time = max(0, self._offset_ns + int(round(float(t) * 1e9)))
        self.events += 1
        self._part.events += 1
        self._add(EVENTS_TOPIC, log_time, payload, self.events)
        if LOG_TOPIC in self._native:
            self._add(LOG_TOPIC, log_time, self._event_log(log_time, kind, text, _jsonable(data)).encode(),
                      self.events)

    def write_status(self, status: dict[str, Any]) -> None:
        """Record one ``/rtctrl/status`` message; ``status['t']`` (loop-clock seconds) is required."""
        t = status.get("t") if isinstance(status, dict) else None
        if isinstance(t, bool) or not isinstance(t, (int, float, np.floating)):
            raise RecordingError(f"status needs a numeric 't' (loop-clock seconds), got {t!r}")
        payload = json.dumps(_jsonable(status), separators=(",", ":"), allow_nan=False).encode()
        log_time = max(0, self._offset_ns + int(round(float(t) * 1e9)))
        self._before(log_time, False)
        self.status += 1
        self._part.status += 1
        self._add(STATUS_TOPIC, log_time, payload, self.status)

    def flush(self) -> None:
        """Close the open chunk (if any) and hand everything written to the OS."""
        if self._chunk_wall is None:
            return
        self._io(self._writer.flush)
        self.chunks += 1
        self._part.chunks += 1
        self._chunk_wall = None
        self._chunk_bytes = 0
        if self._rotate_bytes and self._file is not None and self._file.tell() >= self._rotate_bytes:
            self._size_due = True          # the next message goes to a new file

    def poll(self) -> None:
        """Close the open chunk if it is ``chunk_time`` old; call it while idle (no messages arriving)."""
        if self._chunk_wall is not None and self._wall() - self._chunk_wall >= self._chunk_time:
            self.flush()

    def deadline_stats(self) -> dict[str, Any]:
        """Deadline statistics of the cycles written to the current file so far (the dict of
        :mod:`rtctrl.loop.stats`)."""
        return self._stats.summary()

    def close(self, stats: dict[str, Any] | None = None) -> None:
        """Write the close-time metadata, the summary section and the footer; close the file (idempotent).

        ``stats``: the caller's own statistics of the run (loop's live deadline
        statistics, ring drops, ...), kept under ``rtctrl.summary`` / ``run`` of the last file.
        """
        if self._closed:
            return
        self._finish(stats, None, None)

    def abort(self) -> None:
        """Stop writing after a write failure (disk full): close the file without the footer
        (idempotent; the file stays, truncated, for ``rtctrl recover``; nothing raises)."""
        self._closed = True
        try:
            if self._file is not None:
                self._file.close()
        except OSError:
            pass  # the buffered tail could not be written either; the descriptor is closed all the same

    def discard(self) -> None:
        """Abort and remove the file being written (a start that failed: the file holds no run)."""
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
