"""A minimal subscriber for your own dashboard: plain Python, only ``zenoh`` and ``json``.

Run it next to a daemon (``rtctrl run``):

    python -m rtctrl.telemetry.example_subscriber                    # robot "pkm" on this machine
    python -m rtctrl.telemetry.example_subscriber --name '*' \\
        --connect tcp/127.0.0.1:7447 --connect tcp/127.0.0.1:7448     # every robot of two daemons
    python -m rtctrl.telemetry.example_subscriber --duration 10      # stop after 10 s
    python -m rtctrl.telemetry.example_subscriber --exit-when-gone   # stop when the daemon(s) stop

It prints one line per status message (about 1 Hz) and whenever a daemon
appears or goes (liveliness token), and at the end one line per robot:
``<name>: <n> telemetry messages, cycles <first>..<last>``. Copy it and put
your own code into ``on_telemetry`` (called for every cycle record: a dict
with the fields of ``rtctrl.record.CYCLE_DTYPE``, e.g. ``y``, ``r``,
``u``, ``lateness``).

Behind an access-controlled daemon (``config/zenoh-acl.json5``) pass the
credentials with ``--user viewer --password viewer-secret``.
"""
from __future__ import annotations

import argparse
import json
import threading

import zenoh


def session(connect: list[str], user: str | None, password: str | None) -> zenoh.Session:
    """A peer that listens nowhere, does no scouting and connects to the daemons' endpoints."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    if user is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password or ""}))
    return zenoh.open(conf)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--name", default="pkm", help="robot name, or '*' for every robot (default pkm)")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="daemon endpoint (repeatable; default tcp/127.0.0.1:7447)")
    ap.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    ap.add_argument("--exit-when-gone", action="store_true",
                    help="stop once every daemon seen has withdrawn its liveliness token")
    ap.add_argument("--user", default=None)
    ap.add_argument("--password", default=None)
    args = ap.parse_args(argv)

    lock = threading.Lock()                  # zenoh calls back on its own threads
    seen: dict[str, list[int]] = {}          # robot -> [count, first cycle, last cycle]

    def say(text: str) -> None:
        with lock:
            print(text, flush=True)

    def robot(sample: zenoh.Sample) -> str:
        return str(sample.key_expr).split("/")[1]   # rtctrl/<name>/...

    def on_telemetry(sample: zenoh.Sample) -> None:
        rec = json.loads(sample.payload.to_bytes())
        with lock:
            s = seen.setdefault(robot(sample), [0, rec["cycle"], rec["cycle"]])
            s[0] += 1
            s[2] = rec["cycle"]

    def on_status(sample: zenoh.Sample) -> None:
        st = json.loads(sample.payload.to_bytes())
        d = st["deadline"]
        say(f"{st['name']}: {st['state']} cycle {st.get('cycle')} {st['rate_hz']:.1f} Hz, "
            f"lateness p99 {d['lateness_p99'] * 1e6:.0f} us, misses {d['misses']}, "
            f"ring dropped {st['counters']['ring_dropped']}")

    alive: set[str] = set()
    all_gone = threading.Event()

    def on_alive(sample: zenoh.Sample) -> None:
        up = sample.kind == zenoh.SampleKind.PUT
        say(f"{robot(sample)}: {'up' if up else 'gone'}")
        (alive.add if up else alive.discard)(robot(sample))
        if not alive and args.exit_when_gone:
            all_gone.set()

    z = session(args.connect or ["tcp/127.0.0.1:7447"], args.user, args.password)
    base = f"rtctrl/{args.name}"
    subs = [z.declare_subscriber(f"{base}/telemetry", on_telemetry),
            z.declare_subscriber(f"{base}/status", on_status),
            z.liveliness().declare_subscriber(f"{base}/alive", on_alive, history=True)]
    say("subscribed")
    try:
        all_gone.wait(args.duration)     # None = until Ctrl-C (or all gone with --exit-when-gone)
    except KeyboardInterrupt:
        pass
    for sub in subs:
        sub.undeclare()
    z.close()
    for name, (count, first, last) in sorted(seen.items()):
        say(f"{name}: {count} telemetry messages, cycles {first}..{last}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
