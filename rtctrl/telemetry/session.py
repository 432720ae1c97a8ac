"""Zenoh sessions and the key space ``rtctrl/<name>/...``.

The daemon's session comes from the ``telemetry`` config section (default:
peer mode, listening on ``tcp/127.0.0.1:7447`` only, multicast and gossip
scouting off) or, when ``telemetry.zenoh_config`` names a file, from that
zenoh JSON5 file as it is (e.g. ``config/zenoh-acl.json5`` with access control).
Subscribers (``rtctrl monitor``, the example subscriber, tests) open a
session that listens nowhere and connects to the daemon's endpoints.
"""
from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Sequence

import zenoh

from rtctrl.errors import TelemetryError
from rtctrl.telemetry.settings import TelemetryConfig


class Keys:
    """The key expressions of one robot ``name`` (``"*"`` = every robot)."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.prefix = p = f"rtctrl/{name}"
        self.telemetry, self.status, self.events = f"{p}/telemetry", f"{p}/status", f"{p}/events"
        self.alive, self.stats, self.config = f"{p}/alive", f"{p}/stats", f"{p}/config"

    def cmd(self, verb: str) -> str:
        """``rtctrl/<name>/cmd/<verb>`` (``verb`` may be ``**`` for the queryable)."""
        return f"{self.prefix}/cmd/{verb}"


def robot_name(key: str) -> str:
    """The ``<name>`` chunk of a key ``rtctrl/<name>/...``."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != "rtctrl":
        raise TelemetryError(f"not an rtctrl key: {key!r}")
    return parts[1]


def _base(mode: str, listen: Sequence[str], connect: Sequence[str], multicast: bool,
          gossip: bool) -> zenoh.Config:
    zc = zenoh.Config()
    zc.insert_json5("mode", json.dumps(mode))
    zc.insert_json5("listen/endpoints", json.dumps(list(listen)))
    zc.insert_json5("connect/endpoints", json.dumps(list(connect)))
    zc.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    zc.insert_json5("scouting/gossip/enabled", json.dumps(bool(gossip)))
    return zc


#: paths inside a zenoh config file that we resolve against the file's folder (zenoh itself
#: takes them relative to the working directory, which a daemon started by systemd does not choose)
_ZENOH_FILE_PATHS = ("transport/auth/usrpwd/dictionary_file",)


def _from_file(path: str | Path, key: str) -> zenoh.Config:
    p = Path(path)
    if not p.is_file():
        raise TelemetryError(f"{key}: zenoh config file not found: {p}")
    try:
        conf = zenoh.Config.from_file(str(p))
        for inner in _ZENOH_FILE_PATHS:
            value = json.loads(conf.get_json(inner))
            if isinstance(value, str) and value and not Path(value).expanduser().is_absolute():
                conf.insert_json5(inner, json.dumps(str(p.parent / value)))
        return conf
    except Exception as exc:  # zenoh raises its own ZError with the parser's message
        raise TelemetryError(f"{key}: invalid zenoh config {p}: {exc}") from None


def daemon_config(tcfg: TelemetryConfig) -> zenoh.Config:
    """The daemon's zenoh config: the file ``tcfg.zenoh_config`` or one built from the section."""
    if tcfg.zenoh_config is not None:
        return _from_file(tcfg.zenoh_config, "telemetry.zenoh_config")
    return _base(tcfg.mode, tcfg.listen, tcfg.connect, tcfg.multicast_scouting, tcfg.gossip_scouting)


def daemon_key(tcfg: TelemetryConfig) -> str:
    """The config key a failure to open the daemon's session is about: its zenoh file, else its endpoints."""
    return "telemetry.zenoh_config" if tcfg.zenoh_config is not None else "telemetry.listen"


def open_daemon_session(tcfg: TelemetryConfig) -> zenoh.Session:
    """The daemon's session (:func:`daemon_config`); errors name ``telemetry.listen`` / ``telemetry.zenoh_config``."""
    return open_session(daemon_config(tcfg), key=daemon_key(tcfg))


def check_name_free(session: zenoh.Session, name: str, timeout: float = 1.0) -> None:
    """Raise :class:`TelemetryError` (naming ``telemetry.name``) when a live daemon on the zenoh network
    this session joined already holds the liveliness token ``rtctrl/<name>/alive``."""
    key = Keys(name).alive
    try:
        holders = [str(r.ok.key_expr) for r in session.liveliness().get(key, timeout=timeout) if r.ok is not None]
    except Exception as exc:  # noqa: BLE001 - zenoh.ZError
        raise TelemetryError(f"telemetry.name: cannot ask the zenoh network whether {name!r} is free: "
                             f"{_reason(str(exc))}") from None
    if holders:
        raise TelemetryError(f"telemetry.name: robot name {name!r} is already held by a live daemon on this zenoh "
                             f"network (liveliness token {key}): give each daemon its own telemetry.name")


def _reachable(endpoint: str) -> str:
    """A listen endpoint as a connect endpoint: a wildcard address becomes loopback."""
    return endpoint.replace("/0.0.0.0:", "/127.0.0.1:").replace("/[::]:", "/[::1]:")


def client_config(tcfg: TelemetryConfig, *, connect: Sequence[str] = (), zenoh_config: str | None = None,
                  mode: str = "peer") -> zenoh.Config:
    """A subscriber's zenoh config.

    ``zenoh_config`` (a JSON5 file, e.g. with the user/password an ACL asks
    for) wins; otherwise: ``mode`` (peer or client), listen nowhere, scouting
    off, connect to ``connect`` or else to the daemon's own listen endpoints
    from ``tcfg`` (wildcard addresses mapped to loopback).
    """
    if zenoh_config is not None:
        return _from_file(zenoh_config, "--zenoh-config")
    endpoints = list(connect) or [_reachable(ep) for ep in tcfg.listen] or list(tcfg.connect)
    if not endpoints:
        raise TelemetryError("no endpoint to connect to: give --connect or set telemetry.listen")
    return _base(mode, (), endpoints, False, False)


def _reason(message: str) -> str:
    """A zenoh error message without its source locations (``... at /root/.cargo/...rs:61.``)."""
    text = re.sub(r"\s+at /\S+?\.rs:\d+\.?", "", message)
    return " ".join(text.split())


def describe_open_error(message: str, key: str) -> str:
    """One line naming ``key`` for a failed ``zenoh.open`` (``message``: zenoh's error text)."""
    reason = _reason(message)
    endpoint = re.search(r"bound to (\S+?):? \[", reason)
    where = endpoint.group(1) if endpoint else "a listen endpoint"
    if "Address already in use" in reason:
        return (f"{key}: {where} is already in use (another daemon or program listens there; "
                f"give this daemon a free port): {reason}")
    if "listener" in reason.lower():
        return f"{key}: cannot listen on {where}: {reason}"
    return f"{key}: cannot open the zenoh session: {reason}"


def open_session(zc: zenoh.Config, key: str = "telemetry") -> zenoh.Session:
    """Open a zenoh session; a failure (port in use, bad endpoint) -> :class:`TelemetryError` whose one
    line names ``key``, the config key (or option) the session came from."""
    try:
        return zenoh.open(zc)
    except Exception as exc:  # zenoh.ZError carries the reason (e.g. address in use)
        raise TelemetryError(describe_open_error(str(exc), key)) from None
