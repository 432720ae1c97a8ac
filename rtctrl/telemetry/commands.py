"""The command plane ``rtctrl/<name>/cmd/<verb>`` (off by default: ``telemetry.commands``).

A client sends a zenoh query (``session.get``) on ``rtctrl/<name>/cmd/<verb>``
with a JSON object payload and gets exactly one reply: ``reply.ok`` when the
loop carried the command out, ``reply.err`` otherwise; both carry
``{"ok", "verb", "id", "text", "name"}``.

**The payload** (at most :data:`MAX_PAYLOAD` bytes, UTF-8 JSON, one object,
nested at most :data:`MAX_DEPTH` deep, no key twice; :data:`PAYLOAD_SCHEMA`)::

    {"nonce": "3f0c9a4e-8a51-4a1e-9d3e-2b7c1d0e5f6a"}          # a new one for every command, or
    {"client": "hmi-7", "seq": 1718000000123456789}             # seq increasing per client
    ... optionally "reason": "one line" (logged in the event)

Every command carries a ``nonce`` (8..64 characters of ``A-Z a-z 0-9 . _ : -``,
e.g. ``str(uuid.uuid4())``) or a ``client`` name with a ``seq`` integer
(0 .. 2**63-1) larger than that client's previous one (``time.time_ns()`` is
a good choice: it keeps increasing when the client restarts). A command
reusing a nonce seen in the last :data:`NONCE_WINDOW` s (the last
:data:`NONCE_MAX` nonces at most), or whose ``seq`` is not above its client's
last (the last :data:`CLIENTS_MAX` clients are remembered for the whole run,
also across a sidecar restart), is refused as replayed / stale. Each attempt,
including a retry after "busy", needs a new nonce or a higher seq.

Two checks, in two places:

1. **Schema** (here, in the sidecar): the key names one known, allowed verb
   (``telemetry.command_verbs``); the payload's size and bracket depth are
   checked on the raw bytes *before* it is parsed (a ``[`` x 1024 payload is
   refused unparsed), then its encoding, JSON, schema and replay fields. A
   bad command gets an error reply and never reaches the loop. Whatever goes
   wrong while handling one query is answered as an error reply to that query;
   it never ends the sidecar.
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

**Mailbox and replies.** At most :data:`MAILBOX` commands other than ``stop``
wait for the loop at once (more: "busy"). ``stop`` has :data:`STOP_SLOTS`
slots of its own, polled by the loop before the others, and is never "busy":
a ``stop`` arriving while another one waits joins it and gets the same answer.
The loop answers every command it takes out of the mailbox exactly once (a
taken command with its result; an expired one "expired"), and the reply ring
has a slot for every command that can be in flight (:data:`REPLY_SLOTS`), so
no answer is ever lost; the command plane counts what is in flight from the
rings' own counters. A command the loop has not taken within
``telemetry.command_timeout`` expires: the loop never carries it out, and
:data:`REPLY_MARGIN` later the client gets a "timeout" error reply. A command
the loop has taken is never answered "timeout": the plane waits for its result
(the loop marks what it takes in the control word ``taken``).
A command in flight when its sidecar dies gets no reply at all (the zenoh
query ends empty); the loop drops such a dead sidecar's commands as stale,
except ``stop``.

Who may send commands at all is zenoh's access control (see
``config/zenoh-acl.json5``): a denied query never reaches the sidecar.
"""
from __future__ import annotations

import json
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple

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
#: Deepest bracket nesting accepted (the payload is one flat object: depth 1); checked on the raw bytes.
MAX_DEPTH = 4
#: Commands other than ``stop`` waiting for the loop's answer at most (mailbox ring capacity).
MAILBOX = 16
#: Slots of the ``stop`` ring (polled first by the loop; ``stop`` is never "busy").
STOP_SLOTS = 4
#: Reply ring capacity: one slot for every command that can be in flight.
REPLY_SLOTS = MAILBOX + STOP_SLOTS
#: s after a command expired before its "timeout" reply (the loop takes and answers a command in
#: the same cycle; this covers a late answer to one taken just before it expired).
REPLY_MARGIN = 1.0
#: s a nonce is remembered; at most NONCE_MAX of them (the oldest go first).
NONCE_WINDOW = 600.0
NONCE_MAX = 4096
#: clients whose last seq is remembered (the least recently seen go first).
CLIENTS_MAX = 1024
#: queries handled per poll of the plane (a flood cannot starve the recording).
QUERIES_PER_POLL = 64
_SEQ_MAX = 2**63 - 1

#: The payload: a JSON object with replay protection (``nonce``, or ``client`` + ``seq``, see the
#: module docstring); ``client`` names the sender (logged), ``reason`` says why (logged).
PAYLOAD_SCHEMA = {
    "type": "object",
    "properties": {
        "client": {"type": "string", "minLength": 1, "maxLength": 64},
        "reason": {"type": "string", "maxLength": 200},
        "seq": {"type": "integer", "minimum": 0, "maximum": _SEQ_MAX},
        "nonce": {"type": "string", "minLength": 8, "maxLength": 64, "pattern": "^[A-Za-z0-9._:-]+$"},
    },
    "additionalProperties": False,
}
_VALIDATOR = jsonschema.Draft202012Validator(PAYLOAD_SCHEMA)
_NEEDS = ('replay protection: the payload needs a "nonce" (new for every command, e.g. a uuid4) or a '
          '"client" and a "seq" increasing per client (e.g. time.time_ns())')
_OPEN, _CLOSE, _QUOTE, _ESC = frozenset(b"[{"), frozenset(b"]}"), ord('"'), ord("\\")


@dataclass(frozen=True, slots=True)
class Command:
    """One validated command waiting in the mailbox: ``id`` (> 0) and ``verb`` (one of VERBS)."""

    id: int
    verb: str


class Request(NamedTuple):
    """A command query that passed the schema check: its ``verb`` and payload ``body``."""

    verb: str
    body: dict[str, Any]


def nesting_depth(raw: bytes, limit: int = MAX_DEPTH) -> int:
    """Deepest ``[``/``{`` nesting of JSON bytes, brackets inside strings not counted; stops counting
    at ``limit + 1`` (a linear scan, no parsing, no recursion)."""
    depth = deepest = 0
    in_string = escaped = False
    for b in raw:
        if in_string:
            if escaped:
                escaped = False
            elif b == _ESC:
                escaped = True
            elif b == _QUOTE:
                in_string = False
        elif b == _QUOTE:
            in_string = True
        elif b in _OPEN:
            depth += 1
            if depth > deepest:
                deepest = depth
                if deepest > limit:
                    return deepest
        elif b in _CLOSE:
            depth -= 1
    return deepest


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise CommandError(f"payload: key {k!r} given twice")
        out[k] = v
    return out


def _no_constant(name: str) -> Any:
    raise CommandError(f"payload: {name} is not JSON")


def parse_payload(payload: bytes) -> dict[str, Any]:
    """The checked payload object; raises :class:`CommandError` (size and depth are checked on the raw
    bytes before parsing)."""
    if len(payload) > MAX_PAYLOAD:
        raise CommandError(f"payload too large: {len(payload)} bytes > {MAX_PAYLOAD}")
    if not payload.strip():
        raise CommandError(f"empty payload: {_NEEDS}")
    depth = nesting_depth(payload)
    if depth > MAX_DEPTH:
        raise CommandError(f"payload nested too deeply (more than {MAX_DEPTH} levels of brackets)")
    try:
        text = payload.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise CommandError(f"payload is not UTF-8: {exc.reason} at byte {exc.start}") from None
    try:
        body = json.loads(text, object_pairs_hook=_no_duplicates, parse_constant=_no_constant)
    except CommandError:
        raise
    except ValueError as exc:
        raise CommandError(f"payload is not JSON: {exc}") from None
    errors = sorted(_VALIDATOR.iter_errors(body), key=lambda e: list(e.path))
    if errors:
        where = "/".join(map(str, errors[0].path)) or "payload"
        raise CommandError(f"{where}: {_short(errors[0].message)}")
    if "seq" in body and (not isinstance(body["seq"], int) or isinstance(body["seq"], bool)):
        raise CommandError(f"seq: must be an integer written without a fraction or exponent, got {body['seq']!r}")
    if "seq" in body and "client" not in body:
        raise CommandError('seq needs a "client" (the seq increases per client)')
    if "nonce" not in body and "seq" not in body:
        raise CommandError(_NEEDS)
    return body


def _short(text: str, n: int = 160) -> str:
    return text if len(text) <= n else text[: n - 3] + "..."


def validate(key: str, payload: bytes, name: str, allowed: tuple[str, ...]) -> Request:
    """Check one command query (key and payload, not the replay state): its :class:`Request`, or
    :class:`rtctrl.errors.CommandError` (``str()`` is the error reply's text)."""
    return Request(command_verb(key, name, allowed), parse_payload(payload))


def command_verb(key: str, name: str, allowed: tuple[str, ...]) -> str:
    """The verb of a command key ``rtctrl/<name>/cmd/<verb>``, or :class:`CommandError`."""
    prefix = Keys(name).cmd("")
    if not key.startswith(prefix):
        raise CommandError(f"key {_short(key)!r} is not under {prefix}")
    verb = key[len(prefix):]
    if verb not in VERBS:
        raise CommandError(f"unknown verb {_short(verb, 64)!r} (verbs: {', '.join(VERBS)})")
    if verb not in allowed:
        raise CommandError(f"verb {verb!r} is not allowed by telemetry.command_verbs")
    return verb


#: One remembered replay fact: ("nonce", nonce, monotonic time) or ("seq", client, seq).
ReplayEntry = tuple[str, str, float]


class ReplayGuard:
    """Refuses replayed nonces and non-increasing sequence numbers (bounded memory, see the module
    docstring). :meth:`entries` / :meth:`remember` carry the state over to a restarted sidecar."""

    def __init__(self, entries: list[ReplayEntry] | tuple[ReplayEntry, ...] = ()) -> None:
        self._nonces: OrderedDict[str, float] = OrderedDict()
        self._seqs: OrderedDict[str, int] = OrderedDict()
        for entry in entries:
            self.remember(entry)

    def admit(self, body: dict[str, Any], now: float | None = None) -> list[ReplayEntry]:
        """Check ``body``'s nonce / seq and remember them; the remembered entries. Raises
        :class:`CommandError` for a replayed or stale command (nothing is remembered then)."""
        now = time.monotonic() if now is None else now
        self._expire(now)
        entries: list[ReplayEntry] = []
        nonce = body.get("nonce")
        if nonce is not None:
            if nonce in self._nonces:
                raise CommandError(f"replayed: nonce {nonce!r} was used before (every command needs a new one)")
            entries.append(("nonce", nonce, now))
        if "seq" in body:
            client, seq = body["client"], body["seq"]
            last = self._seqs.get(client)
            if last is not None and seq <= last:
                raise CommandError(f"stale: seq {seq} of client {client!r} is not above its last {last} "
                                   "(replayed or out of order)")
            entries.append(("seq", client, seq))
        for entry in entries:
            self.remember(entry)
        return entries

    def remember(self, entry: ReplayEntry) -> None:
        kind, key, value = entry
        if kind == "nonce":
            self._nonces[key] = float(value)
            self._nonces.move_to_end(key)
            while len(self._nonces) > NONCE_MAX:
                self._nonces.popitem(last=False)
        else:
            self._seqs[key] = max(int(value), self._seqs.get(key, -1))
            self._seqs.move_to_end(key)
            while len(self._seqs) > CLIENTS_MAX:
                self._seqs.popitem(last=False)

    def entries(self, now: float | None = None) -> list[ReplayEntry]:
        """Everything remembered (for a restarted sidecar)."""
        self._expire(time.monotonic() if now is None else now)
        return ([("nonce", k, t) for k, t in self._nonces.items()]
                + [("seq", c, s) for c, s in self._seqs.items()])

    def _expire(self, now: float) -> None:
        nonces = self._nonces
        while nonces and next(iter(nonces.values())) < now - NONCE_WINDOW:
            nonces.popitem(last=False)


@dataclass
class _Flight:
    """A command in the mailbox (or being carried out): the queries its one answer goes to, each with
    the time after which it is answered "timeout" (unless the loop has taken the command)."""

    verb: str
    expires: float
    queries: list[tuple[zenoh.Query, float]] = field(default_factory=list)


class CommandPlane:
    """Sidecar side: receives command queries, validates, forwards, replies.

    ``on_event(kind, text, data)`` is told about every accepted / refused
    command (the sidecar records and publishes it); ``replay`` is the replay
    state to start from (a restarted sidecar's), ``on_admit(entries)`` is told
    what it remembers (so that the next sidecar can start from it). Not
    RT-safe; sidecar only.
    """

    def __init__(self, session: zenoh.Session, tcfg: TelemetryConfig, channel: Channel,
                 on_event: Callable[[str, str, dict], None], *, replay: ReplayGuard | None = None,
                 on_admit: Callable[[list[ReplayEntry]], None] | None = None) -> None:
        self._name = tcfg.name
        self._allowed = tcfg.command_verbs
        self._timeout = tcfg.command_timeout
        self._chan = channel
        self._on_event = on_event
        self._on_admit = on_admit
        self._replay = replay if replay is not None else ReplayGuard()
        self._flights: dict[int, _Flight] = {}
        # ids continue over sidecar restarts; the loop drops commands below valid_from (a dead sidecar's)
        self._next_id = max(1, channel.get("next_id"))
        channel.set("next_id", self._next_id)
        channel.set("valid_from", self._next_id)
        self._queryable = session.declare_queryable(Keys(tcfg.name).cmd("**"))
        self.accepted = 0
        self.rejected = 0
        self.errors = 0         # queries whose handling raised unexpectedly (answered all the same)

    # -------------------------------------------------------------- the rings' own accounting
    def in_flight(self) -> int:
        """Reply slots taken or promised: commands pushed whose reply this side has not read yet (in the
        mailbox, being carried out, or answered in the reply ring). Every command pushed is answered
        exactly once by the loop, so while this stays <= the reply ring's capacity no reply can ever
        find the ring full. From the rings' own counters (a dead sidecar's commands included)."""
        c = self._chan
        return c.commands.written + c.stops.written - c.replies.read - c.replies.dropped

    def poll(self) -> None:
        """Handle new queries (at most :data:`QUERIES_PER_POLL`), the loop's replies and timeouts."""
        for _ in range(QUERIES_PER_POLL):
            query = self._queryable.try_recv()
            if query is None:
                break
            self._receive(query)
        self._collect()

    def close(self) -> None:
        """Answer what still waits (the loop is gone) and withdraw the queryable."""
        self._collect()
        ended = bool(self._chan.get("closed"))
        taken = self._chan.get("taken")
        for cid, fl in list(self._flights.items()):
            for query, _ in fl.queries:
                if fl.verb == "stop" and ended:
                    self._answer(query, fl.verb, cid, True, "the run has ended")
                elif cid == taken:
                    self._answer(query, fl.verb, cid, False, "the loop ended while carrying it out (outcome unknown)")
                else:
                    self._answer(query, fl.verb, cid, False, "the daemon is stopping: not carried out")
        self._flights.clear()
        try:
            self._queryable.undeclare()
        except Exception:  # noqa: BLE001 - a broken session: nothing left to withdraw
            pass

    # -------------------------------------------------------------- internals
    def _collect(self) -> None:
        # `taken` is read BEFORE the replies are drained: a command the loop took before that read has
        # its reply in the ring by now or is `taken` itself (the loop stores its reply before it stores
        # the next `taken`), so nothing carried out is ever answered "timeout".
        taken = self._chan.get("taken")
        replies = self._chan.replies
        while (rep := replies.pop()) is not None:
            fl = self._flights.pop(int(rep["id"]), None)
            if fl is None:          # a dead sidecar's command, or an expired one nobody waits for
                continue
            text = rep["text"].decode(errors="replace")
            for query, _ in fl.queries:
                self._answer(query, fl.verb, int(rep["id"]), bool(rep["ok"]), text)
        now = time.monotonic()
        for cid, fl in self._flights.items():
            if cid == taken or not fl.queries:
                continue
            late = [q for q in fl.queries if q[1] < now]
            if late:
                fl.queries = [q for q in fl.queries if q[1] >= now]
                for query, _ in late:
                    self._answer(query, fl.verb, cid, False, f"timeout: the loop did not take the command within "
                                 f"{self._timeout:g} s (not carried out)")

    def _receive(self, query: zenoh.Query) -> None:
        """One query: always exactly one answer, whatever happens."""
        verb: str | None = None
        try:
            key = str(query.key_expr)
            payload = query.payload.to_bytes() if query.payload is not None else b""
            verb = command_verb(key, self._name, self._allowed)
            entries = self._replay.admit(parse_payload(payload))
            if self._on_admit is not None:
                self._on_admit(entries)
            self._forward(query, verb)
        except CommandError as exc:
            self._answer(query, verb, None, False, str(exc))
        except Exception as exc:  # noqa: BLE001 - hostile input must never end the sidecar
            self.errors += 1
            self._answer(query, verb, None, False, _short(f"internal error: {type(exc).__name__}: {exc}", 200))

    def _issue(self) -> int:
        cid = self._next_id
        self._next_id = cid + 1
        self._chan.set("next_id", self._next_id)
        return cid

    def _forward(self, query: zenoh.Query, verb: str) -> None:
        now = time.monotonic()
        expires = now + self._timeout
        answer_by = expires + REPLY_MARGIN
        if verb == "stop":
            stops = [fl for fl in self._flights.values() if fl.verb == "stop"]
            live = [fl for fl in stops if fl.expires - now >= self._timeout / 2]
            if live:                                   # a stop waits already: share its answer
                live[-1].queries.append((query, live[-1].expires + REPLY_MARGIN))
                return
            if self.in_flight() < REPLY_SLOTS:
                cid = self._issue()
                if self._chan.stops.push((cid, VERBS.index(verb), expires)):
                    self._flights[cid] = _Flight(verb, expires, [(query, answer_by)])
                    return
            if stops:                                  # the loop has taken nothing for long: wait with the newest
                newest = max(stops, key=lambda fl: fl.expires)
                newest.queries.append((query, newest.expires + REPLY_MARGIN))
                return
            self._answer(query, verb, None, False, "the loop takes no commands (stalled): stop not queued")
            return
        if self.in_flight() >= MAILBOX:
            self._answer(query, verb, None, False, f"busy: {MAILBOX} commands already wait for the loop")
            return
        cid = self._issue()
        if not self._chan.commands.push((cid, VERBS.index(verb), expires)):
            self._answer(query, verb, cid, False, f"busy: {MAILBOX} commands already wait for the loop")
            return
        self._flights[cid] = _Flight(verb, expires, [(query, answer_by)])

    def _answer(self, query: zenoh.Query, verb: str | None, cid: int | None, ok: bool, text: str) -> None:
        body = dumps({"ok": ok, "verb": verb, "id": cid, "text": text, "name": self._name})
        if ok:
            self.accepted += 1
        else:
            self.rejected += 1
        try:
            if ok:
                query.reply(Keys(self._name).cmd(str(verb)), body, encoding=zenoh.Encoding.APPLICATION_JSON)
            else:
                query.reply_err(body, encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception:  # noqa: BLE001 - the client is gone (query timed out): nothing to tell
            pass
        finally:
            try:
                query.drop()
            except Exception:  # noqa: BLE001
                pass
        self._on_event("command", f"{verb or '?'} {'done' if ok else 'refused'}: {text}",
                       {"verb": verb, "id": cid, "ok": ok})
