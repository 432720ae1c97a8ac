"""``rtctrl study --pareto`` (weight grid, Pareto fronts over q_u and q_du) and ``--tune`` (mpc_tuned
calibrated on seeds disjoint from the evaluation seeds). In this process (no cluster: the engine is
tested in test_study.py), on the 0.3 s runs of test_study.py."""
from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from rtctrl import config
from rtctrl.compare.runner import with_kind, with_mismatch
from rtctrl.errors import ConfigError
from rtctrl.study import analysis, grid
from rtctrl.study.outputs import write_outputs
from rtctrl.study.plan import make_plan, parse_disturbance, run_key, twin_of
from rtctrl.study.runner import Grid, run_study
from rtctrl.study.runs import RunCache
from test_study import SHORT_YAML

DIST = "ar:0.9/0"


@pytest.fixture(scope="module")
def short_config(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("grid") / "short.yaml"
    path.write_text(SHORT_YAML)
    return path


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


# --------------------------------------------------------------------------- pure parts
def test_front_against_brute_force_and_hand_cases():
    assert grid.front([1, 2, 3], [3, 2, 1]) == [True, True, True]
    assert grid.front([1, 2, 2], [1, 2, 0.5]) == [True, False, True]
    assert grid.front([1, 1, math.nan], [2, 2, 0]) == [True, True, False]        # equal points both stay
    rng = np.random.default_rng(3)
    xs, ys = rng.random(40), rng.random(40)
    brute = [not any((xs[j] <= xs[i] and ys[j] <= ys[i]) and (xs[j] < xs[i] or ys[j] < ys[i]) for j in range(40))
             for i in range(40)]
    assert grid.front(xs, ys) == brute and any(brute) and not all(brute)


def test_grid_points_and_options():
    assert grid.points("mpc", (1e-3, 1e-2), (0.0, 5e-4))[1] == (1e-2, pytest.approx(math.nan, nan_ok=True))
    assert grid.points("mpc_ha_reference", (1e-3, 1e-2), (0.0, 5e-4)) == [
        (1e-3, 0.0), (1e-3, 5e-4), (1e-2, 0.0), (1e-2, 5e-4)]
    assert grid.points("mpc_tuned", (1e-3,), (0.0,)) == [] == grid.points("ha", (1e-3,), (0.0,))
    c = grid.with_weights(config.default(), (2e-3, 1e-4))
    assert c.controller.q_u == (2e-3,) * 4 and c.controller.q_du == (1e-4,) * 4
    assert grid.with_weights(config.default(), (2e-3, math.nan)).controller.q_du == config.default().controller.q_du
    for values, option, zero, words in (((), "--q-u", False, "at least one"), ((0.0,), "--q-u", False, "> 0"),
                                        ((-1.0,), "--q-du", True, ">= 0"), ((math.inf,), "--q-du", True, "finite")):
        with pytest.raises(ConfigError) as err:
            grid.check_grid(values, option, zero)
        assert err.value.key == option and words in err.value.reason


def test_calibration_seeds_are_disjoint_from_the_evaluation_seeds():
    cfg = config.load(None, ["disturbance.seed=7"])
    for n, m in ((1, 1), (10, 3), (20, 5)):
        evaluation = {s.seed for s in make_plan(cfg, ["mpc"], [DIST], n)}
        calibration = {s.seed for s in grid.tuning_plan(cfg, [DIST], (1e-3, 1e-2), n, m)}
        assert evaluation == set(range(7, 7 + n)) and calibration == set(grid.calibration_seeds(cfg, n, m))
        assert len(calibration) == m and not evaluation & calibration


def test_choose_takes_the_lowest_mean_skipping_points_with_failures():
    def row(q, seed, v, error=""):
        return {"disturbance": "d", "q_u": q, "seed": seed, "z_rms": v, "error": error}

    rows = [row(1.0, 5, 3.0), row(1.0, 6, 3.0), row(2.0, 5, 1.0), row(2.0, 6, math.nan, "boom"),
            row(3.0, 5, 2.0), row(3.0, 6, 2.5), row(4.0, 5, 2.25), row(4.0, 6, 2.25)]
    best = grid.choose(rows, "z_rms")["d"]
    assert best["q_u"] == 3.0 and best["mean"] == 2.25 and best["seeds"] == [5, 6]      # tie 3.0 / 4.0: first
    assert [g["failed"] for g in best["grid"]] == [0, 1, 0, 0]
    assert grid.choose([row(1.0, 5, math.nan, "x")], "z_rms")["d"]["q_u"] is None


# --------------------------------------------------------------------------- studies (in process)
def _tuned_run(cfg, section, q_u, seed):
    """The configuration of the mpc_tuned run at q_u under ``section`` with ``seed``, built by hand."""
    c = with_kind(grid.with_tuned(cfg, q_u), "mpc_tuned")
    return dataclasses.replace(c, disturbance=dataclasses.replace(section, seed=seed))


def test_tune_calibrates_on_disjoint_seeds_and_evaluates_with_the_chosen_weights(short_config, tmp_path):
    cfg = with_mismatch(config.load(short_config))
    cache = tmp_path / "cache"
    g = Grid(q_u=(1e-3, 1e-2), tune=True, tune_seeds=2)
    res = run_study(cfg, ("mpc_tuned",), (DIST,), 2, cache, workers=0, progress=False, grid=g)
    assert res.failed == 0
    t = res.tuning[DIST]
    evaluation = [cfg.disturbance.seed + i for i in range(2)]
    assert t["evaluation_seeds"] == evaluation == sorted({r["seed"] for r in res.rows})
    assert t["seeds"] == [3, 4] and not set(t["seeds"]) & set(evaluation)
    # independent route: each grid point's calibration runs rebuilt by hand, read from the run cache,
    # their metric recomputed; the chosen point is the grid's best of these
    store = RunCache(cache)
    section = parse_disturbance(DIST, cfg.disturbance)
    means = {}
    for q in g.q_u:
        vals = []
        for seed in t["seeds"]:
            c = _tuned_run(cfg, section, q, seed)
            run, twin = store.get(run_key(c)), store.get(run_key(twin_of(c)))
            assert run is not None and twin is not None, (q, seed)
            vals.append(analysis.run_metrics(run, twin, cfg.loop.period, cfg.design.w_e, cfg.design.w_u)["z_rms"])
        means[q] = float(np.mean(vals))
    assert [gp["mean"] for gp in t["grid"]] == pytest.approx([means[q] for q in g.q_u], rel=1e-12)
    assert t["q_u"] == min(means, key=means.__getitem__)
    # the evaluation runs of mpc_tuned used the chosen weights (their cache entries), on the evaluation seeds
    tuned_rows = [r for r in res.rows if r["kind"] == "mpc_tuned"]
    for r in tuned_rows:
        c = _tuned_run(cfg, section, t["q_u"], r["seed"])
        run, twin = store.get(run_key(c)), store.get(run_key(twin_of(c)))
        assert run is not None and twin is not None
        m = analysis.run_metrics(run, twin, cfg.loop.period, cfg.design.w_e, cfg.design.w_u)
        assert m["z_rms"] == r["z_rms"]
    paths = write_outputs(tmp_path / "out", res)
    assert {"tuning.csv", "tuned.json"} <= {p.name for p in paths}
    saved = json.loads((tmp_path / "out" / "tuned.json").read_text())
    assert saved[DIST]["q_u"] == t["q_u"] and saved[DIST]["q_yr"] == list(cfg.controller.tuned.q_yr)
    chosen = [r for r in _rows(tmp_path / "out" / "tuning.csv") if r["chosen"] == "True"]
    assert len(chosen) == 1 and float(chosen[0]["q_u"]) == t["q_u"]
    assert "## Tuned MPC (`mpc_tuned`)" in (tmp_path / "out" / "report.md").read_text()


def test_pareto_grid_fronts_and_the_q_du_zero_limit(short_config, tmp_path):
    cfg = with_mismatch(config.load(short_config))
    g = Grid(q_u=(1e-3, 1e-2), q_du=(0.0, 1e-3), pareto=True)
    res = run_study(cfg, ("mpc", "mpc_ha_reference"), (DIST,), 2, tmp_path / "cache", workers=0, progress=False,
                    grid=g)
    assert res.failed == 0 and len(res.pareto) == (2 + 4) * 2
    paths = write_outputs(tmp_path / "out", res)
    assert {"pareto.csv", "study_pareto.png"} <= {p.name for p in paths}
    table = _rows(tmp_path / "out" / "pareto.csv")
    assert [(r["kind"], r["point"]) for r in table] == [
        ("mpc", "q_u=0.001"), ("mpc", "q_u=0.01"), ("mpc_ha_reference", "q_u=0.001,q_du=0"),
        ("mpc_ha_reference", "q_u=0.001,q_du=0.001"), ("mpc_ha_reference", "q_u=0.01,q_du=0"),
        ("mpc_ha_reference", "q_u=0.01,q_du=0.001")]
    assert all(r["n"] == "2" for r in table)
    # the fronts recomputed from the file's means by brute force
    x, y = g.objectives
    for scope, same in (("front_kind", lambda a, b: a["kind"] == b["kind"]), ("front_all", lambda a, b: True)):
        for r in table:
            dominated = any(same(o, r) and float(o[f"{x}_mean"]) <= float(r[f"{x}_mean"])
                            and float(o[f"{y}_mean"]) <= float(r[f"{y}_mean"])
                            and (float(o[f"{x}_mean"]), float(o[f"{y}_mean"])) != (float(r[f"{x}_mean"]),
                                                                                   float(r[f"{y}_mean"]))
                            for o in table)
            assert (r[scope] == "True") == (not dominated), (scope, r["kind"], r["point"])
    # a grid point's mean is the mean over its seeds' runs
    pts = [r for r in res.pareto if r["kind"] == "mpc" and r["q_u"] == 1e-2]
    assert float(table[1]["dz_rms_mean"]) == pytest.approx(np.mean([r["dz_rms"] for r in pts]), rel=1e-12)
    # limit case: q_du = 0 is the conventional MPC (the same optimum), run for run
    by = {(r["kind"], r["q_u"], r["q_du"] if r["kind"] != "mpc" else 0.0, r["seed"]): r for r in res.pareto}
    for q in g.q_u:
        for seed in (1, 2):
            a, b = by[("mpc", q, 0.0, seed)], by[("mpc_ha_reference", q, 0.0, seed)]
            for c in ("dz_rms", "e_norm_rms", "u_rms", "du_rms"):
                assert b[c] == pytest.approx(a[c], rel=1e-9), (q, seed, c)
    # a larger q_du pulls towards u_Ha and changes the run
    assert by[("mpc_ha_reference", 1e-3, 1e-3, 1)]["u_rms"] != by[("mpc_ha_reference", 1e-3, 0.0, 1)]["u_rms"]


def test_cli_grid_options_are_checked_naming_the_option():
    from rtctrl.commands import study as command

    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    ok = command._grid(parser.parse_args(["--out", "o", "--pareto", "--tune", "--q-u", "1e-3,1e-2"]))
    assert (ok.q_u, ok.q_du, ok.pareto, ok.tune, ok.tune_seeds) == ((1e-3, 1e-2), (0.0, 2e-4, 1e-3), True, True, 3)
    for extra, option in ((["--q-u", "1e-3,x"], "--q-u"), (["--q-du", "-1"], "--q-du"),
                          (["--pareto-objectives", "e_norm_rms"], "--pareto-objectives"),
                          (["--pareto-objectives", "e_norm_rms,watts"], "--pareto-objectives"),
                          (["--tune-metric", "speed"], "--tune-metric"), (["--tune-seeds", "0"], "--tune-seeds")):
        with pytest.raises(ConfigError) as err:
            command._grid(parser.parse_args(["--out", "o", *extra]))
        assert err.value.key == option, extra
