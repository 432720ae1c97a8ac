"""Cross-process HIL: ``rtctrl emulate`` and ``rtctrl run`` over python-can's udp_multicast interface.

Everything runs in a private network namespace that the test creates (``unshare -n``: a holder
process whose loopback is brought up and given the multicast route 224.0.0.0/4; the emulator,
a bus listener and the daemon join it with ``nsenter --net``), so no datagram can reach a real
network (our buses also send them with time to live 0). Needs root and util-linux / iproute2;
skipped otherwise.

(a) the daemon completes a run against the emulator process (exit 0);
(b) the drive-side quick stop: the daemon is SIGSTOPped mid-run for 0.5 s; the emulated drives
    quick-stop by themselves, before the daemon resumes, never before drives.command_timeout after
    the last command each got and within a generous 1.5 timeouts of it (the one-period target is
    benchmarks/bench_drive_reaction.py's) (EMCY 0x8250 seen on the bus, kernel receive timestamps
    of the listener), and report SWITCH ON
    DISABLED with zero torque in their next TPDOs; after SIGCONT the daemon stops on its own
    command-age rule (exit 3, the stall named on stderr).

Every wait is on a readiness line or a bus event, with generous timeouts.
"""
from __future__ import annotations

import os
import queue
import re
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from rtctrl import config

ROOT = Path(__file__).resolve().parents[1]
HIL_UDP = ROOT / "config" / "hil-udp.yaml"
STALL = 0.5             # s the daemon is stopped
TIMEOUT = 60.0          # s: generous bound of any one wait (a loaded machine, a cold design cache)


def _why_not() -> str | None:
    if sys.platform != "linux":
        return "private network namespaces are Linux-only"
    if os.geteuid() != 0:
        return "needs root for `unshare -n` (a private network namespace)"
    for tool in ("unshare", "nsenter", "ip"):
        if shutil.which(tool) is None:
            return f"needs {tool} (util-linux / iproute2)"
    try:
        import msgpack  # noqa: F401  (python-can's udp_multicast interface needs it)
    except ImportError:
        return "python-can's udp_multicast interface needs the msgpack package"
    probe = subprocess.run(["unshare", "-n", "--", "ip", "link", "set", "lo", "up"], capture_output=True, text=True)
    if probe.returncode != 0:
        return f"`unshare -n` is not permitted here: {probe.stderr.strip()}"
    return None


pytestmark = pytest.mark.skipif(_why_not() is not None, reason=str(_why_not()))

#: The bus listener (runs in the namespace): every frame with its kernel receive timestamp to a file,
#: and event lines on stdout: "listening"; "enabled" once every node reported OPERATION ENABLED in 50
#: TPDOs; "emcy NODE CODE" per EMCY frame.
LISTENER = r"""
import signal, struct, sys
import can
channel, path, nodes = sys.argv[1], sys.argv[2], [int(n) for n in sys.argv[3].split(",")]
bus = can.Bus(interface="udp_multicast", channel=channel, hop_limit=0)
out = open(path, "w")
running = True
def stop(*_):
    global running
    running = False
signal.signal(signal.SIGTERM, stop)
print("listening", flush=True)
oe = {n: 0 for n in nodes}
told = False
while running:
    m = bus.recv(0.05)
    if m is None:
        continue
    cid, data = m.arbitration_id, bytes(m.data)
    out.write(f"{m.timestamp:.6f} {cid:x} {data.hex()}\n")
    if cid - 0x180 in oe and len(data) >= 2:
        oe[cid - 0x180] = oe[cid - 0x180] + 1 if data[0] & 0x6F == 0x27 else 0
        if not told and min(oe.values()) >= 50:
            told = True
            print("enabled", flush=True)
    elif cid - 0x80 in oe and len(data) >= 2:
        out.flush()
        print(f"emcy {cid - 0x80} {struct.unpack_from('<H', data)[0]:04x}", flush=True)
out.close()
bus.shutdown()
"""


class Proc:
    """A subprocess whose stdout lines are read by a thread (so that its pipe never blocks)."""

    def __init__(self, cmd: list[str], stderr: Path | None = None, stdin: bool = False) -> None:
        env = dict(os.environ)
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        self.err_path = stderr
        self._err = open(stderr, "w") if stderr is not None else subprocess.DEVNULL
        self.p = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=self._err, text=True,
                                  stdin=subprocess.PIPE if stdin else subprocess.DEVNULL)
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.out: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.out.append(line)
            self.lines.put(line)
        self.lines.put(None)

    def expect(self, pattern: str, timeout: float = TIMEOUT) -> re.Match[str]:
        """The first line (not yet consumed) matching ``pattern``; fails on exit or timeout."""
        end = time.monotonic() + timeout
        while True:
            try:
                line = self.lines.get(timeout=max(0.0, end - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"timed out waiting for {pattern!r}; output: {''.join(self.out)}") from None
            if line is None:
                raise AssertionError(f"exited ({self.p.wait()}) before {pattern!r}: {''.join(self.out)}"
                                     f"{self.stderr()}")
            found = re.search(pattern, line)
            if found:
                return found

    def stderr(self) -> str:
        if self.err_path is None:
            return ""
        self._err.flush()
        return self.err_path.read_text()

    def wait(self, timeout: float = TIMEOUT) -> int:
        """The exit code, once the process has exited and every line it wrote is in :attr:`out` (the
        reader thread reaches EOF after the exit: on a loaded machine, noticeably later)."""
        code = self.p.wait(timeout)
        self._reader.join(timeout)
        return code

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 15.0) -> int:
        if self.p.poll() is None:
            self.p.send_signal(sig)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()
        # the last lines written before the exit may still be in the pipe: read them all (EOF) before
        # anyone looks at self.out (a loaded machine schedules the reader late)
        self._reader.join(timeout)
        if self._err is not subprocess.DEVNULL:
            self._err.close()
        return self.p.returncode


@pytest.fixture
def netns():
    """A private network namespace (loopback up, multicast route on it) held open by a process;
    yields the command prefix that runs a command inside it."""
    holder = Proc(["unshare", "-n", "--", "sh", "-c",
                   "ip link set lo up && ip route add 224.0.0.0/4 dev lo && echo ready && exec cat"], stdin=True)
    started: list[Proc] = []
    try:
        holder.expect("ready", timeout=10.0)
        prefix = ["nsenter", f"--net=/proc/{holder.p.pid}/ns/net", "--"]

        def run(cmd: list[str], stderr: Path | None = None) -> Proc:
            proc = Proc(prefix + cmd, stderr)
            started.append(proc)
            return proc

        yield run
    finally:
        for proc in reversed(started):
            if proc.p.poll() is None:
                proc.p.send_signal(signal.SIGCONT)       # never leave a stopped process behind
            proc.stop()
        assert holder.p.stdin is not None
        holder.p.stdin.close()                           # cat ends: the namespace goes with its last process
        holder.stop()


def _rtctrl(*args: str) -> list[str]:
    return [sys.executable, "-m", "rtctrl", *args]


def _run_cmd(duration: float) -> list[str]:
    return _rtctrl("run", "--config", str(HIL_UDP), "--duration", str(duration),
                   "--set", "recording.enabled=false", "--set", "telemetry.enabled=false")


def _emulator(netns, tmp_path: Path, name: str) -> Proc:
    # SCHED_FIFO: the emulated drives stand for hard real-time devices (their timers must fire on time
    # on this shared, loaded machine; the test runs as root)
    emu = netns(_rtctrl("emulate", "--config", str(HIL_UDP), "--sched-fifo", "20"), stderr=tmp_path / f"{name}.err")
    emu.expect(r"rtctrl emulate: 4 drives on udp_multicast:\S+ ready")
    return emu


def test_daemon_completes_a_run_against_the_emulator_process(netns, tmp_path):
    emu = _emulator(netns, tmp_path, "emulate")
    daemon = netns(_run_cmd(2), stderr=tmp_path / "run.err")
    daemon.expect("drives enabled")
    assert daemon.wait() == 0, daemon.stderr()
    assert any("completed after" in line for line in daemon.out), "".join(daemon.out)
    assert emu.p.poll() is None                           # the drives outlive their master
    assert emu.stop() == 0
    assert any(re.search(r"SIGTERM: \d+ SYNCs served", line) for line in emu.out), "".join(emu.out)
    assert not any("EMCY" in line for line in emu.out)    # a healthy run: no drive had to protect itself


def test_stopped_daemon_drives_quick_stop_by_themselves(netns, tmp_path):
    cfg = config.load(HIL_UDP)
    timeout, nodes = cfg.drives.command_timeout, cfg.drives.node_ids
    frames_path = tmp_path / "bus.txt"
    listener = netns([sys.executable, "-c", LISTENER, cfg.drives.channel, str(frames_path),
                      ",".join(map(str, nodes))], stderr=tmp_path / "listener.err")
    listener.expect("listening", timeout=20.0)
    emu = _emulator(netns, tmp_path, "emulate")
    daemon = netns(_run_cmd(30), stderr=tmp_path / "run.err")
    daemon.expect("drives enabled")
    listener.expect("enabled")                             # 50 cycles of OPERATION ENABLED on the bus
    daemon.p.send_signal(signal.SIGSTOP)
    t_stop = time.time()
    try:
        codes = {}
        while len(codes) < len(nodes):                     # the drives react on their own clock
            node, code = listener.expect(r"emcy (\d+) ([0-9a-f]{4})", timeout=5.0).groups()
            codes[int(node)] = int(code, 16)
        assert codes == {n: 0x8250 for n in nodes}
        assert time.time() - t_stop < STALL
        time.sleep(max(0.0, t_stop + STALL - time.time()))   # the stall itself: the stimulus, not a wait
    finally:
        daemon.p.send_signal(signal.SIGCONT)
    rc = daemon.wait()
    err = daemon.stderr()
    listener.stop()
    assert emu.stop() == 0
    assert sum("EMCY 0x8250" in line for line in emu.out) == len(nodes), "".join(emu.out)

    frames = []
    for line in frames_path.read_text().splitlines():
        ts, cid, *data = line.split()                       # a SYNC has no data
        frames.append((float(ts), int(cid, 16), bytes.fromhex(data[0] if data else "")))
    reactions = []
    for n in nodes:
        (t_emcy, _, emcy), = [f for f in frames if f[1] == 0x80 + n and f[2][:2] != b"\0\0"]
        code, register, statusword = struct.unpack("<HBH3x", emcy)
        assert (code, register) == (0x8250, 0x11) and statusword & 0x4F == 0x40   # SWITCH ON DISABLED
        # the drive's last command: its last RPDO, applied by the last SYNC (the daemon may have been
        # stopped between the two); the deadline runs from the older of them
        t_rpdo = max(t for t, cid, _ in frames if cid == 0x200 + n and t < t_emcy)
        t_sync = max(t for t, cid, _ in frames if cid == 0x80 and t < t_emcy)
        t_cmd = min(t_rpdo, t_sync)
        assert t_cmd < t_stop + 0.05                       # the last command came before the stop
        assert timeout - 0.0005 <= t_emcy - t_cmd, (n, t_emcy - t_rpdo, t_emcy - t_sync)   # never early
        assert t_emcy < t_stop + STALL, n                  # before the daemon resumed: by itself
        reactions.append(t_emcy - t_cmd)
        after = [d for t, cid, d in frames if cid == 0x180 + n and t > t_emcy]
        assert after, f"node {n}: no TPDO after the reaction"
        sw, _pos, torque = struct.unpack("<Hih", after[0])
        assert sw & 0x4F == 0x40 and torque == 0           # by itself: disabled, no torque
    # every drive acted within a generous half timeout of its deadline. How late beyond the timeout
    # is the host's wake-up latency (this VM's hypervisor stalls it for 3-13 ms now and then):
    # benchmarks/bench_drive_reaction.py measures it against the one-period target.
    assert max(reactions) <= 1.5 * timeout, reactions
    # the daemon's own reaction after SIGCONT: its command-age rule, exit 3, the stall named
    assert rc == 3, err
    assert "stall" in err or "command age" in err, err
