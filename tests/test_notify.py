"""sd_notify (rtctrl/notify.py) against a real AF_UNIX datagram socket, and the daemon as a real
subprocess (``python -m rtctrl run``, sim backend) under NOTIFY_SOCKET / WATCHDOG_USEC, as systemd
runs it: READY=1 once the drives are enabled, WATCHDOG=1 paced by the loop's progress, STATUS=,
STOPPING=1; no WATCHDOG=1 while the daemon is stopped (SIGSTOP). Every wait is on socket events
with a generous timeout."""
from __future__ import annotations

import os
import re
import select
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from rtctrl.errors import ConfigError
from rtctrl.notify import Notifier
from rtctrl.record import new_records

ROOT = Path(__file__).resolve().parents[1]
# timing is not the subject: lifted limits as in test_daemon.py; no recording, no zenoh (ports)
SETS = ["controller.kind=computed_torque", "loop.gate_seconds=0.2", "loop.allow_degraded=true",
        "loop.max_command_age=0.5", "drives.command_timeout=2.0", "recording.enabled=false",
        "telemetry.enabled=false"]
WATCHDOG_USEC = 2_000_000          # > 2 x loop.max_command_age, as the daemon requires: a ping every second


class Listener:
    """The service manager's side: a bound AF_UNIX datagram socket; messages with arrival times."""

    def __init__(self, address: str) -> None:
        self.address = address
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(b"\0" + address[1:].encode() if address.startswith("@") else address)
        self.messages: list[tuple[float, dict[str, str]]] = []

    def wait(self, timeout: float) -> dict[str, str] | None:
        """The next message (``KEY=VALUE`` lines as a dict), or None after ``timeout`` s without one."""
        ready, _, _ = select.select([self.sock], [], [], timeout)
        if not ready:
            return None
        data = self.sock.recv(4096).decode()
        msg = dict(line.split("=", 1) for line in data.split("\n"))
        self.messages.append((time.monotonic(), msg))
        return msg

    def wait_for(self, key: str, timeout: float) -> dict[str, str]:
        """Messages until one carries ``key``; fails after ``timeout`` s."""
        give_up = time.monotonic() + timeout
        while (left := give_up - time.monotonic()) > 0:
            msg = self.wait(left)
            if msg is not None and key in msg:
                return msg
        raise AssertionError(f"no {key} within {timeout} s; got {[m for _, m in self.messages]}")

    def close(self) -> None:
        self.sock.close()


@pytest.fixture(params=["path", "abstract"])
def listener(request, tmp_path):
    address = str(tmp_path / "notify.sock") if request.param == "path" else f"@rtctrl-test-{uuid.uuid4().hex}"
    lst = Listener(address)
    yield lst
    lst.close()


def _daemon(address: str, duration: float) -> subprocess.Popen:
    env = dict(os.environ, NOTIFY_SOCKET=address, WATCHDOG_USEC=str(WATCHDOG_USEC))
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("WATCHDOG_PID", None)
    cmd = [sys.executable, "-m", "rtctrl", "run", "--duration", str(duration)]
    for s in SETS:
        cmd += ["--set", s]
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


# --------------------------------------------------------------------------- the protocol
def test_messages_reach_a_real_socket_path_and_abstract(listener):
    n = Notifier(listener.address)
    assert n.ready("drives enabled") and n.status("cycle 5") and n.stopping("bye")
    assert listener.wait(5) == {"READY": "1", "STATUS": "drives enabled"}
    assert listener.wait(5) == {"STATUS": "cycle 5"}
    assert listener.wait(5) == {"STOPPING": "1", "STATUS": "bye"}
    n.close()


def _record(cycle: int):
    rec = new_records(1)[0]
    rec["cycle"] = cycle
    return rec


def test_a_missing_manager_is_counted_never_raised(tmp_path):
    t = [0.0]
    n = Notifier(str(tmp_path / "nobody.sock"), watchdog=2.0, clock=lambda: t[0])
    assert not n.ready("x")
    t[0] = 1.0
    n.push(_record(500))
    assert n.pings == 1 and n.failures == 2 and "nobody.sock" in n.last_error and n.sent == 0


def test_the_environment_decides_watchdog_and_refuses_nonsense():
    assert Notifier.from_environ({}) is None
    assert Notifier.from_environ({"NOTIFY_SOCKET": "/run/x", "WATCHDOG_USEC": "4000000"}).watchdog == 4.0
    own = {"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "3000000", "WATCHDOG_PID": str(os.getpid())}
    assert Notifier.from_environ(own).watchdog == 3.0
    other = dict(own, WATCHDOG_PID=str(os.getpid() + 1))     # meant for another process
    assert Notifier.from_environ(other).watchdog is None
    with pytest.raises(ConfigError, match=r"^WATCHDOG_USEC: .*'abc'"):
        Notifier.from_environ({"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "abc"})
    with pytest.raises(ConfigError, match=r"^WATCHDOG_USEC: .*'-5'"):
        Notifier.from_environ({"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "-5"})
    with pytest.raises(ConfigError, match=r"^NOTIFY_SOCKET: "):
        Notifier("relative.sock")


@pytest.mark.parametrize("watchdog", [0.5, 2.0, 7.0])
def test_pings_come_every_half_watchdog_from_the_cycles_alone(tmp_path, watchdog):
    """Cycles every 2 ms on a stepped clock, with a 30 ms stall: one ping per watchdog / 2 (the
    cycle after it is due), none before READY, none after STOPPING, none while no cycle runs."""
    lst = Listener(str(tmp_path / "n.sock"))
    t = [0.0]
    n = Notifier(lst.address, watchdog=watchdog, clock=lambda: t[0])
    rec = _record(0)
    n.push(rec)                                  # before READY: nothing
    n.ready("go")
    assert lst.wait(5) == {"READY": "1", "STATUS": "go"}
    pings = []
    missed = 0
    for k in range(1, int(4 * watchdog / 0.002)):
        t[0] = k * 0.002 + (0.03 if k > 100 else 0.0)
        rec["cycle"] = k
        rec["missed"] = k % 37 == 0               # the misses so far travel with each ping
        missed += k % 37 == 0
        n.push(rec)
        if n.pings > len(pings):
            pings.append(t[0])
            assert lst.wait(5) == {"WATCHDOG": "1", "STATUS": f"running: cycle {k}, {missed} deadline misses"}
    gaps = [b - a for a, b in zip([0.0] + pings, pings)]
    # 4 watchdogs of cycles: 7 or 8 pings (the stall moves the later cycles on), each the first
    # cycle at or after watchdog / 2 since the previous ping (the stall's gap: the stall longer)
    assert len(pings) in (7, 8) and all(watchdog / 2 - 1e-9 <= g < watchdog / 2 + 0.002 + 0.03 for g in gaps), gaps
    n.stopping("bye")
    assert lst.wait(5) == {"STOPPING": "1", "STATUS": "bye"}
    t[0] += 10 * watchdog
    n.push(rec)                                  # after STOPPING: nothing
    assert lst.wait(0.05) is None and n.pings == len(pings)
    lst.close()


# --------------------------------------------------------------------------- the daemon
def test_the_daemon_notifies_ready_pings_the_watchdog_and_says_stopping(listener):
    proc = _daemon(listener.address, 4.0)
    try:
        ready = listener.wait_for("READY", 120)
        t_ready = listener.messages[-1][0]
        stopping = listener.wait_for("STOPPING", 120)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert set(ready) == {"READY", "STATUS"} and ready["READY"] == "1"
    assert ready["STATUS"].startswith("drives enabled") and ready["STATUS"].endswith(": loop running")
    assert "drives enabled" in out and re.search(r"completed after \d+ cycles", out)
    pings = [t for t, m in listener.messages if m.get("WATCHDOG") == "1"]
    statuses = [m["STATUS"] for t, m in listener.messages if "WATCHDOG" in m]
    assert len(pings) >= 3, listener.messages                # 4 s of loop, a ping about every second
    cycles = [int(re.fullmatch(r"running: cycle (\d+), \d+ deadline misses", st).group(1)) for st in statuses]
    assert cycles == sorted(cycles) and 0 < cycles[0] and cycles[-1] < 2000, statuses
    gaps = [b - a for a, b in zip([t_ready] + pings, pings)]
    print("watchdog ping gaps (s):", " ".join(f"{g:.3f}" for g in gaps))
    assert max(gaps) < WATCHDOG_USEC / 1e6, gaps             # systemd would not have fired
    assert stopping["STOPPING"] == "1"
    # the last word: the run's result, misses included
    final = listener.wait_for("STATUS", 30)
    assert re.fullmatch(r"completed after \d+ cycles, \d+ deadline misses, \d+ skipped", final["STATUS"])
    kinds = [next(iter(m)) for _, m in listener.messages]
    assert kinds.index("READY") < kinds.index("WATCHDOG") < kinds.index("STOPPING")


def test_a_stopped_daemon_stops_pinging(tmp_path):
    lst = Listener(str(tmp_path / "n.sock"))
    proc = _daemon(lst.address, 30.0)
    try:
        lst.wait_for("READY", 120)
        lst.wait_for("WATCHDOG", 30)                      # the loop is pinging
        os.kill(proc.pid, signal.SIGSTOP)
        t_stop = time.monotonic()
        silent = lst.wait(3 * WATCHDOG_USEC / 1e6)        # three watchdog periods: systemd would have fired
        stopped_for = time.monotonic() - t_stop
        os.kill(proc.pid, signal.SIGCONT)
        after = lst.wait_for("STOPPING", 60) if silent is None else None
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
        lst.close()
    assert silent is None, f"a message came while the daemon was stopped: {silent}"
    assert stopped_for >= 3 * WATCHDOG_USEC / 1e6 - 0.01
    assert after is not None
    # after SIGCONT the drives' newest command is ~6 s old: the command-age rule stops the robot
    assert proc.returncode in (0, 3), err
    if proc.returncode == 3:
        assert "rtctrl: safety stop: command_age" in err and "SAFETY STOP" in out
    else:
        assert "completed" in out and "safety stop" not in err


def test_a_watchdog_shorter_than_the_loops_own_stall_limit_is_refused(tmp_path):
    """WatchdogSec must exceed 2 x loop.max_command_age: the daemon says so and exits 2 before it
    configures anything (no READY ever)."""
    lst = Listener(str(tmp_path / "n.sock"))
    env = dict(os.environ, NOTIFY_SOCKET=lst.address, WATCHDOG_USEC="150000")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run([sys.executable, "-m", "rtctrl", "run", "--duration", "1"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip() == ("rtctrl: config error: WatchdogSec: 0.15 s (WATCHDOG_USEC) must be more than "
                                   "twice loop.max_command_age (0.1 s): raise WatchdogSec in the unit")
    assert lst.wait(0.2) is None
    lst.close()
