"""Recordings an unattended daemon can live with (issue 13, item 3) and the Foxglove-native channels
(item 5): rotation by size and duration into complete files, retention, the state-directory default
folder, the robot scene and the Log channel. Real MCAP files read back with the mcap library, the
protobuf messages decoded with the schema the file carries (tests/protobuf_decode.py), `rtctrl stats`
through the real command line, a real sidecar process."""
from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from protobuf_decode import Decoder
from recording_fixtures import CONFIG, DESIGN, synthetic_records

from rtctrl.cli import main
from rtctrl.errors import ConfigError
from rtctrl.loop.stats import deadline_stats
from rtctrl.model.kinematics import Kinematics
from rtctrl.model.trajectory import Reference
from rtctrl.recording import Recorder, read_recording, recording_path, recover
from rtctrl.recording.rotation import (apply_retention, family_regex, resolve_folder, segment_path,
                                       state_directory)
from rtctrl.recording.schemas import CYCLE_TOPIC, EVENTS_TOPIC, LOG_TOPIC, SCENE_TOPIC, TF_TOPIC
from rtctrl.recording.settings import RecordingConfig
from rtctrl.telemetry.scene import SceneFeed, SceneGeometry

KIN = Kinematics()
GEOMETRY = SceneGeometry(KIN, Reference().path_points(), KIN.params.workspace_half)
BINS = dict(bin_width=CONFIG["loop"]["hist_bin"], hist_max=CONFIG["loop"]["hist_max"])
#: foxglove.LogLevel numbers of the schema (log.proto): UNKNOWN 0, DEBUG 1, INFO 2, WARNING 3, ERROR 4, FATAL 5
INFO, WARNING, ERROR = 2, 3, 4
CERT = {"holds": True, "period": 0.002, "lateness_p999": 4e-5}


def robot_records(n: int, seed: int = 0, **kw) -> np.ndarray:
    """:func:`synthetic_records` whose encoder angles are the model's IK of the measured position y."""
    recs = synthetic_records(n, seed=seed, **kw)
    recs["theta"] = KIN.ik(recs["y"])
    return recs


def write(path: Path, recs: np.ndarray, settings: RecordingConfig, *, events=(), scene: bool = False,
          close: bool = True) -> Recorder:
    """Like recording_fixtures.record_file, with the Log channel and (optionally) the scene feed."""
    rec = Recorder(path, config_doc=CONFIG, design=DESIGN, run_info={"test": True}, settings=settings,
                   time_offset=1.7e9, hist_bin=BINS["bin_width"], hist_max=BINS["hist_max"], foxglove_log=True,
                   scene=SceneFeed(GEOMETRY, settings.scene_rate) if scene else None)
    ev = sorted(events, key=lambda e: e[0])
    for r in recs:
        while ev and ev[0][0] <= r["t_deadline"]:
            rec.write_event(*ev.pop(0))
        rec.write_cycle(r)
    if close:
        rec.close({"note": "end of run"})
    return rec


def read_all(path: Path):
    """(summary, [(topic, schema, log_time, data)], metadata) through the mcap library."""
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        msgs = [(ch.topic, s, m.log_time, m.data) for s, ch, m in reader.iter_messages(log_time_order=False)]
        meta = {m.name: {k: json.loads(v) for k, v in m.metadata.items()} for m in reader.iter_metadata()}
    return summary, msgs, meta


def stats_of(path: Path, capsys) -> dict:
    assert main(["stats", str(path), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def check_files_stand_alone(files: list[Path], recs: np.ndarray, capsys) -> None:
    """Every file complete and readable alone (`rtctrl stats`: close-time statistics identical to the
    recomputed ones), the start metadata in each, the files chained, together exactly the run's cycles."""
    parts = []
    for i, path in enumerate(files):
        rec = read_recording(path)                   # complete: footer, summary, CRCs
        out = stats_of(path, capsys)
        assert out["stored"] == out["deadline"] == json.loads(json.dumps(deadline_stats(rec.cycles, **BINS)))
        assert out["segment"] == i and out["certificate"] == rec.metadata.get("rtctrl.certificate")
        meta = rec.metadata
        assert {"rtctrl.config", "rtctrl.design", "rtctrl.host", "rtctrl.run", "rtctrl.recording",
                "rtctrl.deadline_stats", "rtctrl.summary"} <= set(meta)
        assert meta["rtctrl.config"] == json.loads(json.dumps(CONFIG)) and meta["rtctrl.design"]["gamma"] == 1.23
        r, s = meta["rtctrl.recording"], meta["rtctrl.summary"]
        assert r["segment"] == s["segment"] == i
        assert r["previous"] == (None if i == 0 else files[i - 1].name)
        assert s["next"] == (None if i == len(files) - 1 else files[i + 1].name)
        assert s["cycles"] == len(rec.cycles) and s["run"] == (None if i < len(files) - 1 else {"note": "end of run"})
        parts.append(rec.cycles["cycle"])
    assert np.array_equal(np.concatenate(parts), recs["cycle"])      # nothing lost, nothing twice


# ---------------------------------------------------------------------------- rotation
def test_rotation_by_duration_gives_complete_files_each_readable_alone(tmp_path, capsys):
    recs = robot_records(4000, seed=1)                      # 8 s of loop time (plus skips) at 2 ms
    span = float(recs["t_deadline"][-1] - recs["t_deadline"][0])
    settings = RecordingConfig(rotate_seconds=2.0, rotate_bytes=0)
    r = write(tmp_path / "run.mcap", recs, settings,
              events=((100.01, "certificate", "holds 2 ms: work p99 500 us", CERT),))
    files = [tmp_path / "run.mcap"] + [tmp_path / f"run_{i:06d}.mcap" for i in range(1, int(span // 2.0) + 1)]
    assert r.files == files and sorted(p.name for p in tmp_path.iterdir()) == [p.name for p in files]
    check_files_stand_alone(files, recs, capsys)
    for path in files:
        rec = read_recording(path)
        t = rec.cycles["t_deadline"]
        assert t[-1] - t[0] < 2.0                          # each file spans less than rotate_seconds
        assert rec.metadata["rtctrl.certificate"] == {"t": 100.01, "verdict": "holds 2 ms: work p99 500 us",
                                                      "data": CERT}
        assert rec.metadata["rtctrl.summary"]["rotated"] == ("duration" if path != files[-1] else None)


def test_rotation_by_size_bounds_every_file(tmp_path, capsys):
    recs = robot_records(6000, seed=2)
    settings = RecordingConfig(rotate_bytes=65536, rotate_seconds=0, chunk_time=0.1)
    r = write(tmp_path / "big.mcap", recs, settings, scene=True)
    files = r.files
    assert len(files) >= 4 and [p.name for p in files[1:3]] == ["big_000001.mcap", "big_000002.mcap"]
    check_files_stand_alone(files, recs, capsys)
    for path in files:
        summary, msgs, meta = read_all(path)
        assert {SCENE_TOPIC, TF_TOPIC, LOG_TOPIC, CYCLE_TOPIC} <= {c.topic for c in summary.channels.values()}
        assert summary.statistics.message_count == len(msgs)
        # the file ends at the first chunk boundary at or past the limit (a chunk and its message indexes);
        # after it only the scene messages of the cycle that closed that chunk (same log time), then the
        # summary section
        chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        ends = [c.chunk_start_offset + c.chunk_length + c.message_index_length for c in chunks]
        crossed = [i for i, e in enumerate(ends) if e >= 65536]
        if path != files[-1]:
            assert meta["rtctrl.summary"]["rotated"] == "size" and crossed
        if crossed:
            last = chunks[crossed[0]].message_end_time
            assert all(c.message_start_time == c.message_end_time == last for c in chunks[crossed[0] + 1:])


def test_rotated_files_recover_and_plot(tmp_path, capsys):
    """The new channels do not disturb `rtctrl recover` and `rtctrl plot`: a killed writer's file (no
    footer) recovers with its protobuf channels, and the recovered file plots."""
    recs = robot_records(1500, seed=3)
    r = write(tmp_path / "k.mcap", recs, RecordingConfig(chunk_time=0.1, rotate_seconds=0, rotate_bytes=0),
              scene=True, events=((100.5, "stall", "loop stalled 12 ms", {"ms": 12}),), close=False)
    r.flush()
    r.abort()                                               # killed: no footer
    out = tmp_path / "k-recovered.mcap"
    report = recover(tmp_path / "k.mcap", out)
    summary, msgs, _ = read_all(out)
    topics = {t for t, *_ in msgs}
    assert {SCENE_TOPIC, TF_TOPIC, LOG_TOPIC, CYCLE_TOPIC, EVENTS_TOPIC} <= topics
    assert report.messages[CYCLE_TOPIC] == len(recs) == len(read_recording(out).cycles)
    assert main(["plot", str(out), "--out", str(tmp_path / "k.png")]) == 0
    assert (tmp_path / "k.png").stat().st_size > 0
    capsys.readouterr()


# ---------------------------------------------------------------------------- retention
def _touch(path: Path, size: int, mtime: float) -> Path:
    path.write_bytes(b"\0" * size)
    os.utime(path, (mtime, mtime))
    return path


def test_retention_deletes_the_oldest_and_never_the_file_being_written(tmp_path):
    folder = tmp_path / "recs"
    folder.mkdir()
    settings = RecordingConfig(folder=str(folder), keep_files=4, keep_bytes=0)
    old = [_touch(folder / f"rtctrl-2026010{d}-120000.mcap", 1000, 1.7e9 + d * 86400) for d in range(1, 7)]
    foreign = [_touch(folder / "notes.mcap", 10, 1.0), _touch(folder / "rtctrl-20260101-120000.txt", 10, 1.0),
               _touch(folder / "rtctrl-20260101-120000.mcap.recovered", 10, 1.0)]
    first = recording_path(settings, now=1.8e9)
    recs = robot_records(2500, seed=4)                      # 5 s: rotates into 3 files
    r = write(first, recs, RecordingConfig(**{**settings.__dict__, "rotate_seconds": 2.0}))
    assert len(r.files) == 3
    # keep_files counts the new file: 7 -> 4 at the first start, then one old file per rotation
    assert sorted(p.name for p in folder.iterdir()) == sorted([p.name for p in foreign + old[5:] + r.files])
    deleted = [[Path(d["file"]).name for d in read_recording(p).metadata["rtctrl.summary"]["retention"]["deleted"]]
               for p in r.files]
    assert deleted == [[p.name for p in old[:3]], [old[3].name], [old[4].name]]       # oldest first
    # the deletions are events of the file that started then (and its Log messages)
    for path, names in zip(r.files, deleted):
        (note,) = [e for e in read_recording(path).events if e["kind"] == "recording"]
        assert note["text"].startswith(f"retention deleted {len(names)} old recording(s)")
        assert [Path(d["file"]).name for d in note["data"]["deleted"]] == names


def test_retention_by_total_size(tmp_path):
    names = family_regex("rtctrl-%Y%m%d-%H%M%S.mcap")
    files = [_touch(tmp_path / f"rtctrl-20260102-0000{i:02d}.mcap", 1000, 1e9 + i) for i in range(10)]
    writing = _touch(tmp_path / "rtctrl-20260102-000099_000003.mcap", 500, 1e9)   # oldest mtime, protected
    done = apply_retention(tmp_path, names, keep_files=0, keep_bytes=3500, protect=(writing,))
    assert [Path(f).name for f, _ in done.deleted] == [p.name for p in files[:7]]
    assert done.kept_bytes == 3000 and done.kept_files == 4 and writing.exists() and not done.errors
    assert apply_retention(tmp_path, names, keep_files=0, keep_bytes=0).deleted == []     # 0 = no limit


def test_names_sort_in_time_and_keep_the_restart_naming(tmp_path):
    first = tmp_path / "rtctrl-20260101-000000.mcap"
    names = [segment_path(first, i).name for i in (1, 2, 10, 999999)]
    assert names == sorted(names) and names[0] == "rtctrl-20260101-000000_000001.mcap"
    assert sorted([first.name] + names) == [first.name] + names
    regex = family_regex("rtctrl-%Y%m%d-%H%M%S.mcap")
    for ok in ("rtctrl-20260101-000000.mcap", "rtctrl-20260101-000000-2.mcap", "rtctrl-20260101-000000-3.1.mcap",
               "rtctrl-20260101-000000-2_000004.mcap", "rtctrl-20260101-000000-1.mcap"):
        assert regex.fullmatch(ok), ok
    _touch(segment_path(first, 1), 10, 1e9)                   # a name taken: the segment gets ".1"
    taken = segment_path(first, 1)
    assert taken.name == "rtctrl-20260101-000000_000001.1.mcap" and regex.fullmatch(taken.name)   # retention sees it
    for bad in ("rtctrl-2026.mcap", "other.mcap", "rtctrl-20260101-000000.mcap.bak", "x/rtctrl-20260101-000000.mcap"):
        assert not regex.fullmatch(bad), bad


# ---------------------------------------------------------------------------- the folder
@pytest.mark.parametrize("env, expected", [
    ({"STATE_DIRECTORY": "/var/lib/rtctrl", "XDG_STATE_HOME": "/x", "HOME": "/home/u"}, "/var/lib/rtctrl"),
    ({"STATE_DIRECTORY": "/var/lib/rtctrl:/var/lib/other", "HOME": "/home/u"}, "/var/lib/rtctrl"),
    ({"XDG_STATE_HOME": "/x/state", "HOME": "/home/u"}, "/x/state/rtctrl"),
    ({"XDG_STATE_HOME": "relative/ignored", "HOME": "/home/u"}, "/home/u/.local/state/rtctrl"),
    ({"STATE_DIRECTORY": "", "HOME": "/home/u"}, "/home/u/.local/state/rtctrl"),
])
def test_state_directory(env, expected):
    assert state_directory(env) == Path(expected)
    assert resolve_folder("recordings", env) == Path(expected) / "recordings"
    assert resolve_folder("/data/recs", env) == Path("/data/recs")


def test_default_folder_is_absolute_and_follows_the_environment(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("STATE_DIRECTORY", raising=False)
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xdg"))
    path = recording_path(RecordingConfig(), now=1.8e9)
    assert path.is_absolute() and path.parent == tmp_path / "xdg" / "rtctrl" / "recordings"
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path / "unit"))          # systemd StateDirectory=
    assert recording_path(RecordingConfig(), now=1.8e9).parent == tmp_path / "unit" / "recordings"
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert recording_path(RecordingConfig(folder="~/recs"), now=1.8e9).parent == tmp_path / "home" / "recs"
    assert re.fullmatch(r"rtctrl-\d{8}-\d{6}\.mcap", path.name)


@pytest.mark.parametrize("values, key", [({"rotate_bytes": 1000}, "rotate_bytes"),
                                         ({"rotate_seconds": 0.5}, "rotate_seconds")])
def test_rotation_limits_name_the_key(values, key):
    with pytest.raises(ConfigError, match=key):
        RecordingConfig(**values).validate()


# ---------------------------------------------------------------------------- Foxglove-native channels
def _decoders(summary) -> dict[str, tuple[Decoder, str]]:
    out = {}
    for ch in summary.channels.values():
        schema = summary.schemas[ch.schema_id]
        if schema.encoding == "protobuf":
            assert ch.message_encoding == "protobuf"
            out[ch.topic] = (Decoder(schema.data), schema.name)
    return out


def test_scene_tool_point_is_the_models_fk_of_the_recorded_angles(tmp_path):
    recs = robot_records(2500, seed=5, skips=False)         # 5 s at 2 ms
    write(tmp_path / "scene.mcap", recs, RecordingConfig(scene_rate=20.0, rotate_seconds=0, rotate_bytes=0),
          scene=True)
    summary, msgs, _ = read_all(tmp_path / "scene.mcap")
    dec = _decoders(summary)
    assert dec[SCENE_TOPIC][1] == "foxglove.SceneUpdate" and dec[TF_TOPIC][1] == "foxglove.FrameTransform"
    by_time = {lt: json.loads(data) for t, _, lt, data in msgs if t == CYCLE_TOPIC}
    scenes = [(lt, dec[SCENE_TOPIC][0].decode("foxglove.SceneUpdate", d)) for t, _, lt, d in msgs if t == SCENE_TOPIC]
    tfs = [(lt, dec[TF_TOPIC][0].decode("foxglove.FrameTransform", d)) for t, _, lt, d in msgs if t == TF_TOPIC]
    span = recs["t_deadline"][-1] - recs["t_deadline"][0]
    assert len(scenes) == len(tfs) == int(span * 20.0) + 1                 # decimated to scene_rate
    l2 = KIN.l2
    for (lt, scene), (lt_tf, tf) in zip(scenes, tfs):
        cycle = by_time[lt]                                                # the cycle of the same log time
        theta = np.array(cycle["theta"])
        p = KIN.fk(theta)                                                  # the model's FK, here
        ents = {e["id"]: e for e in scene["entities"]}
        assert set(ents) == {"base", "arms", "platform", "reference", "travelled"}
        stamp = ents["platform"]["timestamp"]
        assert stamp["seconds"] * 10**9 + stamp["nanos"] == lt == lt_tf
        tool = ents["platform"]["spheres"][0]["pose"]["position"]
        assert (tool["x"], tool["y"]) == (p[0], p[1])
        assert np.allclose([tool["x"], tool["y"]], cycle["y"], atol=1e-9)  # and y was the IK's pose
        assert (tf["translation"]["x"], tf["translation"]["y"]) == (p[0], p[1]) and tf["child_frame_id"] == "tool"
        for i, strip in enumerate(ents["arms"]["lines"]):                  # pivot -> elbow -> platform joint
            a, b, c = ((q["x"], q["y"]) for q in strip["points"])
            assert np.allclose(a, KIN.anchors[i], atol=1e-15)
            assert np.hypot(b[0] - a[0], b[1] - a[1]) == pytest.approx(KIN.l1, abs=1e-12)
            assert np.hypot(c[0] - b[0], c[1] - b[1]) == pytest.approx(l2, abs=1e-9)   # loop closure
            assert c == (p[0], p[1])
        ref = ents["reference"]
        assert np.allclose([ref["spheres"][0]["pose"]["position"][k] for k in "xy"], cycle["r"], atol=0)
        assert len(ref["lines"][0]["points"]) == len(GEOMETRY.reference_path) > 100
    last = {e["id"]: e for e in scenes[-1][1]["entities"]}["travelled"]["lines"][0]["points"]
    assert [(q["x"], q["y"]) for q in last[-2:]] == [tuple(KIN.fk(np.array(by_time[lt]["theta"]))) for lt, _ in
                                                     scenes[-2:]]


def test_every_event_is_a_foxglove_log(tmp_path):
    events = ((100.1, "certificate", "holds 2 ms", CERT),
              (100.2, "certificate", "lateness p99.9 9 ms > loop.max_command_age 5 ms", {"holds": False}),
              (100.3, "stall", "loop stalled 14 ms", {"ms": 14}), (100.4, "safety", "safe stop: tracking", None),
              (100.5, "command", "enable accepted", {"verb": "enable"}))
    write(tmp_path / "log.mcap", robot_records(400, seed=6), RecordingConfig(), events=events)
    summary, msgs, _ = read_all(tmp_path / "log.mcap")
    dec, name = _decoders(summary)[LOG_TOPIC]
    assert name == "foxglove.Log"
    logs = [(lt, dec.decode("foxglove.Log", d)) for t, _, lt, d in msgs if t == LOG_TOPIC]
    recorded = [(lt, json.loads(d)) for t, _, lt, d in msgs if t == EVENTS_TOPIC]
    assert [lt for lt, _ in logs] == [lt for lt, _ in recorded] and len(logs) == len(events)
    assert [m["level"] for _, m in logs] == [INFO, WARNING, ERROR, ERROR, INFO]
    for (lt, m), (t, kind, text, data) in zip(logs, events):
        assert m["timestamp"]["seconds"] * 10**9 + m["timestamp"]["nanos"] == lt == round((1.7e9 + t) * 1e9)
        assert m["message"].startswith(f"[{kind}] {text}") and m["name"] == "rtctrl" and m["file"] == kind


# ---------------------------------------------------------------------------- the real sidecar
def test_sidecar_rotates_and_records_the_scene(tmp_path):
    """A real sidecar process (telemetry off) fed through shared memory: rotation by duration, the scene from
    the geometry the composition root passes, the Log channel; every file complete."""
    from rtctrl import config
    from telemetry_fixtures import sidecar_of

    cfg = config.load(None, ["telemetry.enabled=false", "recording.rotate_seconds=1", "recording.scene_rate=10"])
    side = sidecar_of(cfg, tmp_path / "live.mcap", {"test": True}, scene=GEOMETRY)
    side.start()
    recs = robot_records(1500, seed=7, skips=False)         # 3 s of loop time
    for i, r in enumerate(recs):
        side.sink.push(r)
        if i == 700:
            side.sink.push_event(float(r["t_deadline"]), "stall", "loop stalled 11 ms", {"ms": 11})
    out = side.stop()
    assert out["ok"], out
    files = sorted(tmp_path.glob("live*.mcap"))
    assert [p.name for p in files] == ["live.mcap", "live_000001.mcap", "live_000002.mcap"]
    assert out["recording_files"] == [str(p) for p in files]
    cycles, scenes, logs = [], 0, 0
    for path in files:
        rec = read_recording(path)
        summary, msgs, _ = read_all(path)
        cycles.append(rec.cycles["cycle"])
        scenes += sum(t == SCENE_TOPIC for t, *_ in msgs)
        logs += sum(t == LOG_TOPIC for t, *_ in msgs)
        assert rec.metadata["rtctrl.deadline_stats"] == json.loads(json.dumps(
            deadline_stats(rec.cycles, bin_width=cfg.loop.hist_bin, hist_max=cfg.loop.hist_max)))
    assert np.array_equal(np.concatenate(cycles), recs["cycle"])
    assert scenes == 30 and logs == 1


def test_only_the_cycles_time_rotates(tmp_path):
    """Events and status reach the recorder out of step with the cycles (their own ring; in `rtctrl run` on
    the loaded VM the cycles came ~3 s behind the events): before, a burst of later events rotated the file
    again and again, leaving files without a cycle. Now the duration is that of a file's cycles."""
    recs = robot_records(1500, seed=8, skips=False)          # 3 s of cycles
    r = Recorder(tmp_path / "skew.mcap", config_doc=CONFIG, settings=RecordingConfig(rotate_seconds=1.0),
                 time_offset=1.7e9, foxglove_log=True)
    for i in range(40):                                      # events 0.1 s apart, up to 4 s ahead of the cycles
        r.write_event(100.0 + 0.1 * i, "stall", f"loop stalled {i} ms", {"i": i})
    r.write_status({"t": 104.0, "state": "running"})
    for rec in recs:
        r.write_cycle(rec)
    r.close()
    assert len(r.files) == 3
    counts = [len(read_recording(p).cycles) for p in r.files]
    assert counts == [500, 500, 500]                          # 1 s of 2 ms cycles each
    first = read_recording(r.files[0])
    assert len(first.events) == 40 and len(first.status) == 1


def test_a_scene_sent_to_the_sidecar_needs_no_numba(tmp_path):
    """The sidecar gets the scene pickled: its model arrives running its kernels' Python source (numba
    would recompile a pickled dispatcher; the niced sidecar compiling FK for seconds, beside two hogs
    tens of seconds, stopped its heartbeat or its start). In a fresh interpreter: FK of the unpickled
    scene without importing numba, the same floats as the compiled FK here."""
    import pickle
    import subprocess
    import sys

    theta = KIN.ik(np.array([0.01, -0.02]))
    blob = tmp_path / "scene.pickle"
    blob.write_bytes(pickle.dumps((GEOMETRY, theta)))
    probe = ("import json, pickle, sys; scene, theta = pickle.loads(open(sys.argv[1], 'rb').read()); "
             "print(json.dumps([scene.kinematics.fk(theta).tolist(), 'numba' in sys.modules]))")
    out = subprocess.run([sys.executable, "-c", probe, str(blob)], capture_output=True, text=True, check=True,
                         timeout=120).stdout
    p, numba_imported = json.loads(out)
    assert not numba_imported
    assert p == KIN.fk(theta).tolist()                               # bitwise the compiled FK


def test_a_hold_with_a_scene_every_cycle_reads_back_and_recovers_whole(tmp_path):
    """The reader's ratio limit against decompression bombs must pass the best-compressing recording
    the recorder writes: a robot holding still (identical trail points in every scene) with a scene
    every cycle (5 ms, scene_rate 200 Hz) compresses up to 110 to 1 (a review found a first limit of
    64 to 1 refusing it, and recover dropping 98 % of its cycles)."""
    from rtctrl.record import new_records

    n = 1500
    recs = new_records(n)
    recs["cycle"] = recs["seq"] = np.arange(n)
    recs["t_deadline"] = recs["t_wake"] = 100.0 + np.arange(n) * 0.005
    recs["drive_state"], recs["drive_status"] = 2, 0x0237
    recs["y"] = recs["r"] = [0.05, 0.0]
    recs["theta"] = KIN.ik(recs["y"])
    path = tmp_path / "hold.mcap"
    write(path, recs, RecordingConfig(scene_rate=200.0), scene=True)
    assert len(read_recording(path).cycles) == n
    out = tmp_path / "hold.recovered.mcap"
    report = recover(path, out)
    assert report.last_cycle == n - 1 and not report.skipped_chunks
    assert len(read_recording(out).cycles) == n
