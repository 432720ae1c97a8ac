"""deploy/: the systemd unit and the control PC's configuration, checked against the daemon they
run: systemd's own verifier, the restart policy against the daemon's exit codes, the real-time
limits against the configuration, the watchdog against the daemon's rule."""
from __future__ import annotations

import configparser
import shutil
import subprocess
from pathlib import Path

import pytest

from rtctrl import config
from rtctrl.commands.run import EXIT_LOST, EXIT_SAFETY

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "deploy" / "rtctrl.service"
EXIT_CONFIG = 2                                  # rtctrl.cli: a ConfigError


def _unit() -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None)   # (repeated After= lines)
    parser.optionxform = str                                           # keys are case-sensitive
    parser.read_string(UNIT.read_text().replace("\\\n", " "))
    return parser


def _seconds(text: str) -> float:
    return float(text.removesuffix("s"))


def test_systemd_accepts_the_unit(tmp_path):
    verify = shutil.which("systemd-analyze")
    if verify is None:
        pytest.skip("systemd-analyze not installed")
    unit = tmp_path / "rtctrl.service"       # the venv's rtctrl does not exist here: any executable will do
    unit.write_text(UNIT.read_text().replace("/opt/rtctrl/bin/rtctrl", shutil.which("true") or "/bin/true"))
    proc = subprocess.run([verify, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "rtctrl.service" not in proc.stderr, proc.stderr


def test_the_restart_policy_never_restarts_after_motion():
    s = _unit()["Service"]
    assert s["Type"] == "notify" and s["Restart"] == "on-failure"
    prevented = s["RestartPreventExitStatus"].split()
    for code in (EXIT_CONFIG, EXIT_SAFETY, EXIT_LOST):
        assert str(code) in prevented, code
    assert "1" not in prevented                  # a start that failed before the drives were enabled: retried
    assert {"SIGABRT", "SIGKILL"} <= set(prevented)   # the watchdog's signal and its escalation
    assert s.get("WatchdogSignal", "SIGABRT") == "SIGABRT"


def test_the_unit_grants_what_the_control_pc_config_asks_for():
    s = _unit()["Service"]
    cfg = config.load(ROOT / "deploy" / "rtctrl.yaml")
    rt = cfg.loop.realtime
    assert rt.sched_fifo and rt.mlockall and cfg.drives.interface == "socketcan" and cfg.telemetry.commands
    assert "CPUSchedulingPolicy" not in s          # the start-up (design solves) is not real time;
    assert int(s["LimitRTPRIO"]) >= rt.priority and s["LimitMEMLOCK"] == "infinity"
    assert set(s["AmbientCapabilities"].split()) == {"CAP_SYS_NICE", "CAP_IPC_LOCK"}
    assert set(s["CapabilityBoundingSet"].split()) == {"CAP_SYS_NICE", "CAP_IPC_LOCK"}
    first, _, last = s["CPUAffinity"].partition("-")
    assert int(first) <= rt.cpu <= int(last or first)       # the loop's CPU is one the unit allows
    # the daemon's rule (rtctrl.commands.run._notifier): the watchdog outlasts a ridden-out stall
    assert _seconds(s["WatchdogSec"]) > 2 * cfg.loop.max_command_age
    assert s["StateDirectory"] == "rtctrl" and "recording.folder=%S/rtctrl/recordings" in s["ExecStart"]
