"""The zenoh side of one daemon: telemetry, status, events, liveliness, queryables.

Runs inside the sidecar process (never in the loop's process). Payloads are
JSON (encoding ``application/json``):

* ``rtctrl/<name>/telemetry``: one cycle record, exactly the MCAP message
  (:func:`rtctrl.recording.codec.encode_cycle`), every ``decimation``-th record;
* ``rtctrl/<name>/status``: the sidecar's status dict (every ``status_period``);
* ``rtctrl/<name>/events``: ``{"t", "kind", "text", "data"}``;
* ``rtctrl/<name>/alive``: a liveliness token, gone when the daemon stops or dies;
* ``rtctrl/<name>/stats`` and ``rtctrl/<name>/config``: queryables answering
  the run's deadline statistics + counters, and the resolved config + run info.
"""
from __future__ import annotations

import json
from typing import Any, Callable

import zenoh

from rtctrl.recording.codec import json_safe
from rtctrl.telemetry.session import Keys

_JSON = zenoh.Encoding.APPLICATION_JSON


def dumps(obj: Any) -> bytes:
    """Compact JSON bytes (numpy arrays as lists); NaN/inf are not valid JSON, so they become null."""
    return json.dumps(json_safe(obj), separators=(",", ":"), allow_nan=False).encode()


class Publisher:
    """Declares the keys of robot ``name`` on ``session`` and publishes to them.

    ``stats()`` is called to answer a stats query; ``config`` is the fixed
    answer of a config query. Not RT-safe (JSON, network); sidecar only.
    """

    def __init__(self, session: zenoh.Session, name: str, *, stats: Callable[[], dict],
                 config: dict) -> None:
        self.keys = Keys(name)
        self._stats = stats
        self._config = dumps(config)
        self._telemetry = session.declare_publisher(self.keys.telemetry, encoding=_JSON)
        self._status = session.declare_publisher(self.keys.status, encoding=_JSON)
        # Events are rare and matter: never drop them for congestion.
        self._events = session.declare_publisher(self.keys.events, encoding=_JSON,
                                                 congestion_control=zenoh.CongestionControl.BLOCK)
        self._stats_q = session.declare_queryable(self.keys.stats)
        self._config_q = session.declare_queryable(self.keys.config)
        self._token = session.liveliness().declare_token(self.keys.alive)
        self.published = 0

    def telemetry(self, payload: bytes) -> None:
        """Publish one encoded cycle record."""
        self._telemetry.put(payload)
        self.published += 1

    def status(self, status: dict) -> None:
        self._status.put(dumps(status))

    def event(self, t: float, kind: str, text: str, data: dict | None) -> None:
        self._events.put(dumps({"t": t, "kind": kind, "text": text, "data": data}))

    def events_matched(self) -> bool:
        """Whether a subscriber of the events key is connected now (a restarted daemon's first event waits
        for one, within a bound: subscribers reconnect to a new process after a while)."""
        status: Any = self._events.matching_status   # a MatchingStatus (the stub says bool)
        return bool(status.matching)

    def serve(self) -> int:
        """Answer the stats / config queries that arrived; returns how many."""
        n = 0
        for queryable, key, payload in ((self._stats_q, self.keys.stats, None),
                                        (self._config_q, self.keys.config, self._config)):
            while (query := queryable.try_recv()) is not None:
                body = payload if payload is not None else dumps(self._stats())
                query.reply(key, body, encoding=_JSON)
                query.drop()
                n += 1
        return n

    def close(self) -> None:
        """Withdraw the liveliness token first (subscribers see the daemon go), then the rest."""
        self._token.undeclare()
        for entity in (self._stats_q, self._config_q, self._telemetry, self._status, self._events):
            entity.undeclare()
