"""Recovery of a recording whose writer died (SIGKILL, power loss): keep every readable record.

The source is scanned record by record from the start, each record's length
checked against the file size before it is read, each chunk decompressed and
checked against its CRC; the scan stops at the first torn record (the tail
the writer never finished) or at an unknown opcode (garbage); a chunk whose
framing is intact but whose content is corrupt (bad CRC) is left out and
the scan reads on. Everything before it — schemas,
channels, metadata, every message of every complete chunk — is rewritten, in
order, into a new complete MCAP file. When the close-time
``rtctrl.deadline_stats`` metadata is missing, it is recomputed from the kept
cycle messages with :func:`rtctrl.loop.stats.deadline_stats`'s accumulator;
an ``rtctrl.recovery`` metadata record says what was kept.
"""
from __future__ import annotations

import io
import json
import struct
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, Writer

from rtctrl.errors import RecordingError
from rtctrl.loop.stats import DeadlineStats
from rtctrl.recording.analysis import histogram_params
from rtctrl.recording.codec import records_from_json
from rtctrl.recording.reader import MAGIC, open_mcap
from rtctrl.recording.schemas import CYCLE_TOPIC
from rtctrl.recording.writer import decode_metadata, encode_metadata

_RECORD_HEADER = struct.Struct("<BQ")
_KNOWN_OPCODES = {int(op) for op in Opcode}


class _CorruptRecord(RecordingError):
    """A record whose framing is intact but whose content is unusable: the scan skips it (a chunk) or
    stops there, like a record that fails to parse; it never leaves :func:`recover`."""


@dataclass
class RecoveryReport:
    """What :func:`recover` kept.

    ``complete``: the source had its footer (nothing was lost);
    ``bytes_used``: length of the readable prefix of the source;
    ``stopped``: why the scan ended; ``messages``: topic -> messages kept;
    ``chunks``: complete chunks read; ``skipped_chunks``: where and why a
    chunk whose record framing was intact failed its CRC or decompression and
    was left out (the scan reads on after it); ``last_cycle`` / ``last_t``: last kept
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
        return (f"{self.source}: {state}; kept {self.total_messages} messages ("
                + ", ".join(f"{t} {n}" for t, n in self.messages.items())
                + f") from {self.chunks} chunks"
                + (f" ({len(self.skipped_chunks)} corrupt chunks left out)" if self.skipped_chunks else "")
                + f", {self.bytes_used}/{self.bytes_total} bytes; last cycle "
                f"{self.last_cycle}; stopped: {self.stopped} -> {self.out}")


class _Rewriter:
    """Streams the readable records of the source into a new file."""

    def __init__(self, out_file: io.BufferedWriter, compression: CompressionType) -> None:
        self.writer = Writer(out_file, compression=compression)
        self.started = False
        self.schema_ids: dict[int, int] = {}
        self.channel_ids: dict[int, int] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata_names: set[str] = set()
        self.messages: dict[str, int] = {}
        self.stats: DeadlineStats | None = None
        self.last_cycle: int | None = None
        self.last_t: float | None = None

    def header(self, h: Header) -> None:
        self.writer.start(profile=h.profile, library=h.library)
        self.started = True

    def schema(self, s: Schema) -> None:
        if s.id not in self.schema_ids:
            self.schema_ids[s.id] = self.writer.register_schema(s.name, s.encoding, s.data) if s.id else 0

    def channel(self, c: Channel) -> None:
        if c.id not in self.channel_ids:
            sid = self.schema_ids.get(c.schema_id, 0)
            self.channels[c.id] = c
            self.channel_ids[c.id] = self.writer.register_channel(c.topic, c.message_encoding, sid, c.metadata)

    def metadata(self, m: Metadata) -> None:
        self.writer.add_metadata(m.name, m.metadata)
        self.metadata_names.add(m.name)
        if m.name == "rtctrl.recording":
            bin_width, hist_max = histogram_params({m.name: decode_metadata(m.metadata)})
            self.stats = DeadlineStats(bin_width, hist_max, keep=None)

    def messages_of(self, records: list[Any]) -> None:
        """Write the records of one chunk (or one unchunked record): all of them or, if one is bad, none."""
        for r in records:
            if isinstance(r, Schema):
                self.schema(r)
            elif isinstance(r, Channel):
                self.channel(r)
        messages = [r for r in records if isinstance(r, Message)]
        for m in messages:
            if m.channel_id not in self.channel_ids:
                raise _CorruptRecord(f"message on unknown channel {m.channel_id}")
        cycles = [json.loads(m.data) for m in messages if self.channels[m.channel_id].topic == CYCLE_TOPIC]
        arr = records_from_json(cycles)  # decoded before anything is written: a bad chunk is dropped whole
        for m in messages:
            topic = self.channels[m.channel_id].topic
            self.writer.add_message(self.channel_ids[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
            self.messages[topic] = self.messages.get(topic, 0) + 1
        if len(arr):
            if self.stats is None:
                self.stats = DeadlineStats(*histogram_params({}), keep=None)
            self.stats.add_records(arr)
            self.last_cycle = int(arr["cycle"][-1])
            self.last_t = float(arr["t_deadline"][-1])


def _parse(opcode: int, body: bytes) -> Any:
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.HEADER:
        return Header.read(stream)
    if opcode == Opcode.SCHEMA:
        return Schema.read(stream)
    if opcode == Opcode.CHANNEL:
        return Channel.read(stream)
    if opcode == Opcode.MESSAGE:
        return Message.read(stream, len(body))
    if opcode == Opcode.METADATA:
        return Metadata.read(stream)
    if opcode == Opcode.CHUNK:
        chunk = Chunk.read(stream)
        if len(chunk.data) != len(body) - (8 + 8 + 8 + 4 + 4 + len(chunk.compression) + 8):
            raise _CorruptRecord("chunk data length does not match its record length")
        return breakup_chunk(chunk, validate_crc=True)
    return None  # indexes, statistics, attachments, ...: not needed, rebuilt by the writer


def default_output(path: str | Path) -> Path:
    """``FILE.recovered.mcap`` next to ``FILE`` (``x.mcap`` -> ``x.recovered.mcap``)."""
    p = Path(path)
    stem = p.name[: -len(".mcap")] if p.name.endswith(".mcap") else p.name
    return p.with_name(f"{stem}.recovered.mcap")


def recover(path: str | Path, out: str | Path | None = None, *, compression: str = "zstd") -> RecoveryReport:
    """Rewrite the readable part of ``path`` as a complete MCAP file ``out`` (default :func:`default_output`).

    Raises :class:`RecordingError` when ``path`` is missing, not MCAP, or
    ``out`` is ``path`` or cannot be written.
    """
    src = Path(path)
    dst = Path(out) if out is not None else default_output(src)
    f = open_mcap(src)
    try:
        if dst.exists() and dst.resolve() == src.resolve():
            raise RecordingError(f"{dst}: the output must differ from the file being recovered")
        try:
            out_file = open(dst, "wb")
        except OSError as exc:
            raise RecordingError(f"cannot create {dst}: {exc.strerror or exc}") from None
        with out_file:
            return _scan(f, src, dst, out_file, compression)
    finally:
        f.close()


def _scan(f: io.BufferedReader, src: Path, dst: Path, out_file: io.BufferedWriter, compression: str) \
        -> RecoveryReport:
    f.seek(0, 2)
    size = f.tell()
    f.seek(len(MAGIC))
    rw = _Rewriter(out_file, {"zstd": CompressionType.ZSTD, "none": CompressionType.NONE}[compression])
    report = RecoveryReport(source=str(src), out=str(dst), complete=False, bytes_total=size,
                            bytes_used=len(MAGIC), stopped="end of file")
    pos = len(MAGIC)
    while True:
        head = f.read(_RECORD_HEADER.size)
        if len(head) < _RECORD_HEADER.size:
            report.stopped = "end of file" if not head else f"torn record header at byte {pos}"
            break
        opcode, length = _RECORD_HEADER.unpack(head)
        if opcode not in _KNOWN_OPCODES:
            report.stopped = f"invalid record (opcode 0x{opcode:02x}) at byte {pos}"
            break
        end = pos + _RECORD_HEADER.size + length
        if end > size:
            report.stopped = (f"torn {Opcode(opcode).name.lower()} record at byte {pos} "
                              f"({length} bytes announced, {size - pos - _RECORD_HEADER.size} present)")
            break
        body = f.read(length)
        if opcode == Opcode.FOOTER or opcode == Opcode.DATA_END:
            report.complete = True  # the data section is whole (summary and footer are rebuilt)
            report.stopped = "data end (file complete)"
            pos = end
            break
        try:
            record = _parse(opcode, body)
            if pos == len(MAGIC) and not isinstance(record, Header):
                raise RecordingError(f"{src}: not an MCAP recording (first record is not a header)")
            if isinstance(record, Header):
                rw.header(record)
            elif isinstance(record, (Schema, Channel, Message)):
                rw.messages_of([record])
            elif isinstance(record, Metadata):
                rw.metadata(record)
            elif isinstance(record, list):
                rw.messages_of(record)
                report.chunks += 1
        except Exception as exc:  # a record that does not parse (bad CRC, bad compression, bad fields)
            if isinstance(exc, RecordingError) and not isinstance(exc, _CorruptRecord):
                raise  # not MCAP at all, or a cycle message that does not decode
            if opcode == Opcode.CHUNK:  # its framing is intact: drop this chunk, read on
                report.skipped_chunks.append(f"byte {pos}: {exc}")
            else:
                report.stopped = f"corrupt {Opcode(opcode).name.lower()} record at byte {pos}: {exc}"
                break
        pos = end
    report.bytes_used = pos
    if not rw.started:
        raise RecordingError(f"{src}: nothing recoverable (no MCAP header)")
    report.messages = dict(rw.messages)
    report.last_cycle, report.last_t = rw.last_cycle, rw.last_t
    w = rw.writer
    if "rtctrl.deadline_stats" not in rw.metadata_names and rw.stats is not None:
        w.add_metadata("rtctrl.deadline_stats", encode_metadata(rw.stats.summary()))
        report.stats_recomputed = True
    doc = asdict(report)
    doc["recovered"] = time.time()
    w.add_metadata("rtctrl.recovery", encode_metadata(doc))
    try:
        w.finish()
        out_file.flush()
    except OSError as exc:
        raise RecordingError(f"cannot write {dst}: {exc.strerror or exc}") from None
    return report
