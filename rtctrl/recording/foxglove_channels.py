"""Foxglove-native channels of a recording: protobuf schemas of the foxglove SDK, events as ``foxglove.Log``.

The SDK (``foxglove-sdk``) builds and encodes the messages (``foxglove.messages.X(...).encode()``:
protobuf bytes) and gives their schema (``X.get_schema()``: a ``FileDescriptorSet``, schema encoding
``protobuf``). The MCAP file is written by the ``mcap`` library beside the JSON channels of
:mod:`rtctrl.recording.schemas`; a channel here is registered with schema encoding and message
encoding ``protobuf``, which Foxglove decodes natively (3D panel, Log panel).

Topics (also the topic names of the live Foxglove server, so one layout serves both):

* :data:`~rtctrl.recording.schemas.SCENE_TOPIC` ``foxglove.SceneUpdate`` (built by
  :mod:`rtctrl.telemetry.scene`),
* :data:`~rtctrl.recording.schemas.TF_TOPIC` ``foxglove.FrameTransform`` world -> tool,
* :data:`~rtctrl.recording.schemas.LOG_TOPIC` ``foxglove.Log``: one per ``/rtctrl/events`` message
  (:func:`event_log`).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import foxglove.messages as fm

from rtctrl.recording.schemas import LOG_TOPIC, SCENE_TOPIC, TF_TOPIC

PROTOBUF = "protobuf"
#: ``name`` of every Log message (the Log panel's "node" column).
LOG_NAME = "rtctrl"


@dataclass(frozen=True)
class NativeChannel:
    """One Foxglove-native channel: topic, schema name (``foxglove.X``) and its protobuf descriptor bytes."""

    topic: str
    schema_name: str
    schema_data: bytes
    encoding: str = PROTOBUF


def native_channel(topic: str, message_type: Any) -> NativeChannel:
    """The channel of ``topic`` carrying ``message_type`` (a ``foxglove.messages`` class)."""
    schema = message_type.get_schema()
    if schema.encoding != PROTOBUF:          # the SDK's schemas are protobuf today; say so if that changes
        raise TypeError(f"{schema.name}: schema encoding {schema.encoding!r}, expected {PROTOBUF!r}")
    return NativeChannel(topic, schema.name, bytes(schema.data))


#: topic -> channel of every Foxglove-native channel a recording can hold.
NATIVE_CHANNELS: dict[str, NativeChannel] = {
    SCENE_TOPIC: native_channel(SCENE_TOPIC, fm.SceneUpdate),
    TF_TOPIC: native_channel(TF_TOPIC, fm.FrameTransform),
    LOG_TOPIC: native_channel(LOG_TOPIC, fm.Log),
}

#: event kind -> Log level (kinds not listed: Info). The kinds are those the loop and sidecar push.
_LEVELS: dict[str, Any] = {
    "stall": fm.LogLevel.Error, "safety": fm.LogLevel.Error, "failure": fm.LogLevel.Error,
    "fault": fm.LogLevel.Error, "exception": fm.LogLevel.Fatal, "traceback": fm.LogLevel.Fatal,
    "sidecar": fm.LogLevel.Warning, "miss": fm.LogLevel.Warning, "realtime": fm.LogLevel.Warning,
    "estimator": fm.LogLevel.Warning, "stop": fm.LogLevel.Warning,
}


def timestamp(ns: int) -> fm.Timestamp:
    """A ``foxglove.Timestamp`` of ``ns`` nanoseconds since the Unix epoch (negative clipped to 0)."""
    ns = max(0, int(ns))
    return fm.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def log_level(kind: str, text: str, data: dict[str, Any] | None) -> Any:
    """The ``foxglove.LogLevel`` of an event: by kind (stall, safety, failure: Error; sidecar, miss: Warning;
    a timing certificate that does not hold: Warning; others Info)."""
    if kind == "certificate":   # rtctrl.loop.runner.timing_certificate: data["holds"], text = the verdict
        holds = data.get("holds") if isinstance(data, dict) and "holds" in data else text.startswith("holds")
        return fm.LogLevel.Info if holds is True else fm.LogLevel.Warning
    return _LEVELS.get(kind, fm.LogLevel.Info)


def event_log(stamp_ns: int, kind: str, text: str, data: dict[str, Any] | None) -> fm.Log:
    """The ``foxglove.Log`` of one event: ``[kind] text``, the data as compact JSON after it (cut at 400
    characters), level :func:`log_level`, ``name`` :data:`LOG_NAME`, ``file`` the kind (filterable)."""
    message = f"[{kind}] {text}"
    if data:
        blob = json.dumps(data, separators=(",", ":"), default=str, allow_nan=True)
        message += " " + (blob if len(blob) <= 400 else blob[:400] + "...")
    return fm.Log(timestamp=timestamp(stamp_ns), level=log_level(kind, text, data), message=message,
                  name=LOG_NAME, file=kind)
