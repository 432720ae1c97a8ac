"""Follow one or more daemons over zenoh: the model behind ``rtctrl monitor``.

:class:`Monitor` subscribes to ``rtctrl/<name>/{telemetry,status,events}``
and to the liveliness tokens ``rtctrl/<name>/alive`` (``name`` may be ``*``:
every robot) and keeps, per robot, the last status, the recent telemetry
records and events. :meth:`Monitor.snapshot` gives a JSON-ready view;
:func:`render` turns it into the terminal text. Zenoh calls the callbacks on
its own threads, hence the lock.
"""
from __future__ import annotations

import json
import threading
import time
from collections import deque
from typing import Any, Mapping

import numpy as np
import zenoh

from rtctrl.loop.stats import deadline_stats
from rtctrl.recording.codec import records_from_json
from rtctrl.telemetry.session import Keys, robot_name

#: Recent telemetry messages kept per robot (the "recent" statistics use them).
WINDOW = 2000


class _Robot:
    def __init__(self) -> None:
        self.alive = False
        self.status: dict | None = None
        self.telemetry: deque[dict] = deque(maxlen=WINDOW)
        self.arrivals: deque[float] = deque(maxlen=WINDOW)
        self.events: deque[dict] = deque(maxlen=20)
        self.messages = 0


class Monitor:
    """Subscribes on ``session`` to robot ``name`` (``*`` = all). Close with :meth:`close`."""

    def __init__(self, session: zenoh.Session, name: str = "*") -> None:
        keys = Keys(name)
        self._lock = threading.Lock()
        self._robots: dict[str, _Robot] = {}
        self._subs = [
            session.declare_subscriber(keys.telemetry, self._on_telemetry),
            session.declare_subscriber(keys.status, self._on_status),
            session.declare_subscriber(keys.events, self._on_event),
            session.liveliness().declare_subscriber(keys.alive, self._on_alive, history=True),
        ]

    def _robot(self, key: Any) -> _Robot:
        return self._robots.setdefault(robot_name(key), _Robot())

    def _on_telemetry(self, sample: zenoh.Sample) -> None:
        msg = json.loads(sample.payload.to_bytes())
        with self._lock:
            r = self._robot(sample.key_expr)
            r.telemetry.append(msg)
            r.arrivals.append(time.monotonic())
            r.messages += 1

    def _on_status(self, sample: zenoh.Sample) -> None:
        msg = json.loads(sample.payload.to_bytes())
        with self._lock:
            self._robot(sample.key_expr).status = msg

    def _on_event(self, sample: zenoh.Sample) -> None:
        msg = json.loads(sample.payload.to_bytes())
        with self._lock:
            self._robot(sample.key_expr).events.append(msg)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._robot(sample.key_expr).alive = sample.kind == zenoh.SampleKind.PUT

    def names(self) -> list[str]:
        with self._lock:
            return sorted(self._robots)

    def snapshot(self) -> dict[str, dict]:
        """Per robot: alive, messages, msg_rate (1/s, last second), status, recent (statistics of the
        received window: deadline stats, tracking error), last record values, events."""
        now = time.monotonic()
        with self._lock:
            copies = {n: (r.alive, r.messages, list(r.telemetry), [t for t in r.arrivals if now - t <= 1.0],
                          r.status, list(r.events)) for n, r in self._robots.items()}
        out = {}
        for name, (alive, messages, window, recent, status, events) in copies.items():
            view: dict[str, Any] = {"alive": alive, "messages": messages, "msg_rate": float(len(recent)),
                                    "status": status, "events": events[-5:]}
            if window:
                recs = records_from_json(window)
                err = np.hypot(*(recs["y"] - recs["r"]).T)
                view["recent"] = {"records": len(window), "deadline": deadline_stats(recs),
                                  "tracking_error_max": float(err.max()),
                                  "tracking_error_rms": float(np.sqrt(np.mean(err ** 2)))}
                last = window[-1]
                view["last"] = {k: last[k] for k in ("cycle", "u", "drive_state", "drive_status", "safety", "y", "r")}
            out[name] = view
        return out

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


def _state_names(states: list[int], names: Mapping[int, str]) -> str:
    return " ".join(names.get(s, str(s)) for s in states)


def _us(x: float | None) -> str:
    return "-" if x is None else f"{x * 1e6:.0f}us"


def render(snapshot: dict[str, dict], drive_states: Mapping[int, str] | None = None) -> str:
    """The terminal view of a :meth:`Monitor.snapshot` (one block per robot).

    ``drive_states``: record ``drive_state`` code -> name (``drivers.base.DriveState``);
    None or a code missing there: the number is shown.
    """
    names = drive_states or {}
    if not snapshot:
        return "waiting for a daemon (rtctrl/<name>/...) ..."
    lines = []
    for name, v in sorted(snapshot.items()):
        st = v.get("status") or {}
        d = st.get("deadline") or {}
        c = st.get("counters") or {}
        lines.append(f"{name:<12} {'ALIVE' if v['alive'] else 'GONE '}  state {st.get('state', '?'):<8} "
                     f"cycle {st.get('cycle', '-')}  rate {st.get('rate_hz', 0.0):7.1f} Hz  "
                     f"telemetry {v['msg_rate']:6.0f} msg/s")
        lines.append(f"  run     lateness p50 {_us(d.get('lateness_p50'))} p99 {_us(d.get('lateness_p99'))} "
                     f"p99.9 {_us(d.get('lateness_p999'))} max {_us(d.get('lateness_max'))}   misses "
                     f"{d.get('misses', '-')}/{d.get('cycles', '-')}  ring dropped {c.get('ring_dropped', '-')}")
        rec = v.get("recent")
        if rec:
            rd = rec["deadline"]
            lines.append(f"  recent  lateness p50 {_us(rd['lateness_p50'])} p99 {_us(rd['lateness_p99'])} "
                         f"max {_us(rd['lateness_max'])}   misses {rd['misses']}/{rd['cycles']}   tracking "
                         f"error rms {rec['tracking_error_rms'] * 1e3:.3f} mm max "
                         f"{rec['tracking_error_max'] * 1e3:.3f} mm")
        last = v.get("last")
        if last:
            torques = " ".join(f"{u:+7.3f}" for u in last["u"])
            lines.append(f"  torque  [{torques}] Nm   drives {_state_names(last['drive_state'], names)}   "
                         f"safety {st.get('safety', last['safety'])}")
        for ev in v["events"][-3:]:
            lines.append(f"  event   t={ev['t']:.3f} {ev['kind']}: {ev['text']}")
    return "\n".join(lines)
