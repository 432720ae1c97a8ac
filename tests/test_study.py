"""``rtctrl study``: plan and pairing, t-intervals, the run cache, a LocalCluster of 2 workers, and a
scheduler + worker started with the dask CLI as real subprocesses on loopback.

The studies are small (2 kinds x 2 disturbances x 2 seeds) and short: 0.3 s runs of a tiny S
(the trajectory / window keys of the config file), 150 cycles each.
"""
from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rtctrl import config
from rtctrl.compare.runner import with_mismatch
from rtctrl.errors import ConfigError
from rtctrl.study import analysis
from rtctrl.study.outputs import write_outputs
from rtctrl.study.plan import make_plan, parse_disturbance, run_key
from rtctrl.study.runner import run_study
from rtctrl.study.runs import RunCache, RunData, execute

ROOT = Path(__file__).resolve().parents[1]
#: the dask CLI (``dask scheduler`` / ``dask worker``) as modules of this interpreter
DASK_CLI = (sys.executable, "-m")
SHORT_YAML = """\
trajectory: {t_start: 0.05, duration: 0.2, t_end: 0.3, amp_x: 0.0001, amp_y: 0.0002}
disturbance: {window_start: 0.15, window_end: 0.2}
"""
KINDS = ("mpc", "mpc_ha_reference")
DISTURBANCES = ("white", "ar:0.9/0.5")


@pytest.fixture(scope="module")
def short_config(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("study") / "short.yaml"
    path.write_text(SHORT_YAML)
    return path


def _cfg(path: Path):
    return with_mismatch(config.load(path))


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


# --------------------------------------------------------------------------- plan, specs, analysis
def test_disturbance_specs_and_their_errors():
    base = config.default().disturbance
    d = parse_disturbance("ar:0.9/0.5", base)
    assert (d.model, d.alpha_a, d.alpha_y) == ("ar", (0.9, 0.9), (0.5, 0.5))
    assert parse_disturbance("ar:0.7", base).alpha_y == (0.7, 0.7)
    assert parse_disturbance("worst_case:h2", base).worst_case_kind == "h2"
    for bad, words in (("ar:1.5", "(-1, 1)"), ("ar:x", "not a number"), ("pink", "disturbance.model"),
                       ("worst_case:mpc", "KIND")):
        with pytest.raises(ConfigError) as err:
            parse_disturbance(bad, base)
        assert err.value.key == "--disturbances" and words in err.value.reason, bad


def test_plan_pairs_seeds_and_shares_the_twin(short_config):
    cfg = _cfg(short_config)
    plan = make_plan(cfg, KINDS, DISTURBANCES, 3)
    assert len(plan) == 2 * 2 * 3
    assert [s.seed for s in plan[:3]] == [cfg.disturbance.seed + i for i in range(3)]
    keys = {run_key(s.cfg) for s in plan}
    twins = {run_key(s.twin) for s in plan}
    assert len(keys) == 12 and len(twins) == 4 and not keys & twins       # one twin per kind x disturbance
    s = plan[0]
    assert not s.twin.disturbance.enabled and s.cfg.disturbance.enabled
    assert s.twin.controller == s.cfg.controller and s.twin.design == s.cfg.design
    with pytest.raises(ConfigError):
        make_plan(cfg, KINDS, DISTURBANCES, 0)


def test_t_interval_against_hand_values():
    n, mean, lo, hi = analysis.t_interval([1.0, 2.0, 3.0, 4.0])
    half = 3.182446305284263 * math.sqrt(5.0 / 3.0) / 2.0            # t_{0.975, 3} s / sqrt(4)
    assert (n, mean) == (4, 2.5)
    assert (lo, hi) == (pytest.approx(2.5 - half, rel=1e-12), pytest.approx(2.5 + half, rel=1e-12))
    assert analysis.t_interval([1.0, math.nan])[0] == 1 and math.isnan(analysis.t_interval([1.0])[2])


def test_induced_metrics_limit_cases():
    rng = np.random.default_rng(0)
    k = 200
    twin = RunData(p=rng.normal(size=(k, 2)) * 1e-3, r=np.zeros((k, 2)), u=rng.normal(size=(k, 4)),
                   cycle=np.arange(k), reason="completed", safety_text="", wall=0.0)
    same = analysis.run_metrics(twin, twin, 0.002, 1.0, 0.01)
    assert all(same[f"d_{n}"] == 0.0 for n, _, _ in analysis.METRICS) and same["dz_rms"] == 0.0
    dp = np.full((k, 2), 1e-4)                                            # a constant 0.1 mm offset
    run = RunData(p=twin.p + dp, r=twin.r, u=twin.u + 0.5, cycle=twin.cycle, reason="completed",
                  safety_text="", wall=0.0)
    m = analysis.run_metrics(run, twin, 0.002, 1.0, 0.01)
    assert m["d_e_rms_x"] == pytest.approx(0.1) and m["d_e_norm_rms"] == pytest.approx(0.1 * math.sqrt(2))
    assert m["d_u_rms"] == pytest.approx(0.5) and m["d_du_rms"] == pytest.approx(0.0, abs=1e-12)
    assert m["dz_rms"] == pytest.approx(math.sqrt(2e-8 + 4 * (0.01 * 0.5) ** 2) * 1e3)
    e = run.p - run.r
    assert m["z_rms"] == pytest.approx(1e3 * math.sqrt(np.mean(np.sum(e ** 2, 1) + np.sum((0.01 * run.u) ** 2, 1))))


# --------------------------------------------------------------------------- cache and failures (in process)
def _flaky_runner():
    """The real run, except that the disturbed mpc run of the second seed raises. A local function:
    pickle cannot ship it by reference, so Dask ships it by value (cloudpickle) to any worker."""
    def flaky(cfg):
        if cfg.disturbance.enabled and cfg.controller.kind == "mpc" and cfg.disturbance.seed == 2:
            raise RuntimeError("injected failure")
        return execute(cfg)
    return flaky


def _must_not_run(cfg):
    raise AssertionError("a cached run was executed again")


def test_repeat_is_served_from_the_cache_and_a_failure_is_retried(short_config, tmp_path, capsys):
    cfg = _cfg(short_config)
    cache = tmp_path / "cache"
    first = run_study(cfg, KINDS, DISTURBANCES[:1], 2, cache, workers=0, progress=False, fn=_flaky_runner())
    assert (first.executed, first.from_cache, first.failed) == (5, 0, 1)   # 4 runs + 2 twins, one failed
    failed = [r for r in first.rows if r["status"] == "failed"]
    assert [(r["kind"], r["seed"]) for r in failed] == [("mpc", 2)]
    assert "injected failure" in failed[0]["error"] and math.isnan(failed[0]["dz_rms"])
    assert "run mpc/white/2 failed: RuntimeError: injected failure" in capsys.readouterr().err
    assert len(list(cache.glob("run-*.npz"))) == 5                            # the failure is not cached

    again = run_study(cfg, KINDS, DISTURBANCES[:1], 2, cache, workers=0, progress=False, fn=_flaky_runner())
    assert (again.executed, again.from_cache, again.failed) == (0, 5, 1)     # only the failed one ran again
    third = run_study(cfg, KINDS, DISTURBANCES[:1], 2, cache, workers=0, progress=False, fn=execute)
    assert (third.executed, third.from_cache, third.failed) == (1, 5, 0)
    fourth = run_study(cfg, KINDS, DISTURBANCES[:1], 2, cache, workers=0, progress=False, fn=_must_not_run)
    assert (fourth.executed, fourth.from_cache) == (0, 6) and all(r["cached"] for r in fourth.rows)
    for a, b in zip(third.rows, fourth.rows):
        assert all(a[c] == b[c] for c in analysis.COLUMNS), a["kind"]
    # a corrupted entry is run again, not trusted
    victim = RunCache(cache).path(run_key(make_plan(cfg, KINDS, DISTURBANCES[:1], 2)[0].cfg))
    victim.write_bytes(b"not an npz")
    fifth = run_study(cfg, KINDS, DISTURBANCES[:1], 2, cache, workers=0, progress=False, fn=execute)
    assert (fifth.executed, fifth.from_cache) == (1, 5)
    assert all(a[c] == b[c] for a, b in zip(third.rows, fifth.rows) for c in analysis.COLUMNS)


# --------------------------------------------------------------------------- a LocalCluster of 2 workers
def test_localcluster_of_two_workers_writes_every_output(short_config, tmp_path):
    cfg = _cfg(short_config)
    res = run_study(cfg, KINDS, DISTURBANCES, 2, tmp_path / "cache", workers=2, progress=False)
    assert (res.mode, res.workers, res.executed, res.failed) == ("localcluster", 2, 8 + 4, 0)
    paths = write_outputs(tmp_path / "out", res)
    assert {p.name for p in paths} == {"runs.csv", "summary.csv", "disturbances.json", "report.md",
                                       "study_induced.png", "study_paired.png"}
    rows = _rows(tmp_path / "out" / "runs.csv")
    assert [(r["kind"], r["disturbance"], r["seed"]) for r in rows] == [
        (k, d, str(s)) for k in KINDS for d in DISTURBANCES for s in (1, 2)]
    assert all(r["status"] == "ok" and r["reason"] == "completed" for r in rows)
    assert all(float(r["dz_rms"]) > 0 and float(r["d_e_norm_rms"]) > 0 for r in rows)
    # a worker's run is the run of this process, exactly (deterministic, same code)
    spec = make_plan(cfg, KINDS, DISTURBANCES, 2)[5]
    here = analysis.run_metrics(execute(spec.cfg), execute(spec.twin), cfg.loop.period, cfg.design.w_e,
                                cfg.design.w_u)
    assert all(float(rows[5][c]) == here[c] for c in analysis.COLUMNS)
    summary = _rows(tmp_path / "out" / "summary.csv")
    assert len(summary) == 4 and all(s["n"] == "2" for s in summary)
    s0 = summary[0]
    vals = [float(r["dz_rms"]) for r in rows[:2]]
    assert float(s0["dz_rms_mean"]) == pytest.approx(np.mean(vals), rel=1e-12)
    assert float(s0["dz_rms_low"]) < float(s0["dz_rms_mean"]) < float(s0["dz_rms_high"])
    dist = json.loads((tmp_path / "out" / "disturbances.json").read_text())
    assert dist["white"]["mean_anisotropy"] == pytest.approx(0.0, abs=1e-12)
    expected = -0.5 * (2 * math.log(1 - 0.81) + 2 * math.log(1 - 0.25))     # closed form of AR(1) channels
    assert dist["ar:0.9/0.5"]["mean_anisotropy"] == pytest.approx(expected, rel=1e-9)
    assert dist["ar:0.9/0.5"]["power"] == pytest.approx(4.0)
    assert np.allclose(np.diag(dist["ar:0.9/0.5"]["filter"]["A"]), [0.9, 0.9, 0.5, 0.5])
    report = (tmp_path / "out" / "report.md").read_text()
    for name in DISTURBANCES:
        assert f"## {name}" in report
    assert report.count("On the design criterion (`dz_rms`, 2 paired seeds) the claim") == 2


# --------------------------------------------------------------------------- dask CLI scheduler + worker
@pytest.fixture
def dask_cli_cluster(tmp_path):
    """``dask scheduler`` and ``dask worker`` (1 process, 1 thread) as subprocesses on loopback, run by the
    interpreter under test (a ``dask`` found on PATH may belong to another environment, whose rtctrl
    cannot read this one's task graphs)."""
    sched_file = tmp_path / "scheduler.json"
    procs = [subprocess.Popen([*DASK_CLI, "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--no-dashboard", "--scheduler-file", str(sched_file)], cwd=ROOT,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        deadline = time.monotonic() + 120
        while not sched_file.exists() or not sched_file.read_text().strip():
            assert time.monotonic() < deadline, "dask scheduler did not write its scheduler file"
            assert procs[0].poll() is None, "dask scheduler exited"
            time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        procs.append(subprocess.Popen([*DASK_CLI, "distributed.cli.dask_worker", "--scheduler-file", str(sched_file),
                                       "--nworkers", "1", "--nthreads", "1", "--no-dashboard"], cwd=ROOT,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        from distributed import Client

        with Client(address, timeout=60) as client:
            client.wait_for_workers(1, timeout=120)
        yield address
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def test_cli_study_on_a_dask_cli_cluster(dask_cli_cluster, short_config, tmp_path):
    out = tmp_path / "out"
    args = [sys.executable, "-m", "rtctrl", "study", "--config", str(short_config), "--out", str(out),
            "--kinds", ",".join(KINDS), "--disturbances", DISTURBANCES[1], "--seeds", "2",
            "--scheduler", dask_cli_cluster]
    proc = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "6 executed on scheduler (1 worker(s)" in proc.stdout, proc.stdout
    rows = _rows(out / "runs.csv")
    assert len(rows) == 4 and all(r["status"] == "ok" and r["cached"] == "False" for r in rows)
    # the repeat (the same configuration: file + mismatch) is served from the CLI's cache
    again = run_study(_cfg(short_config), KINDS, DISTURBANCES[1:], 2, out / "cache", scheduler=dask_cli_cluster,
                      progress=False, fn=_must_not_run)
    assert (again.executed, again.from_cache, again.mode) == (0, 6, "none")
    assert [repr(r["dz_rms"]) for r in again.rows] == [r["dz_rms"] for r in rows]
    # a run that raises on the worker is reported; the rest go on
    res = run_study(_cfg(short_config), KINDS[:1], DISTURBANCES[:1], 2, tmp_path / "cache2",
                    scheduler=dask_cli_cluster, progress=False, fn=_flaky_runner())
    assert (res.mode, res.executed, res.failed) == ("scheduler", 2, 1)
    assert [r["status"] for r in res.rows] == ["ok", "failed"]
    assert "injected failure" in res.rows[1]["error"]


def test_a_damaged_cache_entry_is_run_again_and_an_unwritable_one_is_one_line(tmp_path):
    """Was (an independent test, 18 Dec): a truncated, foreign or inconsistent entry was a traceback
    (BadZipFile, KeyError, TypeError; a wrong shape later, in the metrics), not a run again; an entry path
    that is a folder was an IsADirectoryError traceback."""
    import zipfile

    from rtctrl.errors import OutputError

    store = RunCache(tmp_path / "c")
    k = 30
    run = RunData(p=np.zeros((k, 2)), r=np.ones((k, 2)), u=np.full((k, 4), 0.5), cycle=np.arange(k),
                  reason="completed", safety_text="", wall=0.1)
    path = store.put("good", run)
    got = store.get("good")
    assert got is not None and got.cached and np.array_equal(got.u, run.u) and got.reason == "completed"
    data = path.read_bytes()

    def entry(header: object, **arrays: np.ndarray) -> bytes:
        one = tmp_path / "one.npz"
        fields = {"p": run.p, "r": run.r, "u": run.u, "cycle": run.cycle, **arrays}
        np.savez(one, header=np.array(json.dumps(header)), **fields)
        return one.read_bytes()

    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF
    damaged = {"truncated": data[: len(data) // 2], "zip header and junk": b"PK\x03\x04" + b"\x00" * 64,
               "one byte flipped": bytes(flipped), "no reason": entry({"safety_text": "", "wall": 0.1}),
               "header a list": entry([1, 2]), "p of the wrong shape": entry(
                   {"reason": "completed", "safety_text": "", "wall": 0.1}, p=np.zeros((k - 1, 2)))}
    assert zipfile.is_zipfile(tmp_path / "one.npz")
    for what, blob in damaged.items():
        path.write_bytes(blob)
        assert store.get("good") is None, what
    (tmp_path / "c" / "run-dir.npz").mkdir()
    with pytest.raises(OutputError, match="cannot write .*run-dir.npz"):
        store.put("dir", run)
    assert not [q for q in (tmp_path / "c").iterdir() if q.suffix == ".tmp"]
