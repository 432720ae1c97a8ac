"""`rtctrl run` as a real subprocess: sim and HIL (CiA 402 on a virtual CAN bus) backends.

Shortened trajectory (documented in the README): motion 0.1 s .. 1.1 s, run to 1.3 s.
Recording and zenoh telemetry are off except in the recording test (zenoh
off there too: the loopback port would collide with parallel test runs).
"""
from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rtctrl import assembly, config
from rtctrl.commands.run import STOP_SIGNALS
from timing_fixtures import LIFTED_TIMING

ROOT = Path(__file__).resolve().parents[1]
# The timing limits are lifted where timing is not the subject (timing_fixtures.py); the stall rules
# themselves are tested with real stalls below.
LIFTED = [*LIFTED_TIMING,
          "loop.overrun=catch_up",     # every deadline executed: the stepped plants replay exactly
          "controller.anytime=false"]  # the MPC always solves: the same law whatever the machine's load
SHORT = ["trajectory.t_start=0.1", "trajectory.duration=1.0", "trajectory.t_end=1.3", *LIFTED,
         "recording.enabled=false", "telemetry.enabled=false"]
CT = "controller.kind=computed_torque"
HIL = str(ROOT / "config" / "hil-virtual.yaml")
DEFAULT = str(ROOT / "config" / "default.yaml")


def _cmd(config: str, summary: Path, *extra: str, sets=SHORT) -> list[str]:
    cmd = [sys.executable, "-m", "rtctrl", "run", "--config", config, "--summary-json", str(summary)]
    for s in sets:
        cmd += ["--set", s]
    return cmd + list(extra)


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _start(cmd: list[str]) -> subprocess.Popen:
    return subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _operation_enabled(statusword: int) -> bool:
    """CiA 402 statusword pattern xxxx xxxx x01x 0111 = OPERATION ENABLED."""
    return statusword & 0x6F == 0x27


def test_hil_run_completes_the_trajectory_and_tracks_like_the_sim_backend(tmp_path):
    # both daemons at once: two cores, and the loops do not share anything. Without the random
    # disturbance both runs are deterministic: it starts at the enable (the same draw in both), but the
    # robot drifts under it during the start-up gate, whose length is wall time
    calm = [*SHORT, "disturbance.enabled=false"]
    hil = _start(_cmd(HIL, tmp_path / "hil.json", sets=calm))
    sim = _start(_cmd(DEFAULT, tmp_path / "sim.json", sets=calm))
    out_h, err_h = hil.communicate(timeout=60)
    out_s, err_s = sim.communicate(timeout=60)
    assert hil.returncode == 0, err_h
    assert sim.returncode == 0, err_s
    h = json.loads((tmp_path / "hil.json").read_text())
    s = json.loads((tmp_path / "sim.json").read_text())
    for summary, out in ((h, out_h), (s, out_s)):
        assert summary["reason"] == "completed" and summary["cycles"] == 650
        assert "tracking RMS" in out and "deadline misses" in out
        assert summary["final"]["state"] == "INACTIVE" and summary["final_after_shutdown"] == "SHUTDOWN"
        assert summary["final"]["torque"] == [0.0] * 4
    assert h["backend"] == "canopen402" and s["backend"] == "sim"
    assert not any(_operation_enabled(w) for w in h["final"]["drive_status"])
    # same (default) controller and plant; HIL adds torque (1/1000 rated) and encoder (2^20 counts/rev)
    # quantisation and the CAN round trip (measured 6e-5 relative); the estimator only uses the angles
    assert h["controller"] == s["controller"] == "mpc_ha_reference"
    assert h["tracking_rms"] == pytest.approx(s["tracking_rms"], rel=0.01)
    assert s["tracking_rms"] < 0.01


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGQUIT, signal.SIGUSR1])
def test_a_signal_during_motion_ends_disabled_with_zero_torque_and_exit_0(tmp_path, sig):
    long = [*SHORT, "trajectory.duration=20", "trajectory.t_end=25", CT]
    proc = _start(_cmd(HIL, tmp_path / "s.json", sets=long))
    _running(proc)                                # printed once the drives are enabled
    time.sleep(1.0)                               # motion starts at 0.1 s of loop time
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["reason"] == "stopped" and s["stop_reason"] == f"signal {sig.name}"
    assert 0.1 < s["last_cycle"] * 0.002 < 20.0  # stopped during the motion
    assert s["final"]["state"] == "INACTIVE" and s["final"]["torque"] == [0.0] * 4
    assert not any(_operation_enabled(w) for w in s["final"]["drive_status"])
    stops = [e for e in s["events"] if e["kind"] == "stop"]
    assert len(stops) == 1 and stops[0]["text"] == f"signal {sig.name}"


def test_a_recording_folder_that_cannot_be_made_is_one_config_line(tmp_path):
    (tmp_path / "file").write_text("")
    sets = [s for s in SHORT if not s.startswith("recording.")] + [f"recording.folder={tmp_path / 'file' / 'sub'}"]
    proc = _start(_cmd(DEFAULT, tmp_path / "x.json", sets=sets))
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rtctrl: config error: recording.folder: cannot create"), err


def test_a_fatal_fault_exits_non_zero_with_one_clear_line_and_leaves_no_recording(tmp_path):
    # no emulated drives on the bus: nobody answers the boot-up wait. The drives are configured
    # before the recording starts: a failed start leaves no (empty) file for the retention to count
    sets = [s for s in SHORT if not s.startswith("recording.")] + [
        "recording.enabled=true", f"recording.folder={tmp_path / 'rec'}", "recording.keep_files=1"]
    proc = _start(_cmd(HIL, tmp_path / "f.json", "--set", "drives.emulate=none", "--set", "drives.boot_timeout=0.3",
                       sets=[*sets, CT]))
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rtctrl: error: ") and "Traceback" not in err
    assert not (tmp_path / "f.json").exists()
    assert not (tmp_path / "rec").exists() or not any((tmp_path / "rec").iterdir())


_AFTER_THE_RUN = """
import os, signal, sys
from rtctrl import cli
code = cli.main(sys.argv[1:])
ignored = all(signal.getsignal(s) == signal.SIG_IGN for s in (signal.SIGTERM, signal.SIGINT, signal.SIGUSR1))
os.kill(os.getpid(), signal.SIGTERM)            # as a late 'systemctl stop' would, while the interpreter exits
print("ignored" if ignored else "not ignored", flush=True)
sys.exit(code)
"""


def test_a_signal_after_the_run_does_not_change_its_exit_code(tmp_path):
    """Once the run is over (summary printed, exit code decided) the stop signals are ignored: CPython
    puts the default handlers back while it exits, which would turn exit 0 into -15."""
    cmd = _cmd(DEFAULT, tmp_path / "s.json", "--duration", "0.2", sets=[*SHORT, CT])
    proc = subprocess.run([sys.executable, "-c", _AFTER_THE_RUN, *cmd[3:]], cwd=ROOT, env=_env(),
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().endswith("ignored") and "not ignored" not in proc.stdout
    assert json.loads((tmp_path / "s.json").read_text())["reason"] == "completed"


def _running(proc: subprocess.Popen) -> None:
    """Wait (on the daemon's own output, generous bound) until its loop runs."""
    end = time.monotonic() + 90
    for line in proc.stdout:
        if "loop running" in line:
            return
        assert time.monotonic() < end, line
    raise AssertionError(f"the daemon ended before its loop ran: {proc.stderr.read()}")


def _pause(proc: subprocess.Popen, seconds: float) -> None:
    """Stop the daemon (SIGSTOP) for ``seconds`` of wall time, a while into its loop: the
    stimulus, not a wait (the 'loop running' line comes just before the first cycle)."""
    time.sleep(0.3)
    proc.send_signal(signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        proc.send_signal(signal.SIGCONT)


STALL = ["trajectory.t_start=0.1", "trajectory.duration=1.0", "trajectory.t_end=1.3", "loop.gate_seconds=0.2",
         "loop.allow_degraded=true", "recording.enabled=false", "telemetry.enabled=false", CT]


def test_a_stall_beyond_the_command_age_limit_is_a_safety_stop_exit_3_with_one_line(tmp_path):
    proc = _start(_cmd(DEFAULT, tmp_path / "m.json", "--duration", "20", "--set", "loop.max_command_age=0.2",
                       sets=STALL))
    try:
        _running(proc)
        _pause(proc, 0.6)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 3, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rtctrl: safety stop: command_age at cycle "), err
    age_ms = float(lines[0].split("command age ")[1].split(" ms")[0])
    assert age_ms >= 600 and "> 200 ms (loop stalled)" in lines[0]
    s = json.loads((tmp_path / "m.json").read_text())
    assert s["reason"] == "safety" and s["safety_name"] == "command_age"
    # two safe ends, both right after a 600 ms stall: the master's quick stop (INACTIVE), or, when the
    # resumed process stepped the sim drives first, their own drives.command_timeout (200 ms) reaction
    # (FAULT, what real drives on their own clock do during such a stall); zero torque either way
    assert s["final"]["state"] in ("INACTIVE", "FAULT") and s["final"]["torque"] == [0.0] * 4


def test_a_stall_within_the_command_age_limit_is_one_recorded_event(tmp_path):
    proc = _start(_cmd(DEFAULT, tmp_path / "e.json", "--duration", "3", "--set", "loop.max_command_age=0.5",
                       sets=STALL))
    try:
        _running(proc)
        _pause(proc, 0.03)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    s = json.loads((tmp_path / "e.json").read_text())
    stalls = [e for e in s["events"] if e["kind"] == "stall"]
    # every stall counted; an event for each one 25 % longer than any before, others at most every
    # 0.5 s: the longest is among the events to within 25 %
    assert s["reason"] == "completed" and s["stalls"] >= len(stalls) >= 1 and s["stall_max"] >= 0.03
    assert max(e["data"]["gap_s"] for e in stalls) >= 0.8 * s["stall_max"]
    assert s["stats"]["skipped"] >= 10                     # time-true: the stalled deadlines were skipped


def test_the_start_up_gate_refuses_an_impossible_period_with_one_line(tmp_path):
    sets = [x for x in STALL if not x.startswith("loop.allow_degraded")]
    proc = _start(_cmd(DEFAULT, tmp_path / "g.json", "--set", "loop.period=0.00001", "--set", "loop.spin=0",
                       "--set", "loop.max_command_age=1.0", sets=sets))
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 1, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rtctrl: error: the platform cannot hold loop.period = 0.01 ms")
    assert "loop.allow_degraded=true" in lines[0] and "drives enabled" not in out
    # allow_degraded overrides it: the run goes on, and the certificate says what the gate found
    # (catch_up: with skip, the sim plant would be stepped through ~100 skipped 10 us periods per cycle,
    # more than real time: a plant that cannot be simulated at that period)
    proc = _start(_cmd(DEFAULT, tmp_path / "g.json", "--duration", "0.05", "--set", "loop.period=0.00001",
                       "--set", "loop.spin=0", "--set", "loop.max_command_age=1.0", "--set", "loop.overrun=catch_up",
                       sets=STALL))
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    s = json.loads((tmp_path / "g.json").read_text())
    assert s["certificate"]["holds"] is False and "median work" in s["certificate"]["verdict"]
    assert "timing certificate: median work" in out


def test_record_goes_through_the_sidecar_and_matches_the_live_statistics(tmp_path):
    from rtctrl.loop.stats import deadline_stats
    from rtctrl.recording import read_recording

    mcap = tmp_path / "run.mcap"
    sets = [s for s in SHORT if not s.startswith("recording.")]          # the default controller
    proc = _start(_cmd(DEFAULT, tmp_path / "r.json", "--record", str(mcap), sets=sets))
    out, err = proc.communicate(timeout=90)
    assert proc.returncode == 0, err
    s = json.loads((tmp_path / "r.json").read_text())
    rec = read_recording(mcap)
    assert s["record"] == str(mcap) and s["sidecar"]["records_lost"] == 0
    assert len(rec.cycles) == s["cycles"] == 650
    # the loop's live statistics (exact, from its own buffer) = the same function on the recorded messages
    again = deadline_stats(rec.cycles)
    assert again == s["stats"]
    np.testing.assert_allclose(np.sqrt(np.mean(np.sum((rec.cycles["y"] - rec.cycles["r"]) ** 2, axis=1))),
                               s["tracking_rms"], rtol=1e-9)
    kinds = [e.get("kind") for e in rec.events]
    assert "realtime" in kinds
    # the start-up gate's timing certificate, whole (it once overflowed the event slot: verdict only)
    assert rec.metadata["rtctrl.certificate"]["data"] == s["certificate"]
    design = rec.metadata["rtctrl.design"]                # gains + synthesis records of the design used
    assert np.shape(design["reference/ha"]["K_x"]) == (4, 4) and design["reference/ha"]["record"]["gamma"] > 0
    assert design["a"] == assembly.resolved(config.default()).design.a and len(design["key"]) > 8


def _catches(pid: int, sig: signal.Signals) -> bool:
    """Whether process ``pid`` has a handler installed for ``sig`` (SigCgt of /proc/<pid>/status)."""
    with open(f"/proc/{pid}/status") as f:
        mask = next(int(line.split()[1], 16) for line in f if line.startswith("SigCgt:"))
    return bool(mask >> (sig - 1) & 1)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP])
def test_a_signal_during_the_set_up_never_enables_the_drives(tmp_path, sig):
    # a fresh design cache: the SDP designs take seconds, the signal comes while they run
    sets = [*SHORT, f"design.cache_dir={tmp_path / 'cache'}"]
    proc = _start(_cmd(DEFAULT, tmp_path / "s.json", sets=sets))
    try:
        end = time.monotonic() + 60
        while not all(_catches(proc.pid, s) for s in STOP_SIGNALS):    # the daemon's own handlers are in place
            assert proc.poll() is None and time.monotonic() < end, proc.stderr.read()
            time.sleep(0.01)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert f"signal {sig.name} before the loop started: drives not enabled" in out
    assert "drives enabled" not in out and not (tmp_path / "s.json").exists()


def test_a_signal_during_the_start_up_gate_never_enables_the_drives(tmp_path):
    sets = [x for x in STALL if not x.startswith("loop.gate_seconds")] + ["loop.gate_seconds=20"]
    proc = _start(_cmd(DEFAULT, tmp_path / "g.json", sets=sets))
    try:
        end = time.monotonic() + 90
        for line in proc.stdout:                        # printed when the gate begins
            if "start-up gate 20 s" in line:
                break
            assert time.monotonic() < end, line
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "drives enabled" not in out and "loop running" not in out
    s = json.loads((tmp_path / "g.json").read_text())
    assert s["reason"] == "stopped" and s["cycles"] == 0 and s["stop_reason"] == "signal SIGINT"
    assert s["final"]["state"] == "INACTIVE"


@pytest.mark.parametrize("sig", [signal.SIGHUP, signal.SIGUSR1, signal.SIGRTMIN])
def test_a_stop_signal_to_the_whole_group_stops_cleanly_and_keeps_the_recording(tmp_path, sig):
    """A closed terminal (SIGHUP), or ``kill -USR1 -- -PGID``, signals the sidecar and multiprocessing's
    resource tracker too: neither may die of it (a truncated recording, exit 4; a tracker relaunched
    with a traceback on stderr)."""
    from rtctrl.recording import read_recording
    from rtctrl.stop_signals import signal_name

    mcap = tmp_path / "hup.mcap"
    sets = [s for s in STALL if not s.startswith("recording.")]
    cmd = _cmd(DEFAULT, tmp_path / "h.json", "--duration", "20", "--record", str(mcap), sets=sets)
    proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)            # its own group, as a login shell's job
    try:
        _running(proc)
        time.sleep(0.3)                                        # mid-run (the stimulus, not a wait)
        os.killpg(proc.pid, sig)                               # the whole group
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, err
    assert "resource_tracker" not in err and "Traceback" not in err, err
    s = json.loads((tmp_path / "h.json").read_text())
    assert s["reason"] == "stopped" and s["stop_reason"] == f"signal {signal_name(sig)}"
    assert s["sidecar"]["ok"] and s["sidecar"]["restarts"] == 0
    rec = read_recording(mcap)                                 # complete: footer, every cycle
    assert len(rec.cycles) == s["cycles"] > 0


def test_a_summary_that_cannot_be_written_keeps_the_safety_stop_and_leaves_no_half_file(tmp_path):
    """Was (an independent test, 18 Dec): the summary was written in place after the run: a write that
    failed (here the file-size limit, as a full disk) was a traceback, exit 1 instead of the safety stop's
    3, the `safety stop` line never printed, and a 4096-byte half JSON left behind."""
    import resource

    summary = tmp_path / "s.json"
    summary.write_text("the previous summary")
    # the default controller (its estimator) and a divergence rule it cannot meet: a safety stop at once
    sets = [s for s in STALL if s != CT] + ["loop.divergence_limit=1e-12", "loop.divergence_cycles=1"]
    assembly.load_design(config.load(DEFAULT, sets))   # in the design cache now: the run writes no design
    limit = 2000                                  # bytes: the summary is longer; nothing else is written
    proc = subprocess.run(_cmd(DEFAULT, summary, sets=sets), cwd=ROOT, env=_env(), capture_output=True, text=True,
                          timeout=120, preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit)))
    assert proc.returncode == 3, proc.stderr
    assert "rtctrl: safety stop: estimator_diverged" in proc.stderr
    assert f"rtctrl: cannot write the summary {summary}: File too large" in proc.stderr
    assert summary.read_text() == "the previous summary"
    assert [p.name for p in tmp_path.iterdir()] == ["s.json"]                     # no temporary left


def test_the_summary_can_go_to_a_stream(tmp_path):
    """--summary-json /dev/stdout takes the JSON as it comes, through the daemon's own descriptor: into a
    pipe, and appended to a log file stdout is redirected to (a review found the first stream version
    replacing that log file by the summary); a FIFO nobody reads is one line and exit 4, not a hang."""
    cmd = _cmd(DEFAULT, Path("/dev/stdout"), "--duration", "0.2", sets=STALL)
    proc = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout[proc.stdout.index("\n{\n") + 1:])
    assert summary["reason"] == "completed" and summary["cycles"] > 0
    log = tmp_path / "daemon.log"
    log.write_text("an earlier line\n")
    with open(log, "a") as out:
        proc = subprocess.run(cmd, cwd=ROOT, env=_env(), stdout=out, stderr=subprocess.PIPE, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    text = log.read_text()
    assert text.startswith("an earlier line\nrtctrl run: drives configured") and "rtctrl run: completed" in text
    assert json.loads(text[text.index("\n{\n") + 1:])["reason"] == "completed"
    fifo = tmp_path / "nobody.fifo"
    os.mkfifo(fifo)
    proc = subprocess.run(_cmd(DEFAULT, fifo, "--duration", "0.2", sets=STALL), cwd=ROOT, env=_env(),
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 4
    assert proc.stderr.strip() == f"rtctrl: cannot write the summary {fifo}: No such device or address"


def test_a_record_path_that_is_a_device_is_refused_and_kept(tmp_path):
    """Was (an independent test, 18 Dec): `--record` onto a device node that refused the writes
    (a /dev/full twin) deleted the node after the failed start."""
    node = tmp_path / "full"
    try:
        os.mknod(node, 0o600 | stat.S_IFCHR, os.makedev(1, 7))
    except PermissionError:
        pytest.skip("making a device node needs root")
    proc = subprocess.run(_cmd(DEFAULT, tmp_path / "r.json", "--record", str(node), sets=STALL), cwd=ROOT,
                          env=_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip() == (f"rtctrl: config error: --record: {node} is not a regular file "
                                   "(a device, a FIFO or a socket)")
    assert stat.S_ISCHR(node.stat().st_mode) and "drives enabled" not in proc.stdout


def test_a_full_disk_stops_only_the_recorder_and_the_run_exits_4(tmp_path):
    """A recording on a 64 kB tmpfs fills it: the loop runs on to its end (the drives never
    noticed), but the daemon does not claim success: exit 4 with one line naming the loss."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)], capture_output=True,
                          text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        sets = [s for s in STALL if not s.startswith("recording.")]
        proc = _start(_cmd(DEFAULT, tmp_path / "d.json", "--duration", "3", "--record", str(mnt / "full.mcap"),
                           sets=sets))
        out, err = proc.communicate(timeout=90)
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)
    assert proc.returncode == 4, out + err
    s = json.loads((tmp_path / "d.json").read_text())
    assert s["reason"] == "completed" and s["sidecar"]["data_lost"] and "recorder" in s["sidecar"]["failures"]
    assert err.strip().splitlines()[-1].startswith("rtctrl: run ended with data_lost")
