"""Sidecar CPU with the live Foxglove server off / on without a client / on with a client; its latency.

First the cost itself, robust to a loaded machine: a :class:`LiveServer` in this process is fed
10 s of *loop time* of 500 Hz records (synthetic clock, one record per batch as the polling sidecar
moves them) as fast as it takes them, once without a client and once with a WebSocket client
process subscribed to every topic; printed: the process CPU (every thread: the SDK's server
threads too) per second of loop time, i.e. the share of a core the live view costs at 500 Hz.

Then the whole sidecar, end to end. No loop: a synthetic producer pushes 500 Hz records (the tool
on a circle, angles by the model's IK, so that the scene is the real one) into a real Sidecar that
records every cycle to an MCAP file (zenoh off: the difference is the Foxglove server alone).
Variants, interleaved round by round (this VM is shared: a burst of load elsewhere hits one round,
not one variant):

* ``off``     ``foxglove.enabled: false``;
* ``idle``    the server on, no client connected;
* ``client``  the server on, a WebSocket client process subscribed to every topic
              (``/rtctrl/scene`` 25 Hz, ``/rtctrl/tf``, ``/rtctrl/cycle`` 50 Hz, status, events, log).

Printed per variant: the sidecar process's CPU (user + system, from /proc) per wall second,
median over the rounds, and with a client the messages it received per second; then the
latency push -> client receive of ``/rtctrl/cycle`` (the message's log time is the record's
``t_deadline``, taken at the push, plus the offset to the Unix epoch; the client stamps its
receive with the Unix clock: one machine, so one clock): p50 / p99 / max.

    python benchmarks/bench_foxglove.py                       # 3 rounds x 6 s per variant (~1.5 min)
    python benchmarks/bench_foxglove.py --seconds 10 --rounds 5
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

RATE = 500.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _client(port: int, ready: Any, halt: Any, out: Any) -> None:
    """Subscribe to every advertised topic; count messages, keep the cycle latencies (ns)."""
    from websockets.sync.client import connect

    os.nice(5)
    counts: dict[str, int] = {}
    latency: list[int] = []
    with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.websocket.v1", "foxglove.sdk.v1"]) as ws:
        json.loads(ws.recv())
        topics: dict[int, str] = {}
        end = time.monotonic() + 5
        while len(topics) < 7 and time.monotonic() < end:   # the 7 channels, maybe in several messages
            try:
                adv = json.loads(ws.recv(timeout=1))
            except TimeoutError:
                break
            topics.update({c["id"]: c["topic"] for c in adv.get("channels", [])})
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": i} for i in topics]}))
        ready.set()
        while not halt.is_set():
            try:
                msg = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            now = time.time_ns()
            if isinstance(msg, bytes) and msg[0] == 1:
                topic = topics[int.from_bytes(msg[1:5], "little")]
                counts[topic] = counts.get(topic, 0) + 1
                if topic == "/rtctrl/cycle":
                    latency.append(now - int.from_bytes(msg[5:13], "little"))
    out.put({"counts": counts, "latency": latency})


def _micro(loop_seconds: float) -> dict[str, float]:
    """Process CPU s per loop-time s of a LiveServer fed 500 Hz records: without, with a client."""
    from rtctrl import config
    from rtctrl.model.kinematics import Kinematics
    from rtctrl.model.trajectory import Reference
    from rtctrl.record import new_records
    from rtctrl.telemetry.foxglove_live import LiveServer
    from rtctrl.telemetry.scene import SceneGeometry

    cfg = config.load(None, ["foxglove.enabled=true", f"foxglove.port={_free_port()}"])
    kin = Kinematics(cfg.robot)
    scene = SceneGeometry(kin, Reference(cfg.trajectory).path_points(), cfg.robot.workspace_half)
    ring = [(p, kin.ik(p)) for p in (0.03 * np.array([math.cos(a), math.sin(a)])
                                     for a in np.linspace(0, 2 * math.pi, 1000, endpoint=False))]
    out: dict[str, float] = {}
    buf = new_records(1)
    for variant in ("idle", "client"):
        live = LiveServer(cfg.foxglove, name="bench", scene=scene)
        ctx = mp.get_context("spawn")
        ready, halt, q = ctx.Event(), ctx.Event(), ctx.Queue()
        client = None
        if variant == "client":
            client = ctx.Process(target=_client, args=(live.port, ready, halt, q), daemon=True)
            client.start()
            ready.wait(60)
            time.sleep(0.5)                               # the subscription reaches the server
        n = int(loop_seconds * RATE)
        c0 = time.process_time()
        for k in range(n):
            p, theta = ring[k % len(ring)]
            buf["cycle"], buf["t_deadline"], buf["y"], buf["r"], buf["theta"] = k, 1000.0 + k / RATE, p, p, theta
            live.records(buf, 1)
        cpu = time.process_time() - c0
        out[variant] = cpu / loop_seconds
        out[f"{variant}_sent"] = float(sum(live.counters.values()))
        halt.set()
        if client is not None:
            q.get(timeout=60)
            client.join(30)
        live.close()
    return out


def _round(variant: str, seconds: float, folder: Path) -> dict[str, Any]:
    from rtctrl import config
    from rtctrl.model.kinematics import Kinematics
    from rtctrl.model.trajectory import Reference
    from rtctrl.record import new_records
    from rtctrl.telemetry.scene import SceneGeometry
    from rtctrl.telemetry.sidecar import Sidecar

    port = _free_port()
    cfg = config.load(None, ["telemetry.enabled=false", f"foxglove.enabled={variant != 'off'}",
                             f"foxglove.port={port}"])
    kin = Kinematics(cfg.robot)
    scene = SceneGeometry(kin, Reference(cfg.trajectory).path_points(), cfg.robot.workspace_half)
    side = Sidecar(cfg.telemetry, cfg.recording, record_path=folder / f"{variant}-{time.monotonic_ns()}.mcap",
                   config_doc=cfg.to_dict(), run_info={"bench": "foxglove"}, hist_bin=cfg.loop.hist_bin,
                   hist_max=cfg.loop.hist_max, loop_cpu=None, foxglove=cfg.foxglove, scene=scene)
    side.start()
    ctx = mp.get_context("spawn")
    ready, halt, out = ctx.Event(), ctx.Event(), ctx.Queue()
    client = None
    if variant == "client":
        client = ctx.Process(target=_client, args=(port, ready, halt, out), daemon=True)
        client.start()
        ready.wait(60)
    stop = threading.Event()
    # the angles of one revolution of the circle, computed before the window (IK is not what we measure)
    ring = [(p, kin.ik(p)) for p in (0.03 * np.array([math.cos(a), math.sin(a)])
                                     for a in np.linspace(0, 2 * math.pi, 1000, endpoint=False))]

    def produce() -> None:
        rec = new_records(1)[0]
        t0, k = time.monotonic(), 0
        while not stop.is_set():
            deadline = t0 + k / RATE
            time.sleep(max(0.0, deadline - time.monotonic()))
            p, theta = ring[k % len(ring)]
            rec["cycle"], rec["t_deadline"], rec["t_wake"] = k, time.monotonic(), time.monotonic()
            rec["y"], rec["r"], rec["theta"] = p, p, theta
            side.sink.push(rec)
            k += 1

    producer = threading.Thread(target=produce, daemon=True)
    producer.start()
    time.sleep(1.0)                                       # warm-up: the server's first subscription, chunks
    pid = side.pid
    assert pid is not None
    c0, w0 = _cpu_seconds(pid), time.monotonic()
    time.sleep(seconds)
    c1, w1 = _cpu_seconds(pid), time.monotonic()
    stop.set()
    producer.join(10)
    halt.set()
    got = out.get(timeout=60) if client is not None else {"counts": {}, "latency": []}
    if client is not None:
        client.join(30)
    summary = side.stop()
    assert summary["ok"], summary
    return {"cpu": (c1 - c0) / (w1 - w0), "counts": got["counts"], "latency": got["latency"],
            "window": seconds + 1.0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    micro = _micro(10.0)
    print("live server cost, 10 s of loop time at 500 Hz (process CPU, every thread, per loop second):")
    print(f"  no client        {100 * micro['idle']:6.2f} % of a core ({micro['idle_sent']:.0f} messages)")
    print(f"  client, all topics {100 * micro['client']:4.2f} % of a core ({micro['client_sent']:.0f} messages: "
          f"scene 25 Hz + tf, cycle 50 Hz)")
    variants = ("off", "idle", "client")
    results: dict[str, list[dict[str, Any]]] = {v: [] for v in variants}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.rounds):
            for v in variants:
                results[v].append(_round(v, args.seconds, Path(tmp)))
    print(f"sidecar CPU (user+system per wall second), {RATE:g} Hz records, recording on, zenoh off; "
          f"median of {args.rounds} rounds x {args.seconds:g} s")
    base = float(np.median([r["cpu"] for r in results["off"]]))
    for v in variants:
        cpu = float(np.median([r["cpu"] for r in results[v]]))
        print(f"  {v:7s} {100 * cpu:6.1f} % of a core   (x{cpu / base:.2f} of off; rounds: "
              + ", ".join(f"{100 * r['cpu']:.1f}" for r in results[v]) + ")")
    counts: dict[str, float] = {}
    for r in results["client"]:
        for topic, n in r["counts"].items():
            counts[topic] = counts.get(topic, 0.0) + n / r["window"] / args.rounds
    print("  client received per second: " + ", ".join(f"{t} {n:.1f}" for t, n in sorted(counts.items())))
    lat = np.concatenate([np.asarray(r["latency"], dtype=float) for r in results["client"]]) / 1e6
    if len(lat):
        print(f"latency push -> client, /rtctrl/cycle ({len(lat)} messages): p50 {np.percentile(lat, 50):.2f} ms, "
              f"p99 {np.percentile(lat, 99):.2f} ms, max {lat.max():.2f} ms")


if __name__ == "__main__":
    main()
