"""Real processes and real zenoh on loopback for the telemetry tests: a fake 500 Hz loop feeding a real
Sidecar, zenoh client sessions, a collector of everything published. No mocks."""
from __future__ import annotations

import itertools
import json
import multiprocessing as mp
import os
import socket
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]
PERIOD = 0.002
STATE = {"INACTIVE": 1, "ACTIVE": 2, "FAULT": 3}
#: indices of FakeDaemon.shared
PUSHED, SIDECAR_PID, LOST, RESTARTS, HANDLED = range(5)


#: ports each test process draws from, below the kernel's ephemeral range (see :func:`free_port`)
_PORT_BLOCK = 400
_PORT_BASE = 20000
_ports_given = itertools.count()


def _port_block() -> range | None:
    """This process's own block: one per pytest-xdist worker ("gw3" -> block 4), block 0 otherwise;
    None where it would reach into the ephemeral range (a host whose range starts low)."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    index = int(worker[2:]) + 1 if worker.startswith("gw") and worker[2:].isdigit() else 0
    start = _PORT_BASE + index * _PORT_BLOCK
    try:
        ephemeral_low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None
    return range(start, start + _PORT_BLOCK) if start + _PORT_BLOCK <= ephemeral_low else None


def free_port() -> int:
    """A loopback TCP port that binds now and that no other test process of this run is handed.

    ``bind(0)`` picks from the kernel's ephemeral range, the range outgoing connections take their source
    ports from, and it is free for every worker alike: between the pick and the daemon's bind, a parallel
    test's zenoh connection or pick may take it (CI: "Address already in use"). So each pytest-xdist
    worker walks its own block below that range, starting at an offset from its pid (two runs side by
    side rarely meet), and skips a port that does not bind without SO_REUSEADDR (listened on, or still
    in TIME_WAIT). Where no block fits below the range, the kernel's pick (``bind(0)``), as before."""
    block = _port_block()
    if block is None:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return int(s.getsockname()[1])
    for _ in range(len(block)):
        port = block[(os.getpid() + next(_ports_given)) % len(block)]
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        return port
    raise RuntimeError(f"no free loopback port in {block}")


def nonce() -> bytes:
    """A command payload with a fresh nonce (replay protection)."""
    return json.dumps({"nonce": str(uuid.uuid4())}).encode()


def sidecar_of(cfg, record_path: Path | None, run_info: dict, **kw: Any):
    """The Sidecar the daemon builds from a whole config: its two sections plus the explicit values."""
    from rtctrl.telemetry.sidecar import Sidecar

    return Sidecar(cfg.telemetry, cfg.recording, record_path=record_path, config_doc=cfg.to_dict(),
                   run_info=run_info, hist_bin=cfg.loop.hist_bin, hist_max=cfg.loop.hist_max,
                   loop_cpu=cfg.loop.realtime.cpu, **kw)


# ---------------------------------------------------------------------------- the test producer ("loop")
def fake_loop(overrides: list[str], record: str | None, go, halt, out, shared, options: dict) -> None:
    """A 500 Hz synthetic loop feeding a real Sidecar (runs in its own spawned process).

    It polls the command mailbox every cycle (unless ``options["stall"]``, an Event, is set) and applies
    :func:`rtctrl.command_rules.refusal` to a drive-state variable it writes into the records, or, with
    ``options["all_ok"]``, carries every command out; ``options["greedy"]`` takes every waiting command
    in each cycle (the real loop takes one); ``options["slow"]`` = {verb: s} makes carrying a verb out
    take that long. ``shared`` (a RawArray) shows the cycles pushed, the sidecar's pid, Sidecar.lost,
    its restarts and the commands handled."""
    from rtctrl import config
    from rtctrl.command_rules import refusal
    from rtctrl.record import new_records

    cfg = config.load(None, overrides)
    side = sidecar_of(cfg, Path(record) if record else None, {"test": "fake_loop"}, restarts=options.get("restarts"))
    if options.get("hang_timeout"):
        import rtctrl.telemetry.sidecar as sidecar_module

        sidecar_module.HANG_TIMEOUT = float(options["hang_timeout"])
    try:
        side.start()
    except Exception as exc:  # noqa: BLE001 - the test wants to see it
        out.put(("error", f"{type(exc).__name__}: {exc}"))
        return
    shared[SIDECAR_PID] = side.pid
    out.put(("ready", side.pid))
    go.wait(60)
    stall = options.get("stall")
    all_ok = options.get("all_ok", False)
    greedy = options.get("greedy", False)
    slow = options.get("slow", {})
    rec = new_records(1)[0]
    state, running, handled = "INACTIVE", False, []
    lost_seen = []
    t0 = time.monotonic()
    k = 0
    while not halt.is_set():
        deadline = t0 + k * PERIOD
        time.sleep(max(0.0, deadline - time.monotonic()))
        wake = time.monotonic()
        rec["cycle"], rec["t_deadline"], rec["t_wake"], rec["lateness"] = k, deadline, wake, wake - deadline
        rec["r"] = (0.1 * np.sin(k * PERIOD), 0.0)
        rec["y"] = rec["r"] + (1e-4 * np.cos(k), 0.0)
        rec["u"] = np.arange(4.0) * 0.01 * k
        rec["drive_state"] = STATE[state]
        side.sink.push(rec)
        k += 1
        shared[PUSHED] = k
        shared[LOST] = int(side.lost)
        shared[RESTARTS] = side.restarts
        shared[SIDECAR_PID] = side.pid or 0
        if side.lost and (not lost_seen or lost_seen[-1][1] is not None):
            lost_seen.append([k, None])
        elif not side.lost and lost_seen and lost_seen[-1][1] is None:
            lost_seen[-1][1] = k
        if stall is not None and stall.is_set():
            continue
        if greedy:
            stop_now = False
            while (cmd := side.poll_command()) is not None:
                handled.append((cmd.verb, True, cmd.id))
                side.reply(cmd, True, f"{cmd.verb} done {cmd.id}")
                stop_now |= cmd.verb == "stop"
            shared[HANDLED] = len(handled)
            if stop_now:
                break
            continue
        cmd = side.poll_command()
        if cmd is None:
            continue
        if cmd.verb in slow:
            time.sleep(slow[cmd.verb])
        if all_ok:
            handled.append((cmd.verb, True, cmd.id))
            shared[HANDLED] = len(handled)
            side.reply(cmd, True, f"{cmd.verb} done {cmd.id}")
            if cmd.verb == "stop":
                break
            continue
        why = refusal(cmd.verb, state, running)
        handled.append((cmd.verb, why is None, cmd.id))
        shared[HANDLED] = len(handled)
        if why is not None:
            side.reply(cmd, False, why)
            continue
        if cmd.verb == "enable":
            state = "ACTIVE"
        elif cmd.verb == "disable":
            state, running = "INACTIVE", False
        elif cmd.verb == "start_trajectory":
            running = True
        elif cmd.verb == "fault_reset":
            state = "INACTIVE"
        side.reply(cmd, True, f"{cmd.verb} done")
        if cmd.verb == "stop":
            break
    out.put(("done", {"cycles": k, "handled": handled, "lost_seen": lost_seen, "sidecar": side.stop()}))


class FakeDaemon:
    def __init__(self, port: int, *settings: str, record: Path | None = None, **options: Any) -> None:
        ctx = mp.get_context("spawn")
        self.port = port
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.go, self.halt, self.out = ctx.Event(), ctx.Event(), ctx.Queue()
        self.shared = ctx.RawArray("q", 5)
        if options.pop("stallable", False):
            options["stall"] = ctx.Event()
        self.options = options
        # command_timeout: a stalled VM must not turn the loop's answer into a timeout reply
        overrides = [f"telemetry.listen=[{self.endpoint}]", "telemetry.status_period=0.2",
                     "telemetry.command_timeout=30", *settings]
        self.proc = ctx.Process(target=fake_loop, args=(overrides, str(record) if record else None,
                                                        self.go, self.halt, self.out, self.shared, options))
        self.result: dict | None = None

    @property
    def pushed(self) -> int:
        return self.shared[PUSHED]

    @property
    def sidecar_pid_now(self) -> int:
        return self.shared[SIDECAR_PID]

    @property
    def handled(self) -> int:
        return self.shared[HANDLED]

    @property
    def lost(self) -> bool:
        return bool(self.shared[LOST])

    def launch(self) -> "FakeDaemon":
        self.proc.start()
        return self

    def ready(self) -> "FakeDaemon":
        kind, self.sidecar_pid = self.out.get(timeout=60)
        assert kind == "ready", self.sidecar_pid
        return self

    def start(self) -> "FakeDaemon":
        return self.launch().ready()

    def finish(self) -> dict:
        self.halt.set()
        self.go.set()
        return self.result_of_run()

    def result_of_run(self, timeout: float = 60) -> dict:
        kind, self.result = self.out.get(timeout=timeout)
        self.proc.join(30)
        return self.result

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(10)


def session(*endpoints: str, user: str | None = None, password: str | None = None) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps(list(endpoints)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    if user is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return zenoh.open(conf)


class Collector:
    """Everything a subscriber sees under rtctrl/*/..., per robot name."""

    def __init__(self, z: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.telemetry: dict[str, list[dict]] = {}
        self.status: dict[str, list[dict]] = {}
        self.events: dict[str, list[dict]] = {}
        self.alive: list[tuple[str, str]] = []
        self.subs = [
            z.declare_subscriber("rtctrl/*/telemetry", lambda s: self._add(self.telemetry, s)),
            z.declare_subscriber("rtctrl/*/status", lambda s: self._add(self.status, s)),
            z.declare_subscriber("rtctrl/*/events", lambda s: self._add(self.events, s)),
            z.liveliness().declare_subscriber("rtctrl/*/alive", self._alive, history=True),
        ]

    def _add(self, into: dict, sample: zenoh.Sample) -> None:
        msg = json.loads(sample.payload.to_bytes())
        with self.lock:
            into.setdefault(str(sample.key_expr).split("/")[1], []).append(msg)

    def _alive(self, sample: zenoh.Sample) -> None:
        with self.lock:
            kind = "PUT" if sample.kind == zenoh.SampleKind.PUT else "DELETE"
            self.alive.append((str(sample.key_expr).split("/")[1], kind))

    def cycles(self, name: str) -> list[int]:
        with self.lock:
            return [m["cycle"] for m in self.telemetry.get(name, [])]

    def events_of(self, name: str, kind: str | None = None) -> list[dict]:
        with self.lock:
            return [e for e in self.events.get(name, []) if kind is None or e["kind"] == kind]


def wait_for(cond, timeout: float = 30.0, what: str = "") -> None:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"gave up waiting for {what}")
        time.sleep(0.02)


def connected(z: zenoh.Session, col: Collector, name: str) -> None:
    """Wait until the daemon's token is seen and a stats query round-trips (declarations exchanged)."""
    wait_for(lambda: (name, "PUT") in col.alive, what=f"{name}'s liveliness token")
    wait_for(lambda: any(r.ok for r in z.get(f"rtctrl/{name}/stats", timeout=2.0)), what=f"{name} stats")


def send(z: zenoh.Session, key: str, payload: bytes | None = None, timeout: float = 40.0) -> list[dict]:
    """One command query; every reply as its JSON body plus ``_ok`` (reply.ok vs reply.err)."""
    payload = nonce() if payload is None else payload
    out = []
    for r in z.get(key, payload=payload, timeout=timeout):
        body = json.loads((r.ok if r.ok is not None else r.err).payload.to_bytes())
        out.append({**body, "_ok": r.ok is not None})
    return out


def shm_segments() -> set[str]:
    """The rtctrl segments this process created (its pid leads the name): other xdist workers create and
    remove theirs meanwhile, so a machine-wide listing would not say what this test left."""
    from rtctrl.telemetry.ring import SHM_PREFIX

    own = f"{SHM_PREFIX}{os.getpid()}-"
    return {p.name for p in Path("/dev/shm").iterdir() if p.name.startswith(own)}
