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


def _from_file(path: str | Path, key: str) -> zenoh.Config:
    p = Path(path)
    if not p.is_file():
        raise TelemetryError(f"{key}: zenoh config file not found: {p}")
    try:
        return zenoh.Config.from_file(str(p))
    except Exception as exc:  # zenoh raises its own ZError with the parser's message
        raise TelemetryError(f"{key}: invalid zenoh config {p}: {exc}") from None


def daemon_config(tcfg: TelemetryConfig) -> zenoh.Config:
    """The daemon's zenoh config: the file ``tcfg.zenoh_config`` or one built from the section."""
    if tcfg.zenoh_config is not None:
        return _from_file(tcfg.zenoh_config, "telemetry.zenoh_config")
    return _base(tcfg.mode, tcfg.listen, tcfg.connect, tcfg.multicast_scouting, tcfg.gossip_scouting)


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


def open_session(zc: zenoh.Config) -> zenoh.Session:
    """Open a zenoh session; a failure (port in use, bad endpoint) -> :class:`TelemetryError`."""
    try:
        return zenoh.open(zc)
    except Exception as exc:  # zenoh.ZError carries the reason (e.g. address in use)
        raise TelemetryError(f"cannot open the zenoh session: {exc}") from None
