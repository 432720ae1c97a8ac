"""1 kHz (issue 12, item 5): the designs at loop.period = 0.001, only the designs a
controller uses, the daemon at 1 ms on the sim backend, and the CAN bus budget.

* The H∞ output-feedback design failed at 1 ms in every H2-scaled formulation (Clarabel:
  insufficient progress); with the output scale matched to the H∞ level
  (:func:`rtctrl.aniso.synthesis.matched_scaling`) it is certified (γ = achieved to rtol).
* :func:`rtctrl.assembly.design_needs` names the designs a controller reads; checked here
  against :func:`rtctrl.control.factory.gains_from_design` itself (sufficient and necessary).
* The bus: 1 kHz does not fit classical CAN at 1 Mbit/s (docs/drives-and-can.md).
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from control_fixtures import real_design
from drivers.canopen402 import objects as ob
from drivers.canopen402.bus import cycle_budget
from rtctrl import config
from rtctrl.aniso.classical import kalman, lqr
from rtctrl.aniso.norms import hinf_norm
from rtctrl.aniso.robot_design import ALL
from rtctrl.aniso.synthesis import output_feedback_closed_loop
from rtctrl.assembly import design_needs, load_design
from rtctrl.control.factory import gains_from_design
from rtctrl.control.settings import KINDS
from rtctrl.errors import ConfigError, ControlError
from timing_fixtures import LIFTED_TIMING

ROOT = Path(__file__).resolve().parents[1]


def _cfg(cache_dir: Path, *overrides: str):
    return config.load(None, ["loop.period=0.001", f"design.cache_dir={cache_dir}", *overrides])


def test_1ms_design_only_what_is_needed_then_the_hinf_output_feedback(tmp_path):
    cfg = _cfg(tmp_path)
    lines: list[str] = []
    need = design_needs(cfg.controller)
    assert need == {("ha", "reference"), ("ha", "filter")}    # the default kind, its H_a filter (auto)
    d = load_design(cfg, lines.append, needed=need)
    assert d.covers() == need and d.Ts == 0.001
    assert not any("output_feedback" in ln for ln in lines)   # nothing else was solved
    # the design that failed at 1 ms before: solved now, alone, the cached one kept
    lines.clear()
    more = load_design(cfg, lines.append, needed={("hinf", "output_feedback"), ("hinf", "reference")})
    assert any("lacks hinf reference, hinf output_feedback" in ln for ln in lines)
    assert more.covers() == need | {("hinf", "output_feedback"), ("hinf", "reference")}
    np.testing.assert_array_equal(more.reference["ha"].K_x, d.reference["ha"].K_x)
    rec = more.output_feedback["hinf"].record
    assert rec.status == "optimal" and abs(rec.relative_gap) <= cfg.design.rtol
    assert "matched-scaled" in rec.formulation
    # independent bounds on the H∞ optimum: no output feedback beats the state-feedback optimum,
    # and the optimum is at least as good as the LQG controller the scaling starts from
    plant = more.plant
    K, _ = lqr(plant)
    H = kalman(plant).H
    lqg = hinf_norm(output_feedback_closed_loop(plant, plant.A + plant.B_u @ K - H @ plant.C_y, H, K,
                                                np.zeros((4, 2))))
    sf = more.reference["hinf"].record.achieved
    assert sf * (1 - 1e-5) <= rec.achieved <= lqg
    # the stored entry holds the union: a later run loads it without solving
    lines.clear()
    again = load_design(cfg, lines.append, needed={("hinf", "output_feedback")})
    assert again.from_cache and any("no solve" in ln for ln in lines)


@pytest.mark.parametrize("estimator", ["kalman", "design"])
def test_design_needs_are_what_the_factory_reads(estimator):
    cfg0, full = real_design()
    assert full.covers() == set(ALL)
    tables = {"reference": "reference", "output_feedback": "output_feedback", "filter": "filters"}

    def only(pairs):
        return dataclasses.replace(full, **{attr: {k: v for k, v in getattr(full, attr).items() if (k, p) in pairs}
                                            for p, attr in tables.items()})
    for kind, spec in KINDS.items():
        cc = dataclasses.replace(cfg0.controller, kind=kind, estimator=estimator)
        need = design_needs(cc)
        if not spec.design:
            assert need == frozenset()
            continue
        gains_from_design(cc, only(need))                     # sufficient
        for pair in need:                                     # and necessary
            with pytest.raises(ControlError, match=pair[0]):
                gains_from_design(cc, only(need - {pair}))


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def test_daemon_runs_at_1ms_on_the_sim_backend(tmp_path):
    # timing limits lifted (timing_fixtures.py); what is tested is that the 1 ms configuration
    # designs, builds and runs to its end
    summary = tmp_path / "s.json"
    cmd = [sys.executable, "-m", "rtctrl", "run", "--set", "loop.period=0.001", "--duration", "2",
           "--summary-json", str(summary)]
    for s in (f"design.cache_dir={tmp_path}", *LIFTED_TIMING, "recording.enabled=false", "telemetry.enabled=false"):
        cmd += ["--set", s]
    done = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    out = json.loads(summary.read_text())
    assert out["reason"] == "completed"
    # only the default kind's designs were solved and stored: its reference law and its H_a filter
    meta = json.loads(next(tmp_path.glob("design-*.json")).read_text())
    assert {(r["kind"], r["problem"]) for r in meta["records"]} == {("ha", "reference"), ("ha", "filter")}
    assert meta["Ts"] == 0.001


def test_a_needed_design_that_fails_stops_the_daemon_with_one_line(tmp_path):
    # unscaled, the H∞ state-feedback design is not certified at 1 ms (gamma/achieved - 1 = 7e-2 .. 0.4)
    cmd = [sys.executable, "-m", "rtctrl", "run", "--set", "loop.period=0.001", "--duration", "1",
           "--set", "controller.kind=hinf", "--set", "design.scaling=false",
           "--set", f"design.cache_dir={tmp_path}", "--set", "recording.enabled=false",
           "--set", "telemetry.enabled=false"]
    done = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=600)
    assert done.returncode == 1
    errors = [ln for ln in done.stderr.splitlines() if ln.startswith("rtctrl: error:")]
    assert len(errors) == 1, done.stderr
    assert errors[0].startswith("rtctrl: error: design hinf reference failed at Ts = 0.001 s in every formulation")
    assert "drives enabled" not in done.stdout + done.stderr


#: worst-case bits of one cycle's frames, counted as in docs/drives-and-can.md: SYNC 55, RPDO1
#: (5 bytes) 105, TPDO1 (8 bytes) 135, heartbeat (1 byte) 65 every 0.1 s from each drive
DOC_BITS = {0.001: 55 + 4 * (105 + 135) + 4 * 0.001 / 0.1 * 65, 0.002: 55 + 4 * (105 + 135) + 4 * 0.002 / 0.1 * 65}


def test_bus_budget_refuses_1khz_on_classical_1mbit_can():
    d = config.default().drives
    assert (ob.pdo_struct(ob.RPDO1_MAPPING).size, ob.pdo_struct(ob.TPDO1_MAPPING).size) == (5, 8)
    for period, bits in DOC_BITS.items():
        b = cycle_budget(period, 1_000_000, 4, 5, 8, d.heartbeat_producer)
        assert math.isclose(b.bits, bits, rel_tol=1e-12)
    assert math.isclose(DOC_BITS[0.001], 1017.6)
    # within bus_load_max of 1 ms the frames need 1.70 Mbit/s: beyond classical CAN's 1 Mbit/s
    needed = DOC_BITS[0.001] / (d.bus_load_max * 0.001)
    assert 1.69e6 < needed < 1.70e6 and d.bitrate == 1_000_000
    with pytest.raises(ConfigError) as exc:
        config.load(None, ["drives.backend=canopen402", "loop.period=0.001"])
    assert exc.value.key == "loop.period"
    assert "drives.bitrate=1000000" in str(exc.value) and "101.8% of the bus" in str(exc.value)
    with pytest.raises(ConfigError) as exc:                   # no classical bitrate above 1 Mbit/s
        config.load(None, ["drives.backend=canopen402", "loop.period=0.001", "drives.bitrate=2000000"])
    assert "bitrate" in exc.value.key
    assert config.load(None, ["drives.backend=canopen402", "loop.period=0.002"]).loop.period == 0.002
