"""`rtctrl run` as a real subprocess with its sidecar: telemetry, stats, commands, liveliness, recording.

The subscriber (this test process) listens on a free loopback port and the
daemon connects to it (``telemetry.connect``), so the subscription exists
before the loop starts. Timing is not the subject: the miss limit is lifted
as in tests/test_daemon.py (this shared VM stalls at times).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import zenoh
from telemetry_fixtures import free_port
from timing_fixtures import LIFTED_TIMING

#: machine-wide state (/dev/shm segments, loopback daemons) or load-sensitive: the serial phase of the
#: suite (pyproject.toml markers), never beside another test file
pytestmark = pytest.mark.serial


ROOT = Path(__file__).resolve().parents[1]


def _wait(cond, what: str, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"gave up waiting for {what}")
        time.sleep(0.02)


def test_daemon_streams_answers_and_obeys_stop(tmp_path):
    sub_port, daemon_port = free_port(), free_port()
    conf = zenoh.Config()
    for key, value in (("mode", "peer"), ("listen/endpoints", [f"tcp/127.0.0.1:{sub_port}"]),
                       ("connect/endpoints", []), ("scouting/multicast/enabled", False),
                       ("scouting/gossip/enabled", False)):
        conf.insert_json5(key, json.dumps(value))
    z = zenoh.open(conf)
    lock = threading.Lock()
    telemetry: list[dict] = []
    alive: list[str] = []

    def on_telemetry(sample: zenoh.Sample) -> None:
        msg = json.loads(sample.payload.to_bytes())
        with lock:
            telemetry.append(msg)

    def on_alive(sample: zenoh.Sample) -> None:
        with lock:
            alive.append("PUT" if sample.kind == zenoh.SampleKind.PUT else "DELETE")

    subs = [z.declare_subscriber("rtctrl/robo1/telemetry", on_telemetry),
            z.liveliness().declare_subscriber("rtctrl/robo1/alive", on_alive, history=True)]
    record = tmp_path / "run.mcap"
    # the motion starts late: the robot rests at the trajectory's start while the commands run
    sets = ["trajectory.t_start=10", "trajectory.duration=10", "trajectory.t_end=25",
            "controller.kind=computed_torque", *LIFTED_TIMING,
            "telemetry.name=robo1", f"telemetry.listen=[tcp/127.0.0.1:{daemon_port}]",
            f"telemetry.connect=[tcp/127.0.0.1:{sub_port}]", "telemetry.commands=true",
            "telemetry.status_period=0.2",
            "telemetry.command_timeout=30",        # a stalled VM must not turn an answer into a timeout
            "telemetry.sidecar_nice=0"]            # beside CPU hogs a niced sidecar fell behind: records lost, exit 4
    cmd = [sys.executable, "-m", "rtctrl", "run", "--record", str(record), "--summary-json",
           str(tmp_path / "s.json")]
    for s in sets:
        cmd += ["--set", s]
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait(lambda: len(telemetry) >= 300, "300 telemetry messages")
        stats = [json.loads(r.ok.payload.to_bytes()) for r in z.get("rtctrl/robo1/stats", timeout=5.0)]
        assert len(stats) == 1 and stats[0]["deadline"]["cycles"] >= 300
        replies = []
        def nonce() -> bytes:
            return json.dumps({"nonce": str(uuid.uuid4())}).encode()

        for verb, payload in (("enable", nonce()), ("stop", b"{oops"), ("launch", nonce()), ("disable", nonce()),
                              ("enable", nonce()), ("start_trajectory", nonce()), ("fault_reset", nonce()),
                              ("stop", b'{"client": "t", "seq": 1}')):
            (r,) = list(z.get(f"rtctrl/robo1/cmd/{verb}", payload=payload, timeout=40.0))
            body = (r.ok if r.ok is not None else r.err).payload.to_bytes()
            replies.append((r.ok is not None, json.loads(body)["text"]))
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    try:
        assert proc.returncode == 0, err
        assert replies[0] == (False, "enable not allowed in drive state ACTIVE (needs INACTIVE)")
        assert not replies[1][0] and "not JSON" in replies[1][1]
        assert not replies[2][0] and "unknown verb" in replies[2][1]
        assert replies[3][0] and replies[3][1].startswith("drives disabled")
        assert replies[4][0] and replies[4][1].startswith("drives enabled")
        assert replies[5] == (True, "trajectory started")
        assert replies[6] == (False, "fault_reset not allowed in drive state ACTIVE (needs FAULT)")
        assert replies[7] == (True, "stopping")
        summary = json.loads((tmp_path / "s.json").read_text())
        assert summary["reason"] == "stopped" and summary["stop_reason"] == "stop command"
        side = summary["sidecar"]
        assert side["sidecar"] == "ok" and side["records_lost"] == 0 and side["ring_dropped"] == 0
        assert side["records_offered"] == summary["cycles"] == side["recorded"]
        _wait(lambda: "DELETE" in alive, "the liveliness token to vanish", timeout=10)
        assert alive[0] == "PUT"
        from rtctrl.recording import read_recording

        rec = read_recording(record).cycles
        assert len(rec) == summary["cycles"]
        state = rec["drive_state"][:, 0]
        runs = [int(s) for i, s in enumerate(state) if i == 0 or s != state[i - 1]]
        assert runs == [2, 1, 2]                          # ACTIVE, disabled by the command, enabled again
        assert (rec["u"][state == 1] == 0).all()
        with lock:
            got = [m["cycle"] for m in telemetry]
        first = rec["cycle"].tolist().index(got[0])
        assert got == rec["cycle"][first:].tolist()        # no loss once subscribed, same order as the file
        with lock:
            same = {f: np.array([m[f] for m in telemetry]) for f in ("lateness", "u")}
        assert np.array_equal(same["lateness"], rec["lateness"][first:])
        assert np.array_equal(same["u"], rec["u"][first:])
    finally:
        for s in subs:
            s.undeclare()
        z.close()
