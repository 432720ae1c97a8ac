"""JSON Schemas (draft 2020-12) of the recorded channels.

Foxglove and the ``mcap`` tools read a JSON channel through its schema
(schema encoding ``jsonschema``, message encoding ``json``):

* ``/rtctrl/cycle``  one message per control cycle, generated from
  :data:`rtctrl.record.CYCLE_DTYPE` (one property per record field,
  sub-arrays as fixed-length arrays). Non-finite floats are written as
  ``null`` (JSON has no NaN), so every float property admits ``null``.
* ``/rtctrl/events`` faults, state changes, warnings: ``{t, kind, text, data}``.
* ``/rtctrl/status`` the ~1 Hz status the telemetry publishes: an object with
  at least ``t``; its other keys are the publisher's.

Beside them the Foxglove-native protobuf channels ``/rtctrl/scene``, ``/rtctrl/tf``
and ``/rtctrl/log`` (:mod:`rtctrl.recording.foxglove_channels`).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from rtctrl.record import CYCLE_DTYPE, SAFETY, SOLVER_STATUS

CYCLE_TOPIC = "/rtctrl/cycle"
EVENTS_TOPIC = "/rtctrl/events"
STATUS_TOPIC = "/rtctrl/status"
#: Foxglove-native (protobuf) channels, see :mod:`rtctrl.recording.foxglove_channels`
SCENE_TOPIC = "/rtctrl/scene"
TF_TOPIC = "/rtctrl/tf"
LOG_TOPIC = "/rtctrl/log"

SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
_DRAFT = "https://json-schema.org/draft/2020-12/schema"

#: Description (with unit) of every CYCLE_DTYPE field, shown by Foxglove.
CYCLE_FIELD_DOCS: dict[str, str] = {
    "cycle": "deadline index k (t_deadline = t0 + k T); a gap means skipped deadlines",
    "seq": "consecutive number of the executed cycle (0, 1, 2, ... without gaps)",
    "t_deadline": "absolute deadline (release time) of the cycle, s, loop clock",
    "t_wake": "time the loop woke for the cycle, s, loop clock",
    "lateness": "wake-up lateness t_wake - t_deadline, s",
    "d_read": "drives.read() duration, s",
    "d_compute": "controller.update() duration, s",
    "d_write": "drives.write() duration, s",
    "d_total": "read start to write end, s",
    "missed": "the cycle finished after the next deadline",
    "skipped": "deadlines skipped just before this cycle (overrun policy skip)",
    "command_age": "age of the newest torque command the drives hold, at this cycle's write (or wake), s",
    "y": "measured tool position [px, py] (FK of the encoder angles), m",
    "xhat": "state estimate [px, py, vx, vy], m and m/s",
    "r": "reference tool position [px, py], m",
    "u_r": "reference part of the torque command, per drive, N m",
    "u_a": "attenuation part of the torque command, per drive, N m",
    "u": "total torque command, per drive, N m",
    "solver_status": "online solve outcome: " + ", ".join(f"{k} = {v}" for k, v in SOLVER_STATUS.items()),
    "sqrt_j": "square root of the MPC cost (0 when not applicable)",
    "drive_state": "DriveState per drive: 0 unconfigured, 1 inactive, 2 active, 3 fault, 4 shutdown",
    "drive_status": "CiA 402 statusword (or emulated) per drive",
    "theta": "encoder angles read this cycle, rad",
    "safety": "safety supervisor code: " + ", ".join(f"{k} = {v}" for k, v in SAFETY.items()),
}

_ENUMS = {"solver_status": sorted(SOLVER_STATUS), "safety": sorted(SAFETY)}


def _scalar_schema(dt: np.dtype) -> dict[str, Any]:
    if dt.kind == "f":
        return {"type": ["number", "null"]}
    if dt.kind == "b":
        return {"type": "boolean"}
    if dt.kind in "iu":
        info = np.iinfo(dt)
        return {"type": "integer", "minimum": int(info.min), "maximum": int(info.max)}
    raise TypeError(f"no JSON mapping for dtype {dt}")


def _cycle_schema() -> dict[str, Any]:
    names, fields = CYCLE_DTYPE.names, CYCLE_DTYPE.fields
    if names is None or fields is None:
        raise TypeError("CYCLE_DTYPE must be a structured dtype")
    props: dict[str, Any] = {}
    for name in names:
        ft = fields[name][0]
        if ft.shape:
            n = int(np.prod(ft.shape))
            prop = {"type": "array", "items": _scalar_schema(ft.base), "minItems": n, "maxItems": n}
        else:
            prop = _scalar_schema(ft)
            if name in _ENUMS:
                prop = {"type": "integer", "enum": _ENUMS[name]}
        prop["description"] = CYCLE_FIELD_DOCS.get(name, name)
        props[name] = prop
    return {
        "$schema": _DRAFT,
        "title": "rtctrl.Cycle",
        "description": "one control cycle: timing, measurement, estimate, reference, torques, drive states",
        "type": "object",
        "properties": props,
        "required": list(names),
        "additionalProperties": False,
    }


CYCLE_SCHEMA: dict[str, Any] = _cycle_schema()

EVENT_SCHEMA: dict[str, Any] = {
    "$schema": _DRAFT,
    "title": "rtctrl.Event",
    "description": "a fault, state change or warning of the controller",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "time of the event, s, loop clock"},
        "kind": {"type": "string", "minLength": 1, "description": "event class, e.g. fault, state, miss"},
        "text": {"type": "string", "description": "human-readable message"},
        "data": {"type": ["object", "null"], "description": "structured details (kind-specific)"},
    },
    "required": ["t", "kind", "text", "data"],
    "additionalProperties": False,
}

STATUS_SCHEMA: dict[str, Any] = {
    "$schema": _DRAFT,
    "title": "rtctrl.Status",
    "description": "periodic (~1 Hz) status of the controller service",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "time of the status (last cycle's wake-up), s, loop clock"},
        # the keys the sidecar (rtctrl.telemetry.sidecar) sends; all optional
        "name": {"type": "string", "description": "robot / service name"},
        "state": {"type": "string", "description": "service state, e.g. running, stopped"},
        "wall_time": {"type": "number", "description": "Unix time of the status, s"},
        "rate_hz": {"type": "number", "description": "cycles received per second since the last status, Hz"},
        "cycle": {"type": "integer", "description": "index of the last cycle"},
        "counters": {"type": "object", "description": "records, recorded, published, events, ring drops, ..."},
        "deadline": {"type": "object", "description": "running deadline statistics (rtctrl.loop.stats), s"},
        "tracking_rms": {"type": ["number", "null"], "description": "RMS of |y - r| since the last status, m"},
        "tracking_error": {"type": ["number", "null"], "description": "|y - r| of the last cycle, m"},
        "u": {"type": "array", "items": {"type": ["number", "null"]}, "description": "last torques, N m"},
        "drive_state": {"type": "array", "items": {"type": "integer"}, "description": "last DriveState per drive"},
        "drive_status": {"type": "array", "items": {"type": "integer"}, "description": "last statusword per drive"},
        "safety": {"type": "string", "description": "last safety code name"},
    },
    "required": ["t"],
    "additionalProperties": True,
}

#: topic -> (schema name, schema) of every recorded channel.
CHANNELS: dict[str, tuple[str, dict[str, Any]]] = {
    CYCLE_TOPIC: (CYCLE_SCHEMA["title"], CYCLE_SCHEMA),
    EVENTS_TOPIC: (EVENT_SCHEMA["title"], EVENT_SCHEMA),
    STATUS_TOPIC: (STATUS_SCHEMA["title"], STATUS_SCHEMA),
}
