"""The live Foxglove WebSocket server of the sidecar (``foxglove.enabled``).

Runs inside the sidecar process only (never in the loop's process): the
foxglove-sdk server (:func:`foxglove.start_server`, its own threads, off the
GIL) on ``foxglove.host:foxglove.port``, with its own :class:`foxglove.Context`
so that its channels reach this server and nothing else. The Foxglove app
connects to ``ws://<host>:<port>`` and sees the recording's topics, live, so
that one layout serves both:

* ``/rtctrl/scene`` (``foxglove.SceneUpdate``) and ``/rtctrl/tf``
  (``foxglove.FrameTransform`` world -> tool): the robot scene of
  :mod:`rtctrl.telemetry.scene` (the recorder's, from the same function), at
  most ``foxglove.scene_rate``;
* ``/rtctrl/cycle`` (JSON, the recording's schema and bytes,
  :func:`rtctrl.recording.codec.encode_cycle`): torques, timing, ``y`` and
  ``r``, at most ``foxglove.cycle_rate``;
* ``/rtctrl/status`` and ``/rtctrl/events`` (JSON, as recorded), every one;
* ``/rtctrl/log`` (``foxglove.Log``, :func:`rtctrl.recording.foxglove_channels.event_log`):
  every event, for the Log panel.

Decimation is by loop time (``t_deadline``), per batch of records the sidecar
moves: the scene is offered the *latest* record of a batch (a live view shows
the present; a sidecar catching up sends no backlog of scenes) and sends it
when ``1 / scene_rate`` has passed; ``/rtctrl/cycle`` gets every record of the
batch at least ``1 / cycle_rate`` after the one sent before (evenly sampled
plots however the batches fall). Nothing is built or encoded for a channel no
client subscribes to (the travelled path of the scene therefore starts when a
client subscribes). ``log_time`` of a message is its loop-clock time plus the
offset to the Unix epoch, as in the recording.

A slow client never blocks the sidecar: the server queues at most
:data:`BACKLOG` messages per client and drops the oldest. The server offers no
capability (no client publishing, services, parameters): a client can only watch.
"""
from __future__ import annotations

import json
import time
from typing import Any

import numpy as np

from rtctrl.errors import TelemetryError
from rtctrl.telemetry.settings import FoxgloveConfig

#: messages queued per client before the server drops the oldest (slow client, slow network)
BACKLOG = 256


def describe_start_error(exc: BaseException, host: str, port: int) -> str:
    """One line naming the key at fault for a failed :func:`foxglove.start_server` (``exc``: its error)."""
    reason = " ".join(str(exc).split()).removeprefix("FoxgloveError: ")
    where = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    if "Address already in use" in reason or "os error 98" in reason:
        return (f"foxglove.port: {where} is already in use (another program listens there; set foxglove.port "
                f"to a free port): {reason}")
    if "Cannot assign requested address" in reason or "os error 99" in reason:
        return f"foxglove.host: {host} is not an address of this machine: {reason}"
    if "Permission denied" in reason or "os error 13" in reason:
        return f"foxglove.port: not allowed to listen on {where} (ports below 1024 need privileges): {reason}"
    return f"foxglove: cannot start the server on {where}: {reason}"


class LiveServer:
    """The Foxglove WebSocket server of one sidecar and its channels. Not RT-safe; sidecar only.

    ``cfg``: the ``foxglove`` section; ``name``: the robot name (``telemetry.name``, the server's name
    ``rtctrl <name>`` in the app); ``scene``: the robot's :class:`rtctrl.telemetry.scene.SceneGeometry`
    (None = no scene and tool frame channels); ``time_offset``: s from the loop clock to the Unix epoch
    (default ``time.time() - time.monotonic()``, right for a daemon). Raises :class:`TelemetryError`
    naming ``foxglove.port`` / ``foxglove.host`` when the server cannot listen. :attr:`counters`: messages
    sent per channel (``scene``, ``cycle``, ``status``, ``events``; an event counts once for its two topics).
    """

    def __init__(self, cfg: FoxgloveConfig, *, name: str, scene: Any = None,
                 time_offset: float | None = None) -> None:
        import foxglove
        from foxglove.channels import FrameTransformChannel, LogChannel, SceneUpdateChannel

        from rtctrl.recording.codec import encode_cycle
        from rtctrl.recording.foxglove_channels import event_log
        from rtctrl.recording.schemas import (CHANNELS, CYCLE_TOPIC, EVENTS_TOPIC, LOG_TOPIC, SCENE_TOPIC,
                                              STATUS_TOPIC, TF_TOPIC)
        from rtctrl.recording.writer import _jsonable
        from rtctrl.telemetry.scene import SceneFeed, tool_transform

        self._encode, self._event_log, self._tool_tf, self._jsonable = encode_cycle, event_log, tool_transform, \
            _jsonable
        offset = time.time() - time.monotonic() if time_offset is None else float(time_offset)
        self._offset_ns = int(round(offset * 1e9))
        self._ctx = foxglove.Context()
        try:
            self._server: Any = foxglove.start_server(name=f"rtctrl {name}", host=cfg.host, port=cfg.port,
                                                      context=self._ctx, capabilities=[],
                                                      message_backlog_size=BACKLOG)
        except RuntimeError as exc:      # the SDK's FoxgloveError: bind failures and the like
            raise TelemetryError(describe_start_error(exc, cfg.host, cfg.port)) from None

        def json_channel(topic: str) -> Any:
            title, schema = CHANNELS[topic]
            return foxglove.Channel(topic, message_encoding="json", context=self._ctx,
                                    schema=foxglove.Schema(name=title, encoding="jsonschema",
                                                           data=json.dumps(schema).encode()))

        try:                             # a half-built server must not keep the port
            self._feed = None if scene is None else SceneFeed(scene, cfg.scene_rate)
            self._scene_ch = None if scene is None else SceneUpdateChannel(SCENE_TOPIC, context=self._ctx)
            self._tf_ch = None if scene is None else FrameTransformChannel(TF_TOPIC, context=self._ctx)
            self._log_ch = LogChannel(LOG_TOPIC, context=self._ctx)
            self._cycle_ch = json_channel(CYCLE_TOPIC)
            self._status_ch = json_channel(STATUS_TOPIC)
            self._events_ch = json_channel(EVENTS_TOPIC)
        except BaseException:
            self._server.stop()
            raise
        self._cycle_period = 1.0 / cfg.cycle_rate
        self._next_cycle = -np.inf
        self.counters = {"scene": 0, "cycle": 0, "status": 0, "events": 0}

    @property
    def port(self) -> int:
        """The port the server listens on."""
        return int(self._server.port)

    def _ns(self, t: float) -> int:
        return self._offset_ns + int(round(float(t) * 1e9))

    def records(self, buf: np.ndarray, n: int) -> None:
        """One batch ``buf[:n]`` of CYCLE_DTYPE records the sidecar moved (in order): send what is due."""
        if n == 0:
            return
        feed, scene_ch, tf_ch = self._feed, self._scene_ch, self._tf_ch
        if feed is not None and scene_ch is not None and tf_ch is not None \
                and (scene_ch.has_sinks() or tf_ch.has_sinks()):
            rec = buf[n - 1]
            ns = self._ns(rec["t_deadline"])
            update = feed.offer(rec, ns)
            if update is not None:
                scene_ch.log(update, log_time=ns)
                tf_ch.log(self._tool_tf(feed.last_tool, stamp_ns=ns), log_time=ns)
                self.counters["scene"] += 1
        ts = buf["t_deadline"][:n]
        if ts[n - 1] >= self._next_cycle and self._cycle_ch.has_sinks():
            i = int(np.searchsorted(ts, self._next_cycle))
            while i < n:                          # every record due in the batch: evenly sampled plots
                t = float(ts[i])
                self._cycle_ch.log(self._encode(buf[i]), log_time=self._ns(t))
                self.counters["cycle"] += 1
                self._next_cycle = t + self._cycle_period
                i = int(np.searchsorted(ts, self._next_cycle))

    def event(self, t: float, kind: str, text: str, data: dict | None) -> None:
        """One event: on ``/rtctrl/events`` (the recorded message) and as a ``foxglove.Log``."""
        ns = self._ns(t)
        if self._events_ch.has_sinks():
            self._events_ch.log(self._dumps({"t": float(t), "kind": kind, "text": text, "data": data}), log_time=ns)
        if self._log_ch.has_sinks():
            self._log_ch.log(self._event_log(ns, kind, text, data), log_time=ns)
        self.counters["events"] += 1

    def status(self, status: dict[str, Any]) -> None:
        """One status message (sent once records flow: it needs their time ``t``)."""
        t = status.get("t")
        if t is None or not self._status_ch.has_sinks():
            return
        self._status_ch.log(self._dumps(status), log_time=self._ns(t))
        self.counters["status"] += 1

    def _dumps(self, obj: Any) -> bytes:
        """The recorder's JSON of a status / event (numpy -> lists, NaN -> null)."""
        return json.dumps(self._jsonable(obj), separators=(",", ":"), allow_nan=False).encode()

    def close(self) -> None:
        """Stop the server (clients are disconnected) and close the channels. Idempotent."""
        server, self._server = self._server, None
        if server is None:
            return
        try:
            server.stop()
        finally:
            for ch in (self._scene_ch, self._tf_ch, self._log_ch, self._cycle_ch, self._status_ch, self._events_ch):
                if ch is not None:
                    ch.close()
