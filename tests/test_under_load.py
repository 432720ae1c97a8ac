"""Degrade, don't die: the daemon beside two CPU hogs completes its trajectory (real subprocesses).

The default configuration (skip overrun, command-age rule, anytime fallback), no sched_fifo.
The loaded run may skip deadlines and fall back to the static law, but it must complete its
trajectory (exit 0) and report what it gave up. How much tracking that costs is measured,
beside a run without hogs, by ``benchmarks/bench_load.py`` (docs/benchmarks.md: it is far
more than 2x under SCHED_OTHER on this VM).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HOG = "while True: pass"


def _daemon(summary: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    cmd = [sys.executable, "-m", "rtctrl", "run", "--config", str(ROOT / "config" / "default.yaml"),
           "--duration", "7", "--summary-json", str(summary),
           "--set", "recording.enabled=false", "--set", "telemetry.enabled=false"]
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)


def test_the_daemon_completes_the_trajectory_beside_two_cpu_hogs(tmp_path):
    load = os.getloadavg()[0]
    if load > 1.5:   # the promise is about two hogs on two cores, not about two more beside others
        pytest.skip(f"the machine is already loaded (load average {load:.1f}); this test brings its own two hogs")
    hogs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(2)]
    try:
        loaded = _daemon(tmp_path / "loaded.json")
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()
    assert loaded.returncode == 0, loaded.stdout + loaded.stderr
    s = json.loads((tmp_path / "loaded.json").read_text())
    assert s["reason"] == "completed"
    for key in ("misses", "skipped", "fallbacks", "command_age_max"):
        assert key in s["stats"], key                     # reported, whatever their values
    assert "stalls" in s and "fallbacks" in loaded.stdout
    assert s["stats"]["command_age_max"] <= 0.1 and s["safety"] == 0
