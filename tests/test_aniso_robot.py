"""The robot's H2 / H∞ / H_a designs at 2 ms: certification, reference law, cache, CLI.

One design run is shared by the module (fixture); the CLI is tested through a
real subprocess with its own temporary cache folder.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import rtctrl.config
from aniso_helpers import hinf_sweep
from rtctrl.aniso import (StateSpace, criterion, filter_error_system, kalman,
                          output_feedback_closed_loop, synthesize_state_feedback)
from rtctrl.aniso.robot_design import KINDS, design_key, load_or_design, robot_plant
from rtctrl.model import Robot

REPO = Path(__file__).resolve().parents[1]


def _cfg(tmp: Path, *more: str):
    """The shipped default with ``more`` overrides, its ``auto`` values resolved (design.a = the
    disturbance's mean anisotropy), as every run sees it."""
    from rtctrl.assembly import resolved

    return resolved(rtctrl.config.load(REPO / "config" / "default.yaml", [f"design.cache_dir={tmp}", *more]))


def _plant(cfg):
    return robot_plant(Robot(cfg.robot), cfg.loop.period, cfg.design, cfg.disturbance)


def _load(cfg, progress=None):
    return load_or_design(cfg.design, _plant(cfg), progress)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("design-cache")


@pytest.fixture(scope="module")
def designs(cache_dir):
    lines: list[str] = []
    d = _load(_cfg(cache_dir), lines.append)
    assert not d.from_cache and any("stored" in ln for ln in lines)
    return d


def test_every_design_is_optimal_and_tight(designs):
    """Clarabel says 'optimal' AND the re-computed norm equals gamma to 1e-5 (spec §10)."""
    assert designs.Ts == 0.002 and np.array_equal(designs.x_op, np.zeros(4))
    recs = designs.records()
    assert len(recs) == 9
    for r in recs:
        assert r.status == "optimal", r
        assert abs(r.gamma / r.achieved - 1) <= 1e-5, r
        assert r.spectral_radius < 1, r


def test_achieved_norms_recomputed_from_the_stored_gains(designs):
    """Rebuild every closed loop from the gains alone and re-analyse it (H∞ also by a sweep)."""
    P = designs.plant
    wgt = 1.0 / np.sqrt(np.diag(designs.kalman.Sigma))      # estimated = state: weighted error
    Pf = P.replace(C_e=wgt[:, None] * P.C_e)
    for kind in KINDS:
        a = {"h2": 0.0, "hinf": math.inf, "ha": designs.a}[kind]
        ref, of, flt = designs.reference[kind], designs.output_feedback[kind], designs.filters[kind]
        sf_cl = StateSpace(P.A + P.B_u @ ref.K_x, P.B_w, P.C_z + P.D_zu @ ref.K_x, P.D_zw)
        of_cl = output_feedback_closed_loop(P, of.A_c, of.B_c, of.C_c, of.D_c)
        f_cl = filter_error_system(Pf, flt.H, wgt[:, None] * flt.G)
        for closed, rec in ((sf_cl, ref.record), (of_cl, of.record), (f_cl, flt.record)):
            val = criterion(closed, a)
            assert val == pytest.approx(rec.achieved, rel=1e-9)
            assert val <= rec.gamma * (1 + 1e-5)
            if kind == "hinf":
                assert hinf_sweep(closed) == pytest.approx(val, rel=1e-7)
    # H∞ is the largest and H2 the smallest criterion of the three state feedbacks
    g = {k: designs.reference[k].record.gamma for k in KINDS}
    assert g["h2"] < g["ha"] < g["hinf"]


def test_unscaled_solver_status_proves_nothing(designs):
    """Without the scaling the SDP data are ~1e-9: the solver's γ is far from the truth."""
    P = designs.plant
    r = synthesize_state_feedback(P, designs.a, scaling=None, delta=None)
    assert not (r.ok and abs(r.relative_gap) <= 1e-5)
    assert r.gamma is None or abs(r.gamma / designs.reference["ha"].record.gamma - 1) > 1e-3


def test_shapes_and_kalman(designs):
    for kind in KINDS:
        ref, of, flt = designs.reference[kind], designs.output_feedback[kind], designs.filters[kind]
        assert ref.K_x.shape == (4, 4) and ref.K_r.shape == (4, 2)
        assert (of.A_c.shape, of.B_c.shape, of.C_c.shape, of.D_c.shape) == ((4, 4), (4, 2), (4, 4), (4, 2))
        assert flt.H.shape == (4, 2) and flt.G.shape == (4, 2)
    k = kalman(designs.plant)
    np.testing.assert_allclose(designs.kalman.H, k.H, rtol=1e-12)
    np.testing.assert_allclose(designs.kalman.G, k.G, rtol=1e-12)
    # the H2 filter LMI is the Kalman filter
    np.testing.assert_allclose(designs.filters["h2"].H, k.H, rtol=0, atol=1e-4 * np.abs(k.H).max())
    np.testing.assert_allclose(designs.filters["h2"].G, k.G, rtol=0, atol=1e-4 * np.abs(k.G).max())


def test_reference_law_unit_dc_gain(designs):
    """G_dc K_r = I, and a simulation of the linear loop settles at y = r.

    reference_gain() guarantees |G_dc K_r - I| <= 1e-9; the closed loops have ρ ~ 0.97-0.99,
    so after 20000 steps (40 s) the transient has decayed far below rounding.
    """
    P = designs.plant
    r = np.array([0.01, -0.02])
    for kind in KINDS:
        ref = designs.reference[kind]
        np.testing.assert_allclose(ref.dc_gain, np.eye(2), rtol=0, atol=1e-9)
        x = np.zeros(4)
        Acl = P.A + P.B_u @ ref.K_x
        for _ in range(20000):
            x = Acl @ x + P.B_u @ (ref.K_r @ r)
        np.testing.assert_allclose(P.C_y @ x, r, rtol=1e-9)
        # u at rest on target is (almost) only internal preload: B_u u ≈ 0
        u_ss = ref.K_x @ x + ref.K_r @ r
        assert np.linalg.norm(P.B_u @ u_ss) < 1e-9


def test_cache_reused_and_corruption_recomputed(designs, cache_dir):
    cfg = _cfg(cache_dir)
    lines: list[str] = []
    again = _load(cfg, lines.append)
    assert again.from_cache and any("no solve" in ln for ln in lines)
    for kind in KINDS:
        np.testing.assert_array_equal(again.reference[kind].K_x, designs.reference[kind].K_x)
        np.testing.assert_array_equal(again.output_feedback[kind].A_c, designs.output_feedback[kind].A_c)
        assert again.filters[kind].record == designs.filters[kind].record
    # a changed setting is a different key: the entry does not match
    other = _cfg(cache_dir, "design.w_u=0.02")
    assert _plant(other).D_zu[2, 0] == 0.02
    assert design_key(other.design, _plant(other)) != designs.key
    # the sample period is the plant's: another period is another key
    faster = _cfg(cache_dir, "loop.period=0.001")
    assert _plant(faster).dt == 0.001 and design_key(faster.design, _plant(faster)) != designs.key
    assert designs.settings["Ts"] == designs.plant.dt == cfg.loop.period
    # corrupt the stored JSON -> recomputed with a message, and stored again
    js = Path(designs.path).with_suffix(".json")
    meta = json.loads(js.read_text())
    meta["records"] = meta["records"][:3]
    js.write_text(json.dumps(meta))
    lines.clear()
    fresh = _load(cfg, lines.append)
    assert not fresh.from_cache
    assert any("unusable" in ln and "recomputing" in ln for ln in lines)
    assert _load(cfg).from_cache


def test_cli_design_solves_then_uses_the_cache(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "rtctrl", "design", "--config", str(REPO / "config" / "default.yaml"),
           "--set", f"design.cache_dir={tmp_path}"]
    first = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr
    assert "stored" in first.stdout and "used cache" not in first.stdout
    for kind in ("h2", "hinf", "ha"):
        assert kind in first.stdout
    assert first.stdout.count("optimal") >= 9
    check = ("import sys, rtctrl.config as C\n"
             "from rtctrl.assembly import load_design\n"
             f"d = load_design(C.load(None, ['design.cache_dir={tmp_path}']))\n"
             "print(d.from_cache, 'cvxpy' in sys.modules)\n")
    second = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stderr
    assert "used cache" in second.stdout and "no solve" in second.stderr
    probe = subprocess.run([sys.executable, "-c", check], cwd=REPO, env=env, capture_output=True,
                           text=True, timeout=300)
    assert probe.stdout.split() == ["True", "False"], probe.stderr   # loaded without cvxpy
    bad = subprocess.run(cmd[:-2] + ["--set", "design.a=-1"], cwd=REPO, env=env, capture_output=True,
                         text=True, timeout=300)
    assert bad.returncode == 2 and "design.a" in bad.stderr
