"""The sidecar's faults with real processes, real zenoh on loopback and a real tmpfs (issue 11, Why 3, 4, 6
and 11; issue 13: a failed start). Each test first reproduces what went wrong before:

* SIGKILL of the sidecar was silent: the loop ran on, 65-82 % of the records lost, no remote stop left;
* a full disk (ENOSPC) ended the whole sidecar: telemetry and commands too;
* the sidecar's RSS grew ~1 MB/min;
* every failed start left a truncated MCAP; every SIGKILL of the process group left a 2.5 MB segment in
  /dev/shm.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rtctrl import config
from rtctrl.errors import TelemetryError


from telemetry_fixtures import (ROOT, Collector, FakeDaemon, connected, free_port, nonce, send, session, shm_segments,
                                sidecar_of, wait_for)

#: machine-wide state (/dev/shm segments, loopback daemons) or load-sensitive: the serial phase of the
#: suite (pyproject.toml markers), never beside another test file
pytestmark = pytest.mark.serial


@pytest.fixture
def tiny_disk(tmp_path):
    """A real tmpfs of 64 kB (root only), unmounted at teardown."""
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def _recovered_cycles(path: Path, tmp: Path) -> np.ndarray:
    """Cycles of a recording whose writer was killed (no footer): through `recover`."""
    from rtctrl.recording import read_recording
    from rtctrl.recording.recover import recover

    out = tmp / f"recovered-{path.name}"
    recover(path, out)
    return read_recording(out).cycles["cycle"]


# ---------------------------------------------------------------------------- Why 3: sidecar death
def test_a_killed_sidecar_is_restarted_and_its_recording_continues(tmp_path, daemons, zopen):
    """SIGKILL of the sidecar mid-run: Sidecar.lost goes True at once, a new sidecar starts on the same ring
    with run-2.mcap (its first event and its metadata record the gap), telemetry, replay protection and the
    remote stop work again, and stop() accounts every record: the two files hold all cycles but the ones the
    dead sidecar had taken and not yet written to a closed chunk, exactly as many as it reports."""
    from rtctrl.recording import read_recording

    record = tmp_path / "run.mcap"
    d = FakeDaemon(free_port(), "telemetry.commands=true", record=record).start()
    daemons.append(d)
    z = zopen(d.endpoint)
    col = Collector(z)
    connected(z, col, "pkm")
    d.go.set()
    used = nonce()
    (r,) = send(z, "rtctrl/pkm/cmd/enable", used)
    assert r["_ok"]
    wait_for(lambda: len(col.cycles("pkm")) >= 600, what="telemetry")
    first_pid = d.sidecar_pid
    os.kill(first_pid, signal.SIGKILL)
    wait_for(lambda: ("pkm", "DELETE") in col.alive, what="the token to vanish")
    wait_for(lambda: d.shared[3] == 1 and not d.lost, what="the restarted sidecar")
    assert d.sidecar_pid_now != first_pid
    wait_for(lambda: col.alive.count(("pkm", "PUT")) >= 2, what="the new token")
    wait_for(lambda: col.events_of("pkm", "sidecar"), what="the restart event")
    seen = len(col.cycles("pkm"))
    wait_for(lambda: len(col.cycles("pkm")) >= seen + 200, what="telemetry from the new sidecar")
    (r,) = send(z, "rtctrl/pkm/cmd/enable", used)                 # the replay state survived the restart
    assert not r["_ok"] and r["text"].startswith("replayed")
    (r,) = send(z, "rtctrl/pkm/cmd/stop")
    assert r["_ok"]
    res = d.result_of_run()
    n, side = res["cycles"], res["sidecar"]
    assert len(res["lost_seen"]) == 1 and res["lost_seen"][0][1] > res["lost_seen"][0][0]   # lost, then back
    assert side["restarts"] == 1 and side["files"] == [str(record), str(tmp_path / "run-2.mcap")]
    (gap,) = side["gaps"]
    assert gap["reason"] == "killed by signal SIGKILL" and gap["part"] == 1 and gap["file"] == str(record)
    assert side["sidecar"] == "ok" and not side["ok"] and side["data_lost"] and side["stop_path_lost"]
    assert side["records_offered"] == n and side["records_lost"] == 0 and side["ring_dropped"] == 0
    first = _recovered_cycles(record, tmp_path)
    second = read_recording(tmp_path / "run-2.mcap")
    a, b = len(first), int(second.cycles["cycle"][0])
    assert np.array_equal(first, np.arange(a)) and np.array_equal(second.cycles["cycle"], np.arange(b, n))
    assert 0 <= b - a <= gap["records_unrecorded"] == side["records_unrecorded"]
    assert side["records_unrecorded"] <= gap["records_consumed"]
    run = second.metadata["rtctrl.run"]
    assert run["part"] == 2 and run["continues"]["reason"] == "killed by signal SIGKILL"
    assert run["continues"]["records_unrecorded"] == gap["records_unrecorded"]
    restart = [e for e in second.events if e["kind"] == "sidecar"]
    assert len(restart) == 1 and "restarted (part 2)" in restart[0]["text"]


def test_restarts_are_bounded_and_then_the_sidecar_stays_lost(tmp_path, daemons):
    """With telemetry.sidecar_restarts=1 a second death is final: Sidecar.lost stays True to the end and the
    summary says the data and the stop path were lost (the daemon exits 4)."""
    d = FakeDaemon(free_port(), "telemetry.commands=true", "telemetry.sidecar_restarts=1",
                   record=tmp_path / "b.mcap").start()
    daemons.append(d)
    d.go.set()
    wait_for(lambda: d.pushed > 200, what="cycles")
    os.kill(d.sidecar_pid, signal.SIGKILL)
    wait_for(lambda: d.shared[3] == 1 and not d.lost, what="the restarted sidecar")
    wait_for(lambda: d.sidecar_pid_now not in (0, d.sidecar_pid), what="the new pid")
    os.kill(d.sidecar_pid_now, signal.SIGKILL)
    wait_for(lambda: d.lost, what="the second loss")
    pushed = d.pushed
    wait_for(lambda: d.pushed > pushed + 300, what="cycles without a sidecar")
    assert d.lost
    res = d.finish()
    side = res["sidecar"]
    assert side["restarts"] == 1 and len(side["gaps"]) == 2 and side["sidecar"] == "died"
    assert side["stop_path_lost"] and side["data_lost"] and not side["ok"]
    assert res["lost_seen"][-1][1] is None                        # lost to the end
    assert side["records_unrecorded"] >= side["records_offered"] - side["records_consumed"] > 0


def test_a_hung_sidecar_is_killed_and_restarted(tmp_path, daemons):
    """SIGSTOP of the sidecar (a hang: alive, but no progress): after the hang timeout the watcher kills it and
    starts a new one."""
    d = FakeDaemon(free_port(), record=tmp_path / "h.mcap", hang_timeout=1.5).start()
    daemons.append(d)
    d.go.set()
    wait_for(lambda: d.pushed > 200, what="cycles")
    os.kill(d.sidecar_pid, signal.SIGSTOP)
    wait_for(lambda: d.shared[3] == 1 and not d.lost, timeout=30, what="the restart after the hang")
    res = d.finish()
    (gap,) = res["sidecar"]["gaps"]
    assert gap["reason"].startswith("hung (no heartbeat for 1.5 s)")
    assert res["sidecar"]["files"][-1].endswith("h-2.mcap") and res["sidecar"]["sidecar"] == "ok"


# ---------------------------------------------------------------------------- Why 4: a full disk
def test_a_full_disk_stops_only_the_recorder(tiny_disk, daemons, zopen):
    """The recording on a 64 kB tmpfs fills it (ENOSPC) within a second or two. Before, the whole sidecar
    died (telemetry, commands) and the run exited 0. Now the recorder alone stops, a `failure` event goes out on
    zenoh, telemetry and commands go on, and stop() reports the failure."""
    d = FakeDaemon(free_port(), "telemetry.commands=true", record=tiny_disk / "full.mcap").start()
    daemons.append(d)
    z = zopen(d.endpoint)
    col = Collector(z)
    connected(z, col, "pkm")
    d.go.set()
    wait_for(lambda: col.events_of("pkm", "failure"), timeout=60, what="the recorder's failure event")
    (event,) = col.events_of("pkm", "failure")
    assert event["data"]["part"] == "recorder" and "No space left on device" in event["text"]
    assert "telemetry and commands go on" in event["text"]
    seen = len(col.cycles("pkm"))
    wait_for(lambda: len(col.cycles("pkm")) >= seen + 300, what="telemetry after the failure")
    (r,) = send(z, "rtctrl/pkm/cmd/enable")
    assert r["_ok"]
    (r,) = send(z, "rtctrl/pkm/cmd/stop")
    assert r["_ok"]
    res = d.result_of_run()
    side = res["sidecar"]
    assert side["sidecar"] == "ok" and side["restarts"] == 0 and side["exitcode"] == 0
    assert "No space left on device" in side["failures"]["recorder"] and set(side["failures"]) == {"recorder"}
    assert side["data_lost"] and not side["stop_path_lost"] and not side["telemetry_lost"] and not side["ok"]
    assert 0 < side["records_unrecorded"] < side["records_offered"] == res["cycles"] == side["records"]
    assert col.cycles("pkm") == list(range(res["cycles"]))        # telemetry lost nothing


# ---------------------------------------------------------------------------- issue 13: a failed start
def test_a_failed_start_leaves_no_recording_and_names_the_key(tmp_path):
    """A port held by a real socket; a missing zenoh config file. Before, the sidecar had created the MCAP
    already and left it truncated (`rtctrl stats`: no footer), and the port error did not name the key. Now
    the start fails with one line naming telemetry.listen / telemetry.zenoh_config, no file is left, and no
    shared-memory segment either."""
    before = shm_segments()
    held = socket.socket()
    held.bind(("127.0.0.1", 0))
    held.listen()
    port = held.getsockname()[1]
    cases = [
        ([f"telemetry.listen=[tcp/127.0.0.1:{port}]"], tmp_path / "port.mcap",
         rf"^telemetry.listen: tcp/127.0.0.1:{port} is already in use .*Address already in use"),
        ([f"telemetry.zenoh_config={tmp_path / 'missing.json5'}"], tmp_path / "zc.mcap",
         r"^telemetry.zenoh_config: zenoh config file not found: "),
    ]
    try:
        for sets, record, pattern in cases:
            side = sidecar_of(config.load(None, sets), record, {})
            with pytest.raises(TelemetryError, match=pattern) as err:
                side.start()
            assert "\n" not in str(err.value)
            assert not record.exists(), record
            assert not side.alive and side.stop()["sidecar"] == "failed"
    finally:
        held.close()
    assert list(tmp_path.iterdir()) == []
    assert shm_segments() <= before


def test_a_recording_that_cannot_be_started_leaves_no_file(tiny_disk):
    """A disk without room for the recording's header: the start fails with one line, the file is removed."""
    (tiny_disk / "filler").write_bytes(b"x" * (60 * 1024))
    record = tiny_disk / "disk.mcap"
    side = sidecar_of(config.load(None, ["telemetry.enabled=false"]), record, {"big": "y" * 20000})
    with pytest.raises(TelemetryError, match=r"^cannot write recording .*disk.mcap: No space left on device$"):
        side.start()
    assert not record.exists() and side.stop()["sidecar"] == "failed"


# ---------------------------------------------------------------------------- Why 11: shared-memory leaks
_OWNER = """
import sys, time
sys.path.insert(0, {root!r})
from rtctrl import config
from rtctrl.telemetry.sidecar import Sidecar


if __name__ == "__main__":
    cfg = config.load(None, ["telemetry.enabled=false"])
    side = Sidecar(cfg.telemetry, cfg.recording, record_path=None, config_doc={{}}, run_info={{}},
                   hist_bin=cfg.loop.hist_bin, hist_max=cfg.loop.hist_max, loop_cpu=None)
    side.start()
    print(side._chan.name, side.pid, flush=True)
    if sys.argv[1] == "exit":       # ends without stop(): the segment must go all the same
        sys.exit(0)
    time.sleep(600)
"""


def test_shared_memory_of_a_killed_group_is_reclaimed_at_the_next_start(tmp_path):
    """SIGKILL of the whole process group (loop process, sidecar, resource tracker): no code of ours runs and
    the segment stays in /dev/shm, as before; the next Channel.create (every start) reclaims it, because its
    owner is gone. A process that exits without stop() leaves nothing."""
    from rtctrl.telemetry.ring import Channel

    script = tmp_path / "owner.py"
    script.write_text(_OWNER.format(root=str(ROOT)))
    proc = subprocess.Popen([sys.executable, str(script), "kill"], stdout=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        name, sidecar_pid = proc.stdout.readline().split()
        assert (Path("/dev/shm") / name).exists()
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
        wait_for(lambda: not Path(f"/proc/{sidecar_pid}").exists(), what="the sidecar to go")
        assert (Path("/dev/shm") / name).exists()                  # the leak the kill leaves
        ch = Channel.create(records=16)                            # the next start
        try:
            assert not (Path("/dev/shm") / name).exists()
        finally:
            ch.close()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    done = subprocess.run([sys.executable, str(script), "exit"], capture_output=True, text=True, timeout=60)
    name = done.stdout.split()[0]
    assert done.returncode == 0 and not (Path("/dev/shm") / name).exists()


# ---------------------------------------------------------------------------- Why 6: sidecar memory
def _anon_mb(pid: int) -> float:
    """The process's anonymous resident memory (its heap; not the shared ring, not mapped files)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("RssAnon:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError("no RssAnon")


def test_sidecar_memory_stays_flat(tmp_path):
    """Records offered at 40 kHz through recording, telemetry and the command plane, for at least 24 s and
    until the sidecar has taken 3 x STATS_KEEP of them (on a quiet machine it takes ~12 kHz: ~300000, a
    500 Hz run's 10 minutes; beside two CPU hogs under 1 kHz, so the soak runs longer). Before, the sidecar
    kept every cycle's durations (24 B a cycle, in a doubling buffer: ~1 MB/min at 500 Hz; +3 MB at once
    when it doubled past 262144 cycles, +6 MB over the second half); now its memory is bounded: flat over
    the second half."""
    from rtctrl.record import new_records
    from rtctrl.telemetry.sidecar import STATS_KEEP

    port = free_port()
    cfg = config.load(None, [f"telemetry.listen=[tcp/127.0.0.1:{port}]", "telemetry.commands=true",
                             "telemetry.decimation=100", "telemetry.status_period=0.2"])
    side = sidecar_of(cfg, tmp_path / "soak.mcap", {"test": "rss"})
    side.start()
    z = session(f"tcp/127.0.0.1:{port}")
    received = [0]
    sub = z.declare_subscriber("rtctrl/pkm/**", lambda s: received.__setitem__(0, received[0] + 1))

    rec = new_records(1)[0]
    rate, min_seconds, min_records, give_up = 40000.0, 24.0, 3 * STATS_KEEP, 600.0
    samples: list[tuple[float, float]] = []
    try:
        t0 = time.monotonic()
        k = 0
        next_sample = 0.0
        while (now := time.monotonic() - t0) < min_seconds or side.sink.consumed < min_records:
            assert now < give_up, f"the sidecar took only {side.sink.consumed} records in {give_up:g} s"
            while k <= now * rate:                   # as fast as the sidecar takes them: the ring drops the rest
                rec["cycle"], rec["t_wake"], rec["t_deadline"] = k, t0 + k / rate, t0 + k / rate
                rec["lateness"] = 1e-5 * (k % 97)
                rec["u"] = np.arange(4.0) * (k % 1000)
                side.sink.push(rec)
                k += 1
            if now >= next_sample:
                samples.append((now, _anon_mb(side.pid)))
                next_sample += 0.5
            time.sleep(0.002)
        res = side.stop()
    finally:
        side.stop()
        sub.undeclare()
        z.close()

    assert res["records_consumed"] >= min_records and res["failures"] == {} and received[0] > 0, res
    t = np.array([s[0] for s in samples])
    rss = np.array([s[1] for s in samples])
    second = rss[t >= t[-1] / 2]
    growth = second.max() - second[0]
    # the old unbounded buffer grew 6 MB over the second half; allocator and zenoh noise reach ~2 MB
    assert growth < 3.0, f"RSS grew {growth:.2f} MB over the second half: {np.round(rss, 2).tolist()}"
    json.dumps(res)                                            # the summary is plain JSON


def test_a_hung_sidecar_stops_the_robot_after_the_grace_with_the_command_plane_on(tmp_path):
    """The real loop on a real sidecar (commands on): SIGSTOP of the sidecar stops its heartbeat, and the
    loop brings the robot to a safe stop after telemetry.sidecar_grace (long before the watcher's own
    10 s hang timeout), with the drives quick-stopped."""
    from rtctrl.assembly import Assembly
    from rtctrl.loop.clock import SimulatedClock
    from rtctrl.loop.sinks import ArraySink
    from rtctrl.record import SafetyCode

    cfg = config.load(None, ["telemetry.enabled=true", "telemetry.commands=true", "telemetry.sidecar_grace=0.3",
                             f"telemetry.listen=[tcp/127.0.0.1:{free_port()}]", f"telemetry.name=hung-{os.getpid()}",
                             "recording.enabled=false", "controller.kind=computed_torque"])
    side = sidecar_of(cfg, None, {})
    side.start()

    class Stopper:                                   # SIGSTOPs the sidecar at cycle 200 (and tells when)
        def __init__(self, inner):
            self.inner, self.k, self.stopped = inner, 0, False

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def update(self, k, fb, rec):
            self.k += 1
            if self.k == 200:
                os.kill(side.pid, signal.SIGSTOP)
                self.stopped = True
            return self.inner.update(k, fb, rec)

    parts = Assembly(cfg)
    drives = parts.drives()
    pid = None
    try:
        controller = Stopper(parts.controller())
        pid = side.pid
        res = parts.run(clock=SimulatedClock(), drives=drives, controller=controller, sinks=[ArraySink(100)],
                        commands=side)
    finally:
        drives.shutdown()
        if pid is not None:
            os.kill(pid, signal.SIGCONT)
        side.stop()
    assert controller.stopped
    assert res.reason == "safety" and res.safety == SafetyCode.SIDECAR_LOST and res.safety_cycle >= 199
    assert "no live sidecar for more than 0.3 s (silent)" in res.safety_text
    assert res.final["state"] in ("INACTIVE", "FAULT") and res.final["torque"] == [0.0] * 4
