"""The command plane under hostile input and load, against real sidecar processes on zenoh loopback
(issue 11, Why 1 and 5). Each test first reproduces what went wrong before:

* one 1 kB command ``[`` x 1024 ended the sidecar (RecursionError in the JSON parser);
* under a flood of other verbs ``stop`` was refused as "busy";
* the reply ring overflowed silently: a carried-out command was answered "timeout (not carried out)";
  and a command the loop took just before its expiry and carried out slowly was answered "timeout";
* a replayed command was accepted;
* two daemons with the same robot name were not detected (one ``stop`` stopped both).
"""
from __future__ import annotations

import json
import os
import random
import signal
import threading
import time

import numpy as np
import pytest

from rtctrl import config
from rtctrl.errors import TelemetryError

from telemetry_fixtures import (Collector, FakeDaemon, connected, free_port, nonce, send, sidecar_of,
                                wait_for)

#: machine-wide state (/dev/shm segments, loopback daemons) or load-sensitive: the serial phase of the
#: suite (pyproject.toml markers), never beside another test file
pytestmark = pytest.mark.serial


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_one_deeply_nested_command_does_not_kill_the_sidecar(tmp_path, daemons, zopen):
    """Why 1: `[` x 1024 on cmd/stop. Before: no reply, the sidecar gone (recording, telemetry and the remote
    stop with it) while the loop ran on. Now: an error reply, refused before parsing; nothing else changes."""
    record = tmp_path / "run.mcap"
    d = FakeDaemon(free_port(), "telemetry.commands=true", record=record).start()
    daemons.append(d)
    z = zopen(d.endpoint)
    col = Collector(z)
    connected(z, col, "pkm")
    d.go.set()
    wait_for(lambda: len(col.cycles("pkm")) >= 50, what="telemetry")
    for payload in (b"[" * 1024, b"{" * 1024, b'{"a":' * 200, b"[" * 5 + b"]" * 5):
        replies = send(z, "rtctrl/pkm/cmd/stop", payload, timeout=10.0)
        assert len(replies) == 1 and not replies[0]["_ok"], payload[:20]
        assert "nested too deeply" in replies[0]["text"] and replies[0]["verb"] == "stop"
    seen = len(col.cycles("pkm"))
    wait_for(lambda: len(col.cycles("pkm")) >= seen + 100, what="telemetry after the hostile commands")
    assert _alive(d.sidecar_pid) and d.sidecar_pid_now == d.sidecar_pid and not d.lost
    (r,) = send(z, "rtctrl/pkm/cmd/stop")                         # the remote stop still works
    assert r["_ok"] and r["text"] == "stop done"
    res = d.result_of_run()
    side = res["sidecar"]
    assert side["ok"] and side["restarts"] == 0 and side["records_unrecorded"] == 0
    from rtctrl.recording import read_recording

    assert np.array_equal(read_recording(record).cycles["cycle"], np.arange(res["cycles"]))


def _fuzz_payloads(rng: random.Random, n: int) -> list[tuple[str, bytes, bool]]:
    """Seeded hostile command queries: (key suffix, payload, certainly valid)."""
    verbs = ["enable", "disable", "start_trajectory", "fault_reset", "stop"]
    weird_keys = ["cmd/" + "x" * 300, "cmd/stop/now", "cmd/ENABLE", "cmd/éñ", "cmd/*", "cmd/**", "cmd/a/b/c/d",
                  "cmd/st$*", "cmd/fault_reset/../stop", "cmd/ena$*"]
    scalars = ["null", "true", "false", "0", "-0", "1e999", "-1e999", "1" + "0" * 900, "1.5", '"x"', '""',
               "NaN", "Infinity", "-Infinity", "[]", "{}", '"\\ud800"', '"\\u0000"']
    out: list[tuple[str, bytes, bool]] = []
    for i in range(n):
        kind = rng.randrange(12)
        verb = rng.choice(verbs)
        key = f"cmd/{verb}"
        if kind == 0:                                    # deep nesting, within and beyond the size limit
            depth = rng.choice([5, 6, 50, 500, 1024, 3000])
            o = rng.choice("[{")
            c = "]" if o == "[" else "}"
            body = (o if o == "[" else '{"a":') * depth + ("1" if o == "[" else "1") + c * depth
            payload = body.encode()
        elif kind == 1:                                  # huge and odd numbers in every field
            field = rng.choice(["seq", "client", "reason", "nonce"])
            payload = json.dumps({"client": "fz"})[:-1].encode() + f', "{field}": {rng.choice(scalars)}}}'.encode()
        elif kind == 2:                                  # bad UTF-8 and random bytes
            payload = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
        elif kind == 3:                                  # wrong types at the top
            payload = rng.choice(scalars).encode()
        elif kind == 4:                                  # wrong types for each field
            payload = json.dumps({rng.choice(["client", "reason", "seq", "nonce"]):
                                  rng.choice([[1], {"a": 1}, 1.5, True, None, "", "x" * 70])}).encode()
        elif kind == 5:                                  # extra and duplicate keys
            payload = (b'{"nonce": "abcdefgh1", "nonce": "abcdefgh2"}' if rng.random() < 0.5
                       else json.dumps({"nonce": f"n{i:08d}", "force": True}).encode())
        elif kind == 6:                                  # weird keys
            key = rng.choice(weird_keys)
            payload = nonce()
        elif kind == 7:                                  # oversized
            payload = b'{"reason": "' + b"r" * rng.randrange(1000, 5000) + b'"}'
        elif kind == 8:                                  # strings full of brackets (must not count as depth)
            payload = json.dumps({"nonce": f"b{i:08d}", "reason": "[{" * 40}).encode()
            key = f"cmd/{rng.choice(verbs[:4])}"
        elif kind == 9:                                  # unterminated / truncated JSON
            text = json.dumps({"client": "fz", "seq": i, "reason": "cut"})
            payload = text[: rng.randrange(1, len(text))].encode()
        elif kind == 10:                                 # valid (never stop: it would end the run)
            key = f"cmd/{rng.choice(verbs[:4])}"
            payload = nonce()
        else:                                            # control characters, NUL, escapes
            payload = b'{"nonce": "' + bytes(rng.randrange(32) for _ in range(12)) + b'"}'
        out.append((key, payload, kind in (8, 10)))
    return out


def test_seeded_fuzz_of_the_command_parser(daemons, zopen):
    """500 seeded hostile queries (deep nesting, huge numbers, bad UTF-8, wrong types, odd keys, oversized,
    truncated): every one gets exactly one reply, the sidecar survives them all and the loop keeps its
    records; the valid ones reach the loop, nothing else does."""
    rng = random.Random(20240611)
    queries = _fuzz_payloads(rng, 500)
    d = FakeDaemon(free_port(), "telemetry.commands=true", "telemetry.command_timeout=5").start()
    daemons.append(d)
    z = zopen(d.endpoint)
    col = Collector(z)
    connected(z, col, "pkm")
    d.go.set()
    t0 = time.monotonic()
    texts, must_reach = [], []
    for key, payload, valid in queries:
        replies = send(z, f"rtctrl/pkm/{key}", payload, timeout=15.0)
        assert len(replies) == 1, (key, payload[:60], replies)
        texts.append(replies[0]["text"])
        if valid:
            must_reach.append(replies[0]["text"])
    elapsed = time.monotonic() - t0
    assert len(texts) == 500 and elapsed < 120
    assert _alive(d.sidecar_pid) and d.sidecar_pid_now == d.sidecar_pid and not d.lost
    (r,) = send(z, "rtctrl/pkm/cmd/stop")
    assert r["_ok"]
    res = d.result_of_run()
    side = res["sidecar"]
    assert side["ok"] and side["restarts"] == 0 and side["records_lost"] == 0
    assert side["commands_accepted"] + side["commands_rejected"] == 501

    def from_the_loop(text: str) -> bool:            # the fake loop answers "<verb> done" or a state refusal
        return text.endswith(" done") or "not allowed in drive state" in text or "already running" in text

    assert must_reach and all(from_the_loop(t) for t in must_reach)
    assert len(res["handled"]) == sum(map(from_the_loop, texts)) + 1      # exactly those reached it (+ stop)


def test_stop_is_never_busy_and_goes_first_under_a_flood(daemons, zopen):
    """Why 5: a full mailbox used to refuse `stop` as busy. Now 40 `disable`s fill the mailbox of a loop
    that takes nothing; 5 `stop`s still find a slot (they share one), and the first command the loop takes
    when it polls again is the stop."""
    from rtctrl.telemetry.commands import MAILBOX

    d = FakeDaemon(free_port(), "telemetry.commands=true", stallable=True, all_ok=True).start()
    daemons.append(d)
    z = zopen(d.endpoint)
    col = Collector(z)
    connected(z, col, "pkm")
    d.options["stall"].set()
    d.go.set()
    flood = [z.get("rtctrl/pkm/cmd/disable", payload=nonce(), timeout=60.0) for _ in range(40)]
    busy = 0
    for handler in flood[MAILBOX:]:                       # the ones beyond the mailbox are refused at once
        (r,) = list(handler)
        assert r.err is not None
        busy += json.loads(r.err.payload.to_bytes())["text"].startswith("busy")
    assert busy == 40 - MAILBOX
    stops = [z.get("rtctrl/pkm/cmd/stop", payload=nonce(), timeout=60.0) for _ in range(5)]
    # a barrier, not a sleep: the plane handles one session's queries in order, so once a disable sent after
    # the stops is answered "busy", all five stops are in (beside CPU hogs 0.3 s was not always enough)
    (barrier,) = list(z.get("rtctrl/pkm/cmd/disable", payload=nonce(), timeout=60.0))
    assert barrier.err is not None and json.loads(barrier.err.payload.to_bytes())["text"].startswith("busy")
    d.options["stall"].clear()                            # the loop polls again
    answers = []
    for handler in stops:
        (r,) = list(handler)
        answers.append((r.ok is not None, json.loads((r.ok or r.err).payload.to_bytes())["text"]))
    res = d.result_of_run()
    assert res["handled"][0][0] == "stop" and len(res["handled"]) == 1  # stop first; the run ends there
    stop_id = res["handled"][0][2]
    assert answers == [(True, f"stop done {stop_id}")] * 5
    for handler in flood[:MAILBOX]:                       # never taken: told so, never "carried out"
        (r,) = list(handler)
        assert r.err is not None and "not carried out" in json.loads(r.err.payload.to_bytes())["text"]
    assert res["sidecar"]["replies_dropped"] == 0 and res["sidecar"]["ok"]


def test_replies_are_never_lost_or_wrong_under_a_burst(daemons, zopen):
    """Why 5: the reply ring (16 slots) overflowed silently when the sidecar, resuming, pushed a burst of
    queued commands that a greedy loop carried out before the sidecar read the earlier replies: a carried-out
    command was answered "timeout (not carried out)". Now the plane counts every reply slot it promised:
    every command the loop carried out is answered ok with its id, every other one is refused "busy"."""
    d = FakeDaemon(free_port(), "telemetry.commands=true", greedy=True).start()
    daemons.append(d)
    z = zopen(d.endpoint)
    col = Collector(z)
    connected(z, col, "pkm")
    d.go.set()
    handlers = []
    for burst in range(4):
        os.kill(d.sidecar_pid, signal.SIGSTOP)             # queries pile up for the frozen sidecar
        try:
            handlers += [z.get(f"rtctrl/pkm/cmd/{('enable', 'disable')[i % 2]}", payload=nonce(), timeout=60.0)
                         for i in range(120)]
            time.sleep(0.3)
        finally:
            os.kill(d.sidecar_pid, signal.SIGCONT)          # ... and arrive at once
        time.sleep(0.5)
    answered: dict[int, str] = {}
    texts = []
    for handler in handlers:
        (r,) = list(handler)
        body = json.loads((r.ok or r.err).payload.to_bytes())
        texts.append(body["text"])
        if r.ok is not None:
            answered[body["id"]] = body["text"]
    (r,) = send(z, "rtctrl/pkm/cmd/stop")
    assert r["_ok"]
    res = d.result_of_run()
    carried_out = {cid: verb for verb, _, cid in res["handled"] if verb != "stop"}
    assert {cid: f"{verb} done {cid}" for cid, verb in carried_out.items()} == answered
    assert all(t.startswith(("busy", f"{'enable'}", "disable")) for t in texts)
    assert not any("timeout" in t for t in texts)
    assert res["sidecar"]["replies_dropped"] == 0 and len(answered) >= 16


def test_a_command_taken_just_in_time_and_carried_out_slowly_is_not_answered_timeout(daemons, zopen):
    """`enable` waits for the drives: the loop answers long after the command's expiry + margin. Before, the
    client got "timeout (not carried out)" for a command that was carried out; now the plane sees that the
    loop took it (control word `taken`) and waits for the real answer."""
    d = FakeDaemon(free_port(), "telemetry.commands=true", "telemetry.command_timeout=0.3",
                   slow={"enable": 2.5}).start()
    daemons.append(d)
    z = zopen(d.endpoint)
    col = Collector(z)
    connected(z, col, "pkm")
    d.go.set()
    t0 = time.monotonic()
    (r,) = send(z, "rtctrl/pkm/cmd/enable", timeout=30.0)
    assert r["_ok"] and r["text"] == "enable done" and time.monotonic() - t0 >= 2.4
    (r,) = send(z, "rtctrl/pkm/cmd/stop", timeout=30.0)
    assert r["_ok"]
    res = d.result_of_run()
    assert [h[:2] for h in res["handled"]] == [("enable", True), ("stop", True)]


def test_replayed_and_stale_commands_are_refused(daemons, zopen):
    """Why 5: a captured command replayed used to be accepted. Now a nonce is good once and a client's seq
    must increase; each refusal says why, and the loop never sees the replay."""
    d = FakeDaemon(free_port(), "telemetry.commands=true").start()
    daemons.append(d)
    z = zopen(d.endpoint)
    col = Collector(z)
    connected(z, col, "pkm")
    d.go.set()
    captured = nonce()
    (r,) = send(z, "rtctrl/pkm/cmd/enable", captured)
    assert r["_ok"]
    (r,) = send(z, "rtctrl/pkm/cmd/disable", nonce())
    assert r["_ok"]
    (r,) = send(z, "rtctrl/pkm/cmd/enable", captured)                # the replay
    assert not r["_ok"] and r["text"].startswith("replayed: nonce")
    (r,) = send(z, "rtctrl/pkm/cmd/enable", b'{"client": "hmi", "seq": 10}')
    assert r["_ok"]
    for payload in (b'{"client": "hmi", "seq": 10}', b'{"client": "hmi", "seq": 9}'):
        (r,) = send(z, "rtctrl/pkm/cmd/disable", payload)
        assert not r["_ok"] and r["text"].startswith("stale: seq") and "hmi" in r["text"]
    (r,) = send(z, "rtctrl/pkm/cmd/disable", b'{"client": "hmi", "seq": 11}')
    assert r["_ok"]
    (r,) = send(z, "rtctrl/pkm/cmd/disable", b'{"client": "other", "seq": 1}')   # per client
    assert not r["_ok"] and "not allowed in drive state INACTIVE" in r["text"]
    (r,) = send(z, "rtctrl/pkm/cmd/disable", b"")
    assert not r["_ok"] and "replay protection" in r["text"]
    (r,) = send(z, "rtctrl/pkm/cmd/stop")
    assert r["_ok"]
    res = d.result_of_run()
    assert [h[:2] for h in res["handled"]] == [("enable", True), ("disable", True), ("enable", True),
                                               ("disable", True), ("disable", False), ("stop", True)]


def test_a_second_daemon_with_the_same_name_refuses_to_start(tmp_path, daemons, zopen):
    """Why 5: two daemons with the same robot name on one zenoh network went unnoticed (a stop reached
    both). Now the second one's start fails with one line naming telemetry.name, and leaves no recording;
    a daemon with another name joins the same network fine."""
    a = FakeDaemon(free_port(), "telemetry.commands=true").start()
    daemons.append(a)
    z = zopen(a.endpoint)
    col = Collector(z)
    connected(z, col, "pkm")
    record = tmp_path / "second.mcap"
    cfg = config.load(None, [f"telemetry.listen=[tcp/127.0.0.1:{free_port()}]", f"telemetry.connect=[{a.endpoint}]",
                             "telemetry.commands=true"])
    side = sidecar_of(cfg, record, {})
    with pytest.raises(TelemetryError) as err:
        side.start()
    text = str(err.value)
    assert text.startswith("telemetry.name: robot name 'pkm' is already held by a live daemon") and "\n" not in text
    assert not record.exists() and not side.alive and side.stop()["sidecar"] == "failed"
    other = FakeDaemon(free_port(), "telemetry.name=pkm2", f"telemetry.connect=[{a.endpoint}]").start()
    daemons.append(other)
    res = other.finish()
    assert res["sidecar"]["ok"]
    a.go.set()
    (r,) = send(z, "rtctrl/pkm/cmd/stop")
    assert r["_ok"]
    assert a.result_of_run()["sidecar"]["ok"]


def test_a_flood_of_queries_does_not_stall_the_recording(tmp_path, daemons, zopen):
    """A client firing malformed queries from 4 threads as fast as zenoh takes them: every record still
    reaches the recording (the plane handles a bounded number of queries per pass)."""
    record = tmp_path / "flood.mcap"
    d = FakeDaemon(free_port(), "telemetry.commands=true", record=record).start()
    daemons.append(d)
    z = zopen(d.endpoint)
    col = Collector(z)
    connected(z, col, "pkm")
    d.go.set()
    counts = [0] * 4
    per_thread = 40                        # a fixed flood, not a timed one: the test must not depend on speed

    def fire(i: int) -> None:
        for _ in range(per_thread):
            for _ in z.get("rtctrl/pkm/cmd/enable", payload=b"[" * 900, timeout=5.0):
                counts[i] += 1

    threads = [threading.Thread(target=fire, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    (r,) = send(z, "rtctrl/pkm/cmd/stop")
    assert r["_ok"]
    res = d.result_of_run()
    side = res["sidecar"]
    assert sum(counts) == 4 * per_thread                  # every query answered
    assert side["ok"] and side["ring_dropped"] == 0 and side["records_unrecorded"] == 0
