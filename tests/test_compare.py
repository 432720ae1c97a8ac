"""The comparison: every controller tracks the 'S' on the mismatched plant; `rtctrl compare` writes
the table and all figures; the tuned-MPC search.

Tracking bounds (true error p - r per output, whole 7 s run, plant with the comparison's
mismatch: +10 % mass and inertia, +20 % viscous and 0.01 N m unknown Coulomb friction):

* MPC (mpc, mpc_tuned, mpc_ha_attenuation): RMS <= 0.5 mm and max <= 2.0 mm. Spec
  anisotropic.md §10 measured 0.15 mm RMS / 0.63 mm max for the unconstrained MPC without
  mismatch; the mismatch and the estimators other than Kalman (a = 0.1 filter: 0.17 mm,
  1.7-6x the chatter) may cost a factor of ~3 in RMS. The max bound is 2 sigma of the
  measurement noise inside the window (5 x 0.2 mm).
* Proposed MPC with reference H_a control (mpc_ha_reference): its cost pulls the moves
  toward the static H_a law's, so its error lies between the MPC's and that law's; it
  must beat the H_a law run itself, and RMS <= 3 mm (1.5x better than the spec's best
  static-law figure, 4.5 mm), max <= 8 mm.
* Static reference laws (h2, hinf, ha; u = K_x x + K_r r): RMS <= 12 mm and max <= 30 mm.
  Spec §10 measured 4.5-9.6 mm RMS (a static K_r leaves a velocity lag); the bound is
  1.25x the upper figure, the max ~3x it. They must still be at least 5x worse than the
  MPC family (the paper's motivation for MPC preview).
* Torques: every command within robot.u_max (the controllers limit it themselves).
"""
from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from rtctrl import config
from rtctrl.compare.runner import (KINDS, MISMATCH, TRADEOFF_Q_DU, TRADEOFF_Q_U, run_comparison, run_controller,
                                  tradeoff, with_kind, with_mismatch)
from rtctrl.metrics import METRICS, PHASES, disturbance_window, tracking_metrics
from rtctrl.model.disturbance import DisturbanceGenerator

ROOT = Path(__file__).resolve().parents[1]
MPC_KINDS = ("mpc", "mpc_tuned", "mpc_ha_attenuation")
STATIC_KINDS = ("h2", "hinf", "ha")

# A short S for the command-line, sweep and tuning tests: 1.2 s of motion, the increase in
# [0.8, 1.0) s. The S is shrunk by (1.2/5)^2 (amplitudes 3 mm x 5 mm) so that its accelerations
# (and torques) stay those of the full 7 s run.
SHORT = ("trajectory.t_start=0.1", "trajectory.duration=1.2", "trajectory.t_end=1.5",
         "trajectory.amp_x=0.003", "trajectory.amp_y=0.005",
         "disturbance.window_start=0.8", "disturbance.window_end=1.0")


@pytest.fixture(scope="module")
def comparison():
    from rtctrl.assembly import load_design

    cfg = with_mismatch(config.default())
    design = load_design(cfg)
    runs = run_comparison(cfg, KINDS, design=design, progress=False)
    return cfg, design, {r.kind: r for r in runs}


def test_every_controller_tracks_the_s_within_bounds(comparison) -> None:
    cfg, _, runs = comparison
    assert list(runs) == list(KINDS)
    n = int(round(cfg.trajectory.t_end / cfg.loop.period))
    for kind, r in runs.items():
        assert r.reason == "completed", (kind, r.safety_text)
        assert len(r.records) == n and r.records["cycle"][-1] == n - 1
        assert np.all(np.abs(r.records["u"]) <= cfg.robot.u_max + 1e-12), kind
        m = r.metrics
        rms, mx = (12.0, 30.0) if kind in STATIC_KINDS else (3.0, 8.0) if kind == "mpc_ha_reference" else (0.5, 2.0)
        for ax in "xy":
            assert m[f"e_rms_{ax}_all"] <= rms, (kind, ax, m[f"e_rms_{ax}_all"])
            assert m[f"e_max_{ax}_all"] <= mx, (kind, ax, m[f"e_max_{ax}_all"])
    worst_mpc = max(runs[k].metrics[f"e_rms_{ax}_all"] for k in MPC_KINDS for ax in "xy")
    best_static = min(math.hypot(runs[k].metrics["e_rms_x_all"], runs[k].metrics["e_rms_y_all"])
                      for k in STATIC_KINDS)
    assert best_static >= 5.0 * worst_mpc
    for ax in "xy":
        assert runs["mpc_ha_reference"].metrics[f"e_rms_{ax}_all"] < runs["ha"].metrics[f"e_rms_{ax}_all"]


def test_all_runs_see_the_same_seeded_disturbance(comparison) -> None:
    """Independent route: to first order y - p = sigma_y w_y(j), w from the generator itself, j the
    plant step of the read. The loop's reset read comes first and the sim backend lets one period
    elapse before the next read without a write, so the record of cycle k is read at step k + 1."""
    cfg, _, runs = comparison
    n = len(runs["mpc"].records)
    w = DisturbanceGenerator(cfg.disturbance, cfg.loop.period).all(n + 1)
    expected = cfg.disturbance.sigma_y * w[1:, 2:4]
    for kind, r in runs.items():
        noise = r.records["y"] - r.position
        resid = np.sqrt(np.mean((noise - expected) ** 2))
        assert resid < 0.02 * cfg.disturbance.sigma_y, (kind, resid)
    t = np.arange(n) * cfg.loop.period
    inside = (t >= cfg.disturbance.window_start) & (t < cfg.disturbance.window_end)
    noise = runs["mpc"].records["y"] - runs["mpc"].position
    ratio = noise[inside].std() / noise[~inside].std()
    assert 4.5 < ratio < 5.5           # the artificial increase (gain 5); ~3 % sampling error


def test_mismatch_is_applied_and_the_truth_differs_from_the_measurement(comparison) -> None:
    cfg, _, runs = comparison
    for key, value in MISMATCH.items():
        assert getattr(cfg.plant, key) == value
    r = runs["mpc_ha_reference"]
    m_meas = tracking_metrics(r.records, cfg.loop.period, disturbance_window(cfg.disturbance))
    # The measured error carries the sensor noise (0.2 mm, 1 mm in the window); the true one is smaller.
    assert m_meas["e_rms_x_during"] > r.metrics["e_rms_x_during"]


def _run_cli(out: Path, *extra: str) -> subprocess.CompletedProcess:
    args = [sys.executable, "-m", "rtctrl", "compare", "--config", str(ROOT / "config" / "default.yaml"),
            "--out", str(out)]
    for item in SHORT:
        args += ["--set", item]
    return subprocess.run(args + list(extra), cwd=ROOT, capture_output=True, text=True, timeout=300)


def test_cli_compare_writes_table_and_all_figures(tmp_path: Path) -> None:
    from matplotlib.image import imread

    out = tmp_path / "cmp"
    proc = _run_cli(out, "--tradeoff")
    assert proc.returncode == 0, proc.stderr
    assert "\r" not in proc.stderr and "cycle" not in proc.stderr       # no progress bar into a pipe
    with open(out / "metrics.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    assert [r[0] for r in body] == list(KINDS)
    assert len(header) == 1 + len(METRICS) * len(PHASES)
    values = np.array([[float(v) for v in r[1:]] for r in body])
    assert np.all(np.isfinite(values))
    md = (out / "metrics.md").read_text()
    for kind in KINDS:
        assert f"| {kind} |" in md
    pngs = [f"run_{k}.png" for k in KINDS] + ["workspace.png", "disturbance.png", "summary.png", "tradeoff.png"]
    with open(out / "tradeoff.csv", newline="") as fh:
        sweep = list(csv.DictReader(fh))
    assert len(sweep) == len(TRADEOFF_Q_U) + len(TRADEOFF_Q_DU)
    for name in pngs:
        path = out / name
        data = path.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) < 200_000, name
        img = imread(path)
        assert img.ndim == 3 and min(img.shape[:2]) > 200, name
        assert img[..., :3].std() > 0.05, name                                # not a blank canvas
    # The subprocess (config file + --set overrides) reproduces an in-process run exactly.
    cfg = with_mismatch(config.load(ROOT / "config" / "default.yaml", SHORT))
    one = run_controller(with_kind(cfg, "mpc_ha_reference"), None)
    col = {h.split(" [")[0]: i for i, h in enumerate(header)}
    row = body[KINDS.index("mpc_ha_reference")]
    for key in ("e_rms_x_all", "u_rms_all", "du_rms_during", "tv_after"):
        assert float(row[col[key]]) == pytest.approx(one.metrics[key], rel=1e-12), key


def test_tradeoff_sweep_limit_case(comparison) -> None:
    """Q_dU = 0 turns the proposed law into the conventional MPC (paper §VI-B): same run."""
    _, design, _ = comparison
    cfg = with_mismatch(config.load(None, SHORT))
    rows = tradeoff(cfg, design, q_u=(cfg.controller.q_u[0],), q_du=(0.0, 1e-2), progress=False)
    mpc, ref0, ref_big = rows
    assert (mpc["kind"], ref0["param"], ref0["value"]) == ("mpc", "q_du", 0.0)
    for key in ("e_rms_x_all", "e_max_y_all", "u_rms_all", "du_rms_during", "tv_all"):
        assert ref0[key] == pytest.approx(mpc[key], rel=1e-6), key
    # A large Q_dU pulls toward the static H_a law: a much larger tracking error.
    assert ref_big["e_rms_x_all"] > 3.0 * mpc["e_rms_x_all"]


def test_cli_rejects_unknown_kind(tmp_path: Path) -> None:
    proc = _run_cli(tmp_path / "x", "--kinds", "mpc,bogus")
    assert proc.returncode == 2 and "--kinds" in proc.stderr and "Traceback" not in proc.stderr


def test_tuning_search_on_a_short_calibration_run(comparison) -> None:
    from rtctrl.compare.tuning import calibration_config, criterion, tune, with_tuned

    _, design, _ = comparison
    cfg = with_mismatch(config.load(None, SHORT))
    res = tune(cfg, design)
    first = res.evaluations[0]
    # The search starts at the conventional MPC's weights: mpc_tuned with them is the same
    # controller on the same calibration run, so J = 1 + 1 + 1 exactly.
    assert first["log10_q_u"] == pytest.approx(math.log10(cfg.controller.q_u[0]))
    assert first["J"] == pytest.approx(3.0, abs=1e-12)
    assert res.criterion <= 3.0 and res.criterion == min(e["J"] for e in res.evaluations)
    assert 3 <= len(res.evaluations) <= 40
    # The calibration used another disturbance sequence than the comparison.
    cal = calibration_config(cfg)
    assert cal.disturbance.seed != cfg.disturbance.seed and res.seed == cal.disturbance.seed
    # The snippet is valid configuration for the controller.tuned keys.
    snippet = yaml.safe_load(res.yaml_snippet())
    tuned = snippet["controller"]["tuned"]
    loaded = config.load(None, [f"controller.tuned.q_yr={tuned['q_yr']}", f"controller.tuned.q_u={tuned['q_u']}"])
    assert loaded.controller.tuned.q_yr == pytest.approx(res.q_yr, rel=1e-3)
    assert loaded.controller.tuned.q_u == pytest.approx(res.q_u, rel=1e-3)
    # Re-running the best weights reproduces the reported criterion (deterministic runs).
    c = with_tuned(with_kind(cal, "mpc_tuned"), res.q_yr, res.q_u)
    assert (c.controller.tuned.q_yr, c.controller.tuned.q_u) == (res.q_yr, res.q_u)
    again = run_controller(c, design).metrics
    assert criterion(again, res.baseline) == pytest.approx(res.criterion, rel=1e-9)


def test_cli_compare_that_cannot_write_its_outputs_is_one_line(tmp_path: Path) -> None:
    """Was (an independent test, 18 Dec): a write error in the outputs (here the file-size limit, as a full
    disk or a read-only folder) was an OSError traceback."""
    import resource

    out = tmp_path / "cmp"
    proc = subprocess.run([sys.executable, "-m", "rtctrl", "compare", "--out", str(out), "--kinds", "computed_torque",
                           "--duration", "0.2", "--no-progress"], cwd=ROOT, capture_output=True, text=True, timeout=300,
                          preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (5120, 5120)))
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.strip().splitlines()[-1] == f"rtctrl: error: cannot write into {out}: File too large"
