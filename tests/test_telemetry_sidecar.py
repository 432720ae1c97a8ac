"""Sidecar + zenoh telemetry end to end, on loopback with real sessions and real processes.

A test producer process plays the loop: it owns a :class:`Sidecar`, pushes
synthetic CYCLE_DTYPE records at 500 Hz, polls the command mailbox every
cycle and applies :func:`rtctrl.command_rules.refusal` to a drive-state
variable it writes into the records. The test process (and subprocesses:
``rtctrl monitor``, the example subscriber) subscribe over zenoh from outside.
Every wait below is bounded but nothing asserts on time.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from rtctrl.loop.stats import deadline_stats
from rtctrl.recording.codec import records_from_json

from telemetry_fixtures import (ROOT, STATE, Collector, FakeDaemon, connected, free_port, nonce, sidecar_of, wait_for)


# ---------------------------------------------------------------------------- tests
def test_stream_liveliness_stats_recording(tmp_path, daemons, zopen):
    """No loss on loopback (test process + example subscriber process), stats query, token gone at stop,
    and the MCAP recording holds exactly the published records."""
    record = tmp_path / "run.mcap"
    d = FakeDaemon(free_port(), record=record).start()
    daemons.append(d)
    example = subprocess.Popen([sys.executable, "-m", "rtctrl.telemetry.example_subscriber", "--connect",
                                d.endpoint, "--exit-when-gone"], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        first_lines = {example.stdout.readline().strip(), example.stdout.readline().strip()}
        assert first_lines == {"subscribed", "pkm: up"}
        z = zopen(d.endpoint)
        col = Collector(z)
        connected(z, col, "pkm")
        d.go.set()
        wait_for(lambda: len(col.cycles("pkm")) >= 600, what="600 telemetry messages")
        replies = list(z.get("rtctrl/pkm/stats", timeout=5.0))
        config_replies = list(z.get("rtctrl/pkm/config", timeout=5.0))
        res = d.finish()
        wait_for(lambda: ("pkm", "DELETE") in col.alive, what="the token to vanish")
        n = res["cycles"]
        side = res["sidecar"]
        assert side["sidecar"] == "ok" and side["records_offered"] == n == side["records"] == side["recorded"]
        assert side["records_lost"] == 0 and side["ring_dropped"] == 0
        wait_for(lambda: len(col.cycles("pkm")) >= n, timeout=10, what="the last telemetry")
        assert col.cycles("pkm") == list(range(n))                     # every record, in order
        # stats: the sidecar's accumulator == recomputation from the messages received over zenoh
        (reply,) = replies
        stats = json.loads(reply.ok.payload.to_bytes())
        m = stats["deadline"]["cycles"]
        assert 600 <= m <= n and stats["name"] == "pkm"
        with col.lock:
            received = records_from_json(col.telemetry["pkm"])
        assert stats["deadline"] == deadline_stats(received[:m])
        assert json.loads(config_replies[0].ok.payload.to_bytes())["config"]["telemetry"]["name"] == "pkm"
        # status: final one says stopped with every record counted
        with col.lock:
            last = col.status["pkm"][-1]
        assert last["state"] == "stopped" and last["counters"]["records"] == n
        assert last["deadline"]["cycles"] == n
        # MCAP read back: same records as the telemetry stream
        from rtctrl.recording import read_recording

        rec = read_recording(record)
        assert np.array_equal(rec.cycles["cycle"], np.arange(n))
        for field in ("lateness", "t_wake", "u", "y"):
            assert np.array_equal(rec.cycles[field], received[field])
        out, _ = example.communicate(timeout=30)
        assert "pkm: gone" in out
        assert f"pkm: {n} telemetry messages, cycles 0..{n - 1}" in out
    finally:
        example.kill()


def test_two_daemons_one_subscriber(daemons, zopen):
    """Two named daemons publish side by side; one subscriber (and `rtctrl monitor`) follows both."""
    a = FakeDaemon(free_port(), "telemetry.name=alpha").launch()
    b = FakeDaemon(free_port(), "telemetry.name=beta", "telemetry.decimation=4").launch()
    daemons.extend([a, b])
    a.ready()
    b.ready()
    nobody = subprocess.Popen([sys.executable, "-m", "rtctrl", "monitor", "--name", "nobody", "--connect",
                               a.endpoint, "--once", "--timeout", "1"], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    z = zopen(a.endpoint, b.endpoint)
    col = Collector(z)
    connected(z, col, "alpha")
    connected(z, col, "beta")
    a.go.set()
    b.go.set()
    mon = subprocess.run([sys.executable, "-m", "rtctrl", "monitor", "--name", "*", "--connect", a.endpoint,
                          "--connect", b.endpoint, "--once", "--expect", "2", "--json", "--timeout", "30"],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    wait_for(lambda: len(col.cycles("beta")) >= 50, what="beta telemetry")
    ra, rb = a.finish(), b.finish()
    wait_for(lambda: len(col.cycles("alpha")) >= ra["cycles"] and len(col.cycles("beta")) >= -(-rb["cycles"] // 4),
             timeout=10, what="the last messages")
    assert col.cycles("alpha") == list(range(ra["cycles"]))
    assert col.cycles("beta") == list(range(0, rb["cycles"], 4))        # decimation 4: every 4th record
    assert rb["sidecar"]["published"] == len(col.cycles("beta"))
    with col.lock:
        assert {s["name"] for s in col.status["alpha"]} == {"alpha"}
        assert {s["name"] for s in col.status["beta"]} == {"beta"}
    assert mon.returncode == 0, mon.stderr
    snap = json.loads(mon.stdout)
    assert set(snap) == {"alpha", "beta"}
    for name in ("alpha", "beta"):
        assert snap[name]["alive"] and snap[name]["messages"] > 0 and snap[name]["status"]["name"] == name
        assert snap[name]["recent"]["deadline"]["cycles"] == snap[name]["recent"]["records"]
    assert nobody.wait(60) == 1           # no robot of that name: nothing to show, exit 1
    assert "waiting for a daemon" in nobody.stdout.read()


def _shipped(tmp_path: Path, name: str, endpoint: str) -> Path:
    """A shipped zenoh config with only its endpoint and the users file path made local to the test."""
    text = (ROOT / "config" / name).read_text()
    for example in ("tcp/127.0.0.1:7447", "tcp/0.0.0.0:7447", "tcp/10.0.0.2:7447"):
        text = text.replace(example, endpoint)
    text = text.replace('"zenoh-users.txt"', json.dumps(str(ROOT / "config" / "zenoh-users.txt")))
    path = tmp_path / name
    path.write_text(text)
    return path


MALFORMED = [  # (key suffix, payload, expected text in the error reply)
    ("cmd/bogus", b"", "unknown verb"),
    ("cmd/ENABLE", b"", "unknown verb"),
    ("cmd/enable/now", b"", "unknown verb"),
    ("cmd/fault_reset", b"", "not allowed by telemetry.command_verbs"),
    ("cmd/enable", b"not json", "not JSON"),
    ("cmd/enable", b"{", "not JSON"),
    ("cmd/enable", b"\xff\xfe", "not UTF-8"),
    ("cmd/enable", b"[]", "is not of type 'object'"),
    ("cmd/enable", b"1", "is not of type 'object'"),
    ("cmd/enable", b'"enable"', "is not of type 'object'"),
    ("cmd/enable", b"null", "is not of type 'object'"),
    ("cmd/enable", b"true", "is not of type 'object'"),
    ("cmd/enable", b'{"force": true}', "Additional properties"),
    ("cmd/stop", b'{"client": 5}', "client: 5 is not of type 'string'"),
    ("cmd/stop", b'{"client": ""}', "client:"),
    ("cmd/stop", b'{"client": "' + b"c" * 65 + b'"}', "client:"),
    ("cmd/stop", b'{"reason": ["a"]}', "reason:"),
    ("cmd/stop", b'{"reason": "' + b"r" * 201 + b'"}', "reason:"),
    ("cmd/disable", b'{"client": "x", "extra": 1}', "Additional properties"),
    ("cmd/disable", b"{" + b'"a":1,' * 400 + b'"b":2}', "payload too large"),
    ("cmd/disable", b'{"client": "x"} trailing', "not JSON"),
    ("cmd/start_trajectory", b'{"reason": null}', "reason:"),
]


def test_commands_validated_authorised_and_answered(tmp_path, daemons, zopen):
    """Valid commands change the state; 22 malformed ones get error replies and never reach the loop;
    5 from a viewer are denied by the shipped ACL (config/zenoh-acl.json5) and reach nothing."""
    port = free_port()
    acl = _shipped(tmp_path, "zenoh-acl.json5", f"tcp/127.0.0.1:{port}")
    d = FakeDaemon(port, f"telemetry.zenoh_config={acl}", "telemetry.commands=true",
                   "telemetry.command_verbs=[enable,disable,stop,start_trajectory]").start()
    daemons.append(d)
    op = zopen(d.endpoint, user="operator", password="operator-secret")
    viewer = zopen(d.endpoint, user="viewer", password="viewer-secret")
    col = Collector(op)
    connected(op, col, "pkm")
    d.go.set()

    def send(z: zenoh.Session, suffix: str, payload: bytes | None = None, timeout: float = 40.0) -> list[dict]:
        payload = nonce() if payload is None else payload
        out = []
        for r in z.get(f"rtctrl/pkm/{suffix}", payload=payload, timeout=timeout):
            body = json.loads((r.ok if r.ok is not None else r.err).payload.to_bytes())
            out.append({**body, "_ok": r.ok is not None})
        return out

    def state_seen(value: int) -> bool:
        with col.lock:
            msgs = col.telemetry.get("pkm", [])
            return bool(msgs) and msgs[-1]["drive_state"] == [value] * 4

    wait_for(lambda: state_seen(STATE["INACTIVE"]), what="telemetry")
    (r,) = send(op, "cmd/enable", b'{"client": "test", "seq": 1}')
    assert r["_ok"] and r["ok"] and r["verb"] == "enable" and r["text"] == "enable done"
    wait_for(lambda: state_seen(STATE["ACTIVE"]), what="drives ACTIVE in telemetry")
    (r,) = send(op, "cmd/enable")
    assert not r["_ok"] and "not allowed in drive state ACTIVE" in r["text"]
    (r,) = send(op, "cmd/start_trajectory")
    assert r["_ok"]
    (r,) = send(op, "cmd/start_trajectory", b'{"client": "test", "seq": 2}')
    assert not r["_ok"] and "already running" in r["text"]
    for suffix, payload, expected in MALFORMED:
        replies = send(op, suffix, payload)
        assert len(replies) == 1 and not replies[0]["_ok"] and not replies[0]["ok"], (suffix, payload)
        assert expected in replies[0]["text"], (suffix, payload, replies[0]["text"])
    for verb in ("enable", "disable", "stop", "start_trajectory", "disable"):
        assert send(viewer, f"cmd/{verb}", timeout=5.0) == []         # denied by the ACL: no reply at all
    assert any(r["_ok"] for r in send(viewer, "stats"))               # ... while viewing is allowed
    (r,) = send(op, "cmd/disable", b'{"reason": "end of test", "client": "test", "seq": 3}')
    assert r["_ok"]
    wait_for(lambda: state_seen(STATE["INACTIVE"]), what="drives INACTIVE in telemetry")
    (r,) = send(op, "cmd/stop")
    assert r["_ok"] and r["text"] == "stop done"
    kind, res = d.out.get(timeout=60)          # the stop command ended the loop
    d.proc.join(30)
    # the loop saw exactly the valid commands (the malformed and unauthorised never reached it)
    assert [h[:2] for h in res["handled"]] == [("enable", True), ("enable", False), ("start_trajectory", True),
                                               ("start_trajectory", False), ("disable", True), ("stop", True)]
    side = res["sidecar"]
    assert side["commands_accepted"] == 4 and side["commands_rejected"] == 2 + len(MALFORMED)
    assert side["ring_dropped"] == 0 and side["records_lost"] == 0 and side["records"] == res["cycles"]
    wait_for(lambda: len(col.cycles("pkm")) >= res["cycles"], timeout=10, what="the last telemetry")
    assert col.cycles("pkm") == list(range(res["cycles"]))          # the loop ran every cycle throughout
    with col.lock:
        command_events = [e for e in col.events.get("pkm", []) if e["kind"] == "command"]
    assert len(command_events) == 6 + len(MALFORMED)


def test_commands_off_by_default(daemons, zopen):
    d = FakeDaemon(free_port()).start()
    daemons.append(d)
    z = zopen(d.endpoint)
    col = Collector(z)
    connected(z, col, "pkm")
    assert list(z.get("rtctrl/pkm/cmd/stop", timeout=1.0)) == []     # no queryable at all
    res = d.finish()
    assert res["handled"] == []


def test_sidecar_death_is_counted_and_the_loop_goes_on(daemons, zopen):
    """SIGKILL the sidecar mid-run: the loop keeps its cycles, the ring fills and drops with an exact
    count, the liveliness token vanishes and stop() reports the loss."""
    d = FakeDaemon(free_port(), "telemetry.ring_capacity=64", "telemetry.sidecar_restarts=0").start()
    daemons.append(d)
    z = zopen(d.endpoint)
    col = Collector(z)
    connected(z, col, "pkm")
    d.go.set()
    wait_for(lambda: len(col.cycles("pkm")) >= 100, what="telemetry")
    os.kill(d.sidecar_pid, signal.SIGKILL)
    wait_for(lambda: ("pkm", "DELETE") in col.alive, what="the token to vanish")
    seen_at_kill = len(col.cycles("pkm"))
    pushed_at_kill = d.pushed
    wait_for(lambda: d.pushed >= pushed_at_kill + 200, what="200 more cycles")
    res = d.finish()
    side = res["sidecar"]
    assert side["sidecar"] == "died" and side["restarts"] == 0 and not side["ok"] and side["data_lost"]
    assert side["records_offered"] == res["cycles"] > side["records_consumed"] + 64
    assert side["ring_dropped"] == side["records_offered"] - side["records_consumed"] - 64   # exact
    assert side["records_lost"] == side["records_offered"] - side["records_consumed"]
    assert len(col.cycles("pkm")) == seen_at_kill <= side["records_consumed"]


def test_port_in_use_is_a_clear_error(daemons):
    """A second daemon on a taken port: Sidecar.start raises TelemetryError saying why, nothing leaks."""
    from rtctrl import config
    from rtctrl.errors import TelemetryError

    d = FakeDaemon(free_port()).start()
    daemons.append(d)
    cfg = config.load(None, [f"telemetry.listen=[{d.endpoint}]"])
    side = sidecar_of(cfg, None, {})
    with pytest.raises(TelemetryError, match=r"^telemetry.listen: tcp/127.0.0.1:\d+ is already in use"):
        side.start()
    assert not side.alive and side.stop()["sidecar"] == "failed"


def test_router_deployment_with_acl(tmp_path, daemons):
    """The documented multi-machine layout on loopback: router (config/zenoh-router.json5), daemon as an
    authenticated client (config/zenoh-daemon-client.json5), viewer and operator clients."""
    router_ep = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh.Config.from_file(str(_shipped(tmp_path, "zenoh-router.json5", router_ep))))
    try:
        client_conf = _shipped(tmp_path, "zenoh-daemon-client.json5", router_ep)
        d = FakeDaemon(free_port(), f"telemetry.zenoh_config={client_conf}", "telemetry.name=cell7",
                       "telemetry.commands=true").start()
        daemons.append(d)

        def client(user: str, password: str) -> zenoh.Session:
            conf = zenoh.Config()
            for key, value in (("mode", "client"), ("connect/endpoints", [router_ep]),
                               ("transport/auth/usrpwd", {"user": user, "password": password})):
                conf.insert_json5(key, json.dumps(value))
            z = zenoh.open(conf)
            zopen_sessions.append(z)
            return z

        zopen_sessions: list[zenoh.Session] = []
        try:
            viewer = client("viewer", "viewer-secret")
            op = client("operator", "operator-secret")
            col = Collector(viewer)
            connected(viewer, col, "cell7")
            d.go.set()
            wait_for(lambda: len(col.cycles("cell7")) >= 200, what="telemetry through the router")
            assert list(viewer.get("rtctrl/cell7/cmd/stop", timeout=2.0)) == []     # a viewer may not command
            (r,) = list(op.get("rtctrl/cell7/cmd/enable", payload=nonce(), timeout=40.0))
            assert r.ok is not None and json.loads(r.ok.payload.to_bytes())["text"] == "enable done"
            (r,) = list(op.get("rtctrl/cell7/cmd/stop", payload=nonce(), timeout=40.0))
            assert r.ok is not None
            kind, res = d.out.get(timeout=60)
            d.proc.join(30)
            assert [h[:2] for h in res["handled"]] == [("enable", True), ("stop", True)]
            wait_for(lambda: ("cell7", "DELETE") in col.alive, what="the token to vanish through the router")
            wait_for(lambda: len(col.cycles("cell7")) >= res["cycles"], timeout=10, what="the last telemetry")
            assert col.cycles("cell7") == list(range(res["cycles"]))
        finally:
            for z in zopen_sessions:
                z.close()
    finally:
        router.close()


def test_sigterm_to_the_sidecar_waits_for_the_loop_to_close_the_ring(tmp_path):
    """A SIGTERM to the whole process group (systemd, ``kill -- -PGID``) reaches the sidecar before the loop
    has pushed its last cycles and its stop event: the sidecar keeps consuming until the loop closes the
    ring, so the recording still holds everything."""
    from rtctrl import config
    from rtctrl.record import new_records
    from rtctrl.recording import read_recording

    cfg = config.load(None, ["telemetry.enabled=false"])
    side = sidecar_of(cfg, tmp_path / "r.mcap", {"test": "sigterm"})
    side.start()
    rec = new_records(1)[0]
    try:
        for k in range(10):
            rec["cycle"] = k
            side.sink.push(rec)
        beat = side.heartbeat
        os.kill(side.pid, signal.SIGTERM)
        # two full passes of its loop after the signal (or its exit): it has seen the signal, the ring empty
        wait_for(lambda: side.heartbeat >= beat + 3 or not side.alive, what="the sidecar to pass its loop")
        for k in range(10, 50):
            rec["cycle"] = k
            side.sink.push(rec)
        side.sink.push_event(0.1, "stop", "signal SIGTERM")
    finally:
        res = side.stop()
    assert res["sidecar"] == "ok" and res["exitcode"] == 0
    assert res["records_offered"] == 50 == res["recorded"] and res["records_lost"] == 0
    got = read_recording(tmp_path / "r.mcap")
    assert np.array_equal(got.cycles["cycle"], np.arange(50))
    assert [e["text"] for e in got.events if e.get("kind") == "stop"] == ["signal SIGTERM"]
    # the metadata the sidecar's sections and values make
    meta = got.metadata
    assert meta["rtctrl.config"] == json.loads(json.dumps(cfg.to_dict())) and meta["rtctrl.run"] == {"test": "sigterm"}
    assert (meta["rtctrl.recording"]["hist_bin"], meta["rtctrl.recording"]["hist_max"]) == (cfg.loop.hist_bin,
                                                                                            cfg.loop.hist_max)
    assert meta["rtctrl.recording"]["chunk_time"] == cfg.recording.chunk_time and "rtctrl.design" not in meta


def test_untaken_commands_expire_unexecuted_and_a_full_mailbox_is_busy(zopen):
    """A stalled loop takes nothing from the mailbox: one command beyond MAILBOX is refused "busy", the
    others expire with a "timeout" reply, and the loop, when it polls again, gets none of them (a command
    the client was told failed is never carried out behind its back): it answers each "expired"."""
    from rtctrl import config
    from rtctrl.telemetry.commands import MAILBOX, STOP_SLOTS, CommandPlane
    from rtctrl.telemetry.ring import Channel
    from rtctrl.telemetry.session import daemon_config, open_session
    from rtctrl.telemetry.sidecar import Sidecar

    port = free_port()
    cfg = config.load(None, [f"telemetry.listen=[tcp/127.0.0.1:{port}]", "telemetry.commands=true",
                             "telemetry.command_timeout=0.3"])
    server = open_session(daemon_config(cfg.telemetry))
    chan = Channel.create(records=16, commands=MAILBOX, stops=STOP_SLOTS)
    plane = CommandPlane(server, cfg.telemetry, chan, lambda *event: None)
    halt = threading.Event()

    def sidecar_side() -> None:                      # the sidecar's polling, as in its main loop
        while not halt.is_set():
            plane.poll()
            time.sleep(0.002)

    poller = threading.Thread(target=sidecar_side)
    poller.start()
    try:
        client = zopen(f"tcp/127.0.0.1:{port}")
        wait_for(lambda: any(r.err is not None for r in client.get("rtctrl/pkm/cmd/bogus", timeout=2.0)),
                 what="the command queryable")
        pending = [client.get("rtctrl/pkm/cmd/disable", payload=nonce(), timeout=60.0) for _ in range(MAILBOX + 1)]
        texts = []
        for handler in pending:
            for r in handler:
                assert r.ok is None
                texts.append(json.loads(r.err.payload.to_bytes())["text"])
    finally:
        halt.set()
        poller.join()
        plane.close()
        server.close()
    try:
        assert len(texts) == MAILBOX + 1
        assert sum(t.startswith("busy") for t in texts) == 1
        assert sum(t.startswith("timeout") and "not carried out" in t for t in texts) == MAILBOX
        loop = Sidecar.__new__(Sidecar)                  # the loop's side of the mailbox only
        loop._chan = chan
        assert len(chan.commands) == MAILBOX             # still in the ring, but expired:
        assert loop.poll_command() is None and len(chan.commands) == 0
        assert len(chan.replies) == MAILBOX and chan.replies.dropped == 0   # each answered "expired"
    finally:
        chan.close()


def test_the_sidecar_beats_before_its_first_batch_and_within_long_batches(tmp_path):
    """Where the sidecar's heartbeat advances (the loop's sign of its life: issue of a restarted,
    niced sidecar whose first backlog batch outlasted the grace): once per pass of its main loop
    *before* the pass's batch, and every _BEAT_RECORDS records written inside a batch. A real
    consumer (recording to a file, telemetry off) on a real channel; its ``step`` is wrapped only to
    note the heartbeat when the first batch begins."""
    from rtctrl import config
    from rtctrl.record import new_records
    from rtctrl.recording import read_recording
    from rtctrl.telemetry import sidecar as sc
    from rtctrl.telemetry.ring import Channel

    cfg = config.load(None, ["telemetry.enabled=false"])
    setup = sc._Setup(telemetry=cfg.telemetry, recording=cfg.recording, record_path=tmp_path / "r.mcap",
                      config_doc=cfg.to_dict(), run_info={}, hist_bin=cfg.loop.hist_bin,
                      hist_max=cfg.loop.hist_max, loop_cpu=None)
    n = 2 * sc._BATCH + 76
    chan = Channel.create(records=4 * sc._BATCH)
    try:
        consumer = sc._Consumer(chan, setup)
        recs = new_records(n)
        recs["cycle"] = np.arange(n)
        for rec in recs[: sc._BATCH]:
            assert chan.records.push(rec)
        before = chan.get("heartbeat")
        assert consumer.step() == sc._BATCH                     # one full batch of the backlog
        assert chan.get("heartbeat") - before == sc._BATCH // sc._BEAT_RECORDS
        for rec in recs[sc._BATCH:]:
            assert chan.records.push(rec)
        chan.set("closed", 1)                                   # the loop has ended: drain and stop
        seen: list[int] = []
        step = consumer.step

        def noted() -> int:
            seen.append(chan.get("heartbeat"))
            return step()
        consumer.step = noted  # type: ignore[method-assign]
        start = chan.get("heartbeat")
        sc._consume(chan, consumer, [], os.getppid())
        assert seen[0] == start + 1                             # beaten before the first batch
        assert seen[1] == seen[0] + sc._BATCH // sc._BEAT_RECORDS + 1   # the batch's beats, the pass's
        consumer.finish()
    finally:
        chan.close()
    assert len(read_recording(tmp_path / "r.mcap").cycles) == n
