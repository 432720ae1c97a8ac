"""The MCAP tools (`rtctrl stats | plot | recover`) on hostile and damaged files (issue 11, Why 10).

Each reproducer of a reported failure is kept as a test: a 16-byte MAGIC+MAGIC file (was an OSError
traceback), an MCAP written by another tool (was `unreadable MCAP metadata: Expecting value`), one
corrupt metadata record (recover kept 0 messages), a cycle message with a missing field in an otherwise
good chunk (aborted the whole recovery). Then a seeded fuzz test: mutated recordings (truncations,
flipped bytes, zeroed ranges, damaged record headers) must give a result or one RecordingError line,
never another exception, and whatever `recover` writes must read back.

Files are real MCAP files written by the real Recorder or by the mcap library's Writer (another tool).
"""
from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from recording_fixtures import record_file, synthetic_records

from rtctrl.cli import main
from rtctrl.commands.stats import format_stats
from rtctrl.config import Config
from rtctrl.errors import RecordingError
from rtctrl.recording import (CYCLE_TOPIC, EVENTS_TOPIC, iter_json_messages, read_metadata, read_recording,
                              recording_stats, recover)
from rtctrl.recording.reader import MAGIC
from rtctrl.recording.settings import RecordingConfig

REPO = Path(__file__).resolve().parents[1]
DEFAULTS = Config().to_dict()


# --------------------------------------------------------------------------------------------- helpers
def _cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "rtctrl", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=120)


def _assert_one_line_exit_1(p: subprocess.CompletedProcess, *fragments: str) -> str:
    assert p.returncode == 1, (p.returncode, p.stdout, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rtctrl: error: "), p.stderr
    for frag in fragments:
        assert frag in lines[0], lines[0]
    return lines[0]


def _messages(path: Path) -> list[tuple[str, bytes]]:
    """[(topic, data)] in file order, through the mcap library."""
    with open(path, "rb") as f:
        return [(ch.topic, m.data) for _s, ch, m in make_reader(f).iter_messages(log_time_order=False)]


def _summary(path: Path) -> Any:
    with open(path, "rb") as f:
        return make_reader(f).get_summary()


def _check_recovered(out: Path, report, every: int = 1) -> None:
    """The recovered file is complete, its messages (every n-th and the last 3) validate against the stored
    schemas, it reads back with our reader and holds exactly what the report says."""
    summary = _summary(out)
    msgs = _messages(out)
    assert summary.statistics.message_count == len(msgs) == report.total_messages
    validators = {ch.topic: jsonschema.Draft202012Validator(json.loads(summary.schemas[ch.schema_id].data))
                  for ch in summary.channels.values() if ch.schema_id}
    for topic, data in msgs[::every] + msgs[-3:]:
        if topic in validators:
            validators[topic].validate(json.loads(data))
    rec = read_recording(out)
    assert len(rec.cycles) == report.messages.get(CYCLE_TOPIC, 0)
    try:  # a metadata value of the wrong type (metadata records carry no CRC) is kept; stats says so
        recording_stats(rec, DEFAULTS)
    except RecordingError as exc:
        assert "\n" not in str(exc) and "metadata" in str(exc)


def _rewrite(src: Path, dst: Path, *, metadata: Callable[[str, dict], dict | None] = lambda n, d: d,
             message: Callable[[int, str, bytes], bytes | None] = lambda i, t, d: d,
             chunk_size: int = 1 << 14) -> None:
    """A complete copy of ``src`` written by the mcap library (valid CRCs, indexes, footer) with its metadata
    and messages passed through ``metadata(name, values)`` / ``message(index, topic, data)`` (None drops)."""
    with open(src, "rb") as f:
        reader = make_reader(f)
        header, summary = reader.get_header(), reader.get_summary()
        meta = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        msgs = [(ch.id, m) for _s, ch, m in reader.iter_messages(log_time_order=False)]
    with open(dst, "wb") as out:
        w = Writer(out, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        w.start(profile=header.profile, library=header.library)
        sids = {s.id: w.register_schema(s.name, s.encoding, s.data) for s in summary.schemas.values()}
        cids = {c.id: w.register_channel(c.topic, c.message_encoding, sids[c.schema_id], c.metadata)
                for c in summary.channels.values()}
        for name, values in meta[:5]:          # the start-time metadata, then the messages, then the close-time
            values = metadata(name, values)
            if values is not None:
                w.add_metadata(name, values)
        for i, (cid, m) in enumerate(msgs):
            data = message(i, summary.channels[cid].topic, m.data)
            if data is not None:
                w.add_message(cids[cid], m.log_time, data, m.publish_time, m.sequence)
        for name, values in meta[5:]:
            values = metadata(name, values)
            if values is not None:
                w.add_metadata(name, values)
        w.finish()


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """A real recording: 600 cycles (with skips) in 24 chunks, 2 events, 1 status."""
    path = tmp_path_factory.mktemp("hostile") / "base.mcap"
    events = ((100.1, "state", "running", {"a": 1}), (100.9, "fault", "drive 2", None))
    record_file(path, synthetic_records(600, seed=3), events=events, status=({"t": 100.2, "state": "running"},),
                settings=RecordingConfig(chunk_time=0.05))
    return path


@pytest.fixture(scope="module")
def foreign(tmp_path_factory) -> Path:
    """An MCAP file of another tool: its own (protobuf) schema, binary messages, non-JSON metadata."""
    path = tmp_path_factory.mktemp("foreign") / "other.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="other-tool 3.1")
        sid = w.register_schema("pkg/Pose", "protobuf", b"\x0a\x04Pose\x12\x05\x0a\x01x\x18\x01")
        ch = w.register_channel("/pose", "protobuf", sid)
        w.add_metadata("robot", {"name": "arm-7", "serial": "A-113 (not JSON)"})
        for i in range(50):
            w.add_message(ch, i * 1000, struct.pack("<dd", i * 0.1, -i * 0.2), i * 1000, i)
        w.finish()
    return path


# --------------------------------------------------------------------------------------------- reproducers
def test_magic_magic_file_one_line(tmp_path):
    path = tmp_path / "mm.mcap"
    path.write_bytes(MAGIC + MAGIC)  # 16 bytes: was `OSError: [Errno 22] Invalid argument` from a seek
    for fn in (read_recording, read_metadata, lambda p: list(iter_json_messages(p))):
        with pytest.raises(RecordingError, match="empty MCAP file") as err:
            fn(path)
        assert str(path) in str(err.value) and "\n" not in str(err.value)
    for cmd in ("stats", "plot"):
        _assert_one_line_exit_1(_cli(cmd, str(path)), str(path), "empty MCAP file")
    _assert_one_line_exit_1(_cli("recover", str(path)), "nothing recoverable")
    assert not (tmp_path / "mm.recovered.mcap").exists()
    assert not [p for p in tmp_path.iterdir() if p.suffix in (".part", ".tmp")]


def test_short_files_with_magic_at_both_ends(tmp_path, base):
    """Anything between the two magics that is no complete MCAP file: one line, never a traceback."""
    head = base.read_bytes()[:60]
    for i, body in enumerate((b"", b"\x00", b"\x02" + b"\x00" * 28, head[8:40], b"\xff" * 45)):
        path = tmp_path / f"s{i}.mcap"
        path.write_bytes(MAGIC + body + MAGIC)
        with pytest.raises(RecordingError) as err:
            read_recording(path)
        assert "\n" not in str(err.value)
        with pytest.raises(RecordingError, match="nothing recoverable|not an rtctrl|torn"):
            recover(path, tmp_path / f"s{i}.out.mcap")


def test_foreign_mcap_is_not_an_rtctrl_recording(foreign, tmp_path):
    # was `unreadable MCAP metadata: Expecting value: line 1 column 1 (char 0)`
    with pytest.raises(RecordingError, match="not an rtctrl recording") as err:
        read_recording(foreign)
    assert "other-tool 3.1" in str(err.value) and "/pose" in str(err.value)
    assert read_metadata(foreign) == {"robot": {"name": "arm-7", "serial": "A-113 (not JSON)"}}  # kept raw
    for cmd in ("stats", "plot", "recover"):
        _assert_one_line_exit_1(_cli(cmd, str(foreign)), "not an rtctrl recording")
    assert not (foreign.parent / "other.recovered.mcap").exists()
    cut = tmp_path / "cut.mcap"  # truncated: recover scans it and still says what it is
    cut.write_bytes(foreign.read_bytes()[:-100])
    with pytest.raises(RecordingError, match="not an rtctrl recording"):
        recover(cut)
    assert not list(tmp_path.glob("cut.recovered*"))


def _metadata_offset(path: Path, name: str) -> tuple[int, int]:
    """(offset, length) of a metadata record, from the summary's metadata index."""
    index = next(m for m in _summary(path).metadata_indexes if m.name == name)
    return index.offset, index.length


def _damage_host_value(data: bytearray, off: int, length: int) -> None:
    """Make one of the rtctrl.host record's JSON values invalid (its framing stays intact)."""
    i = data.index(b'{"', off, off + length)
    data[i] = ord("}")


def _invalid_utf8(data: bytearray, off: int, length: int) -> None:
    data[off + length - 3] = 0xFF


def _zero_body(data: bytearray, off: int, length: int) -> None:
    data[off + 9: off + length] = bytes(length - 9)


def _zero_length(data: bytearray, off: int, length: int) -> None:
    data[off + 1: off + 9] = bytes(8)


def _huge_length(data: bytearray, off: int, length: int) -> None:
    data[off + 1: off + 9] = struct.pack("<Q", 1 << 40)


def _bad_opcode(data: bytearray, off: int, length: int) -> None:
    data[off] = 0x66


@pytest.mark.parametrize("damage", [_damage_host_value, _invalid_utf8, _zero_body, _zero_length, _huge_length,
                                    _bad_opcode])
@pytest.mark.parametrize("truncate", [False, True])
def test_one_corrupt_metadata_record_keeps_every_message(base, tmp_path, damage, truncate):
    """One damaged metadata record (was: recover kept 0 messages): every message survives, the record is
    left out and reported."""
    data = bytearray(base.read_bytes())
    off, length = _metadata_offset(base, "rtctrl.host")
    damage(data, off, length)
    src = tmp_path / "bad.mcap"
    originals = _messages(base)
    if truncate:  # a killed writer: no footer, no summary, the last chunks torn off
        data = data[: len(data) * 3 // 4]
    src.write_bytes(bytes(data))
    report = recover(src, tmp_path / "out.mcap")
    _check_recovered(tmp_path / "out.mcap", report)
    msgs = _messages(tmp_path / "out.mcap")
    if truncate:
        assert 0 < len(msgs) < len(originals) and msgs == originals[:len(msgs)]
    else:
        assert report.complete and msgs == originals
    assert len(report.skipped_records) == 1 and str(off) in report.skipped_records[0], report.skipped_records
    assert "1 corrupt records left out" in report.line()
    meta = read_metadata(tmp_path / "out.mcap")
    assert "rtctrl.host" not in meta and {"rtctrl.config", "rtctrl.design", "rtctrl.recording"} <= set(meta)
    assert meta["rtctrl.recovery"]["skipped_records"] == report.skipped_records
    if not truncate and damage is _damage_host_value:  # the damaged file itself: one line naming the record
        with pytest.raises(RecordingError, match="rtctrl.host.*rtctrl recover"):
            read_recording(src)


def test_recover_command_reports_what_it_left_out(base, tmp_path):
    data = bytearray(base.read_bytes())
    off, length = _metadata_offset(base, "rtctrl.host")
    _damage_host_value(data, off, length)
    src = tmp_path / "bad.mcap"
    src.write_bytes(bytes(data))
    p = _cli("recover", str(src))
    assert p.returncode == 0, p.stderr
    lines = p.stdout.strip().splitlines()
    assert "kept 603 messages" in lines[0] and "1 corrupt records left out" in lines[0]
    assert len(lines) == 2 and lines[1].startswith(f"left out metadata record at byte {off}: ") \
        and "rtctrl.host" in lines[1]
    s = _cli("stats", str(tmp_path / "bad.recovered.mcap"), "--json")
    assert s.returncode == 0, s.stderr
    assert json.loads(s.stdout)["deadline"]["cycles"] == 600
    _assert_one_line_exit_1(_cli("stats", str(src)), "rtctrl.host", "rtctrl recover")


def _drop_field(field: str, at: set[int]) -> Callable[[int, str, bytes], bytes | None]:
    def edit(i: int, topic: str, data: bytes) -> bytes | None:
        if topic != CYCLE_TOPIC or i not in at:
            return data
        msg = json.loads(data)
        if field == "y":
            msg["y"] = "north"
        else:
            del msg[field]
        return json.dumps(msg).encode()
    return edit


@pytest.mark.parametrize("truncate", [False, True])
def test_undecodable_cycle_messages_are_dropped_alone(base, tmp_path, truncate):
    """Cycle messages with a missing or ill-typed field inside good chunks (was: the whole recovery aborted):
    only those messages are left out."""
    edited = tmp_path / "edited.mcap"
    bad_lateness, bad_y = {40, 41}, {300}
    edit_l, edit_y = _drop_field("lateness", bad_lateness), _drop_field("y", bad_y)
    _rewrite(base, edited, message=lambda i, t, d: edit_y(i, t, edit_l(i, t, d)))
    with pytest.raises(RecordingError, match="has no field 'lateness'.*rtctrl recover"):
        read_recording(edited)
    src = edited
    if truncate:
        src = tmp_path / "cut.mcap"
        src.write_bytes(edited.read_bytes()[: edited.stat().st_size * 3 // 4])
    report = recover(src, tmp_path / "out.mcap")
    _check_recovered(tmp_path / "out.mcap", report)
    originals = _messages(base)
    bad = bad_lateness | bad_y
    expected = [m for i, m in enumerate(originals) if i not in bad]
    got = _messages(tmp_path / "out.mcap")
    if truncate:
        assert 0 < len(got) < len(expected) and got == expected[:len(got)]
    else:
        assert got == expected
    assert report.dropped_messages == 3 and "3 undecodable messages left out" in report.line()
    assert sum("no field 'lateness'" in r for r in report.dropped) == 2
    assert sum("'y'" in r and "north" in r for r in report.dropped) == 1
    assert not report.skipped_chunks


def test_first_chunk_lost_channels_rebuilt(base, tmp_path):
    """The first chunk carries the schema and channel records: when it is corrupt, the messages of every
    later chunk are still kept, their channels rebuilt from the messages' content."""
    summary = _summary(base)
    first = summary.chunk_indexes[0]
    data = bytearray(base.read_bytes())
    data[first.chunk_start_offset + 200] ^= 0x55   # inside the compressed data
    src = tmp_path / "bad.mcap"
    src.write_bytes(bytes(data))
    report = recover(src, tmp_path / "out.mcap")
    _check_recovered(tmp_path / "out.mcap", report)
    with open(base, "rb") as f:
        reader = make_reader(f)
        lost = sum(1 for _s, _c, m in reader.iter_messages(log_time_order=False)
                   if m.log_time <= first.message_end_time)
    originals = _messages(base)
    got = _messages(tmp_path / "out.mcap")
    assert len(report.skipped_chunks) == 1 and got == originals[lost:]
    assert {r.split(" as ")[1].split()[0] for r in report.rebuilt_channels} <= {CYCLE_TOPIC, EVENTS_TOPIC,
                                                                                "/rtctrl/status"}
    assert any(CYCLE_TOPIC in r for r in report.rebuilt_channels)


@pytest.mark.parametrize("how", ["huge", "zero", "short", "opcode"])
def test_damaged_chunk_header_resumes_at_the_next_chunk(base, tmp_path, how):
    """A chunk whose record header is damaged is lost alone: the scan finds the next intact chunk."""
    summary = _summary(base)
    victim = summary.chunk_indexes[5]
    data = bytearray(base.read_bytes())
    off = victim.chunk_start_offset
    if how == "opcode":
        data[off] = 0x99
    else:
        data[off + 1: off + 9] = struct.pack("<Q", {"huge": 1 << 50, "zero": 0, "short": 100}[how])
    src = tmp_path / "bad.mcap"
    src.write_bytes(bytes(data))
    report = recover(src, tmp_path / "out.mcap")
    _check_recovered(tmp_path / "out.mcap", report)
    with open(base, "rb") as f:
        in_victim = {m.sequence for _s, ch, m in make_reader(f).iter_messages(log_time_order=False)
                     if ch.topic == CYCLE_TOPIC and victim.message_start_time <= m.log_time
                     <= victim.message_end_time}
    cycles = read_recording(tmp_path / "out.mcap").cycles["cycle"]
    all_cycles = read_recording(base).cycles["cycle"]
    assert set(all_cycles) - set(cycles) == in_victim and len(in_victim) > 5
    assert report.complete and (report.skipped_records or report.skipped_chunks)


def test_hostile_metadata_values(base, tmp_path):
    """Values no recorder writes: a 1e-15 s histogram bin (36 TiB), a period that is a string, a JSON
    nesting bomb. `stats` answers one line; `recover` leaves the record out and keeps every message."""
    cases = {
        "hist": ("rtctrl.recording", lambda d: {**d, "hist_bin": "1e-15"}, "hist_max / hist_bin"),
        "period": ("rtctrl.config", lambda d: {**d, "loop": '{"period": "fast"}'}, "loop.period"),
        "bomb": ("rtctrl.host", lambda d: {**d, "kernel": "[" * 100_000}, "rtctrl.host"),
        "section": ("rtctrl.config", lambda d: {**d, "loop": "[1, 2]"}, "loop is not an object"),
    }
    for key, (name, change, message) in cases.items():
        src = tmp_path / f"{key}.mcap"
        _rewrite(base, src, metadata=lambda n, d: change(d) if n == name else d)
        p = _cli("stats", str(src))
        _assert_one_line_exit_1(p, message)
        report = recover(src, tmp_path / f"{key}.out.mcap")
        _check_recovered(tmp_path / f"{key}.out.mcap", report)
        assert report.total_messages == 603
        if key in ("hist", "bomb"):  # an rtctrl record that cannot be used is left out
            assert len(report.skipped_records) == 1 and name in report.skipped_records[0]


def test_not_a_regular_file(tmp_path):
    fifo = tmp_path / "pipe.mcap"
    os.mkfifo(fifo)
    for fn in (read_recording, recover):
        with pytest.raises(RecordingError, match="not a regular file"):
            fn(fifo)  # must not block on the open
    with pytest.raises(RecordingError, match="not a regular file"):
        read_recording(tmp_path)


# --------------------------------------------------------------------------------------------- fuzz
def _mutate(data: bytes, rng: np.random.Generator, chunk_starts: list[int]) -> tuple[str, bytes]:
    b = bytearray(data)
    kind = rng.choice(["truncate", "flip", "zero", "flip+truncate", "header", "crc0"])
    if kind in ("truncate", "flip+truncate"):
        cut = int(rng.integers(0, len(b)))
        if kind == "flip+truncate":
            for i in rng.integers(0, cut or 1, 3):
                b[i] ^= int(rng.integers(1, 256))
        return f"{kind} {cut}", bytes(b[:cut])
    if kind == "flip":
        where = rng.integers(0, len(b), int(rng.integers(1, 9)))
        for i in where:
            b[i] ^= int(rng.integers(1, 256))
        return f"flip {sorted(where.tolist())}", bytes(b)
    if kind == "zero":
        start = int(rng.integers(0, len(b)))
        n = int(rng.integers(1, 600))
        b[start:start + n] = bytes(len(b[start:start + n]))
        return f"zero {start}+{n}", bytes(b)
    start = int(rng.choice(chunk_starts))
    if kind == "header":  # a chunk's record length replaced by anything
        b[start + 1:start + 9] = struct.pack("<Q", int(rng.integers(0, 1 << 62)))
        return f"header {start}", bytes(b)
    # crc0: CRC field zeroed (no check) and the uncompressed content flipped: damage reaches the JSON
    b[start + 9 + 24:start + 9 + 28] = bytes(4)
    for i in rng.integers(start + 60, start + 400, 4):
        b[i] ^= int(rng.integers(1, 256))
    return f"crc0 {start}", bytes(b)


@pytest.fixture(scope="module")
def fuzz_bases(tmp_path_factory) -> list[tuple[Path, list[int]]]:
    d = tmp_path_factory.mktemp("fuzz")
    out = []
    for compression in ("zstd", "none"):
        path = d / f"base-{compression}.mcap"
        record_file(path, synthetic_records(160, seed=9), events=((100.05, "state", "x", {"k": 1}),),
                    status=({"t": 100.1, "state": "running"},),
                    settings=RecordingConfig(chunk_time=0.02, compression=compression))
        out.append((path, [c.chunk_start_offset for c in _summary(path).chunk_indexes]))
    return out


def test_fuzz_mutated_recordings_give_a_result_or_one_line(fuzz_bases, tmp_path):
    rng = np.random.default_rng(20240611)
    outcomes: dict[str, int] = {}
    t0 = time.monotonic()
    n = 200
    for k in range(n):
        base_path, chunk_starts = fuzz_bases[k % 2]
        what, data = _mutate(base_path.read_bytes(), rng, chunk_starts)
        src = tmp_path / f"m{k}.mcap"
        src.write_bytes(data)
        context = f"case {k} ({base_path.name}: {what})"
        try:
            rec = read_recording(src)
            format_stats(recording_stats(rec, DEFAULTS))
            outcomes["read"] = outcomes.get("read", 0) + 1
        except RecordingError as exc:
            assert "\n" not in str(exc) and str(src) in str(exc), context
            outcomes["read error"] = outcomes.get("read error", 0) + 1
        out = tmp_path / f"m{k}.out.mcap"
        try:
            report = recover(src, out)
        except RecordingError as exc:
            assert "\n" not in str(exc), context
            assert not out.exists() and not [p for p in out.parent.iterdir() if p.suffix in (".part", ".tmp")], context
            outcomes["recover error"] = outcomes.get("recover error", 0) + 1
        else:
            try:
                _check_recovered(out, report, every=10)
            except Exception as exc:  # the context names the mutation to reproduce it
                raise AssertionError(f"{context}: recovered file does not read back: {exc!r}") from exc
            outcomes["recovered"] = outcomes.get("recovered", 0) + 1
        src.unlink()
        out.unlink(missing_ok=True)
    elapsed = time.monotonic() - t0
    # every mutation ended in one of the four outcomes (an exception would have failed the test), and
    # the mix is not degenerate: most damaged files are still recovered
    assert sum(outcomes.values()) == 2 * n and outcomes.get("recovered", 0) > n // 2, outcomes
    assert elapsed < 180, f"fuzz took {elapsed:.0f} s: {outcomes}"


def test_fuzz_through_the_command_line(fuzz_bases, tmp_path, capsys):
    """A few mutated files through `main()`: exit 0 or 1, and on 1 exactly one stderr line."""
    rng = np.random.default_rng(7)
    for k in range(12):
        base_path, chunk_starts = fuzz_bases[k % 2]
        _what, data = _mutate(base_path.read_bytes(), rng, chunk_starts)
        src = tmp_path / f"c{k}.mcap"
        src.write_bytes(data)
        for argv in (["stats", str(src)], ["recover", str(src), "-o", str(tmp_path / f"c{k}.out.mcap")],
                     *([["plot", str(src), "-o", str(tmp_path / f"c{k}.png")]] if k % 4 == 0 else [])):
            code = main(argv)
            err = capsys.readouterr().err
            assert code in (0, 1), (argv, err)
            if code == 1:
                assert len(err.strip().splitlines()) == 1 and err.startswith("rtctrl: error: "), (argv, err)


# ------------------------------------------------------------------ found by an independent test (18 Dec)
def _footer(data: bytes) -> tuple[int, int]:
    """(summary start, footer offset) of a complete MCAP file."""
    footer = len(data) - len(MAGIC) - 29
    return struct.unpack_from("<Q", data, footer + 9)[0], footer


def test_a_damaged_chunk_index_is_refused_not_read_as_fewer_or_repeated_chunks(base, tmp_path):
    """Was: an opcode or an offset changed in the summary's chunk index made `stats` and `plot` drop
    half of the chunks, or read one twice, and exit 0 (the summary CRC was never checked)."""
    data = base.read_bytes()
    start, footer = _footer(data)
    n = len(read_recording(base).cycles)
    hits = 0
    for off in range(start, footer, max(1, (footer - start) // 40)):
        bad = bytearray(data)
        bad[off] ^= 0x80
        path = tmp_path / "bad.mcap"
        path.write_bytes(bytes(bad))
        try:
            got = len(read_recording(path).cycles)
        except RecordingError as exc:
            assert "summary CRC mismatch" in str(exc) and "\n" not in str(exc), exc
            hits += 1
            continue
        assert got == n, off                             # (a byte the CRC does not cover: the result stands)
    assert hits >= 30


def _bomb(path: Path, usize: int, compression: str, payload: bytes) -> None:
    """A complete MCAP file of one chunk whose header announces ``usize`` uncompressed bytes."""
    import zlib

    from mcap.data_stream import RecordBuilder
    from mcap.records import Chunk, DataEnd, Footer, Header

    b = RecordBuilder()
    Header(profile="", library="bomb").write(b)
    Chunk(message_start_time=0, message_end_time=0, uncompressed_size=usize, uncompressed_crc=zlib.crc32(b""),
          compression=compression, data=payload).write(b)
    DataEnd(data_section_crc=0).write(b)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(b)
    path.write_bytes(MAGIC + b.end() + MAGIC)


def test_decompression_bombs_are_refused_before_anything_is_allocated(tmp_path):
    """Was: a 33 kB file whose chunk announced 1 GiB took 2.2 GB of memory in `stats`, an lz4 chunk
    3.2 GB in `recover`, and a 8 kB zstd frame of 256 MiB of zeros kept `stats` busy for minutes (a
    review found then that three 32 MiB frames of zeros, each within the size limit, took 74 s)."""
    import zstandard

    from rtctrl.recording.reader import MAX_CHUNK_BYTES

    zeros = zstandard.ZstdCompressor().compress(b"\0" * (MAX_CHUNK_BYTES + 1))
    within = zstandard.ZstdCompressor().compress(b"\0" * MAX_CHUNK_BYTES)     # in size, not in ratio
    cases = {"huge.mcap": (1 << 30, "zstd", zeros[:64], "announces 1073741824 uncompressed bytes"),
             "zeros.mcap": (MAX_CHUNK_BYTES + 1, "zstd", zeros, f"more than {MAX_CHUNK_BYTES}"),
             "ratio.mcap": (MAX_CHUNK_BYTES, "zstd", within, "no recording compresses 1024 to 1"),
             "lz4.mcap": (100, "lz4", b"\x04\x22\x4d\x18" + b"\0" * 32, "compressed with 'lz4'"),
             "liar.mcap": (1000, "zstd", zstandard.ZstdCompressor().compress(b"\0" * 5000), "zstd frame of 5000")}
    for name, (usize, compression, payload, word) in cases.items():
        path = tmp_path / name
        _bomb(path, usize, compression, payload)
        t0 = time.perf_counter()
        with pytest.raises(RecordingError, match=word):
            read_recording(path)
        assert time.perf_counter() - t0 < 30, name       # a bound against minutes, not a speed claim
        report = None
        try:
            report = recover(path, tmp_path / f"{name}.out")
        except RecordingError as exc:
            assert "\n" not in str(exc)
        assert report is None or report.total_messages == 0, name
    # a review found two ways around it: a compression name of 0x20000000 bytes (the check allocated
    # them: 542 MiB for an 87-byte file), and chunks claiming more data than their record holds (their
    # frames small, the claimed length running into the next record: 12.6 MB decompressed from 66 kB)
    frame = zstandard.ZstdCompressor().compress(b"\0" * 4096)
    cases = (("clen.mcap", 0x20000000, len(frame), "names its compression in 536870912 bytes"),
             ("overlap.mcap", 4, len(frame) + (1 << 16), r"claims \d+ bytes of data in a record"))
    for name, clen, claim, word in cases:
        body = struct.pack("<QQQII", 0, 0, 4096, 0, clen) + b"zstd" + struct.pack("<Q", claim) + frame
        path = tmp_path / name
        path.write_bytes(MAGIC + struct.pack("<BQ", 0x01, 8) + b"\0" * 8 + struct.pack("<BQ", 0x06, len(body)) + body
                         + struct.pack("<BQ", 0x0F, 4) + b"\0" * 4 + struct.pack("<BQQQI", 0x02, 20, 0, 0, 0) + MAGIC)
        with pytest.raises(RecordingError, match=word):
            read_recording(path)


def test_a_chunk_hidden_in_another_record_and_indexed_in_the_summary_is_refused(base, tmp_path):
    """Was (a review, 18 Dec): the reader seeks to the summary's chunk offsets; a 512 MiB chunk inside
    the body of an unknown record, indexed there with a correct summary CRC, escaped the check of the
    data section's chunks and took 1 GB."""
    import zlib

    from mcap.data_stream import RecordBuilder
    from mcap.records import Chunk, ChunkIndex, DataEnd, Header, Statistics

    b = RecordBuilder()
    Header(profile="", library="hide").write(b)
    hidden = RecordBuilder()
    Chunk(message_start_time=0, message_end_time=0, uncompressed_size=512 << 20, uncompressed_crc=0,
          compression="", data=b"").write(hidden)
    body = hidden.end()
    start = len(MAGIC) + b.count + 9                    # the hidden chunk's offset: in the unknown record's body
    b.start_record(0x80)
    b.write(body)
    b.finish_record()
    DataEnd(data_section_crc=0).write(b)
    summary_start = len(MAGIC) + b.count
    Statistics(message_count=1, schema_count=0, channel_count=0, attachment_count=0, metadata_count=0,
               chunk_count=1, message_start_time=0, message_end_time=0, channel_message_counts={}).write(b)
    ChunkIndex(message_start_time=0, message_end_time=0, chunk_start_offset=start, chunk_length=len(body),
               message_index_offsets={}, message_index_length=0, compression="", compressed_size=0,
               uncompressed_size=512 << 20).write(b)
    head = b.end()
    footer = struct.pack("<BQQQ", 0x02, 20, summary_start, 0)
    crc = zlib.crc32(head[summary_start - len(MAGIC):] + footer)
    path = tmp_path / "hidden.mcap"
    path.write_bytes(MAGIC + head + footer + struct.pack("<I", crc) + MAGIC)
    with pytest.raises(RecordingError, match=f"indexes a chunk at byte {start}"):
        read_recording(path)


# ------------------------------------------------------- only the checked chunks, one at a time
def _built(path: Path, data_items: list, *, gap: tuple = (), summary_extra: tuple = (),
           summary: bool = True) -> dict[int, int]:
    """A complete MCAP file: a header, ``data_items`` (records or raw bytes), DataEnd, ``gap`` (records or
    raw bytes between the data section and the summary), then a summary (``summary_extra``: records or
    raw bytes; schema, channel, statistics and the index of the data section's chunks) with its CRC, or
    none; returns the data items' offsets. Built after a review's files."""
    import zlib

    from mcap.data_stream import RecordBuilder
    from mcap.records import Chunk, ChunkIndex, DataEnd, Header, Statistics

    b = RecordBuilder()
    Header(profile="rtctrl", library="hostile").write(b)
    offsets = {}
    for k, item in enumerate(data_items):
        offsets[k] = len(MAGIC) + b.count
        b.write(item) if isinstance(item, bytes) else item.write(b)
    DataEnd(data_section_crc=0).write(b)
    for item in gap:
        b.write(item) if isinstance(item, bytes) else item.write(b)
    if not summary:
        path.write_bytes(MAGIC + b.end() + struct.pack("<BQQQI", 0x02, 20, 0, 0, 0) + MAGIC)
        return offsets
    summary_start = len(MAGIC) + b.count
    for item in (*summary_extra, _SCHEMA, _CHANNEL):
        b.write(item) if isinstance(item, bytes) else item.write(b)
    chunks = [k for k, item in enumerate(data_items) if isinstance(item, Chunk)]
    Statistics(message_count=0, schema_count=1, channel_count=1, attachment_count=0, metadata_count=0,
               chunk_count=len(chunks), message_start_time=0, message_end_time=0, channel_message_counts={}).write(b)
    for k in chunks:
        c = data_items[k]
        ChunkIndex(message_start_time=0, message_end_time=0, chunk_start_offset=offsets[k],
                   chunk_length=9 + 8 * 3 + 4 + 4 + len(c.compression) + 8 + len(c.data), message_index_offsets={},
                   message_index_length=0, compression=c.compression, compressed_size=len(c.data),
                   uncompressed_size=c.uncompressed_size).write(b)
    head = b.end()
    footer = struct.pack("<BQQQ", 0x02, 20, summary_start, 0)
    path.write_bytes(MAGIC + head + footer + struct.pack("<I", zlib.crc32(head[summary_start - len(MAGIC):] + footer))
                     + MAGIC)
    return offsets


def _chunk(records: list, usize: int | None = None):
    """A zstd chunk of ``records``; with ``usize`` instead one unknown record of that many zero bytes
    (a bomb: a few kB on disk)."""
    import zlib

    import zstandard
    from mcap.data_stream import RecordBuilder
    from mcap.records import Chunk

    if usize is None:
        rb = RecordBuilder()
        for rec in records:
            rec.write(rb)
        raw = rb.end()
    else:
        raw = struct.pack("<BQ", 0x80, usize - 9) + b"\0" * (usize - 9)
    return Chunk(message_start_time=0, message_end_time=0, uncompressed_size=len(raw), uncompressed_crc=zlib.crc32(raw),
                 compression="zstd", data=zstandard.ZstdCompressor(level=19).compress(raw))


def _cycle(i: int):
    from mcap.records import Message
    from rtctrl.recording import encode_cycle

    rec = synthetic_records(i + 1, seed=3)[i]
    return Message(channel_id=1, sequence=i, log_time=1000 + i, publish_time=1000 + i, data=encode_cycle(rec))


def _schema_and_channel():
    from mcap.records import Channel, Schema
    from rtctrl.recording.schemas import CYCLE_SCHEMA, MESSAGE_ENCODING, SCHEMA_ENCODING

    return (Schema(id=1, name="rtctrl.Cycle", encoding=SCHEMA_ENCODING, data=json.dumps(CYCLE_SCHEMA).encode()),
            Channel(id=1, schema_id=1, topic=CYCLE_TOPIC, message_encoding=MESSAGE_ENCODING, metadata={}))


_SCHEMA, _CHANNEL = _schema_and_channel()


@pytest.fixture
def decompressed(monkeypatch) -> list[int]:
    """The sizes of every zstd decompression (the mcap library's and ours) while the test runs."""
    import zstandard

    sizes: list[int] = []
    real = zstandard.decompress

    def noted(data: bytes, max_output_size: int = 0) -> bytes:
        sizes.append(max_output_size)
        return real(data, max_output_size)
    monkeypatch.setattr(zstandard, "decompress", noted)
    return sizes


def test_no_chunk_outside_the_checked_ones_is_ever_decompressed(tmp_path, decompressed):
    """A review (18 Dec) found that streaming the file with mcap's non-seeking reader decompressed
    chunks the checks never saw: a 64 MiB chunk between the data section's end and the summary, or one
    hidden in an unknown record's body and exposed by a schema record whose fields run past its
    declared length (each a 34 kB file: 833 MB for a 400 MiB one); and (before too) a chunk inside
    the summary section. Now only the summary's indexed chunks are decompressed, or the file refused."""
    from mcap.data_stream import RecordBuilder

    from rtctrl.recording.reader import MAX_CHUNK_BYTES

    good = [_chunk([_SCHEMA, _CHANNEL, *[_cycle(i) for i in range(5)]]),
            _chunk([_SCHEMA, _CHANNEL, *[_cycle(i) for i in range(5, 10)]])]
    bomb = _chunk([], usize=64 << 20)
    rb = RecordBuilder()
    bomb.write(rb)
    inner = rb.end()
    unknown = struct.pack("<BQ", 0x80, 7 + len(inner)) + b"\0" * 7 + inner     # the bomb in an unknown record
    schema = struct.pack("<BQ", 0x03, 14) + struct.pack("<HII", 9, 0, 0) + struct.pack("<I", 9 + 7)
    _built(tmp_path / "gap.mcap", good, gap=(bomb,))
    _built(tmp_path / "overrun.mcap", [*good, schema + unknown])   # the schema's data swallows the next header
    for name in ("gap.mcap", "overrun.mcap"):
        decompressed.clear()
        rec = read_recording(tmp_path / name)
        assert rec.cycles["cycle"].tolist() == synthetic_records(10, seed=3)["cycle"].tolist(), name
        assert len(decompressed) == 2 and max(decompressed) <= MAX_CHUNK_BYTES, (name, decompressed)
    _built(tmp_path / "summary.mcap", good, summary_extra=(bomb,))
    decompressed.clear()
    with pytest.raises(RecordingError, match="a chunk in the summary section"):
        read_recording(tmp_path / "summary.mcap")
    assert decompressed == []


def test_messages_stream_one_chunk_at_a_time_in_file_order(base, decompressed):
    """The first message comes after one chunk's decompression, not the whole file's (mcap 1.6's
    file-order iterator decompressed every chunk before its first message: 1.3 kB held per message);
    the messages are the mcap library's, in file order."""
    chunks = _summary(base).statistics.chunk_count
    assert chunks > 3
    stream = iter_json_messages(base)
    first = next(stream)
    assert len(decompressed) == 1
    rest = list(stream)
    assert len(decompressed) == chunks
    assert [(t, json.dumps(m)) for t, _ns, m in [first, *rest]] == \
        [(t, json.dumps(json.loads(d))) for t, d in _messages(base)]


def _overrun(hidden: bytes) -> bytes:
    """A schema record declaring 14 bytes whose data field runs over the next record's header into the
    body of an unknown record holding ``hidden``: a walk by declared lengths skips ``hidden``, mcap's
    parser reads it as the next record (a review's trick, 18 Dec)."""
    unknown = struct.pack("<BQ", 0x80, 7 + len(hidden)) + b"\0" * 7 + hidden
    return struct.pack("<BQ", 0x03, 14) + struct.pack("<HII", 9, 0, 0) + struct.pack("<I", 9 + 7) + unknown


def _bytes_of(record) -> bytes:
    from mcap.data_stream import RecordBuilder

    rb = RecordBuilder()
    record.write(rb)
    return rb.end()


def test_the_summary_and_the_metadata_are_parsed_record_by_record(tmp_path, decompressed):
    """Was (a second review, 18 Dec; before this session too): mcap's get_summary decompressed a 400 MiB
    chunk exposed in the summary by a record whose fields overrun its length (861 MB from 20 kB), and its
    iter_metadata a chunk after the data section of a file without summary, or one a metadata index
    pointed at inside an unknown record's body (861 MB each); 16000 metadata indexes of one record took
    minutes. Now each record is parsed from its own bytes, the metadata from the data section's
    metadata records: nothing but the good chunks is decompressed."""
    from mcap.records import Metadata, MetadataIndex

    from rtctrl.recording.reader import MAX_CHUNK_BYTES

    good = _chunk([_SCHEMA, _CHANNEL, *[_cycle(i) for i in range(5)]])
    bomb = _bytes_of(_chunk([], usize=64 << 20))
    meta = Metadata(name="rtctrl.run", metadata={"k": json.dumps(1)})
    _built(tmp_path / "summary.mcap", [good], summary_extra=(_overrun(bomb),))
    _built(tmp_path / "after.mcap", [good, meta], gap=(bomb,), summary=False)
    _built(tmp_path / "overrun.mcap", [good, meta, _overrun(bomb)], summary=False)
    hide = struct.pack("<BQ", 0x80, len(bomb)) + bomb                       # the bomb in an unknown record's body
    at = _built(tmp_path / "index.mcap", [good, hide, meta])[1] + 9
    _built(tmp_path / "index.mcap", [good, hide, meta], summary_extra=(     # indexed as metadata, 2000 times
        MetadataIndex(offset=at, length=len(bomb), name="x"),) * 2000)
    decompressed.clear()
    with pytest.raises(RecordingError, match="records: EndOfFile"):
        read_recording(tmp_path / "summary.mcap")
    assert decompressed == []
    for name in ("after.mcap", "overrun.mcap", "index.mcap"):
        decompressed.clear()
        rec = read_recording(tmp_path / name)
        assert len(rec.cycles) == 5 and rec.metadata == {"rtctrl.run": {"k": 1}}, name
        assert read_metadata(tmp_path / name) == {"rtctrl.run": {"k": 1}}
        assert decompressed and max(decompressed) <= MAX_CHUNK_BYTES, (name, decompressed)


def test_a_chunk_holds_only_schemas_channels_and_messages(tmp_path):
    """An unknown record inside a chunk is refused (was: 26 chunks of 32 MiB of empty records, a 937 kB
    file, took 171 s to skip); channels and messages are parsed one at a time (was: every record of the
    chunk built first, 350 MB for 1.3 million channel records from 43 kB)."""
    import zlib

    import zstandard
    from mcap.records import Chunk

    raw = _bytes_of(_SCHEMA) + _bytes_of(_CHANNEL) + _bytes_of(_cycle(0)) + struct.pack("<BQ", 0x80, 0)
    odd = Chunk(message_start_time=0, message_end_time=0, uncompressed_size=len(raw), uncompressed_crc=zlib.crc32(raw),
                compression="zstd", data=zstandard.ZstdCompressor().compress(raw))
    _built(tmp_path / "odd.mcap", [odd])
    with pytest.raises(RecordingError, match="holds a record of opcode 0x80"):
        read_recording(tmp_path / "odd.mcap")
    good = _chunk([_SCHEMA, _CHANNEL, _cycle(0)])                       # a loose message claiming 4 EiB
    _built(tmp_path / "long.mcap", [good, struct.pack("<BQ", 0x05, 1 << 62) + b"\0" * 30], summary=False)
    with pytest.raises(RecordingError, match="the Message record at byte \\d+ is cut short"):
        read_recording(tmp_path / "long.mcap")


@pytest.mark.parametrize("option", ["no_chunk_index", "unchunked", "no_repeated_channels"])
def test_well_formed_files_of_other_writers_read_whole(base, tmp_path, option):
    """Was (a second review of this session's reader): a file the mcap library writes without a chunk
    index in its summary, or without chunks, read as 0 cycles and exit 0 (the reader took only the
    indexed chunks); one written with no channel in its summary was "not an rtctrl recording" (a third
    review; before this session too). Now: the same cycles and metadata as the recorder's file."""
    from mcap.writer import IndexType

    opts = {"no_chunk_index": {"index_types": IndexType.ALL & ~IndexType.CHUNK}, "unchunked": {"use_chunking": False},
            "no_repeated_channels": {"repeat_channels": False, "repeat_schemas": False}}[option]
    with open(base, "rb") as f:
        reader = make_reader(f)
        header, summary = reader.get_header(), reader.get_summary()
        meta = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        msgs = [(ch.id, m) for _s, ch, m in reader.iter_messages(log_time_order=False)]
    if option == "no_repeated_channels":
        meta = []                                # its rtctrl channels alone make it an rtctrl recording
    path = tmp_path / f"{option}.mcap"
    with open(path, "wb") as out:
        w = Writer(out, chunk_size=1 << 14, compression=CompressionType.ZSTD, **opts)
        w.start(profile=header.profile, library=header.library)
        schemas = {sc.id: w.register_schema(sc.name, sc.encoding, sc.data) for sc in summary.schemas.values()}
        channels = {c.id: w.register_channel(c.topic, c.message_encoding, schemas[c.schema_id], c.metadata)
                    for c in summary.channels.values()}
        for name, values in meta:
            w.add_metadata(name, values)
        for cid, m in msgs:
            w.add_message(channels[cid], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()
    old, new = read_recording(base), read_recording(path)
    assert len(old.cycles) > 100 and new.cycles.tobytes() == old.cycles.tobytes()
    assert new.counts == old.counts and new.metadata == (old.metadata if meta else {})


def test_an_incomplete_chunk_index_loses_no_chunk(base, tmp_path):
    """Every other chunk index hidden (its opcode made unknown, the summary CRC made right again): the
    mcap library's seeking reader then reads half of the file, exit 0 (so did this reader before, a third
    review found). Now every checked chunk of the data section is read, the index only checked."""
    import zlib

    data = bytearray(base.read_bytes())
    start, footer = _footer(bytes(data))
    pos, hidden = start, 0
    while pos < footer:
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == 0x08:
            hidden += 1
            if hidden % 2:
                data[pos] = 0x80
        pos += 9 + length
    assert hidden > 3
    struct.pack_into("<I", data, footer + 9 + 16, zlib.crc32(bytes(data[start:footer + 9 + 16])))
    path = tmp_path / "partial.mcap"
    path.write_bytes(bytes(data))
    assert len(_summary(path).chunk_indexes) < hidden                  # the library's view: fewer chunks
    assert read_recording(path).cycles.tobytes() == read_recording(base).cycles.tobytes()


def test_chunks_announcing_more_than_256_times_the_file_are_refused(tmp_path):
    """Each chunk within its limits (32 MiB, 1024 to 1), together 1 GB from a 1 MB file: a third review's
    file of minimal messages took minutes to parse (counted, not decoded). The whole file's chunks may
    hold at most MAX_FILE_RATIO times its size (plus one chunk)."""
    from rtctrl.recording.reader import MAX_CHUNK_BYTES, MAX_FILE_RATIO

    from mcap.records import Schema

    zeros = _chunk([Schema(id=2, name="pad", encoding="", data=b"\0" * (80 << 10))])   # 80 kB in ~230 bytes
    n = 64
    while True:                                                  # enough of them to pass the file's budget
        _built(tmp_path / "many.mcap", [zeros] * n)
        if (tmp_path / "many.mcap").stat().st_size * MAX_FILE_RATIO + MAX_CHUNK_BYTES < n * zeros.uncompressed_size:
            break
        n *= 2
    _built(tmp_path / "fewer.mcap", [zeros] * 4)                # within it: read (no cycles in them)
    assert len(read_recording(tmp_path / "fewer.mcap").cycles) == 0
    with pytest.raises(RecordingError, match=f"more than {MAX_FILE_RATIO} times the file's size"):
        read_recording(tmp_path / "many.mcap")
