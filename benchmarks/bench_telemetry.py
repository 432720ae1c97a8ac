"""Loop lateness with recording + telemetry on vs off, the in-process-thread variant, zenoh latency.

One run, variants interleaved round by round, each the real loop
(rtctrl.assembly.Assembly.run, MonotonicClock, sim drives, the configured
controller) at 500 Hz for ``--seconds``:

* ``off``        no consumer at all (no recording, no telemetry);
* ``sidecar``    the Sidecar process: MCAP recording of every cycle + zenoh
                 telemetry of every cycle + status, to a subscriber process;
* ``sidecar+cmd`` the same with the command plane on and a client process
                 firing 20 commands/s at it (malformed ones and state-refused ones);
* ``thread``     exactly the same consumer code (recorder + publisher) in a
                 Python thread of the loop's process: why the sidecar exists.

Printed side by side: wake-up lateness p50 / p99 / p99.9 / max and deadline
misses (pooled over the rounds), the median over the rounds of each round's
p99.9 (robust to a burst of load from elsewhere hitting one round: this VM
is shared), records dropped by the ring, telemetry messages received; the
target: sidecar p99.9 (median of rounds) within 10 % of off. Then the
zenoh end-to-end latency on loopback: loop push -> subscriber callback
through the sidecar, and a bare zenoh put -> subscriber callback at 500 Hz.
Both clocks are CLOCK_MONOTONIC of this machine.

    python benchmarks/bench_telemetry.py                 # 4 rounds x 4 s per variant (~1.7 min)
    python benchmarks/bench_telemetry.py --seconds 20 --rounds 6
    python benchmarks/bench_telemetry.py --rt            # loop SCHED_FIFO + mlockall, pinned; helpers off its CPU
    python benchmarks/bench_telemetry.py --variants sidecar record-only telemetry-only   # attribute the cost
    python benchmarks/bench_telemetry.py --soak 60       # sidecar RSS over 60 s at 500 Hz (flat?)

``--soak S`` (``--rate HZ``, default 500) runs no loop: a synthetic producer
pushes records into a real Sidecar (recording, telemetry to the subscriber
process, command plane with a client sending a command per second) and the
sidecar's RSS is sampled every second; printed: the samples and the growth
rate over each half (MB/min). Before the fix the sidecar kept every cycle's
durations for exact percentiles (24 B per cycle and per accumulator, in a
doubling buffer: ~1 MB/min at 500 Hz); it now keeps the first
``rtctrl.telemetry.sidecar.STATS_KEEP`` cycles (histogram percentiles beyond).
What still grows is the MCAP writer's chunk index (one entry per closed
chunk, ~0.4 kB, 2 per second: ~0.05 MB/min), bounded by rotating files.

The subscriber (and the command client) run niced and, with ``--rt``, off
the loop's CPU, as a dashboard on the control PC should; in production they
are on other machines.
"""
from __future__ import annotations

import argparse
import json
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

from rtctrl import config  # noqa: E402

VARIANTS = ("off", "sidecar", "sidecar+cmd", "thread")
#: diagnostic variants (--variants): the sidecar with only one of its two jobs
EXTRA = ("record-only", "telemetry-only")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _peer(listen: list[str], connect: list[str]):
    import zenoh

    conf = zenoh.Config()
    for key, value in (("mode", "peer"), ("listen/endpoints", listen), ("connect/endpoints", connect),
                       ("scouting/multicast/enabled", False), ("scouting/gossip/enabled", False)):
        conf.insert_json5(key, json.dumps(value))
    return zenoh.open(conf)


# ---------------------------------------------------------------------------- helper processes
def _avoid(cpu: int | None) -> None:
    """Keep a helper process off the loop's CPU (as the sidecar does itself) and niced."""
    os.nice(10)
    if cpu is not None:
        os.sched_setaffinity(0, os.sched_getaffinity(0) - {cpu})


def subscriber(endpoint: str, ready, done, out, cpu: int | None) -> None:
    """Listens on ``endpoint``; per robot name: latencies (receipt - push time) and message count.

    Niced and off the loop's CPU like the sidecar: a dashboard on the control PC should not compete
    with the loop either."""
    import zenoh

    _avoid(cpu)
    lat: dict[str, list[float]] = {}
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        t = time.monotonic()
        msg = json.loads(sample.payload.to_bytes())
        with lock:
            lat.setdefault(str(sample.key_expr).split("/")[1], []).append(t - msg["t_wake"] - msg["d_total"])

    z = _peer([endpoint], [])
    sub = z.declare_subscriber("rtctrl/*/telemetry", on_sample)
    ready.set()
    done.wait()
    sub.undeclare()
    z.close()
    with lock:
        out.put({k: np.asarray(v) for k, v in lat.items()})


def raw_publisher(endpoint: str, n: int, period: float, cpu: int | None) -> None:
    """Bare zenoh puts at a fixed rate, stamped with the send time (no sidecar, no recorder)."""
    _avoid(cpu)
    z = _peer([], [endpoint])
    pub = z.declare_publisher("rtctrl/raw/telemetry")
    time.sleep(1.0)                               # let the subscription arrive
    t0 = time.monotonic()
    for k in range(n):
        while time.monotonic() < t0 + k * period:
            time.sleep(0.0002)
        pub.put(json.dumps({"cycle": k, "t_wake": time.monotonic(), "d_total": 0.0}).encode())
    time.sleep(0.5)
    z.close()


def barrage(endpoint: str, name: str, rate: float, stop, cpu: int | None) -> None:
    """A command client: malformed and state-refused commands at ``rate`` per second."""
    _avoid(cpu)
    z = _peer([], [endpoint])
    import uuid

    replayed = json.dumps({"nonce": str(uuid.uuid4())}).encode()
    bad = [("cmd/enable", b"not json"), ("cmd/bogus", b""), ("cmd/stop", b'{"x": 1}'),
           ("cmd/enable", b""), ("cmd/fault_reset", b"[]"), ("cmd/stop", b"[" * 1000),
           ("cmd/disable", replayed), ("cmd/disable", replayed), ("cmd/enable", None)]
    i = 0
    while not stop.is_set():
        key, payload = bad[i % len(bad)]
        if payload is None:           # valid, refused by the loop's state rules (enable while ACTIVE)
            payload = json.dumps({"nonce": str(uuid.uuid4())}).encode()
        for _ in z.get(f"rtctrl/{name}/{key}", payload=payload, timeout=2.0):
            pass
        i += 1
        time.sleep(1.0 / rate)
    z.close()


# ---------------------------------------------------------------------------- one loop run
class EndOfRun:
    """A record sink that stops the loop after ``n`` records: with the command plane on, the loop
    holds the trajectory's end until a stop instead of ending there."""

    def __init__(self, n: int, stop: Any) -> None:
        self._left = n
        self._stop = stop

    def push(self, rec: np.void) -> None:
        self._left -= 1
        if self._left == 0:
            self._stop.set("bench: run length reached")

    def push_event(self, t: float, kind: str, text: str, data: dict | None = None) -> None:
        pass

    def close(self) -> None:
        pass


def run_variant(variant: str, seconds: float, sub_endpoint: str, tmp: Path, ctx, nice: int,
                rt: list[str]) -> dict:
    from rtctrl.assembly import Assembly
    from rtctrl.loop.clock import MonotonicClock
    from rtctrl.loop.runner import StopRequest
    from rtctrl.loop.sinks import ArraySink

    port = free_port()
    name = "bench-" + variant.replace("+", "-")
    cfg = config.load(None, [
        "trajectory.duration=1000", "trajectory.t_end=1000", "loop.max_command_age=1.0",
        "loop.allow_degraded=true",
        f"telemetry.name={name}", f"telemetry.listen=[tcp/127.0.0.1:{port}]",
        f"telemetry.connect=[{sub_endpoint}]", f"telemetry.commands={'true' if variant == 'sidecar+cmd' else 'false'}",
        f"telemetry.sidecar_nice={nice}", *rt,
        f"telemetry.enabled={'false' if variant == 'record-only' else 'true'}",
    ])
    parts = Assembly(cfg, duration=seconds)
    controller = parts.controller()
    drives = parts.drives()
    array = ArraySink(int(seconds / cfg.loop.period) + 10)
    sinks: list = [array]
    side = thread = consumer = chan = None
    stop_barrage = ctx.Event()
    client = None
    record = None if variant == "telemetry-only" else tmp / f"{name}.mcap"
    setup = dict(record_path=record, config_doc=cfg.to_dict(), run_info={"bench": variant},
                 hist_bin=cfg.loop.hist_bin, hist_max=cfg.loop.hist_max, loop_cpu=cfg.loop.realtime.cpu)
    if variant.startswith("sidecar") or variant in EXTRA:
        from rtctrl.telemetry.sidecar import Sidecar

        side = Sidecar(cfg.telemetry, cfg.recording, **setup)
        side.start()
        sinks.append(side.sink)
        if variant == "sidecar+cmd":
            client = ctx.Process(target=barrage, args=(f"tcp/127.0.0.1:{port}", name, 20.0, stop_barrage,
                                                             cfg.loop.realtime.cpu),
                                 daemon=True)
            client.start()
            time.sleep(1.5)                       # client connected and firing before the loop starts
    elif variant == "thread":
        from rtctrl.telemetry.ring import Channel
        from rtctrl.telemetry.sidecar import RingSink, _Consumer, _consume, _Setup

        chan = Channel.create(cfg.telemetry.ring_capacity)
        consumer = _Consumer(chan, _Setup(cfg.telemetry, cfg.recording, **setup))
        thread = threading.Thread(target=_consume, args=(chan, consumer, [], os.getppid()), daemon=True)
        thread.start()
        sinks.append(RingSink(chan))
    time.sleep(0.5)                               # the subscriber's declaration reaches the publisher
    stop = StopRequest()
    if variant == "sidecar+cmd":                  # the command plane holds the loop past its length
        sinks.append(EndOfRun(parts.n_cycles, stop))
    result = parts.run(clock=MonotonicClock(cfg.loop.spin), drives=drives, controller=controller, sinks=sinks,
                       stop=stop, commands=side if variant == "sidecar+cmd" else None)
    drives.shutdown()
    dropped = 0
    commands = None
    if side is not None:
        stop_barrage.set()
        counters = side.stop()
        dropped = counters["ring_dropped"]
        commands = counters.get("commands_rejected")
        if client is not None:
            client.join(10)
    elif thread is not None:
        chan.set("closed", 1)
        thread.join(30)
        dropped = chan.records.dropped
        consumer.finish()
        chan.close()
    rec = array.records
    return {"lateness": rec["lateness"].copy(), "missed": int(rec["missed"].sum()), "cycles": len(rec),
            "dropped": dropped, "commands_rejected": commands, "name": name, "reason": result.reason}


def loop_side_cost() -> tuple[float, float]:
    """Seconds per RingSink.push and per empty Sidecar.poll_command (the loop's whole share)."""
    import timeit

    from rtctrl.record import new_records
    from rtctrl.telemetry.commands import MAILBOX
    from rtctrl.telemetry.ring import Channel
    from rtctrl.telemetry.sidecar import RingSink, Sidecar

    n = 200_000
    chan = Channel.create(n + 1, 4, MAILBOX)
    sink, rec = RingSink(chan), new_records(1)[0]
    push = timeit.timeit(lambda: sink.push(rec), number=n) / n
    side = Sidecar.__new__(Sidecar)           # the loop's side of the mailbox only (stop ring, then commands)
    side._chan = chan
    poll = timeit.timeit(side.poll_command, number=n) / n
    sink._records = sink._events = None
    side._chan = None
    chan.close()
    return push, poll


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def soak(seconds: float, rate: float) -> dict:
    """Sidecar RSS while a synthetic producer pushes ``rate`` records/s for ``seconds`` (see the docstring).

    Returns ``{"t": [...], "rss": [...], "first_half": MB/min, "second_half": MB/min, "dropped": n}``."""
    from rtctrl.record import new_records
    from rtctrl.telemetry.sidecar import Sidecar

    ctx = mp.get_context("spawn")
    sub_endpoint = f"tcp/127.0.0.1:{free_port()}"
    ready, done, out = ctx.Event(), ctx.Event(), ctx.Queue()
    sub = ctx.Process(target=subscriber, args=(sub_endpoint, ready, done, out, None), daemon=True)
    sub.start()
    ready.wait(30)
    port = free_port()
    cfg = config.load(None, ["telemetry.name=soak", f"telemetry.listen=[tcp/127.0.0.1:{port}]",
                             f"telemetry.connect=[{sub_endpoint}]", "telemetry.commands=true"])
    stop_client = ctx.Event()
    client = ctx.Process(target=barrage, args=(f"tcp/127.0.0.1:{port}", "soak", 1.0, stop_client, None), daemon=True)
    with tempfile.TemporaryDirectory() as tmp:
        side = Sidecar(cfg.telemetry, cfg.recording, record_path=Path(tmp) / "soak.mcap", config_doc=cfg.to_dict(),
                       run_info={"bench": "soak"}, hist_bin=cfg.loop.hist_bin, hist_max=cfg.loop.hist_max,
                       loop_cpu=None)
        side.start()
        client.start()
        rec = new_records(1)[0]
        ts, rss = [], []
        t0 = time.monotonic()
        k = 0
        next_sample = 0.0
        while True:
            now = time.monotonic()
            if now - t0 >= seconds:
                break
            while k <= (now - t0) * rate:                 # catch up in bursts: the rate, not the spacing
                rec["cycle"], rec["t_deadline"] = k, t0 + k / rate
                rec["t_wake"] = rec["t_deadline"]
                rec["lateness"] = 1e-5 * (k % 97)
                rec["u"] = np.arange(4.0) * 0.01 * (k % 1000)
                rec["y"] = (0.1 * np.sin(k / rate), 0.0)
                rec["drive_state"] = 2                    # ACTIVE: the client's enable is refused by state
                side.sink.push(rec)
                k += 1
                cmd = side.poll_command()
                if cmd is not None:
                    side.reply(cmd, False, f"{cmd.verb} not allowed in drive state ACTIVE (soak)")
            if now - t0 >= next_sample:
                ts.append(now - t0)
                rss.append(_rss_mb(side.pid))
                next_sample += 1.0
            time.sleep(0.002)
        stop_client.set()
        counters = side.stop()
        client.join(10)
    done.set()
    out.get(timeout=30)
    sub.join(10)
    t, r = np.asarray(ts), np.asarray(rss)
    half = len(t) // 2

    def slope(a: np.ndarray, b: np.ndarray) -> float:
        return float(np.polyfit(a, b, 1)[0] * 60.0) if len(a) >= 2 else float("nan")

    return {"t": t, "rss": r, "first_half": slope(t[:half], r[:half]), "second_half": slope(t[half:], r[half:]),
            "dropped": counters["ring_dropped"], "records": k, "ok": counters["ok"]}


def print_soak(seconds: float, rate: float) -> None:
    res = soak(seconds, rate)
    print(f"sidecar RSS, {seconds:g} s at {rate:g} records/s ({res['records']} records, ring dropped "
          f"{res['dropped']}), recording + telemetry + command plane:")
    for t, m in zip(res["t"][:: max(1, len(res["t"]) // 12)], res["rss"][:: max(1, len(res["t"]) // 12)]):
        print(f"  t {t:6.1f} s  RSS {m:7.2f} MB")
    print(f"growth: first half {res['first_half']:+.3f} MB/min, second half {res['second_half']:+.3f} MB/min "
          f"(second half over {res['t'][-1] - res['t'][len(res['t']) // 2]:.0f} s: "
          f"{res['rss'][-1] - res['rss'][len(res['rss']) // 2]:+.2f} MB)")


def pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if len(x) else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=4.0, help="loop run per variant and round (s)")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--sidecar-nice", type=int, default=config.default().telemetry.sidecar_nice,
                    help="telemetry.sidecar_nice for the sidecar variants (default: the config's)")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS + EXTRA,
                    help="which variants to run (off is the reference and always runs)")
    ap.add_argument("--rt", action="store_true", help="loop under SCHED_FIFO 80 + mlockall, pinned to the "
                    "last CPU (the sidecar then keeps off that CPU); needs the privilege")
    ap.add_argument("--soak", type=float, default=None, metavar="S",
                    help="instead: the sidecar RSS soak for S seconds (no loop)")
    ap.add_argument("--rate", type=float, default=500.0, help="records/s of --soak")
    args = ap.parse_args()
    if args.soak is not None:
        print_soak(args.soak, args.rate)
        return
    cpu = max(os.sched_getaffinity(0)) if args.rt else None
    rt = ["loop.realtime.sched_fifo=true", "loop.realtime.mlockall=true", f"loop.realtime.cpu={cpu}"] if args.rt else []
    ctx = mp.get_context("spawn")
    sub_endpoint = f"tcp/127.0.0.1:{free_port()}"
    ready, done, out = ctx.Event(), ctx.Event(), ctx.Queue()
    sub = ctx.Process(target=subscriber, args=(sub_endpoint, ready, done, out, cpu), daemon=True)
    sub.start()
    ready.wait(30)
    variants = ["off", *[v for v in args.variants if v != "off"]]
    runs: dict[str, list[dict]] = {v: [] for v in variants}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for r in range(args.rounds):
                for v in variants:
                    res = run_variant(v, args.seconds, sub_endpoint, Path(tmp), ctx, args.sidecar_nice, rt)
                    runs[v].append(res)
                    print(f"round {r + 1} {v:<12} cycles {res['cycles']} misses {res['missed']} "
                          f"p99.9 {pct(res['lateness'], 99.9) * 1e6:.0f} us", flush=True)
        raw = ctx.Process(target=raw_publisher, args=(sub_endpoint, 2000, 0.002, cpu), daemon=True)
        raw.start()
        raw.join(60)
    finally:
        done.set()
    latency = out.get(timeout=60)
    sub.join(10)

    print(f"\nloop lateness at 500 Hz, {args.rounds} x {args.seconds:g} s per variant (pooled), us "
          f"(sidecar nice {args.sidecar_nice}{', loop SCHED_FIFO pinned' if args.rt else ''}):")
    print(f"{'variant':<13}{'cycles':>8}{'p50':>8}{'p99':>8}{'p99.9':>8}{'max':>8}{'misses':>8}"
          f"{'dropped':>9}{'telem rx':>10}{'cmds':>6}{'p99.9 med':>11}")
    p999 = {}
    for v in variants:
        lat = np.concatenate([r["lateness"] for r in runs[v]])
        p999[v] = float(np.median([pct(r["lateness"], 99.9) for r in runs[v]]))
        name = runs[v][0]["name"]
        rx = len(latency.get(name, [])) if v != "off" else 0
        cmds = sum(r["commands_rejected"] or 0 for r in runs[v]) if v == "sidecar+cmd" else "-"
        print(f"{v:<13}{len(lat):>8}{pct(lat, 50) * 1e6:>8.1f}{pct(lat, 99) * 1e6:>8.1f}"
              f"{pct(lat, 99.9) * 1e6:>8.1f}{lat.max() * 1e6:>8.0f}{sum(r['missed'] for r in runs[v]):>8}"
              f"{sum(r['dropped'] for r in runs[v]):>9}{rx:>10}{cmds:>6}{p999[v] * 1e6:>11.1f}")
    for v in variants[1:]:
        ratio = p999[v] / p999["off"]
        verdict = "(target <= 1.10: " + ("met)" if ratio <= 1.10 else "NOT met)") if v == "sidecar" else ""
        print(f"p99.9 (median of rounds) {v} / off = {ratio:.2f} {verdict}")
    push, poll = loop_side_cost()
    print(f"\nloop-side cost per cycle: RingSink.push {push * 1e6:.2f} us, empty command poll {poll * 1e6:.2f} us")
    print("\nzenoh end-to-end latency on loopback (receipt - push), us:")
    via = next((runs[v][0]["name"] for v in variants if v in ("sidecar", "sidecar+cmd", "telemetry-only")), "")
    for label, key in ((f"loop -> sidecar -> subscriber ({via})", via), ("bare zenoh put -> subscriber", "raw")):
        x = latency.get(key, np.zeros(0))
        print(f"  {label:<48} n={len(x):<6} p50 {pct(x, 50) * 1e6:7.0f}  p99 {pct(x, 99) * 1e6:7.0f}  "
              f"max {x.max() * 1e6 if len(x) else float('nan'):7.0f}")


if __name__ == "__main__":
    main()
