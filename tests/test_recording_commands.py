"""`rtctrl stats | plot | recover` on real recordings, through the real command line."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest
from recording_fixtures import CONFIG, record_file, synthetic_records

from rtctrl.cli import main
from rtctrl.loop.stats import deadline_stats
from rtctrl.metrics import METRICS, PHASES, metric_keys
from rtctrl.model.settings import DisturbanceConfig
from rtctrl.recording import read_metadata

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("cmd") / "run.mcap"
    recs = synthetic_records(2500, seed=21)
    record_file(path, recs, events=((101.0, "fault", "drive 1", None),), status=({"t": 101.0},))
    return path, recs


def _stats_json(path: Path, capsys) -> dict:
    assert main(["stats", str(path), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_stats_equal_independent_recomputation(recorded, capsys):
    path, recs = recorded
    out = _stats_json(path, capsys)
    bins = dict(bin_width=CONFIG["loop"]["hist_bin"], hist_max=CONFIG["loop"]["hist_max"])
    assert out["deadline"] == json.loads(json.dumps(deadline_stats(recs, **bins)))
    assert out["stored"] == out["deadline"]
    assert out["messages"] == {"/rtctrl/cycle": 2500, "/rtctrl/events": 1, "/rtctrl/status": 1}
    assert (out["first_cycle"], out["last_cycle"]) == (int(recs["cycle"][0]), int(recs["cycle"][-1]))
    # tracking: the fixture's config has loop.period but no disturbance section -> default window
    d = DisturbanceConfig()
    tr = out["tracking"]
    assert tr["period"] == CONFIG["loop"]["period"] and tr["window"] == [d.window_start, d.window_end]
    assert tr["defaults"] == [f"disturbance.{k}" for k in ("enabled", "gain", "window_start", "window_end")]
    _assert_tracking(tr["metrics"], recs, CONFIG["loop"]["period"], (d.window_start, d.window_end))


def _expected_tracking(recs: np.ndarray, period: float, window) -> dict:
    """Plain numpy / Python over the raw records, phase by phase (e = y - r in mm)."""
    t = recs["cycle"] * period
    masks = {"all": np.ones(len(recs), bool)}
    if window is not None:
        masks.update(before=t < window[0], during=(t >= window[0]) & (t < window[1]), after=t >= window[1])
    out = {}
    for phase, m in masks.items():
        e, u, n = 1e3 * (recs["y"][m] - recs["r"][m]), recs["u"][m], int(m.sum())
        idx = np.flatnonzero(m)
        du = np.array([recs["u"][i] - recs["u"][i - 1] for i in idx
                       if i > 0 and recs["cycle"][i] - recs["cycle"][i - 1] == 1])
        for i, ax in enumerate("xy"):
            out[f"e_rms_{ax}_{phase}"] = np.linalg.norm(e[:, i]) / np.sqrt(n)
            out[f"e_max_{ax}_{phase}"] = max(abs(float(v)) for v in e[:, i])
        out[f"e_norm_rms_{phase}"] = np.linalg.norm(e) / np.sqrt(n)        # Frobenius = sqrt(sum |e_k|^2)
        out[f"e_norm_max_{phase}"] = max(math.hypot(*row) for row in e)
        out[f"u_rms_{phase}"] = np.linalg.norm(u) / np.sqrt(u.size)
        out[f"u_max_{phase}"] = max(abs(float(v)) for v in u.ravel())
        out[f"du_rms_{phase}"] = np.linalg.norm(du) / np.sqrt(du.size)
        out[f"tv_{phase}"] = float(np.abs(du).sum())
    return out


def _assert_tracking(got: dict, recs: np.ndarray, period: float, window) -> None:
    expected = _expected_tracking(recs, period, window)
    assert set(got) == set(metric_keys())
    for key in metric_keys():
        if key in expected:
            assert got[key] == pytest.approx(expected[key], rel=1e-12), key
        else:
            assert got[key] is None, key                  # no window: the phases are empty (JSON null)


@pytest.mark.parametrize("conf, period, window, defaults", [
    # the whole resolved config, with another period and window than the defaults
    ("full", 0.004, (1.0, 2.5), []),
    # the increase disabled: one phase only
    ({"loop": {"period": 0.002}, "disturbance": {"enabled": False, "gain": 5.0, "window_start": 4.0,
                                                 "window_end": 5.0}}, 0.002, None, []),
    # no configuration at all: every parameter from the defaults, and the report says so
    ({}, 0.002, (4.0, 5.0), ["loop.period", "disturbance.enabled", "disturbance.gain",
                              "disturbance.window_start", "disturbance.window_end"]),
])
def test_stats_tracking_uses_the_recorded_period_and_window(tmp_path, capsys, conf, period, window, defaults):
    from rtctrl import config
    from rtctrl.recording import Recorder

    if conf == "full":
        conf = config.load(None, ["loop.period=0.004", "disturbance.window_start=1.0",
                                  "disturbance.window_end=2.5"]).to_dict()
    recs = synthetic_records(2600, seed=5)               # 5.2 s at 2 ms: every phase of (4, 5) s has samples
    path = tmp_path / "t.mcap"
    recorder = Recorder(path, config_doc=conf)
    for rec in recs:
        recorder.write_cycle(rec)
    recorder.close()
    tr = _stats_json(path, capsys)["tracking"]
    assert (tr["period"], tr["window"], tr["defaults"]) == (period, None if window is None else list(window), defaults)
    _assert_tracking(tr["metrics"], recs, period, window)
    assert main(["stats", str(path)]) == 0
    text = capsys.readouterr().out
    assert (f"(DEFAULTS for {', '.join(defaults)}: absent" in text) if defaults else \
        "(period and window from the recording's rtctrl.config)" in text
    rows = {line.split()[0]: line.split()[1:] for line in text.splitlines()
            if line.split()[:1] and line.split()[0] in PHASES}
    assert list(rows) == (["all"] if window is None else list(PHASES))
    for phase, cells in rows.items():           # the text table prints the same numbers (5 digits)
        assert [float(c) for c in cells] == [float(f"{tr['metrics'][f'{name}_{phase}']:.5g}")
                                             for name, _, _ in METRICS]


def test_stats_text_report(recorded, capsys):
    path, recs = recorded
    d = _stats_json(path, capsys)["deadline"]
    assert main(["stats", str(path)]) == 0
    text = capsys.readouterr().out
    lateness = next(line for line in text.splitlines() if line.startswith("lateness "))
    values = [float(v) for v in lateness.split()[1:]]
    assert values == [round(d[f"lateness_{k}"] * 1e6, 1) for k in ("p50", "p90", "p99", "p999", "max", "mean")]
    assert f"misses    {int(recs['missed'].sum())} " in text
    assert "identical to the recomputed ones" in text
    rows = [line.split() for line in text.splitlines() if line.strip().endswith("#") or "(overflow)" in line]
    assert sum(int(r[4]) for r in rows if r[-1].startswith("#")) == d["cycles"] - d["histogram"]["overflow"]
    assert int(rows[-1][-1]) == d["histogram"]["overflow"] > 0


def test_stats_percentiles_equal_numpy_with_skips_and_a_tail_past_the_histogram(tmp_path, capsys):
    """Issue 11 Why 8: `rtctrl stats` percentiles are numpy's percentiles of exactly the recorded cycles,
    also with many skipped deadlines and a lateness tail beyond the histogram (where a histogram
    percentile can only say "the max"), and on a recovered (truncated) recording."""
    n, period = 6000, CONFIG["loop"]["period"]
    recs = synthetic_records(n, seed=8, skip_rate=0.05)
    rng = np.random.default_rng(12)
    late = rng.exponential(40e-6, n)
    tail = rng.random(n) < 0.02                          # 2 %: 6 .. 200 ms, past hist_max = 5 ms
    late[tail] = rng.uniform(6e-3, 0.2, int(tail.sum()))
    recs["lateness"] = late
    recs["t_wake"] = recs["t_deadline"] + late
    recs["missed"] = late + recs["d_total"] > period
    assert recs["skipped"].sum() > 400 and np.diff(recs["cycle"]).max() > 1
    path = tmp_path / "skips.mcap"
    record_file(path, recs)

    def check(d: dict, r: np.ndarray) -> None:
        lat, comp, tot = r["lateness"], r["d_compute"], r["d_total"]
        assert d["cycles"] == len(r) and d["percentiles"] == "exact"
        for key, q in (("p50", 50), ("p90", 90), ("p99", 99), ("p999", 99.9)):
            assert d[f"lateness_{key}"] == float(np.percentile(lat, q)), key
        for name, v in (("compute", comp), ("total", tot)):
            assert (d[f"{name}_p50"], d[f"{name}_p99"], d[f"{name}_max"]) == \
                (float(np.percentile(v, 50)), float(np.percentile(v, 99)), float(v.max())), name
        assert d["lateness_max"] == float(lat.max()) and d["lateness_mean"] == pytest.approx(lat.mean(), rel=1e-12)
        assert d["lateness_p99"] < 0.8 * d["lateness_max"]       # the tail is 2 %: p99 inside it, not its max
        assert d["skipped"] == int(r["skipped"].sum()) and d["misses"] == int(r["missed"].sum())
        bins = int(round(CONFIG["loop"]["hist_max"] / CONFIG["loop"]["hist_bin"]))
        assert d["histogram"]["overflow"] == int(sum(int(v / CONFIG["loop"]["hist_bin"]) >= bins for v in lat))

    out = _stats_json(path, capsys)
    check(out["deadline"], recs)
    assert (out["first_cycle"], out["last_cycle"]) == (0, int(recs["cycle"][-1]))
    assert out["duration"] == pytest.approx(recs["cycle"][-1] * period, rel=1e-9)
    assert main(["stats", str(path)]) == 0
    text = capsys.readouterr().out
    lateness = next(line for line in text.splitlines() if line.startswith("lateness "))
    assert [float(v) for v in lateness.split()[1:4]] == [round(float(np.percentile(late, q)) * 1e6, 1)
                                                          for q in (50, 90, 99)]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    assert main(["recover", str(cut)]) == 0
    capsys.readouterr()
    kept = _stats_json(tmp_path / "cut.recovered.mcap", capsys)
    k = kept["deadline"]["cycles"]
    assert 0 < k < n and kept["last_cycle"] == int(recs["cycle"][k - 1])
    check(kept["deadline"], recs[:k])
    assert kept["stored"] == kept["deadline"]               # recomputed by recover from the same records


def test_plot_writes_png(recorded, tmp_path, capsys):
    path, _ = recorded
    png = tmp_path / "run.png"
    assert main(["plot", str(path), "--out", str(png), "--dpi", "80"]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size > 30_000
    img = matplotlib.image.imread(png)
    assert img.shape[:2] == (11 * 80, 10 * 80)
    assert np.std(img[..., :3]) > 0.05  # not a blank canvas


def test_recover_command(recorded, tmp_path, capsys):
    path, recs = recorded
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    assert main(["recover", str(cut)]) == 0
    line = capsys.readouterr().out.strip()
    out = tmp_path / "cut.recovered.mcap"
    assert "truncated" in line and str(out) in line and "\n" not in line
    meta = read_metadata(out)
    rec = meta["rtctrl.recovery"]
    assert f"last cycle {rec['last_cycle']}" in line and 0 < rec["last_cycle"] < int(recs["cycle"][-1])
    assert main(["stats", str(out), "--json"]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["last_cycle"] == rec["last_cycle"] and stats["stored"] == stats["deadline"]


def test_bad_file_one_line_error_exit_1(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_text("hello")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for cmd, path, msg in (("stats", tmp_path / "missing.mcap", "no such file"),
                           ("plot", junk, "not an MCAP file"), ("recover", junk, "not an MCAP file")):
        p = subprocess.run([sys.executable, "-m", "rtctrl", cmd, str(path)], cwd=REPO, env=env,
                           capture_output=True, text=True, timeout=60)
        assert p.returncode == 1, p.stderr
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("rtctrl: error: ") and msg in lines[0], p.stderr


def test_truncated_file_points_to_recover(recorded, tmp_path, capsys):
    path, _ = recorded
    cut = tmp_path / "t.mcap"
    cut.write_bytes(path.read_bytes()[:5000])
    assert main(["stats", str(cut)]) == 1
    err = capsys.readouterr().err.strip()
    assert "truncated" in err and "rtctrl recover" in err and "\n" not in err


# --------------------------------------------------------------------------- outputs that must not destroy files
def _rlimited(cmd: list[str], fsize: int) -> subprocess.CompletedProcess:
    """``rtctrl <cmd>`` in a subprocess whose files may not grow past ``fsize`` bytes (RLIMIT_FSIZE:
    a write beyond it fails with EFBIG, as on a full disk)."""
    import resource

    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "rtctrl", *cmd], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=120, preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize)))


def test_plot_never_replaces_its_recording_and_a_failed_write_keeps_the_old_image(recorded, tmp_path, capsys):
    """Was (an independent test, 18 Dec): `plot rec.mcap --out rec.mcap`, and `plot rec.png` of a
    recording named rec.png, replaced the recording by the PNG; a write that failed half-way left a
    truncated PNG in place of the old one."""
    path, _ = recorded
    own = tmp_path / "rec.png"
    own.write_bytes(path.read_bytes())
    for argv in (["plot", str(own), "--out", str(own)], ["plot", str(own)]):
        assert main(argv) == 1
        err = capsys.readouterr().err.strip()
        assert "would replace the recording" in err and "\n" not in err
        assert own.read_bytes() == path.read_bytes()
    old = tmp_path / "old.png"
    old.write_bytes(b"the previous image")
    p = _rlimited(["plot", str(path), "--out", str(old)], 20_000)
    assert p.returncode == 1 and "cannot write" in p.stderr and "File too large" in p.stderr, p.stderr
    assert old.read_bytes() == b"the previous image"
    assert sorted(q.name for q in tmp_path.iterdir()) == ["old.png", "rec.png"]       # no temporary left


def test_recover_never_touches_its_input_a_device_or_an_existing_file_without_force(recorded, tmp_path, capsys):
    """Was (an independent test, 18 Dec): recovering `rec.mcap.part` into `rec.mcap` deleted the input
    (the fixed temporary name `<out>.part` was the input); `--out` onto a FIFO or a device node replaced it
    by a regular file; `--out` onto another recording replaced it silently."""
    path, recs = recorded
    cut = path.read_bytes()[: path.stat().st_size * 2 // 3]
    part = tmp_path / "rec.mcap.part"
    part.write_bytes(cut)
    assert main(["recover", str(part), "--out", str(tmp_path / "rec.mcap")]) == 0
    assert part.read_bytes() == cut and (tmp_path / "rec.mcap").stat().st_size > 0
    other = tmp_path / "other.mcap"
    other.write_bytes(path.read_bytes())
    assert main(["recover", str(part), "--out", str(other)]) == 1
    err = capsys.readouterr().err.strip()
    assert "exists: not replaced (--force replaces it)" in err and "\n" not in err
    assert other.read_bytes() == path.read_bytes()
    assert main(["recover", str(part), "--out", str(other), "--force"]) == 0
    assert len(read_metadata(other)["rtctrl.recovery"]) > 0
    fifo = tmp_path / "out.fifo"
    os.mkfifo(fifo)
    assert main(["recover", str(part), "--out", str(fifo), "--force"]) == 1
    assert "not a regular file" in capsys.readouterr().err
    assert Path(fifo).is_fifo()
    assert not [q for q in tmp_path.iterdir() if q.name.endswith((".part", ".tmp")) and q != part]


def test_stats_json_is_valid_json_when_a_statistic_is_not_a_number(tmp_path, capsys):
    """Was (an independent test): cycles without a lateness made `stats --json` print NaN, which no
    JSON parser takes."""
    recs = synthetic_records(50, seed=3)
    recs["lateness"] = np.nan
    path = tmp_path / "nan.mcap"
    record_file(path, recs)
    assert main(["stats", str(path), "--json"]) == 0
    out = capsys.readouterr().out
    s = json.loads(out, parse_constant=lambda c: pytest.fail(f"{c} in the JSON output"))
    assert s["deadline"]["cycles"] == 50 and None in s["deadline"].values()   # the NaN statistics, as null
