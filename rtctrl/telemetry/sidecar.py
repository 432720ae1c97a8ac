"""The sidecar: recording and zenoh telemetry in a separate process.

The loop's process holds a :class:`Sidecar`; :meth:`Sidecar.start` spawns
the consumer process, which attaches to the shared-memory
:class:`~rtctrl.telemetry.ring.Channel` and

* writes every record and event to the MCAP :class:`rtctrl.recording.Recorder`
  (when a ``record_path`` is given),
* accounts every record in a :class:`rtctrl.loop.stats.DeadlineStats`,
* publishes every ``telemetry.decimation``-th record, the status every
  ``telemetry.status_period``, the events, the liveliness token and the
  stats / config queryables (when ``telemetry.enabled``),
* runs the command plane (when ``telemetry.commands``).

The loop side only copies into shared memory: :attr:`Sidecar.sink` (a
:class:`~rtctrl.loop.sinks.RecordSink`), :meth:`Sidecar.poll_command` and
:meth:`Sidecar.reply` are RT-safe and never wait for the sidecar. When the
sidecar falls behind, the ring drops records and counts them; when it dies,
the loop keeps running, everything it pushes is counted as dropped and
:meth:`Sidecar.stop` reports the loss. :meth:`Sidecar.stop` lets the sidecar
drain the ring, close the recording with the run's deadline statistics,
withdraw the liveliness token and exit.
"""
from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import signal
import time
import traceback
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from rtctrl.command_rules import VERBS
from rtctrl.errors import TelemetryError
from rtctrl.record import CYCLE_DTYPE, SAFETY
from rtctrl.recording.settings import RecordingConfig
from rtctrl.telemetry.commands import MAILBOX, Command
from rtctrl.telemetry.ring import Channel
from rtctrl.telemetry.settings import TelemetryConfig

_BATCH = 512           # records moved out of the ring per step
_IDLE_SLEEP = 0.002    # s, sidecar poll period when the ring is empty
_TERM_GRACE = 5.0      # s a SIGTERM'd sidecar still waits for the loop to close the ring
_EVENT_FIELDS = (("kind", 32), ("text", 200))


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
        blob = b"" if data is None else json.dumps(data, default=str).encode()
        if len(blob) > 512:
            blob, truncated = b"", True
        self._events.push((t, fields[0], fields[1], blob, truncated))

    @property
    def dropped(self) -> int:
        return self._records.dropped

    @property
    def events_dropped(self) -> int:
        return self._events.dropped

    def close(self) -> None:
        """Tell the sidecar no more records come; it drains the ring and finishes."""
        self._chan.set("closed", 1)


@dataclass(frozen=True)
class _Setup:
    """Everything the sidecar process needs (sent to it pickled); see :class:`Sidecar`."""

    telemetry: TelemetryConfig
    recording: RecordingConfig
    record_path: Path | None
    config_doc: dict[str, Any]
    run_info: dict[str, Any]
    hist_bin: float
    hist_max: float
    loop_cpu: int | None


class Sidecar:
    """Recording + telemetry consumer process fed through shared memory.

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
    (``loop.realtime.cpu``; None = not pinned), which the sidecar keeps off.
    """

    def __init__(self, telemetry: TelemetryConfig, recording: RecordingConfig, *, record_path: Path | None,
                 config_doc: dict[str, Any], run_info: dict[str, Any], hist_bin: float, hist_max: float,
                 loop_cpu: int | None) -> None:
        self._setup = _Setup(telemetry, recording, None if record_path is None else Path(record_path),
                             dict(config_doc), dict(run_info), float(hist_bin), float(hist_max), loop_cpu)
        self._caps = (telemetry.ring_capacity, 256, MAILBOX, MAILBOX)
        self._chan = Channel.create(*self._caps)
        self.sink = RingSink(self._chan)
        self._proc: mp.process.BaseProcess | None = None
        self._conn = None
        self._result: dict | None = None

    def start(self, timeout: float = 30.0) -> None:
        """Spawn the sidecar and wait until it consumes (session open, recorder open). Not RT."""
        ctx = mp.get_context("spawn")  # no fork of the loop's process (threads, locks)
        recv, send = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=_main, name=f"rtctrl-sidecar-{self._setup.telemetry.name}", daemon=True,
                                 args=(self._chan.name, self._caps, self._setup, send, os.getpid()))
        self._proc.start()
        send.close()
        self._conn = recv
        if not recv.poll(timeout):
            self._reap(0.0)
            self._fail(f"the sidecar did not start within {timeout:g} s")
        kind, detail = self._recv()
        if kind != "ready":
            self._reap(5.0)
            self._fail(f"the sidecar failed to start: {detail}")

    def _reap(self, timeout: float) -> None:
        """Join the process (killed if still alive after ``timeout`` s): no zombie left behind."""
        self._proc.join(timeout)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(5)

    def _fail(self, text: str) -> NoReturn:
        self._result = {"sidecar": "failed", "error": text}   # what a later stop() returns
        self._cleanup()
        raise TelemetryError(text)

    def _recv(self) -> tuple[str, Any]:
        try:
            return self._conn.recv()
        except (EOFError, OSError):
            return "died", f"exit code {self._proc.exitcode if self._proc else None}"

    @property
    def alive(self) -> bool:
        """Whether the sidecar process runs (a cheap system call; not every cycle)."""
        return self._proc is not None and self._proc.is_alive()

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    @property
    def heartbeat(self) -> int:
        """Passes of the sidecar's consumer loop so far (it stops growing when the sidecar ends). RT-safe;
        readable until :meth:`stop` releases the channel."""
        return self._chan.get("heartbeat")

    def poll_command(self) -> Command | None:
        """The next validated command from the command plane, or None. RT-safe; call once per cycle.

        Commands found after their ``expires`` time are dropped unanswered: the command plane has
        told the client "timeout" (or will), so carrying one out late would act behind its back.
        """
        commands = self._chan.commands
        while (item := commands.pop()) is not None:
            if time.monotonic() <= float(item["expires"]):
                return Command(int(item["id"]), VERBS[int(item["verb"])])
        return None

    def reply(self, cmd: Command, ok: bool, text: str) -> None:
        """Answer ``cmd``: ``ok`` = carried out, ``text`` = one line (<= 200 bytes). RT-safe."""
        self._chan.replies.push((cmd.id, bool(ok), text.encode(errors="replace")[:200]))

    def stop(self, timeout: float = 30.0) -> dict:
        """Let the sidecar drain and close everything; return the counters. Not RT; idempotent.

        Counters: ``records_offered`` (pushes), ``records_consumed`` (taken by
        the sidecar), ``ring_dropped`` (refused, ring full), ``records_lost``
        (= offered - consumed: dropped + left unread by a dead sidecar),
        ``events_dropped``, ``sidecar`` ("ok", "died" or "timeout") and the
        sidecar's own counters (``recorded``, ``published``, ``commands_*``, ``deadline``).
        """
        if self._result is not None:
            return self._result
        self.sink.close()
        outcome: dict[str, Any] = {"sidecar": "ok"}
        if self._proc is not None:
            if self._conn.poll(timeout):
                kind, detail = self._recv()
                if kind == "done":
                    outcome.update(detail)
                else:
                    outcome["sidecar"] = "died"
                    outcome["error"] = detail
            else:
                outcome["sidecar"] = "died" if not self._proc.is_alive() else "timeout"
            self._reap(timeout if outcome["sidecar"] == "ok" else 1.0)
            outcome["exitcode"] = self._proc.exitcode
        rec = self._chan.records
        offered = rec.written + rec.dropped
        outcome.update(records_offered=offered, records_consumed=rec.read, ring_dropped=rec.dropped,
                       records_lost=offered - rec.read, events_dropped=self._chan.events.dropped)
        self._result = outcome
        self._cleanup()
        return outcome

    def _cleanup(self) -> None:
        if self._conn is not None:
            self._conn.close()
        self.sink._records = self.sink._events = None  # noqa: SLF001 — views must go before unmap
        self._chan.close()


# ---------------------------------------------------------------------------- sidecar process
class _Consumer:
    """State of the sidecar process (everything here runs off the real-time path)."""

    def __init__(self, chan: Channel, setup: _Setup) -> None:
        from rtctrl.loop.stats import DeadlineStats
        from rtctrl.recording.codec import encode_cycle

        self.chan = chan
        self.tcfg = tcfg = setup.telemetry
        self.encode = encode_cycle
        self.safety_names = SAFETY
        self.buf = np.zeros(_BATCH, dtype=CYCLE_DTYPE)
        self.last = np.zeros((), dtype=CYCLE_DTYPE)
        self.have_last = False
        self.counters = {"records": 0, "recorded": 0, "published": 0, "events": 0}
        self.period_records = 0
        self.period_sq_err = 0.0
        self.session = self.publisher = self.plane = self.recorder = None
        run_info = setup.run_info
        config = {"name": tcfg.name, "config": setup.config_doc, "run_info": run_info}
        if setup.record_path is not None:
            from rtctrl.recording.writer import Recorder

            self.recorder = Recorder(setup.record_path, config_doc=setup.config_doc,
                                     design=run_info.get("design"), host=run_info.get("host"),
                                     run_info={k: v for k, v in run_info.items() if k not in ("design", "host")},
                                     settings=setup.recording, hist_bin=setup.hist_bin, hist_max=setup.hist_max)
        # The recorder accounts every cycle it writes in the same DeadlineStats; without one, we do.
        self.stats = None if self.recorder is not None else DeadlineStats(setup.hist_bin, setup.hist_max, keep=None)
        if tcfg.enabled:
            from rtctrl.telemetry.commands import CommandPlane
            from rtctrl.telemetry.publisher import Publisher
            from rtctrl.telemetry.session import daemon_config, open_session

            self.session = open_session(daemon_config(tcfg))
            self.publisher = Publisher(self.session, tcfg.name, stats=self.stats_reply, config=config)
            if tcfg.commands:
                self.plane = CommandPlane(self.session, tcfg, chan, self.own_event)

    # -------------------------------------------------------------- per step
    def step(self) -> int:
        """Move one batch of records and all events; returns the records moved."""
        n = self.chan.records.pop_into(self.buf)
        decim = self.tcfg.decimation
        for i in range(n):
            rec = self.buf[i]
            if self.stats is not None:
                self.stats.add_record(rec)
            if self.recorder is not None:
                self.recorder.write_cycle(rec)
                self.counters["recorded"] += 1
            if self.publisher is not None and self.counters["records"] % decim == 0:
                self.publisher.telemetry(self.encode(rec))
            self.counters["records"] += 1
        if n:
            err = self.buf["y"][:n] - self.buf["r"][:n]
            self.period_sq_err += float(np.einsum("ij,ij->", err, err))
            self.last[...] = self.buf[n - 1]
            self.have_last = True
            self.period_records += n
        while (ev := self.chan.events.pop()) is not None:
            data = json.loads(ev["data"]) if ev["data"] else None
            if ev["truncated"]:
                data = {**(data or {}), "truncated": True}
            self.event(float(ev["t"]), ev["kind"].decode(errors="replace"), ev["text"].decode(errors="replace"),
                       data)
        if self.plane is not None:
            self.plane.poll()
        if self.publisher is not None:
            self.publisher.serve()
        return n

    def event(self, t: float, kind: str, text: str, data: dict | None) -> None:
        self.counters["events"] += 1
        if self.recorder is not None:
            self.recorder.write_event(t, kind, text, data)
        if self.publisher is not None:
            self.publisher.event(t, kind, text, data)

    def own_event(self, kind: str, text: str, data: dict) -> None:
        """An event of the sidecar itself (command plane), stamped with the last record's time."""
        self.event(float(self.last["t_wake"]) if self.have_last else 0.0, kind, text, data)

    # -------------------------------------------------------------- reports
    def counter_block(self) -> dict:
        rec = self.chan.records
        out = dict(self.counters)
        if self.publisher is not None:
            out["published"] = self.publisher.published
        out.update(ring_dropped=rec.dropped, ring_fill=len(rec), events_dropped=self.chan.events.dropped)
        if self.plane is not None:
            out.update(commands_accepted=self.plane.accepted, commands_rejected=self.plane.rejected)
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
            self.publisher.status(status)
        if self.recorder is not None and status["t"] is not None:
            self.recorder.write_status(status)

    def deadline(self) -> dict:
        """Deadline statistics of every record so far (the dict of :mod:`rtctrl.loop.stats`)."""
        return self.recorder.deadline_stats() if self.recorder is not None else self.stats.summary()

    def stats_reply(self) -> dict:
        return {"name": self.tcfg.name, "deadline": self.deadline(), "counters": self.counter_block()}

    def finish(self) -> dict:
        """Close recorder, command plane, publisher, session; the final counters."""
        summary = self.deadline()
        if self.plane is not None:
            self.plane.poll()
            self.plane.close()
        counters = self.counter_block()
        if self.recorder is not None:
            self.recorder.close({"sidecar": counters})
        if self.publisher is not None:
            self.publisher.close()
        if self.session is not None:
            self.session.close()
        counters["deadline"] = summary
        return counters


def _yield_to_the_loop(nice: int, loop_cpu: int | None) -> None:
    """Lower our priority by ``nice``, and keep off ``loop_cpu`` when the loop is pinned there
    (2 cores: contention is the risk)."""
    os.nice(nice)
    others = os.sched_getaffinity(0) - {loop_cpu}
    if loop_cpu is not None and others:
        os.sched_setaffinity(0, others)


def _main(chan_name: str, caps: tuple[int, int, int, int], setup: _Setup, conn: Connection,
          parent_pid: int) -> None:
    """Entry point of the sidecar process."""
    # Ctrl-C goes to the whole process group: the loop decides when we stop,
    # so that the recording is always drained and closed.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _yield_to_the_loop(setup.telemetry.sidecar_nice, setup.loop_cpu)
    # SIGTERM to the whole process group (systemd, kill -- -PGID) reaches us before the loop has pushed
    # its last cycles: keep consuming until the loop closes the ring, within a grace period.
    stopping: list[float] = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(time.monotonic()))
    try:
        chan = Channel.attach(chan_name, caps)
        consumer = _Consumer(chan, setup)
    except Exception as exc:  # report why to the loop's process, which raises
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    chan.mark_consumer()
    conn.send(("ready", None))
    try:
        _consume(chan, consumer, stopping, parent_pid)
    except Exception as exc:  # the loop goes on without us (its pushes are counted); stop() reports this
        traceback.print_exc()
        try:
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
            consumer.finish()  # close the recording and the session as far as possible
        finally:
            os._exit(1)  # never hang on a leftover zenoh thread
    counters = consumer.finish()
    try:
        conn.send(("done", counters))
    except OSError:
        pass  # the loop's process is gone; the recording is closed all the same
    conn.close()
    chan.close()


def _consume(chan: Channel, consumer: _Consumer, stopping: list[float], parent_pid: int) -> None:
    """The sidecar's main loop: until the ring is empty and the loop has closed it, or died, or a
    SIGTERM (time in ``stopping``) is older than the grace period."""
    period = consumer.tcfg.status_period
    t_status = time.monotonic()
    beat = 0
    while True:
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
            if consumer.recorder is not None:
                consumer.recorder.poll()  # close a chunk that is old (bounded loss on a crash)
            time.sleep(_IDLE_SLEEP)
        beat += 1
        chan.set("heartbeat", beat)
    consumer.report(consumer.status("stopped", time.monotonic() - t_status))
