"""Figures and progress output of the CLI: ``--dpi``, the figures' labels, units and deadline
line (read back from the drawn matplotlib figures), the progress bar only on a terminal (a real
pseudo-terminal, and a pipe)."""
from __future__ import annotations

import fcntl
import os
import pty
import struct
import subprocess
import sys
import termios
from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure
from matplotlib.image import imread

from recording_fixtures import record_file, synthetic_records
from rtctrl import config
from rtctrl.compare import figures
from rtctrl.compare.runner import RunsProgress
from rtctrl.model import Robot

ROOT = Path(__file__).resolve().parents[1]
SHORT = ("trajectory.t_start=0.1", "trajectory.duration=0.6", "trajectory.t_end=0.8",
         "trajectory.amp_x=0.003", "trajectory.amp_y=0.005",
         "disturbance.window_start=0.4", "disturbance.window_end=0.6")


@pytest.fixture
def drawn(monkeypatch):
    """Every figure saved while the test runs, drawn (so tick offsets are computed)."""
    saved: list[Figure] = []
    original = Figure.savefig

    def keep(fig, *args, **kwargs):
        saved.append(fig)
        return original(fig, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", keep)
    return saved


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def test_plot_timing_panel_has_the_deadline_and_no_offset(tmp_path, drawn):
    from rtctrl.recording import plot_recording, read_recording

    rec = synthetic_records(800, t0=12345.0)                 # loop clock times as CLOCK_MONOTONIC gives them
    record_file(tmp_path / "r.mcap", rec)
    plot_recording(read_recording(tmp_path / "r.mcap"), tmp_path / "r.png", dpi=50)
    (fig,) = drawn
    timing = fig.axes[3]
    labels = [line.get_label() for line in timing.get_lines()]
    assert "deadline: 1 period = 2000 µs" in labels
    deadline = timing.get_lines()[labels.index("deadline: 1 period = 2000 µs")]
    assert np.allclose(deadline.get_ydata(), 2000.0)
    assert timing.get_ylabel() == "time after the deadline [µs]"
    for ax in fig.axes:
        assert ax.yaxis.get_offset_text().get_text() == "", ax.get_ylabel()
    done = next(line for line in timing.get_lines() if line.get_label().startswith("write done"))
    assert np.allclose(done.get_ydata(), (rec["lateness"] + rec["d_total"]) * 1e6)
    missed = next(line for line in timing.get_lines() if line.get_label().startswith("missed"))
    assert len(missed.get_xdata()) == int(rec["missed"].sum()) > 0   # the marks are the late writes


def test_plot_dpi_sets_the_pixel_size(tmp_path):
    record_file(tmp_path / "r.mcap", synthetic_records(300))
    out = tmp_path / "r40.png"
    proc = subprocess.run([sys.executable, "-m", "rtctrl", "plot", str(tmp_path / "r.mcap"), "-o", str(out),
                           "--dpi", "40"], cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == f"wrote {out}", proc.stderr
    assert imread(out).shape[:2] == (11 * 40, 10 * 40)        # 10 x 11 in (the default 110 dpi: 1100 x 1210)
    bad = subprocess.run([sys.executable, "-m", "rtctrl", "plot", "x.mcap", "--dpi", "5"], cwd=tmp_path,
                         env=_env(), capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--dpi: must be 10..1200, got 5" in bad.stderr


def test_workspace_and_disturbance_have_labels_and_units(tmp_path, drawn):
    cfg = config.default()
    robot = Robot(cfg.robot)
    t = np.linspace(0, 1, 50)
    ref = np.stack([0.05 * np.sin(2 * np.pi * t), 0.08 * np.cos(np.pi * t)], axis=1)
    figures.plot_workspace(tmp_path / "w.png", robot, ref, {"mpc": ref + 1e-4})
    w = np.random.default_rng(0).normal(size=(500, 4))
    figures.plot_disturbance(tmp_path / "d.png", w, 0.002, (0.4, 0.6), sigma_a=0.05, sigma_y=2e-4)
    work, dist = drawn
    for ax in work.axes:
        assert ax.get_xlabel().startswith("x [m") and ax.get_ylabel().startswith("y [m"), ax.get_title()
    units = [ax.get_ylabel() for ax in dist.axes]
    assert units == ["acceleration x [m/s²]", "acceleration y [m/s²]", "meas. noise x [mm]", "meas. noise y [mm]"]
    # the curves are the plant's quantities: sigma_a w_a (m/s^2) and sigma_y w_y (mm)
    assert np.allclose(dist.axes[0].get_lines()[0].get_ydata(), 0.05 * w[:, 0])
    assert np.allclose(dist.axes[3].get_lines()[0].get_ydata(), 2e-4 * 1e3 * w[:, 3])


def _compare(out: Path, *extra: str, stderr) -> subprocess.Popen:
    args = [sys.executable, "-m", "rtctrl", "compare", "--out", str(out), "--kinds", "computed_torque", *extra]
    for item in SHORT:
        args += ["--set", item]
    return subprocess.Popen(args, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=stderr)


def test_compare_draws_its_bar_on_a_terminal_only_and_honours_dpi(tmp_path):
    main, side = pty.openpty()
    fcntl.ioctl(side, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))   # a terminal 100 columns wide
    proc = _compare(tmp_path / "tty", "--dpi", "40", stderr=side)
    os.close(side)
    shown = b""
    while True:
        try:
            chunk = os.read(main, 4096)
        except OSError:                      # EIO: the child closed the terminal
            break
        if not chunk:
            break
        shown += chunk
    os.close(main)
    proc.communicate(timeout=300)
    assert proc.returncode == 0, shown.decode(errors="replace")
    text = shown.decode()
    assert "\r" in text and "compare: 100%" in text and "cycle/s" in text and "computed_torque" in text
    # --dpi 40: workspace.png is 9 x 4.6 in
    assert imread(tmp_path / "tty" / "workspace.png").shape[:2] == (round(4.6 * 40), 9 * 40)

    # into a pipe (a log file, CI): nothing at all, not even the final line (test_compare.py runs the CLI so)
    read_end, write_end = os.pipe()
    with os.fdopen(write_end, "w") as stream:
        bar = RunsProgress(1000, stream)
        bar.start("mpc")
        bar.finish_run(1000)
        bar.close()
    with os.fdopen(read_end) as pipe:
        assert pipe.read() == ""


def test_the_reading_bar_is_drawn_on_a_terminal_only():
    """rtctrl.progress.ProgressBar as ``stats`` and ``plot`` use it: a total learnt on the way; on a
    terminal it draws (and ends at 100 %), into a pipe nothing at all."""
    from rtctrl.progress import ProgressBar

    main, side = pty.openpty()
    fcntl.ioctl(side, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))   # 100 columns wide
    with os.fdopen(side, "w") as terminal:
        bar = ProgressBar(0, terminal, desc="reading", unit="msg")
        bar.to(4096, 10000)
        bar.to(10000, 10000)
        bar.close()
    shown = b""
    while True:
        try:
            chunk = os.read(main, 4096)
        except OSError:                      # EIO: the terminal's other end is closed
            break
        if not chunk:
            break
        shown += chunk
    os.close(main)
    shown = shown.decode()
    assert "reading: 100%" in shown and "10000/10000" in shown
    read_end, write_end = os.pipe()
    with os.fdopen(write_end, "w") as stream:
        bar = ProgressBar(0, stream, desc="reading", unit="msg")
        bar.to(10000, 10000)
        bar.close()
    with os.fdopen(read_end) as pipe:
        assert pipe.read() == ""
