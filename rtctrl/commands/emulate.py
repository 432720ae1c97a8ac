"""``rtctrl emulate``: the emulated CiA 402 drives and the plant in a process of their own.

Puts one emulated drive per ``drives.node_ids`` entry (:mod:`sim_hw.emulated402`)
on ``drives.interface`` / ``drives.channel`` - the bus that the daemon
(``rtctrl run`` with the same configuration, ``drives.emulate: none``) opens in
another process - and serves them from their own thread on their own real clock
(CLOCK_MONOTONIC): SDO / NMT while the master configures them, one plant step
per SYNC, the heartbeats, and the drives' self-protection (RPDO / SYNC timeout
after ``drives.command_timeout``, the master liveness counter), which acts
whatever the master does - a master that stalls or dies leaves quick-stopped
drives behind. The plant is the configuration's (robot, ``plant`` mismatch,
disturbance), at rest at the trajectory's start; it persists across master runs,
as a real robot does (a new master resets and reconfigures the drives, not the
robot).

Prints one line when the drives are on the bus::

    rtctrl emulate: 4 drives on udp_multicast:239.74.163.2 ready

then one line per self-protection reaction of a drive, and runs until SIGINT /
SIGTERM (exit 0; 1 when the bus cannot be opened, 2 for a configuration error).

Across processes on one machine use python-can's ``udp_multicast`` interface
(``config/hil-udp.yaml``: the channel is the multicast group). Our buses send
its datagrams with time to live 0 (:data:`drivers.canopen402.setup.BUS_OPTIONS`),
so they never leave the host; run both processes in a private network namespace
with the loopback up and a multicast route on it (as root)::

    unshare -n sh -c 'ip link set lo up && ip route add 224.0.0.0/4 dev lo &&
        { rtctrl emulate --config config/hil-udp.yaml & sleep 3;
          rtctrl run --config config/hil-udp.yaml --duration 5; kill %1; }'

(``tests/test_emulate_process.py`` starts them with readiness lines instead of
the sleep.) ``socketcan`` on a ``vcan`` interface works too. ``virtual`` is
refused: python-can's virtual bus does not leave its process (use
``drives.emulate: inline | thread`` for that).

Timing: the drives are served by the main thread, the only thread of the process
once they serve (no other thread contends for the GIL when a deadline is due; the
reactions are printed when no timer is due within a millisecond), with SCHED_FIFO
(``--sched-fifo``) if asked; and the objects built at start-up are frozen out of the
garbage collector (``gc.freeze``), so that the collections while serving scan only what
was allocated since (~0.1 ms instead of 1-30 ms for the older generations). With the
receive timestamps of :mod:`sim_hw.emulated402`, a drive reacts within
``drives.command_timeout`` + a fraction of a millisecond of its last frame on the bus.
"""
from __future__ import annotations

import argparse
import gc
import signal
import sys
import threading
from typing import TYPE_CHECKING

from rtctrl.errors import ConfigError, DriveError

if TYPE_CHECKING:
    from rtctrl.config import Config
    from sim_hw.emulated402 import Emulated402Drives

#: The signals that end the emulator (drives closed, exit 0).
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)

_STOP = threading.Event()
_REASON: list[str] = []


def on_start() -> None:
    """Called by the CLI first: from here on SIGINT / SIGTERM only end the emulator cleanly."""
    def handler(signum: int, _frame: object) -> None:
        _REASON.append(f"signal {signal.Signals(signum).name}")
        _STOP.set()

    for sig in STOP_SIGNALS:
        signal.signal(sig, handler)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``rtctrl emulate`` (the drives are those of the ``drives`` section)."""
    p.add_argument("--sched-fifo", type=int, default=0, metavar="PRIO",
                   help="serve the drives with SCHED_FIFO priority PRIO (1-99; needs root, CAP_SYS_NICE or "
                        "RLIMIT_RTPRIO): emulated drives stand for hard real-time devices, and on a loaded host "
                        "an ordinary thread can wake milliseconds after its timers (default 0: SCHED_OTHER)")
    p.epilog = ("The drives are those of the drives section (interface, channel, node_ids, scaling); "
                "the plant is the configuration's. Runs until SIGINT / SIGTERM.")


def check(cfg: Config) -> None:
    """:class:`ConfigError` when ``cfg`` cannot describe drives in a process of their own."""
    d = cfg.drives
    if d.backend != "canopen402":
        raise ConfigError("drives.backend", f"rtctrl emulate serves the drives of the canopen402 backend, got "
                          f"{d.backend}")
    if d.interface == "virtual":
        raise ConfigError("drives.interface", "virtual is python-can's in-process bus and does not reach another "
                          "process: use udp_multicast (config/hil-udp.yaml) or socketcan (vcan), or "
                          "drives.emulate inline / thread for drives in the daemon's own process")
    if d.emulate != "none":
        raise ConfigError("drives.emulate", f"must be none with rtctrl emulate (got {d.emulate}): the daemon would "
                          "start a second set of drives with the same node ids on the bus")


def run(args: argparse.Namespace, cfg: Config) -> int:
    """Serve the emulated drives until SIGINT / SIGTERM; returns 0."""
    import can

    from drivers.canopen402.setup import multicast_source
    from rtctrl.assembly import Assembly
    from sim_hw.emulated402 import check_priority, from_config, set_realtime

    on_start()                      # (again: run() may be called without the CLI)
    check(cfg)
    priority = int(getattr(args, "sched_fifo", 0))
    try:
        check_priority(priority)
    except DriveError as exc:
        raise ConfigError("--sched-fifo", str(exc)) from None
    d = cfg.drives
    if d.interface == "udp_multicast":
        source = multicast_source(d.channel)
        if source is not None:
            print(f"rtctrl emulate: warning: the multicast group {d.channel} is routed via {source}, not the "
                  "loopback: the frames stay on this host (time to live 0), but the group membership is "
                  "announced on that network; run in a private network namespace (config/hil-udp.yaml)",
                  file=sys.stderr, flush=True)
    plant = Assembly(cfg).plant()
    if _STOP.is_set():              # a signal while the plant was built: never serve
        print(f"rtctrl emulate: {_REASON[-1]} before the drives were on the bus", flush=True)
        return 0
    try:
        emu = from_config(d, plant, max_torque=cfg.robot.u_max)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        hint = (" (udp_multicast needs msgpack and a multicast route, e.g. `ip route add 224.0.0.0/4 dev lo` "
                "in a private network namespace)" if d.interface == "udp_multicast" else "")
        raise DriveError(f"cannot open CAN bus drives.interface={d.interface} drives.channel={d.channel}: "
                         f"{exc}{hint}") from None
    seen = [0]

    def report() -> None:
        seen[0] = _report(emu, seen[0])

    try:
        set_realtime(priority)      # this (main) thread serves the drives
        gc.collect()
        gc.freeze()                 # start-up objects out of the collector's generations (module docstring)
        if priority:
            print(f"rtctrl emulate: serving with SCHED_FIFO priority {priority}", flush=True)
        print(f"rtctrl emulate: {len(emu.nodes)} drives on {d.interface}:{d.channel} ready", flush=True)
        emu.serve(_STOP, idle=report)
        report()
    finally:
        emu.close()
    reason = _REASON[-1] if _REASON else "stopped"
    print(f"rtctrl emulate: {reason}: {emu.sync_count} SYNCs served", flush=True)
    return 0


def _report(emu: Emulated402Drives, seen: int) -> int:
    """Print the self-protection reactions after the first ``seen``; returns the new count."""
    total = emu.reaction_count
    if total > seen:
        reactions = list(emu.reactions)
        for _t, node, code, text in reactions[max(0, len(reactions) - (total - seen)):]:
            print(f"rtctrl emulate: node {node} EMCY 0x{code:04X}: {text}", flush=True)
    return total
