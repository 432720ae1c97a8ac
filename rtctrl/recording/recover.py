"""Recovery of a recording whose writer died (SIGKILL, power loss) or whose bytes were damaged: keep every
readable record, drop only what is bad.

The source is scanned record by record from the start, each record's length
checked against the file size before it is read, each chunk decompressed and
checked against its CRC. What is bad is left out and reported, the scan reads on:

* a chunk whose framing is intact but whose content is corrupt (bad CRC, bad
  compression, a size no recorder writes): the chunk (``skipped_chunks``);
* any other record whose framing is intact but whose content is unusable (a
  metadata record whose rtctrl value is not JSON, a header that does not parse,
  ...): that record (``skipped_records``);
* a message of an intact chunk that does not decode (an rtctrl message that is
  not JSON, a cycle message with a missing or ill-typed field, a message on a
  channel no record defines): that message (``dropped_messages``);
* a damaged record header (unknown opcode, a length beyond the file or beyond
  any record a recorder writes): the scan searches forward for the next intact
  chunk (CRC-checked), metadata record or data-end record and resumes there; the
  bytes in between are reported (``skipped_records``). When nothing intact
  follows, the scan stops there: the torn tail the writer never finished.

Everything kept — header, schemas, channels, metadata, every decodable message
— is rewritten, in order, into a new complete MCAP file (written beside the
target and renamed into place only when complete). When the channel records of
an rtctrl recording were lost (they travel in its first chunk), the channels of
its later messages are rebuilt from their content (``rebuilt_channels``). When the
close-time ``rtctrl.deadline_stats`` metadata is missing, it is recomputed from
the kept cycle messages with :class:`rtctrl.loop.stats.DeadlineStats`; an
``rtctrl.recovery`` metadata record says what was kept and what was left out.
A file that holds nothing of rtctrl (another tool's MCAP) is refused.
"""
from __future__ import annotations

import io
import json
import re
import struct
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, Any, Callable

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Header, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from rtctrl.errors import RecordingError
from rtctrl.outfiles import not_a_regular_file, replace_atomically
from rtctrl.loop.stats import DeadlineStats
from rtctrl.record import CYCLE_DTYPE
from rtctrl.recording.analysis import histogram_params
from rtctrl.recording.codec import records_from_json
from rtctrl.recording.reader import (DAMAGE, MAGIC, MAX_CHUNK_BYTES, RTCTRL_METADATA, chunk_problem, chunk_records,
                                     decode_json, decode_metadata_record, one_line, open_mcap, parse_record)
from rtctrl.recording.schemas import (CHANNELS, CYCLE_TOPIC, EVENTS_TOPIC, MESSAGE_ENCODING, SCHEMA_ENCODING,
                                      STATUS_TOPIC)
from rtctrl.recording.writer import LIBRARY, PROFILE, encode_metadata

_RECORD_HEADER = struct.Struct("<BQ")
_KNOWN_OPCODES = {int(op) for op in Opcode}
#: No record of a recording is this long (a chunk closes at ``chunk_size`` bytes or ``chunk_time`` <= 1 s):
#: a longer announced length is damage, never read into memory.
_MAX_RECORD = 1 << 30
#: Chunk fields before its data: start and end time, uncompressed size, CRC, compression length, data length.
_CHUNK_FIXED = 8 + 8 + 8 + 4 + 4 + 8
#: Records the scan can resume at after damage: each verifiable on its own.
_SYNC = re.compile(b"[%s]" % bytes([Opcode.CHUNK, Opcode.METADATA, Opcode.DATA_END]))
_SYNC_WINDOW = 1 << 22
#: At most this many reasons are kept per kind (the counts stay exact).
_MAX_REASONS = 20
_EVENT_KEYS = frozenset(("t", "kind", "text", "data"))


class _CorruptRecord(RecordingError):
    """A record whose framing is intact but whose content is unusable: the scan skips it and reads on; it
    never leaves :func:`recover`."""


@dataclass
class RecoveryReport:
    """What :func:`recover` kept and what it left out.

    ``complete``: the scan reached the end of the data section (nothing torn off;
    see the skipped lists for damage inside); ``bytes_used``: where the scan ended;
    ``stopped``: why it ended; ``messages``: topic -> messages kept; ``chunks``:
    complete chunks read; ``skipped_chunks``: where and why a chunk whose framing
    was intact failed its CRC or decompression and was left out;
    ``skipped_records``: other records left out and damaged byte ranges jumped
    over; ``dropped_messages``: messages of intact chunks that did not decode,
    left out (``dropped``: why, the first few); ``rebuilt_channels``: channels
    rebuilt from their messages' content; ``last_cycle`` / ``last_t``: last kept
    cycle index and its ``t_deadline`` (None without cycle messages);
    ``stats_recomputed``: the deadline statistics were rebuilt from the messages.
    """

    source: str
    out: str
    complete: bool
    bytes_total: int
    bytes_used: int
    stopped: str
    chunks: int = 0
    skipped_chunks: list[str] = field(default_factory=list)
    skipped_records: list[str] = field(default_factory=list)
    dropped_messages: int = 0
    dropped: list[str] = field(default_factory=list)
    rebuilt_channels: list[str] = field(default_factory=list)
    messages: dict[str, int] = field(default_factory=dict)
    last_cycle: int | None = None
    last_t: float | None = None
    stats_recomputed: bool = False

    @property
    def total_messages(self) -> int:
        return sum(self.messages.values())

    def line(self) -> str:
        """One-line human summary."""
        state = "complete" if self.complete else "truncated"
        left_out = [f"{n} {what}" for n, what in ((len(self.skipped_chunks), "corrupt chunks"),
                                                  (len(self.skipped_records), "corrupt records"),
                                                  (self.dropped_messages, "undecodable messages")) if n]
        return (f"{self.source}: {state}; kept {self.total_messages} messages ("
                + ", ".join(f"{t} {n}" for t, n in self.messages.items())
                + f") from {self.chunks} chunks"
                + (f" ({', '.join(left_out)} left out)" if left_out else "")
                + f", {self.bytes_used}/{self.bytes_total} bytes; last cycle "
                f"{self.last_cycle}; stopped: {self.stopped} -> {self.out}")

    def details(self) -> list[str]:
        """One line per thing left out or rebuilt (empty when nothing was)."""
        return ([f"left out chunk at {s}" for s in self.skipped_chunks]
                + [f"left out {s}" for s in self.skipped_records]
                + [f"dropped {s}" for s in self.dropped]
                + ([f"... {self.dropped_messages - len(self.dropped)} more dropped messages"]
                   if self.dropped_messages > len(self.dropped) else [])
                + [f"rebuilt {s}" for s in self.rebuilt_channels])


class _Rewriter:
    """Writes the kept records into the output; knows which source channel maps to which output channel."""

    def __init__(self, out_file: IO[bytes], compression: CompressionType) -> None:
        self.writer = Writer(out_file, compression=compression)
        self.started = False
        self.source_header: Header | None = None
        self.schema_ids: dict[int, int] = {}        # source schema id -> output schema id
        self.bad_schemas: set[int] = set()          # source schema ids left out (damaged)
        self.channel_ids: dict[int, int] = {}       # source channel id -> output channel id
        self.topics: dict[int, str] = {}            # source channel id -> topic
        self.topic_channel: dict[str, int] = {}     # rtctrl topic -> output channel id
        self.metadata_names: set[str] = set()
        self.messages: dict[str, int] = {}
        self.stats: DeadlineStats | None = None
        self.last_cycle: int | None = None
        self.last_t: float | None = None
        self.dropped = 0
        self.dropped_reasons: list[str] = []
        self.rebuilt: list[str] = []

    # ----------------------------------------------------------------------------- what was found
    @property
    def library(self) -> str:
        return self.source_header.library if self.source_header is not None else ""

    def rtctrl_source(self) -> bool:
        """The source is an rtctrl recording: its header, an rtctrl metadata record or an rtctrl channel."""
        return (self.library.startswith("rtctrl") or any(n.startswith(RTCTRL_METADATA) for n in self.metadata_names)
                or any(t in CHANNELS for t in self.topics.values()))

    def _start(self) -> None:
        if not self.started:
            h = self.source_header
            self.writer.start(profile=h.profile if h else PROFILE, library=h.library if h else LIBRARY)
            self.started = True

    def _drop(self, reason: str) -> None:
        self.dropped += 1
        if len(self.dropped_reasons) < _MAX_REASONS:
            self.dropped_reasons.append(reason)

    # ----------------------------------------------------------------------------- records
    def header(self, h: Header) -> None:
        if self.source_header is None and not self.started:
            self.source_header = h
            self._start()

    def schema(self, s: Schema) -> None:
        if not s.id or s.id in self.schema_ids or s.id in self.bad_schemas:
            return
        if s.encoding == SCHEMA_ENCODING:  # a JSON Schema must be JSON (a chunk without CRC may be damaged)
            try:
                decode_json(s.data)
            except DAMAGE as exc:
                self.bad_schemas.add(s.id)
                self.rebuilt.append(f"schema {s.id} ({s.name[:40]!r}) left out: not JSON ({one_line(exc, 60)}); "
                                    "its rtctrl channels get rtctrl's schema")
                return
        self._start()
        self.schema_ids[s.id] = self.writer.register_schema(s.name, s.encoding, s.data)

    def channel(self, c: Channel) -> None:
        if c.id in self.channel_ids:
            return
        if c.topic in self.topic_channel:  # an rtctrl topic rebuilt before its channel record showed up
            self.channel_ids[c.id], self.topics[c.id] = self.topic_channel[c.topic], c.topic
            return
        self._start()
        sid = self.schema_ids.get(c.schema_id, 0)
        if not sid and c.topic in CHANNELS:  # its schema was lost: ours
            sid = self._our_schema(c.topic)
        out = self.writer.register_channel(c.topic, c.message_encoding, sid, c.metadata)
        self.channel_ids[c.id], self.topics[c.id] = out, c.topic
        if c.topic in CHANNELS:
            self.topic_channel[c.topic] = out

    def _our_schema(self, topic: str) -> int:
        name, schema = CHANNELS[topic]
        return self.writer.register_schema(name, SCHEMA_ENCODING, json.dumps(schema, separators=(",", ":")).encode())

    def metadata(self, m: Metadata) -> None:
        """Copy one metadata record; an rtctrl record must decode (else :class:`_CorruptRecord`: left out)."""
        hist = histogram_params({})
        try:
            doc = decode_metadata_record(m.name, m.metadata)
            if m.name == "rtctrl.recording":
                hist = histogram_params({m.name: doc})
        except (ValueError, RecursionError, RecordingError) as exc:
            raise _CorruptRecord(f"metadata record {m.name[:60]!r}: {one_line(exc)}") from None
        self._start()
        self.writer.add_metadata(m.name, m.metadata)
        self.metadata_names.add(m.name)
        if m.name == "rtctrl.recording" and self.stats is None:
            self.stats = DeadlineStats(*hist, keep=None)

    def _rebuild(self, cid: int, data: bytes) -> str | None:
        """Topic of a message on a channel no record defines, from its content (rtctrl sources only)."""
        if not self.rtctrl_source():
            return None
        try:
            msg = decode_json(data)
        except DAMAGE:
            return None
        topic = None
        if isinstance(msg, dict):
            if set(CYCLE_DTYPE.names or ()) <= set(msg):
                try:
                    records_from_json([msg])
                    topic = CYCLE_TOPIC
                except RecordingError:
                    return None
            elif set(msg) == _EVENT_KEYS:
                topic = EVENTS_TOPIC
            elif "t" in msg:
                topic = STATUS_TOPIC
        if topic is None:
            return None
        if topic not in self.topic_channel:
            self._start()
            self.topic_channel[topic] = self.writer.register_channel(topic, MESSAGE_ENCODING, self._our_schema(topic))
        self.channel_ids[cid], self.topics[cid] = self.topic_channel[topic], topic
        self.rebuilt.append(f"channel {cid} as {topic} (its channel record was lost)")
        return topic

    def messages_of(self, records: list[Any], where: str) -> None:
        """Write the records of one chunk (or one unchunked record); a message that does not decode is dropped."""
        for r in records:
            if isinstance(r, Schema):
                self.schema(r)
            elif isinstance(r, Channel):
                self.channel(r)
        kept: list[tuple[Message, str]] = []
        cycles: list[tuple[int, Any]] = []   # (index in kept, decoded cycle message)
        for m in (r for r in records if isinstance(r, Message)):
            topic = self.topics.get(m.channel_id)
            if topic is None:
                topic = self._rebuild(m.channel_id, m.data)
            if topic is None:
                self._drop(f"{where}: message on channel {m.channel_id}, which no record defines")
                continue
            if topic in CHANNELS:
                try:
                    msg = decode_json(m.data)
                except DAMAGE as exc:
                    self._drop(f"{where}: {topic} message {m.sequence}: not JSON ({one_line(exc, 80)})")
                    continue
                if not isinstance(msg, dict):
                    self._drop(f"{where}: {topic} message {m.sequence}: not a JSON object")
                    continue
                if topic == CYCLE_TOPIC:
                    cycles.append((len(kept), msg))
            kept.append((m, topic))
        arr, bad = self._decode_cycles(cycles, where)
        for i, (m, topic) in enumerate(kept):
            if i in bad:
                continue
            self.writer.add_message(self.channel_ids[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
            self.messages[topic] = self.messages.get(topic, 0) + 1
        if len(arr):
            if self.stats is None:
                self.stats = DeadlineStats(*histogram_params({}), keep=None)
            self.stats.add_records(arr)
            self.last_cycle = int(arr["cycle"][-1])
            self.last_t = float(arr["t_deadline"][-1])

    def _decode_cycles(self, cycles: list[tuple[int, Any]], where: str) -> tuple[np.ndarray, set[int]]:
        """The cycle messages of a chunk decoded, and the indexes (into the chunk's kept messages) of those
        that do not decode (each dropped)."""
        try:
            return records_from_json([msg for _, msg in cycles]), set()
        except RecordingError:
            pass
        bad = set()
        for i, msg in cycles:  # isolate the bad ones: decode one by one
            try:
                records_from_json([msg])
            except RecordingError as exc:
                bad.add(i)
                which = f"cycle message (cycle {repr(msg.get('cycle'))[:20]})"
                self._drop(f"{where}: " + one_line(exc, 120).replace("cycle message 0", which, 1))
        return records_from_json([msg for i, msg in cycles if i not in bad]), bad


#: What parsing or checking a source record raises when its bytes are bad.
_SOURCE_DAMAGE: tuple[type[BaseException], ...] = (*DAMAGE, _CorruptRecord)


def _chunk_records(body: bytes) -> list[Any]:
    """The schema, channel and message records of a chunk record's body (raises on any damage)."""
    stream = ReadDataStream(io.BytesIO(body))
    chunk = Chunk.read(stream)
    if len(chunk.data) != len(body) - (_CHUNK_FIXED + len(chunk.compression)):
        raise _CorruptRecord("chunk data length does not match its record length")
    problem = chunk_problem(chunk.uncompressed_size, chunk.compression, len(chunk.data), chunk.data[:18])
    if problem:                                        # before anything is allocated for it
        raise _CorruptRecord(f"chunk {problem}")
    return list(chunk_records(chunk, "here"))           # whole before any of it is written


#: the records recover copies, by opcode (chunks and metadata: :func:`_parse`)
_RECORDS: dict[int, type] = {Opcode.HEADER: Header, Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel,
                             Opcode.MESSAGE: Message}


def _parse(opcode: int, body: bytes) -> Any:
    if opcode == Opcode.CHUNK:
        return _chunk_records(body)
    if opcode == Opcode.METADATA:  # copied as found: it must fill its record exactly (no junk after it)
        stream = ReadDataStream(io.BytesIO(body))
        m = Metadata.read(stream)
        if stream.count != len(body):
            raise _CorruptRecord(f"metadata record {m.name[:60]!r} ends {len(body) - stream.count} bytes before "
                                 "its record")
        return m
    kind = _RECORDS.get(opcode)
    return None if kind is None else parse_record(kind, body)   # indexes, statistics, ...: rebuilt by the writer


def _intact_at(f: IO[bytes], q: int, size: int) -> bool:
    """Whether a chunk (CRC-checked), metadata or data-end record starts at byte ``q`` and is followed by a
    plausible record header (or the end of the file): a place to resume the scan after damage."""
    f.seek(q)
    head = f.read(_RECORD_HEADER.size)
    if len(head) < _RECORD_HEADER.size:
        return False
    opcode, length = _RECORD_HEADER.unpack(head)
    end = q + _RECORD_HEADER.size + length
    if end > size or length > _MAX_RECORD:
        return False
    if opcode == Opcode.DATA_END and length != 4 or opcode == Opcode.CHUNK and length < _CHUNK_FIXED \
            or opcode == Opcode.METADATA and length < 8:
        return False
    if opcode == Opcode.CHUNK:  # cheap checks first: the fixed fields
        fixed = f.read(_CHUNK_FIXED - 8)
        if len(fixed) < _CHUNK_FIXED - 8:
            return False
        t0, t1, usize, crc, clen = struct.unpack("<QQQII", fixed)
        if t1 < t0 or crc == 0 or usize > MAX_CHUNK_BYTES or clen > 8:
            return False
        f.seek(q + _RECORD_HEADER.size)
    body = f.read(length)
    nxt = f.read(1)
    if nxt and nxt[0] not in _KNOWN_OPCODES:
        return False
    try:
        if opcode == Opcode.CHUNK:
            _chunk_records(body)
        elif opcode == Opcode.METADATA:
            stream = ReadDataStream(io.BytesIO(body))
            Metadata.read(stream)
            if stream.count != length:
                return False
    except DAMAGE:
        return False
    except RecordingError:
        return False
    return True


def _resync(f: IO[bytes], start: int, size: int) -> int | None:
    """The first byte at or after ``start`` where :func:`_intact_at` holds, or None."""
    pos = start
    while pos + _RECORD_HEADER.size <= size:
        f.seek(pos)
        window = f.read(_SYNC_WINDOW)
        for m in _SYNC.finditer(window):
            if _intact_at(f, pos + m.start(), size):
                return pos + m.start()
        pos += len(window)
        if not window:
            break
    return None


def default_output(path: str | Path) -> Path:
    """``FILE.recovered.mcap`` next to ``FILE`` (``x.mcap`` -> ``x.recovered.mcap``)."""
    p = Path(path)
    stem = p.name[: -len(".mcap")] if p.name.endswith(".mcap") else p.name
    return p.with_name(f"{stem}.recovered.mcap")


_COMPRESSION = {"zstd": CompressionType.ZSTD, "none": CompressionType.NONE}


def recover(path: str | Path, out: str | Path | None = None, *, compression: str = "zstd",
            replace: bool = False, progress: Callable[[int, int], None] | None = None) -> RecoveryReport:
    """Rewrite the readable part of ``path`` as a complete MCAP file ``out`` (default :func:`default_output`),
    written beside it under a temporary name and renamed into place at the end. ``progress(bytes read,
    bytes of the file)`` is called after every chunk.

    Raises :class:`RecordingError` (one line) when ``path`` is missing, not MCAP,
    holds nothing recoverable or nothing of rtctrl, or ``out`` is ``path``, is not a regular
    file, exists (unless ``replace``) or cannot be written; ``out`` is then left as it was.
    """
    src = Path(path)
    dst = Path(out) if out is not None else default_output(src)
    if compression not in _COMPRESSION:
        raise RecordingError(f"unknown compression {compression!r} (one of {', '.join(_COMPRESSION)})")
    f = open_mcap(src)
    try:
        if dst.exists() and dst.resolve() == src.resolve():
            raise RecordingError(f"{dst}: the output must differ from the file being recovered")
        problem = not_a_regular_file(dst)       # os.replace would put a file in place of a device or FIFO
        if problem:
            raise RecordingError(f"{dst}: the output {problem}")
        if dst.exists() and not replace:
            raise RecordingError(f"{dst} exists: not replaced (--force replaces it)")
        reports: list[RecoveryReport] = []   # a temporary file of its own: never the source, never another's
        try:
            replace_atomically(dst, lambda out: reports.append(_scan(f, src, dst, out, _COMPRESSION[compression],
                                                                     progress)))
        except OSError as exc:  # the output (disk full, ...) or reading the source (I/O error)
            raise RecordingError(f"recovering {src} into {dst} failed: {exc.strerror or exc}") from None
        return reports[0]
    finally:
        f.close()


def _scan(f: IO[bytes], src: Path, dst: Path, out_file: IO[bytes], compression: CompressionType,
          progress: Callable[[int, int], None] | None) -> RecoveryReport:
    f.seek(0, 2)
    size = f.tell()
    rw = _Rewriter(out_file, compression)
    report = RecoveryReport(source=str(src), out=str(dst), complete=False, bytes_total=size,
                            bytes_used=len(MAGIC), stopped="end of file")
    skipped = report.skipped_records
    pos = len(MAGIC)
    last_bad: int | None = None  # start of the last record skipped as corrupt (its length may be wrong too)
    last_bad_chunk = False
    while True:
        f.seek(pos)
        head = f.read(_RECORD_HEADER.size)
        if len(head) < _RECORD_HEADER.size:
            report.stopped = "end of file" if not head else f"torn record header at byte {pos}"
            break
        opcode, length = _RECORD_HEADER.unpack(head)
        end = pos + _RECORD_HEADER.size + length
        damage = None
        if opcode not in _KNOWN_OPCODES:
            damage = f"invalid record (opcode 0x{opcode:02x}) at byte {pos}"
        elif end > size:
            damage = (f"torn {Opcode(opcode).name.lower()} record at byte {pos} "
                      f"({length} bytes announced, {size - pos - _RECORD_HEADER.size} present)")
        elif length > _MAX_RECORD:
            damage = f"{Opcode(opcode).name.lower()} record at byte {pos} announces {length} bytes"
        if damage is not None:
            start = (last_bad if last_bad is not None else pos) + 1
            resume = _resync(f, start, size)
            if resume is None:
                report.stopped = damage
                break
            jump = f"bytes {start - 1}..{resume} skipped ({damage}), resumed at the next intact record"
            if last_bad is not None:  # the record just left out had a wrong length too: one entry for both
                entries = report.skipped_chunks if last_bad_chunk else skipped
                entries[-1] += f"; {jump}"
            else:
                skipped.append(jump)
            last_bad, pos = None, resume
            continue
        body = f.read(length)
        if opcode == Opcode.FOOTER or opcode == Opcode.DATA_END:
            report.complete = True  # the data section is whole (summary and footer are rebuilt)
            report.stopped = "data end (file complete)"
            pos = end
            break
        try:  # the source's bytes only: the output's own write errors are not damage of the source
            record = _parse(opcode, body)
            if isinstance(record, Header) and pos != len(MAGIC):
                raise _CorruptRecord("a second header")
            if isinstance(record, Metadata):
                rw.metadata(record)  # checks an rtctrl record's content before writing it
        except _SOURCE_DAMAGE as exc:  # framing intact, content unusable: leave it out, read on
            reason = f"byte {pos}: {one_line(exc)}"
            if opcode == Opcode.CHUNK:
                report.skipped_chunks.append(reason)
            else:
                skipped.append(f"{Opcode(opcode).name.lower()} record at {reason}")
            last_bad, last_bad_chunk, pos = pos, opcode == Opcode.CHUNK, end
            continue
        last_bad = None
        if isinstance(record, Header):
            rw.header(record)
        elif isinstance(record, (Schema, Channel, Message)):
            rw.messages_of([record], f"byte {pos}")
        elif isinstance(record, list):
            rw.messages_of(record, f"chunk at byte {pos}")
            report.chunks += 1
            if progress is not None:
                progress(end, size)
        pos = end
    report.bytes_used = pos
    if not rw.started:
        raise RecordingError(f"{src}: nothing recoverable (no MCAP header; {report.stopped})")
    if not rw.rtctrl_source():
        raise RecordingError(f"{src}: not an rtctrl recording (written by {rw.library!r}; no rtctrl channel or "
                             f"metadata)")
    report.messages = dict(rw.messages)
    report.last_cycle, report.last_t = rw.last_cycle, rw.last_t
    report.dropped_messages, report.dropped = rw.dropped, list(rw.dropped_reasons)
    report.rebuilt_channels = list(rw.rebuilt)
    w = rw.writer
    if "rtctrl.deadline_stats" not in rw.metadata_names and rw.stats is not None:
        w.add_metadata("rtctrl.deadline_stats", encode_metadata(rw.stats.summary()))
        report.stats_recomputed = True
    doc = asdict(report)
    doc["recovered"] = time.time()
    w.add_metadata("rtctrl.recovery", encode_metadata(doc))
    w.finish()
    out_file.flush()
    return report
