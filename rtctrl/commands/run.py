"""``rtctrl run``: the controller daemon.

Configures the drives of ``drives.backend``, passes the start-up gate (feedback-only
cycles that measure the platform: the run's timing certificate), enables the drives,
runs the reference trajectory under ``controller.kind`` on the real clock (absolute
deadlines on CLOCK_MONOTONIC, see :mod:`rtctrl.loop.runner`), then leaves the drives
disabled and prints a short summary.

Recording (``--record FILE`` or ``recording.enabled``) and zenoh telemetry
(``telemetry.enabled``) run in the sidecar process, fed through shared
memory, so that they never hold the loop's GIL.

Stopping and exit codes:

* SIGINT / SIGTERM / SIGHUP / SIGQUIT, and every other signal that would end the process
  by default but is not a program fault (:data:`rtctrl.stop_signals.STOP_SIGNALS`: SIGUSR1, SIGUSR2, SIGALRM,
  the real-time signals ...), at any phase (the handlers are installed
  before the configuration is read): the loop ends at the next cycle boundary, the
  drives are quick-stopped (zero torque) and disabled, the sidecar flushes the
  recording; exit 0. A signal during the set-up (before the loop starts) leaves
  the drives configured but never enabled, writes no summary; exit 0. What
  cannot be caught (SIGKILL, the OOM killer, a hung cycle) is covered by the
  drives' own command timeout (``drives.command_timeout``): they quick-stop.
* trajectory completed (or ``--duration`` elapsed): zero torque, drives
  disabled; exit 0.
* safety stop (drive fault, heartbeat loss, stale feedback, estimator
  divergence, the drives' command older than ``loop.max_command_age``, an
  exception in the cycle): every drive quick-stopped in the cycle of detection,
  the event recorded; one line ``rtctrl: safety stop: ...`` on stderr; exit 3.
  A stall shorter than ``loop.max_command_age`` is an event (``stall``), counted
  in the summary, not a stop.
* fatal error before the loop runs (drives do not answer, bad design, the
  start-up gate found that the platform cannot hold the period ...): one line
  ``rtctrl: error: ...`` (printed by :mod:`rtctrl.cli`); exit 1.
* the run ended (completed or stopped) but lost data or its remote stop path on the
  way (the recorder failed, e.g. a full disk; a sidecar died and was restarted; records
  were dropped; the zenoh or the Foxglove part failed; the ``--summary-json`` file could not be written:
  a file keeps nothing of it, a stream such as a FIFO may have taken part of the text): one line
  ``rtctrl: run ended with data_lost ...`` (``rtctrl: cannot write the summary ...``) on stderr;
  exit 4. A safety stop keeps exit 3.

With the command plane (``telemetry.commands: true``) the start is the same
(drives enabled, trajectory running), but the loop ends only at ``stop`` or a
signal: it holds the trajectory's end, and survives ``disable`` and a safety
stop (see :mod:`rtctrl.loop.runner`). Exit 0 after ``stop``, 3 when a safety
stop was not cleared by ``fault_reset`` before it.

The final drive states (set state, statuswords, measured torques) are
printed in the summary and written with everything else to
``--summary-json FILE``.

Under a service manager (``NOTIFY_SOCKET`` set, e.g. ``deploy/rtctrl.service``, Type=notify) the
daemon speaks sd_notify (:mod:`rtctrl.notify`): ``READY=1`` once the drives are enabled,
``WATCHDOG=1`` from the loop's progress (at least every ``WATCHDOG_USEC / 2``; a stuck loop stops
the pings), ``STATUS=`` lines, ``STOPPING=1`` when the run ends.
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

from rtctrl.loop.runner import StopRequest
from rtctrl.notify import Notifier
from rtctrl.stop_signals import STOP_SIGNALS, signal_name

if TYPE_CHECKING:
    from rtctrl.aniso.robot_design import RobotDesigns
    from rtctrl.config import Config
    from rtctrl.protocols import Controller, RecordSink
    from rtctrl.telemetry.sidecar import Sidecar

#: Exit code of a run the safety supervisor stopped.
EXIT_SAFETY = 3
#: Exit code of a run that ended, but lost data or its remote stop path on the way (the
#: recorder failed, a sidecar died, records were dropped): never a silent success.
EXIT_LOST = 4


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The daemon's options (besides --config / --set)."""
    from rtctrl.commands.options import output_stream

    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="run this many seconds (default: loop.duration, else until the trajectory ends)")
    p.add_argument("--record", type=Path, default=None, metavar="FILE",
                   help="record every cycle to this MCAP file (in the sidecar; default when "
                        "recording.enabled: a timestamped file in recording.folder)")
    p.add_argument("--summary-json", type=output_stream, default=None, metavar="FILE",
                   help="write the run summary (statistics, tracking, final drive states, events) as JSON")


_STOP = StopRequest()


def on_start() -> None:
    """Called by the CLI first, before the configuration is read: from here on every signal of
    :data:`STOP_SIGNALS` only sets the daemon's stop request (a closed terminal, Ctrl-C or
    ``systemctl stop`` at any phase ends in the same clean stop, exit 0)."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, _on_signal)


def _on_signal(signum: int, _frame: Any) -> None:
    _STOP.set(f"signal {signal_name(signum)}")


def on_exit() -> None:
    """Called by the CLI after :func:`run` returned: the run is over, its exit code decided. A late
    signal of :data:`STOP_SIGNALS` is ignored from here on (CPython puts the default handlers back
    while it exits, and a default handler would replace the exit code by the signal's)."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)


def run(args: argparse.Namespace, cfg: Config) -> int:
    """Run the daemon; returns the exit code (see the module docstring)."""
    from rtctrl.assembly import Assembly
    from rtctrl.config import with_value
    from rtctrl.loop.clock import MonotonicClock
    from rtctrl.loop.sinks import EventLog

    if args.duration is not None:  # the plant prepares its disturbance for the run length
        cfg = with_value(cfg, "loop.duration", args.duration, "--duration")
    stop = _STOP
    on_start()                     # (again: run() may be called without the CLI)
    notifier = _notifier(cfg)      # a bad WATCHDOG_USEC is a config error, before anything starts
    sidecar = record_path = drives = None
    try:
        parts = Assembly(cfg)
        design = parts.design()
        controller = parts.controller(design)
        drives = parts.drives()
        drives.configure()              # before the recording starts: drives that do not answer leave no file
        if not stop.requested:          # (a signal during the set-up: no recording either)
            sidecar, record_path = _start_sidecar(args, cfg, controller, design)
        if stop.requested:  # a signal during the set-up (design, bus, sidecar): never enable the drives
            print(f"rtctrl run: {stop.reason} before the loop started: drives not enabled", flush=True)
            return 0
        gate = cfg.loop.gate_seconds
        print(f"rtctrl run: drives configured ({cfg.drives.backend}), controller {controller.kind}, period "
              f"{cfg.loop.period * 1e3:g} ms" + (f": start-up gate {gate:g} s" if gate > 0 else ""), flush=True)

        def enabled(certificate: dict[str, Any] | None) -> None:
            verdict = f" ({certificate['verdict']})" if certificate is not None else ""
            print(f"rtctrl run: drives enabled{verdict}: loop running", flush=True)
            if notifier is not None:
                _notify_ready(notifier, f"drives enabled{verdict}: loop running")

        log = EventLog()
        sinks: list[RecordSink] = [log] if sidecar is None else [log, sidecar.sink]
        if notifier is not None:
            sinks.append(notifier)     # the watchdog pings come from the cycles themselves
        result = parts.run(clock=MonotonicClock(cfg.loop.spin), drives=drives, controller=controller,
                           sinks=sinks, stop=stop, commands=sidecar if cfg.telemetry.commands else None,
                           on_enabled=enabled)
    finally:
        if notifier is not None:   # the manager stops watching: the drives are being stopped
            notifier.stopping("stopping: drives being disabled")
        if drives is not None:
            drives.shutdown()
        side = sidecar.stop() if sidecar is not None else None

    summary = result.summary()
    summary.update(controller=controller.kind, backend=cfg.drives.backend, stop_reason=stop.reason,
                   max_command_age=cfg.loop.max_command_age,
                   final_after_shutdown=drives.state.name, sidecar=side,
                   record=str(record_path) if record_path is not None else None)
    print(_format(summary))
    if notifier is not None:
        st = summary["stats"]
        notifier.status(f"{_REASON[result.reason].lower()} after {summary['cycles']} cycles, {st['misses']} "
                        f"deadline misses, {st['skipped']} skipped")
        notifier.shutdown()
    unwritten = "" if args.summary_json is None else _write_summary(args.summary_json, summary)
    if unwritten:
        print(f"rtctrl: {unwritten}", file=sys.stderr)
    if result.reason == "safety":
        print(f"rtctrl: safety stop: {result.safety_text}", file=sys.stderr)
        return EXIT_SAFETY
    lost = False
    if side is not None and not side.get("ok", True):
        lost = True
        what = [name for name in ("data_lost", "telemetry_lost", "stop_path_lost") if side.get(name)]
        failures = "; ".join(f"{part}: {why}" for part, why in side.get("failures", {}).items())
        print(f"rtctrl: run ended with {', '.join(what) or 'losses'}" + (f" ({failures})" if failures else "")
              + f"; records lost {side.get('records_lost', 0)}, sidecar restarts {side.get('restarts', 0)}",
              file=sys.stderr)
    return EXIT_LOST if lost or unwritten else 0


def _write_summary(path: Path, summary: dict[str, Any]) -> str:
    """Write the run's summary to ``path`` whole or not at all, or into the stream it names (/dev/stdout,
    a FIFO: :func:`rtctrl.outfiles.write_text_or_stream`). '' when written, else the one line saying
    why not (the run's exit code keeps its meaning)."""
    from rtctrl.outfiles import write_text_or_stream

    try:
        write_text_or_stream(path, json.dumps(summary, indent=1, default=str) + "\n")
    except OSError as exc:
        return f"cannot write the summary {path}: {exc.strerror or exc}"
    return ""


def _notifier(cfg: Config) -> Notifier | None:
    """The sd_notify client when a service manager asked for one (``NOTIFY_SOCKET``). Its watchdog
    must outlast the stalls the loop itself rides out (up to ``loop.max_command_age``) by a ping
    spacing (half the watchdog): else a stall that is no fault would get the daemon killed."""
    from rtctrl.errors import ConfigError

    notifier = Notifier.from_environ()
    if notifier is not None and notifier.watchdog is not None and notifier.watchdog <= 2 * cfg.loop.max_command_age:
        notifier.shutdown()
        raise ConfigError("WatchdogSec", f"{notifier.watchdog:g} s (WATCHDOG_USEC) must be more than twice "
                          f"loop.max_command_age ({cfg.loop.max_command_age:g} s): raise WatchdogSec in the unit")
    return notifier


def _notify_ready(notifier: Notifier, status: str) -> None:
    """``READY=1``; a manager that does not take it gets one warning (the daemon runs on)."""
    if not notifier.ready(status):
        print(f"rtctrl: warning: sd_notify READY=1 not delivered ({notifier.last_error}); "
              "running without service-manager notification", file=sys.stderr, flush=True)


def _start_sidecar(args: argparse.Namespace, cfg: Config, controller: Controller,
                   design: RobotDesigns | None) -> tuple[Sidecar | None, Path | None]:
    """Start the recording / telemetry process when either is wanted (not RT): (sidecar or None, file)."""
    record = args.record is not None or cfg.recording.enabled
    if not record and not cfg.telemetry.enabled and not cfg.foxglove.enabled:
        return None, None
    from rtctrl.errors import ConfigError
    from rtctrl.recording import host_info, recording_path
    from rtctrl.outfiles import not_a_regular_file
    from rtctrl.telemetry.sidecar import Sidecar

    path = recording_path(cfg.recording, args.record) if record else None
    if path is not None:
        problem = not_a_regular_file(path) if args.record is not None else ""   # (a timestamped name is new)
        if problem:
            raise ConfigError("--record", f"{path} {problem}")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            key = "--record" if args.record is not None else "recording.folder"
            raise ConfigError(key, f"cannot create the folder {path.parent}: {exc.strerror}") from None
    info = {"command": "run", "controller": controller.kind, "backend": cfg.drives.backend,
            "started": time.time(), "duration": args.duration}
    if design is not None:
        info["design"] = design_info(design)
    info["host"] = host_info()        # of this, the loop's, process (the sidecar runs niced, elsewhere)
    scene = None                      # the robot scene's geometry, from the model (telemetry cannot import it)
    if cfg.foxglove.enabled or (record and cfg.recording.scene_rate > 0):
        from rtctrl.model.kinematics import Kinematics
        from rtctrl.model.trajectory import Reference
        from rtctrl.telemetry.scene import SceneGeometry

        scene = SceneGeometry(Kinematics(cfg.robot), Reference(cfg.trajectory).path_points(),
                              cfg.robot.workspace_half)
    sidecar = Sidecar(cfg.telemetry, cfg.recording, record_path=path, config_doc=cfg.to_dict(), run_info=info,
                      hist_bin=cfg.loop.hist_bin, hist_max=cfg.loop.hist_max, loop_cpu=cfg.loop.realtime.cpu,
                      foxglove=cfg.foxglove, scene=scene)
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
        f"  stalls {s['stalls']} (longest {s['stall_max'] * 1e3:.1f} ms), fallbacks {st['fallbacks']}, "
        f"command age max {st['command_age_max'] * 1e3:.1f} ms (limit {s['max_command_age'] * 1e3:g} ms)",
        f"  tracking RMS {s['tracking_rms'] * 1e3:.3f} mm, max {s['tracking_max'] * 1e3:.3f} mm",
        "  drives at stop: " + fin["state"]
        + (f", statuswords {' '.join(f'0x{w:04x}' for w in fin['drive_status'])}, torque "
           f"{' '.join(f'{u:+.3f}' for u in fin['torque'])} Nm" if "drive_status" in fin else "")
        + f"; after shutdown: {s['final_after_shutdown']}",
    ]
    if s.get("certificate"):
        lines.append(f"  timing certificate: {s['certificate']['verdict']}")
    if s["realtime"]["warnings"]:
        lines.append("  real-time: " + "; ".join(s["realtime"]["warnings"]))
    if s["safety"]:
        lines.append(f"  safety stop: {s['safety_text']}")
    if s.get("record"):
        lines.append(f"  recording: {s['record']}")
    return "\n".join(lines)
