"""The shared-memory SPSC ring: order, wrap-around, exact drop counter, never blocking, across processes."""
from __future__ import annotations

import multiprocessing as mp
import os
import subprocess
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np
import pytest

from rtctrl.errors import TelemetryError
from rtctrl.record import CYCLE_DTYPE, new_records
from rtctrl.telemetry.commands import Command
from rtctrl.telemetry.ring import EVENT_DATA_BYTES, Channel, RingError, SpscRing
from rtctrl.telemetry.sidecar import RingSink


@pytest.fixture
def channel():
    ch = Channel.create(records=8, events=4, commands=4, stops=2)
    yield ch
    ch.close()


def test_ring_against_a_deque_model(channel):
    """Random pushes and batched pops agree with a bounded-queue model (order, content, drops)."""
    ring = channel.records
    rng = np.random.default_rng(3)
    model: deque[int] = deque()
    dropped = 0
    out = new_records(5)
    rec = new_records(1)[0]
    got: list[int] = []
    expected: list[int] = []
    k = 0
    for _ in range(400):
        for _ in range(int(rng.integers(0, 7))):
            rec["cycle"] = k
            rec["u"] = k * np.arange(4.0)
            accepted = ring.push(rec)
            assert accepted == (len(model) < 8)
            if accepted:
                model.append(k)
            else:
                dropped += 1
            k += 1
        n = ring.pop_into(out[: int(rng.integers(0, 6))])
        got.extend(out["cycle"][:n].tolist())
        assert np.array_equal(out["u"][:n], out["cycle"][:n, None] * np.arange(4.0))
        for _ in range(n):
            expected.append(model.popleft())
        assert len(ring) == len(model)
    assert got == expected
    assert ring.dropped == dropped > 0
    assert ring.written + ring.dropped == k          # every push accounted exactly once


def test_full_ring_drops_with_exact_count(channel):
    ring = channel.records
    rec = new_records(1)[0]
    results = [ring.push(rec) for _ in range(20)]
    assert results == [True] * 8 + [False] * 12
    assert ring.dropped == 12
    assert ring.pop() is not None and ring.push(rec)   # one freed slot takes one more
    assert ring.dropped == 12 and len(ring) == 8


def test_capacity_and_attach_errors():
    with pytest.raises(RingError, match="capacity"):
        Channel.create(records=1)
    with pytest.raises(RingError, match="a reply could find no slot"):
        Channel.create(records=8, commands=4, stops=2, replies=5)
    with pytest.raises(RingError, match="does not exist"):
        Channel.attach("rtctrl-no-such-segment", (8, 4, 4, 2, 6))
    assert issubclass(RingError, TelemetryError)


def test_events_are_truncated_and_flagged(channel):
    sink = RingSink(channel)
    sink.push_event(1.5, "safety", "x" * 300, {"cycle": 7})
    sink.push_event(2.0, "big", "data too big", {"blob": "y" * (EVENT_DATA_BYTES + 1)})
    sink.push_event(2.5, "ok", "fits", None)
    a, b, c = (channel.events.pop() for _ in range(3))
    assert a["t"] == 1.5 and a["text"] == b"x" * 200 and a["truncated"] and a["data"] == b'{"cycle":7}'
    assert b["data"] == b"" and b["truncated"]
    assert c["kind"] == b"ok" and not c["truncated"] and c["data"] == b""
    for _ in range(6):
        sink.push_event(0.0, "k", "t")
    assert sink.events_dropped == 2


def test_mailbox_round_trip(channel):
    """Commands the sidecar side pushes come out of Sidecar.poll_command's decoding, stop first; every
    command taken out of the mailbox is answered exactly once (expired and stale ones by poll_command)."""
    from rtctrl.command_rules import VERBS
    from rtctrl.telemetry.sidecar import Sidecar

    side = Sidecar.__new__(Sidecar)     # only the channel part; no process
    side._chan = channel
    assert side.poll_command() is None
    later = time.monotonic() + 3600.0
    channel.commands.push((41, VERBS.index("fault_reset"), later))
    cmd = side.poll_command()
    assert cmd == Command(41, "fault_reset") and side.poll_command() is None
    assert channel.get("taken") == 41
    side.reply(cmd, False, "fault_reset not allowed " + "z" * 300)
    rep = channel.replies.pop()
    assert rep["id"] == 41 and not rep["ok"] and len(rep["text"]) == 200
    # expired commands (the plane answers "timeout") are answered "expired", never handed to the loop
    channel.commands.push((42, VERBS.index("enable"), time.monotonic() - 1.0))
    channel.commands.push((43, VERBS.index("disable"), time.monotonic() - 1e-6))
    channel.commands.push((44, VERBS.index("enable"), later))
    channel.stops.push((45, VERBS.index("stop"), later))
    assert side.poll_command() == Command(45, "stop")          # stop first, though pushed last
    side.reply(Command(45, "stop"), True, "stopping")
    assert side.poll_command() == Command(44, "enable") and side.poll_command() is None
    assert len(channel.commands) == 0
    replies = [channel.replies.pop() for _ in range(3)]
    assert [(int(r["id"]), bool(r["ok"])) for r in replies] == [(45, True), (42, False), (43, False)]
    assert all(r["text"].startswith(b"expired") for r in replies[1:])
    # a dead sidecar's commands (id below valid_from) are refused as stale, except stop
    channel.set("valid_from", 100)
    channel.commands.push((46, VERBS.index("disable"), later))
    channel.stops.push((47, VERBS.index("stop"), later))
    assert side.poll_command() == Command(47, "stop") and side.poll_command() is None
    rep = channel.replies.pop()
    assert int(rep["id"]) == 46 and rep["text"].startswith(b"stale")


def test_segments_are_named_by_owner_and_unlinked_on_close(tmp_path):
    from rtctrl.telemetry.ring import SHM_PREFIX, reclaim_stale, segment_name

    ch = Channel.create(records=8)
    path = Path("/dev/shm") / ch.name
    assert ch.name.startswith(f"{SHM_PREFIX}{os.getpid()}-") and path.exists()
    assert ch.name not in reclaim_stale()                     # a live owner's segment is never touched
    ch.close()
    assert not path.exists()
    ch.close()                                                # idempotent
    # names of a dead owner, of a reused pid (other start time) and foreign names, in a scratch folder
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    pid = int(dead.stdout)
    names = [f"{SHM_PREFIX}{pid}-123-abcd", f"{SHM_PREFIX}{os.getpid()}-1-abcd", segment_name(), "other-1-2-ab",
             f"{SHM_PREFIX}{os.getpid()}-x-ab"]
    for n in names:
        (tmp_path / n).write_bytes(b"")
    removed = reclaim_stale(tmp_path)
    assert sorted(removed) == sorted(names[:2])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names[2:])


def test_a_channel_never_closed_is_unlinked_when_collected():
    ch = Channel.create(records=8)
    path = Path("/dev/shm") / ch.name
    del ch
    import gc

    gc.collect()
    assert not path.exists()


def _consumer(name: str, caps: tuple, go, conn) -> None:
    ch = Channel.attach(name, caps)
    go.wait()                               # stalled until the producer has finished
    out = np.zeros(64, CYCLE_DTYPE)
    got = []
    while True:
        n = ch.records.pop_into(out)
        got.extend(out["cycle"][:n].tolist())
        if n == 0 and ch.get("closed"):
            break
    conn.send((got, ch.records.dropped))
    ch.close()


def test_cross_process_stalled_consumer_exact_drops():
    """A consumer process that does not read: the producer completes every push at once (it never
    waits), keeps exactly the first `capacity` records, counts the rest; the consumer then gets them."""
    ch = Channel.create(records=256)
    ctx = mp.get_context("spawn")
    go = ctx.Event()
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_consumer, args=(ch.name, ch.capacities, go, send))
    proc.start()
    rec = new_records(1)[0]
    accepted = []
    for k in range(5000):                   # the consumer is blocked on `go`: a blocking push would hang here
        rec["cycle"] = k
        accepted.append(ch.records.push(rec))
    assert sum(accepted) == 256 and ch.records.dropped == 5000 - 256
    go.set()
    # a second phase with the consumer running: whatever it misses is counted, nothing is duplicated
    for k in range(5000, 60000):
        rec["cycle"] = k
        ch.records.push(rec)
    ch.set("closed", 1)
    got, dropped_seen = recv.recv()
    proc.join(10)
    assert got[:256] == list(range(256))
    assert got == sorted(set(got))                               # in order, no duplicate
    assert len(got) + ch.records.dropped == 60000 == len(got) + dropped_seen
    ch.close()


def test_nbytes_alignment():
    assert SpscRing.nbytes(CYCLE_DTYPE, 3) % 64 == 0
    assert Channel.size((8, 4, 4, 2, 6)) >= 8 * CYCLE_DTYPE.itemsize
