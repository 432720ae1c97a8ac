"""Reading a complete rtctrl recording back (truncated or damaged files: :mod:`rtctrl.recording.recover`).

Hostile input is expected: a file that is missing, not a regular file, not
MCAP, truncated, damaged anywhere (torn records, bad CRCs, garbage in the
summary, undecodable JSON) or an MCAP file written by another tool is
answered with one :class:`~rtctrl.errors.RecordingError` line, never another
exception. Chunk CRCs are checked, and the summary's CRC (a damaged chunk index would
otherwise drop or repeat whole chunks unnoticed). Before any chunk is decompressed, every
chunk header of the data section is checked: at most :data:`MAX_CHUNK_BYTES` uncompressed,
and compressed as rtctrl writes (zstd or none), so that a small hostile file cannot make the
reader allocate gigabytes (a decompression bomb). Every record read is parsed from exactly its own
bytes, the summary's too (:class:`_Layout`), never through the mcap library's readers: only the
data section's checked chunks are decompressed, in file order, one at a time, each yielding its
messages one by one (the summary's chunk index must point at them); the summary may hold none.
"""
from __future__ import annotations

import io
import json
import os
import stat
import struct
import zlib
from array import array
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Callable, Iterable, Iterator

import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.data_stream import ReadDataStream
from mcap.records import Channel, Chunk, ChunkIndex, Header, Message, Metadata, Schema, Statistics
from mcap.summary import Summary

from rtctrl.errors import RecordingError
from rtctrl.recording.codec import CycleDecoder
from rtctrl.recording.schemas import CHANNELS, CYCLE_TOPIC, EVENTS_TOPIC, STATUS_TOPIC

MAGIC = struct.pack("<8B", 137, 77, 67, 65, 80, 48, 13, 10)
#: Footer record: opcode 0x02, length 20 (summary start, summary offset start, summary CRC).
_FOOTER_HEAD = struct.pack("<BQ", 0x02, 20)
_FOOTER_RECORD = len(_FOOTER_HEAD) + 20
#: No chunk of an rtctrl recording holds more uncompressed bytes (``recording.chunk_size`` <= 16 MiB, and a
#: chunk closes at the first message past it): a larger one is refused before it is decompressed.
MAX_CHUNK_BYTES = 32 << 20
#: Chunk compressions rtctrl writes (``recording.compression``: zstd | none).
CHUNK_COMPRESSIONS = ("zstd", "")
#: No chunk of a recording compresses better: cycles alone about 3 to 28 to 1, the robot scene of a
#: hold (identical trail points) up to 110 to 1 (a scene every cycle, measured 18 Dec); a chunk that
#: claims more is a bomb (32 MiB of zeros: 3.7 million empty records for the parser). With the chunk's
#: data inside its record (checked), parsing a hostile file costs at most this ratio times its size.
MAX_CHUNK_RATIO, _RATIO_SLACK = 1024, 64 << 10
#: ... and no whole recording (its records other than chunks count too): the chunks of a file may hold
#: at most this many times its size, plus one chunk. A hostile file of 1 MB then costs at most 256 MB of
#: records to parse (~20 s of the smallest records), not 1 GB (minutes: a review, 18 Dec).
MAX_FILE_RATIO = 256
_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")        # channel id, sequence, log time, publish time (then the data)
_CHUNK_HEAD = struct.Struct("<QQQII")         # start, end time, uncompressed size, CRC, compression length
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_METADATA, _OP_DATA_END = 0x03, 0x04, 0x05, 0x06, 0x0C, 0x0F
#: records outside chunks that reading uses (:class:`_Layout`)
_LOOSE = (_OP_CHANNEL, _OP_MESSAGE, _OP_METADATA)
#: the record classes by opcode, and the summary's records that reading uses
_OPCODES = {Header: 0x01, Schema: _OP_SCHEMA, Channel: _OP_CHANNEL, Message: _OP_MESSAGE, ChunkIndex: 0x08,
            Statistics: 0x0B, Metadata: _OP_METADATA}
_CHUNK_RECORDS = {_OP_SCHEMA: Schema, _OP_CHANNEL: Channel, _OP_MESSAGE: Message}
_SUMMARY_RECORDS = {_OP_SCHEMA: Schema, _OP_CHANNEL: Channel, 0x08: ChunkIndex, 0x0B: Statistics}
#: Prefix of every rtctrl metadata record name; those values are JSON text (writer.encode_metadata).
RTCTRL_METADATA = "rtctrl."

#: What the mcap library, zstandard and json raise on damaged or hostile bytes (a torn record, a bad
#: CRC, a length or an offset pointing anywhere, a huge announced size, invalid UTF-8 or JSON, a
#: JSON nesting bomb, a missing schema or channel id).
DAMAGE: tuple[type[BaseException], ...] = (
    McapError, ValueError, struct.error, OSError, EOFError, LookupError, ArithmeticError, TypeError,
    zstandard.ZstdError, MemoryError, RecursionError)


def one_line(exc: BaseException, limit: int = 200) -> str:
    """``exc`` as one short line (``Type: message``; newlines folded, cut at ``limit`` characters)."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    if not isinstance(exc, (RecordingError, McapError)):
        text = f"{type(exc).__name__}: {text}"
    return text if len(text) <= limit else text[:limit] + "..."


def open_mcap(path: str | Path) -> IO[bytes]:
    """Open ``path`` for reading after checking it is a regular file that starts with the MCAP magic."""
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise RecordingError(f"{p}: no such file") from None
    except OSError as exc:
        raise RecordingError(f"{p}: cannot open: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):  # a FIFO would block, a device never end, a directory not read
        raise RecordingError(f"{p}: not a regular file")
    try:
        f = open(p, "rb")
    except OSError as exc:
        raise RecordingError(f"{p}: cannot open: {exc.strerror or exc}") from None
    try:
        magic = f.read(len(MAGIC))
    except OSError as exc:
        f.close()
        raise RecordingError(f"{p}: cannot read: {exc.strerror or exc}") from None
    if magic != MAGIC:
        f.close()
        raise RecordingError(f"{p}: not an MCAP file (bad magic)")
    f.seek(0)
    return f


@dataclass
class _Layout:
    """What the checks of a complete file found, all that reading it may touch: the offsets of the data
    section's chunks (each plausible: :func:`chunk_problem`), its records outside chunks as (offset,
    opcode) (channels, messages and metadata: an unchunked file's content, the metadata), its first
    record (the header) and the summary, parsed record by record from their own bytes (None: no
    summary)."""

    chunks: set[int]
    loose: list[tuple[int, int]]
    header: Header
    summary: Summary | None

    def sources(self) -> list[tuple[int, int]]:
        """(offset, opcode) of what holds the messages, in file order: every chunk of the data section
        and every channel and message record outside chunks, as the mcap library's linear reader reads
        them; the same as its seeking reader for a file whose summary indexes every chunk, and no chunk
        lost where the index is incomplete (damaged, or a writer that left one out)."""
        return sorted([(offset, _OP_CHUNK) for offset in self.chunks]
                      + [item for item in self.loose if item[1] in (_OP_CHANNEL, _OP_MESSAGE)])


def _layout(f: IO[bytes], p: Path) -> _Layout:
    """Check that the file ends in a footer record and the closing magic (the writer closed it), that
    the summary matches its CRC, and that every chunk is one rtctrl could write; what it holds."""
    f.seek(0, 2)
    size = f.tell()
    if size <= 2 * len(MAGIC):
        raise RecordingError(f"{p}: empty MCAP file ({size} bytes: no records)")
    footer = max(size - len(MAGIC) - _FOOTER_RECORD, 0)
    f.seek(footer)
    tail = f.read(len(MAGIC) + _FOOTER_RECORD)
    if (size < 2 * len(MAGIC) + _FOOTER_RECORD or not tail.endswith(MAGIC)
            or not tail.startswith(_FOOTER_HEAD)):
        raise RecordingError(f"{p}: truncated MCAP file (no footer; writer killed?) - "
                             f"run `rtctrl recover {p}`")
    summary_start, _offsets, crc = struct.unpack_from("<QQI", tail, len(_FOOTER_HEAD))
    try:
        summary = _summary(f, p, summary_start, footer, crc) if summary_start else None
        chunks, loose = _check_data(f, p, summary_start or footer)
        header = _record(f, len(MAGIC), Header)
    except RecordingError:
        raise
    except DAMAGE as exc:                             # a header cut short, a zstd frame header torn
        raise _damaged(p, f"records: {one_line(exc)}") from None
    for index in summary.chunk_indexes if summary is not None else ():
        if index.chunk_start_offset not in chunks:         # e.g. a chunk hidden in another record's body
            raise _damaged(p, f"the summary indexes a chunk at byte {index.chunk_start_offset} that the data "
                              "section does not hold")
    f.seek(0)
    return _Layout(chunks, loose, header, summary)


def _damaged(p: Path, what: str) -> RecordingError:
    return RecordingError(f"{p}: damaged MCAP file ({what}) - `rtctrl recover {p}` keeps what is readable")


def _summary(f: IO[bytes], p: Path, start: int, footer: int, crc: int) -> Summary:
    """The summary section, its CRC checked (over its bytes and the footer's fields before the CRC, MCAP
    spec; 0 = not computed by the writer), each record parsed from exactly its own bytes (the mcap
    library's parser follows a record's fields past its declared length, so a record could expose
    bytes hidden in the next one's body: a chunk it would decompress). A chunk there is refused."""
    end = footer + len(_FOOTER_HEAD) + 16
    if not len(MAGIC) <= start <= footer:
        raise _damaged(p, f"summary start {start} outside the file")
    if crc != 0:
        f.seek(start)
        value, left = 0, end - start
        while left > 0:                               # in blocks: a start damaged to 8 reads the whole file
            block = f.read(min(left, 1 << 20))
            if not block:
                break
            value, left = zlib.crc32(block, value), left - len(block)
        if value != crc:
            raise _damaged(p, "summary CRC mismatch: its chunk index cannot be trusted")
    summary = Summary()
    pos = start
    while pos + _RECORD_HEAD.size <= footer:
        f.seek(pos)
        opcode, length = _RECORD_HEAD.unpack(f.read(_RECORD_HEAD.size))
        if opcode == _OP_CHUNK:
            raise _damaged(p, f"a chunk in the summary section at byte {pos}")
        if pos + _RECORD_HEAD.size + length > footer:
            raise _damaged(p, f"the summary record at byte {pos} runs past the footer")
        kind = _SUMMARY_RECORDS.get(opcode)
        if kind is not None:
            record = _record(f, pos, kind)
            if isinstance(record, Schema):
                summary.schemas[record.id] = record
            elif isinstance(record, Channel):
                summary.channels[record.id] = record
            elif isinstance(record, ChunkIndex):
                summary.chunk_indexes.append(record)
            elif isinstance(record, Statistics):
                summary.statistics = record
        pos += _RECORD_HEAD.size + length
    return summary


def _record(f: IO[bytes], pos: int, kind: Any) -> Any:
    """The record of class ``kind`` at byte ``pos``, parsed from its own bytes only (a field running past
    the record's length is the end of its bytes: EndOfFile)."""
    size = f.seek(0, 2)
    f.seek(pos)
    opcode, length = _RECORD_HEAD.unpack(f.read(_RECORD_HEAD.size))
    if opcode != _OPCODES[kind]:
        raise McapError(f"expected a {kind.__name__} record at byte {pos}, found opcode 0x{opcode:02x}")
    if pos + _RECORD_HEAD.size + length > size:           # never asked of the file: it would be allocated
        raise McapError(f"the {kind.__name__} record at byte {pos} is cut short")
    return parse_record(kind, f.read(length))


def parse_record(kind: Any, body: bytes | memoryview) -> Any:
    """A record of the mcap class ``kind`` (Header, Schema, Channel, Message, Metadata, ...) from its body,
    its bytes only: a field running past them is EndOfFile, never the next record's bytes."""
    stream = ReadDataStream(io.BytesIO(body))
    return kind.read(stream, len(body)) if kind is Message else kind.read(stream)


def _check_data(f: IO[bytes], p: Path, end: int) -> tuple[set[int], list[tuple[int, int]]]:
    """Walk the data section's record headers (seeking over their bodies) up to ``end`` or its DataEnd:
    every chunk plausible (:func:`chunk_problem`), and all of them together at most
    :data:`MAX_FILE_RATIO` times the file. Returns the chunks' offsets and the (offset, opcode) of the
    channel, message and metadata records outside chunks. A torn or overlong record is the parse's to
    report."""
    offsets: set[int] = set()
    loose: list[tuple[int, int]] = []
    f.seek(0, 2)
    budget = MAX_FILE_RATIO * f.tell() + MAX_CHUNK_BYTES
    pos = len(MAGIC)
    while pos + _RECORD_HEAD.size <= end:
        f.seek(pos)
        opcode, length = _RECORD_HEAD.unpack(f.read(_RECORD_HEAD.size))
        if opcode == _OP_DATA_END:
            break
        if opcode in _LOOSE:
            loose.append((pos, opcode))
        if opcode == _OP_CHUNK and length >= _CHUNK_HEAD.size:
            _t0, _t1, usize, _crc, clen = _CHUNK_HEAD.unpack(f.read(_CHUNK_HEAD.size))
            if clen > 16:                                 # no compression name is this long: never read it
                raise _damaged(p, f"a chunk at byte {pos} names its compression in {clen} bytes")
            compression = f.read(clen).decode("utf-8", "replace")
            (data_len,) = struct.unpack("<Q", f.read(8))
            if data_len != length - _CHUNK_HEAD.size - clen - 8:   # its data must be the record's own bytes
                raise _damaged(p, f"a chunk at byte {pos} claims {data_len} bytes of data in a record of {length}")
            problem = chunk_problem(usize, compression, data_len, f.read(18))
            if problem:
                raise _damaged(p, f"a chunk at byte {pos} {problem}")
            budget -= usize
            if budget < 0:
                raise _damaged(p, f"its chunks announce more than {MAX_FILE_RATIO} times the file's size "
                                  "(no recording compresses that well)")
            offsets.add(pos)
        pos += _RECORD_HEAD.size + length
    return offsets, loose


def chunk_problem(usize: int, compression: str, data_len: int, data_head: bytes) -> str:
    """Why a chunk (``usize`` bytes uncompressed, ``data_len`` bytes of data starting with ``data_head``)
    is none that rtctrl writes: larger than :data:`MAX_CHUNK_BYTES`, compressed otherwise than with
    :data:`CHUNK_COMPRESSIONS`, by more than :data:`MAX_CHUNK_RATIO`, or its zstd frame of another size
    ('' when it could be one). Checked before anything is decompressed."""
    if usize > MAX_CHUNK_BYTES:
        return f"announces {usize} uncompressed bytes, more than {MAX_CHUNK_BYTES} (no rtctrl chunk is that large)"
    if compression not in CHUNK_COMPRESSIONS:
        return (f"is compressed with {compression[:16]!r}, not as rtctrl writes "
                f"({' or '.join(c or 'none' for c in CHUNK_COMPRESSIONS)})")
    if usize > MAX_CHUNK_RATIO * data_len + _RATIO_SLACK:
        return f"announces {usize} bytes from {data_len} (no recording compresses {MAX_CHUNK_RATIO} to 1)"
    if compression == "zstd":
        size = zstandard.frame_content_size(data_head)
        if size not in (-1, usize):
            return f"holds a zstd frame of {size} bytes, not {usize}"
    return ""


@contextmanager
def _damage(p: Path, what: str) -> Iterator[None]:
    """Turn whatever damaged bytes make the mcap library (or json) raise into one RecordingError line."""
    try:
        yield
    except RecordingError:
        raise
    except DAMAGE as exc:
        raise RecordingError(f"{p}: damaged MCAP file ({what}: {one_line(exc)}) - "
                             f"`rtctrl recover {p}` keeps what is readable") from None


def decode_json(data: bytes | str) -> Any:
    """JSON text (UTF-8 bytes or str) -> value; raises ValueError / RecursionError on bad input."""
    return json.loads(data.decode("utf-8") if isinstance(data, bytes) else data)


def decode_metadata_record(name: str, data: dict[str, str]) -> dict[str, Any]:
    """One metadata record: an ``rtctrl.*`` record's values decoded from JSON; any other record (another
    tool's) kept as its raw strings. Raises ValueError / RecursionError for an rtctrl value that is not
    JSON."""
    if not name.startswith(RTCTRL_METADATA):
        return dict(data)
    out = {}
    for k, v in data.items():
        try:
            out[k] = decode_json(v)
        except (ValueError, RecursionError) as exc:
            raise ValueError(f"metadata {name!r} key {k!r} is not JSON: {one_line(exc)}") from None
    return out


def is_rtctrl(channels: Iterable[Channel], metadata_names: Iterable[str]) -> bool:
    """An rtctrl recording has an rtctrl channel or an ``rtctrl.*`` metadata record."""
    return (any(c.topic in CHANNELS for c in channels)
            or any(n.startswith(RTCTRL_METADATA) for n in metadata_names))


@dataclass
class Recording:
    """A recording in memory: decoded messages and metadata.

    ``cycles``: CYCLE_DTYPE array (n,) in file order; ``cycle_log_time``: (n,)
    int64 ns; ``events`` / ``status``: decoded JSON dicts; ``metadata``: name ->
    decoded document (``rtctrl.*`` records; another tool's records keep their raw
    strings); ``counts``: topic -> number of messages (every topic);
    ``library``: the writer named in the MCAP header.
    """

    path: Path
    cycles: np.ndarray
    cycle_log_time: np.ndarray
    events: list[dict[str, Any]] = field(default_factory=list)
    status: list[dict[str, Any]] = field(default_factory=list)
    metadata: dict[str, dict[str, Any]] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    library: str = ""


def _raw_messages(f: IO[bytes], layout: _Layout,
                  topics: Iterable[str] | None) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log time ns, data) of the messages in file order (:meth:`_Layout.sources`): a chunk
    decompressed at a time, its CRC checked; a record outside chunks parsed from its own bytes. Not the
    mcap library's readers: the seeking one's ``iter_messages(log_time_order=False)`` decompresses every
    chunk before the first message (mcap 1.6: 1.3 kB held per message, an hour's recording in memory),
    the linear one reads what the checks never saw (records after the data section, a chunk exposed by
    a record whose fields run past its length). Channels: the summary's, then those the file defines."""
    wanted = None if topics is None else set(topics)
    channels: dict[int, Channel] = dict(layout.summary.channels) if layout.summary is not None else {}
    for offset, opcode in layout.sources():
        if opcode == _OP_CHUNK:
            f.seek(offset + _RECORD_HEAD.size)
            records: Iterable[Any] = chunk_records(Chunk.read(ReadDataStream(f)), f"at byte {offset}")
        else:
            records = [_record(f, offset, Channel if opcode == _OP_CHANNEL else Message)]
        for record in records:
            if isinstance(record, Channel):
                channels.setdefault(record.id, record)
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    raise McapError(f"a message at or in the record at byte {offset} is on channel "
                                    f"{record.channel_id}, which no channel record defines")
                if wanted is None or channel.topic in wanted:
                    yield channel.topic, record.log_time, record.data


def chunk_records(chunk: Chunk, where: str) -> Iterator[Schema | Channel | Message]:
    """The schema, channel and message records of ``chunk`` (``where``: its place, for errors), one at a
    time, each parsed from its own bytes (:func:`parse_record`); its CRC checked. Not mcap's
    ``breakup_chunk``: that builds every record of the chunk first (1.3 million channel records of a
    43 kB file: 350 MB) and lets a record's fields run into the next. A chunk holds only schemas,
    channels and messages (MCAP spec; rtctrl writes those): another record is refused (32 MiB of empty
    records took minutes to skip). Decompress only a chunk :func:`chunk_problem` passed."""
    data = chunk.data if chunk.compression == "" else zstandard.decompress(chunk.data, chunk.uncompressed_size)
    if len(data) != chunk.uncompressed_size:
        raise McapError(f"the chunk {where} holds {len(data)} bytes, not {chunk.uncompressed_size}")
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise McapError(f"the chunk {where} fails its CRC")
    view = memoryview(data)
    pos = 0
    while pos < len(data):
        opcode, length = _RECORD_HEAD.unpack_from(data, pos)
        body = view[pos + _RECORD_HEAD.size: pos + _RECORD_HEAD.size + length]
        if len(body) < length:
            raise McapError(f"a record in the chunk {where} runs past its end")
        if opcode == _OP_MESSAGE:                 # the most frequent by far: its fixed fields at once
            if length < _MESSAGE_HEAD.size:
                raise McapError(f"a message in the chunk {where} is shorter than its fields")
            channel, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(body)
            yield Message(channel_id=channel, sequence=sequence, log_time=log_time, publish_time=publish_time,
                          data=bytes(body[_MESSAGE_HEAD.size:]))
        else:
            kind = _CHUNK_RECORDS.get(opcode)
            if kind is None:
                raise McapError(f"the chunk {where} holds a record of opcode 0x{opcode:02x} (only schemas, "
                                "channels and messages belong there)")
            yield parse_record(kind, body)
        pos += _RECORD_HEAD.size + length


def _decode_message(p: Path, topic: str, index: int, data: bytes) -> Any:
    try:
        return decode_json(data)
    except (ValueError, RecursionError) as exc:
        raise RecordingError(f"{p}: damaged MCAP file (message {index} on {topic} is not JSON: "
                             f"{one_line(exc)}) - `rtctrl recover {p}` keeps what is readable") from None


@contextmanager
def _cycle_errors(p: Path) -> Iterator[None]:
    """A cycle message that does not fit CYCLE_DTYPE (:class:`CycleDecoder`): one RecordingError naming
    the file."""
    try:
        yield
    except RecordingError as exc:
        raise RecordingError(f"{p}: {exc} - `rtctrl recover {p}` keeps the messages that decode") from None


def iter_json_messages(path: str | Path, topics: Iterable[str] | None = None) \
        -> Iterator[tuple[str, int, Any]]:
    """(topic, log_time ns, decoded message) of a complete recording, in file order."""
    p = Path(path)
    with open_mcap(p) as f:
        layout = _layout(f, p)
        with _damage(p, "messages"):
            for i, (topic, log_time, data) in enumerate(_raw_messages(f, layout, topics)):
                yield topic, log_time, _decode_message(p, topic, i, data)


def _read_metadata(f: IO[bytes], layout: _Layout, p: Path) -> dict[str, dict[str, Any]]:
    """The metadata records of the data section, each parsed from its own bytes (not through the
    summary's metadata index: an index may point anywhere, and many times at one record)."""
    with _damage(p, "metadata"):
        records = [_record(f, offset, Metadata) for offset, opcode in layout.loose if opcode == _OP_METADATA]
        return {m.name: decode_metadata_record(m.name, m.metadata) for m in records}


def read_metadata(path: str | Path) -> dict[str, dict[str, Any]]:
    """name -> decoded document of every metadata record of a complete recording (see :class:`Recording`)."""
    p = Path(path)
    with open_mcap(p) as f:
        return _read_metadata(f, _layout(f, p), p)


#: messages between two calls of read_recording's ``progress``
PROGRESS_EVERY = 4096


def read_recording(path: str | Path, progress: Callable[[int, int], None] | None = None) -> Recording:
    """Read a complete rtctrl recording.

    ``progress(messages read, messages in the file)`` is called every :data:`PROGRESS_EVERY`
    messages and at the end (the total is the summary's count, 0 when the file has none).
    Raises :class:`RecordingError` (one line) for a missing, foreign, truncated
    or damaged file, or one whose rtctrl messages do not decode.
    """
    p = Path(path)
    with open_mcap(p) as f:
        layout = _layout(f, p)
        summary, library = layout.summary, layout.header.library
        metadata = _read_metadata(f, layout, p)
        channels = list(summary.channels.values()) if summary is not None else []
        if channels and not is_rtctrl(channels, metadata):      # (a summary may list no channel at all)
            topics = ", ".join(sorted({c.topic for c in channels})) or "none"
            raise RecordingError(f"{p}: not an rtctrl recording (written by {library!r}; no rtctrl channel "
                                 f"or metadata; channels: {topics[:120]})")
        cycles = CycleDecoder()
        log_times = array("q")
        rec = Recording(path=p, cycles=np.zeros(0), cycle_log_time=np.zeros(0, dtype=np.int64),
                        metadata=metadata, library=library)
        counts = {CYCLE_TOPIC: 0, EVENTS_TOPIC: 0, STATUS_TOPIC: 0}
        stats = summary.statistics if summary is not None else None
        total = stats.message_count if stats is not None else 0
        with _damage(p, "messages"):
            for i, (topic, log_time, data) in enumerate(_raw_messages(f, layout, None)):
                if progress is not None and i % PROGRESS_EVERY == 0 and i:
                    progress(i, total)
                counts[topic] = counts.get(topic, 0) + 1
                if topic not in CHANNELS:
                    continue  # another tool's channel in an rtctrl file: counted, not decoded
                msg = _decode_message(p, topic, counts[topic] - 1, data)
                if topic == CYCLE_TOPIC:
                    with _cycle_errors(p):
                        cycles.append(msg)
                    log_times.append(log_time)
                    continue
                if not isinstance(msg, dict):
                    raise RecordingError(f"{p}: message {counts[topic] - 1} on {topic} is not a JSON object - "
                                         f"`rtctrl recover {p}` keeps what is readable")
                (rec.events if topic == EVENTS_TOPIC else rec.status).append(msg)
    if not channels and not is_rtctrl([], metadata) and not any(counts[t] for t in CHANNELS):
        raise RecordingError(f"{p}: not an rtctrl recording (written by {library!r}; no rtctrl channel or "
                             f"metadata)")
    with _cycle_errors(p):
        rec.cycles = cycles.array()
    if progress is not None:
        progress(sum(counts.values()), total)
    rec.cycle_log_time = np.asarray(log_times, dtype=np.int64)
    rec.counts = counts
    return rec
