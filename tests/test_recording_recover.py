"""Recovery of truncated recordings: torn at every kind of offset, and a writer really SIGKILLed at 500 Hz.

The expected content comes from the intact file read with the mcap library
(its chunk index and chunk records), not from our scanner.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk
from recording_fixtures import CONFIG, record_file, synthetic_records

from rtctrl.errors import RecordingError
from rtctrl.loop.stats import deadline_stats
from rtctrl.recording import CYCLE_TOPIC, read_recording, records_from_json, recover
from rtctrl.recording.settings import RecordingConfig

REPO = Path(__file__).resolve().parents[1]


def _messages(path: Path) -> tuple[list[tuple[str, bytes]], dict, object]:
    """[(topic, data)] in file order, metadata, summary — all through the mcap library."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        msgs = [(ch.topic, m.data) for _s, ch, m in reader.iter_messages(log_time_order=False)]
        meta = {m.name: {k: json.loads(v) for k, v in m.metadata.items()} for m in reader.iter_metadata()}
    return msgs, meta, summary


def _chunk_table(path: Path) -> list[tuple[int, int]]:
    """(end offset, messages) of every chunk of an intact file, from its chunk index."""
    rows = []
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        for ci in summary.chunk_indexes:
            f.seek(ci.chunk_start_offset + 9)
            chunk = Chunk.read(ReadDataStream(f))
            n = sum(isinstance(r, Message) for r in breakup_chunk(chunk))
            rows.append((ci.chunk_start_offset + ci.chunk_length, n))
    return rows


def _check_valid(out: Path, every: int = 1) -> tuple[list[tuple[str, bytes]], dict]:
    """Complete file whose message count matches its statistics; messages (every n-th and the last 20)
    validate against the schemas stored in the file."""
    msgs, meta, summary = _messages(out)
    assert summary is not None and summary.statistics.message_count == len(msgs)
    validators = {ch.topic: jsonschema.Draft202012Validator(json.loads(summary.schemas[ch.schema_id].data))
                  for ch in summary.channels.values()}
    for topic, data in msgs[::every] + msgs[-20:]:
        validators[topic].validate(json.loads(data))
    return msgs, meta


@pytest.fixture(scope="module")
def intact(tmp_path_factory):
    path = tmp_path_factory.mktemp("intact") / "run.mcap"
    recs = synthetic_records(2000, seed=11)
    events = tuple((100.0 + 0.4 * i, "state", f"event {i}", {"i": i}) for i in range(8))
    status = tuple({"t": 100.0 + i, "state": "running"} for i in range(4))
    record_file(path, recs, events=events, status=status, settings=RecordingConfig(chunk_time=0.1))
    return path, recs


def test_truncated_anywhere_recovers_every_complete_chunk(intact, tmp_path):
    path, _ = intact
    data = path.read_bytes()
    originals, orig_meta, _ = _messages(path)
    chunks = _chunk_table(path)
    assert len(chunks) >= 30
    rng = np.random.default_rng(0)
    ends = [e for e, _ in chunks]
    offsets = sorted({*(e + d for e in ends[::8] for d in (-1, 0, 1, 9)), *rng.integers(200, len(data), 10).tolist(),
                      len(data) - 1})
    for off in offsets:
        cut = tmp_path / "cut.mcap"
        cut.write_bytes(data[:off])
        out = tmp_path / "cut.recovered.mcap"
        report = recover(cut, out, replace=True)
        msgs, meta = _check_valid(out, every=50)
        expected = sum(n for e, n in chunks if e <= off)
        assert len(msgs) == expected == report.total_messages, off
        assert msgs == originals[:expected]  # byte-identical prefix, in order
        assert meta["rtctrl.config"] == CONFIG
        cycles = records_from_json([json.loads(d) for t, d in msgs if t == CYCLE_TOPIC])
        if len(cycles):
            assert report.last_cycle == int(cycles["cycle"][-1])
        if report.complete:  # cut after the data section: the close-time statistics survived
            assert meta["rtctrl.deadline_stats"] == orig_meta["rtctrl.deadline_stats"]
            assert not report.stats_recomputed
        else:
            assert report.stats_recomputed and report.stopped.startswith(("torn", "end of file"))
            assert meta["rtctrl.deadline_stats"] == json.loads(json.dumps(deadline_stats(cycles)))
        assert meta["rtctrl.recovery"]["bytes_total"] == off


def test_corrupt_chunk_is_left_out(intact, tmp_path):
    path, _ = intact
    data = bytearray(path.read_bytes())
    chunks = _chunk_table(path)
    originals = _messages(path)[0]
    with open(path, "rb") as f:
        start = make_reader(f).get_summary().chunk_indexes[10].chunk_start_offset
    data[start + 120] ^= 0xFF  # inside chunk 10's compressed data
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    report = recover(bad, tmp_path / "bad.rec.mcap")
    msgs, _ = _check_valid(tmp_path / "bad.rec.mcap", every=50)
    before = sum(n for _, n in chunks[:10])
    lost = chunks[10][1]
    assert report.complete and len(report.skipped_chunks) == 1 and str(start) in report.skipped_chunks[0]
    assert msgs == originals[:before] + originals[before + lost:]
    assert report.chunks == len(chunks) - 1 and "1 corrupt chunks left out" in report.line()


def test_recover_intact_file_keeps_everything(intact, tmp_path):
    path, recs = intact
    calls: list[tuple[int, int]] = []
    report = recover(path, tmp_path / "all.mcap", progress=lambda done, total: calls.append((done, total)))
    assert report.complete and report.last_cycle == int(recs["cycle"][-1])
    size = path.stat().st_size                  # progress: after every chunk, in bytes of the source
    assert len(calls) == report.chunks > 1 and {t for _, t in calls} == {size}
    assert all(a < b for (a, _), (b, _) in zip(calls, calls[1:])) and calls[-1][0] <= size
    msgs, _ = _check_valid(tmp_path / "all.mcap")
    assert msgs == _messages(path)[0]


# --------------------------------------------------------------------------- SIGKILL of a real writer
CHILD = r"""
import sys, time
import numpy as np
from rtctrl.record import new_records
from rtctrl.recording import Recorder
from rtctrl.recording.settings import RecordingConfig

path, progress = sys.argv[1], sys.argv[2]
T = 0.002
done = np.memmap(progress, dtype=np.int64, mode="r+", shape=(1,))
rec = new_records(1)[0]
r = Recorder(path, config_doc={"loop": {"period": T}}, settings=RecordingConfig(chunk_time=0.5), run_info={"child": 1})
t0 = time.monotonic()
k = 0
while True:
    deadline = t0 + k * T
    now = time.monotonic()
    if deadline > now:
        time.sleep(deadline - now)
    wake = time.monotonic()
    rec["cycle"] = k
    rec["t_deadline"] = deadline
    rec["t_wake"] = wake
    rec["lateness"] = wake - deadline
    rec["y"] = (0.01 * np.sin(k * T), 0.02)
    rec["r"] = (0.01 * np.sin(k * T), 0.0201)
    rec["u"] = (k % 7, 1.0, -1.0, 0.5)
    rec["d_total"] = time.monotonic() - wake
    r.write_cycle(rec)
    if k % 100 == 0:
        r.write_event(deadline, "tick", f"cycle {k}", {"k": k})
    if k % 500 == 0:
        r.write_status({"t": deadline, "cycles": k})
    done[0] = k  # this cycle has been handed to the recorder
    k += 1
"""


def test_sigkill_mid_run_loses_at_most_the_last_chunk(tmp_path):
    path = tmp_path / "killed.mcap"
    progress = tmp_path / "progress"
    np.full(1, -1, dtype=np.int64).tofile(progress)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path), str(progress)], cwd=REPO, env=env,
                             stderr=subprocess.PIPE)
    done = np.memmap(progress, dtype=np.int64, mode="r", shape=(1,))
    try:
        give_up = time.monotonic() + 60
        while done[0] < 1400:  # ~2.8 s of cycles at 500 Hz
            assert child.poll() is None, child.stderr.read().decode()
            assert time.monotonic() < give_up, "writer child made no progress"
            time.sleep(0.05)
        child.send_signal(signal.SIGKILL)
    finally:
        child.wait(timeout=10)
        child.stderr.close()
    assert child.returncode == -signal.SIGKILL
    last_written = int(done[0])
    with pytest.raises(RecordingError, match="truncated"):
        read_recording(path)
    report = recover(path)
    out = tmp_path / "killed.recovered.mcap"
    assert Path(report.out) == out and not report.complete
    msgs, meta = _check_valid(out)
    cycles = records_from_json([json.loads(d) for t, d in msgs if t == CYCLE_TOPIC])
    kept = cycles["cycle"]
    assert np.array_equal(kept, np.arange(len(kept)))  # every cycle up to the last kept one, none twice
    assert report.last_cycle == kept[-1]
    # Lost: at most the open chunk (< chunk_time = 0.5 s of loop time) plus the one cycle the kill may have
    # interrupted between write_cycle and the progress update; the requirement is <= 1 s.
    lost = last_written - int(kept[-1])
    assert lost <= 1.0 / 0.002
    assert lost <= 0.5 / 0.002 + 2
    assert meta["rtctrl.run"] == {"child": 1}
    assert meta["rtctrl.deadline_stats"] == json.loads(json.dumps(deadline_stats(cycles)))
    # the recovered file reads back with our reader too
    assert len(read_recording(out).cycles) == len(kept)


# --------------------------------------------------------------------------- bad files
def test_bad_files_give_one_line_errors(tmp_path, intact):
    text = tmp_path / "notes.mcap"
    text.write_text("this is not an MCAP file\n" * 10)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    magic_only = tmp_path / "magic.mcap"
    magic_only.write_bytes(intact[0].read_bytes()[:8])
    cases = [(tmp_path / "missing.mcap", "no such file"), (text, "not an MCAP file"), (empty, "not an MCAP file")]
    for path, msg in cases:
        for fn in (read_recording, recover):
            with pytest.raises(RecordingError, match=msg) as err:
                fn(path)
            assert str(path) in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(RecordingError, match="nothing recoverable"):
        recover(magic_only, tmp_path / "m.out.mcap")
    with pytest.raises(RecordingError, match="must differ"):
        recover(intact[0], intact[0])


def test_a_recording_made_before_the_timing_fields_still_reads():
    """Cycle messages without ``seq`` / ``command_age`` (recorded before those fields existed)."""
    from rtctrl.record import new_records
    from rtctrl.recording.codec import ADDED_FIELDS, cycle_to_json

    recs = new_records(5)
    recs["cycle"] = [0, 1, 3, 4, 5]
    old = [{k: v for k, v in cycle_to_json(r).items() if k not in ADDED_FIELDS} for r in recs]
    back = records_from_json(old)
    assert back["seq"].tolist() == [0, 1, 2, 3, 4] and (back["command_age"] == 0).all()
    assert back["cycle"].tolist() == [0, 1, 3, 4, 5]
    with pytest.raises(RecordingError, match="has no field 'seq'"):    # a mixed file is damage, not age
        records_from_json([cycle_to_json(recs[0]), old[1]])
