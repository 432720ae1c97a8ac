"""``rtctrl run``: the controller daemon.

Configures and enables the drives of ``drives.backend``, runs the reference
trajectory under ``controller.kind`` on the real clock (absolute deadlines on
CLOCK_MONOTONIC, see :mod:`rtctrl.loop.runner`), then leaves the drives
disabled and prints a short summary.

Recording (``--record FILE`` or ``recording.enabled``) and zenoh telemetry
(``telemetry.enabled``) run in the sidecar process, fed through shared
memory, so that they never hold the loop's GIL.

Stopping and exit codes:

* SIGINT / SIGTERM: the loop ends at the next cycle boundary, the drives are
  quick-stopped (zero torque) and disabled, the sidecar flushes the
  recording; exit 0. A signal during the set-up (before the loop starts) leaves
  the drives configured but never enabled, writes no summary; exit 0.
* trajectory completed (or ``--duration`` elapsed): zero torque, drives
  disabled; exit 0.
* safety stop (drive fault, heartbeat loss, stale feedback, estimator
  divergence, repeated deadline misses, an exception in the cycle): every
  drive quick-stopped in the cycle of detection, the event recorded; one line
  ``rtctrl: safety stop: ...`` on stderr; exit 3.
* fatal error before the loop runs (drives do not answer, bad design ...):
  one line ``rtctrl: error: ...`` (printed by :mod:`rtctrl.cli`); exit 1.

With the command plane (``telemetry.commands: true``) the start is the same
(drives enabled, trajectory running), but the loop ends only at ``stop`` or a
signal: it holds the trajectory's end, and survives ``disable`` and a safety
stop (see :mod:`rtctrl.loop.runner`). Exit 0 after ``stop``, 3 when a safety
stop was not cleared by ``fault_reset`` before it.

The final drive states (set state, statuswords, measured torques) are
printed in the summary and written with everything else to
``--summary-json FILE``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rtctrl.aniso.robot_design import RobotDesigns
    from rtctrl.config import Config
    from rtctrl.protocols import Controller
    from rtctrl.telemetry.sidecar import Sidecar

#: Exit code of a run the safety supervisor stopped.
EXIT_SAFETY = 3


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The daemon's options (besides --config / --set)."""
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="run this many seconds (default: loop.duration, else until the trajectory ends)")
    p.add_argument("--record", type=Path, default=None, metavar="FILE",
                   help="record every cycle to this MCAP file (in the sidecar; default when "
                        "recording.enabled: a timestamped file in recording.folder)")
    p.add_argument("--summary-json", type=Path, default=None, metavar="FILE",
                   help="write the run summary (statistics, tracking, final drive states, events) as JSON")


def run(args: argparse.Namespace, cfg: Config) -> int:
    """Run the daemon; returns the exit code (0 done or stopped by a signal, 3 safety stop)."""
    from rtctrl.assembly import Assembly
    from rtctrl.config import with_value
    from rtctrl.loop.clock import MonotonicClock
    from rtctrl.loop.runner import StopRequest
    from rtctrl.loop.sinks import EventLog

    if args.duration is not None:  # the plant prepares its disturbance for the run length
        cfg = with_value(cfg, "loop.duration", args.duration, "--duration")
    stop = StopRequest()
    previous = {sig: signal.signal(sig, lambda s, _f: stop.set(f"signal {signal.Signals(s).name}"))
                for sig in (signal.SIGINT, signal.SIGTERM)}
    sidecar = record_path = drives = None
    try:
        parts = Assembly(cfg)
        design = parts.design()
        controller = parts.controller(design)
        sidecar, record_path = _start_sidecar(args, cfg, controller, design)
        drives = parts.drives()
        drives.configure()
        if stop.requested:  # a signal during the set-up (design, sidecar, bus): never enable the drives
            print(f"rtctrl run: {stop.reason} before the loop started: drives not enabled", flush=True)
            return 0
        drives.activate()
        print(f"rtctrl run: drives enabled ({cfg.drives.backend}), controller {controller.kind}, "
              f"period {cfg.loop.period * 1e3:g} ms: loop starting", flush=True)
        log = EventLog()
        sinks = [log] if sidecar is None else [log, sidecar.sink]
        result = parts.run(clock=MonotonicClock(cfg.loop.spin), drives=drives, controller=controller,
                           sinks=sinks, stop=stop, commands=sidecar if cfg.telemetry.commands else None)
    finally:
        if drives is not None:
            drives.shutdown()
        side = sidecar.stop() if sidecar is not None else None
        for sig, handler in previous.items():
            signal.signal(sig, handler)

    summary = result.summary()
    summary.update(controller=controller.kind, backend=cfg.drives.backend, stop_reason=stop.reason,
                   final_after_shutdown=drives.state.name, sidecar=side,
                   record=str(record_path) if record_path is not None else None)
    print(_format(summary))
    if args.summary_json is not None:
        args.summary_json.write_text(json.dumps(summary, indent=1, default=str))
    if result.reason == "safety":
        print(f"rtctrl: safety stop: {result.safety_text}", file=sys.stderr)
        return EXIT_SAFETY
    return 0


def _start_sidecar(args: argparse.Namespace, cfg: Config, controller: Controller,
                   design: RobotDesigns | None) -> tuple[Sidecar | None, Path | None]:
    """Start the recording / telemetry process when either is wanted (not RT): (sidecar or None, file)."""
    record = args.record is not None or cfg.recording.enabled
    if not record and not cfg.telemetry.enabled:
        return None, None
    from rtctrl.recording import host_info, recording_path
    from rtctrl.telemetry.sidecar import Sidecar

    path = recording_path(cfg.recording, args.record) if record else None
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
    info = {"command": "run", "controller": controller.kind, "backend": cfg.drives.backend,
            "started": time.time(), "duration": args.duration}
    if design is not None:
        info["design"] = design_info(design)
    info["host"] = host_info()        # of this, the loop's, process (the sidecar runs niced, elsewhere)
    sidecar = Sidecar(cfg.telemetry, cfg.recording, record_path=path, config_doc=cfg.to_dict(), run_info=info,
                      hist_bin=cfg.loop.hist_bin, hist_max=cfg.loop.hist_max, loop_cpu=cfg.loop.realtime.cpu)
    sidecar.start()
    return sidecar, path


def design_info(design: RobotDesigns) -> dict[str, Any]:
    """The robot design as a metadata document: cache key, a, Ts, operating point, and per
    ``<group>/<kind>`` (reference, output_feedback, filters x h2, hinf, ha) every gain matrix
    and its synthesis record (gamma, achieved, status, ...)."""
    info: dict[str, Any] = {"key": design.key, "a": design.a, "Ts": design.Ts, "x_op": design.x_op,
                            "from_cache": design.from_cache}
    for group in ("reference", "output_feedback", "filters"):
        for kind, part in getattr(design, group).items():
            entry = {f.name: getattr(part, f.name) for f in dataclasses.fields(part) if f.name != "record"}
            entry["record"] = dataclasses.asdict(part.record)
            info[f"{group}/{kind}"] = entry
    return info


_REASON = {"completed": "completed", "stopped": "stopped", "safety": "SAFETY STOP"}


def _us(x: float | None) -> str:
    return "n/a" if x is None else f"{x * 1e6:.0f} us"


def _format(s: dict[str, Any]) -> str:
    st = s["stats"]
    fin = s["final"]
    lines = [
        f"rtctrl run: {_REASON[s['reason']]} after {s['cycles']} cycles (controller {s['controller']}, "
        f"drives {s['backend']})" + (f", {s['stop_reason']}" if s["reason"] == "stopped" else ""),
        f"  deadline misses {st['misses']}, skipped {st['skipped']}; lateness p50 {_us(st['lateness_p50'])}, "
        f"p99 {_us(st['lateness_p99'])}, p99.9 {_us(st['lateness_p999'])}, max {_us(st['lateness_max'])}; "
        f"compute p99 {_us(st['compute_p99'])}",
        f"  tracking RMS {s['tracking_rms'] * 1e3:.3f} mm, max {s['tracking_max'] * 1e3:.3f} mm",
        "  drives at stop: " + fin["state"]
        + (f", statuswords {' '.join(f'0x{w:04x}' for w in fin['drive_status'])}, torque "
           f"{' '.join(f'{u:+.3f}' for u in fin['torque'])} Nm" if "drive_status" in fin else "")
        + f"; after shutdown: {s['final_after_shutdown']}",
    ]
    if s["realtime"]["warnings"]:
        lines.append("  real-time: " + "; ".join(s["realtime"]["warnings"]))
    if s["safety"]:
        lines.append(f"  safety stop: {s['safety_text']}")
    if s.get("record"):
        lines.append(f"  recording: {s['record']}")
    return "\n".join(lines)
