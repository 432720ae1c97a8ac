"""``design.a: auto`` (the level follows the disturbance's mean anisotropy) and ``controller.estimator:
auto`` (the anisotropic filter at a > 0, Kalman at a = 0); the shipped default (config/default.yaml:
coloured forces, both auto)."""
from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from rtctrl import assembly, config
from rtctrl.aniso import cache
from rtctrl.aniso.level import disturbance_mean_anisotropy, resolve_design
from rtctrl.control.factory import gains_from_design
from rtctrl.errors import ConfigError
from rtctrl.model.disturbance import shaping_filter
from rtctrl.model.settings import DisturbanceConfig
from test_disturbance import SS, _spectral_mean_anisotropy

ROOT = Path(__file__).resolve().parents[1]
AUTO = ["design.a=auto", "controller.estimator=auto"]

MODELS = [
    ("ar_forces", DisturbanceConfig(alpha_a=(0.9, 0.9), alpha_y=(0.0, 0.0))),            # the shipped default
    ("ar_mixed", DisturbanceConfig(alpha_a=(0.95, 0.5), alpha_y=(0.0, -0.3), sigma_w=(1.0, 2.0, 0.5, 1.0))),
    ("white_sigma", DisturbanceConfig(model="white", sigma_w=(1.0, 2.0, 0.5, 1.0))),
    ("statespace", DisturbanceConfig(model="statespace", **SS)),
]


@pytest.mark.parametrize("label, dist", MODELS, ids=[m[0] for m in MODELS])
def test_auto_resolves_to_the_mean_anisotropy_by_the_spectral_route(label, dist):
    cfg = dataclasses.replace(config.load(None, AUTO), disturbance=dist)
    r = assembly.resolved(cfg)
    spectral, _ = _spectral_mean_anisotropy(shaping_filter(dist))
    assert r.design.a == pytest.approx(spectral, rel=1e-6)
    assert r.design.a > 0.05 and r.controller.estimator == "design"
    assert cfg.design.a == "auto"                                  # the configuration itself keeps auto
    # the undisturbed twin of a study run (enabled false) gets the same design
    off = dataclasses.replace(cfg, disturbance=dataclasses.replace(dist, enabled=False, gain=1.0))
    assert assembly.resolved(off).design == r.design


def test_white_noise_resolves_to_the_h2_member_and_kalman():
    for dist in (DisturbanceConfig(model="white", alpha=0.9), DisturbanceConfig(alpha_a=())):   # ar, alpha 0
        r = assembly.resolved(dataclasses.replace(config.load(None, AUTO), disturbance=dist))
        assert r.design.a == 0.0 and not math.copysign(1.0, r.design.a) < 0          # exactly +0
        assert r.controller.estimator == "kalman"
    # numbers and the explicit estimators are left alone (the same object: nothing resolved)
    cfg = config.load(None, ["controller.estimator=design", "design.a=0.5"])
    assert assembly.resolved(cfg) is cfg


def test_auto_with_the_worst_case_is_refused_naming_design_a():
    cfg = config.load(None, ["design.a=auto", "disturbance.model=worst_case:h2"])
    for call in (lambda: assembly.resolved(cfg), lambda: assembly.disturbance_filter(cfg),
                 lambda: disturbance_mean_anisotropy(cfg.disturbance)):
        with pytest.raises(ConfigError) as err:
            call()
        assert err.value.key == "design.a" and "worst_case" in err.value.reason
    with pytest.raises(ConfigError) as err:
        _ = cfg.design.level
    assert err.value.key == "design.a" and "not resolved" in err.value.reason


@pytest.mark.parametrize("override, key, words", [
    ("design.a=automatic", "design.a", "auto"),
    ("design.a=-0.1", "design.a", ">= 0"),
    ("design.a=[1]", "design.a", "number"),
    ("controller.estimator=anisotropic", "controller.estimator", "auto, design, kalman"),
])
def test_config_values_and_errors(override, key, words):
    with pytest.raises(ConfigError) as err:
        config.load(None, [override])
    assert err.value.key == key and words in err.value.reason
    assert config.load(None, ["design.a=0"]).design.a == 0.0            # a = 0: the H2 member, allowed
    assert config.load(None, AUTO).controller.estimator == "auto"


def test_the_default_config_round_trips_through_config_show(tmp_path):
    shown = subprocess.run([sys.executable, "-m", "rtctrl", "config", "show", "default"], cwd=ROOT,
                           capture_output=True, text=True, timeout=120)
    assert shown.returncode == 0, shown.stderr
    path = tmp_path / "mine.yaml"
    path.write_text(shown.stdout)
    cfg = config.load(path)
    assert cfg == config.load("default") == config.load(ROOT / "config" / "default.yaml")
    assert (cfg.design.a, cfg.controller.estimator) == ("auto", "auto")
    # the whole configuration as YAML (what a recording's metadata holds) loads back equal, auto kept
    dumped = tmp_path / "dumped.yaml"
    dumped.write_text(yaml.safe_dump(cfg.to_dict()))
    assert config.load(dumped) == cfg
    r = assembly.resolved(cfg)
    assert r.design.a == pytest.approx(-math.log(1 - 0.81), rel=1e-12)          # AR(1) closed form
    assert r.controller.estimator == "design" and cfg.disturbance.base_model == "ar"


def test_estimator_auto_picks_the_design_filter_at_a_positive_level_and_kalman_at_zero():
    cfg = config.load(None, ["design.a=0.5"])                                    # estimator auto
    design = assembly.load_design(cfg, needed={("ha", "reference"), ("ha", "filter")})
    at_a = gains_from_design(cfg.controller, design)
    assert np.array_equal(at_a.H, design.filters["ha"].H)
    assert not np.allclose(at_a.H, design.kalman.H)
    at_0 = gains_from_design(cfg.controller, dataclasses.replace(design, a=0.0))
    assert np.array_equal(at_0.H, design.kalman.H)
    assert ("ha", "filter") in assembly.design_needs(cfg.controller)             # auto unresolved: may need it
    assert assembly.Assembly(cfg).cfg.controller.estimator == "design"


def test_the_design_cache_keys_on_the_resolved_level():
    from rtctrl.aniso.robot_design import design_key, robot_plant
    from rtctrl.model import Robot

    cfg = config.load("default")
    r = assembly.resolved(cfg)
    plant = robot_plant(Robot(cfg.robot), cfg.loop.period, r.design, cfg.disturbance)
    level = -math.log(1 - 0.81)
    assert design_key(r.design, plant) == design_key(dataclasses.replace(cfg.design, a=level), plant)
    other = resolve_design(cfg.design, dataclasses.replace(cfg.disturbance, alpha_a=(0.5, 0.5)))
    assert design_key(other, plant) != design_key(r.design, plant)
    with pytest.raises(cache.CacheError, match=r"settings\.a is 'auto', not resolved"):
        design_key(cfg.design, plant)


def test_the_ha_design_at_level_zero_is_the_h2_design(tmp_path):
    cfg = config.load(None, AUTO + ["disturbance.model=white", f"design.cache_dir={tmp_path}"])
    design = assembly.load_design(cfg, needed={("ha", "reference"), ("h2", "reference")})
    assert design.a == 0.0
    assert np.array_equal(design.reference["ha"].K_x, design.reference["h2"].K_x)
    assert np.array_equal(design.reference["ha"].K_r, design.reference["h2"].K_r)
