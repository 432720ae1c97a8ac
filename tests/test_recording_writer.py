"""MCAP recorder: message mapping, schemas, metadata, close-time statistics, chunk boundaries.

Every file is a real MCAP file read back with the mcap library itself
(``make_reader``), not with our reader, and validated with jsonschema against
the schema stored in the file.
"""
from __future__ import annotations

import json
import math
import shutil
import tempfile
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader
from recording_fixtures import CONFIG, DESIGN, record_file, synthetic_records

from rtctrl import config
from rtctrl.config import _build
from rtctrl.errors import ConfigError, RecordingError
from rtctrl.loop.stats import deadline_stats
from rtctrl.record import CYCLE_DTYPE
from rtctrl.recording import (CYCLE_SCHEMA, CYCLE_TOPIC, EVENTS_TOPIC, STATUS_TOPIC, Recorder, cycle_to_json,
                              encode_cycle, recording_path, records_from_json, recover)
from rtctrl.recording.schemas import CYCLE_FIELD_DOCS
from rtctrl.recording.settings import RecordingConfig


def _expected_message(rec: np.void) -> dict:
    """Field-by-field mapping through numpy indexing (independent of the codec's flat-dtype template)."""
    out = {}
    for name in CYCLE_DTYPE.names:
        v = rec[name]
        if np.ndim(v):
            out[name] = [None if isinstance(x, float) and not math.isfinite(x) else x for x in v.tolist()]
        else:
            x = v.item()
            out[name] = None if isinstance(x, float) and not math.isfinite(x) else x
    return out


def _normalised(doc: dict) -> dict:
    """What a JSON round trip makes of a dict (tuples -> lists)."""
    return json.loads(json.dumps(doc))


def _read_all(path):
    """(schemas by topic, channels by topic, [(topic, message, decoded)]) via the mcap library."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        items = [(ch.topic, msg, json.loads(msg.data))
                 for _s, ch, msg in reader.iter_messages(log_time_order=False)]
        metadata = {m.name: {k: json.loads(v) for k, v in m.metadata.items()} for m in reader.iter_metadata()}
    schemas = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
    channels = {ch.topic: ch for ch in summary.channels.values()}
    return summary, schemas, channels, items, metadata


# ----------------------------------------------------------------------------------------------- codec
def test_encoding_equals_fieldwise_mapping_and_round_trips():
    recs = synthetic_records(600, seed=1)
    assert np.isnan(recs["sqrt_j"]).any() and np.isinf(recs["u_a"]).any()
    for rec in recs:
        expected = _expected_message(rec)
        assert json.loads(encode_cycle(rec)) == expected
        assert cycle_to_json(rec) == expected
    back = records_from_json([cycle_to_json(r) for r in recs])
    for name in CYCLE_DTYPE.names:
        orig = recs[name]
        if orig.dtype.kind == "f":
            orig = np.where(np.isfinite(orig), orig, np.nan)  # non-finite is written as null -> NaN
            assert np.array_equal(back[name], orig, equal_nan=True), name
        else:
            assert np.array_equal(back[name], orig), name


def test_encoding_is_strict_json():
    rec = synthetic_records(400, seed=2)[200]  # holds the +inf torque part
    text = encode_cycle(rec).decode()
    json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))


def test_records_from_json_names_missing_field():
    msg = cycle_to_json(synthetic_records(1)[0])
    del msg["lateness"]
    with pytest.raises(RecordingError, match="lateness"):
        records_from_json([msg])


def _old(message: dict) -> dict:
    """A message as recordings made before the added fields (seq, command_age) wrote it."""
    from rtctrl.recording.codec import ADDED_FIELDS

    return {k: v for k, v in message.items() if k not in ADDED_FIELDS}


def test_the_decoder_in_blocks_equals_one_conversion_of_all_messages():
    """CycleDecoder converts block by block (here 7 messages, so 43 messages are 7 blocks, the last
    short): the same bytes as one records_from_json of all of them; an old recording's seq counts
    on across the blocks; every error names the message's index in the whole recording."""
    from rtctrl.recording.codec import CycleDecoder

    messages = [cycle_to_json(r) for r in synthetic_records(43, seed=4)]

    def decoded(msgs):
        decoder = CycleDecoder()
        decoder.BLOCK = 7
        for m in msgs:
            decoder.append(m)
        return decoder.array()

    assert decoded(messages).tobytes() == records_from_json(messages).tobytes()
    assert decoded([]).shape == (0,) and decoded([]).dtype == CYCLE_DTYPE
    old = [_old(m) for m in messages]
    back = decoded(old)
    assert back.tobytes() == records_from_json(old).tobytes()
    assert back["seq"].tolist() == list(range(43)) and (back["command_age"] == 0).all()
    broken = [dict(m) for m in messages]
    del broken[30]["lateness"]                                      # in the fifth block
    with pytest.raises(RecordingError, match="cycle message 30 has no field 'lateness'"):
        decoded(broken)
    broken = [dict(m) for m in messages]
    broken[22]["u"] = [1.0, 2.0]
    with pytest.raises(RecordingError, match="cycle message 22: field 'u'"):
        decoded(broken)
    with pytest.raises(RecordingError, match="cycle message 15 is not a JSON object"):
        decoded(messages[:15] + [None] + messages[16:])
    # an added field that the first block lacks and a later one has: a mixed file, refused as one
    # conversion refuses it (there: the first message lacks it)
    with pytest.raises(RecordingError, match="cycle message 9 has the field 'seq' that the messages before it lack"):
        decoded(old[:9] + messages[9:])
    with pytest.raises(RecordingError, match="has no field 'seq'"):
        records_from_json(old[:9] + messages[9:])
    with pytest.raises(RecordingError, match="cycle message 9 has no field 'seq'"):   # the other way round
        decoded(messages[:9] + old[9:])


def test_a_recording_of_several_decoder_blocks_reads_whole():
    """A real file of 2.5 blocks of cycles (and events between them) reads back every cycle, in order,
    with its log time."""
    from rtctrl.recording import read_recording
    from rtctrl.recording.codec import CycleDecoder

    n = CycleDecoder.BLOCK * 5 // 2
    recs = synthetic_records(n, seed=5)
    events = tuple((float(recs["t_deadline"][i]), "note", f"event {i}", None) for i in (10, n // 2, n - 10))
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "rec.mcap"
        record_file(path, recs, events=events)
        rec = read_recording(path)
    assert len(rec.cycles) == n and len(rec.cycle_log_time) == n and len(rec.events) >= 3
    assert rec.cycles.tobytes() == records_from_json([cycle_to_json(r) for r in recs]).tobytes()
    assert (np.diff(rec.cycle_log_time) >= 0).all()


def test_reading_reports_its_progress_up_to_the_summary_count():
    """read_recording's progress: every PROGRESS_EVERY messages and at the end, out of the summary's
    message count; the last call is every message."""
    from rtctrl.recording import read_recording
    from rtctrl.recording.reader import PROGRESS_EVERY

    recs = synthetic_records(PROGRESS_EVERY * 2 + 100, seed=6)
    calls = []
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "rec.mcap"
        record_file(path, recs, status=({"t": float(recs["t_deadline"][5]), "state": "run"},))
        rec = read_recording(path, progress=lambda n, total: calls.append((n, total)))
        with open(path, "rb") as f:
            total = make_reader(f).get_summary().statistics.message_count
    assert total == sum(rec.counts.values()) > len(recs)
    assert calls == [(PROGRESS_EVERY, total), (2 * PROGRESS_EVERY, total), (total, total)]


def test_cycle_schema_covers_dtype_and_rejects_bad_messages():
    assert list(CYCLE_SCHEMA["properties"]) == list(CYCLE_DTYPE.names)
    assert set(CYCLE_FIELD_DOCS) == set(CYCLE_DTYPE.names)
    validator = jsonschema.Draft202012Validator(CYCLE_SCHEMA)
    good = cycle_to_json(synthetic_records(1)[0])
    validator.validate(good)
    for bad in ({**good, "y": [0.0]}, {**good, "extra": 1}, {**good, "missed": 1},
                {**good, "drive_status": [70000, 0, 0, 0]}, {**good, "solver_status": 99},
                {k: v for k, v in good.items() if k != "cycle"}):
        assert not validator.is_valid(bad), bad


# ----------------------------------------------------------------------------------------------- writer
EVENTS = ((100.5, "state", "drives active", None), (101.25, "fault", "drive 2 overcurrent", {"drive": 2, "x": 1.5}))
STATUS = ({"t": 101.0, "state": "running", "cycle": 500, "counters": {"records": 500}, "u": [0.1, None, 0.0, 1.0],
           "tracking_rms": None, "extra_key": "kept"},
          {"t": 102.0, "state": "running", "cycle": 1000, "drive_state": [2, 2, 2, 2], "safety": "ok"})


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    recs = synthetic_records(3000, seed=4)
    run_stats = {"dropped": 0, "note": "from the test"}
    record_file(path, recs, events=EVENTS, status=STATUS, run_stats=run_stats)
    return path, recs, run_stats


def test_one_valid_cycle_message_per_written_record(recorded):
    path, recs, _ = recorded
    summary, schemas, channels, items, _ = _read_all(path)
    cycle_ch = channels[CYCLE_TOPIC]
    assert cycle_ch.message_encoding == "json" and schemas[CYCLE_TOPIC].encoding == "jsonschema"
    assert summary.statistics.channel_message_counts[cycle_ch.id] == len(recs)
    cycles = [(msg, d) for topic, msg, d in items if topic == CYCLE_TOPIC]
    indices = np.array([d["cycle"] for _, d in cycles])
    assert np.array_equal(indices, recs["cycle"])
    assert np.array_equal(np.diff(indices), 1 + recs["skipped"][1:])  # gaps only where deadlines were skipped
    validators = {t: jsonschema.Draft202012Validator(json.loads(s.data)) for t, s in schemas.items()}
    for topic, _msg, d in items:
        validators[topic].validate(d)
    # log_time = loop time + offset (ns), publish order = cycle order
    log = np.array([m.log_time for m, _ in cycles], dtype=np.int64)
    expected = int(round(1.7e9 * 1e9)) + np.round(recs["t_deadline"] * 1e9).astype(np.int64)
    assert np.array_equal(log, expected)
    assert [m.sequence for m, _ in cycles] == list(recs["cycle"])


def test_consecutive_indices_without_skips(tmp_path):
    recs = synthetic_records(800, seed=5, skips=False)
    record_file(tmp_path / "c.mcap", recs)
    _, _, _, items, _ = _read_all(tmp_path / "c.mcap")
    assert [d["cycle"] for t, _, d in items if t == CYCLE_TOPIC] == list(range(800))


def test_status_schema_rejects_mistyped_known_keys():
    from rtctrl.recording.schemas import STATUS_SCHEMA

    v = jsonschema.Draft202012Validator(STATUS_SCHEMA)
    assert all(v.is_valid(s) for s in STATUS)
    for bad in ({"state": "running"}, {"t": "now"}, {"t": 1.0, "cycle": 1.5}, {"t": 1.0, "u": "x"}):
        assert not v.is_valid(bad), bad


def test_events_and_status_recorded(recorded):
    path, _, _ = recorded
    _, _, _, items, _ = _read_all(path)
    events = [d for t, _, d in items if t == EVENTS_TOPIC]
    status = [d for t, _, d in items if t == STATUS_TOPIC]
    assert events == [{"t": t, "kind": k, "text": x, "data": data} for t, k, x, data in EVENTS]
    assert status == list(STATUS)


def test_metadata_and_close_time_statistics(recorded):
    path, recs, run_stats = recorded
    _, _, _, items, meta = _read_all(path)
    assert meta["rtctrl.config"] == CONFIG
    assert meta["rtctrl.design"]["K_x"] == DESIGN["K_x"].tolist() and meta["rtctrl.design"]["gamma"] == 1.23
    host = meta["rtctrl.host"]
    assert {"kernel", "python", "rt"} <= set(host) and "can_sched_fifo" in host["rt"]
    assert meta["rtctrl.run"] == {"test": True}
    from_messages = records_from_json([d for t, _, d in items if t == CYCLE_TOPIC])
    bins = dict(bin_width=CONFIG["loop"]["hist_bin"], hist_max=CONFIG["loop"]["hist_max"])
    recomputed = deadline_stats(from_messages, **bins)
    assert meta["rtctrl.deadline_stats"] == _normalised(recomputed)
    # and against the records that never went through JSON
    assert meta["rtctrl.deadline_stats"] == _normalised(deadline_stats(recs, **bins))
    assert recomputed["misses"] == int(recs["missed"].sum()) > 0
    assert recomputed["skipped"] == int(recs["skipped"].sum()) > 0
    s = meta["rtctrl.summary"]
    assert (s["cycles"], s["events"], s["status"], s["lost_cycles"]) == (len(recs), len(EVENTS), len(STATUS), 0)
    assert (s["first_cycle"], s["last_cycle"]) == (int(recs["cycle"][0]), int(recs["cycle"][-1]))
    assert s["run"] == run_stats


def test_lost_records_are_counted(tmp_path):
    recs = synthetic_records(1000, seed=6)
    keep = np.ones(len(recs), bool)
    dropped = [100, 101, 102, 500]
    recs["skipped"][dropped[0]] = 2  # a dropped record that had skipped deadlines itself
    recs["cycle"] = np.cumsum(1 + recs["skipped"]) - 1
    keep[dropped] = False  # as if the ring had dropped them
    record_file(tmp_path / "l.mcap", recs[keep])
    _, _, _, _, meta = _read_all(tmp_path / "l.mcap")
    # missing deadline indices not explained by the received records' skipped counts
    received = set(recs["cycle"][keep])
    explained = {c - j for c, s in zip(recs["cycle"][keep], recs["skipped"][keep]) for j in range(1, s + 1)}
    missing = set(range(int(recs["cycle"][-1]) + 1)) - received - explained
    assert meta["rtctrl.summary"]["lost_cycles"] == len(missing) == 4 + 2
    assert meta["rtctrl.summary"]["cycles"] == 996


def test_chunks_span_at_most_chunk_time_of_loop_time(tmp_path):
    recs = synthetic_records(3000, seed=7)  # 6 s at 500 Hz
    settings = RecordingConfig(chunk_time=0.25)
    rec = record_file(tmp_path / "t.mcap", recs, settings=settings)
    summary, *_ = _read_all(tmp_path / "t.mcap")
    spans = [(c.message_end_time - c.message_start_time) * 1e-9 for c in summary.chunk_indexes]
    # a chunk closes on the message that makes it span >= chunk_time: at most one step (1 + skipped periods) more
    step = float(np.max(np.diff(recs["t_deadline"])))
    assert max(spans) <= 0.25 + step + 1e-9
    duration = recs["t_deadline"][-1] - recs["t_deadline"][0]
    assert len(spans) == rec.chunks >= duration / (0.25 + step)
    assert all(c.compression == "zstd" for c in summary.chunk_indexes)


def test_chunks_closed_by_size(tmp_path):
    recs = synthetic_records(400, seed=8)
    record_file(tmp_path / "s.mcap", recs, settings=RecordingConfig(chunk_size=8192, compression="none"))
    summary, *_ = _read_all(tmp_path / "s.mcap")
    assert len(summary.chunk_indexes) > 10
    # a chunk closes on the message that reaches the limit: at most one message record (31 B + JSON) over
    one = 31 + max(len(encode_cycle(r)) for r in recs)
    assert all(c.uncompressed_size < 8192 + one for c in summary.chunk_indexes)
    assert all(c.compression == "" for c in summary.chunk_indexes)


class FakeWall:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _on_disk_cycles(path, tmp_path) -> list[int]:
    """Cycle indices readable from the bytes on disk right now (what a SIGKILL would leave)."""
    snap = tmp_path / "snap.mcap"
    shutil.copyfile(path, snap)
    out = tmp_path / "snap.recovered.mcap"
    recover(snap, out, replace=True)
    _, _, _, items, _ = _read_all(out)
    return [d["cycle"] for t, _, d in items if t == CYCLE_TOPIC]


def test_chunks_closed_by_wall_clock_and_poll(tmp_path):
    wall = FakeWall()
    path = tmp_path / "w.mcap"
    # loop time barely advances (1 us per record): only the writer's wall clock can close chunks
    recs = synthetic_records(40, period=1e-6, seed=9, skips=False)
    r = Recorder(path, config_doc=CONFIG, settings=RecordingConfig(chunk_time=0.5), wall_clock=wall)
    for rec in recs[:12]:  # record i written at wall time i/8 s
        r.write_cycle(rec)
        wall.t += 0.125
    # chunks close on the record that makes them 0.5 s old: 0..4 (0 -> 0.5 s), 5..9 (0.625 -> 1.125 s)
    assert _on_disk_cycles(path, tmp_path) == list(range(10))
    for rec in recs[12:15]:  # no wall time passes: chunk 10..14 opened at 1.25 s stays open
        r.write_cycle(rec)
    r.poll()
    assert _on_disk_cycles(path, tmp_path) == list(range(10))
    wall.t = 1.75
    r.poll()  # now 0.5 s old: closed without a new message
    assert _on_disk_cycles(path, tmp_path) == list(range(15))
    r.write_cycle(recs[15])
    r.poll()  # a young chunk stays open
    assert _on_disk_cycles(path, tmp_path) == list(range(15))
    r.close()
    _, _, _, items, _ = _read_all(path)
    assert [d["cycle"] for t, _, d in items if t == CYCLE_TOPIC] == list(range(16))


def test_writer_errors(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(RecordingError, match="cannot create recording"):
        Recorder(blocker / "r.mcap", config_doc={})
    r = Recorder(tmp_path / "e.mcap", config_doc={})
    with pytest.raises(RecordingError, match="numeric 't'"):
        r.write_status({"state": "running"})
    with pytest.raises(RecordingError, match="event data"):
        r.write_event(1.0, "fault", "x", data=[1, 2])
    with pytest.raises(RecordingError, match="event kind"):
        r.write_event(1.0, "", "x")
    r.close()
    r.close()  # idempotent
    with pytest.raises(RecordingError, match="'gains'"):
        Recorder(tmp_path / "m.mcap", config_doc={}, design={"gains": object()})
    with pytest.raises(RecordingError, match="closed"):
        r.write_cycle(synthetic_records(1)[0])


def test_recorder_takes_its_section_the_histogram_and_the_config_doc(tmp_path):
    """What the sidecar passes: the recording section, loop.hist_bin / hist_max and the resolved config."""
    cfg = config.load(None, ["loop.hist_bin=0.00002", "loop.hist_max=0.004", "recording.chunk_time=0.25"])
    r = Recorder(tmp_path / "f.mcap", config_doc=cfg.to_dict(), run_info={"cmd": "test"}, settings=cfg.recording,
                 hist_bin=cfg.loop.hist_bin, hist_max=cfg.loop.hist_max)
    r.write_cycle(synthetic_records(1)[0])
    r.close()
    _, _, _, _, meta = _read_all(tmp_path / "f.mcap")
    assert meta["rtctrl.config"] == _normalised(cfg.to_dict())
    assert meta["rtctrl.recording"]["hist_bin"] == cfg.loop.hist_bin
    assert meta["rtctrl.recording"]["chunk_time"] == cfg.recording.chunk_time
    assert len(meta["rtctrl.deadline_stats"]["histogram"]["counts"]) == round(cfg.loop.hist_max / cfg.loop.hist_bin)


def test_recording_path(tmp_path):
    settings = RecordingConfig(folder=str(tmp_path / "recs"), file_pattern="run-%Y%m%d.mcap")
    assert recording_path(settings, "given.mcap").name == "given.mcap"
    now = 1.8e9
    first = recording_path(settings, now=now)
    assert first.parent == tmp_path / "recs" and first.name.startswith("run-") and first.suffix == ".mcap"
    Recorder(first, config_doc={}).close()  # creates the folder
    second = recording_path(settings, now=now)
    assert second != first and second.name == first.name[:-5] + "-1.mcap"


def test_recording_config_validation():
    _build(RecordingConfig, {"chunk_time": 1.0, "compression": "none"}, "recording")
    for data, key in (({"file_pattern": "x.txt"}, "recording.file_pattern"),
                      ({"file_pattern": "a/b.mcap"}, "recording.file_pattern"),
                      ({"chunk_time": 1.5}, "recording.chunk_time"),
                      ({"compression": "lz4"}, "recording.compression"),
                      ({"folder": ""}, "recording.folder")):
        with pytest.raises(ConfigError) as err:
            _build(RecordingConfig, data, "recording")
        assert err.value.key == key
