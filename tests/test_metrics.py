"""rtctrl.metrics against hand-computed values and a plain-Python re-implementation."""
from __future__ import annotations

import math

import numpy as np
import pytest

from rtctrl.record import new_records
from rtctrl.metrics import METRICS, PHASES, disturbance_window, format_table, metric_keys, tracking_metrics
from rtctrl.model.settings import DisturbanceConfig


def _hand_records() -> np.ndarray:
    """6 cycles at Ts = 0.5 s; window [1, 2) s -> before {0,1}, during {2,3}, after {4,5}."""
    rec = new_records(6)
    rec["cycle"] = np.arange(6)
    rec["r"] = [0.01, -0.02]                                  # a constant offset, cancelled below
    rec["y"][:, 0] = 0.01 + 1e-3 * np.array([1, -1, 3, -3, 0, 0])
    rec["y"][:, 1] = -0.02 + 1e-3 * np.array([0, 0, 0, 4, 0, 2])
    rec["u"][:, 0] = [0, 1, 1, 3, 3, 3]                       # drives 2..4 stay at 0
    return rec


def test_hand_computed_values() -> None:
    m = tracking_metrics(_hand_records(), 0.5, (1.0, 2.0))
    expected = {
        # errors in mm: x = [1,-1 | 3,-3 | 0,0], y = [0,0 | 0,4 | 0,2]
        "e_rms_x_before": 1.0, "e_rms_x_during": 3.0, "e_rms_x_after": 0.0,
        "e_rms_x_all": math.sqrt(20 / 6), "e_max_x_all": 3.0,
        "e_rms_y_before": 0.0, "e_rms_y_during": math.sqrt(8.0), "e_rms_y_after": math.sqrt(2.0),
        "e_max_y_during": 4.0, "e_max_y_after": 2.0, "e_max_y_all": 4.0,
        # |e|^2 = [1, 1 | 9, 25 | 0, 4]
        "e_norm_rms_before": 1.0, "e_norm_rms_during": math.sqrt(17.0), "e_norm_rms_after": math.sqrt(2.0),
        "e_norm_rms_all": math.sqrt(40 / 6), "e_norm_max_during": 5.0, "e_norm_max_all": 5.0,
        # torques: 4 drives, only drive 1 non-zero: [0,1 | 1,3 | 3,3]
        "u_rms_before": math.sqrt(1 / 8), "u_rms_during": math.sqrt(10 / 8), "u_rms_after": 1.5,
        "u_rms_all": math.sqrt(29 / 24), "u_max_before": 1.0, "u_max_all": 3.0,
        # increments of cycles 1..5: [1 | 0, 2 | 0, 0]; cycle 0 has no predecessor
        "du_rms_before": 0.5, "du_rms_during": math.sqrt(4 / 8), "du_rms_after": 0.0,
        "du_rms_all": math.sqrt(5 / 20),
        "tv_before": 1.0, "tv_during": 2.0, "tv_after": 0.0, "tv_all": 3.0,
    }
    for key, value in expected.items():
        assert m[key] == pytest.approx(value, abs=1e-9), key
    assert sorted(m) == sorted(metric_keys())


def _reference_metrics(rec: np.ndarray, Ts: float, window: tuple[float, float]) -> dict[str, float]:
    """Plain-Python loops over the raw arrays (independent of rtctrl.metrics)."""
    t_a, t_b = window
    out = {}
    for phase in PHASES:
        idx = [i for i in range(len(rec))
               if phase == "all"
               or (phase == "before" and rec["cycle"][i] * Ts < t_a)
               or (phase == "during" and t_a <= rec["cycle"][i] * Ts < t_b)
               or (phase == "after" and rec["cycle"][i] * Ts >= t_b)]
        ex = [1e3 * (rec["y"][i][0] - rec["r"][i][0]) for i in idx]
        ey = [1e3 * (rec["y"][i][1] - rec["r"][i][1]) for i in idx]
        us = [float(rec["u"][i][j]) for i in idx for j in range(4)]
        dus = [float(rec["u"][i][j] - rec["u"][i - 1][j]) for i in idx for j in range(4)
               if i > 0 and rec["cycle"][i] - rec["cycle"][i - 1] == 1]
        out[f"e_rms_x_{phase}"] = math.sqrt(sum(v * v for v in ex) / len(ex))
        out[f"e_rms_y_{phase}"] = math.sqrt(sum(v * v for v in ey) / len(ey))
        out[f"e_max_x_{phase}"] = max(abs(v) for v in ex)
        out[f"e_max_y_{phase}"] = max(abs(v) for v in ey)
        out[f"e_norm_rms_{phase}"] = math.sqrt(sum(a * a + b * b for a, b in zip(ex, ey)) / len(ex))
        out[f"e_norm_max_{phase}"] = max(math.sqrt(a * a + b * b) for a, b in zip(ex, ey))
        out[f"u_rms_{phase}"] = math.sqrt(sum(v * v for v in us) / len(us))
        out[f"u_max_{phase}"] = max(abs(v) for v in us)
        out[f"du_rms_{phase}"] = math.sqrt(sum(v * v for v in dus) / len(dus))
        out[f"tv_{phase}"] = sum(abs(v) for v in dus)
    return out


def test_random_records_match_plain_python_with_gaps() -> None:
    rng = np.random.default_rng(7)
    n = 400
    rec = new_records(n)
    cycle = np.arange(n) + np.cumsum(rng.random(n) < 0.05)   # a few skipped deadlines
    rec["cycle"] = cycle
    rec["y"] = rng.normal(scale=1e-3, size=(n, 2))
    rec["r"] = rng.normal(scale=1e-3, size=(n, 2))
    rec["u"] = rng.normal(scale=0.1, size=(n, 4))
    Ts, window = 0.01, (1.0, 2.5)
    got = tracking_metrics(rec, Ts, window)
    ref = _reference_metrics(rec, Ts, window)
    for key in ref:
        assert got[key] == pytest.approx(ref[key], rel=1e-12), key
    # The gaps matter: ignoring them would change the increments.
    rec_nogap = rec.copy()
    rec_nogap["cycle"] = np.arange(n)
    assert tracking_metrics(rec_nogap, Ts, None)["tv_all"] > got["tv_all"]


def test_position_override_and_no_window() -> None:
    rec = _hand_records()
    truth = np.array(rec["r"]) + 2e-3                          # true position 2 mm off in x and y
    m = tracking_metrics(rec, 0.5, None, position=truth)
    assert m["e_rms_x_all"] == pytest.approx(2.0) and m["e_max_y_all"] == pytest.approx(2.0)
    assert all(math.isnan(m[f"{name}_{ph}"]) for name, _, _ in METRICS for ph in PHASES[1:])
    # Sample times override cycle * period: shifting every time by one period moves the
    # window by one cycle, so cycle 1 becomes "during" (error -1 mm) and cycle 3 "after".
    shifted = tracking_metrics(rec, 0.5, (1.0, 2.0), t=rec["cycle"] * 0.5 + 0.5)
    assert shifted["e_rms_x_during"] == pytest.approx(math.sqrt((1 + 9) / 2))
    assert shifted["e_max_y_after"] == pytest.approx(4.0)
    with pytest.raises(ValueError, match="shape"):
        tracking_metrics(rec, 0.5, None, position=truth[:3])
    with pytest.raises(ValueError, match="non-empty"):
        tracking_metrics(rec[:0], 0.5, None)


def test_norm_metrics_are_the_hypot_of_the_per_output_ones() -> None:
    """Limit relation: mean |e|^2 = mean e_x^2 + mean e_y^2, so e_norm_rms = hypot(e_rms_x, e_rms_y)."""
    rng = np.random.default_rng(3)
    rec = new_records(300)
    rec["cycle"] = np.arange(300)
    rec["y"] = rng.normal(scale=1e-3, size=(300, 2))
    m = tracking_metrics(rec, 0.01, (1.0, 2.0))
    for phase in PHASES:
        assert m[f"e_norm_rms_{phase}"] == pytest.approx(math.hypot(m[f"e_rms_x_{phase}"], m[f"e_rms_y_{phase}"]),
                                                         rel=1e-12)
        assert max(m[f"e_max_x_{phase}"], m[f"e_max_y_{phase}"]) <= m[f"e_norm_max_{phase}"] \
            <= math.hypot(m[f"e_max_x_{phase}"], m[f"e_max_y_{phase}"])


def test_disturbance_window_of_a_section() -> None:
    d = DisturbanceConfig(window_start=1.5, window_end=2.0, gain=3.0)
    assert disturbance_window(d) == (1.5, 2.0)
    for off in (DisturbanceConfig(enabled=False), DisturbanceConfig(gain=1.0),
                DisturbanceConfig(window_start=2.0, window_end=2.0)):
        assert disturbance_window(off) is None


def test_format_table_prints_every_metric_of_the_non_empty_phases() -> None:
    m = tracking_metrics(_hand_records(), 0.5, (1.0, 2.0))
    lines = format_table(m)
    assert lines[0].split() == ["phase", *(name for name, _, _ in METRICS)]
    assert lines[1].split() == [f"[{unit}]" for _, unit, _ in METRICS]
    rows = {line.split()[0]: [float(v) for v in line.split()[1:]] for line in lines[2:]}
    assert list(rows) == list(PHASES)
    for phase, values in rows.items():
        assert values == [float(f"{m[f'{name}_{phase}']:.5g}") for name, _, _ in METRICS]
    # without a window only the whole run has samples
    assert [line.split()[0] for line in format_table(tracking_metrics(_hand_records(), 0.5, None))[2:]] == ["all"]
