"""``rtctrl monitor``: live terminal view of running daemons over zenoh.

Shows per robot: alive (liveliness token), state, cycle, cycle rate, lateness
percentiles and misses of the whole run (from the status) and of the recent
telemetry window, tracking error, torques, drive states, ring drops, the
last events. Connects to the daemon's listen endpoints from the config
(``--connect`` to choose others, repeatable; ``--zenoh-config`` for a JSON5
file with credentials, e.g. behind ``config/zenoh-acl.json5``).

``--once`` waits until the robot(s) sent status and telemetry (at most
``--timeout`` s), prints one view and exits (0, or 1 if nothing came);
``--duration S`` refreshes for S seconds; ``--json`` prints the snapshot as
JSON instead of text.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rtctrl.config import Config


def add_arguments(p: argparse.ArgumentParser) -> None:
    from rtctrl.commands.options import count, seconds

    p.add_argument("--name", default=None, help="robot name or '*' for every robot (default: telemetry.name)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="daemon endpoint to connect to (repeatable; default: the config's telemetry.listen)")
    p.add_argument("--zenoh-config", default=None, metavar="PATH",
                   help="zenoh JSON5 config of this subscriber (e.g. with transport.auth.usrpwd credentials)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--once", action="store_true", help="print one view once data arrived, then exit")
    mode.add_argument("--duration", type=seconds, default=None, metavar="S", help="run S seconds, then exit")
    p.add_argument("--timeout", type=seconds, default=10.0, metavar="S",
                   help="--once: give up after S seconds without data (exit 1)")
    p.add_argument("--interval", type=seconds, default=0.5, metavar="S", help="refresh period of the view")
    p.add_argument("--expect", type=count, default=1, metavar="N",
                   help="--once: wait for N robots (useful with --name '*')")
    p.add_argument("--json", action="store_true", help="print the snapshot as JSON")


def _complete(snap: dict[str, Any], expect: int) -> bool:
    ready = [v for v in snap.values() if v["status"] is not None and v["messages"] > 0]
    return len(ready) >= expect


def _drive_state_names() -> dict[int, str]:
    """``drivers.base.DriveState`` code -> name; empty when this machine has no drivers package."""
    try:
        from drivers.base import DriveState
    except ImportError:  # a monitor machine may have no drivers package: codes are shown as numbers
        return {}
    return {int(s): s.name for s in DriveState}


def run(args: argparse.Namespace, cfg: Config) -> int:
    """Follow ``args.name`` (default ``telemetry.name``) over zenoh; 0, or 1 when ``--once`` got nothing."""
    from rtctrl.telemetry.monitor import Monitor, render
    from rtctrl.telemetry.session import client_config, open_session

    name = args.name or cfg.telemetry.name
    session = open_session(client_config(cfg.telemetry, connect=args.connect, zenoh_config=args.zenoh_config))
    monitor = Monitor(session, name)
    tty = sys.stdout.isatty() and not args.json and not args.once
    drive_states = _drive_state_names()

    def show(snap: dict[str, Any]) -> None:
        text = json.dumps(snap, indent=1) if args.json else render(snap, drive_states)
        print(("\x1b[H\x1b[2J" if tty else "") + text, flush=True)

    try:
        if args.once:
            end = time.monotonic() + args.timeout
            snap = monitor.snapshot()
            while not _complete(snap, args.expect) and time.monotonic() < end:
                time.sleep(0.1)
                snap = monitor.snapshot()
            show(snap)
            return 0 if _complete(snap, args.expect) else 1
        end = None if args.duration is None else time.monotonic() + args.duration
        while end is None or time.monotonic() < end:
            show(monitor.snapshot())
            time.sleep(args.interval)
        show(monitor.snapshot())
        return 0
    finally:
        monitor.close()
        session.close()
