"""The command plane ``rtctrl/<name>/cmd/<verb>`` (off by default: ``telemetry.commands``).

A client sends a zenoh query (``session.get``) on ``rtctrl/<name>/cmd/<verb>``
with an optional JSON object payload and gets exactly one reply:
``reply.ok`` when the loop carried the command out, ``reply.err`` otherwise;
both carry ``{"ok", "verb", "id", "text", "name"}``.

Two checks, in two places:

1. **Schema** (here, in the sidecar): the key names one known, allowed verb
   (``telemetry.command_verbs``), the payload is empty or a JSON object of
   at most :data:`MAX_PAYLOAD` bytes matching :data:`PAYLOAD_SCHEMA`. A bad
   command gets an error reply and never reaches the loop.
2. **State** (in the loop, authoritative): the runner polls the mailbox each
   cycle (``Sidecar.poll_command()``), asks :func:`rtctrl.command_rules.refusal` and answers with
   ``Sidecar.reply(cmd, ok, text)``. The rules (:data:`rtctrl.command_rules.STATE_RULES`):

   ================ ====================== ========================================
   verb             allowed when           effect (done by the loop)
   ================ ====================== ========================================
   enable           drives INACTIVE, no    ``drives.activate()``, the controller
                    safety trip pending    reset to the measured angles; holds the
                                           reference where the trajectory clock
                                           stopped
   disable          drives ACTIVE          ``drives.deactivate()`` (zero torque);
                                           the trajectory clock stops
   start_trajectory drives ACTIVE, the     the trajectory clock restarts from 0;
                    trajectory not         the reference runs to its end, then
                    running, the tool      holds there
                    within
                    ``START_TOLERANCE``
                    of its start (checked
                    by the loop)
   fault_reset      drives FAULT, or a     ``drives.fault_reset()`` when FAULT,
                    safety trip pending    the supervisor's trip cleared
   stop             any state              end the run: quick stop if ACTIVE, the
                                           daemon shuts down cleanly
   ================ ====================== ========================================

   (``START_TOLERANCE`` and the rules live in :mod:`rtctrl.command_rules`.) With the command
   plane on, the loop keeps running until ``stop`` or a signal: after the
   trajectory's end, with the drives disabled and after a safety trip.

Who may send commands at all is zenoh's access control (see
``config/zenoh-acl.json5``): a denied query never reaches the sidecar.
A command the loop has not taken within ``telemetry.command_timeout`` expires: the loop
drops it unexecuted, and :data:`REPLY_MARGIN` later (time for the answer of a command
taken just before expiry to come back) the client gets a "timeout" error reply; at most
:data:`MAILBOX` commands wait at once (more: "busy").
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import Callable

import jsonschema
import zenoh

from rtctrl.command_rules import VERBS
from rtctrl.errors import CommandError
from rtctrl.telemetry.publisher import dumps
from rtctrl.telemetry.ring import Channel
from rtctrl.telemetry.session import Keys
from rtctrl.telemetry.settings import TelemetryConfig

#: Largest payload accepted (bytes); bigger ones are rejected unparsed.
MAX_PAYLOAD = 1024
#: Commands waiting for the loop's answer at most (mailbox ring capacity).
MAILBOX = 16
#: s after a command expired before its "timeout" reply (the loop takes and answers a command in
#: the same cycle; this covers a late answer to one taken just before it expired).
REPLY_MARGIN = 1.0

#: The payload: optional, a JSON object; ``client`` names the sender (logged
#: in the event), ``reason`` says why (logged), nothing else is allowed.
PAYLOAD_SCHEMA = {
    "type": "object",
    "properties": {
        "client": {"type": "string", "minLength": 1, "maxLength": 64},
        "reason": {"type": "string", "maxLength": 200},
    },
    "additionalProperties": False,
}
_VALIDATOR = jsonschema.Draft202012Validator(PAYLOAD_SCHEMA)


@dataclass(frozen=True, slots=True)
class Command:
    """One validated command waiting in the mailbox: ``id`` (> 0) and ``verb`` (one of VERBS)."""

    id: int
    verb: str


def validate(key: str, payload: bytes, name: str, allowed: tuple[str, ...]) -> str:
    """Check one command query: returns its verb or raises :class:`rtctrl.errors.CommandError`
    (``str()`` is the error reply's text)."""
    prefix = Keys(name).cmd("")
    if not key.startswith(prefix):
        raise CommandError(f"key {key!r} is not under {prefix}")
    verb = key[len(prefix):]
    if verb not in VERBS:
        raise CommandError(f"unknown verb {verb!r} (verbs: {', '.join(VERBS)})")
    if verb not in allowed:
        raise CommandError(f"verb {verb!r} is not allowed by telemetry.command_verbs")
    if len(payload) > MAX_PAYLOAD:
        raise CommandError(f"payload too large: {len(payload)} bytes > {MAX_PAYLOAD}")
    if payload.strip():
        try:
            body = json.loads(payload)
        except (UnicodeDecodeError, ValueError) as exc:
            raise CommandError(f"payload is not JSON: {exc}") from None
        errors = sorted(_VALIDATOR.iter_errors(body), key=lambda e: list(e.path))
        if errors:
            where = "/".join(map(str, errors[0].path)) or "payload"
            raise CommandError(f"{where}: {errors[0].message}")
    return verb


@dataclass
class _Pending:
    query: zenoh.Query
    verb: str
    deadline: float


class CommandPlane:
    """Sidecar side: receives command queries, validates, forwards, replies.

    ``on_event(kind, text, data)`` is told about every accepted / refused
    command (the sidecar records and publishes it). Not RT-safe; sidecar only.
    """

    def __init__(self, session: zenoh.Session, tcfg: TelemetryConfig, channel: Channel,
                 on_event: Callable[[str, str, dict], None]) -> None:
        self._name = tcfg.name
        self._allowed = tcfg.command_verbs
        self._timeout = tcfg.command_timeout
        self._chan = channel
        self._on_event = on_event
        self._queryable = session.declare_queryable(Keys(tcfg.name).cmd("**"))
        self._pending: dict[int, _Pending] = {}
        self._next_id = 1
        self.accepted = 0
        self.rejected = 0

    def poll(self) -> None:
        """Handle new queries, the loop's replies and timeouts."""
        while (query := self._queryable.try_recv()) is not None:
            self._receive(query)
        while (rep := self._chan.replies.pop()) is not None:
            pending = self._pending.pop(int(rep["id"]), None)
            if pending is not None:  # else: answered after its timeout
                self._answer(pending.query, pending.verb, int(rep["id"]), bool(rep["ok"]),
                             rep["text"].decode(errors="replace"))
        now = time.monotonic() - REPLY_MARGIN
        for cid in [c for c, p in self._pending.items() if p.deadline < now]:
            p = self._pending.pop(cid)
            self._answer(p.query, p.verb, cid, False,
                         f"timeout: the loop did not take the command within {self._timeout:g} s (not carried out)")

    def close(self) -> None:
        """Answer what still waits (the loop is gone) and withdraw the queryable."""
        for cid, p in list(self._pending.items()):
            self._answer(p.query, p.verb, cid, False, "the daemon is stopping")
        self._pending.clear()
        self._queryable.undeclare()

    def _receive(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            verb = validate(key, payload, self._name, self._allowed)
        except CommandError as exc:
            self._answer(query, None, None, False, str(exc))
            return
        cid = self._next_id
        self._next_id = cid % 0xFFFFFFFF + 1
        expires = time.monotonic() + self._timeout
        if not self._chan.commands.push((cid, VERBS.index(verb), expires)):
            self._answer(query, verb, cid, False, f"busy: {MAILBOX} commands already wait for the loop")
            return
        self._pending[cid] = _Pending(query, verb, expires)

    def _answer(self, query: zenoh.Query, verb: str | None, cid: int | None, ok: bool, text: str) -> None:
        body = dumps({"ok": ok, "verb": verb, "id": cid, "text": text, "name": self._name})
        if ok:
            query.reply(Keys(self._name).cmd(verb), body, encoding=zenoh.Encoding.APPLICATION_JSON)
            self.accepted += 1
        else:
            query.reply_err(body, encoding=zenoh.Encoding.APPLICATION_JSON)
            self.rejected += 1
        query.drop()
        self._on_event("command", f"{verb or '?'} {'done' if ok else 'refused'}: {text}",
                       {"verb": verb, "id": cid, "ok": ok})
