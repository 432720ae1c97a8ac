"""The sidecar: recording and zenoh telemetry in a separate, supervised process.

The loop's process holds a :class:`Sidecar`; :meth:`Sidecar.start` spawns
the consumer process, which attaches to the shared-memory
:class:`~rtctrl.telemetry.ring.Channel` and

* writes every record and event to the MCAP :class:`rtctrl.recording.Recorder`
  (when a ``record_path`` is given),
* accounts every record in a :class:`rtctrl.loop.stats.DeadlineStats`,
* publishes every ``telemetry.decimation``-th record, the status every
  ``telemetry.status_period``, the events, the liveliness token and the
  stats / config queryables (when ``telemetry.enabled``),
* runs the command plane (when ``telemetry.commands``),
* serves the live Foxglove WebSocket (when ``foxglove.enabled``,
  :mod:`rtctrl.telemetry.foxglove_live`).

The loop side only copies into shared memory: :attr:`Sidecar.sink` (a
:class:`~rtctrl.loop.sinks.RecordSink`), :meth:`Sidecar.poll_command`,
:meth:`Sidecar.reply` and the attribute :attr:`Sidecar.lost` are RT-safe and
never wait for the sidecar. When the sidecar falls behind, the ring drops
records and counts them.

**Start.** The zenoh session is opened (and the robot name checked free on
the network it joins) before the recording file is created; a start that
fails leaves no file behind and raises :class:`TelemetryError` with one
line naming the key at fault (``telemetry.listen``, ``telemetry.zenoh_config``,
``telemetry.name``, ``foxglove.port``, ``recording.folder`` ...).

**Supervision.** A watcher thread of the loop's process (blocked on the
child's process sentinel and its pipe; never on the loop's path) notices the
child's death at once, and its hang (no heartbeat for :data:`HANG_TIMEOUT`)
at most a second later: it sets :attr:`Sidecar.lost`, records the gap and starts a
new child on the *same* channel, with a new recording file ``<stem>-2.mcap``,
``-3`` ... that continues the run (the gap is the new file's first event,
kind ``sidecar``, and its ``rtctrl.run`` metadata ``continues``), at most
``telemetry.sidecar_restarts`` times. Records the loop pushes meanwhile wait
in the ring (``telemetry.ring_capacity``); the ones the dead child had taken
but not yet written to a closed chunk are lost and counted.

**Parts fail independently.** Inside a child the recorder, the zenoh
session, the command plane and the Foxglove server are four parts: an error of one (a full
disk: ``No space left on device``) ends that part only, with a loud event on
every channel still alive (zenoh ``rtctrl/<name>/events``, the recording, a
line on stderr), and shows in :meth:`Sidecar.failures` and the summary of
:meth:`Sidecar.stop`. A hostile command never ends anything (see
:mod:`rtctrl.telemetry.commands`).

:meth:`Sidecar.stop` lets the sidecar drain the ring, close the recording with
the run's deadline statistics, withdraw the liveliness token and exit, and
returns the summary (see there) from which the daemon decides whether data
or the remote stop path was lost.
"""
from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import pickle
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any, Callable, NoReturn

import numpy as np

from rtctrl.command_rules import VERBS
from rtctrl.errors import RtctrlError, TelemetryError
from rtctrl.record import CYCLE_DTYPE, SAFETY
from rtctrl.recording.rotation import free_sibling
from rtctrl.recording.settings import RecordingConfig
from rtctrl.stop_signals import STOP_SIGNALS, stop_signals_blocked
from rtctrl.telemetry.commands import MAILBOX, REPLY_MARGIN, STOP_SLOTS, Command, ReplayEntry, ReplayGuard
from rtctrl.telemetry.ring import EVENT_DATA_BYTES, Channel
from rtctrl.telemetry.settings import FoxgloveConfig, TelemetryConfig

_BATCH = 512           # records moved out of the ring per step
_IDLE_SLEEP = 0.002    # s, sidecar poll period when the ring is empty
_BEAT_RECORDS = 64     # records written between two heartbeats within a batch
_TERM_GRACE = 5.0      # s a SIGTERM'd sidecar still waits for the loop to close the ring
_EVENT_FIELDS = (("kind", 32), ("text", 200))
#: Cycles whose durations the sidecar keeps for exact percentiles (its stats and the recording's
#: ``rtctrl.deadline_stats``); beyond, the 1 % histogram percentiles: memory stays flat in a long run.
STATS_KEEP = 16384
#: s without a heartbeat of the sidecar's loop after which the watcher kills and restarts it.
HANG_TIMEOUT = 10.0
#: s :meth:`Sidecar.stop` waits for the sidecar to drain and close before it kills it: with the kill's
#: own wait (5 s) well inside the unit's ``TimeoutStopSec=20s`` (deploy/rtctrl.service).
STOP_TIMEOUT = 8.0
#: s the start waits for an answer to the liveliness query on the robot name.
NAME_CHECK_TIMEOUT = 1.0
#: s a restarted sidecar waits for a subscriber before it publishes its restart event anyway.
ANNOUNCE_WAIT = 10.0
#: The sidecar's parts; each can fail alone (and "supervisor": the watcher thread itself).
PARTS = ("recorder", "zenoh", "commands", "foxglove")


def _describe(exc: BaseException) -> str:
    """One line: our own errors as they are (they name their key), others with their type."""
    text = str(exc) if isinstance(exc, RtctrlError) else f"{type(exc).__name__}: {exc}"
    return " ".join(text.split())


class RingSink:
    """The loop's :class:`~rtctrl.loop.sinks.RecordSink` into the shared-memory ring.

    ``dropped`` counts records refused because the ring was full (sidecar
    behind or dead); ``events_dropped`` the same for events.
    """

    def __init__(self, channel: Channel) -> None:
        self._chan = channel
        self._records = channel.records
        self._events = channel.events

    def push(self, rec: np.void) -> None:
        """Copy one cycle record into the ring (drop + count when full). RT-safe, never blocks."""
        self._records.push(rec)

    def push_event(self, t: float, kind: str, text: str, data: dict | None = None) -> None:
        """Queue one event (drop + count when full). Never blocks; encodes ``data`` as JSON
        (a small allocation: call it for events, not every cycle). Fields too long are cut
        and the event is flagged ``truncated``."""
        truncated = False
        fields = []
        for value, (_, size) in zip((kind, text), _EVENT_FIELDS):
            raw = str(value).encode(errors="replace")
            truncated |= len(raw) > size
            fields.append(raw[:size])
        blob = b"" if data is None else json.dumps(data, default=str, separators=(",", ":")).encode()
        if len(blob) > EVENT_DATA_BYTES:
            blob, truncated = b"", True
        self._events.push((t, fields[0], fields[1], blob, truncated))

    @property
    def dropped(self) -> int:
        return self._records.dropped

    @property
    def consumed(self) -> int:
        """Records the sidecar has taken from the ring so far."""
        return self._records.read

    @property
    def events_dropped(self) -> int:
        return self._events.dropped

    def close(self) -> None:
        """Tell the sidecar no more records come; it drains the ring and finishes."""
        self._chan.set("closed", 1)


@dataclass(frozen=True)
class _Setup:
    """Everything the sidecar process needs (sent to it pickled once); see :class:`Sidecar`."""

    telemetry: TelemetryConfig
    recording: RecordingConfig
    record_path: Path | None
    config_doc: dict[str, Any]
    run_info: dict[str, Any]
    hist_bin: float
    hist_max: float
    loop_cpu: int | None
    foxglove: FoxgloveConfig = FoxgloveConfig()
    scene: Any = None          # rtctrl.telemetry.scene.SceneGeometry of the robot, or None (no scene)


@dataclass(frozen=True)
class _Part:
    """What differs between the sidecars of one run: ``index`` (1 = the first), the recording file,
    the gap a restarted one continues after, the replay state to start from, whether to check the
    robot name (the first only: later the name is ours)."""

    index: int = 1
    record_path: Path | None = None
    continues: dict[str, Any] | None = None
    replay: tuple[ReplayEntry, ...] = ()
    check_name: bool = True


@dataclass
class _Child:
    """The loop process's handle of one sidecar process."""

    part: _Part
    proc: Any
    conn: Connection
    start_read: int                     # ring read index when it was started
    eof: bool = False
    result: dict[str, Any] | None = None  # its "done" counters
    error: str | None = None            # a fatal error it reported
    reason: str | None = None           # why the watcher ended it (hung)
    failures: dict[str, str] = field(default_factory=dict)
    gap: dict[str, Any] | None = None   # its death, when it died during the run


class Sidecar:
    """Recording + telemetry consumer process fed through shared memory, supervised.

    ``telemetry``, ``recording``: the two config sections it serves;
    ``record_path``: the MCAP file (None = no recording); ``config_doc``: the
    resolved configuration as a plain dict (``Config.to_dict()``), written as
    the recording's ``rtctrl.config`` metadata and answered by the config
    queryable; ``run_info``: a dict (e.g. controller kind, command line, start
    time; the design's gains, gamma, a under ``"design"``, the host under
    ``"host"``, numpy arrays allowed) answered by the config queryable and
    written as the recording's metadata (``design`` as ``rtctrl.design``,
    ``host`` as ``rtctrl.host``, the rest as ``rtctrl.run``); ``hist_bin`` /
    ``hist_max``: the loop's lateness histogram (``loop.hist_bin`` /
    ``hist_max``); ``loop_cpu``: the CPU the loop is pinned to
    (``loop.realtime.cpu``; None = not pinned), which the sidecar keeps off;
    ``restarts``: restarts allowed (default ``telemetry.sidecar_restarts``); ``foxglove``: the
    ``foxglove`` section (None = off: no live server);
    ``scene``: the robot's :class:`rtctrl.telemetry.scene.SceneGeometry` (built by the composition root
    from the model) for the ``/rtctrl/scene`` and ``/rtctrl/tf`` channels of the recording and the live
    server (None = none).

    For the loop (plain attribute reads, RT-safe): :attr:`lost` is True from
    a sidecar's death (or hang) until a restarted one is ready, and for good
    once the restarts are used up; :attr:`lost_since` is the CLOCK_MONOTONIC
    time it became True (None while not lost). A clean :meth:`stop` leaves
    :attr:`lost` False. :attr:`failures` maps a part that failed
    (``recorder``, ``zenoh``, ``commands``, ``foxglove``) to its one-line reason.
    """

    def __init__(self, telemetry: TelemetryConfig, recording: RecordingConfig, *, record_path: Path | None,
                 config_doc: dict[str, Any], run_info: dict[str, Any], hist_bin: float, hist_max: float,
                 loop_cpu: int | None, restarts: int | None = None, foxglove: FoxgloveConfig | None = None,
                 scene: Any = None) -> None:
        self._setup = _Setup(telemetry, recording, None if record_path is None else Path(record_path),
                             dict(config_doc), dict(run_info), float(hist_bin), float(hist_max), loop_cpu,
                             foxglove or FoxgloveConfig(), scene)
        # pickled once, here: a restart in the watcher thread must not hold the GIL to pickle the design
        self._blob = pickle.dumps(self._setup, protocol=pickle.HIGHEST_PROTOCOL)
        self._max_restarts = telemetry.sidecar_restarts if restarts is None else int(restarts)
        self._chan = Channel.create(telemetry.ring_capacity, 256, MAILBOX, stops=STOP_SLOTS)
        self._caps = self._chan.capacities
        self.sink = RingSink(self._chan)
        self._ctx = mp.get_context("spawn")   # no fork of the loop's process (threads, locks)
        self._child: _Child | None = None
        self._children: list[_Child] = []
        self._watcher: threading.Thread | None = None
        self._stopping = threading.Event()
        self._replay = ReplayGuard()
        self._result: dict | None = None
        self._timed_out = False
        #: True while no sidecar is alive after one died (see the class docstring). RT-safe read.
        self.lost = False
        #: CLOCK_MONOTONIC s when :attr:`lost` became True, else None.
        self.lost_since: float | None = None
        #: part -> one-line reason, for every part that failed so far (recorder, zenoh, commands).
        self.failures: dict[str, str] = {}
        #: restarts done so far
        self.restarts = 0
        #: the recording files of this run, in order
        self.files: list[Path] = []
        #: one dict per sidecar death: part, file, exitcode, reason, times, records not recorded
        self.gaps: list[dict[str, Any]] = []

    # ------------------------------------------------------------------ start
    def start(self, timeout: float = 30.0) -> None:
        """Spawn the sidecar and wait until it consumes (session open, name free, recorder open); then
        supervise it. Not RT. Raises :class:`TelemetryError` (one line) when it cannot start."""
        part = _Part(1, self._setup.record_path, None, (), True)
        child = self._spawn(part)
        kind, detail = self._await_ready(child, timeout)
        if kind != "ready":
            self._reap(child, 5.0)
            self._fail(detail)
        self._child = child
        if part.record_path is not None:
            self.files.append(part.record_path)
        self._watcher = threading.Thread(target=self._watch, name="rtctrl-sidecar-watcher", daemon=True)
        self._watcher.start()

    def _spawn(self, part: _Part) -> _Child:
        recv, send = self._ctx.Pipe(duplex=False)
        proc = self._ctx.Process(target=_main, name=f"rtctrl-sidecar-{self._setup.telemetry.name}", daemon=True,
                                 args=(self._chan.name, self._caps, self._blob, part, send, os.getpid()))
        start_read = self._chan.records.read
        with stop_signals_blocked():          # until its handlers are in (_main): a group's signal must not kill it
            proc.start()
        send.close()
        child = _Child(part, proc, recv, start_read)
        self._children.append(child)
        return child

    def _await_ready(self, child: _Child, timeout: float) -> tuple[str, str]:
        """("ready", "") or ("error", one line); messages before "ready" are handled."""
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            if left <= 0 or not child.conn.poll(left):
                return "error", f"the sidecar did not start within {timeout:g} s"
            kind, detail = self._recv(child)
            if kind == "ready":
                return "ready", ""
            if kind in ("error", "died"):
                return "error", str(detail)
            self._handle(child, kind, detail)

    def _reap(self, child: _Child, timeout: float) -> None:
        """Join the process (killed if still alive after ``timeout`` s): no zombie left behind."""
        child.proc.join(timeout)
        if child.proc.is_alive():
            child.proc.kill()
            child.proc.join(5)

    def _fail(self, text: str) -> NoReturn:
        self._result = {"sidecar": "failed", "error": text, "ok": False}   # what a later stop() returns
        self._cleanup()
        raise TelemetryError(text)

    def _recv(self, child: _Child) -> tuple[str, Any]:
        try:
            msg = child.conn.recv()
        except (EOFError, OSError):
            child.eof = True
            child.proc.join(1.0)                 # its pipe closed: it is ending, give it its exit code
            return "died", f"the sidecar failed to start: exit code {child.proc.exitcode}"
        return msg[0], msg[1]

    def _handle(self, child: _Child, kind: str, detail: Any) -> None:
        """A message of a running child (watcher thread, or start())."""
        if kind == "seen":
            for entry in detail:
                self._replay.remember((str(entry[0]), str(entry[1]), entry[2]))
        elif kind == "failure":
            part, text = detail
            child.failures.setdefault(part, text)
            self.failures.setdefault(part, text)
        elif kind == "done":
            child.result = detail
        elif kind == "error":
            child.error = str(detail)

    # ------------------------------------------------------------------ supervision (watcher thread)
    def _watch(self) -> None:
        try:
            self._watch_children()
        except Exception as exc:  # noqa: BLE001 - a bug here must not pass unnoticed
            traceback.print_exc()
            self.failures.setdefault("supervisor", _describe(exc))

    def _watch_children(self) -> None:
        while True:
            child = self._child
            assert child is not None
            self._supervise(child)
            if self._stopping.is_set():
                return                               # the end, clean or not (stop() reports it): no restart
            self._lost(child)
            restarted = False
            while not restarted and self.restarts < self._max_restarts and not self._stopping.is_set():
                restarted = self._restart(child)
            if not restarted:
                return

    def _supervise(self, child: _Child) -> None:
        """Until ``child``'s process has ended (killed here when it hangs); handles its messages."""
        beat, beat_t = self._chan.get("heartbeat"), time.monotonic()
        while True:
            waitables: list[Any] = [child.proc.sentinel] if child.eof else [child.proc.sentinel, child.conn]
            ready = wait(waitables, timeout=1.0)
            if child.conn in ready:
                kind, detail = self._recv(child)
                if kind != "died":
                    self._handle(child, kind, detail)
                continue                         # drain every message before looking at the exit
            if child.proc.sentinel in ready:
                while not child.eof and child.conn.poll(0):
                    kind, detail = self._recv(child)
                    if kind != "died":
                        self._handle(child, kind, detail)
                child.proc.join(5)
                return
            now = time.monotonic()
            hb = self._chan.get("heartbeat")
            if hb != beat:
                beat, beat_t = hb, now
            elif now - beat_t > HANG_TIMEOUT and not self._stopping.is_set() and child.reason is None:
                child.reason = f"hung (no heartbeat for {HANG_TIMEOUT:g} s)"
                child.proc.kill()

    def _lost(self, child: _Child) -> None:
        """Record a child's death: the loop sees :attr:`lost` at once."""
        self.lost_since = time.monotonic()
        self.lost = True
        read = self._chan.records.read
        durable = max(self._chan.get("durable"), child.start_read)
        code = child.proc.exitcode
        reason = child.reason or child.error or (
            f"killed by signal {signal.Signals(-code).name}" if code is not None and code < 0
            else "ended before the loop stopped (SIGTERM?)" if child.result is not None else f"exit code {code}")
        child.gap = {
            "part": child.part.index, "file": None if child.part.record_path is None else str(child.part.record_path),
            "exitcode": code, "reason": reason, "died": time.time(), "died_monotonic": self.lost_since,
            "records_consumed": read - child.start_read,
            "records_unrecorded": read - durable if child.part.record_path is not None else 0,
        }
        self.gaps.append(child.gap)
        print(f"rtctrl: sidecar (part {child.part.index}) {reason}; "
              + (f"restarting ({self.restarts + 1} of {self._max_restarts})" if self.restarts < self._max_restarts
                 else "no restart left: recording, telemetry and remote commands are gone"),
              file=sys.stderr, flush=True)

    def _restart(self, dead: _Child) -> bool:
        """Start the next child on the same channel; True when it is ready."""
        self.restarts += 1
        index = dead.part.index + 1
        path = None if self._setup.record_path is None else _part_path(self._setup.record_path, index)
        part = _Part(index, path, dict(self.gaps[-1]), tuple(self._replay.entries()), False)
        child = self._spawn(part)
        kind, detail = self._await_ready(child, 30.0)
        if kind != "ready":
            self._reap(child, 5.0)
            self.gaps[-1].setdefault("restart_errors", []).append(detail)
            print(f"rtctrl: sidecar restart failed: {detail}", file=sys.stderr, flush=True)
            time.sleep(0.2)
            return False
        self._child = child
        if path is not None:
            self.files.append(path)
        self.gaps[-1]["back_monotonic"] = time.monotonic()
        self.lost = False
        self.lost_since = None
        return True

    # ------------------------------------------------------------------ for the loop
    @property
    def alive(self) -> bool:
        """Whether a sidecar process runs (a cheap system call; not every cycle)."""
        return self._child is not None and self._child.proc.is_alive()

    @property
    def pid(self) -> int | None:
        return None if self._child is None else self._child.proc.pid

    @property
    def heartbeat(self) -> int:
        """Heartbeats of the sidecars so far (one per pass of the consumer loop and per 64 records written;
        a restart continues the count; it stops growing when a sidecar ends or hangs). RT-safe;
        readable until :meth:`stop` releases the channel."""
        return self._chan.get("heartbeat")

    def poll_command(self) -> Command | None:
        """The next validated command from the command plane, or None. RT-safe; call once per cycle.

        ``stop`` comes first (its own ring). Every :class:`Command` returned must be answered with
        :meth:`reply` exactly once. Commands found after their ``expires`` time, and those of a dead
        sidecar (except ``stop``), are answered here as not carried out and never returned: the
        command plane has told the client "timeout" (or will), so carrying one out late would act
        behind its back.
        """
        chan = self._chan
        while True:
            item = chan.stops.pop()
            if item is None:
                item = chan.commands.pop()
                if item is None:
                    return None
            cid, code, expires = int(item["id"]), int(item["verb"]), float(item["expires"])
            verb = VERBS[code] if code < len(VERBS) else "?"
            if verb == "?" or (cid < chan.get("valid_from") and verb != "stop"):
                self._refuse(cid, "stale: sent through a sidecar that has died; not carried out")
                continue
            if time.monotonic() > expires:
                self._refuse(cid, "expired: the loop took it after telemetry.command_timeout; not carried out")
                continue
            chan.set("taken", cid)        # from here on the plane waits for our answer (no "timeout")
            if time.monotonic() > expires + 0.5 * REPLY_MARGIN:   # stalled right here: the plane may not see it
                self._refuse(cid, "expired: the loop took it after telemetry.command_timeout; not carried out")
                continue
            return Command(cid, verb)

    def _refuse(self, cid: int, text: str) -> None:
        self._chan.replies.push((cid, False, text.encode()[:200]))

    def reply(self, cmd: Command, ok: bool, text: str) -> None:
        """Answer ``cmd``: ``ok`` = carried out, ``text`` = one line (<= 200 bytes). RT-safe. The reply ring
        has a slot for every command in flight; a failed push (never expected) is counted."""
        self._chan.replies.push((cmd.id, bool(ok), text.encode(errors="replace")[:200]))

    # ------------------------------------------------------------------ stop
    def stop(self, timeout: float = STOP_TIMEOUT) -> dict:
        """Let the sidecar drain and close everything; return the summary. Not RT; idempotent.
        A sidecar that has not finished within ``timeout`` s (hung: SIGSTOP, a stuck disk) is killed
        (its summary ``sidecar: timeout``).

        The summary:

        * ``ok`` (bool): nothing was lost (``not (data_lost or telemetry_lost or stop_path_lost)``);
          ``data_lost``: records or events missing from the recording, a sidecar death or a recorder
          failure; ``telemetry_lost``: the zenoh or the Foxglove part failed; ``stop_path_lost``: with the command plane
          on, a time without a sidecar, a failed zenoh or command part, or a lost reply;
        * ``sidecar``: "ok", "died" or "timeout" (the last sidecar's end), ``exitcode``;
        * ``restarts``, ``files`` (recording files in order), ``gaps`` (one dict per death: ``part``,
          ``file``, ``exitcode``, ``reason``, ``died`` (Unix s), ``died_monotonic``, ``back_monotonic``,
          ``records_consumed``, ``records_unrecorded``), ``failures`` (part -> reason);
        * ``records_offered`` (pushes), ``records_consumed`` (taken by a sidecar), ``ring_dropped``
          (refused, ring full), ``records_lost`` (= offered - consumed: dropped + left unread),
          ``records_unrecorded`` (offered but in no recording file: lost + taken by a sidecar that
          died or whose recorder failed before a closed chunk held them; None without recording),
          ``events_dropped``, ``replies_dropped``;
        * the last sidecar's own counters (``records``, ``recorded``, ``published``, ``events``,
          ``commands_accepted``, ``commands_rejected``, ``deadline``) and ``parts``: every sidecar's.
        """
        if self._result is not None:
            return self._result
        self._stopping.set()
        self.sink.close()
        if self._watcher is not None:
            self._watcher.join(timeout)
            if self._watcher.is_alive():
                self._timed_out = True
                for child in list(self._children):   # did not drain in time (or a restart still starting)
                    if child.proc.is_alive():
                        child.proc.kill()
                self._watcher.join(5)
        outcome = self._summary()
        self._result = outcome
        self._cleanup()
        return outcome

    def _summary(self) -> dict[str, Any]:
        last = self._child
        out: dict[str, Any] = {"sidecar": "ok"}
        if last is not None:
            if last.result is not None and last.gap is None:
                out.update(last.result)
            else:
                out["sidecar"] = "timeout" if self._timed_out else "died"
                if last.error is not None:
                    out["error"] = last.error
            out["exitcode"] = last.proc.exitcode
        chan = self._chan
        rec = chan.records
        offered = rec.written + rec.dropped
        recorded = 0                    # records in closed chunks of the recording files
        for child in self._children:
            if child.gap is not None:
                recorded += child.gap["records_consumed"] - child.gap["records_unrecorded"]
            elif child.result is not None:
                recorded += int(child.result.get("durable_records", 0))
            elif child is last and child.part.record_path is not None:
                recorded += max(0, chan.get("durable") - child.start_read)
        unrecorded = offered - recorded if self._setup.record_path is not None else None
        tcfg = self._setup.telemetry
        failures = dict(self.failures)
        replies_dropped = chan.replies.dropped
        died = bool(self.gaps) or out["sidecar"] != "ok"
        data_lost = died or "recorder" in failures or rec.dropped > 0 or chan.events.dropped > 0 \
            or (unrecorded is not None and unrecorded > 0)
        telemetry_lost = (tcfg.enabled and (died or "zenoh" in failures)) \
            or (self._setup.foxglove.enabled and (died or "foxglove" in failures))
        stop_path_lost = tcfg.enabled and tcfg.commands and (died or "zenoh" in failures or "commands" in failures
                                                            or replies_dropped > 0)
        out.update(
            records_offered=offered, records_consumed=rec.read, ring_dropped=rec.dropped,
            records_lost=offered - rec.read, records_unrecorded=unrecorded, events_dropped=chan.events.dropped,
            replies_dropped=replies_dropped, restarts=self.restarts, files=[str(p) for p in self.files],
            gaps=list(self.gaps), failures=failures, data_lost=data_lost, telemetry_lost=telemetry_lost,
            stop_path_lost=stop_path_lost, ok=not (data_lost or telemetry_lost or stop_path_lost),
            parts=[c.result for c in self._children if c.result is not None],
        )
        return out

    def _cleanup(self) -> None:
        for child in self._children:
            try:
                child.conn.close()
            except OSError:
                pass
        self.sink._records = self.sink._events = None  # type: ignore[assignment]  # views must go before unmap
        self._chan.close()


def _part_path(first: Path, index: int) -> Path:
    """``<stem>-<index>.mcap`` beside the run's first file (never an existing file)."""
    return free_sibling(first, f"-{index}")


# ---------------------------------------------------------------------------- sidecar process
class _Consumer:
    """State of the sidecar process (everything here runs off the real-time path).

    ``report(kind, detail)`` tells the loop's process (the pipe): "failure" (part, text) and "seen"
    (replay entries). The start order matters: the zenoh session first (port, name), then the Foxglove
    server (port), the recording file last, so that a start that fails creates no file.
    """

    def __init__(self, chan: Channel, setup: _Setup, part: _Part | None = None,
                 report: Callable[[str, Any], None] | None = None) -> None:
        from rtctrl.loop.stats import DeadlineStats
        from rtctrl.recording.codec import encode_cycle

        part = part if part is not None else _Part(1, setup.record_path)
        self.chan = chan
        self.part = part
        self.tcfg = tcfg = setup.telemetry
        self.report_up = report or (lambda kind, detail: None)
        self.encode = encode_cycle
        self.safety_names = SAFETY
        self.buf = np.zeros(_BATCH, dtype=CYCLE_DTYPE)
        self.last = np.zeros((), dtype=CYCLE_DTYPE)
        self.have_last = False
        self.counters = {"records": 0, "recorded": 0, "published": 0, "events": 0}
        self.period_records = 0
        self.period_sq_err = 0.0
        self.failures: dict[str, str] = {}
        self.session: Any = None
        self.publisher: Any = None
        self.plane: Any = None
        self.live: Any = None
        self.recorder: Any = None
        self.stats = DeadlineStats(setup.hist_bin, setup.hist_max, keep=STATS_KEEP)
        self._chunks = 0
        self._announce: tuple[float, float, str, dict] | None = None
        self._part_start = self._written_upto = chan.records.read   # ring index after the last record written
        chan.set("durable", self._written_upto)
        run_info = dict(setup.run_info)
        if part.index > 1:
            run_info.update(part=part.index, continues=part.continues)
        config = {"name": tcfg.name, "config": setup.config_doc, "run_info": run_info}
        try:
            if tcfg.enabled:
                from rtctrl.telemetry.commands import CommandPlane
                from rtctrl.telemetry.publisher import Publisher
                from rtctrl.telemetry.session import check_name_free, open_daemon_session

                self.session = open_daemon_session(tcfg)
                if part.check_name:
                    check_name_free(self.session, tcfg.name, NAME_CHECK_TIMEOUT)
                self.publisher = Publisher(self.session, tcfg.name, stats=self.stats_reply, config=config)
                if tcfg.commands:
                    self.plane = CommandPlane(self.session, tcfg, chan, self.own_event,
                                              replay=ReplayGuard(part.replay),
                                              on_admit=lambda entries: self.report_up("seen", entries))
            live_error = self._start_live(setup, part) if setup.foxglove.enabled else None
            if part.record_path is not None:
                self._open_recorder(setup, part, run_info)
        except BaseException:
            self._close_zenoh()
            self._close_live()
            raise
        if live_error is not None:
            self.part_failed("foxglove", live_error)   # now that the recorder can keep the event

    def _start_live(self, setup: _Setup, part: _Part) -> Exception | None:
        """Start the Foxglove server: the run's start fails when it cannot (one line naming the key, no
        file yet); a restart goes on without it (the error returned)."""
        from rtctrl.telemetry.foxglove_live import LiveServer

        try:
            self.live = LiveServer(setup.foxglove, name=self.tcfg.name, scene=setup.scene)
        except Exception as exc:
            if part.index == 1:
                raise
            return exc
        host = setup.foxglove.host
        print(f"rtctrl sidecar: Foxglove live view on ws://{f'[{host}]' if ':' in host else host}:{self.live.port}",
              file=sys.stderr, flush=True)
        return None

    def _open_recorder(self, setup: _Setup, part: _Part, run_info: dict[str, Any]) -> None:
        from rtctrl.recording.writer import Recorder

        assert part.record_path is not None
        scene = None
        if setup.scene is not None and setup.recording.scene_rate > 0:
            from rtctrl.telemetry.scene import SceneFeed

            scene = SceneFeed(setup.scene, setup.recording.scene_rate)
        try:
            self.recorder = Recorder(part.record_path, config_doc=setup.config_doc, design=run_info.get("design"),
                                     host=run_info.get("host"),
                                     run_info={k: v for k, v in run_info.items() if k not in ("design", "host")},
                                     settings=setup.recording, hist_bin=setup.hist_bin, hist_max=setup.hist_max,
                                     stats_keep=STATS_KEEP, foxglove_log=True, scene=scene)
        except Exception as exc:
            if part.index == 1:
                raise                       # the run's start fails: one line, no file
            self.part_failed("recorder", exc)   # a restart goes on without recording

    def announce(self) -> None:
        """A restarted sidecar's first event: the gap it continues after. Recorded at once; published once
        a subscriber is back (they reconnect to the new process within seconds), at the latest after
        :data:`ANNOUNCE_WAIT`."""
        gap = self.part.continues
        if gap is None:
            return
        down = time.monotonic() - float(gap.get("died_monotonic", time.monotonic()))
        where = f"; recording continues in {self.part.record_path}" if self.part.record_path is not None else ""
        text = (f"sidecar restarted (part {self.part.index}) {down:.2f} s after the previous one "
                f"{gap.get('reason')}: {gap.get('records_unrecorded', 0)} records not recorded{where}")
        data = {**gap, "down_s": down, "part": self.part.index}
        t = float(self.last["t_wake"]) if self.have_last else time.monotonic()
        publisher, self.publisher = self.publisher, None
        try:
            self.event(t, "sidecar", text, data)          # the recording (and the log line below)
        finally:
            self.publisher = publisher
        print(f"rtctrl sidecar: {text}", file=sys.stderr, flush=True)
        self._announce = (time.monotonic() + ANNOUNCE_WAIT, t, text, data)

    def _publish_announce(self) -> None:
        pending = self._announce
        if pending is None or self.publisher is None:
            self._announce = None
            return
        until, t, text, data = pending
        try:
            if time.monotonic() < until and not self.publisher.events_matched():
                return
            self._announce = None
            self.publisher.event(t, "sidecar", text, data)
        except Exception as exc:  # noqa: BLE001
            self.part_failed("zenoh", exc)

    # -------------------------------------------------------------- failures of one part
    def part_failed(self, part: str, exc: BaseException | str) -> None:
        """End ``part`` (recorder, zenoh, commands or foxglove) only; say so loudly on every channel left."""
        if part in self.failures:
            return
        text = exc if isinstance(exc, str) else _describe(exc)
        self.failures[part] = text
        if part == "recorder":
            recorder, self.recorder = self.recorder, None
            if recorder is not None:
                recorder.abort()
            line = f"recorder failed: {text}; the recording stops here, telemetry and commands go on"
        elif part == "zenoh":
            had_plane = self.plane is not None
            self._close_zenoh()
            line = f"zenoh session failed: {text}; telemetry" + (" and remote commands" if had_plane else "") \
                + " stop here, the recording goes on"
        elif part == "foxglove":
            self._close_live()
            line = f"Foxglove server failed: {text}; the live view stops here, the rest goes on"
        else:
            plane, self.plane = self.plane, None
            if plane is not None:
                try:
                    plane.close()
                except Exception:  # noqa: BLE001
                    pass
            line = f"command plane failed: {text}; remote commands stop here, the rest goes on"
        print(f"rtctrl sidecar: {line}", file=sys.stderr, flush=True)
        self.report_up("failure", (part, text))
        if part == "zenoh" and "commands" not in self.failures and self.tcfg.commands:
            self.failures["commands"] = f"zenoh session failed: {text}"
            self.report_up("failure", ("commands", self.failures["commands"]))
        self.own_event("failure", line, {"part": part, "error": text})

    def _close_zenoh(self) -> None:
        for name in ("plane", "publisher", "session"):
            obj = getattr(self, name)
            setattr(self, name, None)
            if obj is not None:
                try:
                    obj.close()
                except Exception:  # noqa: BLE001 - a broken session: nothing more to do
                    pass

    def _close_live(self) -> None:
        live, self.live = self.live, None
        if live is not None:
            try:
                live.close()
            except Exception:  # noqa: BLE001 - a broken server: nothing more to do
                pass

    def _flushed(self) -> None:
        """Note a closed chunk: every record written so far is in the OS's hands."""
        recorder = self.recorder
        if recorder is not None and recorder.chunks != self._chunks:
            self._chunks = recorder.chunks
            self.chan.set("durable", self._written_upto)

    # -------------------------------------------------------------- per step
    def beat(self) -> None:
        """Advance the channel's ``heartbeat`` (continuing the previous sidecar's count): the loop's
        and the watcher's sign that this sidecar is alive."""
        self.chan.set("heartbeat", self.chan.get("heartbeat") + 1)

    def step(self) -> int:
        """Move one batch of records and all events; returns the records moved."""
        r0 = self.chan.records.read
        n = self.chan.records.pop_into(self.buf)
        decim = self.tcfg.decimation
        stats, recorder, publisher, counters = self.stats, self.recorder, self.publisher, self.counters
        for i in range(n):
            if i % _BEAT_RECORDS == _BEAT_RECORDS - 1:
                self.beat()                   # alive while a long batch (a niced sidecar's backlog) is written
            rec = self.buf[i]
            stats.add_record(rec)
            if recorder is not None:
                try:
                    recorder.write_cycle(rec)
                except Exception as exc:  # noqa: BLE001 - disk full & co: the recorder alone stops
                    self.part_failed("recorder", exc)
                    recorder = None
                else:
                    counters["recorded"] += 1
                    self._written_upto = r0 + i + 1
                    if recorder.chunks != self._chunks:
                        self._flushed()
            if publisher is not None and counters["records"] % decim == 0:
                try:
                    publisher.telemetry(self.encode(rec))
                except Exception as exc:  # noqa: BLE001
                    self.part_failed("zenoh", exc)
                    publisher = None
            counters["records"] += 1
        if n:
            err = self.buf["y"][:n] - self.buf["r"][:n]
            self.period_sq_err += float(np.einsum("ij,ij->", err, err))
            self.last[...] = self.buf[n - 1]
            self.have_last = True
            self.period_records += n
            if self.live is not None:
                try:
                    self.live.records(self.buf, n)
                except Exception as exc:  # noqa: BLE001
                    self.part_failed("foxglove", exc)
        while (ev := self.chan.events.pop()) is not None:
            try:
                data = json.loads(ev["data"]) if ev["data"] else None
            except ValueError:
                data = {"undecodable": True}
            if ev["truncated"]:
                data = {**(data if isinstance(data, dict) else {}), "truncated": True}
            self.event(float(ev["t"]), ev["kind"].decode(errors="replace"), ev["text"].decode(errors="replace"),
                       data)
        if self.plane is not None:
            try:
                self.plane.poll()
            except Exception as exc:  # noqa: BLE001 - a query's own errors are answered inside
                self.part_failed("commands", exc)
        if self.publisher is not None:
            try:
                self.publisher.serve()
            except Exception as exc:  # noqa: BLE001
                self.part_failed("zenoh", exc)
        if self._announce is not None:
            self._publish_announce()
        return n

    def idle(self) -> None:
        """Nothing to move: close an old chunk (bounded loss on a crash)."""
        if self.recorder is not None:
            try:
                self.recorder.poll()
            except Exception as exc:  # noqa: BLE001
                self.part_failed("recorder", exc)
            self._flushed()

    def event(self, t: float, kind: str, text: str, data: dict | None) -> None:
        self.counters["events"] += 1
        if self.recorder is not None:
            try:
                self.recorder.write_event(t, kind, text, data)
            except Exception as exc:  # noqa: BLE001
                self.part_failed("recorder", exc)
            else:
                self._flushed()
        if self.publisher is not None:
            try:
                self.publisher.event(t, kind, text, data)
            except Exception as exc:  # noqa: BLE001
                self.part_failed("zenoh", exc)
        if self.live is not None:
            try:
                self.live.event(t, kind, text, data)
            except Exception as exc:  # noqa: BLE001
                self.part_failed("foxglove", exc)

    def own_event(self, kind: str, text: str, data: dict) -> None:
        """An event of the sidecar itself (command plane, failures), stamped with the last record's time
        (before any record: now on CLOCK_MONOTONIC, the loop's clock)."""
        self.event(float(self.last["t_wake"]) if self.have_last else time.monotonic(), kind, text, data)

    # -------------------------------------------------------------- reports
    def counter_block(self) -> dict:
        rec = self.chan.records
        out: dict[str, Any] = dict(self.counters)
        if self.publisher is not None:
            out["published"] = self.publisher.published
        out.update(ring_dropped=rec.dropped, ring_fill=len(rec), events_dropped=self.chan.events.dropped)
        if self.plane is not None:
            out.update(commands_accepted=self.plane.accepted, commands_rejected=self.plane.rejected,
                       commands_in_flight=self.plane.in_flight())
        if self.live is not None:
            out["foxglove_sent"] = dict(self.live.counters)
        if self.failures:
            out["failures"] = dict(self.failures)
        return out

    def status(self, state: str, elapsed: float) -> dict:
        """The status message: counters, deadline statistics (no histogram), last drive states."""
        deadline = self.deadline()
        deadline.pop("histogram")
        last = self.last
        n = self.period_records
        status = {
            "name": self.tcfg.name, "state": state, "wall_time": time.time(),
            "t": float(last["t_wake"]) if self.have_last else None,
            "rate_hz": n / elapsed if elapsed > 0 else 0.0,
            "counters": self.counter_block(), "deadline": deadline,
            "tracking_rms": math.sqrt(self.period_sq_err / n) if n else None,
            "part": self.part.index,
        }
        if self.have_last:
            e = last["y"] - last["r"]
            status.update(cycle=int(last["cycle"]), tracking_error=float(math.hypot(e[0], e[1])),
                          u=last["u"].tolist(),
                          drive_state=last["drive_state"].tolist(), drive_status=last["drive_status"].tolist(),
                          safety=self.safety_names.get(int(last["safety"]), str(int(last["safety"]))))
        self.period_records = 0
        self.period_sq_err = 0.0
        return status

    def report(self, status: dict) -> None:
        """Publish and record one status message (recorded once records flow: it needs their time ``t``)."""
        if self.publisher is not None:
            try:
                self.publisher.status(status)
            except Exception as exc:  # noqa: BLE001
                self.part_failed("zenoh", exc)
        if self.live is not None:
            try:
                self.live.status(status)
            except Exception as exc:  # noqa: BLE001
                self.part_failed("foxglove", exc)
        if self.recorder is not None and status["t"] is not None:
            try:
                self.recorder.write_status(status)
            except Exception as exc:  # noqa: BLE001
                self.part_failed("recorder", exc)
            else:
                self._flushed()

    def deadline(self) -> dict:
        """Deadline statistics of every record so far (the dict of :mod:`rtctrl.loop.stats`)."""
        return self.stats.summary()

    def stats_reply(self) -> dict:
        return {"name": self.tcfg.name, "deadline": self.deadline(), "counters": self.counter_block()}

    def finish(self) -> dict:
        """Close command plane, recorder, publisher, session, Foxglove server (each on its own); the final
        counters."""
        summary = self.deadline()
        if self.plane is not None:
            try:
                self.plane.poll()
                self.plane.close()
            except Exception as exc:  # noqa: BLE001
                self.failures.setdefault("commands", _describe(exc))
        counters = self.counter_block()
        self.plane = None
        if self.recorder is not None:
            counters["recording_files"] = [str(p) for p in self.recorder.files]   # with rotation: several
            try:
                self.recorder.close({"sidecar": counters})
            except Exception as exc:  # noqa: BLE001 - e.g. no space left for the footer
                self.part_failed("recorder", exc)
            else:
                self.chan.set("durable", self._written_upto)
        durable_records = self.chan.get("durable") - self._part_start if self.part.record_path is not None else 0
        self._close_zenoh()
        self._close_live()
        counters["deadline"] = summary
        counters["failures"] = dict(self.failures)
        counters["part"] = self.part.index
        counters["durable_records"] = max(0, durable_records)
        return counters


def _yield_to_the_loop(nice: int, loop_cpu: int | None) -> None:
    """Drop to SCHED_OTHER (a sidecar restarted by a SCHED_FIFO loop would inherit its policy),
    lower our priority by ``nice``, and keep off ``loop_cpu`` when the loop is pinned there
    (2 cores: contention is the risk)."""
    if os.sched_getscheduler(0) != os.SCHED_OTHER:          # lowering needs no privilege
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    os.nice(nice)
    others = os.sched_getaffinity(0) - {loop_cpu}
    if loop_cpu is not None and others:
        os.sched_setaffinity(0, others)


def _main(chan_name: str, caps: tuple[int, ...], setup_blob: bytes, part: _Part, conn: Connection,
          parent_pid: int) -> None:
    """Entry point of the sidecar process."""
    # Started with the daemon's stop signals blocked (rtctrl.stop_signals), unblocked once handled:
    # Ctrl-C, a closed terminal (SIGHUP) and SIGQUIT go to the whole process group: the loop
    # decides when we stop, so that the recording is always drained and closed. Any other stop
    # signal (SIGTERM from systemd or kill -- -PGID, SIGUSR1 ...) reaches us before the loop has
    # pushed its last cycles: keep consuming until the loop closes the ring, within a grace period.
    stopping: list[float] = []
    for sig in STOP_SIGNALS:
        terminal = sig in (signal.SIGINT, signal.SIGHUP, signal.SIGQUIT)
        signal.signal(sig, signal.SIG_IGN if terminal else lambda *_: stopping.append(time.monotonic()))
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
    lock = threading.Lock()

    def report(kind: str, detail: Any) -> None:
        with lock:
            try:
                conn.send((kind, detail))
            except OSError:
                pass  # the loop's process is gone

    try:
        setup: _Setup = pickle.loads(setup_blob)
        _yield_to_the_loop(setup.telemetry.sidecar_nice, setup.loop_cpu)
        chan = Channel.attach(chan_name, caps)
        consumer = _Consumer(chan, setup, part, report)
    except Exception as exc:  # report why to the loop's process, which raises
        report("error", _describe(exc))
        return
    chan.mark_consumer()
    report("ready", None)
    try:
        consumer.announce()
        _consume(chan, consumer, stopping, parent_pid)
    except Exception as exc:  # an unforeseen error: the watcher restarts a sidecar; stop() reports this
        traceback.print_exc()
        try:
            report("error", _describe(exc))
            consumer.finish()  # close the recording and the session as far as possible
        finally:
            os._exit(1)  # never hang on a leftover zenoh thread
    counters = consumer.finish()
    report("done", counters)
    conn.close()
    chan.close()


def _consume(chan: Channel, consumer: _Consumer, stopping: list[float], parent_pid: int) -> None:
    """The sidecar's main loop: until the ring is empty and the loop has closed it, or died, or a
    SIGTERM (time in ``stopping``) is older than the grace period."""
    period = consumer.tcfg.status_period
    t_status = time.monotonic()
    while True:
        consumer.beat()                       # first before the first batch: a restart's backlog takes a while
        closed = (chan.get("closed") or os.getppid() != parent_pid
                  or bool(stopping) and time.monotonic() - stopping[0] > _TERM_GRACE)
        moved = consumer.step()
        now = time.monotonic()
        if now - t_status >= period:
            consumer.report(consumer.status("running", now - t_status))
            t_status = now
        if closed and moved == 0 and len(chan.records) == 0 and len(chan.events) == 0:
            break
        if moved < _BATCH:
            consumer.idle()
            time.sleep(_IDLE_SLEEP)
    consumer.report(consumer.status("stopped", time.monotonic() - t_status))
